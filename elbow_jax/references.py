"""Desired elbow trajectories θ_d(t) as pytrees.

Each reference is called at time ``t`` (s) and returns ``(theta_d, theta_d_dot)``
in rad and rad/s; ``acceleration(t)`` gives θ̈_d in rad/s² for model-based
controllers. All fields are pytree leaves, so a batch of references of one type
is one pytree and vmaps over its parameters.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from flax import struct


def _check(name: str, value, positive: bool = False) -> None:
    """Raise ``ValueError`` naming ``name`` unless ``value`` is finite (and > 0)."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be a number, got {value!r}") from err
    if not np.all(np.isfinite(arr)) or (positive and not np.all(arr > 0)):
        raise ValueError(f"{name} must be {'positive and ' if positive else ''}finite, got {value!r}")


@struct.dataclass
class Constant:
    """Hold ``theta`` (rad); the paper's task with the default π/4."""

    theta: float = jnp.pi / 4

    def validate(self) -> "Constant":
        """Raise ``ValueError`` naming a non-finite field; return self."""
        _check("Constant.theta", self.theta)
        return self

    def __call__(self, t):
        zero = jnp.zeros_like(jnp.asarray(t, dtype=float))
        return zero + self.theta, zero

    def acceleration(self, t):
        return jnp.zeros_like(jnp.asarray(t, dtype=float))


@struct.dataclass
class Sinusoid:
    """Flexion-extension cycles: ``offset + amplitude * sin(2π t / period)`` (rad, rad, s)."""

    offset: float = 1.0
    amplitude: float = 0.6
    period: float = 4.0

    def validate(self) -> "Sinusoid":
        """Raise ``ValueError`` naming the bad field (period must be > 0); return self."""
        _check("Sinusoid.offset", self.offset)
        _check("Sinusoid.amplitude", self.amplitude)
        _check("Sinusoid.period", self.period, positive=True)
        return self

    def _omega(self):
        return 2.0 * jnp.pi / self.period

    def __call__(self, t):
        w = self._omega()
        return self.offset + self.amplitude * jnp.sin(w * t), self.amplitude * w * jnp.cos(w * t)

    def acceleration(self, t):
        w = self._omega()
        return -self.amplitude * w**2 * jnp.sin(w * t)


@struct.dataclass
class MinimumJerk:
    """Minimum-jerk reach from ``start`` to ``goal`` (rad) in ``duration`` s, then hold.

    θ_d = start + (goal - start)·(10s³ - 15s⁴ + 6s⁵) with s = clip(t / duration, 0, 1).
    """

    start: float = 0.0
    goal: float = jnp.pi / 4
    duration: float = 2.0

    def validate(self) -> "MinimumJerk":
        """Raise ``ValueError`` naming the bad field (duration must be > 0); return self."""
        _check("MinimumJerk.start", self.start)
        _check("MinimumJerk.goal", self.goal)
        _check("MinimumJerk.duration", self.duration, positive=True)
        return self

    def _s(self, t):
        return jnp.clip(t / self.duration, 0.0, 1.0)

    def __call__(self, t):
        s = self._s(t)
        span = self.goal - self.start
        pos = self.start + span * (10 * s**3 - 15 * s**4 + 6 * s**5)
        vel = span * (30 * s**2 - 60 * s**3 + 30 * s**4) / self.duration
        return pos, vel

    def acceleration(self, t):
        s = self._s(t)
        return (self.goal - self.start) * (60 * s - 180 * s**2 + 120 * s**3) / self.duration**2
