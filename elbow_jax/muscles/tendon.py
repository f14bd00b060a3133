"""Compliant tendons for DeGroote-Fregly 2016 muscles: the explicit tendon-force state.

The option ``MuscleParams(compliant_tendon=True)`` of :mod:`elbow_jax.muscles.elbow` adds one
state per muscle, the normalized tendon force f̃_T = F_T / F_max, after the elbow's activations:
``x = [θ, θ̇, a_1..a_n, f̃_T1..f̃_Tn]``. The equations are those of OpenSim 4.6's
``DeGrooteFregly2016Muscle`` with ``ignore_tendon_compliance = False`` and
``tendon_compliance_dynamics_mode = "explicit"`` (De Groote et al. 2016, Ann. Biomed. Eng.
44:2922, the tendon-force formulation):

- tendon length from the inverse tendon curve, l_T = l_s f_T⁻¹(f̃_T) (strain 0.049 at f̃_T = 1);
- fiber along the tendon l_MT - l_T, constant-height pennation: l_M = √((l_MT - l_T)² + h²),
  h = l_opt sin α_opt, cos α = (l_MT - l_T) / l_M;
- fiber-tendon equilibrium solved for the force-velocity multiplier,
  f_V = (f̃_T / cos α - f_P(l̃_M)) / (a f_L(l̃_M)), and the fiber velocity from its closed-form
  inverse, v_M = v_max l_opt f_V⁻¹(f_V) (OpenSim's explicit form leaves ``fiber_damping`` out);
- tendon velocity v_T = v_MT - v_M / cos α, and d f̃_T/dt = f_T'(l̃_T) v_T / l_s;
- the tendon force on the skeleton is F_max f̃_T.

Stiffness: d(d f̃_T/dt)/d f̃_T ≈ -f_T' v_max l_opt / (l_s a f_L f_V'), largest for short stiff
tendons at low activation (brachialis, l_s = 0.054 m: ~10³ 1/s at a = 0.05), so explicit RK4
needs a step well below the rigid model's; :mod:`elbow_jax.muscles.elbow` gives the measured
figures. Two guards keep the explicit form finite where OpenSim's would not be: a f_L is floored
at 1e-6 and f_V is clipped to f_V(±2), i.e. |ṽ_M| ≤ 2 (neither binds on the validation runs).

:func:`equilibrium_tendon_force` is OpenSim's ``computeInitialFiberEquilibrium``: the f̃_T at
which the fiber force along the tendon equals it with the tendon not stretching (v_T = 0),
found by bisection on [0, 5].
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

import elbow_jax.muscles.curves as curves
import elbow_jax.muscles.geometry as geo

MIN_ACTIVE_FORCE = 1e-6  # floor on a f_L in the equilibrium's denominator
MAX_NORM_FIBER_VELOCITY = 2.0  # |ṽ_M| bound of the explicit fiber velocity


def _fiber(length_m, norm_tendon_force, m):
    """(l̃_M, cos α, l̃_T) of fibers in series with tendons carrying f̃_T."""
    norm_tendon_length = curves.tendon_force_length_inverse(norm_tendon_force, m.tendon_strain)
    along = length_m - m.tendon_slack_length_m * norm_tendon_length
    height = m.optimal_fiber_length_m * jnp.sin(m.pennation_angle_rad)
    fiber = jnp.sqrt(along ** 2 + height ** 2)
    return fiber / m.optimal_fiber_length_m, along / fiber, norm_tendon_length


def compliant_forces(length_m, velocity_mps, activation, norm_tendon_force, m):
    """(tendon forces F (N), d f̃_T/dt (1/s)), each (..., n), of compliant-tendon muscles ``m``
    (:class:`~elbow_jax.muscles.elbow.MuscleParams`) at muscle-tendon length ``length_m``,
    lengthening speed ``velocity_mps``, activations and normalized tendon forces (..., n)."""
    norm_fiber_length, cos_penn, norm_tendon_length = _fiber(length_m, norm_tendon_force, m)
    f_l = curves.active_force_length(norm_fiber_length, m.width_scale)
    f_p = curves.passive_force_length(norm_fiber_length, m.passive_strain)
    f_v = (norm_tendon_force / cos_penn - f_p) / jnp.maximum(activation * f_l, MIN_ACTIVE_FORCE)
    f_v = jnp.clip(f_v, curves.force_velocity(-MAX_NORM_FIBER_VELOCITY),
                   curves.force_velocity(MAX_NORM_FIBER_VELOCITY))
    fiber_velocity = curves.force_velocity_inverse(f_v) * m.max_contraction_velocity * m.optimal_fiber_length_m
    tendon_velocity = velocity_mps - fiber_velocity / cos_penn
    rate = curves.tendon_force_length_slope(norm_tendon_length, m.tendon_strain) * tendon_velocity / m.tendon_slack_length_m
    return m.max_isometric_force_n * norm_tendon_force, rate


def _static_residual(norm_tendon_force, length_m, velocity_mps, activation, m):
    """Fiber force along the tendon minus f̃_T, with the tendon not stretching (OpenSim's implicit
    residual at d f̃_T/dt = 0; fiber damping included, as there)."""
    norm_fiber_length, cos_penn, _ = _fiber(length_m, norm_tendon_force, m)
    norm_velocity = velocity_mps * cos_penn / (m.max_contraction_velocity * m.optimal_fiber_length_m)
    fiber = curves.degroote_fiber_force(activation, norm_fiber_length, norm_velocity, m.width_scale,
                                        m.passive_strain, m.fiber_damping)
    return fiber * cos_penn - norm_tendon_force


def equilibrium_tendon_force(theta, theta_dot, activation, muscles, geometry, n_iter: int = 60):
    """f̃_T (..., n) in fiber-tendon equilibrium at (θ (rad), θ̇ (rad/s), activations (..., n)):
    bisection on [0, 5] (``n_iter`` halvings; 60 reach float64 rounding), as OpenSim initializes.
    Not differentiated (a constant to ``jax.grad``); f̃_T is independent of F_max, so strength gradients
    through a rollout from it are exact."""
    length, arm = geo.length_and_moment_arm(theta, geometry)
    velocity = -arm * jnp.asarray(theta_dot)[..., None]
    lo = jnp.zeros_like(length)
    hi = jnp.full_like(length, 5.0)

    def halve(_, bounds):
        lo, hi = bounds
        mid = 0.5 * (lo + hi)
        positive = _static_residual(mid, length, velocity, activation, muscles) > 0
        return jnp.where(positive, mid, lo), jnp.where(positive, hi, mid)

    lo, hi = jax.lax.fori_loop(0, n_iter, halve, (lo, hi))
    return jax.lax.stop_gradient(0.5 * (lo + hi))


__all__ = ["MIN_ACTIVE_FORCE", "MAX_NORM_FIBER_VELOCITY", "compliant_forces", "equilibrium_tendon_force"]
