"""Greedy evaluation inside the training scan, and the best parameters kept so far.

Every ``eval_every`` episodes (and at the last one) a learner scores its
current parameters on a fixed batch of greedy episodes (:func:`greedy_batch`,
vmapped, no host round trip): ``eval_episodes`` episodes from keys derived from
:data:`EVAL_SEED` alone, so every evaluation of every run and seed plays the
same movements and patients, drawn from the training distribution by a key no
training uses. The score is the batch mean of the return (and of the MSTE); the
best parameters by that mean return (the MDP's objective) are kept in the
carry. ``eval_episodes = 0`` (every learner's default) means
:data:`EVAL_EPISODES` when the env draws a task or a patient per episode (its
params carry a ``task`` distribution or a ``population``; the arm always draws
its targets) and one episode on a fixed task (the paper's), whose key and score
are those of the single episode evaluated before batches existed. The episode
counter comes from the scan's ``xs``, so under vmap the ``cond`` stays a real
branch.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct

EVAL_SEED = 10_007  # the key of the evaluation episodes; training never uses it
EVAL_EPISODES = 16  # the evaluation batch when the env draws tasks or patients (eval_episodes = 0)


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


def greedy_episode(env, act: Callable, env_params, n_steps: int, key=None, weight: Callable | None = None):
    """``(mste_rad2, return)`` of one episode of ``act(obs) -> action`` from ``env.reset`` (no auto-reset).

    MSTE is the mean over the ``n_steps`` states reached of Σ e² over the error's entries. ``weight(time)``, if
    given, weights each step's reward in the return by the step counter before it (a learner's reward window,
    :func:`elbow_jax.agents.objective.reward_weight`); None: the plain sum.
    """
    key = jax.random.PRNGKey(EVAL_SEED) if key is None else key
    k_reset, k_steps = jax.random.split(key)
    obs, state = env.reset(k_reset, env_params)

    def body(carry, k):
        obs, state = carry
        w = None if weight is None else weight(state.time)
        obs, state, reward, _, info = env.step_env(k, state, act(obs), env_params)
        reward = reward if w is None else w * reward
        return (obs, state), (reward, jnp.sum(jnp.reshape(info["error"], (-1,)) ** 2))

    _, (reward, err2) = jax.lax.scan(body, (obs, state), jax.random.split(k_steps, n_steps))
    return jnp.mean(err2), jnp.sum(reward)


def n_eval_episodes(eval_episodes: int, env_params) -> int:
    """The (static) evaluation batch: ``eval_episodes`` if positive, else :data:`EVAL_EPISODES` when
    ``env_params`` draw a task or a patient per episode (a ``task`` or ``population`` that is not None), else 1."""
    if eval_episodes > 0:
        return int(eval_episodes)
    draws = any(getattr(env_params, name, None) is not None for name in ("task", "population"))
    return EVAL_EPISODES if draws else 1


def eval_keys(n: int):
    """The keys of the ``n`` evaluation episodes, from :data:`EVAL_SEED` only: ``PRNGKey(EVAL_SEED)`` itself
    for one episode (the key of the single evaluation episode), its ``n``-way split otherwise."""
    key = jax.random.PRNGKey(EVAL_SEED)
    return key[None] if n == 1 else jax.random.split(key, n)


def greedy_batch(env, act: Callable, env_params, n_steps: int, eval_episodes: int = 0,
                 weight: Callable | None = None):
    """``(mste_rad2, return)``: the means over the :func:`eval_keys` batch of :func:`greedy_episode` (``weight``
    its reward weights).

    ``eval_episodes`` resolves by :func:`n_eval_episodes`. One episode is :func:`greedy_episode` with
    ``PRNGKey(EVAL_SEED)``, not vmapped (bit-identical to the single-episode evaluation).
    """
    n = n_eval_episodes(eval_episodes, env_params)
    if n == 1:
        return greedy_episode(env, act, env_params, n_steps, jax.random.PRNGKey(EVAL_SEED), weight)
    mste, ret = jax.vmap(lambda k: greedy_episode(env, act, env_params, n_steps, k, weight))(eval_keys(n))
    return jnp.mean(mste), jnp.mean(ret)


def is_eval_episode(episode, eval_every: int, n_episodes: int):
    """True every ``eval_every`` episodes (0-based index ``k·eval_every - 1``) and at the last one."""
    return ((episode + 1) % eval_every == 0) | (episode == n_episodes - 1)


def maybe_evaluate(best: Best, params, episode, eval_every: int, n_episodes: int, evaluate: Callable):
    """``(best, eval_mste, eval_return)`` after an episode; NaNs when this episode is not evaluated.

    ``evaluate(params) -> (mste, return)`` (a :func:`greedy_batch`: batch means). Ties keep the earlier parameters.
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
