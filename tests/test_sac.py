"""SAC: tanh-Gaussian log-probabilities against NumPy/SciPy, the soft target (truncation vs termination),
the temperature moving toward the target entropy, vmap, chunking, best params, export, and that it learns."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from elbow_jax import deploy
from elbow_jax.env import evaluate
from elbow_jax.agents import actor_critic, evaluation, sac
from elbow_jax.agents.networks import as_tree
from elbow_jax.env import ElbowEnv

CFG_A = sac.SACConfig(hidden=(16, 16), buffer_size=64, batch_size=16, n_episodes=4, steps_per_episode=20,
                      learning_starts=24, eval_every=2)
HP_A = sac.make_hparams(CFG_A, dt=0.05)


@pytest.fixture(scope="module")
def fns_a():
    train, init, run = sac.make_train(CFG_A)
    return jax.jit(train), jax.jit(init), jax.jit(run, static_argnums=3)


@pytest.fixture(scope="module")
def trained_a(fns_a):
    _, init, run = fns_a  # compiled apart, as train.py and the sweeps run them (the fused train may round differently)
    state, history = run(init(jax.random.PRNGKey(0), HP_A), HP_A, 0, CFG_A.n_episodes)
    return jax.device_get(state), jax.device_get(history)


# --------------------------------------------------------------------------- log-probabilities

def test_tanh_gaussian_log_prob_matches_numpy_change_of_variables():
    rng = np.random.default_rng(0)
    mean, log_std = rng.normal(0, 1.5, (200, 2)), rng.uniform(-3, 1, (200, 2))
    u = mean + np.exp(log_std) * rng.normal(size=(200, 2))
    ref = np.sum(stats.norm.logpdf(u, mean, np.exp(log_std)) - np.log(1 - np.tanh(u) ** 2), -1)
    got = np.asarray(sac.tanh_gaussian_log_prob(*(jnp.asarray(v, jnp.float32) for v in (mean, log_std, u))))
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-4)
    # stable where 1 - tanh(u)² underflows in float32 (|u| = 12): log(1 - tanh²u) = log 4 - 2|u| - 2 log(1 + e^-2|u|)
    big = np.asarray(sac.tanh_gaussian_log_prob(jnp.zeros((1, 1)), jnp.zeros((1, 1)), jnp.full((1, 1), 12.0)))
    np.testing.assert_allclose(big, stats.norm.logpdf(12.0) - (np.log(4) - 24 - 2 * np.log1p(np.exp(-24))), rtol=1e-5)
    a, logp = sac.sample_action(jnp.asarray(mean, jnp.float32), jnp.asarray(log_std, jnp.float32),
                                jnp.asarray((u - mean) / np.exp(log_std), jnp.float32))
    np.testing.assert_allclose(np.asarray(a), np.tanh(u), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(logp), ref, rtol=1e-4, atol=1e-4)


def test_tanh_gaussian_density_integrates_to_one_over_the_action_interval():
    a = np.linspace(-1, 1, 400_001)[1:-1]
    u = np.arctanh(a)
    for m, ls in ((0.0, 0.0), (1.2, -1.0), (-0.5, 0.7)):
        logp = np.asarray(sac.tanh_gaussian_log_prob(jnp.full((a.size, 1), m), jnp.full((a.size, 1), ls),
                                                     jnp.asarray(u[:, None], jnp.float32)))
        np.testing.assert_allclose(np.trapezoid(np.exp(logp.astype(np.float64)), a), 1.0, atol=2e-3)


def test_log_std_is_squashed_into_its_bounds():
    raw = jnp.array([-100.0, 0.0, 100.0])
    np.testing.assert_allclose(sac.squash_log_std(raw), [sac.LOG_STD_MIN, -1.5, sac.LOG_STD_MAX], atol=1e-6)


# --------------------------------------------------------------------------- the soft target

@pytest.mark.slow
def test_soft_target_bootstraps_through_truncation_only_and_subtracts_the_entropy_term():
    cfg = dataclasses.replace(CFG_A, hidden=(8,))
    state = jax.jit(sac.make_train(cfg)[1])(jax.random.PRNGKey(3), sac.make_hparams(cfg))
    hp = sac.make_hparams(cfg, gamma=0.9)
    rng = np.random.default_rng(1)
    obs, next_obs = rng.normal(size=(4, 3)), rng.normal(size=(4, 3))
    next_obs[1] = next_obs[0]
    reward, terminated = rng.normal(size=4), np.array([0.0, 1.0, 0.0, 0.0])
    batch = np.concatenate([obs, rng.uniform(-5, 5, (4, 1)), reward[:, None], next_obs, terminated[:, None]], 1)
    eps = rng.normal(size=(4, 1))
    log_alpha = jnp.log(0.3)
    y = np.asarray(sac.make_target(cfg)(state.actor, state.critics, log_alpha, jnp.asarray(batch, jnp.float32),
                                        jnp.asarray(eps, jnp.float32), hp), np.float64)
    a_net, c_net = sac.make_actor(cfg, 1), actor_critic.make_critic(cfg)
    out = np.asarray(a_net.apply(as_tree(state.actor, a_net, 3), jnp.asarray(next_obs, jnp.float32)), np.float64)
    m, ls = out[:, :1], np.asarray(sac.squash_log_std(out[:, 1:]), np.float64)
    u = m + np.exp(ls) * eps
    logp = np.sum(stats.norm.logpdf(u, m, np.exp(ls)) - np.log(1 - np.tanh(u) ** 2), -1)
    x = np.concatenate([next_obs, np.tanh(u)], 1)
    q = np.stack([np.asarray(c_net.apply(as_tree(c, c_net, 4), jnp.asarray(x, jnp.float32)))[:, 0]
                  for c in np.asarray(state.critics)])
    expected = reward + 0.9 * (1 - terminated) * (q.min(0) - 0.3 * logp)
    np.testing.assert_allclose(y, expected, rtol=1e-4, atol=1e-5)
    assert y[1] == np.float32(reward[1])  # terminated: the reward alone
    assert abs(y[0] - reward[0]) > 1e-3  # the same row, truncated: bootstrapped


# --------------------------------------------------------------------------- temperature

@pytest.mark.slow
def test_temperature_moves_toward_the_target_entropy():
    cfg = dataclasses.replace(CFG_A, n_episodes=6, eval_every=6)
    # targets far below and above the reachable entropy (at most log 2 = 0.69 nats on [-1, 1])
    hps = [sac.make_hparams(cfg, dt=0.05, init_alpha=0.2, lr_alpha=0.01, lr_final_frac=1.0,
                           target_entropy=t) for t in (-4.0, 1.0)]
    stacked = jax.tree.map(lambda *v: jnp.stack([jnp.asarray(x) for x in v]), *hps)
    _, hist = jax.jit(jax.vmap(sac.make_train(cfg)[0]))(jnp.stack([jax.random.PRNGKey(0)] * 2), stacked)
    alpha, entropy = np.asarray(hist["alpha"]), np.asarray(hist["entropy"])
    assert np.all(np.isnan(entropy[:, 0])) and np.allclose(alpha[:, 0], 0.2, rtol=1e-6)  # no update in episode 0
    assert np.all(entropy[0, 1:] > -4.0) and np.all(entropy[1, 1:] < 1.0)  # above / below the target
    assert np.all(np.diff(alpha[0]) < 0) and alpha[0, -1] < 0.1  # entropy above target: α falls
    assert np.all(np.diff(alpha[1]) > 0) and alpha[1, -1] > 0.4  # entropy below target: α rises
    # the gradient of the temperature loss is (entropy - target): positive lowers log α
    g = jax.grad(sac.alpha_loss)(jnp.float32(0.0), jnp.array([-0.5, 0.5]), -1.0)  # entropy 0 > target -1
    np.testing.assert_allclose(g, 1.0, rtol=1e-6)


# --------------------------------------------------------------------------- determinism, vmap, chunking

@pytest.mark.slow
def test_vmapped_train_over_seeds_and_learning_rates_equals_separate_runs(fns_a):
    keys = jnp.stack([jax.random.PRNGKey(0), jax.random.PRNGKey(7)])
    hp2 = HP_A.replace(lr_actor=3e-3, lr_critic=3e-3)
    hps = jax.tree.map(lambda *v: jnp.stack([jnp.asarray(x) for x in v]), HP_A, hp2)
    vstate, vhist = jax.jit(jax.vmap(sac.make_train(CFG_A)[0]))(keys, hps)
    for i, hp in enumerate([HP_A, hp2]):
        state, hist = fns_a[2](fns_a[1](keys[i], hp), hp, 0, CFG_A.n_episodes)
        for name in ("actor", "critics", "target_critics", "log_alpha"):
            np.testing.assert_allclose(np.asarray(getattr(vstate, name)[i]), np.asarray(getattr(state, name)),
                                       rtol=1e-4, atol=1e-5)
        for name in ("episode_return", "critic_loss", "alpha", "eval_return"):
            np.testing.assert_allclose(np.asarray(vhist[name][i]), np.asarray(hist[name]), rtol=1e-4, atol=1e-5)
    assert not np.allclose(np.asarray(vstate.actor[0]), np.asarray(vstate.actor[1]))


@pytest.mark.slow
def test_chunked_run_equals_one_shot_train(trained_a, fns_a):
    _, init, run = fns_a
    state = init(jax.random.PRNGKey(0), HP_A)
    hists = []
    for first, n in ((0, 2), (2, 2)):  # a one-episode chunk is a one-trip loop, which XLA may inline and round apart
        state, h = run(state, HP_A, first, n)
        hists.append(jax.device_get(h))
    ref_state, ref_hist = trained_a
    for name in ("actor", "critics", "target_critics", "log_alpha", "buffer"):
        np.testing.assert_array_equal(np.asarray(getattr(state, name)), getattr(ref_state, name))
    for k in ref_hist:
        np.testing.assert_array_equal(np.concatenate([h[k] for h in hists]), ref_hist[k])


def test_buffer_and_best_params(trained_a):
    state, hist = trained_a
    buf = np.asarray(state.buffer)
    assert np.all(buf[:, 8] == 0.0) and np.all(np.abs(buf[:, 3]) <= 5.0)
    evaluated = ~np.isnan(hist["eval_return"])
    np.testing.assert_array_equal(evaluated, [False, True, False, True])
    best_ep = int(np.nanargmax(hist["eval_return"]))
    assert int(state.best.episode) == best_ep
    np.testing.assert_allclose(state.best.eval_return, hist["eval_return"][best_ep])
    pol = sac.greedy_policy(state.best.params, CFG_A)
    env = ElbowEnv(continuous=True)
    _, ret = jax.jit(lambda: evaluation.greedy_episode(
        env, lambda o: pol.act((), o, None, HP_A.env)[0], HP_A.env, CFG_A.steps_per_episode))()
    np.testing.assert_allclose(ret, state.best.eval_return, rtol=1e-5)
    np.testing.assert_array_equal(sac.select_params(state, "final"), state.actor)


def test_deploy_spec_drops_the_log_std_and_gives_the_policy_torque(trained_a):
    state, _ = trained_a
    tree = sac.params_to_save(state.actor, CFG_A)
    spec = deploy.validate_spec(sac.deploy_spec(tree, CFG_A, HP_A))
    assert spec["layers"][-1]["W"].shape == (16, 1) and spec["head"]["kind"] == "tanh"
    ctrl = deploy.Controller(spec)
    pol = sac.policy_from_saved(tree, CFG_A)
    obs = np.random.default_rng(0).uniform(spec["obs_low"], spec["obs_high"], (50, 3)).astype(np.float32)
    ours = np.asarray(jax.vmap(lambda o: pol.act((), o, None, HP_A.env)[0])(jnp.asarray(obs)))
    np.testing.assert_allclose([float(np.reshape(ctrl(o), -1)[0]) for o in obs], ours, rtol=1e-4, atol=1e-4)


def test_config_and_hparams_validation_name_the_field():
    with pytest.raises(ValueError, match="activation"):
        sac.SACConfig(activation="gelu").validate()
    with pytest.raises(ValueError, match="init_alpha"):
        sac.make_hparams(sac.SACConfig(), init_alpha=0.0)
    hp = sac.make_hparams(sac.SACConfig(), lr=5e-4)
    assert float(hp.lr_actor) == float(hp.lr_critic) == float(hp.lr_alpha) == 5e-4


# --------------------------------------------------------------------------- it learns

CFG_L = sac.SACConfig(hidden=(32, 32), buffer_size=4096, batch_size=64, n_episodes=12, steps_per_episode=40,
                      learning_starts=200, updates_per_step=2, eval_every=4)


def _random_policy(key):
    def act(carry, obs, state, params):
        return jax.random.uniform(jax.random.fold_in(carry, state.time), (), minval=-5.0, maxval=5.0), carry

    return evaluate.Policy(init=lambda params: key, act=act)


@pytest.mark.slow
def test_trained_greedy_return_is_clearly_above_a_random_policy():
    hp = sac.make_hparams(CFG_L, dt=0.05, gamma=0.9, lr=3e-3, lr_final_frac=1.0)
    train = jax.jit(sac.make_train(CFG_L)[0])
    greedy = jax.jit(lambda s: evaluate.evaluate(sac.policy(s, CFG_L, "final"), hp.env)[1]["episode_return"])
    trained = np.array([float(greedy(train(jax.random.PRNGKey(seed), hp)[0])) for seed in (0, 1)])
    rand = np.asarray(jax.jit(jax.vmap(lambda k: evaluate.evaluate(_random_policy(k), hp.env)[1]["episode_return"]))(
        jax.random.split(jax.random.PRNGKey(1), 16)))
    # Random torques cost about -26 over the 2 s episode; reaching π/4 and holding it costs about -5.
    assert trained.min() > rand.mean() + 8.0, (trained, rand.mean())
