"""The in-scan greedy evaluation scores a fixed batch of episodes (agents.evaluation.greedy_batch)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax.agents import apg, evaluation, networks
from elbow_jax.arm.env import ArmEnvParams
from elbow_jax.cli import task_flags
from elbow_jax.env import EnvParams

OPTIONS, CHANGES = task_flags.env_options_from_flags(task="mixed", patients="0.3", obs="rates", integral="0.05")
MIX = apg.APGConfig(hidden=(8,), n_envs=4, unroll_steps=10, n_episodes=6, steps_per_episode=40, eval_every=1,
                    env_options=tuple(sorted(OPTIONS.items())))
HP_MIX = apg.make_hparams(MIX, lr=3e-2, alpha=10.0, alpha_abs=10.0, **CHANGES)
PAPER = apg.APGConfig(hidden=(8,), n_envs=4, unroll_steps=10, n_episodes=6, steps_per_episode=40, eval_every=2)
HP_PAPER = apg.make_hparams(PAPER, lr=3e-2)


def _act(config, hp):
    env = apg.make_env(config)
    apply = networks.flat_apply(apg.make_actor(config, env.action_dim), env.obs_shape[0])
    return env, lambda flat: (lambda obs: apg.squash(apply(flat, obs), *env.torque_bounds(hp.env)))


_EPISODE = {}


def _loop_score(config, hp, flat, n):
    """Mean (mste, return) of ``n`` greedy episodes evaluated one by one, one per evaluation key."""
    if config not in _EPISODE:
        env, act = _act(config, hp)
        _EPISODE[config] = jax.jit(lambda f, k: evaluation.greedy_episode(env, act(f), hp.env,
                                                                          config.steps_per_episode, k))
    scores = np.array([[float(v) for v in _EPISODE[config](flat, k)] for k in evaluation.eval_keys(n)])
    return scores.mean(0), scores


def test_batch_size_follows_the_env_and_the_flag():
    assert evaluation.n_eval_episodes(0, EnvParams()) == 1  # the paper's fixed task
    assert evaluation.n_eval_episodes(0, HP_MIX.env) == evaluation.EVAL_EPISODES == 16
    assert evaluation.n_eval_episodes(0, ArmEnvParams()) == 16  # the arm draws its targets
    assert evaluation.n_eval_episodes(3, EnvParams()) == 3
    assert MIX.eval_episodes == 0 and apg.APGConfig().eval_episodes == 0
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="eval_episodes"):
            dataclasses.replace(MIX, eval_episodes=bad).validate()


def test_batch_score_is_the_mean_of_separately_evaluated_episodes():
    env, act = _act(MIX, HP_MIX)
    flat = networks.init_flat(apg.make_actor(MIX, env.action_dim), jax.random.PRNGKey(4), env.obs_shape[0]) * 20.0
    mste, ret = jax.jit(lambda f: evaluation.greedy_batch(env, act(f), HP_MIX.env, MIX.steps_per_episode))(flat)
    (want_mste, want_ret), each = _loop_score(MIX, HP_MIX, flat, 16)
    np.testing.assert_allclose([float(mste), float(ret)], [want_mste, want_ret], rtol=1e-5)
    assert np.std(each[:, 1]) > 1e-3 * abs(want_ret)  # the 16 episodes are different movements/patients
    keys = np.asarray(evaluation.eval_keys(16))
    assert len({tuple(k) for k in keys}) == 16
    np.testing.assert_array_equal(keys, np.asarray(evaluation.eval_keys(16)))  # fixed: EVAL_SEED only
    np.testing.assert_array_equal(np.asarray(evaluation.eval_keys(1))[0],
                                  np.asarray(jax.random.PRNGKey(evaluation.EVAL_SEED)))


_RUN = {}


def _chunked_params(config, hp, seed):
    """The run one iteration per chunk: per-iteration parameters, the final state and the history."""
    if config not in _RUN:
        train, init, run = apg.make_train(config)
        _RUN[config] = jax.jit(train), jax.jit(init), jax.jit(run, static_argnums=3)
    train, init, run1 = _RUN[config]
    ts, params, rows = init(jax.random.PRNGKey(seed), hp), [], []
    for it in range(config.n_episodes):
        ts, h = run1(ts, hp, it, 1)
        params.append(ts.params)
        rows.append(jax.device_get(h))
    hist = {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}
    return params, ts, hist, train


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 5])
def test_mixture_best_is_chosen_by_the_batch_on_keys_independent_of_training(seed):
    params, ts, hist, train = _chunked_params(MIX, HP_MIX, seed)
    ts1, hist1 = train(jax.random.PRNGKey(seed), HP_MIX)  # chunked == one long run (eval included)
    for k in ("eval_return", "eval_mste"):
        np.testing.assert_array_equal(hist[k], np.asarray(hist1[k]))
    # Every evaluation is the mean over the same 16 EVAL_SEED episodes, whatever the training seed.
    loop = np.array([_loop_score(MIX, HP_MIX, p, 16)[0] for p in params])
    np.testing.assert_allclose(hist["eval_mste"], loop[:, 0], rtol=1e-4)
    np.testing.assert_allclose(hist["eval_return"], loop[:, 1], rtol=1e-4)
    best = jax.device_get(ts.best)
    assert int(best.episode) == int(np.argmax(loop[:, 1]))  # the batch's best, not one episode's
    assert float(best.eval_return) == np.max(hist["eval_return"])
    np.testing.assert_array_equal(np.asarray(apg.select_params(ts, "best")), np.asarray(params[int(best.episode)]))


@pytest.mark.slow
def test_paper_task_score_is_the_single_episode_of_before():
    """On the fixed task the evaluation is one unvmapped episode from PRNGKey(EVAL_SEED): bit-identical.
    A batch of 16 there plays 16 identical episodes: the same score to float rounding."""
    params, ts, hist, _ = _chunked_params(PAPER, HP_PAPER, 0)
    env, act = _act(PAPER, HP_PAPER)
    old = jax.jit(lambda f: evaluation.greedy_episode(env, act(f), HP_PAPER.env, PAPER.steps_per_episode))
    for it in (1, 3, 5):
        mste, ret = old(params[it])
        assert hist["eval_return"][it] == np.float32(ret) and hist["eval_mste"][it] == np.float32(mste)
    many = dataclasses.replace(PAPER, eval_episodes=16)
    ts16, hist16 = jax.jit(apg.make_train(many)[0])(jax.random.PRNGKey(0), HP_PAPER)
    np.testing.assert_allclose(np.asarray(hist16["eval_return"]), hist["eval_return"], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(hist16["eval_mste"]), hist["eval_mste"], rtol=1e-6)
    assert int(ts16.best.episode) == int(ts.best.episode)
