"""The MDP and its parts: the gymnax-style elbow env (:mod:`~elbow_jax.env.elbow`), its observations, tasks,
patients, sensor and actuator realism, augmentations, spaces and hashing, greedy rollouts and metrics of any
:class:`~elbow_jax.env.evaluate.Policy` (:mod:`~elbow_jax.env.evaluate`), and the gymnasium face (:mod:`~elbow_jax.env.gym`).

The env knows no controller: a residual base controller is handed in by whoever builds the env."""

from elbow_jax.env.elbow import (  # noqa: F401
    hash_uniforms, uniform_from_key, observation,
    reference_of, reference_terms, state_error, tracking_error, Box, Discrete, ElbowParams, Constant, OBS_MODES,
    EnvState, EnvParams, action_to_torque, valid_action_mask, torque_levels, physics_of, apply_joint_limits,
    continuous_torque, ElbowEnv, _spaces_module,
)
