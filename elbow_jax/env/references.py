"""Desired elbow trajectories θ_d(t) as pytrees.

Each reference is called at time ``t`` (s) and returns ``(theta_d, theta_d_dot)``
in rad and rad/s; ``acceleration(t)`` gives θ̈_d in rad/s² for model-based
controllers. All fields are pytree leaves, so a batch of references of one type
is one pytree and vmaps over its parameters.
"""

from __future__ import annotations

import jax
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


@struct.dataclass
class Recorded:
    """A recorded movement: knots ``angles_rad`` at increasing ``times_s``, cubic Hermite in between.

    Tangents are Catmull-Rom's (centred differences over non-uniform knots), zero at
    the first and last knot, so θ_d is C¹ and holds the end angles (at rest)
    outside ``[times_s[0], times_s[-1]]``; θ̈_d is piecewise linear.
    """

    times_s: jax.Array = struct.field(default_factory=lambda: jnp.asarray([0.0, 1.0]))
    angles_rad: jax.Array = struct.field(default_factory=lambda: jnp.asarray([0.0, 0.0]))

    def validate(self) -> "Recorded":
        """Raise ``ValueError`` naming the bad field (times strictly increasing, >= 2 knots); return self."""
        _check("Recorded.times_s", self.times_s)
        _check("Recorded.angles_rad", self.angles_rad)
        t, a = np.asarray(self.times_s, float), np.asarray(self.angles_rad, float)
        if t.ndim < 1 or t.shape[-1] < 2 or t.shape != a.shape:
            raise ValueError(f"Recorded.times_s and Recorded.angles_rad must be 1-D of one length >= 2, "
                             f"got shapes {t.shape} and {a.shape}")
        if not np.all(np.diff(t, axis=-1) > 0):
            raise ValueError("Recorded.times_s must be strictly increasing")
        return self

    @classmethod
    def from_csv(cls, path) -> "Recorded":
        """Read a CSV of ``time (s), angle (rad)`` rows (a non-numeric header line is skipped)."""
        try:
            rows = np.genfromtxt(path, delimiter=",", dtype=float, invalid_raise=True)
        except (OSError, ValueError) as err:
            raise ValueError(f"Recorded CSV {str(path)!r} is unreadable: {err}") from None
        rows = np.atleast_2d(rows)
        if rows.size and np.all(np.isnan(rows[0])):
            rows = rows[1:]
        if rows.ndim != 2 or rows.shape[1] < 2 or rows.shape[0] < 2:
            raise ValueError(f"Recorded CSV {str(path)!r} needs >= 2 rows of 'time_s,angle_rad'")
        return cls(times_s=jnp.asarray(rows[:, 0]), angles_rad=jnp.asarray(rows[:, 1])).validate()

    def _tangents(self):
        t, p = jnp.asarray(self.times_s), jnp.asarray(self.angles_rad)
        inner = (p[2:] - p[:-2]) / (t[2:] - t[:-2])
        zero = jnp.zeros_like(p[:1])
        return jnp.concatenate([zero, inner, zero])

    def _segment(self, t):
        """Index, span h, local s in [0, 1], knots p0, p1 and tangents m0, m1 of the segment holding t."""
        times, p = jnp.asarray(self.times_s), jnp.asarray(self.angles_rad)
        m = self._tangents()
        t = jnp.clip(jnp.asarray(t, dtype=p.dtype), times[0], times[-1])
        i = jnp.clip(jnp.searchsorted(times, t, side="right") - 1, 0, times.shape[0] - 2)
        h = times[i + 1] - times[i]
        s = (t - times[i]) / h
        return h, s, p[i], p[i + 1], m[i] * h, m[i + 1] * h

    def __call__(self, t):
        h, s, p0, p1, m0, m1 = self._segment(t)
        s2, s3 = s * s, s * s * s
        pos = (2 * s3 - 3 * s2 + 1) * p0 + (s3 - 2 * s2 + s) * m0 + (-2 * s3 + 3 * s2) * p1 + (s3 - s2) * m1
        vel = ((6 * s2 - 6 * s) * p0 + (3 * s2 - 4 * s + 1) * m0 + (-6 * s2 + 6 * s) * p1 + (3 * s2 - 2 * s) * m1) / h
        return pos, vel

    def acceleration(self, t):
        h, s, p0, p1, m0, m1 = self._segment(t)
        times = jnp.asarray(self.times_s)
        inside = (jnp.asarray(t) > times[0]) & (jnp.asarray(t) < times[-1])
        acc = ((12 * s - 6) * p0 + (6 * s - 4) * m0 + (-12 * s + 6) * p1 + (6 * s - 2) * m1) / h**2
        return jnp.where(inside, acc, 0.0)
