"""The in-scan evaluation's keys are NumPy constants (agents.eval_keys): the same bits as jax.random, the same
evaluation numbers as keys drawn in the program, and no threefry loop left in the evaluation's program but the
per-step split (issue 22: the exo option set's cold compile)."""

import dataclasses
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax.agents import apg, eval_keys, evaluation, networks
from elbow_jax.cli import task_flags

OPTIONS, CHANGES = task_flags.env_options_from_flags(task="mixed")
MIX = apg.APGConfig(hidden=(8,), n_envs=2, unroll_steps=5, n_episodes=2, steps_per_episode=12, eval_every=1,
                    env_options=tuple(sorted(OPTIONS.items())))
HP_MIX = apg.make_hparams(MIX, lr=3e-2, alpha=10.0, alpha_abs=10.0, **CHANGES)
OPTIONS_PAT, CHANGES_PAT = task_flags.env_options_from_flags(task="paper", patients="0.3")


@pytest.fixture
def partitionable():
    """Restores ``jax_threefry_partitionable`` after a test that flips it."""
    before = jax.config.jax_threefry_partitionable
    yield
    jax.config.update("jax_threefry_partitionable", before)


@pytest.mark.parametrize("mode", [True, False])
def test_numpy_threefry_keys_equal_jax_random(mode, partitionable):
    jax.config.update("jax_threefry_partitionable", mode)
    assert eval_keys.available()
    for seed in (0, evaluation.EVAL_SEED, 2**32 - 1):
        key = jax.random.PRNGKey(seed)
        np.testing.assert_array_equal(eval_keys.prng_key(seed), np.asarray(key))
        for data in (0, 2**31 + 5):
            folded = jax.random.fold_in(key, data)
            np.testing.assert_array_equal(eval_keys.fold_in(eval_keys.prng_key(seed), data), np.asarray(folded))
            for num in (1, 3, 16):
                np.testing.assert_array_equal(eval_keys.split(np.asarray(folded), num),
                                              np.asarray(jax.random.split(folded, num)))
    keys = np.asarray(jax.random.split(jax.random.PRNGKey(7), 6)).reshape(2, 3, 2)
    np.testing.assert_array_equal(eval_keys.split_each(keys), np.asarray(jax.vmap(jax.vmap(jax.random.split))(keys)))
    with pytest.raises(ValueError, match="seed"):
        eval_keys.prng_key(-1)


def test_constant_keys_are_the_keys_the_program_would_draw(partitionable):
    for mode in (True, False):
        jax.config.update("jax_threefry_partitionable", mode)
        key = jax.random.PRNGKey(evaluation.EVAL_SEED)
        want = jnp.stack([jax.random.split(jax.random.fold_in(key, i), 3) for i in range(5)])
        np.testing.assert_array_equal(evaluation.family_keys(3), np.asarray(want))
        np.testing.assert_array_equal(evaluation.eval_keys(4), np.asarray(jax.random.split(key, 4)))
        np.testing.assert_array_equal(evaluation.eval_keys(1), np.asarray(key)[None])
        _, k_reset, k_steps = evaluation._family_keys(3)
        split = np.asarray(jax.vmap(jax.vmap(jax.random.split))(want))
        np.testing.assert_array_equal(k_reset, split[:, :, 0])
        np.testing.assert_array_equal(k_steps, split[:, :, 1])


def _act(config, hp):
    env = apg.make_env(config)
    apply = networks.flat_apply(apg.make_actor(config, env.action_dim), env.obs_shape[0])
    flat = networks.init_flat(apg.make_actor(config, env.action_dim), jax.random.PRNGKey(4), env.obs_shape[0]) * 20
    return env, lambda obs: apg.squash(apply(flat, obs), *env.torque_bounds(hp.env))


def _both(monkeypatch, f):
    """``f()`` jitted with the keys as constants and with them drawn by ``jax.random`` in the program (a new
    function each: jax caches a trace by the function)."""
    const = jax.device_get(jax.jit(lambda: f())())
    with monkeypatch.context() as m:
        m.setattr(eval_keys, "available", lambda: False)
        drawn = jax.device_get(jax.jit(lambda: f())())
    return const, drawn


@pytest.mark.slow  # two compiles of the five-family batch (about 10 s)
def test_family_batch_same_bits_with_constant_keys(monkeypatch):
    env, act = _act(MIX, HP_MIX)
    const, drawn = _both(monkeypatch, lambda: evaluation.family_batch(env, act, HP_MIX.env, MIX.steps_per_episode,
                                                                      2, hf=(5.0, 1.0)))
    jax.tree.map(np.testing.assert_array_equal, const, drawn)
    assert np.all(np.isfinite(np.asarray(const[2])))


@pytest.mark.parametrize("n", [1, 3])
def test_greedy_batch_same_bits_with_constant_keys(monkeypatch, n):
    config = dataclasses.replace(MIX, env_options=tuple(sorted(OPTIONS_PAT.items())))  # patients, a fixed task
    hp = apg.make_hparams(config, lr=3e-2, **CHANGES_PAT)
    env, act = _act(config, hp)
    const, drawn = _both(monkeypatch, lambda: evaluation.greedy_batch(env, act, hp.env, config.steps_per_episode, n))
    jax.tree.map(np.testing.assert_array_equal, const, drawn)
    if n == 1:  # one episode: greedy_episode with PRNGKey(EVAL_SEED), as before batches existed
        one = jax.jit(lambda: evaluation.greedy_episode(env, act, hp.env, config.steps_per_episode,
                                                        jax.random.PRNGKey(evaluation.EVAL_SEED)))()
        jax.tree.map(np.testing.assert_array_equal, const, jax.device_get(one))


def _key_calls(f) -> int:
    """jax.random's key derivations (fold-in, split) in ``f``'s jaxpr: each a threefry loop XLA compiles."""
    return len(re.findall(r"\brandom_(?:fold_in|split)\b", str(jax.make_jaxpr(lambda: f())())))


def test_family_batch_compiles_one_key_derivation_not_twelve(monkeypatch):
    """The per-step split remains; the fold-ins and splits of the family keys and the episodes' are constants."""
    env, act = _act(MIX, HP_MIX)
    f = lambda: evaluation.family_batch(env, act, HP_MIX.env, MIX.steps_per_episode, 2)  # noqa: E731
    const = _key_calls(f)
    with monkeypatch.context() as m:
        m.setattr(eval_keys, "available", lambda: False)
        drawn = _key_calls(f)
    assert (const, drawn) == (1, 12)
