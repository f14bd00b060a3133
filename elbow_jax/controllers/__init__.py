"""Reference controllers for the elbow MDP, each an :class:`elbow_jax.env.evaluate.Policy`.

- :mod:`.classical`: :func:`pid`, :func:`computed_torque`, :func:`lqr` (with
  :func:`dare`, :func:`lqr_design`), and the wrappers :func:`saturated` and
  :func:`quantized` (nearest of the DQN's torque levels).
- :mod:`.optimum`: :func:`value_iteration`, :func:`value_at` and
  :func:`optimum_policy`, the exact optimum of the discretized MDP, and
  :func:`mste_floor` (with :func:`bang_bang_search`), the open-loop lower bound
  on any controller's MSTE.
- :mod:`.residual`: the base controllers of residual learning, handed to the env.
- :mod:`.trajopt`, :mod:`.sysid` (with :mod:`.optim`, L-BFGS): open-loop optimal torques, and the patient's
  parameters identified from a recorded movement.
"""

from elbow_jax.controllers.classical import (
    ANTI_WINDUP, CT_OMEGA, PID_POLE, LQRDesign, PIDGains, computed_torque, dare, lqr, lqr_design, pid, pid_gains,
    quantize_torque, quantized, saturated, torque_to_action,
)
from elbow_jax.controllers.optimum import (
    Grid, Solution, bang_bang_search, mste_floor, optimum_policy, value_at, value_iteration,
)

__all__ = [
    "ANTI_WINDUP", "CT_OMEGA", "PID_POLE", "LQRDesign", "PIDGains", "computed_torque", "dare", "lqr", "lqr_design", "pid",
    "pid_gains", "quantize_torque", "quantized", "saturated", "torque_to_action",
    "Grid", "Solution", "bang_bang_search", "mste_floor", "optimum_policy", "value_at", "value_iteration",
]
