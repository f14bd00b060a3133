"""Normalized Hill-type muscle curves: DeGroote-Fregly 2016 and MuJoCo's.

DeGroote, Kinney, Rao & Fregly (2016), "Evaluation of direct collocation optimal control
problem formulations for solving the muscle redundancy problem", Ann. Biomed. Eng.
44(10):2922-2936, supplementary material: smooth curves of the normalized fiber length
l̃ = l_M / l_opt, fiber velocity ṽ = v_M / (v_max l_opt) (negative when shortening) and
tendon length l̃_T = l_T / l_slack. The constants are those of the paper as carried (to
more digits) by OpenSim's ``DeGrooteFregly2016Muscle``; where OpenSim departs from the
paper (the passive curve's offset, the tendon's kT from e0) we follow OpenSim and say so,
since OpenSim is what we validate against.

MuJoCo's curves (``mju_muscleGainLength``, ``mju_muscleGain``, ``mju_muscleBias`` in
``engine_util_misc.c``): piecewise quadratics in the normalized length L and velocity V
with the shape parameters lmin, lmax, vmax, fpmax, fvmax, offered so a MuJoCo comparison
is like for like.

Every function is elementwise (broadcasts, jits, vmaps, differentiates) in float32 and
float64; the outputs are dimensionless multiples of the maximum isometric force.
"""

from __future__ import annotations

import jax.numpy as jnp

# Active force-length: three Gaussian-like terms b1 exp(-½ (l̃ - b2)² / (b3 + b4 l̃)²).
ACTIVE_FL = (
    (0.8150671134243542, 1.055033428970575, 0.162384573599574, 0.063303448465465),
    (0.433004984392647, 0.716775413397760, -0.029947116970696, 0.200356847296188),
    (0.1, 1.0, 0.353553390593274, 0.0),
)
# Force-velocity: d1 ln(d2 ṽ + d3 + sqrt((d2 ṽ + d3)² + 1)) + d4, i.e. d1 asinh(d2 ṽ + d3) + d4.
FORCE_VELOCITY = (-0.3211346127989808, -8.149, -0.374, 0.8825327733249912)
# Passive force-length exponent kPE; OpenSim's lower bound on l̃ (the curve is 0 there).
PASSIVE_KPE = 4.0
MIN_NORM_FIBER_LENGTH = 0.2
MAX_NORM_FIBER_LENGTH = 1.8
# Tendon force-length c1 exp(kT (l̃_T - c2)) - c3: the paper's c1, c2, c3 (as OpenSim 4.6 computes it).
TENDON_C = (0.2, 1.0, 0.2)


def active_force_length(norm_fiber_length, width_scale=1.0):
    """Active force-length multiplier f_L(l̃), the sum of three Gaussians (f_L(1) = 1.000).

    ``width_scale`` stretches the curve about l̃ = 1 (OpenSim's ``active_force_width_scale``).
    """
    x = (norm_fiber_length - 1.0) / width_scale + 1.0
    total = 0.0
    for b1, b2, b3, b4 in ACTIVE_FL:
        total = total + b1 * jnp.exp(-0.5 * (x - b2) ** 2 / (b3 + b4 * x) ** 2)
    return total


def force_velocity(norm_fiber_velocity):
    """Force-velocity multiplier f_V(ṽ): 0 at ṽ = -1 (max shortening), 1 at rest, ~1.79 at ṽ = 1."""
    d1, d2, d3, d4 = FORCE_VELOCITY
    return d1 * jnp.arcsinh(d2 * norm_fiber_velocity + d3) + d4


def force_velocity_inverse(multiplier):
    """ṽ with f_V(ṽ) = ``multiplier`` (the closed-form inverse of :func:`force_velocity`)."""
    d1, d2, d3, d4 = FORCE_VELOCITY
    return (jnp.sinh((multiplier - d4) / d1) - d3) / d2


def passive_force_length(norm_fiber_length, strain_at_one=0.6):
    """Passive fiber force multiplier f_P(l̃), 1 at l̃ = 1 + ``strain_at_one`` (e0, default 0.6).

    OpenSim's form: (exp(kPE (l̃ - 1)/e0) - o) / (exp(kPE) - o) with o = exp(kPE (0.2 - 1)/e0),
    so that f_P(0.2) = 0; the paper's has o = 1 (zero at l̃ = 1). kPE = 4.
    """
    offset = jnp.exp(PASSIVE_KPE * (MIN_NORM_FIBER_LENGTH - 1.0) / strain_at_one)
    numer = jnp.exp(PASSIVE_KPE * (norm_fiber_length - 1.0) / strain_at_one) - offset
    return numer / (jnp.exp(PASSIVE_KPE) - offset)


def tendon_force_length(norm_tendon_length, strain_at_one=0.049):
    """Tendon force multiplier f_T(l̃_T) = c1 exp(kT (l̃_T - c2)) - c3, 1 at l̃_T = 1 + ``strain_at_one``.

    c1 = 0.2, c2 = 1, c3 = 0.2 (zero at slack length) and kT = ln((1 + c3)/c1) / (1 + e0_T - c2)
    = ln 6 / e0_T, 36.6 at e0_T = 0.049 (the paper rounds it to 35), as OpenSim 4.6 has it.
    """
    c1, c2, c3 = TENDON_C
    k_t = jnp.log((1.0 + c3) / c1) / (1.0 + strain_at_one - c2)
    return c1 * jnp.exp(k_t * (norm_tendon_length - c2)) - c3


def _tendon_kt(strain_at_one):
    c1, c2, c3 = TENDON_C
    return jnp.log((1.0 + c3) / c1) / (1.0 + strain_at_one - c2)


def tendon_force_length_inverse(norm_tendon_force, strain_at_one=0.049):
    """l̃_T with f_T(l̃_T) = ``norm_tendon_force``: ln((f̃_T + c3)/c1)/kT + c2 (OpenSim's
    ``calcTendonForceLengthInverseCurve``); defined for f̃_T > -c3 = -0.2."""
    c1, c2, c3 = TENDON_C
    return jnp.log((norm_tendon_force + c3) / c1) / _tendon_kt(strain_at_one) + c2


def tendon_force_length_slope(norm_tendon_length, strain_at_one=0.049):
    """d f_T / d l̃_T = c1 kT exp(kT (l̃_T - c2)), the normalized tendon stiffness."""
    c1, c2, _ = TENDON_C
    k_t = _tendon_kt(strain_at_one)
    return c1 * k_t * jnp.exp(k_t * (norm_tendon_length - c2))


def degroote_fiber_force(activation, norm_fiber_length, norm_fiber_velocity,
                         width_scale=1.0, passive_strain=0.6, damping=0.0):
    """Normalized fiber force a f_L f_V + f_P + β ṽ (OpenSim's ``fiber_damping`` β)."""
    return (activation * active_force_length(norm_fiber_length, width_scale)
            * force_velocity(norm_fiber_velocity)
            + passive_force_length(norm_fiber_length, passive_strain)
            + damping * norm_fiber_velocity)


# ---------------------------------------------------------------- MuJoCo's curves

def _mj_den(x):
    """MuJoCo's mjMAX(mjMINVAL, x) guard on a denominator (mjMINVAL = 1e-15)."""
    return jnp.maximum(1e-15, x)


def mujoco_force_length(norm_length, lmin, lmax):
    """MuJoCo's active force-length ``mju_muscleGainLength``: four half-quadratics, 1 at L = 1.

    0 below ``lmin`` and above ``lmax``; the joints of the pieces at (lmin + 1)/2 and (1 + lmax)/2.
    """
    a = 0.5 * (lmin + 1.0)
    b = 0.5 * (1.0 + lmax)
    x1 = (norm_length - lmin) / _mj_den(a - lmin)
    x2 = (1.0 - norm_length) / _mj_den(1.0 - a)
    x3 = (norm_length - 1.0) / _mj_den(b - 1.0)
    x4 = (lmax - norm_length) / _mj_den(lmax - b)
    out = jnp.where(norm_length <= a, 0.5 * x1 * x1,
                    jnp.where(norm_length <= 1.0, 1.0 - 0.5 * x2 * x2,
                              jnp.where(norm_length <= b, 1.0 - 0.5 * x3 * x3, 0.5 * x4 * x4)))
    return jnp.where((norm_length < lmin) | (norm_length > lmax), 0.0, out)


def mujoco_force_velocity(norm_velocity, fvmax):
    """MuJoCo's force-velocity curve: 0 at V ≤ -1, (V + 1)² to V = 0, up to ``fvmax`` at V = fvmax - 1."""
    y = fvmax - 1.0
    short = (norm_velocity + 1.0) ** 2
    lengthen = fvmax - (y - norm_velocity) ** 2 / _mj_den(y)
    return jnp.where(norm_velocity <= -1.0, 0.0,
                     jnp.where(norm_velocity <= 0.0, short,
                               jnp.where(norm_velocity <= y, lengthen, fvmax)))


def mujoco_passive_force(norm_length, lmax, fpmax):
    """MuJoCo's passive curve (``mju_muscleBias``/force): 0 to L = 1, half-quadratic to
    (1 + lmax)/2 where it reaches ``fpmax``/2, linear beyond (slope fpmax / ((lmax - 1)/2))."""
    b = 0.5 * (1.0 + lmax)
    x_quad = (norm_length - 1.0) / _mj_den(b - 1.0)
    x_lin = (norm_length - b) / _mj_den(b - 1.0)
    return jnp.where(norm_length <= 1.0, 0.0,
                     jnp.where(norm_length <= b, fpmax * 0.5 * x_quad * x_quad,
                               fpmax * (0.5 + x_lin)))


def mujoco_normalize(length_m, velocity_mps, lengthrange_m, operating_range):
    """MuJoCo's normalized length and velocity of a muscle actuator (velocity still per L0).

    L0 = (lengthrange[1] - lengthrange[0]) / (range[1] - range[0]) is the optimal length,
    L = range[0] + (length - lengthrange[0]) / L0; returns (L, velocity / L0, L0).
    ``lengthrange_m`` and ``operating_range`` are pairs (any leading shape, last axis 2 or a tuple).
    """
    lr0, lr1 = lengthrange_m
    r0, r1 = operating_range
    l0 = (lr1 - lr0) / _mj_den(r1 - r0)
    return r0 + (length_m - lr0) / _mj_den(l0), velocity_mps / _mj_den(l0), l0


__all__ = ["ACTIVE_FL", "FORCE_VELOCITY", "PASSIVE_KPE", "TENDON_C", "MIN_NORM_FIBER_LENGTH",
           "MAX_NORM_FIBER_LENGTH", "active_force_length", "force_velocity",
           "force_velocity_inverse", "passive_force_length", "tendon_force_length",
           "tendon_force_length_inverse", "tendon_force_length_slope",
           "degroote_fiber_force", "mujoco_force_length", "mujoco_force_velocity",
           "mujoco_passive_force", "mujoco_normalize"]
