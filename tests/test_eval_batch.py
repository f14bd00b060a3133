"""The in-scan greedy evaluation scores a fixed batch of episodes (agents.evaluation.greedy_batch); on a task
distribution, the suite's families by the suite's metric, the final parameters kept unless clearly beaten."""

import dataclasses
import functools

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
OPTIONS_PAT, CHANGES_PAT = task_flags.env_options_from_flags(task="paper", patients="0.3", obs="rates")
PAT = dataclasses.replace(MIX, env_options=tuple(sorted(OPTIONS_PAT.items())))  # patients drawn, task fixed
HP_PAT = apg.make_hparams(PAT, lr=3e-2, **CHANGES_PAT)
PAPER = apg.APGConfig(hidden=(8,), n_envs=4, unroll_steps=10, n_episodes=6, steps_per_episode=40, eval_every=2)
HP_PAPER = apg.make_hparams(PAPER, lr=3e-2)


_ACT, _BATCH = {}, {}


def _act(config, hp):
    """``(env, act)``: one env per config, so that the cached programs below see the same object."""
    if config not in _ACT:
        env = apg.make_env(config)
        apply = networks.flat_apply(apg.make_actor(config, env.action_dim), env.obs_shape[0])
        _ACT[config] = env, lambda flat: (lambda obs: apg.squash(apply(flat, obs), *env.torque_bounds(hp.env)))
    return _ACT[config]


def _batch(config, hp):
    """``greedy_batch`` of flat parameters on ``hp.env``, jitted once per config (every seed and test reuses it)."""
    if config not in _BATCH:
        env, act = _act(config, hp)
        _BATCH[config] = jax.jit(lambda f: evaluation.greedy_batch(env, act(f), hp.env, config.steps_per_episode))
    return _BATCH[config]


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
    assert evaluation.n_eval_episodes(0, HP_PAT.env) == 16
    assert evaluation.on_families(HP_MIX.env) and not evaluation.on_families(HP_PAT.env)
    assert not evaluation.on_families(EnvParams()) and not evaluation.on_families(ArmEnvParams())
    assert evaluation.n_eval_episodes(0, ArmEnvParams()) == 16  # the arm draws its targets
    assert evaluation.n_eval_episodes(3, EnvParams()) == 3
    assert MIX.eval_episodes == 0 and apg.APGConfig().eval_episodes == 0
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="eval_episodes"):
            dataclasses.replace(MIX, eval_episodes=bad).validate()


def test_batch_score_is_the_mean_of_separately_evaluated_episodes():
    env, act = _act(PAT, HP_PAT)
    flat = networks.init_flat(apg.make_actor(PAT, env.action_dim), jax.random.PRNGKey(4), env.obs_shape[0]) * 20.0
    mste, ret = _batch(PAT, HP_PAT)(flat)
    (want_mste, want_ret), each = _loop_score(PAT, HP_PAT, flat, 16)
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


_ONE = {}


def _family_score_by_loop(env, act, flat, env_params, n_steps, n):
    """``family_batch``'s score and per-family terms recomputed in numpy from episodes played one by one."""
    from elbow_jax.env import tasks
    from elbow_jax.evaluation import rehab

    if (env, n_steps) not in _ONE:  # the params an argument: one program for every mixture of the same horizon
        _ONE[env, n_steps] = jax.jit(lambda f, p, task, k: evaluation._episode(env, act(f), p.replace(task=task),
                                                                          n_steps, k)[0])
    one = functools.partial(_ONE[env, n_steps], flat, env_params)
    keys = np.asarray(evaluation.family_keys(n))
    t = np.arange(1, n_steps + 1) * float(env_params.dt)
    after = t >= (rehab.WINDOW_S - 1e-9 if n_steps * float(env_params.dt) > rehab.WINDOW_S else 0.0)
    medians = [np.median([np.sqrt(np.mean(np.asarray(one(rehab.family_distribution(f), k))[after])) for k in keys[i]])
               for i, f in enumerate(rehab.SUITE_FAMILIES)]
    w = np.asarray(env_params.task.weights)[[tasks.FAMILIES.index(f) for f in evaluation.SUITE_AS_TRAINING]]
    per_family = np.where(w > 0, -np.log(medians), 0.0)
    return np.sum(w * per_family) / np.sum(w), per_family


@pytest.mark.slow
def test_family_batch_scores_the_suites_families_by_median_rms():
    """Weighted as the training mixture: a steps-only run is scored on the suite's steps family alone."""
    from elbow_jax.env import tasks

    env, act = _act(MIX, HP_MIX)
    flat = networks.init_flat(apg.make_actor(MIX, env.action_dim), jax.random.PRNGKey(4), env.obs_shape[0]) * 20.0
    steps_only = HP_MIX.env.replace(task=HP_MIX.env.task.replace(weights=jnp.asarray(tasks._one_hot("steps"))))
    batch = jax.jit(lambda f, p, n_steps: evaluation.greedy_batch(env, act(f), p, n_steps, 3), static_argnums=2)
    for n_steps, env_params in ((40, HP_MIX.env), (40, steps_only), (120, HP_MIX.env)):  # 0.8 s: whole; 2.4 s
        mste, ret, score, per_family = batch(flat, env_params, n_steps)
        want, want_families = _family_score_by_loop(env, act, flat, env_params, n_steps, 3)
        np.testing.assert_allclose(float(score), want, rtol=1e-5)
        np.testing.assert_allclose(np.asarray(per_family), want_families, rtol=1e-5)
        assert np.isfinite(float(mste)) and np.isfinite(float(ret))
    keys = np.asarray(evaluation.family_keys(3)).reshape(-1, 2)
    assert len({tuple(k) for k in keys}) == 15  # every family its own episodes
    assert not any(tuple(k) in {tuple(e) for e in np.asarray(evaluation.eval_keys(16))} for k in keys)


def test_final_parameters_win_unless_the_best_is_clearly_better_and_no_worse_anywhere():
    m, n = evaluation.FINAL_MARGIN, 7

    @jax.jit
    def run(scores, families):  # per episode (NaN: not evaluated); the "parameters" after episode ep are ep
        def step(best, ep):
            fake = lambda p: (-p, -2 * p, scores[ep], families[ep])
            return evaluation.maybe_evaluate(best, ep.astype(jnp.float32), ep, 2, n, fake)[0], None

        best = jax.lax.scan(step, evaluation.init_best(jnp.float32(-1)), jnp.arange(n))[0]
        return best.episode, best.eval_score, best.eval_return, best.params

    def pick(s1, s3, s5, s6, last_family=None):  # every evaluation's families at its score but the last's
        scores = np.asarray([np.nan, s1, np.nan, s3, np.nan, s5, s6], np.float32)
        families = np.repeat(scores[:, None], len(evaluation.SUITE_AS_TRAINING), axis=1)
        if last_family is not None:
            families[6, 0] = last_family
        return [float(v) for v in run(jnp.asarray(scores), jnp.asarray(families))]

    assert pick(-5.0, -2.0, -2.0, -4.0) == [3, -2.0, -6.0, 3.0]  # ties keep the earlier; the final far worse
    assert pick(-5.0, -2.0, -2.5, -2.0 - 0.5 * m)[0] == 6  # the final within the margin: the final
    assert pick(-5.0, -2.0, -2.5, -2.0 - 2 * m)[0] == 3
    assert pick(-5.0, -2.0, -2.5, -4.0, last_family=-1.0)[0] == 6  # the final better on one family: the final
    assert pick(-5.0, -2.0, -2.5, np.nan)[0] == 3  # a NaN final never replaces
    assert pick(-2.0, -2.0 + 0.5 * m, -3.0, -3.0)[0] == 3  # no margin before the last evaluation


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 5])
def test_mixture_best_is_chosen_by_the_family_batch_on_keys_independent_of_training(seed):
    params, ts, hist, train = _chunked_params(MIX, HP_MIX, seed)
    ts1, hist1 = train(jax.random.PRNGKey(seed), HP_MIX)  # chunked == one long run (eval included)
    for k in ("eval_return", "eval_mste"):
        np.testing.assert_array_equal(hist[k], np.asarray(hist1[k]))
    batch = _batch(MIX, HP_MIX)
    out = [jax.device_get(batch(p)) for p in params]  # (mste, return, score, per_family) per iteration
    scores = np.array([[float(v) for v in o[:3]] for o in out])
    np.testing.assert_allclose(hist["eval_mste"], scores[:, 0], rtol=1e-5)
    np.testing.assert_allclose(hist["eval_return"], scores[:, 1], rtol=1e-5)
    first = int(np.argmax(scores[:-1, 2]))  # eval_every 1: every iteration; the last one judged against it
    keep = scores[first, 2] - scores[-1, 2] > evaluation.FINAL_MARGIN and np.all(out[first][3] >= out[-1][3])
    want = first if keep else len(params) - 1
    best = jax.device_get(ts.best)
    assert int(best.episode) == want and int(ts1.best.episode) == want
    np.testing.assert_allclose(float(best.eval_score), scores[want, 2], rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(apg.select_params(ts, "best")), np.asarray(params[want]))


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
