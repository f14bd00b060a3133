"""The elbow tracking MDP with the gymnax 1.x ``Environment`` interface.

State ``s = [θ, θ̇, e]`` with ``e = θ - θ_d(t)``; torque either as discrete
levels evenly spaced over ``[-torque_max, torque_max]`` (the paper's) or, with
``ElbowEnv(continuous=True)``, as a real number in that range; reward
``-α e² - β τ²``. Written
without importing gymnax, but with the same methods and return values, so
gymnax wrappers and PureJaxRL-style agents run on it unchanged. The action mapping
(levels, continuous torque) is :mod:`elbow_jax.env.actions`.

Timing convention: a step applies τ for ``dt`` seconds from time ``t = time·dt``;
the observation, the error ``e`` and the reward are those of the state reached
*after* the step, at time ``(time + 1)·dt``.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

import elbow_jax.dynamics as dynamics
import elbow_jax.env.augment as augment
import elbow_jax.env.exo as exo
import elbow_jax.env.observations as observations
import elbow_jax.env.patients as patients
import elbow_jax.env.realism as realism
import elbow_jax.env.tasks as tasks
from elbow_jax.env.hashing import _fmix32, hash_uniforms, uniform_from_key  # noqa: F401 (public here too)
from elbow_jax.env.observations import (observation, reference_of, reference_terms, state_error,  # noqa: F401
                                    tracking_error)  # (public here too)
from elbow_jax.env.spaces import Box, Discrete, _spaces_module  # noqa: F401 (Box, Discrete public here too)
from elbow_jax.env.actions import action_to_torque, continuous_torque, valid_action_mask
from elbow_jax.dynamics import ElbowParams
from elbow_jax.env.references import Constant

OBS_MODES = ("paper", "rates", "preview")


@struct.dataclass
class EnvState:
    """``x = [θ (rad), θ̇ (rad/s)]`` and the step counter ``time`` within the episode.

    With ``EnvParams.task`` / ``population`` / ``realism`` (or a delay) set, the
    episode's drawn :class:`~elbow_jax.env.tasks.Task`, :class:`~elbow_jax.env.patients.Patient`
    and :class:`~elbow_jax.env.realism.ActuatorState`; otherwise None. ``aux``: the ∫e dt and a
    residual base controller's carry, :class:`~elbow_jax.env.augment.AugState` (None when off).
    ``measured``: with ``EnvParams.realism`` set, the sensor's reading of ``x``, :class:`~elbow_jax.env.exo.Sensor`
    (θ rad, θ̇ rad/s), computed once per step: what the observation and every controller see (None: ideal).
    """

    x: jax.Array
    time: jax.Array
    task: Any = None
    patient: Any = None
    actuator: Any = None
    aux: Any = None
    measured: Any = None


@struct.dataclass
class EnvParams:
    """Everything that defines one elbow MDP; every leaf may differ per env under vmap.

    Attributes:
      physics: the patient, :class:`~elbow_jax.dynamics.ElbowParams`.
      dt: control period in s (torque held constant over it).
      torque_max: torque bound in N·m; the levels span ``[-torque_max, torque_max]``.
      n_actions: number of torque levels in use (traced; 2 <= n_actions <= max_actions).
      alpha, beta: reward weights on e² (1/rad²) and τ² (1/(N·m)²).
      alpha_abs: reward weight on |e| (1/rad; 0: the paper's reward ``-α e² - β τ²``).
      max_steps_in_episode: horizon in steps; reaching it truncates (never terminates).
      reference: desired trajectory θ_d(t), a pytree from :mod:`elbow_jax.env.references`.
      theta0_low, theta0_high, theta_dot0_low, theta_dot0_high: uniform initial-state
        ranges in rad and rad/s (all zero: start at rest at θ = 0).
      use_joint_limits: clamp θ to [theta_min, theta_max] (rad) as an inelastic stop:
        at a limit the angle is held and any velocity into the limit is set to zero.
        The episode goes on; no terminal state.
      task: per-episode task distribution, :class:`~elbow_jax.env.tasks.TaskDistribution`
        (None: every episode tracks ``reference``).
      population: per-episode patients, :class:`~elbow_jax.env.patients.Population`
        (None: every episode drives ``physics``).
      realism: sensor noise, torque-rate limit, actuator lag, volitional torque,
        :class:`~elbow_jax.env.realism.Realism` (None: ideal, the paper's MDP).
      max_actions: static width of the action set (the Q-network's outputs).
      integrator: static integrator name for :func:`elbow_jax.dynamics.step`.
    """

    physics: ElbowParams = ElbowParams()
    dt: float = 0.02
    torque_max: float = 5.0
    n_actions: int = 11
    alpha: float = 1.0
    beta: float = 0.001
    alpha_abs: float = 0.0
    max_steps_in_episode: int = 300
    reference: Any = Constant()
    theta0_low: float = 0.0
    theta0_high: float = 0.0
    theta_dot0_low: float = 0.0
    theta_dot0_high: float = 0.0
    use_joint_limits: bool = False
    theta_min: float = 0.0
    theta_max: float = 2.6
    task: Any = None
    population: Any = None
    realism: Any = None
    max_actions: int = struct.field(pytree_node=False, default=11)
    integrator: str = struct.field(pytree_node=False, default="rk4")

    def validate(self) -> "EnvParams":
        """Raise ``ValueError`` naming the first invalid field; return self."""
        self.physics.validate()
        for name in ("dt", "torque_max", "max_steps_in_episode"):
            dynamics._check_positive(f"EnvParams.{name}", getattr(self, name))
        for name in ("alpha", "beta", "alpha_abs", "theta0_low", "theta0_high", "theta_dot0_low",
                     "theta_dot0_high", "theta_min", "theta_max"):
            dynamics._check_finite(f"EnvParams.{name}", getattr(self, name))
        for name in ("alpha", "beta", "alpha_abs"):
            if np.any(np.asarray(getattr(self, name)) < 0):
                raise ValueError(f"EnvParams.{name} must be >= 0, got {getattr(self, name)!r}")
        for low, high in (("theta0_low", "theta0_high"), ("theta_dot0_low", "theta_dot0_high"),
                          ("theta_min", "theta_max")):
            if np.any(np.asarray(getattr(self, low)) > np.asarray(getattr(self, high))):
                raise ValueError(f"EnvParams.{low} must be <= EnvParams.{high}, got "
                                 f"{getattr(self, low)!r} > {getattr(self, high)!r}")
        for part in (self.reference, self.task, self.population, self.realism):
            if hasattr(part, "validate"):
                part.validate()
        n = np.asarray(self.n_actions)
        if not isinstance(self.max_actions, int) or self.max_actions < 2:
            raise ValueError(f"EnvParams.max_actions must be an int >= 2, got {self.max_actions!r}")
        if np.any(n != np.round(n)) or np.any(n < 2) or np.any(n > self.max_actions):
            raise ValueError(
                f"EnvParams.n_actions must be an integer in [2, max_actions={self.max_actions}], "
                f"got {self.n_actions!r}"
            )
        if self.integrator not in dynamics.INTEGRATORS:
            raise ValueError(f"EnvParams.integrator must be one of {dynamics.INTEGRATORS}")
        return self


def physics_of(state: EnvState, params: EnvParams) -> ElbowParams:
    """The arm of the episode of ``state``: its drawn patient, else ``params.physics``."""
    return params.physics if state.patient is None else state.patient.physics


def apply_joint_limits(x, params: EnvParams):
    """Inelastic stop at [theta_min, theta_max] when ``use_joint_limits`` is set."""
    theta, theta_dot = x[0], x[1]
    clipped = jnp.clip(theta, params.theta_min, params.theta_max)
    into_limit = ((theta <= params.theta_min) & (theta_dot < 0)) | (
        (theta >= params.theta_max) & (theta_dot > 0)
    )
    on = params.use_joint_limits
    # Per component, then stacked: a select of the stacked state fuses badly under vmap.
    return jnp.stack([jnp.where(on, clipped, theta), jnp.where(on & into_limit, 0.0, theta_dot)])


class ElbowEnv:
    """gymnax-style elbow tracking environment.

    ``continuous=False`` (default): ``max_actions`` torque-level indices, the
    ones at or above ``params.n_actions`` masked. ``continuous=True``: the
    action is the torque itself, a ``Box`` of shape ``(1,)`` over
    ``[-torque_max, torque_max]`` N·m (see :func:`continuous_torque`).

    Learners use only: ``continuous``, ``action_dim``, ``obs_shape``,
    ``num_actions``, :meth:`valid_action_mask`, :meth:`action_to_torque`,
    :meth:`torque_bounds` and the gymnax methods. ``integral_max_rad_s`` (> 0: observe ∫e dt
    clipped to ±it, integrating only while |e| <= ``integral_band_rad`` when that is > 0) and ``residual`` (a name,
    ``"pid"``/``"ct"``: the action is a correction of ±``residual_scale``·torque_max added to the base controller):
    see :mod:`elbow_jax.env.augment`. The env knows no controller: the base is handed in as ``residual_base``,
    a function ``nominal ElbowParams -> saturated Policy`` (:data:`elbow_jax.controllers.residual.BASES` has the
    two named ones; :func:`elbow_jax.agents.common.make_env` passes them).
    """

    def __init__(self, max_actions: int = 11, continuous: bool = False, obs: str = "paper",
                 preview_steps: int = 5, preview_dt_s: float = 0.1, delay_steps: int = 0,
                 integral_max_rad_s: float = 0.0, residual: str = "none", residual_scale: float = 1.0,
                 integral_band_rad: float = 0.0, residual_base=None):
        if obs not in OBS_MODES:
            raise ValueError(f"ElbowEnv.obs must be one of {OBS_MODES}, got {obs!r}")
        for name, value in (("preview_steps", preview_steps), ("delay_steps", delay_steps)):
            if not isinstance(value, (int, np.integer)) or value < (1 if name == "preview_steps" else 0):
                raise ValueError(f"ElbowEnv.{name} must be an int >= {1 if name == 'preview_steps' else 0}, "
                                 f"got {value!r}")
        if not (isinstance(preview_dt_s, (int, float)) and np.isfinite(preview_dt_s) and preview_dt_s > 0):
            raise ValueError(f"ElbowEnv.preview_dt_s must be a positive number, got {preview_dt_s!r}")
        self.max_actions = max_actions
        self.continuous = bool(continuous)
        self.obs, self.preview_steps, self.preview_dt_s = obs, int(preview_steps), float(preview_dt_s)
        self.delay_steps = int(delay_steps)
        augment.check(integral_max_rad_s, residual, residual_scale, integral_band_rad, residual_base)
        self.integral_max_rad_s, self.integral_band_rad = float(integral_max_rad_s), float(integral_band_rad)
        self.residual = residual
        self.residual_scale = float(residual_scale)
        self.residual_base = residual_base if residual != "none" else None
        extra = {"paper": 0, "rates": 3, "preview": self.preview_steps}[obs]
        self.obs_shape = (3 + extra + self.delay_steps + augment.n_obs(self),)
        self.action_dim = 1

    def options(self) -> dict:
        """The static constructor options (``ElbowEnv(**env.options())`` rebuilds this env)."""
        return {"max_actions": self.max_actions, "continuous": self.continuous, "obs": self.obs,
                "preview_steps": self.preview_steps, "preview_dt_s": self.preview_dt_s,
                "delay_steps": self.delay_steps, "integral_max_rad_s": self.integral_max_rad_s,
                "integral_band_rad": self.integral_band_rad, "residual": self.residual, "residual_scale": self.residual_scale,
                "residual_base": self.residual_base}

    def valid_action_mask(self, params: EnvParams):
        """``(num_actions,)`` booleans: True for the levels in use (discrete mode)."""
        return valid_action_mask(params)

    def action_to_torque(self, action, params: EnvParams):
        """Applied torque (N·m, scalar) of ``action`` in this env's action mode."""
        if self.continuous:
            return continuous_torque(action, params)
        scale = self.residual_scale if self.residual != "none" else 1.0
        return scale * action_to_torque(action, params)

    def torque_bounds(self, params: EnvParams):
        """``(low, high)`` torque bounds in N·m, each of shape ``(action_dim,)``."""
        scale = self.residual_scale if self.residual != "none" else 1.0
        high = jnp.reshape(jnp.asarray(scale * params.torque_max, jnp.result_type(float)), (1,))
        return -high, high

    @property
    def name(self) -> str:
        return "ElbowTracking-v0"

    @property
    def default_params(self) -> EnvParams:
        return EnvParams(max_actions=self.max_actions, n_actions=self.max_actions)

    @property
    def num_actions(self) -> int:
        return self.max_actions

    def step_torque(self, key, state: EnvState, tau, params: EnvParams):
        """One transition under a commanded torque ``tau`` (N·m, clipped to ±torque_max).

        Returns ``(obs, state, reward, terminated, info)`` without auto-reset;
        controllers and the discrete step share it. ``info["torque"]`` is the
        motor's torque (after delay, rate limit and lag), the one the reward charges;
        ``info["error"]`` the true error. ``key`` (may be None: no sensor noise) draws the noise of the new
        state's ``measured`` reading; the ∫e memory integrates the measured error. An exoskeleton's friction
        (:func:`elbow_jax.env.exo.friction_torque_nm`) acts on the joint, unseen and uncharged.
        """
        tau = jnp.clip(tau, -params.torque_max, params.torque_max)
        tau, aux = augment.command(self, state, tau, params)  # + a residual's base controller
        actuator = state.actuator
        if actuator is not None:
            vol = realism.volitional_torque(actuator, state.time * params.dt, params.realism)
            tau, actuator = realism.actuate(actuator, tau, params.realism, params.dt)
            plant_tau = tau + vol + exo.friction_torque_nm(state.x[1], actuator.device)
        else:
            plant_tau = tau
        if state.patient is not None:
            x = patients.physics_step(state.x, plant_tau, state.patient, params.dt, params.integrator)
        else:
            x = dynamics.step(state.x, plant_tau, params.physics, params.dt, params.integrator)
        x = apply_joint_limits(x, params)
        time = state.time + 1
        new_state = state.replace(x=x, time=time, actuator=actuator,
                                  measured=exo.sensed(key, x, state.measured, actuator, params))
        e = state_error(new_state, params)
        e_sensed = e if new_state.measured is None else observations.measured_error(new_state, params)
        new_state = new_state.replace(aux=augment.integrate(self, aux, e_sensed, params))
        reward = -params.alpha * e**2 - params.alpha_abs * jnp.abs(e) - params.beta * tau**2
        obs = self.observe(key, new_state, params, e)
        info = {"torque": tau, "error": e}
        return obs, new_state, reward, jnp.array(False), info

    def observe(self, key, state: EnvState, params: EnvParams, error=None):
        """The observation of ``state`` (shape ``obs_shape``); ``error`` (rad) if already known.
        See :func:`elbow_jax.env.observations.observe`."""
        return observations.observe(self, key, state, params, error)

    def step_env(self, key, state: EnvState, action, params: EnvParams):
        """One transition under ``action`` (an index, or a torque when continuous; no auto-reset)."""
        return self.step_torque(key, state, self.action_to_torque(action, params), params)

    def reset_env(self, key, params: EnvParams):
        """Sample the initial state uniformly from the ranges in ``params``.

        The uniform draw is :func:`uniform_from_key` (a hash of the key's bits),
        not ``jax.random.uniform``: it fuses into the step's kernel, where
        threefry (a rolled loop on CPU) cost more than the whole RK4 step.
        """
        low = jnp.stack([params.theta0_low, params.theta_dot0_low])
        high = jnp.stack([params.theta0_high, params.theta_dot0_high])
        low, high = (jnp.asarray(v, jnp.result_type(float)) for v in jnp.broadcast_arrays(low, high))
        x = low + uniform_from_key(key, low.shape, low.dtype) * (high - low)
        time = jnp.zeros((), jnp.int32)
        task = patient = actuator = None
        if params.task is not None:
            u = hash_uniforms(key, tasks.n_uniforms(params.task), salt=1).astype(x.dtype)
            task, _, u_start = tasks.draw(u, params.task)
            x = tasks.start_state(task, params.task, u_start, x, params.task.recorded)
        if params.population is not None:
            u = hash_uniforms(key, patients.N_UNIFORMS, salt=2).astype(x.dtype)
            patient = patients.draw(u, params.population, params.physics)
        if params.realism is not None or self.delay_steps > 0:
            u = hash_uniforms(key, realism.N_UNIFORMS, salt=3).astype(x.dtype)
            actuator = realism.init(u, params.realism, self.delay_steps, x.dtype,
                                    exo.episode_device(key, params.realism, x.dtype))
        state = EnvState(x=x, time=time, task=task, patient=patient, actuator=actuator,
                         aux=augment.init(self, params, x.dtype), measured=exo.sensed(key, x, None, actuator, params))
        if task is None and actuator is None and state.aux is None and self.obs == "paper":
            return observation(x, time, params), state
        return self.observe(key, state, params), state

    def is_truncated(self, state: EnvState, params: EnvParams):
        return state.time >= params.max_steps_in_episode

    def step(self, key, state: EnvState, action, params: EnvParams | None = None):
        """gymnax 1.x step with auto-reset.

        Returns ``(obs, state, reward, terminated, truncated, info)``; when the
        episode ends, ``obs`` and ``state`` are of the new episode and
        ``info["final_observation"]`` holds the last observation of the old one.
        ``step_env`` is deterministic, so ``key`` goes whole to the reset draw
        (gymnax splits it first; the distribution is the same, one hash cheaper).
        The reset is computed every step and selected where the episode ended.
        """
        params = self.default_params if params is None else params
        obs_st, state_st, reward, terminated, info = self.step_env(key, state, action, params)
        truncated = self.is_truncated(state_st, params)
        done = terminated | truncated
        obs_re, state_re = self.reset_env(key, params)
        state = jax.tree.map(lambda r, s: _select(done, r, s), state_re, state_st)
        obs = _select(done, obs_re, obs_st)
        info = {**info, "terminated": terminated, "truncated": truncated, "final_observation": obs_st}
        return obs, state, reward, terminated, truncated, info

    def reset(self, key, params: EnvParams | None = None):
        """gymnax 1.x reset: ``(obs, state)``."""
        params = self.default_params if params is None else params
        return self.reset_env(key, params)

    def action_space(self, params: EnvParams | None = None):
        """Discrete: ``max_actions`` indices; those at or above ``n_actions`` are masked, see
        :func:`valid_action_mask`. Continuous: ``Box(-torque_max, torque_max, (1,))`` N·m.
        gymnax's own classes when gymnax is imported."""
        if self.continuous:
            tmax = float(np.max((params or self.default_params).torque_max))
            return _spaces_module().Box(-tmax, tmax, (1,), jnp.float32)
        return _spaces_module().Discrete(self.max_actions)

    def observation_space(self, params: EnvParams | None = None) -> "Box":
        """Unbounded, of shape ``obs_shape`` (see :meth:`observe`); gymnax's own ``Box`` when gymnax is imported."""
        return _spaces_module().Box(-jnp.inf, jnp.inf, self.obs_shape, jnp.float32)


def _select(pred, on_true, on_false):
    """``lax.select`` with a scalar ``pred``, done per entry of a 1-D array and restacked.

    Same values; under vmap XLA fuses the per-entry selects into the RK4
    stages, while one select of the stacked (n_envs, k) arrays cost about 2x
    the whole step (measured in ``benchmarks/env_throughput.py``).
    """
    if jnp.ndim(on_false) != 1:
        return jax.lax.select(pred, on_true, on_false)
    return jnp.stack([jax.lax.select(pred, on_true[i], on_false[i]) for i in range(on_false.shape[0])])
