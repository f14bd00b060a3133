"""Every registered learner on the two-joint arm (``env="arm"``), unchanged, with its sizes from the env.

For each learner a tiny jitted run (2 episodes x 30 steps, small nets; for PPO the reach training below, one
program for both tests) must give a finite history, and its
``policy(state, config)`` must act with (2,) torques inside the arm's bounds through
``arm.baselines.arm_rollout``, and replay, step for step, the greedy evaluation episode the learner scored
inside its own scan (``best.eval_return``). One learner must also learn a short joint-space reach: its greedy
policy's discounted cost on held-out episodes must be below half the zero-torque policy's.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax import agents
from elbow_jax.agents import evaluation
from elbow_jax.arm.env import ArmEnv
from elbow_jax.arm import baselines as arm_ctl

N_EPISODES, STEPS = 2, 30
N_PRODUCT = ArmEnv().num_actions  # the discrete learners' outputs: the env's product action set (5 x 5)

REPLAY = dict(hidden=(16,), n_envs=2, buffer_size=128, batch_size=16, learning_starts=32)
ON_POLICY = dict(hidden=(16,), n_envs=4, rollout_steps=10, n_epochs=1, n_minibatches=2)
TINY = {
    "dqn": dict(REPLAY, max_actions=N_PRODUCT),
    "td3": REPLAY, "ddpg": REPLAY, "sac": REPLAY,
    "ppo": dict(ON_POLICY, discrete=False),
    "ppo-discrete": dict(ON_POLICY, discrete=True, max_actions=N_PRODUCT),
    "pqn": dict(ON_POLICY, max_actions=N_PRODUCT),
    "apg": dict(hidden=(16,), n_envs=4, unroll_steps=10),
}
# Learners that would need ``env.valid_action_mask(params)`` instead of ``EnvParams.n_actions`` (a prefix
# count) to run on the arm's product mask: none since pqn and ppo's discrete head take the mask.
NEEDS_MASK: dict = {}


def _cases():
    out = []
    for name in agents.names():
        for case in (name, f"{name}-discrete"):
            if case not in TINY:
                continue
            marks = [pytest.mark.xfail(raises=AttributeError, strict=True, reason=NEEDS_MASK[case])] \
                if case in NEEDS_MASK else []
            out.append(pytest.param(case, marks=marks, id=case))
    return out


# The tuned classical laws (agents/tuned.py) and the law + MLP hybrid (agents/hybrid.py) are 1-DOF elbow laws
# (gravity sin θ, one gain set): the arm has its own baselines (elbow_jax.arm.baselines), and their Config refuses
# env="arm" (checked below).
ELBOW_ONLY = {"pid", "ct_integral", "impedance", "pid_mlp"}


def test_every_registered_learner_has_an_arm_case():
    assert set(agents.names()) - ELBOW_ONLY <= set(TINY), sorted(set(agents.names()) - ELBOW_ONLY - set(TINY))


@pytest.mark.parametrize("name", sorted(ELBOW_ONLY))
def test_the_elbow_only_learners_refuse_the_arm(name):
    with pytest.raises(ValueError, match="elbow only"):
        agents.get(name).config(env="arm")


# --------------------------------------------------------------------------- it learns a reach

LEARN_NAME = "ppo"
LEARN_STEPS = 50  # a 0.5 s joint-space reach (dt 0.01 s), default subject
# eval_every=1: this training is also the "ppo" case of the per-learner test below (one program for both), whose
# plumbing checks want every episode evaluated; 40 greedy evaluations of 16 episodes cost nothing beside training.
LEARN_CONFIG = dict(hidden=(32, 32), n_envs=64, rollout_steps=25, n_epochs=4, n_minibatches=4, n_episodes=40,
                    steps_per_episode=LEARN_STEPS, discrete=False, eval_every=1)
LEARN_HP = dict(lr=3e-3, gamma=0.95, ent_coef=0.0, init_log_std=1.0)
HELD_OUT = 16


@pytest.fixture(scope="module")
def learned_reach():
    learner = agents.get(LEARN_NAME)
    config = learner.config(env="arm", **LEARN_CONFIG)
    hp = learner.make_hparams(config, task=0, **LEARN_HP)
    ts, hist = jax.jit(learner.make_train(config)[0])(jax.random.PRNGKey(0), hp)
    return learner, config, hp, ts, hist


def _tiny(case):
    learner = agents.get(case.removesuffix("-discrete"))
    config = learner.config(env="arm", n_episodes=N_EPISODES, steps_per_episode=STEPS, eval_every=1, **TINY[case])
    return learner, config, learner.make_hparams(config)


def _trained(case, request):
    """(learner, config, hparams, train state, history): the tiny run, or for ``LEARN_NAME`` the reach training."""
    if case == LEARN_NAME:
        return request.getfixturevalue("learned_reach")
    learner, config, hp = _tiny(case)
    return (learner, config, hp, *jax.jit(learner.make_train(config)[0])(jax.random.PRNGKey(0), hp))


@pytest.mark.slow
@pytest.mark.parametrize("case", _cases())
def test_learner_runs_on_the_arm_with_sizes_from_the_env(case, request):
    learner, config, hp, ts, hist = _trained(case, request)
    n_episodes, steps = config.n_episodes, config.steps_per_episode
    env = ArmEnv()  # reset and torque bounds do not depend on the action mode
    assert env.obs_shape == (8,) and env.action_dim == 2
    assert type(hp.env).__name__ == "ArmEnvParams" and int(hp.env.max_steps_in_episode) == steps

    hist = jax.device_get(hist)
    for k in ("episode_return", "mste", "eval_return", "eval_mste"):
        v = np.asarray(hist[k])
        assert v.shape == (n_episodes,), (k, v.shape)
        assert np.all(np.isfinite(v)), (k, v)  # eval_every=1: every episode is evaluated
    assert np.all(np.asarray(hist["episode_return"]) < 0) and np.all(np.asarray(hist["mste"]) > 0)
    for k, v in hist.items():  # the learner's own entries: finite or NaN (NaN before learning starts)
        assert not np.any(np.isinf(np.asarray(v, np.float64))), k

    low, high = (np.asarray(b) for b in env.torque_bounds(hp.env))
    np.testing.assert_allclose(high, [30.0, 15.0])
    policy = learner.policy(ts, config)
    eval_keys = evaluation.eval_keys(evaluation.n_eval_episodes(config.eval_episodes, hp.env))  # 16: drawn targets

    @jax.jit
    def replay_eval(eval_keys):
        k_resets = jax.vmap(lambda k: jax.random.split(k)[0])(eval_keys)
        trajs = jax.vmap(lambda k: arm_ctl.arm_rollout(policy, hp.env, k, steps))(k_resets)  # one rollout program
        obs0, state0 = env.reset(k_resets[0], hp.env)
        raw, _ = policy.act(policy.init(hp.env), obs0, state0, hp.env)  # before arm_rollout's clip
        return jax.tree.map(lambda x: x[0], trajs), raw, trajs["reward"].sum(-1)

    traj, raw, returns = jax.device_get(replay_eval(eval_keys))
    assert raw.shape == (2,) and np.all(raw >= low - 1e-4) and np.all(raw <= high + 1e-4), raw
    assert traj["torque"].shape == (steps, 2) and np.all(np.isfinite(traj["torque"]))
    np.testing.assert_allclose(traj["torque"][0], raw, rtol=1e-6, atol=1e-6)
    # The policy is the learner's greedy one: it replays the evaluation batch whose mean scored best.eval_return.
    best = jax.device_get(ts.best)
    assert int(best.episode) in range(n_episodes) and len(returns) == 16
    np.testing.assert_allclose(np.mean(returns), float(best.eval_return), rtol=2e-4)
    np.testing.assert_allclose(float(best.eval_return), np.nanmax(hist["eval_return"]), rtol=1e-6)


@pytest.mark.slow
def test_a_learner_beats_zero_torque_on_a_short_joint_reach(learned_reach):
    learner, config, hp, ts, _ = learned_reach
    policy = learner.policy(ts, config)
    zero = arm_ctl.open_loop(jnp.zeros((LEARN_STEPS, 2)))
    keys = jax.random.split(jax.random.PRNGKey(2024), HELD_OUT)  # episodes the learner never trained on

    @jax.jit
    def cost(keys):
        run = lambda pol, k: arm_ctl.arm_metrics(arm_ctl.arm_rollout(pol, hp.env, k), float(hp.gamma))
        return (jax.vmap(lambda k: run(policy, k)["discounted_cost"])(keys),
                jax.vmap(lambda k: run(zero, k)["discounted_cost"])(keys))

    learned, hold = (np.asarray(c) for c in cost(keys))
    assert np.all(hold > 0)
    assert np.median(learned / hold) < 0.5, (np.median(learned / hold), learned, hold)
    assert np.mean(learned) < 0.5 * np.mean(hold), (learned.mean(), hold.mean())
