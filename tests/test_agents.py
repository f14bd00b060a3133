"""The learner registry and the pieces every learner shares: replay layout, schedules, in-scan evaluation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax import agents
from elbow_jax.env import evaluate
from elbow_jax.agents import evaluation, replay, schedules
from elbow_jax.env import ElbowEnv, EnvParams


def test_registry_gives_every_present_learner_and_refuses_others():
    assert "dqn" in agents.names()
    assert agents.get("dqn").Config is agents.get("dqn").module.DQNConfig
    with pytest.raises(ValueError, match="unknown learner 'a2c'"):
        agents.get("a2c")
    if "ddpg" in agents.names():
        ddpg = agents.get("ddpg").config()
        assert ddpg.n_critics == 1 and ddpg.policy_delay == 1
        assert float(agents.get("ddpg").make_hparams(ddpg).policy_noise) == 0.0


def test_replay_layout_packs_and_unpacks_any_width():
    lay = replay.layout(5, 2)
    assert lay.width == 5 + 2 + 1 + 5 + 1
    obs, nxt = jnp.arange(10.0).reshape(2, 5), 100 + jnp.arange(10.0).reshape(2, 5)
    act, rew, term = jnp.array([[1.0, -1.0], [2.0, -2.0]]), jnp.array([0.5, -0.5]), jnp.array([False, True])
    rows = replay.rows(lay, obs, act, rew, nxt, term)
    back = replay.unpack(lay, rows)
    for got, want in zip(back, (obs, act, rew, nxt, term.astype(jnp.float32))):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def test_schedules():
    assert float(schedules.exponential(1.0, 0.5, 0.2, 1)) == 0.5
    assert float(schedules.exponential(1.0, 0.5, 0.2, 5)) == pytest.approx(0.2)
    assert float(schedules.linear(1.0, 0.0, 10, 5)) == pytest.approx(0.5)
    assert float(schedules.linear(1.0, 0.0, 10, 50)) == 0.0


@pytest.mark.slow
def test_greedy_episode_matches_evaluate_rollout():
    env, params = ElbowEnv(11), EnvParams(max_steps_in_episode=50)
    act = lambda obs: jnp.int32(7)  # 2 N·m
    mste, ret = jax.jit(lambda: evaluation.greedy_episode(env, act, params, 50))()
    traj, m = evaluate.evaluate(evaluate.stateless(lambda o, s, p: 2.0), params)
    np.testing.assert_allclose(float(mste), float(m["mste"]), rtol=1e-6)
    np.testing.assert_allclose(float(ret), float(m["episode_return"]), rtol=1e-6)


def test_best_tracking_keeps_the_best_evaluated_parameters():
    returns = {1: -5.0, 3: -2.0, 5: -4.0, 6: -1.0}  # evaluated episodes (eval_every 2, last = 6) and their returns

    def step(best, ep):
        params = jnp.float32(ep)  # the "parameters" after episode ep
        fake = lambda p: (-p, jnp.asarray(returns.get(int(ep), np.nan), jnp.float32))
        return evaluation.maybe_evaluate(best, params, ep, 2, 7, fake)

    best = evaluation.init_best(jnp.float32(-1))
    seen = []
    for ep in range(7):
        best, mste, ret = step(best, ep)
        seen.append(float(ret))
    assert np.isnan(seen[0]) and np.isnan(seen[2]) and np.isnan(seen[4])
    assert seen[1] == -5.0 and seen[3] == -2.0 and seen[5] == -4.0 and seen[6] == -1.0
    assert int(best.episode) == 6 and float(best.params) == 6.0 and float(best.eval_return) == -1.0
    best = evaluation.init_best(jnp.float32(-1))
    for ep in range(6):
        best, _, _ = step(best, ep)
    assert int(best.episode) == 3 and float(best.params) == 3.0  # episode 5's -4 did not replace episode 3's -2
