"""Controller memory kept in the env state: the ∫e dt observation and residual learning on a classical base.

Two static :class:`~elbow_jax.env.elbow.ElbowEnv` options, both off by default (the paper's MDP):

- **Integral of the error** (``integral_max_rad_s = Z > 0``). The env keeps
  ``z_k = clip(z_{k-1} + [|e_k| <= B]·e_k·dt, -Z, Z)`` (rad·s), with ``e_k`` the measured error
  (``θ_measured - θ_d``, :func:`elbow_jax.env.observations.measured_error`; the true error without realism)
  of the state reached by step k, ``B = integral_band_rad`` (0: no band, always integrate)
  and ``z_0 = 0`` at every reset, and the observation appends ``z_k / Z`` (dimensionless,
  in [-1, 1]) after everything else. Two anti-windups: the clip bounds the integral, and
  the band (conditional integration) freezes it while the arm is far from the reference,
  so the transient after a jump of the reference does not leave it saturated for the
  hold that follows. Why: the torque that holds a target against
  gravity depends on the patient's m and l, which a memoryless policy of
  ``[θ, θ̇, e]`` cannot know; a PID's integral finds it, and so can a policy that sees
  ``z``. With ``z`` in the state the MDP stays Markov.
- **Residual learning** (``residual = "pid"`` or ``"ct"``; residual RL, Johannink et al.
  2019, "Residual Reinforcement Learning for Robot Control"; Silver et al. 2018). The
  motor is commanded ``clip(base(state) + clip(a, ±s·τ_max), ±τ_max)`` with ``a`` the
  learner's torque and ``s = residual_scale`` (a discrete learner's levels, and a
  continuous learner's ``torque_bounds``, span ``±s·τ_max``). ``base`` is the very
  controller of the rehabilitation suite's row of the same name (:func:`elbow_jax.controllers.residual.classical`, also
  what :func:`elbow_jax.evaluation.rehab.builtin_factories` builds), saturated at ``±τ_max``, handed to the env as
  ``residual_base`` (the env imports no controller):

  - ``"pid"``: :func:`elbow_jax.controllers.pid` with :func:`~elbow_jax.controllers.pid_gains`
    (triple pole ``PID_POLE`` at π/4), gravity feed-forward at θ_d and clamp anti-windup;
  - ``"ct"``: :func:`elbow_jax.controllers.computed_torque` (``CT_OMEGA``, critically damped).

  Both use the nominal model ``EnvParams.physics`` (never the episode's drawn patient).
  The base's own carry (the PID's integral, rad·s) lives in the env state and updates
  exactly as the PID alone would (its anti-windup looks at its own output, not at the
  sum), so with ``a = 0`` the env *is* the base controller. The reward charges the motor
  torque (base + residual). When the MDP's parameters are traced (training), the PID's
  gains are computed in the traced dtype (float32), a relative difference of ~1e-7
  from the suite's float64-computed gains.

A learned policy of a residual env is a correction, not a controller: its exported MLP
alone would drive the arm without the base, so :func:`elbow_jax.agents.spec.spec` (the
export) refuses residual runs.
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
import numpy as np
from flax import struct

RESIDUALS = ("none", "pid", "ct")


@struct.dataclass
class AugState:
    """The env state's controller memory: ``integral_rad_s`` (∫e dt, None when not observed), ``base`` (the base
    controller's carry, None without a residual)."""

    integral_rad_s: Any = None
    base: Any = None


def _nonneg(value) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, float, np.number)) and bool(np.isfinite(value)) \
        and value >= 0


def check(integral_max_rad_s, residual, residual_scale, integral_band_rad=0.0, residual_base=None) -> None:
    """``ValueError`` naming the first bad option (see the module docstring)."""
    if not _nonneg(integral_max_rad_s):
        raise ValueError(f"ElbowEnv.integral_max_rad_s must be a finite number >= 0 (0: off), got "
                         f"{integral_max_rad_s!r}")
    if not _nonneg(integral_band_rad):
        raise ValueError(f"ElbowEnv.integral_band_rad must be a finite number >= 0 (0: no band), got "
                         f"{integral_band_rad!r}")
    if residual not in RESIDUALS:
        raise ValueError(f"ElbowEnv.residual must be one of {RESIDUALS}, got {residual!r}")
    if isinstance(residual_scale, bool) or not isinstance(residual_scale, (int, float, np.number)) \
            or not np.isfinite(residual_scale) or not 0 < residual_scale <= 1:
        raise ValueError(f"ElbowEnv.residual_scale must be a number in (0, 1], got {residual_scale!r}")
    if residual != "none" and not callable(residual_base):
        raise ValueError(f"ElbowEnv(residual={residual!r}) needs residual_base, a function nominal ElbowParams -> "
                         "Policy (elbow_jax.controllers.residual.BASES[name])")


def base_policy(env, params):
    """The env's saturated base controller, ``env.residual_base(params.physics)`` (None without a residual)."""
    if env.residual == "none":
        return None
    return env.residual_base(params.physics)


def active(env) -> bool:
    """Whether ``env`` keeps an :class:`AugState` (an integral observation or a residual base)."""
    return env.integral_max_rad_s > 0 or env.residual != "none"


def n_obs(env) -> int:
    """Observation entries this module appends (1 with the integral, else 0)."""
    return 1 if env.integral_max_rad_s > 0 else 0


def init(env, params, dtype) -> AugState | None:
    """The memory at a reset: ``z = 0``, the base's ``init`` (None when :func:`active` is False)."""
    if not active(env):
        return None
    base = base_policy(env, params)
    return AugState(integral_rad_s=jnp.zeros((), dtype) if env.integral_max_rad_s > 0 else None,
                    base=None if base is None else base.init(params))


def command(env, state, tau, params):
    """``(motor command in N·m, memory with the base's next carry)`` for the learner's torque ``tau`` in ``state``
    (the state before the step; a no-op without a residual)."""
    aux = state.aux
    base = base_policy(env, params)
    if base is None:
        return tau, aux
    limit = env.residual_scale * params.torque_max
    base_tau, carry = base.act(aux.base, None, state, params)
    total = jnp.clip(base_tau + jnp.clip(tau, -limit, limit), -params.torque_max, params.torque_max)
    return total, aux.replace(base=carry)


def integrate(env, aux: AugState, error, params) -> AugState:
    """The memory after a step whose new state has measured error ``error`` (rad).

    ``z ← clip(z + [|e| <= B]·e·dt, ±Z)`` (no band when ``B = 0``).
    """
    if aux is None or aux.integral_rad_s is None:
        return aux
    z_max, band = env.integral_max_rad_s, env.integral_band_rad
    inc = error * params.dt if band <= 0 else jnp.where(jnp.abs(error) <= band, error * params.dt, 0.0)
    z = jnp.clip(aux.integral_rad_s + inc, -z_max, z_max)
    return aux.replace(integral_rad_s=z.astype(aux.integral_rad_s.dtype))


def observation(env, aux: AugState) -> list:
    """The appended observation entries: ``[z / Z]`` with the integral, else none."""
    if aux is None or aux.integral_rad_s is None:
        return []
    return [aux.integral_rad_s / env.integral_max_rad_s]
