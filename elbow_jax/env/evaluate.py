"""Greedy rollouts of any policy and the tracking metrics.

A policy is a :class:`Policy`: ``init(params) -> carry`` and
``act(carry, obs, state, params) -> (tau_Nm, carry)``. A controller returns a
torque; a discrete agent returns ``env.action_to_torque(a, params)``. The
rollout applies it through :meth:`ElbowEnv.step_torque` (clipped to
±torque_max) for ``max_steps_in_episode`` steps, without auto-reset.

Metric definitions (``e_k`` is the error of state k; state 0 is the initial one,
states 1..T are those reached after each of the T steps):

- ``mste``: mean of e_k² over k = 1..T (rad²), the figure quoted in the issues.
- ``mste_with_initial``: mean of e_k² over k = 0..T (rad²).
- ``settling_time``: t_k (s) of the first state k from which |e| stays within
  ``band`` (rad) until the end; NaN if the last state is outside the band.
- ``steady_state_mse``: mean of e_k² over the settled states k >= that index (rad²); NaN if it never settles.
- ``overshoot``: the largest excursion past θ_d in the direction of the move,
  max_k (θ_k - θ_d,k)·sign(θ_d,T - θ_0), floored at 0 (rad).
- ``sum_abs_tau``: Σ|τ| over the T steps (N·m), the paper's control effort.
- ``total_variation``: Σ|τ_k - τ_{k-1}| over the T - 1 changes (N·m), the torque's smoothness.
- ``n_switches``: the number of those changes larger than ``SWITCH_NM`` (0.1 N·m).
- ``steady_state_rms``: √``steady_state_mse`` (rad); NaN if it never settles.
- ``episode_return`` and ``discounted_return`` (with ``gamma``) of the MDP reward.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from elbow_jax.env.elbow import ElbowEnv, EnvParams, EnvState

DEFAULT_BAND_RAD = 0.02
SWITCH_NM = 0.1


class Policy(NamedTuple):
    """A pure, jittable controller: ``init(params) -> carry``, ``act(carry, obs, state, params) -> (tau, carry)``.

    ``env``: the :class:`~elbow_jax.env.elbow.ElbowEnv` whose observation the policy reads (a loaded run's policy
    carries its run's, :func:`elbow_jax.agents.runs.load_policy`), or None for a controller that reads any
    (classical controllers read the state). :func:`rollout` runs on it by default.
    """

    init: Callable[[EnvParams], Any]
    act: Callable[[Any, jax.Array, EnvState, EnvParams], tuple[jax.Array, Any]]
    env: Any = None


def env_of(policy: Policy, params: EnvParams, env: ElbowEnv | None = None) -> ElbowEnv:
    """The env a rollout of ``policy`` runs on: ``env``, else the policy's own, else ``ElbowEnv(params.max_actions)``.

    ``ValueError`` (one line naming the policy's observation options) when ``env`` gives observations of
    another length than the policy's own env.
    """
    own = policy.env
    if env is None:
        return own if own is not None else ElbowEnv(params.max_actions)
    if own is not None and tuple(env.obs_shape) != tuple(own.obs_shape):
        keys = ("obs", "preview_steps", "delay_steps", "integral_max_rad_s", "residual")
        opts = ", ".join(f"{k}={own.options()[k]!r}" for k in keys)
        raise ValueError(f"this policy reads {own.obs_shape[0]} observation entries (its env: {opts}); "
                         f"the given env gives {env.obs_shape[0]}: pass env=policy.env or none")
    return env


def stateless(fn: Callable[[jax.Array, EnvState, EnvParams], jax.Array]) -> Policy:
    """Wrap ``fn(obs, state, params) -> tau`` as a :class:`Policy` without internal state."""
    return Policy(init=lambda params: (), act=lambda carry, obs, state, params: (fn(obs, state, params), carry))


def rollout(policy: Policy, params: EnvParams, key: jax.Array, n_steps: int | None = None,
            disturbance: Callable[[jax.Array], jax.Array] | None = None, env: ElbowEnv | None = None) -> dict:
    """Run ``policy`` for ``n_steps`` (static; default the horizon) from a reset state.

    ``disturbance(t_s)`` optionally adds an external torque (N·m) that the
    policy does not see, applied after clipping. ``env`` fixes the observation and delay options
    (default :func:`env_of`: the policy's own env, else ``ElbowEnv(params.max_actions)``).
    Returns arrays of the true state (not the observation): ``time`` (T+1,) s,
    ``theta``, ``theta_dot``, ``theta_d``, ``error`` (T+1,), and ``torque``, ``reward`` (T,).
    """
    from elbow_jax.env.elbow import state_error

    env = env_of(policy, params, env)
    n_steps = int(params.max_steps_in_episode) if n_steps is None else n_steps
    obs0, state0 = env.reset(key, params)

    def body(carry, _):
        obs, state, pcarry = carry
        tau, pcarry = policy.act(pcarry, obs, state, params)
        tau = jnp.clip(tau, -params.torque_max, params.torque_max)
        applied = tau if disturbance is None else tau + disturbance(state.time * params.dt)
        obs, state, reward, _, info = env.step_torque(None, state, applied, params)
        reward = reward + params.beta * (applied**2 - tau**2)  # the policy pays for its own torque only
        return (obs, state, pcarry), (state.x, info["error"], tau, reward)

    _, (xs, err, tau, reward) = jax.lax.scan(body, (obs0, state0, policy.init(params)), None, length=n_steps)
    xs = jnp.concatenate([state0.x[None], xs], axis=0)
    err = jnp.concatenate([jnp.reshape(state_error(state0, params), (1,)).astype(err.dtype), err])
    time = jnp.arange(n_steps + 1) * params.dt
    return {
        "time": time,
        "theta": xs[:, 0],
        "theta_dot": xs[:, 1],
        "error": err,
        "theta_d": xs[:, 0] - err,
        "torque": tau,
        "reward": reward,
    }


def metrics(traj: dict, gamma: float = 0.99, band: float = DEFAULT_BAND_RAD) -> dict:
    """The metrics of the module docstring from a :func:`rollout` trajectory (jittable)."""
    e = traj["error"]
    n_states = e.shape[0]
    outside = jnp.abs(e) > band
    idx = jnp.arange(n_states)
    settle_idx = jnp.max(jnp.where(outside, idx + 1, 0))
    settled = settle_idx < n_states
    after = idx >= settle_idx
    ss_mse = jnp.sum(jnp.where(after, e**2, 0.0)) / jnp.maximum(jnp.sum(after), 1)
    direction = jnp.sign(traj["theta_d"][-1] - traj["theta"][0])
    overshoot = jnp.maximum(jnp.max((traj["theta"] - traj["theta_d"]) * direction), 0.0)
    discounts = gamma ** jnp.arange(traj["reward"].shape[0])
    dtau = jnp.diff(traj["torque"], axis=0)
    nan = jnp.asarray(jnp.nan, e.dtype)
    return {
        "mste": jnp.mean(e[1:] ** 2),
        "mste_with_initial": jnp.mean(e**2),
        "steady_state_mse": jnp.where(settled, ss_mse, nan),
        "settling_time": jnp.where(settled, traj["time"][jnp.minimum(settle_idx, n_states - 1)], nan),
        "overshoot": overshoot,
        "sum_abs_tau": jnp.sum(jnp.abs(traj["torque"])),
        "total_variation": jnp.sum(jnp.abs(dtau)),
        "n_switches": jnp.sum(jnp.abs(dtau) > SWITCH_NM).astype(e.dtype),
        "steady_state_rms": jnp.where(settled, jnp.sqrt(ss_mse), nan),
        "episode_return": jnp.sum(traj["reward"]),
        "discounted_return": jnp.sum(discounts * traj["reward"]),
    }


def evaluate(policy: Policy, params: EnvParams, key: jax.Array | None = None, gamma: float = 0.99,
             band: float = DEFAULT_BAND_RAD, env: ElbowEnv | None = None) -> tuple[dict, dict]:
    """Roll out ``policy`` once (on ``env``, see :func:`rollout`) and return ``(trajectory, metrics)``."""
    key = jax.random.PRNGKey(0) if key is None else key
    traj = rollout(policy, params, key, env=env)
    return traj, metrics(traj, gamma, band)


def power_fraction_above(tau, dt, hz: float):
    """Fraction of the power of ``τ - mean(τ)`` (one-sided ``rfft`` of the series of period ``dt`` s) at
    frequencies above ``hz`` (Hz); 0 when ``τ`` is constant (jittable). The suites' ``power_above_5hz``
    (:func:`elbow_jax.evaluation.rehab.episode_metrics`) and the in-scan pick's high-frequency term
    (:func:`elbow_jax.agents.evaluation.family_batch`) both use it."""
    x = tau - jnp.mean(tau)
    spectrum = jnp.abs(jnp.fft.rfft(x)) ** 2
    high = jnp.sum(jnp.where(jnp.fft.rfftfreq(tau.shape[0]) / dt > hz, spectrum, 0.0))
    varies = jnp.sum(x**2) > 1e-10 * jnp.sum(tau**2)  # a constant's rounding residue is not a spectrum
    return jnp.where(varies, high / jnp.where(varies, jnp.sum(spectrum), 1.0), 0.0)
