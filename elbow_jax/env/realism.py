"""Exoskeleton realism for :class:`elbow_jax.env.elbow.ElbowEnv`: sensors, actuator, the human's own torque.

``EnvParams.realism`` (``None``: an ideal sensor and actuator, the paper's MDP) is a
:class:`Realism` whose traced fields each switch off at their default:

- sensor noise: the observation's θ and θ̇ get ``N(0, noise_theta_rad²)`` and
  ``N(0, noise_theta_dot_rad_s²)`` (fresh per step from the step's key; the reward
  and ``info["error"]`` use the true state);
- torque-rate limit: the command moves at most ``rate_limit_nm_s · dt`` per step (0: off);
- first-order actuator lag ``T τ̇ = u - τ`` with ``T = lag_s`` (0: off). The lag state
  follows the exact zero-order-hold update ``τ' = u + (τ - u) e^{-dt/T}``; the plant gets
  the step's mean torque, so its impulse is exact. A series-elastic elbow exoskeleton's
  ≈3.7 Hz torque bandwidth (Chen, Casas & Lum 2019) is ``T = 1/(2π·3.7) ≈ 0.043 s``;
- volitional torque: the patient adds ``volitional_nm/2 · (sin(ω₁t + ϕ₁) + sin(ω₂t + ϕ₂))``
  (ω uniform over ``volitional_freq_*_hz``, drawn per episode), unseen by the policy
  and not charged in the reward's β τ².

An exoskeleton's encoder, velocity estimator, series-elastic lag, rate limit and friction, drawn per
episode, are ``exo`` (:class:`elbow_jax.env.exo.Exo`; None: off); the episode's drawn device
(:class:`elbow_jax.env.exo.Device`) is ``ActuatorState.device`` and its lag and rate limit replace
``lag_s`` and ``rate_limit_nm_s``.

A control delay of k steps is the static ``ElbowEnv(delay_steps=k)``: the torque
commanded at step t acts at step t + k (zero before); the k pending torques
(oldest first, N·m) join the observation. Order: delay, rate limit, lag.
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
import numpy as np
from flax import struct

import elbow_jax.dynamics as dynamics
from elbow_jax.dynamics.elbow import sin as _sin  # the fused-kernel sine (not re-exported by every dynamics layout)

N_UNIFORMS = 4
LAG_3P7_HZ_S = 1.0 / (2.0 * np.pi * 3.7)  # s: time constant of a 3.7 Hz first-order bandwidth


@struct.dataclass
class Realism:
    """Sensor noise, actuator limits and the volitional torque; see the module docstring. Units in names."""

    noise_theta_rad: float = 0.0
    noise_theta_dot_rad_s: float = 0.0
    rate_limit_nm_s: float = 0.0
    lag_s: float = 0.0
    volitional_nm: float = 0.0
    volitional_freq_low_hz: float = 0.2
    volitional_freq_high_hz: float = 1.0
    exo: Any = None

    def validate(self) -> "Realism":
        """Raise ``ValueError`` naming the first bad field (all must be finite and >= 0); return self."""
        for name in ("noise_theta_rad", "noise_theta_dot_rad_s", "rate_limit_nm_s", "lag_s", "volitional_nm",
                     "volitional_freq_low_hz", "volitional_freq_high_hz"):
            arr = dynamics._as_checkable(f"Realism.{name}", getattr(self, name))
            if arr is not None and (not np.all(np.isfinite(arr)) or np.any(arr < 0)):
                raise ValueError(f"Realism.{name} must be finite and >= 0, got {getattr(self, name)!r}")
        lo = dynamics._as_checkable("", self.volitional_freq_low_hz)
        hi = dynamics._as_checkable("", self.volitional_freq_high_hz)
        if lo is not None and hi is not None and np.any(lo > hi):
            raise ValueError("Realism.volitional_freq_low_hz must be <= Realism.volitional_freq_high_hz")
        if self.exo is not None:
            self.exo.validate()
        return self


@struct.dataclass
class ActuatorState:
    """``command``: last rate-limited command, ``torque``: lag output (N·m); ``volitional``:
    ``[ω₁, ϕ₁, ω₂, ϕ₂]`` (rad/s, rad); ``pending``: ``(k,)`` delayed commands (N·m), or None;
    ``device``: the episode's :class:`elbow_jax.env.exo.Device`, or None."""

    command: Any
    torque: Any
    volitional: Any
    pending: Any = None
    device: Any = None


def init(u, realism: Realism | None, delay_steps: int, dtype, device=None) -> ActuatorState:
    """Actuator at rest (zero torque, nothing pending), the episode's volitional draw from 4 uniforms and
    its exoskeleton ``device`` (None: none)."""
    zero = jnp.zeros((), dtype)
    if realism is None:
        vol = jnp.zeros(4, dtype)
    else:
        w = 2 * jnp.pi * (realism.volitional_freq_low_hz
                          + u[:2] * (realism.volitional_freq_high_hz - realism.volitional_freq_low_hz))
        vol = jnp.stack([w[0], 2 * jnp.pi * u[2], w[1], 2 * jnp.pi * u[3]]).astype(dtype)
    pending = jnp.zeros(delay_steps, dtype) if delay_steps > 0 else None
    return ActuatorState(command=zero, torque=zero, volitional=vol, pending=pending, device=device)


def volitional_torque(act: ActuatorState, t_s, realism: Realism | None):
    """The patient's own torque (N·m) at time ``t_s``."""
    if realism is None:
        return 0.0
    v = act.volitional
    s = _sin(jnp.stack([v[0] * t_s + v[1], v[2] * t_s + v[3]]))  # one polynomial for both (elementwise: same bits)
    return 0.5 * realism.volitional_nm * (s[0] + s[1])


def actuate(act: ActuatorState, tau, realism: Realism | None, dt):
    """``(motor torque over the step (N·m), new state)`` for the command ``tau`` (already within ±torque_max)."""
    pending = act.pending
    if pending is not None:
        tau, pending = pending[0], jnp.concatenate([pending[1:], jnp.reshape(tau, (1,)).astype(pending.dtype)])
    if realism is None:
        return tau, act.replace(command=tau, torque=tau, pending=pending)
    device = act.device
    step = (realism.rate_limit_nm_s if device is None else device.rate_limit_nm_s) * dt
    command = jnp.where(step > 0, jnp.clip(tau, act.command - step, act.command + step), tau)
    lag = realism.lag_s if device is None else device.lag_s
    has_lag = lag > 0
    safe = jnp.where(has_lag, lag, 1.0)
    decay = jnp.where(has_lag, jnp.exp(-dt / safe), 0.0)
    torque = command + (act.torque - command) * decay
    # Mean over the step of u + (τ₀ - u) e^{-s/T}: u + (τ₀ - u) (T/dt) (1 - e^{-dt/T}).
    mean = jnp.where(has_lag, command + (act.torque - command) * (safe / dt) * (1.0 - decay), command)
    return mean, act.replace(command=command, torque=torque, pending=pending)


def noisy(theta, theta_dot, u, realism: Realism | None):
    """``(θ, θ̇)`` with the sensors' white noise, from 2 uniforms (Box-Muller; None: no noise)."""
    if realism is None or u is None:
        return theta, theta_dot
    r = jnp.sqrt(-2.0 * jnp.log1p(-u[0]))
    arg = 2 * jnp.pi * u[1]
    s = _sin(jnp.stack([arg + jnp.pi / 2, arg]))  # cos and sin from one polynomial (elementwise: same bits)
    z1, z2 = r * s[0], r * s[1]
    return theta + realism.noise_theta_rad * z1, theta_dot + realism.noise_theta_dot_rad_s * z2
