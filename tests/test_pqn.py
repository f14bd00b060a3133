"""PQN: Q(λ) targets against a Python loop, ε-greedy over the valid levels, determinism, vmap, chunking, learning."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax import agents, deploy
from elbow_jax.env import evaluate
from elbow_jax.agents import pqn

CFG = pqn.PQNConfig(n_envs=8, rollout_steps=8, n_epochs=2, n_minibatches=2, n_episodes=6, steps_per_episode=20,
                    eval_every=2)
HP = pqn.make_hparams(CFG, lr=1e-3, n_actions=5)
TRAIN, INIT, RUN = pqn.make_train(CFG)
INIT_JIT, RUN_JIT = jax.jit(INIT), jax.jit(RUN, static_argnums=3)


def TRAIN_JIT(key, hp):
    """``train`` as train.py and the sweeps run it: ``init`` and ``run`` compiled apart (chunks of the same ``run``
    equal it bit for bit; the fused ``train`` may round differently, and is the vmap test's)."""
    return RUN_JIT(INIT_JIT(key, hp), hp, 0, CFG.n_episodes)


def _q_lambda_loop(r, term, done, qn, gamma, lam):
    """Peng's Q(λ) return written out per env, forward in t (a sum, not a recursion), as a cross-check.

    G_t = Σ_k (γλ)^k [r_{t+k} + γ(1-λ) max Q(s'_{t+k})] with the trace ending at the
    episode's last step or the rollout's, where the bootstrap weight is γ·max Q (λ = 0 there);
    terminated steps do not bootstrap.
    """
    T, n = r.shape
    out = np.zeros((T, n))
    for j in range(n):
        for t in range(T):
            g, w = 0.0, 1.0
            for k in range(t, T):
                end = done[k, j] or k == T - 1
                lam_k = 0.0 if end else lam
                boot = 0.0 if term[k, j] else gamma * (1 - lam_k) * qn[k, j]
                g += w * (r[k, j] + boot)
                if end or term[k, j]:
                    break
                w *= gamma * lam
            out[t, j] = g
    return out


def test_q_lambda_targets_match_a_python_loop_with_truncation_and_termination():
    rng = np.random.default_rng(0)
    T, n = 8, 3
    r, qn = rng.normal(size=(T, n)).astype(np.float32), rng.normal(size=(T, n)).astype(np.float32)
    term, trunc = np.zeros((T, n), bool), np.zeros((T, n), bool)
    trunc[3, 0] = True   # truncation in the middle: bootstrap from max Q(final obs), trace cut
    term[5, 1] = True    # termination: no bootstrap
    trunc[1, 2] = term[6, 2] = True
    done = term | trunc
    g = np.asarray(pqn.q_lambda_targets(jnp.asarray(r), jnp.asarray(term), jnp.asarray(done), jnp.asarray(qn),
                                        0.9, 0.7))
    np.testing.assert_allclose(g, _q_lambda_loop(r, term, done, qn, 0.9, 0.7), rtol=1e-5, atol=1e-5)
    # by hand, at the ends of the traces
    np.testing.assert_allclose(g[3, 0], r[3, 0] + 0.9 * qn[3, 0], rtol=1e-6)             # truncated
    np.testing.assert_allclose(g[5, 1], r[5, 1], rtol=1e-6)                              # terminated
    np.testing.assert_allclose(g[T - 1, 0], r[T - 1, 0] + 0.9 * qn[T - 1, 0], rtol=1e-6)  # rollout end
    np.testing.assert_allclose(g[2, 0], r[2, 0] + 0.9 * (0.3 * qn[2, 0] + 0.7 * g[3, 0]), rtol=1e-5)
    # λ = 0 is one-step Q-learning on the true successor of every step
    g0 = np.asarray(pqn.q_lambda_targets(jnp.asarray(r), jnp.asarray(term), jnp.asarray(done), jnp.asarray(qn),
                                         0.9, 0.0))
    np.testing.assert_allclose(g0, r + 0.9 * (~term) * qn, rtol=1e-6, atol=1e-6)


@pytest.mark.slow
def test_epsilon_greedy_uses_only_the_valid_levels():
    q = jnp.zeros((5000, 11)).at[:, 4:].set(100.0)  # the masked levels look best
    u = jax.random.uniform(jax.random.PRNGKey(0), (2, 5000))
    a = np.asarray(pqn.explore(q, 4, 1.0, u[0], u[1]))
    assert a.max() < 4 and set(np.unique(a)) == {0, 1, 2, 3}
    np.testing.assert_allclose(np.bincount(a) / 5000, 0.25, atol=0.03)
    greedy = np.asarray(pqn.explore(q.at[:, 2].set(1.0), 4, 0.0, u[0], u[1]))
    np.testing.assert_array_equal(greedy, 2)


def test_epsilon_schedule_is_linear_then_flat():
    hp = pqn.make_hparams(CFG, eps_start=1.0, eps_end=0.1, eps_decay=0.5)
    eps = [float(pqn.epsilon(hp, k, 100)) for k in (0, 25, 50, 80)]
    np.testing.assert_allclose(eps, [1.0, 0.55, 0.1, 0.1], rtol=1e-6)


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="n_minibatches"):
        pqn.PQNConfig(n_envs=3, rollout_steps=3, n_minibatches=2).validate()
    with pytest.raises(ValueError, match="lam"):
        pqn.make_hparams(CFG, lam=1.5)
    assert agents.get("pqn").module is pqn


@pytest.fixture(scope="module")
def trained():
    return TRAIN_JIT(jax.random.PRNGKey(0), HP)


@pytest.mark.slow
def test_history_rows_epsilon_and_best(trained):
    state, hist = trained
    assert hist["loss"].shape == (CFG.n_episodes,)
    np.testing.assert_allclose(np.asarray(hist["epsilon"]), [float(pqn.epsilon(HP, k, 6)) for k in range(6)], rtol=1e-6)
    np.testing.assert_array_equal(np.where(~np.isnan(np.asarray(hist["eval_mste"])))[0], [1, 3, 5])
    assert float(state.best.eval_return) == np.nanmax(np.asarray(hist["eval_return"]))


@pytest.mark.slow
def test_vmap_over_two_seeds_and_two_learning_rates_equals_separate_runs():
    train = TRAIN
    hps = [pqn.make_hparams(CFG, lr=lr, n_actions=5) for lr in (1e-3, 3e-3) for _ in range(2)]
    keys = jnp.stack([jax.random.PRNGKey(s) for _ in range(2) for s in (0, 1)])
    vstate, vhist = jax.jit(jax.vmap(train))(keys, jax.tree.map(lambda *x: jnp.stack(x), *hps))
    one = TRAIN_JIT
    for i, hp in enumerate(hps):
        state, hist = one(keys[i], hp)
        np.testing.assert_allclose(np.asarray(vstate.q_params[i]), np.asarray(state.q_params), rtol=1e-4, atol=1e-5)
        for k in ("episode_return", "loss"):
            np.testing.assert_allclose(np.asarray(vhist[k][i]), np.asarray(hist[k]), rtol=1e-3, atol=1e-5)
    assert not np.allclose(np.asarray(vstate.q_params[0]), np.asarray(vstate.q_params[1]))
    assert not np.allclose(np.asarray(vstate.q_params[0]), np.asarray(vstate.q_params[2]))


@pytest.mark.slow
def test_chunked_run_equals_one_shot(trained):
    run = RUN_JIT
    state = INIT_JIT(jax.random.PRNGKey(0), HP)
    state, h1 = run(state, HP, 0, 3)
    state, h2 = run(state, HP, 3, 3)  # the same compiled chunk, from iteration 3
    ref_state, ref_hist = trained
    np.testing.assert_array_equal(np.asarray(state.q_params), np.asarray(ref_state.q_params))
    np.testing.assert_array_equal(np.asarray(state.best.params), np.asarray(ref_state.best.params))
    for k in ref_hist:
        np.testing.assert_array_equal(np.concatenate([h1[k], h2[k]]), np.asarray(ref_hist[k]))


@pytest.mark.slow
def test_saved_policy_and_deploy_spec_act_like_the_trained_policy(trained):
    state, _ = trained
    tree = jax.tree.map(np.asarray, pqn.params_to_save(pqn.select_params(state), CFG))
    obs = jax.random.uniform(jax.random.PRNGKey(3), (200, 3), minval=-2.0, maxval=2.0)
    env_state = pqn.make_env(CFG).reset(jax.random.PRNGKey(0), HP.env)[1]
    ta = np.asarray(jax.vmap(lambda o: pqn.policy(state, CFG).act((), o, env_state, HP.env)[0])(obs))
    tb = np.asarray(jax.vmap(lambda o: pqn.policy_from_saved(tree, CFG).act((), o, env_state, HP.env)[0])(obs))
    np.testing.assert_array_equal(ta, tb)
    assert set(np.round(np.unique(ta), 4)) <= {-5.0, -2.5, 0.0, 2.5, 5.0}
    tc = np.asarray(deploy.Controller(pqn.deploy_spec(tree, CFG, HP))(np.asarray(obs))).reshape(-1)
    np.testing.assert_allclose(tc, ta, atol=1e-5)


@pytest.mark.slow
def test_learns_well_above_a_random_policy():
    """The paper MDP (300 steps, π/4 from rest), 64 envs x 16 steps x 100 iterations (102k env steps).

    A uniformly random level scores about -185 (MSTE ~0.6 rad²); the best greedy
    policy must score above -60 (MSTE below ~0.2 rad²), three times better.
    """
    cfg = pqn.PQNConfig(n_envs=64, rollout_steps=16, n_episodes=100, eval_every=5)
    hp = pqn.make_hparams(cfg)
    state, _ = jax.jit(pqn.make_train(cfg)[0])(jax.random.PRNGKey(0), hp)
    m = evaluate.evaluate(pqn.policy(state, cfg, "best"), hp.env)[1]
    env = pqn.make_env(cfg)

    def rand(key):
        def act(carry, obs, s, params):
            k, carry = jax.random.split(carry)
            return env.action_to_torque(jax.random.randint(k, (), 0, params.n_actions), params), carry
        return evaluate.evaluate(evaluate.Policy(init=lambda p: key, act=act), hp.env)[1]["episode_return"]

    r = np.asarray(jax.jit(jax.vmap(rand))(jax.random.split(jax.random.PRNGKey(7), 16)))
    assert r.max() < -120
    assert float(m["episode_return"]) > -60, (float(m["episode_return"]), float(m["mste"]))


@pytest.mark.slow
def test_eval_ema_scores_and_keeps_the_polyak_average_of_the_weights():
    import dataclasses

    cfg = dataclasses.replace(CFG, n_episodes=4, eval_ema=0.3)
    run = jax.jit(pqn.make_train(cfg)[2], static_argnums=3)
    state = jax.jit(pqn.make_train(cfg)[1])(jax.random.PRNGKey(0), HP)
    ema, emas = np.asarray(state.q_params), []
    for it in range(4):  # one iteration per chunk: the average carries across a resume
        state, _ = run(state, HP, it, 1)
        ema = ema + 0.3 * (np.asarray(state.q_params) - ema)
        emas.append(ema)
    np.testing.assert_allclose(np.asarray(state.ema_params), ema, rtol=1e-5, atol=1e-6)
    best = int(state.best.episode)
    assert best in (1, 3)  # eval_every=2
    np.testing.assert_allclose(np.asarray(state.best.params), emas[best], rtol=1e-5, atol=1e-6)
    assert not np.allclose(emas[best], np.asarray(state.q_params))
