"""ArmEnv: reward, auto-reset, truncation, action maps, tasks, subjects, batching, validation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax import arm
from elbow_jax.arm import env as arm_env
from elbow_jax.arm.env import ArmEnv, ArmEnvParams

ENV = ArmEnv()
P = ENV.default_params


def test_interface_sizes():
    assert (ENV.continuous, ENV.action_dim, ENV.obs_shape, ENV.num_actions) == (False, 2, (8,), 25)
    assert ArmEnv(levels_per_joint=3).num_actions == 9
    assert ENV.action_space(P).n == 25
    box = ArmEnv(continuous=True).action_space(P)
    np.testing.assert_allclose(box.high, [30.0, 15.0])
    assert box.shape == (2,) and ENV.observation_space(P).shape == (8,)
    low, high = ENV.torque_bounds(P)
    np.testing.assert_allclose(high, [30.0, 15.0]) and np.testing.assert_allclose(low, -high)


def test_reward_is_minus_alpha_error_sq_minus_beta_torque_sq():
    p = P.replace(alpha=2.0, beta=0.01)
    obs, state = ENV.reset(jax.random.PRNGKey(0), p)
    tau = jnp.array([5.0, -3.0])
    obs2, state2, reward, terminated, info = ENV.step_torque(None, state, tau, p)
    x = arm.step(state.x, tau, p.physics, p.dt)
    e = x[:2] - jnp.stack(state.target)
    np.testing.assert_allclose(state2.x, x, rtol=1e-6)
    np.testing.assert_allclose(info["error"], e, rtol=1e-5)
    np.testing.assert_allclose(reward, -2.0 * jnp.sum(e**2) - 0.01 * 34.0, rtol=1e-5)
    np.testing.assert_allclose(obs2, jnp.concatenate([x, e, jnp.stack(state.target)]), rtol=1e-5)
    assert not terminated and int(state2.time) == 1
    # torques beyond the bounds are clipped before they act and before they are charged
    _, _, reward_big, _, info = ENV.step_torque(None, state, jnp.array([100.0, -100.0]), p)
    np.testing.assert_allclose(info["torque"], [30.0, -15.0])


def test_truncation_and_auto_reset():
    p = P.replace(max_steps_in_episode=3)
    key = jax.random.PRNGKey(1)
    obs, state = ENV.reset(key, p)
    step = jax.jit(ENV.step)
    for t in range(3):
        k = jax.random.fold_in(key, t)
        obs_env, state_env, *_ = ENV.step_env(k, state, 24, p)
        obs, state, reward, terminated, truncated, info = step(k, state, 24, p)
        assert not bool(terminated) and bool(truncated) == (t == 2)
    np.testing.assert_allclose(info["final_observation"], obs_env, rtol=1e-6)
    obs_re, state_re = ENV.reset(k, p)
    np.testing.assert_allclose(obs, obs_re) and np.testing.assert_allclose(state.x, state_re.x)
    assert int(state.time) == 0 and np.abs(obs_env[:4] - obs_re[:4]).max() > 1e-3


def test_discrete_action_map_and_mask():
    np.testing.assert_allclose(ENV.action_to_torque(0, P), [-30.0, -15.0])
    np.testing.assert_allclose(ENV.action_to_torque(24, P), [30.0, 15.0])
    np.testing.assert_allclose(ENV.action_to_torque(12, P), [0.0, 0.0])
    np.testing.assert_allclose(ENV.action_to_torque(7, P), [-15.0, 0.0])  # i = 1, j = 2
    p = P.replace(n_levels=(3, 5))
    mask = np.asarray(ENV.valid_action_mask(p))
    assert mask.shape == (25,) and mask.sum() == 15 and mask[14] and not mask[15]
    np.testing.assert_allclose(ENV.action_to_torque(5, p), [0.0, -15.0])  # shoulder level 1 of 3
    np.testing.assert_allclose(ENV.action_to_torque(20, p), [30.0, -15.0])  # masked: clipped to level 2
    levels = jax.vmap(ENV.action_to_torque, (0, None))(jnp.arange(25), P)
    assert len(np.unique(np.asarray(levels), axis=0)) == 25


def test_continuous_actions_clip_and_nan_to_zero():
    env = ArmEnv(continuous=True)
    tau = env.action_to_torque(jnp.array([jnp.nan, 40.0]), P)
    np.testing.assert_allclose(tau, [0.0, 15.0])
    np.testing.assert_allclose(env.action_to_torque(jnp.array([-31.0, 2.5]), P), [-30.0, 2.5])
    _, state = env.reset(jax.random.PRNGKey(0), P)
    obs, *_ = env.step(jax.random.PRNGKey(0), state, jnp.array([jnp.nan, jnp.nan]), P)
    assert np.all(np.isfinite(obs))


@pytest.mark.slow
def test_vmapped_envs_match_a_loop():
    p = P.replace(task=-1, random_subject=True)
    keys = jax.random.split(jax.random.PRNGKey(2), 1024)
    obs, states = jax.jit(jax.vmap(ENV.reset, (0, None)))(keys, p)  # jitted: eagerly each op compiles apart
    actions = jnp.arange(1024) % 25
    step = jax.jit(jax.vmap(ENV.step, (0, 0, 0, None)))
    out = step(keys, states, actions, p)
    one, reset = jax.jit(ENV.step), jax.jit(ENV.reset)
    for i in (0, 1, 500, 1023):
        o, s = reset(keys[i], p)
        np.testing.assert_allclose(o, obs[i], rtol=1e-6, atol=1e-7)
        ref = one(keys[i], s, actions[i], p)
        np.testing.assert_allclose(ref[0], out[0][i], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(ref[2], out[2][i], rtol=1e-5)
    assert len(np.unique(np.asarray(states.task))) == 3
    subjects = np.stack(states.subject, -1)
    assert subjects[:, 0].min() >= 50 and subjects[:, 0].max() <= 100 and np.ptp(subjects[:, 0]) > 40
    assert subjects[:, 1].min() >= 1.5 and subjects[:, 1].max() <= 1.95


@pytest.mark.slow
def test_tasks_targets_and_minimum_jerk_path():
    key = jax.random.PRNGKey(3)
    keys = jax.random.split(key, 512)
    for task in (0, 1, 2):
        p = P.replace(task=task, random_subject=True)
        _, states = jax.jit(lambda k: jax.vmap(ENV.reset, (0, None))(k, p))(keys)  # jitted: eager ops compile apart
        target = np.stack(states.target, -1)
        if task == 0:
            assert target.min(0) == pytest.approx([0.0, 0.2], abs=0.03)
            assert target.max(0) == pytest.approx([np.pi / 2, 2.0], abs=0.03) and np.all(target <= [np.pi / 2, 2.0])
            continue
        physics = jax.vmap(arm_env.physics_of, (0, None))(jnp.stack(states.subject, -1), p)
        hand = jax.vmap(lambda q, ph: arm.forward_kinematics(q, ph)[1])(jnp.asarray(target), physics)
        np.testing.assert_allclose(hand, np.stack(states.hand_goal, -1), atol=1e-5)
        reach = np.linalg.norm(hand, axis=-1) / np.asarray(physics.l1 + physics.l2)
        assert reach.min() >= 0.5 - 1e-5 and reach.max() <= 0.95 + 1e-5
    # the min-jerk path: starts at the start, ends (and holds) at the target, half way at mid-time
    p = P.replace(task=2)
    _, state = jax.jit(lambda k: ENV.reset(k, p))(key)
    ref = lambda k: np.asarray(arm_env.reference(state, k, p.physics, p))
    np.testing.assert_allclose(ref(0), state.x[:2], atol=1e-5)
    np.testing.assert_allclose(ref(100), np.stack(state.target), atol=1e-5)
    np.testing.assert_allclose(ref(150), np.stack(state.target), atol=1e-5)
    mid_hand = arm.forward_kinematics(jnp.asarray(ref(50)), p.physics)[1]
    np.testing.assert_allclose(mid_hand, 0.5 * (np.stack(state.hand_start) + np.stack(state.hand_goal)), atol=1e-5)
    assert float(arm_env.min_jerk(0.5)) == 0.5 and float(arm_env.min_jerk(2.0)) == 1.0


def test_traced_task_matches_concrete_task():
    key = jax.random.PRNGKey(4)
    for task in (0, 1, 2):
        p = P.replace(task=task)
        traced = jax.jit(ENV.reset)(key, p)[0]  # params traced: the generic path
        concrete = ENV.reset(key, p)[0]  # concrete task: specialised
        np.testing.assert_allclose(traced, concrete, rtol=1e-5, atol=1e-6)


def test_joint_limits_hold_the_arm_in_range():
    p = P.replace(use_joint_limits=True, q0_low=(0.0, 0.0), q0_high=(0.0, 0.0))
    _, state = ENV.reset(jax.random.PRNGKey(0), p)
    for _ in range(30):
        _, state, *_ = ENV.step_torque(None, state, jnp.array([0.0, -15.0]), p)
    assert float(state.xs[1]) == 0.0 and float(state.xs[3]) == 0.0


@pytest.mark.parametrize("field, value", [
    ("dt", 0.0), ("torque_max", (30.0, -1.0)), ("n_levels", (1, 5)), ("n_levels", (5, 6)),
    ("alpha", -1.0), ("task", 3), ("reach_high", 1.5), ("target_low", (2.0, 0.2)),
    ("max_steps_in_episode", 0),
])
def test_bad_params_raise_naming_the_field(field, value):
    with pytest.raises(ValueError, match=f"ArmEnvParams.{field}"):
        P.replace(**{field: value}).validate()
    with pytest.raises(ValueError, match="ArmParams.m2"):
        P.replace(physics=P.physics.replace(m2=-1.0)).validate()
    assert isinstance(P.validate(), ArmEnvParams)


@pytest.mark.slow
def test_controllers_reach_and_trajopt_is_the_oracle(tmp_path):
    from elbow_jax.arm import baselines as ctrl
    from elbow_jax.evaluation.plots import arm as arm_plots

    p = P.replace(max_steps_in_episode=80)
    key = jax.random.PRNGKey(0)
    policies = {"ct": ctrl.computed_torque(), "pdg": ctrl.pd_gravity(), "lqr": ctrl.lqr(),
                "zero": ctrl.open_loop(jnp.zeros((1, 2)))}

    @jax.jit  # one program for the four rollouts, their metrics and the oracle (XLA shares their LQR rollout)
    def run_all(key):  # p closed over: its horizon is static
        trajs = {name: ctrl.arm_rollout(policy, p, key) for name, policy in policies.items()}
        torque, cost, history = ctrl.arm_trajopt(p, key, n_steps=80, n_iter=15)
        oracle = {"torque": torque, "cost": cost, "recomputed": ctrl.arm_cost(torque, p, key)}
        return trajs, {name: ctrl.arm_metrics(traj) for name, traj in trajs.items()}, oracle

    trajs, metrics, oracle = jax.device_get(run_all(key))
    for name in ("ct", "pdg", "lqr"):
        assert np.abs(trajs[name]["error"][-1]).max() < 0.02  # at the target within 0.8 s
        assert metrics[name]["discounted_cost"] < 0.2 * metrics["zero"]["discounted_cost"]
    tr, m = trajs["lqr"], metrics["lqr"]
    e, tau = np.asarray(tr["error"]), np.asarray(tr["torque"])
    assert float(m["mste"]) == pytest.approx((e[1:] ** 2).mean(0).sum(), rel=1e-5)
    assert float(m["sum_abs_dtau"]) == pytest.approx(np.abs(np.diff(tau, axis=0)).sum(), rel=1e-5)
    r = -p.alpha * (e[1:] ** 2).sum(1) - p.beta * (tau**2).sum(1)
    assert float(m["discounted_return"]) == pytest.approx((0.99 ** np.arange(80) * r).sum(), rel=1e-4)
    cost = oracle["cost"]
    assert float(cost) <= float(metrics["lqr"]["discounted_cost"]) + 1e-4  # warm start: LQR
    assert float(cost) < 0.99 * float(min(metrics[k]["discounted_cost"] for k in ("ct", "pdg")))
    assert float(oracle["recomputed"]) == pytest.approx(float(cost), rel=1e-5)
    png = arm_plots.strobe({"lqr": tr}, tmp_path / "strobe.png")
    assert png.stat().st_size > 10_000
