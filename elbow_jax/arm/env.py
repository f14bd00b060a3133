"""Reaching with the two-link arm: the MDP with the gymnax 1.x interface.

Observation ``[q1, q2, q̇1, q̇2, e1, e2, q1*, q2*]`` (rad, rad/s): angles, velocities,
the joint-space error ``e = q - q_d(t)`` and the episode's joint-space target ``q*``.
Reward ``-α ‖e‖² - β ‖τ‖²``; an episode ends only by truncation at the horizon.

Tasks (``ArmEnvParams.task``, a traced int; ``-1`` draws one per episode):

- ``0`` joint reach: ``q*`` uniform in ``[target_low, target_high]`` (rad), ``q_d = q*``;
- ``1`` hand reach: a hand point uniform in distance (a fraction of the reach l1 + l2)
  and direction (rad from straight down) in the sagittal plane, ``q_d = q* = IK(point)``
  (elbow flexed);
- ``2`` minimum-jerk hand path: the hand goes from its start to such a point along the
  straight minimum-jerk path over ``move_time`` s (then holds); ``q_d(t) = IK(hand_d(t))``.

Subjects: with ``random_subject`` the segment masses, lengths and inertias come from a
body mass and height drawn per episode (:mod:`elbow_jax.dynamics.anthropometry`); the other fields
(damping, stiffness, gravity, joint range) stay those of ``physics``.

Actions: ``ArmEnv(continuous=True)`` takes the two torques (N·m, clipped to
``±torque_max``, NaN -> 0). Discrete: ``levels_per_joint`` evenly spaced levels per joint
and the product set (index ``a = i·L + j``: shoulder level ``i``, elbow level ``j``),
``n_levels`` (traced, per joint) of them in use, the rest masked. A flat product keeps
the learners' one-head Q-network with masking unchanged (25 actions at L = 5); a
branching head would scale better for many levels but needs a different network.

Torque limits: 30 N·m shoulder, 15 N·m elbow. The static gravity load of a straight
horizontal arm is 11 N·m (shoulder) and 2.8 N·m (elbow) for the 75 kg, 1.75 m default and
16 and 4.2 N·m for the heaviest drawn subject, so both joints can lift and accelerate
every subject; both stay below adult voluntary maxima (tens of N·m) and within what
upper-limb rehabilitation exoskeletons deliver.

Timing follows :mod:`elbow_jax.env`: the error, observation and reward of a step are
those of the state reached after it, at time ``(time + 1)·dt``.
"""

from __future__ import annotations

import numpy as np
import jax
import jax.numpy as jnp
from flax import struct

import elbow_jax.dynamics as dynamics
import elbow_jax.dynamics.anthropometry as anthropometry
import elbow_jax.arm.model as arm
from elbow_jax.arm.model import ArmParams
from elbow_jax.env import Box, Discrete, _spaces_module, uniform_from_key

TASKS = ("joint", "hand", "min_jerk")
OBS_DIM = 8


@struct.dataclass
class ArmEnvState:
    """One episode, every vector a tuple of scalars (contiguous per component under vmap).

    ``xs = (q1, q2, q̇1, q̇2)`` (rad, rad/s; :attr:`x` stacks it), step counter ``time``,
    joint target ``target`` (rad), hand start and goal (m), ``subject`` (body mass kg,
    height m) and ``task``.
    """

    xs: tuple
    time: jax.Array
    target: tuple
    hand_start: tuple
    hand_goal: tuple
    subject: tuple
    task: jax.Array

    @property
    def x(self):
        """``[q1, q2, q̇1, q̇2]`` as an array ``(..., 4)``."""
        return jnp.stack(self.xs, -1)


@struct.dataclass
class ArmEnvParams:
    """Everything that defines one arm MDP; every leaf may differ per env under vmap.

    Attributes:
      physics: the arm, :class:`~elbow_jax.arm.model.ArmParams` (its joint range too).
      dt: control period, s. torque_max: (shoulder, elbow) bounds, N·m.
      n_levels: (shoulder, elbow) discrete levels in use, each in [2, levels_per_joint].
      alpha, beta: reward weights on ‖e‖² (1/rad²) and ‖τ‖² (1/(N·m)²).
      max_steps_in_episode: horizon in steps (truncation, never terminal).
      task: 0 joint, 1 hand, 2 minimum-jerk hand path, -1 one drawn per episode.
      target_low, target_high: joint-target range (q1, q2) in rad (task 0).
      reach_low, reach_high: hand-target distance from the shoulder, fraction of l1 + l2.
      direction_low, direction_high: hand-target direction, rad from straight down.
      move_time: duration of the minimum-jerk path, s.
      q0_low, q0_high: initial angles (uniform, rad); the arm starts at rest.
      random_subject: draw body mass and height per episode from the ranges (kg, m).
      use_joint_limits: inelastic stops at the range of ``physics``.
      levels_per_joint: static width of each joint's level set. integrator: static.
    """

    physics: ArmParams = ArmParams()
    dt: float = 0.01
    torque_max: tuple = (30.0, 15.0)
    n_levels: tuple = (5, 5)
    alpha: float = 1.0
    beta: float = 1e-4
    max_steps_in_episode: int = 200
    task: int = 0
    target_low: tuple = (0.0, 0.2)
    target_high: tuple = (np.pi / 2, 2.0)
    reach_low: float = 0.5
    reach_high: float = 0.95
    direction_low: float = 0.0
    direction_high: float = np.pi / 2
    move_time: float = 1.0
    q0_low: tuple = (0.0, 0.1)
    q0_high: tuple = (0.0, 0.1)
    random_subject: bool = False
    body_mass_range: tuple = anthropometry.BODY_MASS_RANGE_KG
    height_range: tuple = anthropometry.HEIGHT_RANGE_M
    use_joint_limits: bool = False
    levels_per_joint: int = struct.field(pytree_node=False, default=5)
    integrator: str = struct.field(pytree_node=False, default="rk4")

    def validate(self) -> "ArmEnvParams":
        """Raise ``ValueError`` naming the first invalid field; return self."""
        self.physics.validate()
        for name in ("dt", "torque_max", "max_steps_in_episode", "move_time", "reach_high",
                     "body_mass_range", "height_range"):
            dynamics._check_positive(f"ArmEnvParams.{name}", getattr(self, name))
        for name in ("alpha", "beta", "reach_low"):
            arm._check_nonnegative(f"ArmEnvParams.{name}", getattr(self, name))
        for name in ("target_low", "target_high", "direction_low", "direction_high", "q0_low", "q0_high"):
            dynamics._check_finite(f"ArmEnvParams.{name}", getattr(self, name))
        for low, high in (("target_low", "target_high"), ("reach_low", "reach_high"),
                          ("direction_low", "direction_high"), ("q0_low", "q0_high")):
            if np.any(np.asarray(getattr(self, low)) > np.asarray(getattr(self, high))):
                raise ValueError(f"ArmEnvParams.{low} must be <= ArmEnvParams.{high}")
        if np.any(np.asarray(self.reach_high) > 1):
            raise ValueError("ArmEnvParams.reach_high must be <= 1 (a fraction of the reach)")
        for name in ("body_mass_range", "height_range"):
            lo, hi = getattr(self, name)
            if np.any(np.asarray(lo) > np.asarray(hi)):
                raise ValueError(f"ArmEnvParams.{name} must be (low, high) with low <= high")
        if not isinstance(self.levels_per_joint, int) or self.levels_per_joint < 2:
            raise ValueError(f"ArmEnvParams.levels_per_joint must be an int >= 2, got {self.levels_per_joint!r}")
        n = np.asarray(self.n_levels)
        if np.any(n != np.round(n)) or np.any(n < 2) or np.any(n > self.levels_per_joint):
            raise ValueError(f"ArmEnvParams.n_levels must be integers in [2, {self.levels_per_joint}], "
                             f"got {self.n_levels!r}")
        if np.any(~np.isin(np.asarray(self.task), (-1, 0, 1, 2))):
            raise ValueError(f"ArmEnvParams.task must be -1, 0, 1 or 2, got {self.task!r}")
        if self.integrator not in dynamics.INTEGRATORS:
            raise ValueError(f"ArmEnvParams.integrator must be one of {dynamics.INTEGRATORS}")
        return self


def _pair(v, dtype=None):
    return jnp.stack(jnp.broadcast_arrays(*(jnp.asarray(a, dtype) for a in v)), -1) if isinstance(v, tuple) \
        else jnp.asarray(v, dtype)


def _static(value):
    """``value`` as a NumPy array when concrete, ``None`` when traced."""
    return None if isinstance(value, jax.core.Tracer) else np.asarray(value)


def _may_be(value, *codes) -> bool:
    """False only if ``value`` is concrete and none of ``codes``: lets a concrete task or flag
    skip work (inverse kinematics is ~50 ns per env on XLA:CPU, half the whole step)."""
    v = _static(value)
    return v is None or bool(np.any(np.isin(v, codes)))


def physics_of(subject, params: ArmEnvParams) -> ArmParams:
    """The arm of this episode: ``params.physics``, with the segments of ``subject``
    (``[body mass kg, height m]``) when ``random_subject`` is set."""
    p, on = params.physics, params.random_subject
    if not _may_be(on, True):
        return p
    ua = anthropometry.upper_arm(subject[0], subject[1])
    fh = anthropometry.forearm_hand(subject[0], subject[1])
    pick = lambda drawn, fixed: jnp.where(on, drawn, fixed)
    return p.replace(m1=pick(ua.mass_kg, p.m1), l1=pick(ua.length_m, p.l1), lc1=pick(ua.com_m, p.lc1),
                     I1=pick(ua.inertia_com_kgm2, p.I1), m2=pick(fh.mass_kg, p.m2), l2=pick(fh.length_m, p.l2),
                     lc2=pick(fh.com_m, p.lc2), I2=pick(fh.inertia_com_kgm2, p.I2))


def min_jerk(s):
    """Minimum-jerk profile 10 s³ - 15 s⁴ + 6 s⁵ of the phase ``s`` (clipped to [0, 1])."""
    s = jnp.clip(s, 0.0, 1.0)
    return s**3 * (10.0 + s * (-15.0 + 6.0 * s))


def reference(state: ArmEnvState, time, physics: ArmParams, params: ArmEnvParams):
    """Desired angles ``(q1_d, q2_d)`` (rad, a tuple) at step ``time``."""
    if not _may_be(params.task, 2, -1):  # a concrete reach task holds the target
        return state.target
    phase = min_jerk(time * params.dt / params.move_time)
    hand_d = jnp.stack([s + phase * (g - s) for s, g in zip(state.hand_start, state.hand_goal)])
    path = arm.inverse_kinematics(hand_d, physics)
    return tuple(jnp.where(state.task == 2, path[i], state.target[i]) for i in range(2))


def _obs(xs, e, target):
    return jnp.stack([*xs, *e, *target])


_DRAWS = ({"subject": 0, "task": 2, "hand": 3, "joint": 5, "q0": 7},
          {"subject": 2, "task": 1, "hand": 2, "joint": 2, "q0": 2})


class ArmEnv:
    """gymnax-style reaching environment for the two-link arm.

    Learners use only: ``continuous``, ``action_dim`` (2), ``obs_shape`` ((8,)),
    ``num_actions`` (``levels_per_joint²``), :meth:`valid_action_mask`,
    :meth:`action_to_torque`, :meth:`torque_bounds` and the gymnax methods.
    """

    def __init__(self, levels_per_joint: int = 5, continuous: bool = False):
        self.levels_per_joint = int(levels_per_joint)
        self.continuous = bool(continuous)
        self.obs_shape = (OBS_DIM,)
        self.action_dim = 2

    @property
    def name(self) -> str:
        return "ArmReaching-v0"

    @property
    def num_actions(self) -> int:
        return self.levels_per_joint**2

    @property
    def default_params(self) -> ArmEnvParams:
        L = self.levels_per_joint
        return ArmEnvParams(levels_per_joint=L, n_levels=(L, L))

    def torque_bounds(self, params: ArmEnvParams):
        """``(low, high)`` torque bounds in N·m, each ``(2,)``."""
        high = _pair(params.torque_max, jnp.result_type(float))
        return -high, high

    def valid_action_mask(self, params: ArmEnvParams):
        """``(num_actions,)`` booleans: True where both joints' levels are in use."""
        idx = jnp.arange(self.num_actions)
        n = _pair(params.n_levels)
        return (idx // self.levels_per_joint < n[0]) & (idx % self.levels_per_joint < n[1])

    def action_to_torque(self, action, params: ArmEnvParams):
        """Applied torques (N·m, ``(2,)``) of ``action`` in this env's action mode."""
        low, high = self.torque_bounds(params)
        if self.continuous:
            a = jnp.reshape(jnp.asarray(action, high.dtype), (2,))
            return jnp.where(jnp.isnan(a), 0.0, jnp.clip(a, low, high))
        a = jnp.asarray(action)
        n = _pair(params.n_levels)
        levels = jnp.stack([a // self.levels_per_joint, a % self.levels_per_joint], -1)
        levels = jnp.clip(levels, 0, n - 1)
        return high * (2.0 * levels / (n - 1) - 1.0)

    def observation(self, state: ArmEnvState, params: ArmEnvParams):
        """``[q, q̇, e, q*]``, ``(8,)``."""
        qd = reference(state, state.time, physics_of(state.subject, params), params)
        return _obs(state.xs, (state.xs[0] - qd[0], state.xs[1] - qd[1]), state.target)

    def step_torque(self, key, state: ArmEnvState, tau, params: ArmEnvParams):
        """One transition under torques ``tau`` (N·m, clipped to the bounds), no auto-reset.

        Returns ``(obs, state, reward, terminated, info)``; ``info``: ``torque`` (2,),
        ``error`` (2,, rad).
        """
        del key
        low, high = self.torque_bounds(params)
        tau = jnp.clip(tau, low, high)
        physics = physics_of(state.subject, params)
        xs = arm.step_split(state.xs, (tau[0], tau[1]), physics, params.dt, params.integrator)
        limited = arm.apply_joint_limits_split(xs, physics)
        xs = tuple(jnp.where(params.use_joint_limits, a, b) for a, b in zip(limited, xs))
        time = state.time + 1
        qd = reference(state, time, physics, params)
        e = (xs[0] - qd[0], xs[1] - qd[1])
        reward = -params.alpha * (e[0] ** 2 + e[1] ** 2) - params.beta * jnp.sum(tau**2)
        state = state.replace(xs=xs, time=time)
        info = {"torque": tau, "error": jnp.stack(e)}
        return _obs(xs, e, state.target), state, reward, jnp.array(False), info

    def step_env(self, key, state: ArmEnvState, action, params: ArmEnvParams):
        """One transition under ``action`` (index, or torques when continuous), no auto-reset."""
        return self.step_torque(key, state, self.action_to_torque(action, params), params)

    def reset_env(self, key, params: ArmEnvParams):
        """Draw the subject, task, target and initial angles from ``key`` (hash draws).

        Draws what the params can use: with a concrete task or ``random_subject=False``
        the unused draws and kinematics are skipped (``subject`` is then (0, 0)).
        """
        dtype = jnp.result_type(float)
        needs = {"subject": _may_be(params.random_subject, True), "task": _may_be(params.task, -1),
                 "hand": _may_be(params.task, 1, 2, -1), "joint": _may_be(params.task, 0, -1)}
        # A fixed layout, so traced and concrete params give the same episode for a key.
        offsets, sizes = _DRAWS
        u = uniform_from_key(key, (9,), dtype)
        draw = lambda k, lo, hi: lo + u[offsets[k]:offsets[k] + sizes[k]] * (hi - lo)
        zero, zeros = jnp.zeros((), dtype), jnp.zeros(2, dtype)

        subject = zeros
        if needs["subject"]:
            (m_lo, h_lo), (m_hi, h_hi) = zip(params.body_mass_range, params.height_range)
            subject = draw("subject", _pair((m_lo, h_lo), dtype), _pair((m_hi, h_hi), dtype))
        physics = physics_of(subject, params)
        task = jnp.asarray(params.task, jnp.int32)
        if needs["task"]:
            task = jnp.where(task < 0, jnp.minimum((u[offsets["task"]] * 3).astype(jnp.int32), 2), task)
        q0 = draw("q0", _pair(params.q0_low, dtype), _pair(params.q0_high, dtype))
        target = hand_start = hand_goal = zeros
        if needs["joint"]:
            target = draw("joint", _pair(params.target_low, dtype), _pair(params.target_high, dtype))
        if needs["hand"]:
            radius_dir = draw("hand", jnp.stack([params.reach_low, params.direction_low]).astype(dtype),
                              jnp.stack([params.reach_high, params.direction_high]).astype(dtype))
            radius = radius_dir[0] * (physics.l1 + physics.l2)
            hand_goal = radius * jnp.stack([jnp.sin(radius_dir[1]), -jnp.cos(radius_dir[1])])
            target = jnp.where(task == 0, target, arm.inverse_kinematics(hand_goal, physics))
            hand_start = arm.forward_kinematics(q0, physics)[1]
        state = ArmEnvState(xs=(q0[0], q0[1], zero, zero), time=jnp.zeros((), jnp.int32),
                            target=(target[0], target[1]), hand_start=(hand_start[0], hand_start[1]),
                            hand_goal=(hand_goal[0], hand_goal[1]), subject=(subject[0], subject[1]),
                            task=task)
        return self.observation(state, params), state

    def is_truncated(self, state: ArmEnvState, params: ArmEnvParams):
        return state.time >= params.max_steps_in_episode

    def step(self, key, state: ArmEnvState, action, params: ArmEnvParams | None = None):
        """gymnax 1.x step with auto-reset: ``(obs, state, reward, terminated, truncated, info)``;
        ``info["final_observation"]`` is the last observation of an ended episode."""
        params = self.default_params if params is None else params
        obs_st, state_st, reward, terminated, info = self.step_env(key, state, action, params)
        truncated = self.is_truncated(state_st, params)
        done = terminated | truncated
        obs_re, state_re = self.reset_env(key, params)
        # Every state leaf is a scalar per env; one select of the stacked obs (a per-entry
        # select, as elbow_jax.env does, ran 3x slower here).
        state = jax.tree.map(lambda r, s: jax.lax.select(done, r, s), state_re, state_st)
        obs = jnp.where(done, obs_re, obs_st)
        info = {**info, "terminated": terminated, "truncated": truncated, "final_observation": obs_st}
        return obs, state, reward, terminated, truncated, info

    def reset(self, key, params: ArmEnvParams | None = None):
        """gymnax 1.x reset: ``(obs, state)``."""
        return self.reset_env(key, self.default_params if params is None else params)

    def action_space(self, params: ArmEnvParams | None = None):
        """Discrete: ``levels_per_joint²`` indices (see :meth:`valid_action_mask`);
        continuous: ``Box`` over ±torque_max (N·m), shape (2,)."""
        spaces = _spaces_module()
        if self.continuous:
            high = np.asarray((params or self.default_params).torque_max, np.float32)
            return spaces.Box(-high, high, (2,), jnp.float32)
        return spaces.Discrete(self.num_actions)

    def observation_space(self, params: ArmEnvParams | None = None):
        """Unbounded ``[q, q̇, e, q*]``, shape (8,)."""
        return _spaces_module().Box(-jnp.inf, jnp.inf, self.obs_shape, jnp.float32)


__all__ = ["ArmEnv", "ArmEnvParams", "ArmEnvState", "TASKS", "physics_of", "min_jerk", "reference",
           "Box", "Discrete"]
