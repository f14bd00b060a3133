"""The MDP and its parts: the gymnax-style elbow env (:mod:`~elbow_jax.env.elbow`), its observations, tasks,
patients, sensor and actuator realism, augmentations, spaces and hashing, greedy rollouts and metrics of any
:class:`~elbow_jax.env.evaluate.Policy` (:mod:`~elbow_jax.env.evaluate`), and the gymnasium face (:mod:`~elbow_jax.env.gym`).

The action mapping is :mod:`~elbow_jax.env.actions`. The env knows no controller: a residual base controller is handed in by whoever builds the env."""

from elbow_jax.env.actions import action_to_torque, continuous_torque, torque_levels, valid_action_mask  # noqa: F401
from elbow_jax.env.elbow import (  # noqa: F401
    hash_uniforms, uniform_from_key, observation,
    reference_of, reference_terms, state_error, tracking_error, ElbowParams, Constant, OBS_MODES,
    EnvState, EnvParams, physics_of, apply_joint_limits, ElbowEnv,
)
from elbow_jax.env.spaces import Box, Discrete, _spaces_module  # noqa: F401
