"""The differentiable models: the 1-DOF elbow (:mod:`~elbow_jax.dynamics.elbow`, re-exported here, the path the
design card names) and the anthropometric segment parameters (:mod:`~elbow_jax.dynamics.anthropometry`)."""

from elbow_jax.dynamics.elbow import (  # noqa: F401
    INTEGRATORS, ElbowParams, sin, gravity_torque, inverse_dynamics, derivative, step, rollout, rk4_substeps,
    scan_rollout, mechanical_energy,
    natural_frequency, _as_checkable, _check_finite, _check_positive,
)
