"""TD3's n-step targets (``TD3Config.n_step``, :mod:`elbow_jax.agents.nstep`): the n-step rows against a hand
computation (termination and truncation cuts included), the rows a training run writes against its 1-step twin,
the target, when learning starts, n_step=1 as the 1-step program, and bad values rejected."""

import dataclasses
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax.agents import actor_critic, get, nstep, replay, td3

LAY = replay.layout(3, 1)  # obs 0:3 | action 3 | reward 4 | next_obs 5:8 | terminated 8; n-step: discount 9
ROOT = Path(__file__).resolve().parents[1]


def _window_row(obs, action, reward, next_obs, terminated, done):
    return np.concatenate([obs, [action, reward], next_obs, [terminated, done]])


def test_oldest_rows_against_a_hand_computation_with_termination_and_truncation_cuts():
    g, n = 0.9, 3
    rng = np.random.default_rng(0)
    obs, nxt = rng.normal(size=(n, 4, 3)), rng.normal(size=(n, 4, 3))
    act, rew = rng.normal(size=(n, 4)), rng.normal(size=(n, 4))
    # (terminated, done) per step k = 0, 1, 2 of each env:
    flags = [[(0, 0), (0, 0), (0, 0)],   # env 0: no episode end, the full 3 steps
             [(0, 1), (0, 0), (1, 1)],   # env 1: truncated at k=0 (what follows is another episode)
             [(0, 0), (1, 1), (0, 0)],   # env 2: terminated at k=1
             [(0, 0), (0, 1), (0, 0)]]   # env 3: truncated at k=1
    window = np.array([[_window_row(obs[k, e], act[k, e], rew[k, e], nxt[k, e], *flags[e][k]) for e in range(4)]
                       for k in range(n)], np.float32)
    got = np.asarray(jax.jit(lambda w, gamma: nstep.oldest_rows(w, LAY, gamma))(jnp.asarray(window), jnp.float32(g)),
                     np.float64)
    r = rew.astype(np.float32).astype(np.float64)
    expected_return = [r[0, 0] + g * r[1, 0] + g ** 2 * r[2, 0], r[0, 1], r[0, 2] + g * r[1, 2],
                       r[0, 3] + g * r[1, 3]]
    last_k = [2, 0, 1, 1]
    expected_discount = [g ** 3, g, 0.0, g ** 2]  # γ^m (1 - terminated); env 2 terminated: no bootstrap
    for e in range(4):
        np.testing.assert_allclose(got[e, LAY.obs], window[0, e, LAY.obs])
        np.testing.assert_allclose(got[e, LAY.action], window[0, e, LAY.action])
        np.testing.assert_allclose(got[e, LAY.reward], expected_return[e], rtol=1e-6)
        np.testing.assert_array_equal(got[e, LAY.next_obs], window[last_k[e], e, LAY.next_obs])
        assert got[e, LAY.terminated] == (1.0 if e == 2 else 0.0)
        np.testing.assert_allclose(got[e, nstep.discount_column(LAY)], expected_discount[e], rtol=1e-6)


def test_n_step_target_is_the_return_plus_the_stored_discount_times_the_min():
    rng = np.random.default_rng(1)
    batch = rng.normal(size=(5, LAY.width + 1)).astype(np.float32)
    batch[:, LAY.terminated] = [0, 1, 0, 0, 1]
    batch[:, nstep.discount_column(LAY)] = 0.97 * (1 - batch[:, LAY.terminated])
    q = rng.normal(size=(2, 5)).astype(np.float32)
    y = np.asarray(nstep.n_step_target(jnp.asarray(batch), LAY, jnp.asarray(q)))
    # one step with the discount γ (1 - terminated) is the 1-step target
    y1 = np.asarray(nstep.td_target(batch[:, LAY.reward], batch[:, LAY.terminated], 0.97, jnp.asarray(q)))
    np.testing.assert_allclose(y, y1, rtol=1e-6)
    np.testing.assert_allclose(y[[1, 4]], batch[[1, 4], LAY.reward])  # terminated: the return alone


# Warm-up only (learning_starts beyond the run): uniform actions from the same random numbers, so the 1-step and
# the n-step runs of one seed step the same envs; 2 envs, 2 episodes of 8 steps (the time limit truncates).
CFG_W = td3.TD3Config(hidden=(8,), buffer_size=64, batch_size=4, n_envs=2, n_episodes=2, steps_per_episode=8,
                      learning_starts=64, eval_every=2)


@pytest.mark.slow
def test_training_writes_the_n_step_rows_of_its_one_step_twin():
    g, n, steps = 0.9, 3, 8
    runs = {}
    for k in (1, n):
        cfg = dataclasses.replace(CFG_W, n_step=k)
        runs[k] = jax.device_get(jax.jit(td3.make_train(cfg)[0])(jax.random.PRNGKey(3), td3.make_hparams(cfg,
                                                                                                          gamma=g))[0])
    one, multi = np.asarray(runs[1].buffer, np.float64), np.asarray(runs[n].buffer, np.float64)
    assert runs[1].window is None and one.shape[1] == LAY.width and multi.shape[1] == LAY.width + 1
    total = CFG_W.n_episodes * steps
    for t in range(total - n + 1):
        end = (t // steps + 1) * steps - 1  # the episode's last step: the time limit
        m = min(n, end - t + 1)
        for e in range(2):
            row, first, last = multi[t * 2 + e], one[t * 2 + e], one[(t + m - 1) * 2 + e]
            np.testing.assert_array_equal(row[:LAY.reward], first[:LAY.reward])  # obs, action
            expected = sum(g ** k * one[(t + k) * 2 + e, LAY.reward] for k in range(m))
            np.testing.assert_allclose(row[LAY.reward], expected, rtol=1e-5)
            np.testing.assert_array_equal(row[LAY.next_obs], last[LAY.next_obs])  # the final observation at the end
            assert row[LAY.terminated] == 0.0
            np.testing.assert_allclose(row[nstep.discount_column(LAY)], g ** m, rtol=1e-6)
    assert not np.any(multi[(total - n + 1) * 2:])  # the last n - 1 steps' rows are never written
    assert np.any(one[(steps - 1) * 2, LAY.next_obs] != one[steps * 2, LAY.obs])  # a truncation did happen at 8


def _moves(cfg, hp):
    """Per global step (one step per episode): did the critics, the actor move."""
    _, init, run = td3.make_train(cfg)
    run1 = jax.jit(lambda s, k: run(s, hp, k, 1))
    state = jax.device_get(jax.jit(init)(jax.random.PRNGKey(2), hp))
    out = []
    for k in range(cfg.n_episodes):
        after = jax.device_get(run1(state, k)[0])
        out.append((not np.array_equal(after.critics, state.critics), not np.array_equal(after.actor, state.actor)))
        state = after
    return out


@pytest.mark.slow
def test_learning_starts_when_learning_starts_n_step_rows_are_written_and_the_delay_counts_from_there():
    cfg = td3.TD3Config(hidden=(8,), buffer_size=32, batch_size=4, n_episodes=10, steps_per_episode=1,
                        learning_starts=4, policy_delay=3, n_step=3)
    moves = _moves(cfg, td3.make_hparams(cfg))
    # step k writes the row of step k - 2; the 4th row (step 3's) at step 5: gradient step c = k - 4
    assert [c for c, _ in moves] == [False] * 5 + [True] * 5
    assert [a for _, a in moves] == [False] * 7 + [True, False, False]  # c = 3: the first actor step


def test_n_step_one_is_the_one_step_program():
    cfg = dataclasses.replace(CFG_W, n_step=1)
    nets = actor_critic.make_nets(cfg, td3.make_actor)
    hp = td3.make_hparams(cfg)
    state = jax.eval_shape(td3.make_train(cfg)[1], jax.random.PRNGKey(0), hp)  # traced, not compiled
    assert state.window is None and state.buffer.shape == (cfg.buffer_size, nets.lay.width)
    noise = jax.tree.map(lambda x: x[0], actor_critic.episode_noise(jax.random.PRNGKey(1), cfg, 1, (4, 1)))
    args = (state.obs, state.env_state, state.buffer)
    rest = (jnp.zeros((2, 1)), noise, jnp.int32(70), hp.env)
    via_nstep = jax.make_jaxpr(lambda *a: nstep.make_store(cfg, nets)(*a[:3], None, *a[3:], hp.gamma)[0])(*args, *rest)
    direct = jax.make_jaxpr(actor_critic.make_store(cfg, nets))(*args, *rest)
    assert str(via_nstep) == str(direct)


@pytest.mark.parametrize("bad", [0, -2, 1.5, True, "3"])
def test_bad_n_step_is_rejected(bad):
    with pytest.raises(ValueError, match="n_step"):
        td3.TD3Config(n_step=bad).validate()
    with pytest.raises(ValueError, match="n_step"):
        get("ddpg").config(n_step=bad)


@pytest.mark.slow
def test_tune_rejects_a_bad_n_step_in_one_line():
    p = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "tune.py"), "--agent", "td3", "--n-step", "0"],
                       capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "--n-step" in p.stderr, p.stderr
