"""TD3 and DDPG: the target (smoothing, clipped double Q, truncation vs termination), delayed actor and
target updates at the documented steps, the buffer, vmap, chunking, best params, export, and that it learns.
Tiny configs; each compiled function is shared through module fixtures."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax import deploy
from elbow_jax.env import evaluate
from elbow_jax.agents import actor_critic, evaluation, get, td3
from elbow_jax.agents.networks import as_tree
from elbow_jax.env import ElbowEnv

# Config A: 4 episodes x 20 steps = 80 transitions into a 64-row buffer (wraps).
CFG_A = td3.TD3Config(hidden=(16, 16), buffer_size=64, batch_size=16, n_episodes=4, steps_per_episode=20,
                      learning_starts=24, eval_every=2)
HP_A = td3.make_hparams(CFG_A, dt=0.05, expl_noise=0.3)


@pytest.fixture(scope="module")
def fns_a():
    train, init, run = td3.make_train(CFG_A)
    return jax.jit(train), jax.jit(init), jax.jit(run, static_argnums=3)


@pytest.fixture(scope="module")
def trained_a(fns_a):
    state, history = fns_a[0](jax.random.PRNGKey(0), HP_A)
    return jax.device_get(state), jax.device_get(history)


def _nets(cfg, key=0):
    """Freshly initialised (actor, critics) flat parameters of ``cfg``."""
    state = jax.jit(td3.make_train(cfg)[1])(jax.random.PRNGKey(key), td3.make_hparams(cfg))
    return state.actor, state.critics


def _apply(flat, net, in_dim, x):
    return np.asarray(net.apply(as_tree(flat, net, in_dim), jnp.asarray(x, jnp.float32)), np.float64)


# --------------------------------------------------------------------------- the target

def test_target_smooths_clips_takes_the_min_and_bootstraps_through_truncation_only():
    cfg = dataclasses.replace(CFG_A, hidden=(8,))
    actor, critics = _nets(cfg)
    hp = td3.make_hparams(cfg, gamma=0.9, policy_noise=0.2, noise_clip=0.3)
    rng = np.random.default_rng(0)
    obs, next_obs = rng.normal(size=(6, 3)), rng.normal(size=(6, 3))
    torque = rng.uniform(-5, 5, (6, 1))
    reward = rng.normal(size=6)
    terminated = np.array([0, 1, 0, 1, 0, 0.0])  # rows 0/1 and 2/3 differ only in the flag
    next_obs[1], next_obs[3], obs[1], obs[3] = next_obs[0], next_obs[2], obs[0], obs[2]
    noise = np.array([[3.0], [3.0], [-0.5], [-0.5], [0.0], [-9.0]])  # 3.0 and -9.0 are clipped to ±noise_clip
    batch = np.concatenate([obs, torque, reward[:, None], next_obs, terminated[:, None]], 1).astype(np.float32)
    y = np.asarray(jax.jit(td3.make_target(cfg))(actor, critics, jnp.asarray(batch), jnp.asarray(noise, jnp.float32),
                                                 hp), np.float64)
    # Independent reference: flax apply on the pytrees, NumPy smoothing and min.
    a_net, c_net = td3.make_actor(cfg, 1), actor_critic.make_critic(cfg)
    u = np.tanh(_apply(actor, a_net, 3, next_obs))
    u = np.clip(u + np.clip(0.2 * noise, -0.3, 0.3), -1, 1)
    q = np.stack([_apply(c, c_net, 4, np.concatenate([next_obs, u], 1))[:, 0] for c in np.asarray(critics)])
    assert np.any(q[0] < q[1]) and np.any(q[0] > q[1])  # the min picks from both critics
    expected = reward + 0.9 * (1 - terminated) * q.min(0)
    np.testing.assert_allclose(y, expected, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(y[[1, 3]], reward[[1, 3]], rtol=1e-6)  # terminated: no bootstrap term at all
    assert np.all(np.abs(y[[0, 2]] - reward[[0, 2]]) > 1e-3)  # truncation (flag 0): bootstrapped
    # smoothing matters: without it the target differs where the noise is nonzero
    y0 = np.asarray(td3.make_target(cfg)(actor, critics, jnp.asarray(batch), jnp.asarray(noise, jnp.float32),
                                         hp.replace(policy_noise=0.0)))
    assert np.all(np.abs(y0 - y)[[0, 2, 5]] > 1e-6) and np.isclose(y0[4], y[4])
    # pre_tanh_noise (SAC's form): the clipped noise goes inside the tanh
    y_pre = np.asarray(td3.make_target(dataclasses.replace(cfg, pre_tanh_noise=True))(
        actor, critics, jnp.asarray(batch), jnp.asarray(noise, jnp.float32), hp), np.float64)
    u_pre = np.tanh(_apply(actor, a_net, 3, next_obs) + np.clip(0.2 * noise, -0.3, 0.3))
    q_pre = np.stack([_apply(c, c_net, 4, np.concatenate([next_obs, u_pre], 1))[:, 0] for c in np.asarray(critics)])
    np.testing.assert_allclose(y_pre, reward + 0.9 * (1 - terminated) * q_pre.min(0), rtol=1e-5, atol=1e-6)
    assert np.any(np.abs(y_pre - y) > 1e-6)


def test_smoothed_target_action_values():
    a = jnp.array([0.0, 0.9, -0.95, 0.5])
    eps = jnp.array([1.0, 1.0, -10.0, -0.5])
    np.testing.assert_allclose(td3.smoothed_target_action(a, eps, 0.2, 0.5), [0.2, 1.0, -1.0, 0.4], atol=1e-6)


def _resimulate(rows, params):
    """Replay the stored torques from the reset state with the env's own step; the expected rows."""
    env = ElbowEnv(continuous=True)
    obs, state = env.reset(jax.random.PRNGKey(0), params)
    out = []
    for row in rows:
        nobs, state, reward, _, _ = env.step_env(None, state, row[3:4], params)
        out.append(np.concatenate([np.asarray(obs), row[3:4], [float(reward)], np.asarray(nobs), [0.0]]))
        obs = nobs
    return np.array(out)


@pytest.mark.slow
def test_buffer_holds_the_transitions_in_newton_metres_and_the_final_observation_at_truncation(trained_a):
    state, _ = trained_a
    buf = np.asarray(state.buffer)
    ep3 = np.concatenate([buf[60:64], buf[0:16]])  # transition t of 80 sits at row t % 64
    np.testing.assert_allclose(ep3, _resimulate(ep3, HP_A.env), rtol=1e-5, atol=1e-5)
    assert np.all(np.abs(buf[:, 3]) <= 5.0) and np.abs(buf[:, 3]).max() > 1.0  # N·m, within ±torque_max
    assert np.all(buf[:, 8] == 0.0)  # a time limit is never terminal
    reset_obs = np.array([0.0, 0.0, -np.pi / 4])
    np.testing.assert_allclose(np.asarray(state.obs)[0], reset_obs, atol=1e-6)  # the env did auto-reset
    assert not np.allclose(ep3[-1, 5:8], reset_obs, atol=1e-3)  # ... the stored next_obs is the last state


# --------------------------------------------------------------------------- update timing

# One step per episode, so one `run(..., first_episode=k, 1)` call is exactly global env step k.
CFG_T = td3.TD3Config(hidden=(8,), buffer_size=32, batch_size=4, n_episodes=12, steps_per_episode=1,
                      learning_starts=4, policy_delay=3)


def _per_step(config, hp):
    _, init, run = td3.make_train(config)
    run1 = jax.jit(lambda s, k: run(s, hp, k, 1))
    state = jax.jit(init)(jax.random.PRNGKey(2), hp)
    out = [jax.device_get(state)]
    for k in range(config.n_episodes):
        state, _ = run1(state, k)
        out.append(jax.device_get(state))
    return out  # out[k + 1] is the state after global step k


def test_critics_every_step_actor_and_targets_only_every_policy_delay_steps():
    hp = td3.make_hparams(CFG_T, tau=0.3)
    states = _per_step(CFG_T, hp)
    first = CFG_T.learning_starts - 1  # step 3 stores the 4th transition: gradient step c = 1
    actor_steps = []
    t_actor, t_critics = np.asarray(states[0].actor, np.float64), np.asarray(states[0].critics, np.float64)
    for k in range(CFG_T.n_episodes):
        before, after = states[k], states[k + 1]
        c = k - first + 1
        critics_moved = not np.array_equal(after.critics, before.critics)
        actor_moved = not np.array_equal(after.actor, before.actor)
        assert critics_moved == (c >= 1), k
        if actor_moved:
            actor_steps.append(c)
            t_actor = 0.3 * after.actor + 0.7 * t_actor
            t_critics = 0.3 * after.critics + 0.7 * t_critics
        else:
            np.testing.assert_array_equal(after.target_actor, before.target_actor)
            np.testing.assert_array_equal(after.target_critics, before.target_critics)
        np.testing.assert_allclose(after.target_actor, t_actor, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(after.target_critics, t_critics, rtol=1e-5, atol=1e-6)
    assert actor_steps == [3, 6, 9]  # gradient steps c with c % policy_delay == 0


def test_ddpg_is_one_critic_no_smoothing_no_delay():
    ddpg = get("ddpg")
    cfg = ddpg.config(hidden=(8,), buffer_size=32, batch_size=4, n_episodes=7, steps_per_episode=1, learning_starts=4)
    hp = ddpg.make_hparams(cfg, tau=0.3)
    assert (cfg.n_critics, cfg.policy_delay, float(hp.policy_noise)) == (1, 1, 0.0)
    states = _per_step(cfg, hp)
    assert states[-1].critics.shape[0] == 1
    moved = [not np.array_equal(states[k + 1].actor, states[k].actor) for k in range(cfg.n_episodes)]
    assert moved == [False] * 3 + [True] * 4  # the actor moves on every gradient step
    assert td3.deploy_spec(td3.params_to_save(states[-1].actor, cfg), cfg, hp)["learner"] == "ddpg"


# --------------------------------------------------------------------------- determinism, vmap, chunking

@pytest.mark.slow
def test_vmapped_train_over_seeds_and_learning_rates_equals_separate_runs(fns_a):
    keys = jnp.stack([jax.random.PRNGKey(0), jax.random.PRNGKey(7)])
    hp2 = HP_A.replace(lr_actor=3e-3, lr_critic=3e-3)
    hps = jax.tree.map(lambda *v: jnp.stack([jnp.asarray(x) for x in v]), HP_A, hp2)
    vstate, vhist = jax.jit(jax.vmap(td3.make_train(CFG_A)[0]))(keys, hps)
    for i, hp in enumerate([HP_A, hp2]):
        state, hist = fns_a[0](keys[i], hp)
        for name in ("actor", "critics", "target_critics"):
            np.testing.assert_allclose(np.asarray(getattr(vstate, name)[i]), np.asarray(getattr(state, name)),
                                       rtol=1e-4, atol=1e-5)
        for name in ("episode_return", "critic_loss", "eval_return"):
            np.testing.assert_allclose(np.asarray(vhist[name][i]), np.asarray(hist[name]), rtol=1e-4, atol=1e-5)
    assert not np.allclose(np.asarray(vstate.actor[0]), np.asarray(vstate.actor[1]))


@pytest.mark.slow
def test_chunked_run_equals_one_shot_train(trained_a, fns_a):
    _, init, run = fns_a
    state = init(jax.random.PRNGKey(0), HP_A)
    hists = []
    for first in (0, 2):
        state, h = run(state, HP_A, first, 2)
        hists.append(jax.device_get(h))
    ref_state, ref_hist = trained_a
    # `train` is init and run fused in one XLA program, which may round differently (with the tests' XLA flags one
    # ulp: critics 6e-8 apart); --resume's bit equality (chunks of the same compiled run) is test_train_cli's.
    for name in ("actor", "critics", "target_actor", "buffer"):
        np.testing.assert_allclose(np.asarray(getattr(state, name)), getattr(ref_state, name), rtol=1e-5, atol=1e-6)
    for k in ref_hist:
        np.testing.assert_allclose(np.concatenate([h[k] for h in hists]), ref_hist[k], rtol=1e-5, atol=1e-6)


def test_history_and_best_params_keep_the_best_evaluated_episode(trained_a):
    state, hist = trained_a
    evaluated = ~np.isnan(hist["eval_return"])
    np.testing.assert_array_equal(evaluated, [False, True, False, True])  # eval_every=2 (episodes 1 and 3)
    assert np.isnan(hist["critic_loss"][0]) and np.all(np.isfinite(hist["critic_loss"][1:]))  # learning from step 23
    np.testing.assert_allclose(hist["expl_noise"], 0.3 * 0.99 ** np.arange(4), rtol=1e-6)
    best_ep = int(np.nanargmax(hist["eval_return"]))
    assert int(state.best.episode) == best_ep
    np.testing.assert_allclose(state.best.eval_return, hist["eval_return"][best_ep])
    np.testing.assert_allclose(state.best.eval_mste, hist["eval_mste"][best_ep])
    # the kept parameters give that return again, and differ from the final ones if the best was not the last
    env = ElbowEnv(continuous=True)
    act = lambda p: (lambda o: td3.scale_action(jnp.tanh(td3.make_actor(CFG_A, 1).apply(
        as_tree(p, td3.make_actor(CFG_A, 1), 3), o)), -5.0, 5.0))
    mste, ret = jax.jit(lambda p: evaluation.greedy_episode(env, act(p), HP_A.env, CFG_A.steps_per_episode))(
        state.best.params)
    np.testing.assert_allclose(ret, state.best.eval_return, rtol=1e-5)
    # the policy of "best" is that actor and of "final" the last one
    np.testing.assert_array_equal(td3.select_params(state, "best"), state.best.params)
    np.testing.assert_array_equal(td3.select_params(state, "final"), state.actor)
    with pytest.raises(ValueError, match="which"):
        td3.select_params(state, "last")


def test_policy_and_deploy_spec_give_the_same_torque(trained_a):
    state, _ = trained_a
    tree = td3.params_to_save(state.actor, CFG_A)
    pol = td3.policy_from_saved(tree, CFG_A)
    spec = deploy.validate_spec(td3.deploy_spec(tree, CFG_A, HP_A))
    assert spec["head"]["kind"] == "tanh" and spec["learner"] == "td3"
    ctrl = deploy.Controller(spec)
    obs = np.random.default_rng(0).uniform(spec["obs_low"], spec["obs_high"], (50, 3)).astype(np.float32)
    ours = np.asarray(jax.vmap(lambda o: pol.act((), o, None, HP_A.env)[0])(jnp.asarray(obs)))
    theirs = np.array([float(np.reshape(ctrl(o), -1)[0]) for o in obs])
    np.testing.assert_allclose(theirs, ours, rtol=1e-4, atol=1e-4)
    assert np.all(np.abs(ours) <= 5.0)


def test_config_and_hparams_validation_name_the_field():
    with pytest.raises(ValueError, match="n_critics"):
        td3.TD3Config(n_critics=3).validate()
    with pytest.raises(ValueError, match="policy_delay"):
        td3.TD3Config(policy_delay=0).validate()
    with pytest.raises(ValueError, match="learning_starts"):
        td3.TD3Config(batch_size=64, learning_starts=10).validate()
    with pytest.raises(ValueError, match="tau"):
        td3.make_hparams(td3.TD3Config(), tau=0.0)
    with pytest.raises(ValueError, match="unknown"):
        td3.make_hparams(td3.TD3Config(), n_levels=3)
    hp = td3.make_hparams(td3.TD3Config(), lr=2e-4, alpha=3.0)
    assert float(hp.lr_actor) == float(hp.lr_critic) == 2e-4 and float(hp.env.alpha) == 3.0


# --------------------------------------------------------------------------- it learns

CFG_L = td3.TD3Config(hidden=(32, 32), buffer_size=4096, batch_size=64, n_episodes=12, steps_per_episode=40,
                      learning_starts=200, updates_per_step=2, eval_every=4)


def _random_policy(key):
    def act(carry, obs, state, params):
        return jax.random.uniform(jax.random.fold_in(carry, state.time), (), minval=-5.0, maxval=5.0), carry

    return evaluate.Policy(init=lambda params: key, act=act)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["td3", "ddpg"])
def test_trained_greedy_return_is_clearly_above_a_random_policy(name):
    learner = get(name)
    cfg = learner.config(**{f.name: getattr(CFG_L, f.name) for f in dataclasses.fields(CFG_L)
                            if f.name not in ("n_critics", "policy_delay")})
    hp = learner.make_hparams(cfg, dt=0.05, gamma=0.9, lr=3e-3, lr_final_frac=1.0, expl_noise=0.3)
    train = jax.jit(learner.make_train(cfg)[0])
    greedy = jax.jit(lambda s: evaluate.evaluate(learner.policy(s, cfg), hp.env)[1]["episode_return"])  # best
    trained = np.array([float(greedy(train(jax.random.PRNGKey(seed), hp)[0])) for seed in (0, 1)])
    rand = np.asarray(jax.jit(jax.vmap(lambda k: evaluate.evaluate(_random_policy(k), hp.env)[1]["episode_return"]))(
        jax.random.split(jax.random.PRNGKey(1), 16)))
    # Random torques cost about -20 over the 2 s episode; reaching π/4 and holding it costs about -5.
    assert trained.min() > rand.mean() + 8.0, (trained, rand.mean())


@pytest.mark.slow
def test_eval_target_scores_and_keeps_the_target_actor():
    cfg = dataclasses.replace(CFG_A, n_episodes=3, eval_every=1, eval_target=True)
    hp = td3.make_hparams(cfg, dt=0.05, expl_noise=0.3)
    _, init, run = td3.make_train(cfg)
    run = jax.jit(run, static_argnums=3)
    state, targets, actors, returns = jax.jit(init)(jax.random.PRNGKey(0), hp), [], [], []
    for ep in range(3):  # one episode per chunk, as a resumed run
        state, h = run(state, hp, ep, 1)
        targets.append(np.asarray(state.target_actor))
        actors.append(np.asarray(state.actor))
        returns.append(float(h["eval_return"][0]))
    env = ElbowEnv(continuous=True)
    net = td3.make_actor(cfg, 1)
    score = jax.jit(lambda p: evaluation.greedy_episode(env, lambda o: td3.scale_action(
        jnp.tanh(net.apply(as_tree(p, net, 3), o)), -5.0, 5.0), hp.env, cfg.steps_per_episode)[1])
    np.testing.assert_allclose(returns, [float(score(t)) for t in targets], rtol=1e-5)
    assert not np.allclose(returns[1:], [float(score(a)) for a in actors[1:]], rtol=1e-5)  # learning from step 23
    np.testing.assert_array_equal(np.asarray(state.best.params), targets[int(state.best.episode)])
