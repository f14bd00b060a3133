"""The differentiable objective of APG's truncated windows: the window cost, its torque-rate term and its time weight.

:mod:`.apg`'s loop differentiates :func:`rate_window_cost` through the simulator for every policy family it trains
(the MLP, the tuned laws of :mod:`.tuned`, the hybrid of :mod:`.hybrid`); :func:`window_cost` is the same cost
without the rate term. Pure functions of the env, a policy ``act(obs) -> action`` and a batch of env states.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def torque_rate_cost(tau, prev_tau, dt, beta_rate):
    """``beta_rate · Σ_j ((τ_j - τ_prev,j)/dt)²`` over the last axis (``beta_rate`` 1/(N·m/s)², τ N·m, ``dt`` s).

    The torque-rate training cost of APG's loop (:mod:`.apg`, and through it :mod:`.tuned` and :mod:`.hybrid`):
    Δτ is the commanded torque's change from the previous step's command (0 N·m after a reset, where the actuator rests). Scaling: at dt 0.02 s a
    0.1 N·m step costs ``beta_rate · 25``, so ``beta_rate = 4e-5`` prices it as the env's ``β = 1e-3`` prices a
    1 N·m hold for one step, and a ±0.5 N·m sign flip every step (25 Hz chatter, |Δτ|/dt = 50 N·m/s) costs
    ``beta_rate · 2500`` per step. It is a training cost only: the greedy evaluations keep the env's reward."""
    return beta_rate * jnp.sum(((tau - prev_tau) / dt) ** 2, -1)


def reward_weight(time, dt, window_s, early_weight):
    """The training cost's weight of a step's reward: 1 where the state it reaches, at ``(time + 1)·dt`` s into
    the episode (``time`` the step counter before the step), is at or after ``window_s`` s, else ``early_weight``.

    With ``window_s = 0`` every weight is exactly 1 (the plain cost, bit-identical). Where it is 2 s and
    ``early_weight`` small, the cost is the suites' metric window (RMS after 2 s,
    :data:`elbow_jax.env.suite_families.WINDOW_S`) rather than the whole episode, whose large steps' saturated
    transients otherwise dominate it; the actions before the window still pay for the errors they cause in it."""
    reached_steps = time + 1  # compared in steps, to a thousandth of one: float32 rounds 5 · 0.02 below 0.1
    return jnp.where(reached_steps >= window_s / dt - 1e-3, 1.0, early_weight)


def rate_window_cost(env, act, obs, env_state, prev_tau, keys, env_params, gamma=1.0, beta_rate=0.0,
                     window_s=0.0, early_weight=1.0, window_price=None):
    """``(cost, (obs, env_state, prev_tau, reward, err2, rate_cost))``: :func:`window_cost` plus
    :func:`torque_rate_cost` per step, from each env's last command ``prev_tau`` (N·m, ``(n_envs, action_dim)``);
    also the last commands where the window ends (0 where an episode ended) and the per-step rate costs.
    Each step's reward is weighted by :func:`reward_weight` (``window_s`` s, ``early_weight``) in the cost;
    the returned rewards are not. ``window_price`` (None: none, the cost as before) adds
    ``window_price(torques, dones)`` to the cost: the window's motor torques ``info["torque"]`` and whether each
    step ended its episode, both stacked (T, n_envs, ...) (:mod:`.spectral_price`)."""
    step_all = jax.vmap(env.step, in_axes=(0, 0, 0, None))

    def step(carry, k):
        obs, s, prev = carry
        tau = act(obs)
        rate = torque_rate_cost(tau, prev, env_params.dt, beta_rate)
        w = reward_weight(s.time, env_params.dt, window_s, early_weight)
        obs, s, reward, term, trunc, info = step_all(k, s, tau, env_params)
        prev = jnp.where((term | trunc)[:, None], jnp.zeros_like(tau), tau)
        err2 = jnp.sum(jnp.reshape(info["error"] ** 2, (reward.shape[0], -1)), -1)
        out = (reward, err2, rate, w.astype(reward.dtype) * reward)
        return (obs, s, prev), out if window_price is None else out + (info["torque"], term | trunc)

    (obs, env_state, prev), outs = jax.lax.scan(step, (obs, env_state, prev_tau), keys)
    reward, err2, rate_cost, weighted = outs[:4]
    weight = jnp.asarray(gamma, reward.dtype) ** jnp.arange(reward.shape[0], dtype=reward.dtype)
    cost = jnp.sum(weight * jnp.mean(rate_cost - weighted, 1)) / jnp.sum(weight)
    if window_price is not None:
        cost = cost + window_price(*outs[4:])
    return cost, (obs, env_state, prev, reward, err2, rate_cost)


def window_cost(env, act, obs, env_state, keys, env_params, gamma=1.0):
    """``(cost, (obs, env_state, reward, err2))``: the discounted mean negated reward
    ``Σ_t γ^t mean_envs(-r_t) / Σ_t γ^t`` of ``keys.shape[0]`` steps of ``act(obs) -> action`` on a batch of
    envs from ``(obs, env_state)`` (``keys``: (steps, n_envs)), where they end, and the per-step rewards and
    squared errors (rad²). Differentiable in whatever ``act`` closes over (:func:`rate_window_cost` without
    the rate cost)."""
    prev = jnp.zeros((obs.shape[0], env.action_dim), obs.dtype)
    cost, (obs, env_state, _, reward, err2, _) = rate_window_cost(env, act, obs, env_state, prev, keys, env_params,
                                                                  gamma, 0.0)
    return cost, (obs, env_state, reward, err2)
