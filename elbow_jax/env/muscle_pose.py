"""MyoSuite's elbow pose task (``myoElbowPose1D6MRandom-v0``) on the JAX muscle elbow (issue 21, item 7).

gymnax 1.x interface as :class:`~elbow_jax.env.elbow.ElbowEnv` (pure ``reset_env``/``step_env``, params and
state flax dataclasses, ``step`` with auto-reset), continuous actions only. The task is MyoSuite 3.0's
(``myosuite/envs/myo/tasks/basic/__init__.py`` registers it on ``arm/pose.py``'s ``PoseEnvV0``, rewards from
``terms/base_reward.py::pose_reward``, success from ``utils/path_utils.py::evaluate_success``):

- model: ``myoelbow_1dof6muscles.xml`` (MuJoCo timestep 2 ms, ``frame_skip`` 10: a 20 ms control period);
  here the six-muscle elbow of :mod:`elbow_jax.muscles` with MuJoCo's curves, activation dynamics, inertia
  (armature included), damping, gravity and tabulated muscle-tendon lengths read from that file
  (:func:`elbow_jax.muscles.mujoco_model.jax_params`), or arm26's DeGroote-Fregly muscles;
- reset: target θ* ~ U(0, 2.27) rad, then θ₀ ~ U(joint range 0, 2.26893) rad, θ̇₀ = 0, activations 0;
- action: six values in [-1, 1] (``normalize_act``), excitation u = 1 / (1 + exp(-5 (a - 0.5))), in MyoSuite's
  actuator order :data:`ACTION_ORDER` (triceps first);
- observation: ``[θ, θ̇·dt, θ* − θ, a_1..a_6]`` (activations in :data:`ACTION_ORDER`) (``qpos``, ``qvel`` times the control period, ``pose_err``,
  ``act``; MyoSuite appends ``act`` to the default keys when the model has activations);
- reward, on the state after the step, d = |θ* − θ|:
  ``−1·d + 4·([d < thd] + [d < 1.5 thd]) − 50·[d > 2π] − 1·‖a‖₂ / 6`` with thd = 0.175 rad;
  ``solved`` = d < thd; the episode terminates when d > 2π and is truncated at 100 steps;
- success of an episode: solved on more than 5 of its steps (:func:`episode_success`).

Differences, stated: by default RK4 in ``n_substeps`` (4, 5 ms) where MuJoCo takes ten 2 ms steps of its Euler
integrator (``MusclePoseEnv(integrator="euler")`` integrates as MuJoCo does: :func:`integrate`); the
joint limits follow MuJoCo's soft-constraint formulas for one active scalar constraint
(:func:`limited_acceleration`, the model's ``solref`` and ``solimp``) without its solver; no contacts (the
model's geoms have ``conaffinity`` 0, so MuJoCo has none either). The excitations are clamped to the model's
``ctrlrange`` [0.001, 1] (:data:`CTRL_RANGE`) as MuJoCo clamps ``ctrl`` (``normalize_act`` alone gives down to
5.5e-4 at a = −1; before the clamp that was the rest of the Euler step's gap to MuJoCo,
``benchmarks/muscle_pose_integrator.py``: 4e-5 rad RMS over 1 s unclamped, 2e-6 clamped).
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

import elbow_jax.dynamics.elbow as elbow_dynamics
import elbow_jax.env.autoreset as autoreset
import elbow_jax.env.spaces as own_spaces
import elbow_jax.muscles.elbow as me

MUSCLE_MODELS = ("mujoco", "degroote")
N_MUSCLES = len(me.MUSCLE_NAMES)
OBS_DIM = 3 + N_MUSCLES
# MyoSuite's actuator order (the XML lists the triceps first): actions and observed activations use it, the
# state x the muscle model's order (elbow_jax.muscles.elbow.MUSCLE_NAMES).
ACTION_ORDER = ("TRIlong", "TRIlat", "TRImed", "BIClong", "BICshort", "BRA")
_ACTION_TO_MODEL = np.array([ACTION_ORDER.index(n) for n in me.MUSCLE_NAMES])
_MODEL_TO_ACTION = np.array([me.MUSCLE_NAMES.index(n) for n in ACTION_ORDER])
SUCCESSFUL_STEPS = 5  # MyoSuite: an episode succeeds when solved on more than this many steps
CTRL_RANGE = (0.001, 1.0)  # myoelbow_1dof6muscles.xml: every muscle ctrllimited, ctrlrange "0.001 1"
INTEGRATORS = ("rk4", "euler")
MUJOCO_TIMESTEP_S = 0.002  # myoelbow_1dof6muscles.xml's <option timestep>; its integrator is MuJoCo's default Euler


@functools.lru_cache(maxsize=None)
def _mujoco_elbow() -> me.MuscleElbowParams:
    import elbow_jax.muscles.mujoco_model as mm

    params, _ = mm.jax_params(mm.load(), fit="table")
    return params


def reference_elbow(muscles: str = "mujoco") -> me.MuscleElbowParams:
    """The patient: MyoSuite's elbow with MuJoCo's muscles (needs ``mujoco`` and ``myo-sim``) or arm26's
    DeGroote-Fregly muscles on hinge paths (``"degroote"``), in the default float dtype."""
    if muscles == "mujoco":
        params = _mujoco_elbow()
    elif muscles == "degroote":
        params = me.prepare(me.arm26())
    else:
        raise ValueError(f"muscles must be one of {MUSCLE_MODELS}, got {muscles!r}")
    return me.cast(params, jnp.result_type(float))


@struct.dataclass
class PoseTask:
    """The per-episode draws (traced): target θ* ~ U(target_low_rad, target_high_rad), start θ₀ ~
    U(init_low_rad, init_high_rad), both rad."""

    target_low_rad: float = 0.0
    target_high_rad: float = 2.27
    init_low_rad: float = 0.0
    init_high_rad: float = 2.26893


@struct.dataclass
class MusclePoseParams:
    """Everything that defines the pose MDP; traced unless marked static.

    Attributes: dt (control period, s); pose_threshold_rad (thd); far_threshold_rad (termination distance);
    w_pose, w_bonus, w_penalty, w_act_reg (reward weights); limit_low_rad, limit_high_rad (the joint range);
    limit_time_constant_s, limit_d0, limit_dmax, limit_width_rad (the limits' MuJoCo ``solref`` time
    constant (s) and ``solimp`` d0, dmax, width (rad)); max_steps_in_episode; task (:class:`PoseTask`);
    muscles (the :class:`~elbow_jax.muscles.elbow.MuscleElbowParams`); n_substeps (static: integrator steps
    per dt); integrator (static: ``"rk4"``, classic RK4, or ``"euler"``, MuJoCo's semi-implicit Euler with its
    implicit joint damping, see :func:`integrate`; :meth:`MusclePoseEnv.default_params` gives it MuJoCo's
    2 ms, ``n_substeps`` 10).
    """

    dt: float = 0.02
    pose_threshold_rad: float = 0.175
    far_threshold_rad: float = 2.0 * np.pi
    w_pose: float = 1.0
    w_bonus: float = 4.0
    w_penalty: float = 50.0
    w_act_reg: float = 1.0
    limit_low_rad: float = 0.0
    limit_high_rad: float = 2.26893
    limit_time_constant_s: float = 0.02
    limit_d0: float = 0.9
    limit_dmax: float = 0.95
    limit_width_rad: float = 0.001
    max_steps_in_episode: int = 100
    task: PoseTask = PoseTask()
    muscles: Any = None
    n_substeps: int = struct.field(pytree_node=False, default=4)
    integrator: str = struct.field(pytree_node=False, default="rk4")

    def validate(self) -> "MusclePoseParams":
        """Raise ``ValueError`` naming the first invalid field; return self."""
        for name in ("dt", "pose_threshold_rad", "far_threshold_rad", "limit_time_constant_s",
                     "limit_width_rad", "max_steps_in_episode"):
            v = np.asarray(getattr(self, name), float)
            if not np.all(np.isfinite(v)) or np.any(v <= 0):
                raise ValueError(f"MusclePoseParams.{name} must be positive, got {getattr(self, name)!r}")
        for name in ("w_pose", "w_bonus", "w_penalty", "w_act_reg"):
            v = np.asarray(getattr(self, name), float)
            if not np.all(np.isfinite(v)) or np.any(v < 0):
                raise ValueError(f"MusclePoseParams.{name} must be >= 0, got {getattr(self, name)!r}")
        pairs = (("limit_low_rad", "limit_high_rad", self), ("target_low_rad", "target_high_rad", self.task),
                 ("init_low_rad", "init_high_rad", self.task))
        for lo, hi, obj in pairs:
            a, b = np.asarray(getattr(obj, lo), float), np.asarray(getattr(obj, hi), float)
            if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))) or np.any(a > b):
                raise ValueError(f"{type(obj).__name__}.{lo}/{hi} must be a finite range low <= high, got ({a}, {b})")
        d0, dmax = np.asarray(self.limit_d0, float), np.asarray(self.limit_dmax, float)
        if np.any(d0 <= 0) or np.any(dmax >= 1) or np.any(d0 > dmax):
            raise ValueError(f"MusclePoseParams.limit_d0/limit_dmax must satisfy 0 < d0 <= dmax < 1, got ({d0}, {dmax})")
        if not isinstance(self.n_substeps, int) or self.n_substeps < 1:
            raise ValueError(f"MusclePoseParams.n_substeps must be an int >= 1, got {self.n_substeps!r}")
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"MusclePoseParams.integrator must be one of {INTEGRATORS}, got {self.integrator!r}")
        if self.muscles is None:
            raise ValueError("MusclePoseParams.muscles is None: build params with MusclePoseEnv.default_params")
        return self


@struct.dataclass
class MusclePoseState:
    """``x`` ``[θ, θ̇, a_1..a_6]`` (rad, rad/s, activations); ``target_rad`` θ*; ``time`` (steps)."""

    x: jax.Array
    target_rad: jax.Array
    time: jax.Array


def excitation(action):
    """MyoSuite's ``normalize_act`` map of actions (clipped to [-1, 1]; NaN -> 0) to excitations, then clamped to
    the actuators' :data:`CTRL_RANGE` as MuJoCo clamps ``ctrl`` (the sigmoid alone reaches down to 5.5e-4)."""
    a = jnp.clip(jnp.where(jnp.isnan(action), 0.0, action), -1.0, 1.0)
    return jnp.clip(jax.nn.sigmoid(5.0 * (a - 0.5)), *CTRL_RANGE)


def _impedance(violation_rad, params: MusclePoseParams):
    """MuJoCo's constraint impedance d(r) (``solimp`` d0, dmax, width, midpoint 0.5, power 2) at depth r."""
    x = jnp.clip(violation_rad / params.limit_width_rad, 0.0, 1.0)
    y = jnp.where(x <= 0.5, 2.0 * x ** 2, 1.0 - 2.0 * (1.0 - x) ** 2)
    return params.limit_d0 + y * (params.limit_dmax - params.limit_d0)


def limited_acceleration(theta, theta_dot, accel, params: MusclePoseParams):
    """θ̈ (rad/s²) with the joint limits as MuJoCo's soft constraints: where a limit is violated by r > 0 and
    pushing back, θ̈ = (1 − d) a₀ + d a_ref with a₀ = ``accel`` (the unconstrained θ̈), a_ref = −b ṙ − k d r
    in the constraint's direction, b = 2 / (dmax τ), k = 1 / (dmax² τ²) (``solref`` (τ, 1))."""
    tc, dmax = params.limit_time_constant_s, params.limit_dmax
    b, k = 2.0 / (dmax * tc), 1.0 / (dmax * tc) ** 2
    for sign, depth in ((1.0, params.limit_low_rad - theta), (-1.0, theta - params.limit_high_rad)):
        d = _impedance(depth, params)
        a_ref = -b * sign * theta_dot + k * d * depth  # in the constraint's coordinate j = sign·θ + const, j = -depth
        a_free = sign * accel
        active = (depth > 0) & (a_ref > a_free)
        accel = jnp.where(active, sign * (a_free + d * (a_ref - a_free)), accel)
    return accel


def derivative(x, u, params: MusclePoseParams):
    """dx/dt of the limited elbow under excitations ``u`` (model order)."""
    dx = me.derivative(x, 0.0, u, params.muscles)
    return dx.at[1].set(limited_acceleration(x[0], x[1], dx[1], params))


def integrate(x, f, params: MusclePoseParams):
    """``x`` ``[θ, θ̇, a_1..a_n, ...]`` (rows first: (2 + n,) or (2 + n, N)) after one control period ``params.dt``
    of dx/dt = ``f(x)``, in ``params.n_substeps`` steps h of ``params.integrator``:

    - ``"rk4"``: classic RK4 (4 evaluations of ``f`` a step);
    - ``"euler"``: MuJoCo's ``mj_Euler`` (1 evaluation a step): with the joint damping b > 0 it is implicit in the
      damping, θ̈ = I θ̈_f / (I + h b) (MuJoCo solves (M + h diag(b)) q̈ = the smooth and constraint forces; θ̈_f
      = ``f``'s, the damping torque −b θ̇ in it, I the inertia with armature); then ``mj_advance``: activations
      a += h ȧ (``act_dot``; the model's muscles are not ``actlimited``, so no clamp), θ̇ += h θ̈, and θ += h θ̇
      with the new θ̇ (semi-implicit).

    Each Euler step's derivative and new state sit behind ``jax.lax.optimization_barrier`` (values unchanged): without
    them XLA:CPU fused the derivative into each of its consumers (the new state's rows, step after step) and
    recomputed it, 42x slower than RK4 (24k against 1.0M steps/s, 1,024 envs, ``MusclePoseBatch``, loaded machine).
    Raises ``ValueError`` on an unknown integrator (static: at trace time)."""
    h = params.dt / params.n_substeps
    if params.integrator == "rk4":
        return elbow_dynamics.rk4_substeps(f, x, h, params.n_substeps)
    if params.integrator != "euler":
        raise ValueError(f"MusclePoseParams.integrator must be one of {INTEGRATORS}, got {params.integrator!r}")
    body = params.muscles.body
    implicit = body.inertia / (body.inertia + h * body.damping)  # (M + h B)^-1 M, a scalar for the hinge
    for _ in range(params.n_substeps):
        dx = jax.lax.optimization_barrier(f(x))
        theta_dot = x[1] + h * (implicit * dx[1])
        x = jnp.concatenate([(x[0] + h * theta_dot)[None], theta_dot[None], x[2:] + h * dx[2:]], axis=0)
        x = jax.lax.optimization_barrier(x)
    return x


def physics_step(x, u, params: MusclePoseParams):
    """``x`` after one control period under excitations ``u`` (n,), held (:func:`integrate`: RK4 or MuJoCo's
    Euler in ``params.n_substeps``)."""
    return integrate(x, lambda y: derivative(y, u, params), params)


def reward_terms(x, target_rad, params: MusclePoseParams) -> dict:
    """MyoSuite's reward components of state ``x`` (``pose``, ``bonus``, ``penalty``, ``act_reg``), ``solved``,
    ``done`` and the weighted ``dense`` reward (see the module docstring); ``x`` (..., 2 + n), ``target_rad`` (...)."""
    dist = jnp.abs(target_rad - x[..., 0])
    thd = params.pose_threshold_rad
    terms = {"pose": -dist, "bonus": (dist < thd).astype(dist.dtype) + (dist < 1.5 * thd).astype(dist.dtype),
             "penalty": -(dist > params.far_threshold_rad).astype(dist.dtype),
             "act_reg": -jnp.linalg.norm(x[..., 2:], axis=-1) / (x.shape[-1] - 2)}
    dense = (params.w_pose * terms["pose"] + params.w_bonus * terms["bonus"]
             + params.w_penalty * terms["penalty"] + params.w_act_reg * terms["act_reg"])
    return {**terms, "dense": dense, "solved": dist < thd, "done": dist > params.far_threshold_rad}


def episode_success(solved, successful_steps: int = SUCCESSFUL_STEPS):
    """MyoSuite's success of episodes from their per-step ``solved`` flags (..., T): solved on more than
    ``successful_steps`` steps."""
    return jnp.sum(jnp.asarray(solved, jnp.int32), axis=-1) > successful_steps


class MusclePoseEnv:
    """gymnax-style env of MyoSuite's elbow pose task on the JAX muscle elbow (see the module docstring).

    ``muscles``: ``"mujoco"`` (MyoSuite's model, like for like) or ``"degroote"`` (arm26, no MuJoCo needed).
    ``integrator``: ``"rk4"`` (the default, 4 substeps of 5 ms) or ``"euler"`` (MuJoCo's own scheme, ten 2 ms
    steps; see :func:`integrate`), what :attr:`default_params` sets.
    ``info`` of a step: ``error`` (θ − θ*, rad), ``solved``, ``excitation`` (n, :data:`ACTION_ORDER`),
    ``activation`` (n, the model's order) and the reward components.
    """

    def __init__(self, max_actions: int = 11, continuous: bool = True, muscles: str = "mujoco",
                 integrator: str = "rk4"):
        if integrator not in INTEGRATORS:
            raise ValueError(f"MusclePoseEnv.integrator must be one of {INTEGRATORS}, got {integrator!r}")
        if not continuous:
            raise ValueError("MusclePoseEnv has continuous actions only (six muscle excitations)")
        if muscles not in MUSCLE_MODELS:
            raise ValueError(f"MusclePoseEnv.muscles must be one of {MUSCLE_MODELS}, got {muscles!r}")
        self.continuous, self.muscles, self.integrator = True, muscles, integrator
        self.max_actions = int(max_actions)  # unused: the registry's signature
        self.obs_shape = (OBS_DIM,)
        self.action_dim = N_MUSCLES

    @property
    def name(self) -> str:
        return "MusclePose-v0"

    @property
    def default_params(self) -> MusclePoseParams:
        """The task's params; with ``integrator="euler"`` MuJoCo's scheme at MuJoCo's timestep (``n_substeps`` =
        dt / 2 ms = 10), else RK4 in 4 substeps."""
        params = MusclePoseParams(muscles=reference_elbow(self.muscles))
        if self.integrator == "euler":
            params = params.replace(integrator="euler", n_substeps=int(round(params.dt / MUJOCO_TIMESTEP_S)))
        return params

    @property
    def num_actions(self) -> int:
        return N_MUSCLES

    def torque_bounds(self, params: MusclePoseParams):
        """The action box ([-1, 1] per muscle): what continuous learners squash onto."""
        return -jnp.ones((N_MUSCLES,)), jnp.ones((N_MUSCLES,))

    def observe(self, state: MusclePoseState, params: MusclePoseParams):
        """``[θ, θ̇·dt, θ* − θ, a_1..a_6]`` (activations in :data:`ACTION_ORDER`); a batch of states (``x``
        (..., 2 + n)) gives (..., 9)."""
        x = state.x
        head = jnp.stack([x[..., 0], x[..., 1] * params.dt, state.target_rad - x[..., 0]], axis=-1)
        return jnp.concatenate([head, x[..., 2:][..., _MODEL_TO_ACTION]], axis=-1)

    def reset_env(self, key, params: MusclePoseParams):
        """A target, then a start angle (MyoSuite's order), at rest with zero activations."""
        dtype = jnp.result_type(float)
        k_target, k_init = jax.random.split(key)
        task = params.task
        target = jax.random.uniform(k_target, (), dtype, task.target_low_rad, task.target_high_rad)
        theta0 = jax.random.uniform(k_init, (), dtype, task.init_low_rad, task.init_high_rad)
        x = jnp.concatenate([jnp.stack([theta0, jnp.zeros((), dtype)]), jnp.zeros((N_MUSCLES,), dtype)])
        state = MusclePoseState(x=x, target_rad=target, time=jnp.zeros((), jnp.int32))
        return self.observe(state, params), state

    def step_env(self, key, state: MusclePoseState, action, params: MusclePoseParams):
        """One control period: ``(obs, state, reward, terminated, info)`` without auto-reset."""
        u = excitation(jnp.reshape(jnp.asarray(action, state.x.dtype), (N_MUSCLES,)))
        x = physics_step(state.x, u[_ACTION_TO_MODEL], params)
        new = state.replace(x=x, time=state.time + 1)
        terms = reward_terms(x, state.target_rad, params)
        info = {"error": x[0] - state.target_rad, "solved": terms["solved"], "excitation": u,
                "activation": x[2:], **{k: terms[k] for k in ("pose", "bonus", "penalty", "act_reg")}}
        return self.observe(new, params), new, terms["dense"], terms["done"], info

    def step(self, key, state: MusclePoseState, action, params: MusclePoseParams | None = None):
        """gymnax 1.x step with auto-reset: ``(obs, state, reward, terminated, truncated, info)``
        (:func:`~elbow_jax.env.autoreset.auto_reset_step`)."""
        return autoreset.auto_reset_step(self, key, state, action, self.default_params if params is None else params)

    def reset(self, key, params: MusclePoseParams | None = None):
        return self.reset_env(key, self.default_params if params is None else params)

    def is_truncated(self, state: MusclePoseState, params: MusclePoseParams):
        return state.time >= params.max_steps_in_episode

    def action_space(self, params: MusclePoseParams | None = None):
        return own_spaces.Box(-1.0, 1.0, (N_MUSCLES,), jnp.float32)

    def observation_space(self, params: MusclePoseParams | None = None):
        return own_spaces.Box(-jnp.inf, jnp.inf, self.obs_shape, jnp.float32)


def success_rate(env: MusclePoseEnv, act, params: MusclePoseParams, keys):
    """Fraction of episodes (one per key, no auto-reset, ``max_steps_in_episode`` steps; a static int) that
    :func:`episode_success` counts, under ``act(obs) -> action``; jittable."""
    n_steps = int(params.max_steps_in_episode)

    def episode(key):
        obs, state = env.reset_env(key, params)

        def body(carry, _):
            obs, state = carry
            obs, state, _, _, info = env.step_env(key, state, act(obs), params)
            return (obs, state), info["solved"]

        _, solved = jax.lax.scan(body, (obs, state), None, length=n_steps)
        return episode_success(solved)

    return jnp.mean(jax.vmap(episode)(keys).astype(jnp.float32))


__all__ = ["MUSCLE_MODELS", "N_MUSCLES", "OBS_DIM", "ACTION_ORDER", "SUCCESSFUL_STEPS", "INTEGRATORS", "MUJOCO_TIMESTEP_S", "reference_elbow", "PoseTask",
           "MusclePoseParams", "MusclePoseState", "excitation", "limited_acceleration", "derivative", "integrate", "physics_step", "reward_terms",
           "episode_success", "MusclePoseEnv", "success_rate"]
