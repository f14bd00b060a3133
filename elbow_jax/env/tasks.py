"""Per-episode task distributions: which movement θ_d(t) an episode tracks.

One fixed-shape pytree, :class:`Task`, represents every family, so drawing a
family per episode is arithmetic and one compile covers them all::

    θ_d(t) = start + Σ_k δ_k φ(r_k (t - t0_k)) + A sin(ω t + ϕ) + g · recorded(t + shift)

with φ the minimum-jerk shape ``10s³ - 15s⁴ + 6s⁵`` on ``s ∈ [0, 1]`` and ``r_k = 1/d_k``
the inverse duration (a step, ``H(t - t0_k)`` with θ̇_d = 0, where ``r_k = 0``). A :class:`Task` is itself a
reference (``task(t) -> (θ_d, θ̇_d)``, ``task.acceleration(t)``), so every
controller and :func:`elbow_jax.env.evaluate.rollout` take one as ``EnvParams.reference``.

:class:`TaskDistribution` (``EnvParams.task``; ``None`` keeps the fixed
``EnvParams.reference``) mixes the :data:`FAMILIES` by traced ``weights``:

- ``paper``: hold ``paper_target_rad`` (π/4), the paper's step;
- ``steps``: steps between targets uniform over ``[range_low_rad, range_high_rad]``,
  each held ``step_hold_*_s``;
- ``reaches``: minimum-jerk reaches between uniform targets, durations
  ``reach_duration_*_s`` (0.6-2 s), holds ``reach_hold_*_s`` before each;
  every reach is slowed to peak acceleration ``accel_max_rad_s2``
  (5.77 Δ/d² <= a_max: with the paper's 1 kg·m² arm and ±5 N·m, a 2 rad reach
  in 0.6 s would need ~30 N·m), and sinusoids' amplitudes capped to ``a_max/ω²``;
- ``sinusoids``: offset, amplitude ``sine_amp_*_rad`` and period ``sine_period_*_s``
  (2-10 s) uniform, random phase, inside the range;
- ``submovements`` (recorded-style): overlapping minimum-jerk submovements whose
  onsets follow at ``sub_gap_*`` of the previous duration; ends in order, so θ_d
  stays inside the range (a convex combination of the targets);
- ``recorded``: ``recorded`` (a :class:`~elbow_jax.env.references.Recorded`) shifted by
  up to ``rec_shift_max_s``.

``start_mode`` (traced): 0 the env's ``theta0_*`` ranges (rest at 0 by default),
1 at rest anywhere in the range of motion, 2 on the reference (θ_d(0), θ̇_d(0)).
``max_segments`` (static) bounds the number of steps/reaches per episode; after
the last one θ_d holds.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

import elbow_jax.dynamics as dynamics

FAMILIES = ("paper", "steps", "reaches", "sinusoids", "submovements", "recorded")
START_MODES = ("rest", "range", "reference")


def _one_hot(name: str) -> tuple:
    return tuple(1.0 if f == name else 0.0 for f in FAMILIES)


def _sin_pair(a, b):
    """``(sin a, sin b)`` (:func:`elbow_jax.dynamics.sin`) from one call on the stacked pair: elementwise, so each
    equals its own call bit for bit, with one polynomial in the compiled program instead of two."""
    both = dynamics.sin(jnp.stack(jnp.broadcast_arrays(a, b)))
    return both[0], both[1]


@struct.dataclass
class Task:
    """One episode's reference (shapes: scalars and ``(K,)`` segment arrays); see the module docstring."""

    start: Any = jnp.pi / 4
    seg_t0_s: Any = struct.field(default_factory=lambda: jnp.zeros(1))
    seg_delta_rad: Any = struct.field(default_factory=lambda: jnp.zeros(1))
    seg_rate_1_s: Any = struct.field(default_factory=lambda: jnp.zeros(1))
    sin_amp_rad: Any = 0.0
    sin_omega_rad_s: Any = 0.0
    sin_phase_rad: Any = 0.0
    rec_gain: Any = 0.0
    rec_shift_s: Any = 0.0
    recorded: Any = None  # a Recorded, or None (the env keeps it in EnvParams.task, not per episode)

    def validate(self) -> "Task":
        for name in ("start", "seg_t0_s", "seg_delta_rad", "seg_rate_1_s", "sin_amp_rad", "sin_omega_rad_s",
                     "sin_phase_rad", "rec_gain", "rec_shift_s"):
            dynamics._check_finite(f"Task.{name}", getattr(self, name))
        if np.any(np.asarray(self.seg_rate_1_s) < 0):
            raise ValueError("Task.seg_rate_1_s must be >= 0")
        if self.recorded is not None:
            self.recorded.validate()
        return self

    def evaluate(self, t, recorded=None):
        """``(θ_d, θ̇_d, θ̈_d)`` at time ``t`` (s; scalar), rad, rad/s, rad/s²."""
        t = jnp.asarray(t, jnp.result_type(self.start, float))
        r = self.seg_rate_1_s  # 1/duration; 0: a step (no division in the step's hot loop)
        is_step = r <= 0
        s = jnp.clip((t - self.seg_t0_s) * r, 0.0, 1.0)
        s2 = s * s
        pos = jnp.where(is_step, (t >= self.seg_t0_s).astype(s.dtype), s2 * s * (10 - 15 * s + 6 * s2))
        vel = 30 * s2 * (1 - 2 * s + s2) * r
        acc = s * (60 - 180 * s + 120 * s2) * (r * r)
        arg = self.sin_omega_rad_s * t + self.sin_phase_rad
        # sin(arg) and sin(arg + π/2) as one elementwise polynomial over the pair: the same bits as two calls,
        # one copy of the code in the program (the reference is evaluated in every step and every reset)
        sin, cos = _sin_pair(arg, arg + jnp.pi / 2)
        w = self.sin_omega_rad_s
        theta = self.start + jnp.sum(self.seg_delta_rad * pos) + self.sin_amp_rad * sin
        theta_dot = jnp.sum(self.seg_delta_rad * vel) + self.sin_amp_rad * w * cos
        theta_ddot = jnp.sum(self.seg_delta_rad * acc) - self.sin_amp_rad * w * w * sin
        rec = self.recorded if recorded is None else recorded
        if rec is not None:
            tr = t + self.rec_shift_s
            p, v = rec(tr)
            theta = theta + self.rec_gain * p
            theta_dot = theta_dot + self.rec_gain * v
            theta_ddot = theta_ddot + self.rec_gain * rec.acceleration(tr)
        return theta, theta_dot, theta_ddot

    def __call__(self, t):
        t = jnp.asarray(t)
        if t.ndim:
            out = jax.vmap(self.evaluate)(t.ravel())
            return out[0].reshape(t.shape), out[1].reshape(t.shape)
        return self.evaluate(t)[:2]

    def acceleration(self, t):
        t = jnp.asarray(t)
        if t.ndim:
            return jax.vmap(self.evaluate)(t.ravel())[2].reshape(t.shape)
        return self.evaluate(t)[2]


@struct.dataclass
class TaskDistribution:
    """Per-episode task draws (``EnvParams.task``); every field traced but ``max_segments``. Units in names."""

    weights: Any = struct.field(default_factory=lambda: jnp.asarray(_one_hot("paper")))
    paper_target_rad: float = jnp.pi / 4
    range_low_rad: float = 0.1
    range_high_rad: float = 2.2
    step_hold_low_s: float = 2.0
    step_hold_high_s: float = 4.0
    reach_duration_low_s: float = 0.6
    reach_duration_high_s: float = 2.0
    reach_hold_low_s: float = 0.2
    reach_hold_high_s: float = 1.0
    sine_amp_low_rad: float = 0.2
    sine_amp_high_rad: float = 0.8
    sine_period_low_s: float = 2.0
    sine_period_high_s: float = 10.0
    accel_max_rad_s2: float = 1.0
    sub_gap_low: float = 0.4
    sub_gap_high: float = 1.0
    rec_shift_max_s: float = 0.0
    start_mode: int = 0
    recorded: Any = None
    max_segments: int = struct.field(pytree_node=False, default=8)

    def validate(self) -> "TaskDistribution":
        """Raise ``ValueError`` naming the first bad field; return self."""
        w = _concrete("TaskDistribution.weights", self.weights)
        if w is not None:
            if w.shape[-1:] != (len(FAMILIES),) or np.any(w < 0) or np.any(w.sum(-1) <= 0):
                raise ValueError(f"TaskDistribution.weights must be {len(FAMILIES)} non-negative numbers "
                                 f"(over {FAMILIES}) with a positive sum, got {self.weights!r}")
            if self.recorded is None and np.any(w[..., FAMILIES.index("recorded")] > 0):
                raise ValueError("TaskDistribution.recorded must be set when the 'recorded' weight is > 0")
        for low, high, positive in (("range_low_rad", "range_high_rad", False),
                                    ("step_hold_low_s", "step_hold_high_s", True),
                                    ("reach_duration_low_s", "reach_duration_high_s", True),
                                    ("reach_hold_low_s", "reach_hold_high_s", False),
                                    ("sine_amp_low_rad", "sine_amp_high_rad", False),
                                    ("sine_period_low_s", "sine_period_high_s", True),
                                    ("sub_gap_low", "sub_gap_high", True),
                                    ("accel_max_rad_s2", "accel_max_rad_s2", True)):
            lo = _concrete(f"TaskDistribution.{low}", getattr(self, low))
            hi = _concrete(f"TaskDistribution.{high}", getattr(self, high))
            if lo is None or hi is None:
                continue
            if np.any(lo < 0) or (positive and np.any(lo <= 0)):
                raise ValueError(f"TaskDistribution.{low} must be {'>' if positive else '>='} 0, got {lo}")
            if np.any(lo > hi):
                raise ValueError(f"TaskDistribution.{low} must be <= TaskDistribution.{high}, got {lo} > {hi}")
        dynamics._check_finite("TaskDistribution.paper_target_rad", self.paper_target_rad)
        shift = _concrete("TaskDistribution.rec_shift_max_s", self.rec_shift_max_s)
        if shift is not None and np.any(shift < 0):
            raise ValueError(f"TaskDistribution.rec_shift_max_s must be >= 0, got {shift}")
        mode = _concrete("TaskDistribution.start_mode", self.start_mode)
        if mode is not None and not np.all(np.isin(mode, range(len(START_MODES)))):
            raise ValueError(f"TaskDistribution.start_mode must be 0, 1 or 2 {START_MODES}, got {self.start_mode!r}")
        if not isinstance(self.max_segments, int) or self.max_segments < 1:
            raise ValueError(f"TaskDistribution.max_segments must be an int >= 1, got {self.max_segments!r}")
        if self.recorded is not None:
            self.recorded.validate()
        return self


def _concrete(name: str, value):
    arr = dynamics._as_checkable(name, value)
    if arr is not None and not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return arr


def n_uniforms(dist: TaskDistribution) -> int:
    """How many uniforms :func:`draw` consumes."""
    return 3 * dist.max_segments + 9


def _lerp(u, low, high):
    return low + u * (high - low)


def draw(u, dist: TaskDistribution) -> tuple[Task, jax.Array, jax.Array]:
    """``(task, family_index, u_start)`` from ``u`` (``(n_uniforms(dist),)`` uniforms in [0, 1)).

    ``u_start`` (2 uniforms) is left for the start state. Jittable; the family
    comes from ``u[0]`` and the normalised ``weights``.
    """
    k = dist.max_segments
    u_fam, u_tgt, u_dur, u_hold = u[0], u[1:k + 2], u[k + 2:2 * k + 2], u[2 * k + 2:3 * k + 2]
    u_sin, u_shift, u_start = u[3 * k + 2:3 * k + 6], u[3 * k + 6], u[3 * k + 7:3 * k + 9]
    w = jnp.asarray(dist.weights, u.dtype)
    total, acc, bounds = jnp.sum(w), jnp.zeros((), u.dtype), []
    for i in range(len(FAMILIES) - 1):  # the cumulative weights, summed in order (weights only: once, not per env)
        acc = acc + w[i]
        bounds.append(acc)
    # fam = how many cumulative weights u_fam·total reaches: one compare and one integer sum (XLA copies a cheap
    # chain into every fusion that reads it; this pick was ~20 ops x ~15 fusions per reset).
    fam = jnp.sum((u_fam * total >= jnp.stack(bounds)).astype(jnp.int32))
    # Families whose weight is zero are never drawn, even at a cumulative boundary (w[fam] > 0 as a reduce too).
    drawable = jnp.any((fam == jnp.arange(len(FAMILIES))) & (w > 0))
    fam = jnp.where(drawable, fam, jnp.argmax(w))
    is_ = {name: fam == i for i, name in enumerate(FAMILIES)}

    targets = _lerp(u_tgt, dist.range_low_rad, dist.range_high_rad)  # (K + 1,)
    delta = targets[1:] - targets[:-1]
    # Minimum-jerk peak acceleration is (10/√3) Δ/d²: slow each reach to at most accel_max.
    d_min = jnp.sqrt(10.0 / np.sqrt(3.0) * jnp.abs(delta) / dist.accel_max_rad_s2)
    dur = jnp.maximum(_lerp(u_dur, dist.reach_duration_low_s, dist.reach_duration_high_s), d_min)
    step_hold = _lerp(u_hold, dist.step_hold_low_s, dist.step_hold_high_s)
    reach_hold = _lerp(u_hold, dist.reach_hold_low_s, dist.reach_hold_high_s)
    gap_frac = _lerp(u_hold, dist.sub_gap_low, dist.sub_gap_high)
    # Unrolled over the K segments (a scan or cumsum here would be a loop in every env step).
    # steps: each target held step_hold; reaches: a hold, then a reach of dur;
    # submovements: onsets a fraction of the previous duration apart, ends kept in order.
    step_t0, reach_t0, sub_t0, sub_dur = [], [], [], []
    t_step = t_reach = jnp.zeros((), u.dtype)
    t_sub, d_prev = reach_hold[0], dur[0]
    for i in range(k):
        t_step = t_step + step_hold[i]
        t_reach = t_reach + reach_hold[i]
        step_t0.append(t_step)
        reach_t0.append(t_reach)
        t_reach = t_reach + dur[i]
        if i > 0:
            t_sub = t_sub + gap_frac[i] * d_prev
            d_prev = jnp.maximum(dur[i], d_prev - gap_frac[i] * d_prev)
        sub_t0.append(t_sub)
        sub_dur.append(d_prev)
    step_t0, reach_t0, sub_t0, sub_dur = (jnp.stack(v) for v in (step_t0, reach_t0, sub_t0, sub_dur))
    moving = is_["steps"] | is_["reaches"] | is_["submovements"]
    seg_delta = jnp.where(moving, delta, 0.0)
    seg_t0 = jnp.where(is_["steps"], step_t0, jnp.where(is_["reaches"], reach_t0, sub_t0))
    seg_dur = jnp.where(is_["reaches"], dur, jnp.where(is_["submovements"], sub_dur, jnp.inf))  # inf: a step

    half_range = 0.5 * (dist.range_high_rad - dist.range_low_rad)
    period = _lerp(u_sin[2], dist.sine_period_low_s, dist.sine_period_high_s)
    cap = jnp.minimum(half_range, dist.accel_max_rad_s2 * (period / (2 * jnp.pi)) ** 2)
    amp = jnp.minimum(_lerp(u_sin[0], dist.sine_amp_low_rad, dist.sine_amp_high_rad), cap)
    offset = _lerp(u_sin[1], dist.range_low_rad + amp, dist.range_high_rad - amp)
    phase = 2 * jnp.pi * u_sin[3]

    start = jnp.where(is_["paper"], jnp.asarray(dist.paper_target_rad, u.dtype),
                      jnp.where(is_["sinusoids"], offset, jnp.where(is_["recorded"], 0.0, targets[0])))
    sine = is_["sinusoids"]
    task = Task(start=start, seg_t0_s=seg_t0, seg_delta_rad=seg_delta, seg_rate_1_s=1.0 / seg_dur,
                sin_amp_rad=jnp.where(sine, amp, 0.0), sin_omega_rad_s=jnp.where(sine, 2 * jnp.pi / period, 0.0),
                sin_phase_rad=jnp.where(sine, phase, 0.0),
                rec_gain=is_["recorded"].astype(u.dtype), rec_shift_s=u_shift * dist.rec_shift_max_s)
    return task, fam, u_start


def start_state(task: Task, dist: TaskDistribution, u_start, x_rest, recorded=None):
    """Initial ``[θ, θ̇]``: ``x_rest`` (mode 0), at rest in the range (1), on the reference (2)."""
    theta_d, theta_d_dot, _ = task.evaluate(jnp.zeros((), u_start.dtype), recorded)
    in_range = _lerp(u_start[0], dist.range_low_rad, dist.range_high_rad)
    mode = dist.start_mode
    theta = jnp.where(mode == 0, x_rest[0], jnp.where(mode == 1, in_range, theta_d))
    theta_dot = jnp.where(mode == 0, x_rest[1], jnp.where(mode == 1, 0.0, theta_d_dot))
    return jnp.stack([theta, theta_dot]).astype(x_rest.dtype)


# --------------------------------------------------------------------------- presets

def family(name: str, **overrides) -> TaskDistribution:
    """Only ``name`` (one of :data:`FAMILIES`), or ``"mixed"`` (every family but ``recorded``, equal weights).

    Default start: at rest (mode 0) for ``paper``, anywhere in the range at rest
    (1) for ``steps`` and ``mixed``, on the reference (2) for the moving families.
    """
    if name == "mixed":
        weights = tuple(0.0 if f == "recorded" else 1.0 for f in FAMILIES)
        start = 1
    elif name in FAMILIES:
        weights = _one_hot(name)
        start = {"paper": 0, "steps": 1}.get(name, 2)
    else:
        raise ValueError(f"task must be one of {FAMILIES + ('mixed',)}, got {name!r}")
    kwargs = {"weights": jnp.asarray(weights), "start_mode": start, **overrides}
    return TaskDistribution(**kwargs).validate()
