"""First-order activation dynamics da/dt = f(u, a): excitation u to activation a, both in [0, 1].

Two forms, pure and elementwise (broadcast over muscles and patients, jit, vmap, grad):

- :func:`degroote_derivative`: DeGroote et al. (2016, Ann. Biomed. Eng. 44:2922) smooth form,
  as OpenSim's ``DeGrooteFregly2016Muscle`` computes it: with f = ½ tanh(b (u - a)), b = 0.1,
  da/dt = [ (f + ½) / (τ_a (½ + 1.5 a)) + (½ - f)(½ + 1.5 a) / τ_d ] (u - a).
- :func:`mujoco_derivative`: MuJoCo's ``mju_muscleDynamics`` (after Millard et al. 2013):
  τ = τ_act (½ + 1.5 a) when rising, τ_deact / (½ + 1.5 a) when falling, da/dt = (u - a)/τ,
  with u and a clamped to [0, 1] first; with ``smoothing_width`` > 0 the choice between the two
  time constants is blended by MuJoCo's quintic sigmoid of (u - a)/width + ½.

Stiffness: the fastest rate is 1/(½ τ_a) at a = 0 (0.0075 s for τ_a = 0.015 s; 0.005 s for
MuJoCo's 0.01 s), so explicit RK4 needs dt ≲ 2.7 x that, and dt ≤ 0.005 s keeps it accurate.
"""

from __future__ import annotations

import jax.numpy as jnp

# b in DeGroote's smooth switch between the time constants: OpenSim's value (its m_tanhSteepness),
# so small that the switch is nearly linear in u - a; a sharp switch would take b ~ 10-100.
TANH_STEEPNESS = 0.1


def degroote_derivative(excitation, activation, activation_time_s=0.015,
                        deactivation_time_s=0.060, steepness=TANH_STEEPNESS):
    """da/dt (1/s) of DeGroote's smooth activation dynamics (OpenSim defaults 0.015 s, 0.060 s)."""
    factor = 0.5 + 1.5 * activation
    f = 0.5 * jnp.tanh(steepness * (excitation - activation))
    rate = (f + 0.5) / (activation_time_s * factor) + (0.5 - f) * factor / deactivation_time_s
    return rate * (excitation - activation)


def _mj_sigmoid(x):
    """MuJoCo's ``mju_sigmoid``: the quintic smoothstep 6x⁵ - 15x⁴ + 10x³ on [0, 1], clamped."""
    x = jnp.clip(x, 0.0, 1.0)
    return x * x * x * (3.0 * x * (2.0 * x - 5.0) + 10.0)


def mujoco_derivative(excitation, activation, activation_time_s=0.01, deactivation_time_s=0.04,
                      smoothing_width=0.0):
    """da/dt (1/s) of MuJoCo's muscle activation dynamics (MuJoCo defaults 0.01 s, 0.04 s).

    ``smoothing_width`` is static in effect: 0 (MuJoCo's default, ``tausmooth``) picks the time
    constant by the sign of u - a; a positive width blends the two smoothly.
    """
    ctrl = jnp.clip(excitation, 0.0, 1.0)
    act = jnp.clip(activation, 0.0, 1.0)
    tau_act = activation_time_s * (0.5 + 1.5 * act)
    tau_deact = deactivation_time_s / (0.5 + 1.5 * act)
    dctrl = ctrl - activation
    if isinstance(smoothing_width, (int, float)) and smoothing_width < 1e-15:
        tau = jnp.where(dctrl > 0, tau_act, tau_deact)
    else:
        width = jnp.maximum(smoothing_width, 1e-15)
        tau = tau_deact + (tau_act - tau_deact) * _mj_sigmoid(dctrl / width + 0.5)
    return dctrl / jnp.maximum(1e-15, tau)


__all__ = ["TANH_STEEPNESS", "degroote_derivative", "mujoco_derivative"]
