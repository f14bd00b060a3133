"""The one-scan DQN: replay buffer, target updates, ε schedule, Bellman targets, masking, determinism, vmap,
chunking, and that it learns. Tiny configs; each compiled function is shared through module fixtures."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax.env import evaluate
from elbow_jax.agents import dqn
from elbow_jax.env import ElbowEnv, EnvState, action_to_torque, torque_levels

# Config A: 4 episodes x 20 steps = 80 transitions into a 64-row buffer (wraps), 3 of 11 actions valid.
CFG_A = dqn.DQNConfig(hidden=(16, 16), max_actions=11, buffer_size=64, batch_size=16, n_envs=1, n_episodes=4,
                      steps_per_episode=20, learning_starts=16, updates_per_step=1, target_update_period=7)
HP_A = dqn.make_hparams(CFG_A, n_actions=3, eps_start=0.5, eps_decay=0.9, eps_min=0.3, dt=0.05)


@pytest.fixture(scope="module")
def fns_a():
    train, init, run = dqn.make_train(CFG_A)
    return jax.jit(train), jax.jit(init), jax.jit(run, static_argnums=3)


@pytest.fixture(scope="module")
def trained_a(fns_a):
    state, history = fns_a[0](jax.random.PRNGKey(0), HP_A)
    return jax.device_get(state), jax.device_get(history)


# --------------------------------------------------------------------------- replay buffer

def test_buffer_add_wraps_around_in_order():
    buf = jnp.zeros((5, 9))
    rows = jnp.arange(27.0).reshape(3, 9)
    out = np.asarray(dqn.buffer_add(buf, rows, 4))  # positions 4, 0, 1
    np.testing.assert_array_equal(out[[4, 0, 1]], np.asarray(rows))
    np.testing.assert_array_equal(out[[2, 3]], 0.0)
    out = np.asarray(dqn.buffer_add(jnp.asarray(out), rows + 100, 12))  # 12 % 5 = 2: positions 2, 3, 4
    np.testing.assert_array_equal(out[[2, 3, 4]], np.asarray(rows) + 100)
    np.testing.assert_array_equal(out[[0, 1]], np.asarray(rows)[[1, 2]])


def test_buffer_sample_draws_only_stored_rows_and_all_of_them():
    buf = jnp.concatenate([jnp.arange(1.0, 4.0)[:, None] * jnp.ones((3, 9)), jnp.full((7, 9), -1.0)])
    batch = np.asarray(dqn.buffer_sample(jax.random.PRNGKey(3), buf, 3, 3000))
    assert batch.shape == (3000, 9)
    firsts = batch[:, 0]
    assert set(np.unique(firsts)) == {1.0, 2.0, 3.0}  # never an unwritten (-1) row
    np.testing.assert_allclose(np.bincount(firsts.astype(int))[1:] / 3000, 1 / 3, atol=0.04)


def _resimulate(rows, params):
    """Replay the stored actions from the reset state with the env's own step; return per-row fields."""
    env = ElbowEnv(params.max_actions)
    obs, state = env.reset(jax.random.PRNGKey(0), params)
    out = []
    for row in rows:
        a = int(row[3])
        nobs, state, reward, _, _ = env.step_torque(None, state, action_to_torque(a, params), params)
        out.append(np.concatenate([np.asarray(obs), [a, float(reward)], np.asarray(nobs), [0.0]]))
        obs = nobs
    return np.array(out)


@pytest.mark.slow
def test_training_buffer_holds_the_last_transitions_wrapped_and_truncation_bootstraps(trained_a):
    state, _ = trained_a
    buf = np.asarray(state.buffer)
    steps, size = CFG_A.steps_per_episode, CFG_A.buffer_size
    # Transition t of 80 sits at row t % 64: episode 3 (t = 60..79) is rows 60..63 then 0..15.
    ep3 = np.concatenate([buf[60:64], buf[0:16]])
    np.testing.assert_allclose(ep3, _resimulate(ep3, HP_A.env), rtol=1e-5, atol=1e-5)
    ep1 = buf[20:40]
    np.testing.assert_allclose(ep1, _resimulate(ep1, HP_A.env), rtol=1e-5, atol=1e-5)
    # Truncation at the horizon is not terminal: flag 0, next_obs the last state (not the reset state).
    last = ep3[-1]
    assert last[8] == 0.0 and np.all(buf[:, 8] == 0.0)
    reset_obs = np.array([0.0, 0.0, -np.pi / 4])
    np.testing.assert_allclose(np.asarray(state.obs)[0], reset_obs, atol=1e-6)  # the env did auto-reset
    assert not np.allclose(last[5:8], reset_obs, atol=1e-3)  # ... but the stored next_obs is the last state
    assert 4 * steps > size  # the buffer did wrap


# --------------------------------------------------------------------------- ε schedule

def test_epsilon_schedule_values(trained_a):
    _, history = trained_a
    k = np.arange(CFG_A.n_episodes)
    np.testing.assert_allclose(history["epsilon"], np.maximum(0.3, 0.5 * 0.9**k), rtol=1e-6)
    hp = dqn.HParams()
    np.testing.assert_allclose(float(dqn.epsilon(hp, 0)), 1.0)
    # The paper's rule: 0.995**299 = 0.2236 at the last of 300 episodes, far above the 0.05 floor.
    np.testing.assert_allclose(float(dqn.epsilon(hp, 299)), 0.995**299, rtol=1e-5)
    assert float(dqn.epsilon(hp, 299)) > 0.2
    fast = hp.replace(eps_decay=0.5)
    np.testing.assert_allclose(float(dqn.epsilon(fast, 3)), 0.125, rtol=1e-6)
    np.testing.assert_allclose(float(dqn.epsilon(fast, 10)), 0.05, rtol=1e-6)  # floor: 0.5**10 < 0.05


# --------------------------------------------------------------------------- Bellman target and masking

def test_td_target_bootstraps_unless_terminated_and_ignores_invalid_actions():
    q_next_target = jnp.array([[1.0, 5.0, 9.0], [2.0, -1.0, 50.0]])  # column 2 invalid (n_actions = 2)
    q_next_online = jnp.array([[3.0, 1.0, 100.0], [0.0, 4.0, 100.0]])
    reward = jnp.array([1.0, -2.0])
    y = dqn.td_target(reward, jnp.array([0.0, 0.0]), 0.9, q_next_target, q_next_online, 2, False)
    np.testing.assert_allclose(y, [1.0 + 0.9 * 5.0, -2.0 + 0.9 * 2.0], rtol=1e-6)
    y = dqn.td_target(reward, jnp.array([1.0, 0.0]), 0.9, q_next_target, q_next_online, 2, False)
    np.testing.assert_allclose(y, [1.0, -2.0 + 0.9 * 2.0], rtol=1e-6)  # terminated: no bootstrap
    # Double DQN: the online argmax over valid actions (0, then 1) picks the target's value.
    y = dqn.td_target(reward, jnp.array([0.0, 0.0]), 0.9, q_next_target, q_next_online, 2, True)
    np.testing.assert_allclose(y, [1.0 + 0.9 * 1.0, -2.0 + 0.9 * -1.0], rtol=1e-6)
    # All three actions valid: the max is the formerly masked column.
    y = dqn.td_target(reward, jnp.array([0.0, 0.0]), 0.9, q_next_target, q_next_online, 3, False)
    np.testing.assert_allclose(y, [1.0 + 0.9 * 9.0, -2.0 + 0.9 * 50.0], rtol=1e-6)


def test_masked_actions_are_never_taken_in_training_nor_by_the_greedy_policy(trained_a, fns_a):
    state, _ = trained_a
    n = int(HP_A.env.n_actions)
    actions = np.asarray(state.buffer[:, 3]).astype(int)
    assert set(np.unique(actions)) == set(range(n))  # all valid levels used, nothing above
    # The test can fail: the raw (unmasked) Q-network prefers an invalid action on many stored states.
    obs = jnp.asarray(state.buffer[:, :3])
    raw = np.asarray(jnp.argmax(dqn.q_values(state.q_params, obs, CFG_A), -1))
    init_q = fns_a[1](jax.random.PRNGKey(0), HP_A).q_params
    raw_init = np.asarray(jnp.argmax(dqn.q_values(init_q, obs, CFG_A), -1))
    assert np.any(raw >= n) or np.any(raw_init >= n)
    policy = dqn.greedy_policy(state.q_params, CFG_A)
    env_state = EnvState(x=jnp.zeros(2), time=jnp.int32(0))
    taus = np.asarray(jax.vmap(lambda o: policy.act((), o, env_state, HP_A.env)[0])(obs))
    levels = np.asarray(torque_levels(HP_A.env))[:n]
    np.testing.assert_allclose(levels, [-5.0, 0.0, 5.0], atol=1e-6)
    assert np.all(np.min(np.abs(taus[:, None] - levels[None]), axis=1) < 1e-6)
    masked = np.asarray(jnp.argmax(dqn.masked_q(dqn.q_values(state.q_params, obs, CFG_A), n), -1))
    assert masked.max() < n


# --------------------------------------------------------------------------- determinism, vmap, chunking

def test_same_key_same_parameters_other_key_other_parameters(trained_a, fns_a):
    state, history = trained_a
    again, history2 = fns_a[0](jax.random.PRNGKey(0), HP_A)
    np.testing.assert_array_equal(np.asarray(again.q_params), np.asarray(state.q_params))
    np.testing.assert_array_equal(np.asarray(history2["episode_return"]), history["episode_return"])
    other, _ = fns_a[0](jax.random.PRNGKey(1), HP_A)
    assert not np.allclose(np.asarray(other.q_params), np.asarray(state.q_params))


@pytest.mark.slow
def test_vmapped_train_over_seeds_and_learning_rates_equals_separate_runs(fns_a):
    keys = jnp.stack([jax.random.PRNGKey(0), jax.random.PRNGKey(7)])
    hps = jax.tree.map(lambda *v: jnp.stack([jnp.asarray(x) for x in v]), HP_A, HP_A.replace(lr=3e-3))
    vstate, vhist = jax.jit(jax.vmap(dqn.make_train(CFG_A)[0]))(keys, hps)
    for i, hp in enumerate([HP_A, HP_A.replace(lr=3e-3)]):
        state, hist = fns_a[0](keys[i], hp)
        np.testing.assert_allclose(np.asarray(vstate.q_params[i]), np.asarray(state.q_params), rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(np.asarray(vhist["episode_return"][i]), np.asarray(hist["episode_return"]),
                                   rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(np.asarray(vhist["loss"][i]), np.asarray(hist["loss"]), rtol=1e-3, atol=1e-6)
    assert not np.allclose(np.asarray(vstate.q_params[0]), np.asarray(vstate.q_params[1]))


@pytest.mark.slow
def test_chunked_run_equals_one_shot_train(trained_a, fns_a):
    _, init, run = fns_a
    state = init(jax.random.PRNGKey(0), HP_A)
    hists = []
    for first in (0, 2):
        state, h = run(state, HP_A, first, 2)
        hists.append(jax.device_get(h))
    ref_state, ref_hist = trained_a
    np.testing.assert_allclose(np.asarray(state.q_params), ref_state.q_params, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(state.buffer), ref_state.buffer, rtol=1e-5, atol=1e-6)
    for k in ("episode_return", "epsilon", "mste"):
        np.testing.assert_allclose(np.concatenate([h[k] for h in hists]), ref_hist[k], rtol=1e-5, atol=1e-6)


# --------------------------------------------------------------------------- target network timing

# One step per episode, so one `run(..., first_episode=k, 1)` call is exactly global env step k.
CFG_T = dqn.DQNConfig(hidden=(8,), max_actions=3, buffer_size=32, batch_size=4, n_envs=1, n_episodes=14,
                      steps_per_episode=1, learning_starts=6, updates_per_step=1, target_update_period=4)


def _per_step_params(config, hp):
    _, init, run = dqn.make_train(config)
    run1 = jax.jit(lambda s, k: run(s, hp, k, 1))
    state = jax.jit(init)(jax.random.PRNGKey(2), hp)
    q0 = np.asarray(state.q_params)
    qs, targets = [], []
    for k in range(config.n_episodes):
        state, _ = run1(state, k)
        qs.append(np.asarray(state.q_params))
        targets.append(np.asarray(state.target_params))
    return q0, qs, targets


def test_hard_target_copy_exactly_at_multiples_of_the_period_once_learning():
    hp = dqn.make_hparams(CFG_T, n_actions=3)
    q0, qs, targets = _per_step_params(CFG_T, hp)
    first_learn = CFG_T.learning_starts - 1  # step k stores k+1 transitions
    expected, synced = q0, []
    for k in range(CFG_T.n_episodes):
        learning = k >= first_learn
        if not learning:
            np.testing.assert_array_equal(qs[k], q0)  # no gradient step yet
        if learning and k % CFG_T.target_update_period == 0:
            expected = qs[k]
            synced.append(k)
        np.testing.assert_array_equal(targets[k], expected)
        if learning and k not in synced:
            assert not np.array_equal(targets[k], qs[k])  # online net moved on since the copy
    assert synced == [8, 12]


def test_polyak_target_follows_every_gradient_step():
    config = dataclasses.replace(CFG_T, polyak=True, n_episodes=10)
    hp = dqn.make_hparams(config, n_actions=3, target_tau=0.25)
    q0, qs, targets = _per_step_params(config, hp)
    expected = q0.astype(np.float64)
    for k in range(config.n_episodes):
        if k >= config.learning_starts - 1:
            expected = 0.25 * qs[k] + 0.75 * expected
        np.testing.assert_allclose(targets[k], expected, rtol=1e-5, atol=1e-6)
    assert not np.allclose(targets[-1], q0) and not np.allclose(targets[-1], qs[-1])


# --------------------------------------------------------------------------- it learns

CFG_L = dqn.DQNConfig(hidden=(32, 32), max_actions=11, buffer_size=2048, batch_size=32, n_envs=1, n_episodes=8,
                      steps_per_episode=40, learning_starts=64, updates_per_step=4, target_update_period=50)


def _random_policy(key):
    def act(carry, obs, state, params):
        a = jax.random.randint(jax.random.fold_in(carry, state.time), (), 0, params.n_actions)
        return action_to_torque(a, params), carry

    return evaluate.Policy(init=lambda params: key, act=act)


@pytest.mark.slow
def test_trained_greedy_return_is_clearly_above_a_random_policy():
    hp = dqn.make_hparams(CFG_L, dt=0.05, gamma=0.9, lr=3e-3, eps_decay=0.8)
    train = jax.jit(dqn.make_train(CFG_L)[0])
    greedy = jax.jit(lambda q: evaluate.evaluate(dqn.greedy_policy(q, CFG_L), hp.env)[1]["episode_return"])
    trained = np.array([float(greedy(train(jax.random.PRNGKey(seed), hp)[0].q_params)) for seed in (0, 1)])
    rand = np.asarray(jax.jit(jax.vmap(lambda k: evaluate.evaluate(_random_policy(k), hp.env)[1]["episode_return"]))(
        jax.random.split(jax.random.PRNGKey(1), 16)))
    # Random torques cost about -24 over the 2 s episode; a trained policy reaches π/4 and holds it (about -6).
    assert np.mean(trained) > 0.6 * np.mean(rand), (trained, np.mean(rand))
    assert np.min(trained) > np.mean(rand), (trained, np.mean(rand))


@pytest.mark.slow
def test_moved_dqn_reproduces_the_pre_registry_dqn():
    """Golden numbers from ``elbow_jax.dqn`` before it moved to ``elbow_jax.agents.dqn`` (same config, same key).

    Measured bit-identical on the development machine (jax 0.10.2, XLA:CPU); the
    tolerance only allows for another CPU's float rounding.
    """
    kw = dict(hidden=(16, 16), n_episodes=5, steps_per_episode=40, learning_starts=64, buffer_size=300,
              batch_size=16, target_update_period=25)
    config = dqn.DQNConfig(**kw)
    state, hist = jax.jit(dqn.make_train(config)[0])(jax.random.PRNGKey(11),
                                                      dqn.make_hparams(config, n_actions=7, eps_decay=0.8))
    q = np.asarray(state.q_params, np.float64)
    np.testing.assert_allclose([q.sum(), np.abs(q).sum()], [-8.98385361583587, 115.98267426642906], rtol=1e-5)
    np.testing.assert_allclose(np.asarray(hist["episode_return"]),
                               [-27.024940490722656, -20.296897888183594, -17.057525634765625, -36.230682373046875,
                                -23.068069458007812], rtol=1e-5)
    np.testing.assert_allclose(np.asarray(hist["loss"])[1:], [0.13176721334457397, 0.13565875589847565,
                                                              0.18685618042945862, 0.1983974277973175], rtol=1e-4)


# --------------------------------------------------------------------------- learning-rate decay, fast mode

@pytest.mark.slow
def test_lr_final_frac_decays_the_rate_linearly_per_episode_and_chunks_equal_one_run(trained_a):
    config = dataclasses.replace(CFG_A, lr_final_frac=0.25)
    _, init, run = dqn.make_train(config)
    run1 = jax.jit(run, static_argnums=3)
    state = jax.jit(init)(jax.random.PRNGKey(0), HP_A)
    rates = []
    for k in range(config.n_episodes):
        state, _ = run1(state, HP_A, k, 1)
        rates.append(float(state.opt_state.hyperparams["learning_rate"]))
    np.testing.assert_allclose(rates, [1e-3 * (1 - 0.75 * k / 3) for k in range(4)], rtol=1e-6)
    one, _ = jax.jit(dqn.make_train(config)[0])(jax.random.PRNGKey(0), HP_A)
    np.testing.assert_array_equal(np.asarray(one.q_params), np.asarray(state.q_params))
    const = trained_a[0]  # the same run at the constant rate (lr_final_frac 1, the default)
    assert float(const.opt_state.hyperparams["learning_rate"]) == pytest.approx(1e-3)
    assert not np.allclose(np.asarray(const.q_params), np.asarray(one.q_params))


def test_lr_final_frac_is_checked_and_the_fast_mode_preset_is_valid():
    for bad in (0.0, 1.5):
        with pytest.raises(ValueError, match="lr_final_frac"):
            dqn.DQNConfig(lr_final_frac=bad).validate()
    config = dqn.DQNConfig(**dqn.FAST_CONFIG).validate()
    hp = dqn.make_hparams(config, **dqn.FAST_HPARAMS)
    assert config.n_envs == 8 and config.lr_final_frac < 1 and dqn.DQNConfig().lr_final_frac == 1.0
    assert float(dqn.epsilon(hp, config.n_episodes - 1)) <= 0.02  # ε at its floor well before the end
