"""PPO: GAE against a NumPy loop, the clipped objective, masked levels, determinism, vmap, chunking, learning."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax import agents, deploy
from elbow_jax.env import evaluate
from elbow_jax.agents import ppo

# One tiny config for the determinism, vmap and chunking tests (one compile of each function).
CFG = ppo.PPOConfig(n_envs=8, rollout_steps=8, n_epochs=2, n_minibatches=2, n_episodes=6, steps_per_episode=20,
                    eval_every=2)
HP = ppo.make_hparams(CFG, lr=1e-3, n_actions=5)
TRAIN, INIT, RUN = ppo.make_train(CFG)
INIT_JIT, RUN_JIT = jax.jit(INIT), jax.jit(RUN, static_argnums=3)


def TRAIN_JIT(key, hp):
    """``train`` as train.py and the sweeps run it: ``init`` and ``run`` compiled apart (chunks of the same ``run``
    equal it bit for bit; the fused ``train`` may round differently, and is the vmap test's)."""
    return RUN_JIT(INIT_JIT(key, hp), hp, 0, CFG.n_episodes)


# --------------------------------------------------------------------------- pieces

def _gae_loop(r, v, nv, term, done, gamma, lam):
    T, n = r.shape
    adv = np.zeros((T, n))
    for j in range(n):
        nxt = 0.0
        for t in reversed(range(T)):
            delta = r[t, j] + gamma * (0.0 if term[t, j] else nv[t, j]) - v[t, j]
            nxt = delta + (0.0 if done[t, j] else gamma * lam * nxt)
            adv[t, j] = nxt
    return adv


def test_gae_matches_a_numpy_loop_with_truncation_and_termination():
    rng = np.random.default_rng(0)
    T, n = 9, 3
    r, v, nv = (rng.normal(size=(T, n)).astype(np.float32) for _ in range(3))
    term = np.zeros((T, n), bool)
    trunc = np.zeros((T, n), bool)
    term[3, 0] = True            # env 0 terminates mid-rollout: no bootstrap, trace cut
    trunc[5, 1] = True           # env 1 is truncated mid-rollout: bootstraps from V(final obs), trace cut
    trunc[T - 1, 2] = True       # env 2 is truncated at the rollout's last step
    done = term | trunc
    adv, target = ppo.gae(jnp.asarray(r), jnp.asarray(v), jnp.asarray(nv), jnp.asarray(term), jnp.asarray(done),
                          0.9, 0.8)
    expected = _gae_loop(r, v, nv, term, done, 0.9, 0.8)
    np.testing.assert_allclose(np.asarray(adv), expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(target), expected + v, rtol=1e-5, atol=1e-5)
    # by hand: the truncated step's advantage is its own one-step TD error on V(final obs)
    np.testing.assert_allclose(float(adv[5, 1]), r[5, 1] + 0.9 * nv[5, 1] - v[5, 1], rtol=1e-5)
    np.testing.assert_allclose(float(adv[3, 0]), r[3, 0] - v[3, 0], rtol=1e-5)
    # treating the truncation as terminal (PureJaxRL's behaviour) would give another number
    assert abs(float(adv[5, 1]) - (r[5, 1] - v[5, 1])) > 1e-3


def test_clipped_objective_on_a_hand_made_batch():
    ratio = jnp.array([0.5, 1.0, 1.5, 1.5, 0.7])
    adv = jnp.array([1.0, -1.0, 1.0, -1.0, -2.0])
    # min(ρA, clip(ρ, 0.8, 1.2)A) = 0.5, -1, 1.2, -1.5, -1.6; loss = -mean = 0.48
    np.testing.assert_allclose(float(ppo.clipped_surrogate(ratio, adv, 0.2)), 0.48, rtol=1e-6)
    grad = np.asarray(jax.grad(lambda r: ppo.clipped_surrogate(r, adv, 0.2))(ratio))
    # clipped terms (ρ=1.5 with A>0, ρ=0.7 with A<0) give no gradient; the others -A/5
    np.testing.assert_allclose(grad, [-0.2, 0.2, 0.0, 0.2, 0.0], atol=1e-7)


@pytest.mark.slow
def test_masked_levels_are_never_sampled_and_carry_no_probability():
    n_valid, width = 3, 11
    logits = jnp.zeros((4000, width)).at[:, n_valid:].set(1e6)  # the masked levels would win every draw
    g = -jnp.log(-jnp.log(jax.random.uniform(jax.random.PRNGKey(0), logits.shape, minval=1e-10)))
    a, logp = ppo.sample_discrete(logits, n_valid, g)
    a = np.asarray(a)
    assert a.max() < n_valid and set(np.unique(a)) == {0, 1, 2}
    np.testing.assert_allclose(np.asarray(logp), np.log(1 / 3), rtol=1e-5)
    lp, ent = ppo.categorical_logp_entropy(logits[:2], jnp.array([0, 2]), n_valid)
    np.testing.assert_allclose(np.asarray(ent), np.log(3), rtol=1e-5)
    assert np.all(np.isfinite(np.asarray(jax.grad(lambda l: ppo.categorical_logp_entropy(l, jnp.array([1]), 3)[1].sum())(
        logits[:1]))))


def test_gaussian_head_log_prob_and_squash():
    mean, log_std, u = jnp.array([[0.3]]), jnp.array([-0.5]), jnp.array([[1.1]])
    lp, ent = ppo.gaussian_logp_entropy(mean, log_std, u)
    s = np.exp(-0.5)
    np.testing.assert_allclose(float(lp[0]), -0.5 * ((1.1 - 0.3) / s) ** 2 - np.log(s) - 0.5 * np.log(2 * np.pi),
                               rtol=1e-5)
    np.testing.assert_allclose(float(ent[0]), -0.5 + 0.5 * np.log(2 * np.pi * np.e), rtol=1e-5)
    tau = np.asarray(ppo.squash(jnp.array([-50.0, 0.0, 50.0]), -5.0, 5.0))
    np.testing.assert_allclose(tau, [-5.0, 0.0, 5.0], atol=1e-5)


def test_running_observation_statistics_match_numpy():
    rng = np.random.default_rng(1)
    x1, x2 = rng.normal(2.0, 3.0, (50, 3)), rng.normal(-1.0, 0.5, (70, 3))
    s = ppo.update_stats(ppo.update_stats(ppo.ObsStats(jnp.zeros(3), jnp.ones(3), jnp.float32(1e-4)),
                                          jnp.asarray(x1, jnp.float32)), jnp.asarray(x2, jnp.float32))
    allx = np.concatenate([x1, x2])
    np.testing.assert_allclose(np.asarray(s.mean), allx.mean(0), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(s.var), allx.var(0), rtol=1e-3, atol=1e-3)


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="n_minibatches"):
        ppo.PPOConfig(n_envs=3, rollout_steps=3, n_minibatches=2).validate()
    with pytest.raises(ValueError, match="activation"):
        ppo.PPOConfig(activation="gelu").validate()
    with pytest.raises(ValueError, match="clip_eps"):
        ppo.make_hparams(CFG, clip_eps=-1.0)
    assert ppo.is_discrete(CFG) and not ppo.is_discrete(ppo.PPOConfig(discrete=False))
    assert agents.get("ppo").module is ppo


def test_the_entropy_weight_defaults_per_head():
    cont = ppo.PPOConfig(discrete=False)
    assert float(ppo.make_hparams(CFG).ent_coef) == ppo.HParams().ent_coef == 0.03
    assert float(ppo.make_hparams(cont).ent_coef) == ppo.CONTINUOUS_ENT_COEF == 3e-3
    assert float(ppo.make_hparams(cont, ent_coef=0.02).ent_coef) == 0.02  # a given weight wins


# --------------------------------------------------------------------------- determinism, vmap, chunking

@pytest.fixture(scope="module")
def trained():
    return TRAIN_JIT(jax.random.PRNGKey(0), HP)


@pytest.mark.slow
def test_history_has_one_row_per_iteration_and_evaluates_on_the_cadence(trained):
    state, hist = trained
    for k in ("episode_return", "mste", "eval_mste", "eval_return", "loss", "entropy", "approx_kl", "lr"):
        assert hist[k].shape == (CFG.n_episodes,)
    evaluated = ~np.isnan(np.asarray(hist["eval_mste"]))
    np.testing.assert_array_equal(np.where(evaluated)[0], [1, 3, 5])  # every 2nd (and the last)
    np.testing.assert_allclose(np.asarray(hist["lr"]), 1e-3 * (1 - np.arange(6) / 6), rtol=1e-5)
    best = int(state.best.episode)
    assert float(state.best.eval_return) == np.nanmax(np.asarray(hist["eval_return"]))
    assert np.asarray(hist["eval_return"])[best] == float(state.best.eval_return)


@pytest.mark.slow
def test_vmap_over_two_seeds_and_two_learning_rates_equals_separate_runs():
    train = TRAIN
    hps = [ppo.make_hparams(CFG, lr=lr, n_actions=5) for lr in (1e-3, 3e-3) for _ in range(2)]
    keys = jnp.stack([jax.random.PRNGKey(s) for _ in range(2) for s in (0, 1)])
    batched = jax.tree.map(lambda *x: jnp.stack(x), *hps)
    vstate, vhist = jax.jit(jax.vmap(train))(keys, batched)
    one = TRAIN_JIT
    for i, hp in enumerate(hps):
        state, hist = one(keys[i], hp)
        np.testing.assert_allclose(np.asarray(vstate.params[i]), np.asarray(state.params), rtol=1e-4, atol=1e-5)
        for k in ("episode_return", "eval_return"):
            np.testing.assert_allclose(np.asarray(vhist[k][i]), np.asarray(hist[k]), rtol=1e-4, atol=1e-5)
    assert not np.allclose(np.asarray(vstate.params[0]), np.asarray(vstate.params[1]))
    assert not np.allclose(np.asarray(vstate.params[0]), np.asarray(vstate.params[2]))


@pytest.mark.slow
def test_chunked_run_equals_one_shot(trained):
    run = RUN_JIT
    state = INIT_JIT(jax.random.PRNGKey(0), HP)
    state, h1 = run(state, HP, 0, 3)
    state, h2 = run(state, HP, 3, 3)  # the same compiled chunk, from iteration 3
    ref_state, ref_hist = trained
    np.testing.assert_array_equal(np.asarray(state.params), np.asarray(ref_state.params))
    np.testing.assert_array_equal(np.asarray(state.best.params.params), np.asarray(ref_state.best.params.params))
    for k in ref_hist:
        np.testing.assert_array_equal(np.concatenate([h1[k], h2[k]]), np.asarray(ref_hist[k]))


@pytest.mark.slow
def test_stagger_spreads_the_episode_clocks_over_the_horizon():
    cfg = ppo.PPOConfig(n_envs=4, rollout_steps=2, n_minibatches=1, n_episodes=1, steps_per_episode=20)
    state = ppo.make_train(cfg)[1](jax.random.PRNGKey(0), ppo.make_hparams(cfg))
    np.testing.assert_array_equal(np.asarray(state.env_state.time), [0, 5, 10, 15])
    np.testing.assert_allclose(np.asarray(state.obs), np.tile([0.0, 0.0, -np.pi / 4], (4, 1)), atol=1e-6)


@pytest.mark.slow
def test_saved_policy_and_deploy_spec_act_like_the_trained_policy(trained):
    state, _ = trained
    tree = ppo.params_to_save(ppo.select_params(state, "best"), CFG)
    pol_a, pol_b = ppo.policy(state, CFG, "best"), ppo.policy_from_saved(jax.tree.map(np.asarray, tree), CFG)
    obs = jax.random.uniform(jax.random.PRNGKey(3), (200, 3), minval=-2.0, maxval=2.0)
    env_state = ppo.make_env(CFG).reset(jax.random.PRNGKey(0), HP.env)[1]
    ta = np.asarray(jax.vmap(lambda o: pol_a.act((), o, env_state, HP.env)[0])(obs))
    tb = np.asarray(jax.vmap(lambda o: pol_b.act((), o, env_state, HP.env)[0])(obs))
    np.testing.assert_array_equal(ta, tb)
    assert set(np.round(np.unique(ta), 4)) <= {-5.0, -2.5, 0.0, 2.5, 5.0}
    ctl = deploy.Controller(ppo.deploy_spec(tree, CFG, HP))
    tc = np.array([ctl(np.asarray(o)) for o in np.asarray(obs)]).reshape(-1)
    np.testing.assert_allclose(tc, ta, atol=1e-5)


# --------------------------------------------------------------------------- learning

def _random_return(hp, continuous):
    env = ppo.make_env(ppo.PPOConfig(discrete=not continuous))

    def pol(key):
        def act(carry, obs, state, params):
            k, carry = jax.random.split(carry)
            if continuous:
                return jax.random.uniform(k, (), minval=-5.0, maxval=5.0), carry
            return env.action_to_torque(jax.random.randint(k, (), 0, params.n_actions), params), carry
        return evaluate.Policy(init=lambda p: key, act=act)

    keys = jax.random.split(jax.random.PRNGKey(7), 16)
    return np.asarray(jax.jit(jax.vmap(lambda k: evaluate.evaluate(pol(k), hp.env)[1]["episode_return"]))(keys))


@pytest.mark.slow
@pytest.mark.parametrize("discrete", [True, False])
def test_each_head_learns_well_above_a_random_policy(discrete):
    """The paper MDP (300 steps, π/4 from rest), 64 envs x 16 steps x 100 iterations (102k env steps).

    A uniformly random torque policy scores about -185 (MSTE ~0.6 rad²); the
    best greedy policy must score above -60 (MSTE below ~0.2 rad²: it reaches
    and holds the target), three times better and far beyond a random policy's spread.
    """
    cfg = ppo.PPOConfig(discrete=discrete, n_envs=64, rollout_steps=16, n_episodes=100, eval_every=5)
    hp = ppo.make_hparams(cfg)
    state, hist = jax.jit(ppo.make_train(cfg)[0])(jax.random.PRNGKey(0), hp)
    m = evaluate.evaluate(ppo.policy(state, cfg, "best"), hp.env)[1]
    rand = _random_return(hp, not discrete)
    assert rand.max() < -120
    assert float(m["episode_return"]) > -60, (float(m["episode_return"]), float(m["mste"]))
