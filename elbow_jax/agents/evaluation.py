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

**Runs on a task distribution** (``env_params.task`` not None: ``--task mixed`` and the other drawn families) pick
on the held-out suite's terms instead (:func:`family_batch`): the batch is ``n`` episodes of each of the suite's
family distributions (:data:`elbow_jax.env.suite_families.SUITE_FAMILIES`, keys from :data:`EVAL_SEED` folded with
the family's index: not the suite's ``SUITE_SEED``, which stays held out; the run's own patients), and the score
(:attr:`Best.eval_score`) is minus the mean over families, weighted as the training mixture weights them, of the
log of each family's median RMS error after 2 s (the suite's metric). The last evaluation (the final parameters)
replaces the best unless the best scores more than :data:`FINAL_MARGIN` higher and is no worse on any family
(:attr:`Best.eval_families`): ``best`` differs from ``final`` only where the validation batch says it is clearly
better overall and no worse anywhere. Why: the training mixture is not the suite's
families, and the late iterates of an annealed run differ by less than a 16-episode batch resolves, so a pick on
the training distribution's return lost to ``final`` on the suite (issue 22). Fixed-task runs (the paper's) and
patients-only runs keep the return rule above, bit for bit. An optional term (``hf``, off by default; a learner's
loop passes it, :func:`elbow_jax.agents.apg.make_loop`'s ``pick``) also charges each family its median share of
torque power above a cutoff, the suites' second target (issue 20).
"""

from __future__ import annotations

import functools
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from elbow_jax.agents import eval_keys as eval_keys_np
from elbow_jax.env.evaluate import power_fraction_above

EVAL_SEED = 10_007  # the key of the evaluation episodes; training never uses it
SCOPE = "in_scan_evaluation"  # the evaluation's name scope: its ops' op_name (benchmarks/compile_time counts them)
EVAL_EPISODES = 16  # the evaluation batch when the env draws tasks or patients (eval_episodes = 0)
# Task-distribution runs: the final parameters stay the pick unless the best's score (minus a mean log RMS) is
# higher by more than this (about 3 % in RMS) and no family's is lower. Chosen before measuring, not tuned.
FINAL_MARGIN = 0.03
# The suite's families (suite_families.SUITE_FAMILIES, in order) as the training mixture's family names (tasks.FAMILIES).
SUITE_AS_TRAINING = ("steps", "reaches", "sinusoids", "submovements", "paper")
SHORTFALL_WEIGHT = 100.0  # hf's reference term: a 1 % shortfall on one family outweighs a 2.7x better RMS elsewhere


@struct.dataclass
class Best:
    """Best greedy parameters so far: ``params``, their ``eval_return``, ``eval_mste`` (rad²), ``episode``, and
    ``eval_score``, what the pick compares (the return on a fixed task, :func:`family_batch`'s score on a task
    distribution), and ``eval_families``, the score's per-family terms (zeros on a fixed task)."""

    params: Any
    eval_return: jax.Array
    eval_mste: jax.Array
    episode: jax.Array
    eval_score: jax.Array
    eval_families: jax.Array


def init_best(params) -> Best:
    """Nothing evaluated yet: return and score -inf, MSTE NaN, episode -1 (``params`` are the initial ones)."""
    return Best(params, jnp.float32(-jnp.inf), jnp.float32(jnp.nan), jnp.int32(-1), jnp.float32(-jnp.inf),
                jnp.zeros(len(SUITE_AS_TRAINING), jnp.float32))


def greedy_episode(env, act: Callable, env_params, n_steps: int, key=None, weight: Callable | None = None):
    """``(mste_rad2, return)`` of one episode of ``act(obs) -> action`` from ``env.reset`` (no auto-reset).

    MSTE is the mean over the ``n_steps`` states reached of Σ e² over the error's entries. ``weight(time)``, if
    given, weights each step's reward in the return by the step counter before it (a learner's reward window,
    :func:`elbow_jax.agents.objective.reward_weight`); None: the plain sum.
    """
    err2, ret = _episode(env, act, env_params, n_steps, key, weight)
    return jnp.mean(err2), ret


def _episode(env, act: Callable, env_params, n_steps: int, key=None, weight: Callable | None = None,
             torque: bool = False, split_keys=None):
    """``(err2 per step (n_steps,), return)`` of :func:`greedy_episode`'s episode; with ``torque`` (static) also the
    motor torque of each step (``info["torque"]``'s first entry, N·m, (n_steps,)). ``split_keys``: ``key``'s
    ``jax.random.split`` (its reset key and step key) already made (None: split here)."""
    key = jax.random.PRNGKey(EVAL_SEED) if key is None else key
    k_reset, k_steps = jax.random.split(key) if split_keys is None else split_keys
    obs, state = env.reset(k_reset, env_params)

    def body(carry, k):
        obs, state = carry
        w = None if weight is None else weight(state.time)
        obs, state, reward, _, info = env.step_env(k, state, act(obs), env_params)
        reward = reward if w is None else w * reward
        out = (reward, jnp.sum(jnp.reshape(info["error"], (-1,)) ** 2))
        return (obs, state), out + ((jnp.reshape(info["torque"], (-1,))[0],) if torque else ())

    _, (reward, err2, *tau) = jax.lax.scan(body, (obs, state), jax.random.split(k_steps, n_steps))
    return (err2, jnp.sum(reward)) + ((tau[0],) if torque else ())


def on_families(env_params) -> bool:
    """Static: whether the evaluation plays the suite's families (an elbow env drawing a task per episode: its
    ``task`` a :class:`~elbow_jax.env.tasks.TaskDistribution`; the arm's ``task`` is another thing)."""
    from elbow_jax.env import tasks

    return isinstance(getattr(env_params, "task", None), tasks.TaskDistribution)


def family_keys(n: int):
    """``(n_families, n)`` keys of :func:`family_batch`: :data:`EVAL_SEED` folded with each family's index."""
    return _family_keys(n)[0]


def _family_keys(n: int):
    """``(keys, reset keys, step keys)``, each ``(n_families, n, 2)`` uint32 constants: :func:`family_keys` and
    their ``jax.random.split`` into each episode's reset and step keys, as :func:`_episode` splits them.

    NumPy, outside any trace (:mod:`elbow_jax.agents.eval_keys`, the same bits as ``jax.random``): they depend on
    :data:`EVAL_SEED` and ``n`` only, so a program holds them as constants instead of compiling 11 threefry loops
    (a fold-in and a split per family, the per-episode split) into the in-scan evaluation. ``jax.random`` where
    jax draws keys another way (:func:`elbow_jax.agents.eval_keys.available`)."""
    return _keys(n, True)


def _keys(n: int, families: bool):
    """:func:`_family_keys` (``families``) or :func:`_eval_keys`: NumPy constants (:func:`_np_keys`) where
    :func:`elbow_jax.agents.eval_keys.available`, else the same derivation with ``jax.random``."""
    if eval_keys_np.available():
        return _np_keys(n, families, eval_keys_np.mode())
    key = jax.random.PRNGKey(EVAL_SEED)
    if families:
        keys = jnp.stack([jax.random.split(jax.random.fold_in(key, i), n) for i in range(len(SUITE_AS_TRAINING))])
    else:
        keys = key[None] if n == 1 else jax.random.split(key, n)
    split_each, batch = jax.random.split, (slice(None),) * (2 if families else 1)  # (n_families, n) or (n,)
    for _ in batch:
        split_each = jax.vmap(split_each)
    split = split_each(keys)
    return keys, split[batch + (0,)], split[batch + (1,)]


@functools.lru_cache(maxsize=None)
def _np_keys(n: int, families: bool, mode):
    """:func:`_family_keys` (``families``) or :func:`_eval_keys` in NumPy, read-only, cached per jax key mode."""
    key = eval_keys_np.prng_key(EVAL_SEED)
    if families:
        keys = np.stack([eval_keys_np.split(eval_keys_np.fold_in(key, i), n) for i in range(len(SUITE_AS_TRAINING))])
    else:
        keys = key[None] if n == 1 else eval_keys_np.split(key, n)
    out = (keys, *np.moveaxis(eval_keys_np.split_each(keys), -2, 0))
    for a in out:
        a.setflags(write=False)
    return out


def _family_runs(env, act: Callable, env_params, n_steps: int, n: int, weight: Callable | None, hz):
    """Per family and episode (each ``(n_families, n)``): MSTE, return, the suite's RMS after 2 s and (``hz``
    static, else None) the motor torque's share of power above ``hz`` Hz."""
    from elbow_jax.env import suite_families as suite

    with jax.ensure_compile_time_eval():  # constants, and validated: family() checks concrete values
        dists = [suite.family_distribution(f) for f in suite.SUITE_FAMILIES]
        dists = jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x, jnp.result_type(*xs)) for x in xs]), *dists)

    def episode(dist, k_reset, k_steps):
        err2, ret, *tau = _episode(env, act, env_params.replace(task=dist), n_steps, None, weight, hz is not None,
                                   (k_reset, k_steps))
        t = jnp.arange(1, n_steps + 1) * env_params.dt  # the time after each step, as the suite's window has it
        start = jnp.where(n_steps * env_params.dt > suite.WINDOW_S, suite.WINDOW_S - 1e-9, 0.0)  # short: all
        after = t >= start
        rms = jnp.sqrt(jnp.sum(jnp.where(after, err2, 0.0)) / jnp.maximum(jnp.sum(after), 1))
        return (jnp.mean(err2), ret, rms) + ((power_fraction_above(tau[0], env_params.dt, hz),)
                                             if tau else ())

    _, k_reset, k_steps = _family_keys(n)
    mste, ret, rms, *frac = jax.vmap(lambda d, kr, ks: jax.vmap(lambda r, s: episode(d, r, s))(kr, ks))(
        dists, k_reset, k_steps)
    return mste, ret, rms, (frac[0] if frac else None)


def _log_medians(rms, frac):
    """``(log median RMS, log median share)`` per family (the share's None without one)."""
    log_rms = jnp.log(jnp.maximum(jnp.median(rms, axis=1), 1e-12))
    return log_rms, None if frac is None else jnp.log(jnp.maximum(jnp.median(frac, axis=1), 1e-12))


def family_log_medians(env, act: Callable, env_params, n_steps: int, n: int, hz: float):
    """``(2, n_families)``: ``act``'s log median RMS after 2 s and log median share of power above ``hz`` Hz on
    :func:`family_batch`'s episodes: the reference ``ref`` of its ``hf = (hz, w, ref)``."""
    _, _, rms, frac = _family_runs(env, act, env_params, n_steps, n, None, hz)
    return jnp.stack(_log_medians(rms, frac))


def family_batch(env, act: Callable, env_params, n_steps: int, n: int, weight: Callable | None = None,
                 hf: tuple | None = None):
    """``(mste_rad2, return, score, per_family)`` of ``act`` on ``n`` episodes of each of the suite's family
    distributions.

    MSTE and return are means over all the episodes; ``per_family`` is minus the log of each family's median RMS
    error after 2 s (0 where the mixture does not weight the family), ``score`` their mean weighted by the training
    mixture's ``task.weights`` of each family (equal weights if it gives none of them any); the RMS is the suite's
    ``rms_after_2s`` (:func:`elbow_jax.evaluation.rehab.episode_metrics`; over the whole episode when it is no longer than 2 s).
    ``hf = (hz, w)`` (None: none, the terms above bit for bit) also charges each family ``w`` times the log of its
    median fraction of the motor torque's power above ``hz`` (static) Hz, the suite's ``power_above_5hz``
    (:func:`elbow_jax.env.evaluate.power_fraction_above`): with ``w`` (traced) > 0 the pick trades tracking
    against high-frequency torque, a relative change in either counting alike at ``w = 1``. ``hf = (hz, w, ref)``,
    ``ref`` (2, n_families) a reference controller's log median RMS and log median share on the same batch (None:
    none), also charges :data:`SHORTFALL_WEIGHT` times each family's shortfall in log against it (0 where both are
    no worse): the pick then prefers, before anything else, parameters that meet the reference on both."""
    from elbow_jax.env import tasks

    mste, ret, rms, frac = _family_runs(env, act, env_params, n_steps, n, weight, None if hf is None else hf[0])
    w = jnp.asarray(env_params.task.weights)[..., np.asarray([tasks.FAMILIES.index(f) for f in SUITE_AS_TRAINING])]
    w = jnp.where(jnp.sum(w) > 0, w, 1.0)
    log_rms, log_frac = _log_medians(rms, frac)
    term = -log_rms
    if frac is not None:
        if len(hf) > 2 and hf[2] is not None:  # shortfall against a reference's (2, n_families) log RMS, log share
            short = jax.nn.relu(-term - hf[2][0]) + jax.nn.relu(log_frac - hf[2][1])
            term = term - SHORTFALL_WEIGHT * short
        term = term - hf[1] * log_frac
    per_family = jnp.where(w > 0, term, 0.0)
    return jnp.mean(mste), jnp.mean(ret), jnp.sum(w * per_family) / jnp.sum(w), per_family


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
    return _eval_keys(n)[0]


def _eval_keys(n: int):
    """``(keys, reset keys, step keys)`` of :func:`eval_keys` (``(n, 2)`` uint32 each, the last two each key's
    ``jax.random.split`` as :func:`_episode` splits it): NumPy constants where :mod:`~elbow_jax.agents.eval_keys`
    applies (see :func:`_family_keys`), else ``jax.random``."""
    return _keys(n, False)


def greedy_batch(env, act: Callable, env_params, n_steps: int, eval_episodes: int = 0,
                 weight: Callable | None = None, hf: tuple | None = None):
    """``(mste_rad2, return)``: the means over the :func:`eval_keys` batch of :func:`greedy_episode` (``weight``
    its reward weights); on a task distribution :func:`family_batch`'s ``(mste_rad2, return, score, per_family)``,
    ``n`` episodes per family (``hf``: its high-frequency term, task distributions only).

    ``eval_episodes`` resolves by :func:`n_eval_episodes`. One episode is :func:`greedy_episode` with
    ``PRNGKey(EVAL_SEED)``, not vmapped (bit-identical to the single-episode evaluation). The keys' splits are
    constants (:func:`_eval_keys`): the same keys as :func:`greedy_episode` splits, not drawn in the program.
    """
    n = n_eval_episodes(eval_episodes, env_params)
    if on_families(env_params):
        return family_batch(env, act, env_params, n_steps, n, weight, hf)
    if hf is not None:
        raise ValueError("the pick's high-frequency term (hf) needs a task distribution (the suite's families)")
    _, k_reset, k_steps = _eval_keys(n)

    def one(kr, ks):
        err2, ret = _episode(env, act, env_params, n_steps, None, weight, split_keys=(kr, ks))
        return jnp.mean(err2), ret

    if n == 1:
        return one(k_reset[0], k_steps[0])
    mste, ret = jax.vmap(one)(k_reset, k_steps)
    return jnp.mean(mste), jnp.mean(ret)


def is_eval_episode(episode, eval_every: int, n_episodes: int):
    """True every ``eval_every`` episodes (0-based index ``k·eval_every - 1``) and at the last one."""
    return ((episode + 1) % eval_every == 0) | (episode == n_episodes - 1)


def maybe_evaluate(best: Best, params, episode, eval_every: int, n_episodes: int, evaluate: Callable):
    """``(best, eval_mste, eval_return)`` after an episode; NaNs when this episode is not evaluated.

    ``evaluate(params) -> (mste, return)`` (a :func:`greedy_batch`: batch means), scored by the return; or
    ``(mste, return, score, per_family)`` (:func:`family_batch`), scored by ``score``; there the last evaluation
    replaces the best unless the best's score is more than :data:`FINAL_MARGIN` higher and none of its
    ``per_family`` is lower than the last's (a NaN score never replaces). Ties keep the earlier parameters.
    """
    def run(best):
        with jax.named_scope(SCOPE):  # names the evaluation's ops (metadata only: the program is the same)
            mste, ret, *scored = evaluate(params)
        if scored:
            score, fams = (x.astype(jnp.float32) for x in scored)
            keep = ((best.eval_score - score > FINAL_MARGIN) & jnp.all(best.eval_families >= fams)) | jnp.isnan(score)
            better = jnp.where(episode == n_episodes - 1, ~keep, score > best.eval_score)
        else:
            score, fams = ret.astype(jnp.float32), best.eval_families
            better = ret > best.eval_return
        new = Best(params, ret.astype(jnp.float32), mste.astype(jnp.float32), jnp.int32(episode), score, fams)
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
