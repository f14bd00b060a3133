"""The elbow MDP as a ``gymnasium.Env``, for Stable-Baselines3 and other PyTorch tools.

Same MDP as :class:`elbow_jax.env.elbow.ElbowEnv` with the same :class:`EnvParams`:
the same dynamics (:func:`elbow_jax.dynamics.step`, every integrator), torque
levels (:func:`elbow_jax.env.actions.action_to_torque`), reference, joint limits, reward
``-α e² - β τ²``, initial-state distribution, and the horizon as a truncation
(``terminated`` is always False). Only the discrete action space differs in width: it is
``Discrete(n_actions)``, the levels in use, instead of ``max_actions``.

``ElbowGymEnv(params, continuous=True)`` is :class:`ElbowEnv` ``(continuous=True)``:
the action is the torque itself, ``Box(-torque_max, torque_max, (1,), float32)`` in
N·m; out-of-range values are clipped and NaN maps to 0 N·m (as
:func:`elbow_jax.env.actions.continuous_torque`). For Stable-Baselines3's TD3, SAC and PPO.

The step runs on the host in plain Python float64 arithmetic: about 5 µs per
step with its RK4, against about 120 µs for a call of the jitted
``ElbowEnv.step_env`` per step (measured on the 2-core development machine);
``θ_d`` is precomputed for every step of the episode at construction. Observations are
``[θ (rad), θ̇ (rad/s), e (rad)]`` as float32; the internal state stays float64.

Needs the optional extra ``gym`` (``pip install elbow-jax[gym]``); importing
:mod:`elbow_jax` does not import this module.
"""

from __future__ import annotations

import math

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces

from elbow_jax.env.elbow import EnvParams

try:  # jax >= 0.7
    from jax import enable_x64 as _enable_x64
except ImportError:  # older jax
    from jax.experimental import enable_x64 as _enable_x64

ENV_ID = "ElbowTracking-v0"


class ElbowGymEnv(gymnasium.Env):
    """Gymnasium elbow tracking env over one concrete (unbatched) :class:`EnvParams`.

    ``reset(seed=..., options={"state": [θ, θ̇]})`` optionally starts from a given
    state instead of sampling; ``info`` of a step holds ``torque`` (N·m, applied),
    ``error`` (rad) and ``time`` (steps taken). ``continuous=True``: the action is
    the torque in N·m (a ``Box`` of shape ``(1,)``), clipped, NaN -> 0 N·m.
    """

    metadata = {"render_modes": []}

    def __init__(self, params: EnvParams | None = None, render_mode: str | None = None, continuous: bool = False):
        params = EnvParams() if params is None else params
        params.validate()
        if render_mode is not None:
            raise ValueError(f"ElbowGymEnv has no render modes, got render_mode={render_mode!r}")
        self.params = params
        phys = params.physics
        self._inertia = _scalar(phys.inertia)
        self._damping = _scalar(phys.damping)
        self._mgl = _scalar(phys.mass) * _scalar(phys.gravity) * _scalar(phys.length)
        self._dt = _scalar(params.dt)
        self._torque_max = _scalar(params.torque_max)
        self._n_actions = int(round(_scalar(params.n_actions)))
        self._alpha = _scalar(params.alpha)
        self._beta = _scalar(params.beta)
        self._alpha_abs = _scalar(params.alpha_abs)
        self._horizon = int(round(_scalar(params.max_steps_in_episode)))
        self._low = np.array([_scalar(params.theta0_low), _scalar(params.theta_dot0_low)])
        self._high = np.array([_scalar(params.theta0_high), _scalar(params.theta_dot0_high)])
        self._limits = bool(np.asarray(params.use_joint_limits))
        self._theta_min = _scalar(params.theta_min)
        self._theta_max = _scalar(params.theta_max)
        self._integrator = params.integrator
        self._theta_d = [float(v) for v in self._reference_f64(np.arange(self._horizon + 1))]
        self._torques = [
            self._torque_max * (2.0 * a / (self._n_actions - 1) - 1.0) for a in range(self._n_actions)
        ]
        self.continuous = bool(continuous)
        if self.continuous:
            self.action_space = spaces.Box(-self._torque_max, self._torque_max, shape=(1,), dtype=np.float32)
        else:
            self.action_space = spaces.Discrete(self._n_actions)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(3,), dtype=np.float32)
        self._theta = 0.0
        self._theta_dot = 0.0
        self._time = 0

    @property
    def state(self) -> np.ndarray:
        """Current ``[θ (rad), θ̇ (rad/s)]`` in float64."""
        return np.array([self._theta, self._theta_dot])

    @property
    def time(self) -> int:
        """Steps taken in the current episode."""
        return self._time

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Sample ``[θ, θ̇]`` uniformly from the ranges in ``params`` (or take ``options["state"]``)."""
        super().reset(seed=seed)
        if options is not None and "state" in options:
            x = np.asarray(options["state"], dtype=np.float64).reshape(2)
        else:
            x = self._low + self.np_random.uniform(size=2) * (self._high - self._low)
        self._theta, self._theta_dot = float(x[0]), float(x[1])
        self._time = 0
        return self._obs(self._theta - self._theta_d[0]), {}

    def step(self, action):
        """Apply torque level ``action`` (or torque ``action`` N·m, continuous) for ``dt`` s;
        return ``(obs, reward, terminated, truncated, info)``."""
        if self.continuous:
            tau = self._continuous_torque(action)
        else:
            a = int(action)
            if not 0 <= a < self._n_actions:
                raise ValueError(f"action must be in [0, {self._n_actions}), got {action!r}")
            tau = self._torques[a]
        theta, theta_dot = self._integrate(self._theta, self._theta_dot, tau)
        if self._limits:
            theta, theta_dot = self._joint_limits(theta, theta_dot)
        self._theta, self._theta_dot = theta, theta_dot
        self._time += 1
        e = theta - self._reference(self._time)
        reward = -self._alpha * e * e - self._alpha_abs * abs(e) - self._beta * tau * tau
        truncated = self._time >= self._horizon
        info = {"torque": tau, "error": e, "time": self._time}
        return self._obs(e), reward, False, truncated, info

    def _continuous_torque(self, action) -> float:
        """The torque (N·m) of a continuous action: one number, clipped to ±torque_max, NaN -> 0."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (1,):
            raise ValueError(f"a continuous action must hold one torque, got shape {np.shape(action)}")
        tau = float(a[0])
        if math.isnan(tau):
            return 0.0
        return min(max(tau, -self._torque_max), self._torque_max)

    def _reference(self, time: int) -> float:
        """θ_d (rad) at step ``time``; precomputed up to the horizon, computed past it."""
        if time < len(self._theta_d):
            return self._theta_d[time]
        return float(self._reference_f64(np.array([time]))[0])

    def _reference_f64(self, steps: np.ndarray) -> np.ndarray:
        """θ_d (rad) at ``steps · dt`` evaluated in float64 (x64 enabled only inside this call)."""
        with _enable_x64(True):
            theta_d, _ = self.params.reference(jnp.asarray(steps, jnp.float64) * self._dt)
            return np.asarray(jax.device_get(theta_d), dtype=np.float64)

    def _obs(self, e: float) -> np.ndarray:
        return np.array([self._theta, self._theta_dot, e], dtype=np.float32)

    def _accel(self, theta: float, theta_dot: float, tau: float) -> float:
        return (tau - self._damping * theta_dot - self._mgl * math.sin(theta)) / self._inertia

    def _integrate(self, theta: float, theta_dot: float, tau: float) -> tuple[float, float]:
        """One step of :func:`elbow_jax.dynamics.step` with the same integrator, in float64."""
        dt, acc = self._dt, self._accel
        if self._integrator == "rk4":
            k1t, k1v = theta_dot, acc(theta, theta_dot, tau)
            k2t = theta_dot + 0.5 * dt * k1v
            k2v = acc(theta + 0.5 * dt * k1t, k2t, tau)
            k3t = theta_dot + 0.5 * dt * k2v
            k3v = acc(theta + 0.5 * dt * k2t, k3t, tau)
            k4t = theta_dot + dt * k3v
            k4v = acc(theta + dt * k3t, k4t, tau)
            return (theta + (dt / 6.0) * (k1t + 2.0 * k2t + 2.0 * k3t + k4t),
                    theta_dot + (dt / 6.0) * (k1v + 2.0 * k2v + 2.0 * k3v + k4v))
        if self._integrator == "euler":
            return theta + dt * theta_dot, theta_dot + dt * acc(theta, theta_dot, tau)
        # semi-implicit Euler: velocity first, then position with the new velocity
        theta_dot = theta_dot + dt * acc(theta, theta_dot, tau)
        return theta + dt * theta_dot, theta_dot

    def _joint_limits(self, theta: float, theta_dot: float) -> tuple[float, float]:
        """Inelastic stop, as :func:`elbow_jax.env.elbow.apply_joint_limits`."""
        if (theta <= self._theta_min and theta_dot < 0) or (theta >= self._theta_max and theta_dot > 0):
            theta_dot = 0.0
        return min(max(theta, self._theta_min), self._theta_max), theta_dot


def register(env_id: str = ENV_ID) -> str:
    """Register :class:`ElbowGymEnv` with gymnasium under ``env_id`` (idempotent); return the id.

    ``gymnasium.make(env_id, params=EnvParams(...))`` then builds one (add
    ``continuous=True`` for torque actions). No ``TimeLimit`` is added: the env
    truncates at its own horizon.
    """
    if env_id not in gymnasium.registry:
        gymnasium.register(env_id, entry_point=ElbowGymEnv, disable_env_checker=True)
    return env_id


def _scalar(value) -> float:
    arr = np.asarray(jax.device_get(value), dtype=np.float64)
    if arr.shape != ():
        raise ValueError(f"ElbowGymEnv needs unbatched EnvParams; got a field of shape {arr.shape}")
    return float(arr)
