"""An exoskeleton's sensor and transmission for :class:`elbow_jax.env.elbow.ElbowEnv`: ``Realism(exo=Exo(...))``.

What a real elbow exoskeleton adds to the ideal MDP, each part switched off at 0:

- **encoder** of finite resolution: the measured angle is ``q·round(θ/q)`` with
  ``q = 2π / 2^bits`` rad (a 14-bit absolute magnetic encoder, e.g. ams AS5048A:
  16384 counts/rev, q ≈ 3.8e-4 rad; 14 to 17 bits is the usual range on joint encoders);
- **velocity** estimated from the encoder as firmware does, by a filtered difference
  (Brown, Schneider & Mulligan 1992, "Analysis of algorithms for velocity estimation
  from discrete position versus time data", IEEE Trans. Ind. Electron. 39(1)):
  ``v_k = v_{k-1} + a·((θ_k - θ_{k-1})/dt - v_{k-1})`` with ``a = 1 - e^{-2π f_c dt}``
  (a first-order low-pass of cutoff ``f_c``; 0: the raw difference); it replaces
  white noise on θ̇. At a reset the estimate starts at the true θ̇ (the firmware's
  filter has converged before the episode);
- **series-elastic lag** ``T τ̇ = u - τ`` with ``T = 1/(2π·3.7 Hz) ≈ 0.043 s``, the torque
  bandwidth of a series-elastic elbow exoskeleton (Chen, Casas & Lum 2019), via
  :func:`elbow_jax.env.realism.actuate`;
- **torque-rate limit** (N·m/s), likewise;
- **transmission friction** that no controller models, on the joint:
  ``τ_f = -(c·tanh(θ̇/ω_ε) + b_f·θ̇)`` at the step's starting velocity, held over the step
  like the motor's torque (ω_ε = :data:`COULOMB_SMOOTHING_RAD_S`, a smooth sign);
- **one step of computation delay**: the static ``ElbowEnv(delay_steps=1)`` that ``--exo``
  sets (:mod:`elbow_jax.cli.task_flags`); an integer, it takes no spread.

Domain randomization over devices: with ``spread = s`` every continuous value ``v`` of a
device is drawn per episode, uniformly in ``[v(1 - s), v(1 + s)]`` (the encoder's
resolution q, not its bit count), from :data:`N_UNIFORMS` uniforms of the reset key; the
episode's :class:`Device` lives in its :class:`~elbow_jax.env.realism.ActuatorState`.
The sensor's output, :class:`Sensor`, is ``EnvState.measured``: what every controller and
the observation read (:func:`elbow_jax.controllers.classical.measured_x`).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

import elbow_jax.dynamics as dynamics
import elbow_jax.env.realism as _realism
from elbow_jax.env.hashing import hash_uniforms

N_UNIFORMS = 6
COULOMB_SMOOTHING_RAD_S = 0.05  # rad/s: tanh(θ̇/ω_ε) stands for sign(θ̇); explicit-stable at dt = 0.02 s


@struct.dataclass
class Exo:
    """A nominal exoskeleton and the spread of its per-episode draws; see the module docstring. Units in names."""

    encoder_bits: float = 14.0
    velocity_cutoff_hz: float = 10.0
    lag_s: float = _realism.LAG_3P7_HZ_S
    rate_limit_nm_s: float = 100.0
    coulomb_nm: float = 0.1
    viscous_nm_s_rad: float = 0.02
    spread: float = 0.0
    # Static: the encoder's round passes gradients straight through (d reading / dθ = 1) instead of its exact 0,
    # which cuts every measured signal (θ, the velocity estimate, e, ∫e) off the learner's gradient. Values alike.
    straight_through: bool = struct.field(pytree_node=False, default=False)

    def validate(self) -> "Exo":
        """Raise ``ValueError`` naming the first bad field (finite, >= 0; spread < 1); return self."""
        for name in ("encoder_bits", "velocity_cutoff_hz", "lag_s", "rate_limit_nm_s", "coulomb_nm",
                     "viscous_nm_s_rad", "spread"):
            arr = dynamics._as_checkable(f"Exo.{name}", getattr(self, name))
            if arr is not None and (not np.all(np.isfinite(arr)) or np.any(arr < 0)):
                raise ValueError(f"Exo.{name} must be finite and >= 0, got {getattr(self, name)!r}")
        arr = dynamics._as_checkable("Exo.spread", self.spread)
        if arr is not None and np.any(arr >= 1):
            raise ValueError(f"Exo.spread must be < 1, got {self.spread!r}")
        return self


# The --exo preset. Sources: encoder 14 bits (ams AS5048A datasheet; joint encoders run 14-17 bits);
# velocity by a filtered difference (Brown et al. 1992), cutoff 10 Hz: our choice, below the 25 Hz Nyquist
# limit of the 50 Hz control loop; SEA lag 3.7 Hz (Chen, Casas & Lum 2019); torque-rate limit 100 N·m/s
# (our choice: the full ±5 N·m swing in 0.1 s); friction 0.1 N·m Coulomb + 0.02 N·m·s/rad viscous (our
# choice: about 2 % of the torque bound, the order of a geared joint's no-load friction); delay 1 step.
EXO_PRESET = Exo()


@struct.dataclass
class Device:
    """One episode's drawn exoskeleton: encoder step (rad), filter cutoff (Hz), lag (s), rate limit (N·m/s),
    Coulomb (N·m) and viscous (N·m·s/rad) friction."""

    resolution_rad: Any
    velocity_cutoff_hz: Any
    lag_s: Any
    rate_limit_nm_s: Any
    coulomb_nm: Any
    viscous_nm_s_rad: Any


@struct.dataclass
class Sensor:
    """The measured state: ``theta_rad`` (encoder, rad) and ``theta_dot_rad_s`` (estimate, rad/s)."""

    theta_rad: Any
    theta_dot_rad_s: Any


def resolution_rad(encoder_bits):
    """Encoder step ``2π / 2^bits`` in rad (0 bits: 0, no quantization)."""
    bits = jnp.asarray(encoder_bits)
    return jnp.where(bits > 0, 2 * jnp.pi / jnp.exp2(bits), 0.0)


def draw(u, exo: Exo, dtype) -> Device:
    """The episode's :class:`Device` from :data:`N_UNIFORMS` uniforms: each value times ``1 + spread·(2u - 1)``."""
    s = 1.0 + exo.spread * (2.0 * jnp.asarray(u, dtype) - 1.0)
    return Device(resolution_rad=(resolution_rad(exo.encoder_bits) * s[0]).astype(dtype),
                  velocity_cutoff_hz=(exo.velocity_cutoff_hz * s[1]).astype(dtype),
                  lag_s=(exo.lag_s * s[2]).astype(dtype), rate_limit_nm_s=(exo.rate_limit_nm_s * s[3]).astype(dtype),
                  coulomb_nm=(exo.coulomb_nm * s[4]).astype(dtype),
                  viscous_nm_s_rad=(exo.viscous_nm_s_rad * s[5]).astype(dtype))


@jax.custom_jvp
def _round_straight_through(x):
    return jnp.round(x)


@_round_straight_through.defjvp
def _round_straight_through_jvp(primals, tangents):
    return jnp.round(primals[0]), tangents[0]


def quantize(theta_rad, resolution_rad, straight_through: bool = False):
    """The encoder's reading ``q·round(θ/q)`` (rad) of ``theta_rad``; ``q = 0``: ``theta_rad`` unchanged.
    ``straight_through``: the same values, with the derivative of ``round`` taken as 1 (not 0)."""
    safe = jnp.where(resolution_rad > 0, resolution_rad, 1.0)
    rounded = (_round_straight_through if straight_through else jnp.round)(theta_rad / safe)
    return jnp.where(resolution_rad > 0, safe * rounded, theta_rad)


def filter_gain(cutoff_hz, dt_s):
    """``a = 1 - e^{-2π f_c dt}`` of a first-order low-pass at ``cutoff_hz`` sampled every ``dt_s`` (0 Hz: 1)."""
    return jnp.where(cutoff_hz > 0, -jnp.expm1(-2 * jnp.pi * cutoff_hz * dt_s), 1.0)


def velocity_estimate(theta_prev_rad, theta_rad, estimate_prev_rad_s, cutoff_hz, dt_s):
    """The filtered difference ``v + a·((θ - θ_prev)/dt - v)`` in rad/s (see the module docstring)."""
    raw = (theta_rad - theta_prev_rad) / dt_s
    return estimate_prev_rad_s + filter_gain(cutoff_hz, dt_s) * (raw - estimate_prev_rad_s)


def friction_torque_nm(theta_dot_rad_s, device: Device | None):
    """Transmission friction on the joint (N·m): ``-(c·tanh(θ̇/ω_ε) + b_f·θ̇)``; 0 without a device."""
    if device is None:
        return 0.0
    return -(device.coulomb_nm * jnp.tanh(theta_dot_rad_s / COULOMB_SMOOTHING_RAD_S)
             + device.viscous_nm_s_rad * theta_dot_rad_s)


def sense(x, previous: Sensor | None, u, realism, device: Device | None, dt_s) -> Sensor:
    """The sensor's reading of the true state ``x = [θ, θ̇]`` (rad, rad/s).

    Sensor noise from 2 uniforms ``u`` (None: none) as :func:`elbow_jax.env.realism.noisy`; with a
    ``device``, θ then goes through the encoder and θ̇ is the filtered difference of the encoder's
    readings (``previous`` None, at a reset: the true θ̇).
    """
    theta, theta_dot = _realism.noisy(x[0], x[1], u, realism)
    if device is None:
        return Sensor(theta_rad=theta, theta_dot_rad_s=theta_dot)
    straight = realism is not None and realism.exo is not None and realism.exo.straight_through
    theta_m = quantize(theta, device.resolution_rad, straight).astype(x.dtype)
    if previous is None:
        return Sensor(theta_rad=theta_m, theta_dot_rad_s=x[1])
    v = velocity_estimate(previous.theta_rad, theta_m, previous.theta_dot_rad_s, device.velocity_cutoff_hz, dt_s)
    return Sensor(theta_rad=theta_m, theta_dot_rad_s=v.astype(x.dtype))


def episode_device(key, realism, dtype) -> Device | None:
    """The episode's :class:`Device`, drawn from the reset ``key`` (None unless ``realism.exo`` is set)."""
    if realism is None or realism.exo is None:
        return None
    return draw(hash_uniforms(key, N_UNIFORMS, salt=5).astype(dtype), realism.exo, dtype)


def sensed(key, x, previous: Sensor | None, actuator, params) -> Sensor | None:
    """``EnvState.measured`` of the true state ``x`` (:func:`sense`; None without ``params.realism``).

    The noise comes from 2 uniforms of ``key`` (None: no noise); ``previous`` is the last reading (None at a
    reset); the device is ``actuator.device``.
    """
    if params.realism is None:
        return None
    u = hash_uniforms(key, 2, salt=4) if key is not None else None
    device = None if actuator is None else actuator.device
    return sense(x, previous, u, params.realism, device, params.dt)
