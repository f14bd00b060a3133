"""Greedy evaluation inside the training scan, and the best parameters kept so far.

Every ``eval_every`` episodes (and at the last one) a learner runs one greedy
episode of its current parameters with no host round trip. The best
parameters by greedy return (the MDP's objective) are kept in the carry.
The episode counter comes from the scan's ``xs``, so under vmap the ``cond``
stays a real branch.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct

EVAL_SEED = 10_007  # the key of the evaluation episode; training never uses it


@struct.dataclass
class Best:
    """Best greedy parameters so far: ``params``, their ``eval_return``, ``eval_mste`` (rad²), ``episode``."""

    params: Any
    eval_return: jax.Array
    eval_mste: jax.Array
    episode: jax.Array


def init_best(params) -> Best:
    """Nothing evaluated yet: return -inf, MSTE NaN, episode -1 (``params`` are the initial ones)."""
    return Best(params, jnp.float32(-jnp.inf), jnp.float32(jnp.nan), jnp.int32(-1))


def greedy_episode(env, act: Callable, env_params, n_steps: int, key=None):
    """``(mste_rad2, return)`` of one episode of ``act(obs) -> action`` from ``env.reset`` (no auto-reset).

    MSTE is the mean over the ``n_steps`` states reached of Σ e² over the error's entries.
    """
    key = jax.random.PRNGKey(EVAL_SEED) if key is None else key
    k_reset, k_steps = jax.random.split(key)
    obs, state = env.reset(k_reset, env_params)

    def body(carry, k):
        obs, state = carry
        obs, state, reward, _, info = env.step_env(k, state, act(obs), env_params)
        return (obs, state), (reward, jnp.sum(jnp.reshape(info["error"], (-1,)) ** 2))

    _, (reward, err2) = jax.lax.scan(body, (obs, state), jax.random.split(k_steps, n_steps))
    return jnp.mean(err2), jnp.sum(reward)


def is_eval_episode(episode, eval_every: int, n_episodes: int):
    """True every ``eval_every`` episodes (0-based index ``k·eval_every - 1``) and at the last one."""
    return ((episode + 1) % eval_every == 0) | (episode == n_episodes - 1)


def maybe_evaluate(best: Best, params, episode, eval_every: int, n_episodes: int, evaluate: Callable):
    """``(best, eval_mste, eval_return)`` after an episode; NaNs when this episode is not evaluated.

    ``evaluate(params) -> (mste, return)``. Ties keep the earlier parameters.
    """
    def run(best):
        mste, ret = evaluate(params)
        better = ret > best.eval_return
        new = Best(params, ret.astype(jnp.float32), mste.astype(jnp.float32), jnp.int32(episode))
        return jax.tree.map(lambda n, o: jnp.where(better, n, o), new, best), mste, ret

    def skip(best):
        nan = jnp.float32(jnp.nan)
        return best, nan, nan

    best, mste, ret = jax.lax.cond(is_eval_episode(episode, eval_every, n_episodes), run, skip, best)
    return best, mste.astype(jnp.float32), ret.astype(jnp.float32)


def select(best: Best, final, which: str = "best"):
    """The ``"best"`` evaluated parameters (``final`` if none was evaluated yet) or the ``"final"`` ones."""
    if which not in ("best", "final"):
        raise ValueError(f"which must be 'best' or 'final', got {which!r}")
    if which == "final":
        return final
    return jax.tree.map(lambda b, f: jnp.where(best.episode >= 0, b, f), best.params, final)
