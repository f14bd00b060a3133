"""The two-joint (shoulder-elbow) arm: the model (:mod:`~elbow_jax.arm.model`, re-exported here), its MJCF
for MuJoCo (:mod:`~elbow_jax.arm.mjcf`), the env (:mod:`~elbow_jax.arm.env`) and its classical baselines
(:mod:`~elbow_jax.arm.baselines`)."""

from elbow_jax.arm.model import (  # noqa: F401
    ArmParams, mass_matrix, coriolis, gravity_torque, passive_torque, inverse_dynamics, derivative,
    derivative_split, step, step_split, rollout, mechanical_energy, forward_kinematics, jacobian,
    inverse_kinematics, apply_joint_limits, apply_joint_limits_split, arm_subject, _bias, _check_nonnegative,
)
