"""The hybrid's residual as a controller with memory: a first-order low-pass on its output, and a price on its rate.

:class:`~elbow_jax.agents.hybrid.HybridConfig`'s ``residual_filter_hz = f > 0`` commands
``τ_k = clip(law_k + r̄_k)`` with ``r̄_k = r̄_{k-1} + a·(net_k - r̄_{k-1})``, ``a = 1 - exp(-2π f dt)`` and
``r̄ = 0`` at every reset: the residual's power above ``f`` is cut at its source (it passes encoder rounding and
the velocity filter's noise on), the law's path is untouched. ``residual_rate_scale = c > 0`` adds
``c · beta_rate · ((r̄_k - r̄_{k-1})/dt)²`` to the training cost: a price on the residual's own torque rate beside
the recipe's price on the total (a training-only change).

APG's loop (:func:`elbow_jax.agents.apg.make_loop`) trains memoryless ``act(obs) -> action`` policies, so the
filter's state rides in the env: :class:`CarryEnv` wraps the law's env, appends ``r̄_{k-1}`` (N·m) to the
observation and takes a two-entry action ``[τ, s·r̄_k]`` (``s = √c``, or :data:`NEGLIGIBLE` without a price, so the
loop's torque-rate cost on the action, summed over its entries, prices the total torque as before plus
``c·beta_rate`` on the residual's rate). The env sees ``τ`` alone. Off (both 0) the hybrid never builds it.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
from flax import struct

NEGLIGIBLE = 1e-3  # the second action entry's scale without a price: its rate is priced at 1e-6 of the total's


def alpha(cutoff_hz: float, dt_s):
    """The filter's step ``a = 1 - exp(-2π f dt)`` (1, no filter, at ``f = 0``)."""
    if cutoff_hz <= 0:
        return 1.0
    return 1.0 - jnp.exp(-2.0 * math.pi * cutoff_hz * jnp.asarray(dt_s))


def action_scale(rate_scale: float) -> float:
    """``s``: the second action entry is ``s·r̄`` (N·m), so its rate is priced at ``s² = c`` times the total's."""
    return math.sqrt(rate_scale) if rate_scale > 0 else NEGLIGIBLE


@struct.dataclass
class CarryState:
    """The wrapped env's state and the residual's last filtered output ``rf_nm`` (N·m, shape ``(1,)``)."""

    inner: object
    rf_nm: jnp.ndarray

    @property
    def time(self):
        return self.inner.time


class CarryEnv:
    """``env`` with the filter state: observations ``[obs, r̄_{k-1}]``, actions ``[τ, s·r̄_k]`` (see the module)."""

    def __init__(self, env, scale: float):
        self.env, self.scale = env, float(scale)
        self.obs_shape = (env.obs_shape[0] + 1,)
        self.action_dim = 2

    def __getattr__(self, name):  # the rest (torque_bounds, default_params, ...) is the wrapped env's
        return getattr(self.env, name)

    def _pack(self, obs, state, rf):
        return jnp.concatenate([obs, rf.astype(obs.dtype)], -1), CarryState(state, rf)

    def reset(self, key, params):
        obs, state = self.env.reset(key, params)
        return self._pack(obs, state, jnp.zeros((1,), obs.dtype))

    def step_env(self, key, state: CarryState, action, params):
        obs, inner, reward, terminated, info = self.env.step_env(key, state.inner, action[..., :1], params)
        return (*self._pack(obs, inner, action[..., 1:] / self.scale), reward, terminated, info)

    def step(self, key, state: CarryState, action, params):
        obs, inner, reward, terminated, truncated, info = self.env.step(key, state.inner, action[..., :1], params)
        rf = jnp.where(terminated | truncated, 0.0, action[..., 1:] / self.scale)  # a new episode starts at 0
        return (*self._pack(obs, inner, rf), reward, terminated, truncated, info)


def make_act(law, residual, env, cutoff_hz: float, scale: float):
    """``act(gain_params, net_params, obs_ext, env_params) -> [τ, s·r̄]`` of the :class:`CarryEnv` (``law``,
    ``residual`` as :func:`elbow_jax.agents.hybrid.make_act` builds them, on the law's observation)."""

    def act(g, w, obs_ext, env_params):
        obs, rf_prev = obs_ext[..., :-1], obs_ext[..., -1:]
        rf = rf_prev + alpha(cutoff_hz, env_params.dt) * (residual(w, obs) - rf_prev)
        tau = jnp.clip(law(g, obs, env_params) + rf, *env.torque_bounds(env_params))
        return jnp.concatenate([tau, scale * rf], -1)

    return act
