"""The human-exoskeleton env (issue 21, item 4) and its baselines (item 5): coupling, the cuff's torque, the
spastic patient's resistance, reward options, the registry hook, bad flags, a tiny APG run."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax import agents
from elbow_jax.controllers import assist
from elbow_jax.env import human_exo as hx


def _fixed(mas, strength=1.0, intent=0.0, offset=0.0, **fields):
    dist = hx.PatientDistribution(mas_low=mas, mas_high=mas, strength_low=strength, strength_high=strength,
                                  intent_low=intent, intent_high=intent, intent_offset_low_rad=offset,
                                  intent_offset_high_rad=offset)
    return hx.HumanExoParams(population=dist, **fields).validate()


def test_reset_and_step_shapes():
    env = hx.HumanExoEnv(7, continuous=False, coupling="cuff")
    params = env.default_params.validate()
    obs, state = jax.jit(env.reset)(jax.random.PRNGKey(0), params)
    assert obs.shape == env.obs_shape and state.limb.shape == (8,)
    obs, state, reward, term, trunc, info = jax.jit(env.step)(jax.random.PRNGKey(1), state, 3, params)
    assert obs.shape == (6,) and np.isfinite(float(reward)) and not bool(term)
    assert int(state.time) == 1 and np.isfinite(float(info["interaction_nm"]))


def test_the_cuff_torque_is_the_spring_damper_and_the_rigid_device_moves_with_the_arm():
    params = _fixed(0.0)
    limb, device = jnp.asarray([1.0, 0.5] + [0.0] * 6), jnp.asarray([1.1, 0.3])
    np.testing.assert_allclose(hx.interaction_torque(limb, device, params), 150.0 * 0.1 + 1.5 * (-0.2), rtol=1e-6)
    env = hx.HumanExoEnv(continuous=True, coupling="rigid")
    obs, state = jax.jit(env.reset)(jax.random.PRNGKey(0), params)
    _, state, *_ = jax.jit(lambda s: env.step_env(None, s, 3.0, params))(state)
    np.testing.assert_array_equal(state.device, state.limb[:2])


@pytest.mark.slow
def test_holding_still_the_cuff_carries_the_gravity_load():
    env = hx.HumanExoEnv(continuous=True)
    params = _fixed(0.0, max_steps_in_episode=100)
    hold = params.replace(task=params.task.replace(weights=jnp.asarray([1.0, 0, 0, 0, 0, 0]), paper_target_rad=1.0))
    pid = assist.pid(assist.PIDGains(60.0, 100.0, 3.0))
    # jitted (the params closed over: the horizon is static): eagerly its reset's ops compile one by one
    _, infos = jax.jit(lambda k: assist.episode(env, pid, hold, k))(jax.random.PRNGKey(3))
    _, state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(3))[0], params)  # the episode's own reset key
    body = state.body.body
    gravity_nm = body.mass * body.gravity * body.length * np.sin(1.0)
    passive_nm = float(hx.me.muscle_torque(1.0, 0.0, jnp.zeros(6), state.body))
    np.testing.assert_allclose(float(infos["interaction_nm"][-1]), gravity_nm - passive_nm, rtol=0.05, atol=0.02)


def test_a_spastic_patient_pushes_back_harder_on_a_fast_reach():
    env = hx.HumanExoEnv(continuous=True)
    task = hx.tasks.family("reaches", range_low_rad=0.3, range_high_rad=1.8, accel_max_rad_s2=40.0,
                           reach_duration_low_s=0.4, reach_duration_high_s=0.4, max_segments=2)
    run = jax.jit(lambda p: jnp.max(jnp.abs(assist.episode(env, assist.impedance(), p, jax.random.PRNGKey(5), 80)[1][
        "interaction_nm"])))
    peaks = [float(run(_fixed(mas, task=task, max_steps_in_episode=80))) for mas in (0.0, 3.0)]
    assert peaks[1] > 1.2 * peaks[0]


def test_reward_presets_by_hand():
    w = hx.reward_weights("assist", band_rad=0.05)
    params = hx.HumanExoParams(**w)
    inside = hx.step_reward(0.04, 1.0, 0.5, -2.0, params)   # inside the band, negative power: torque only
    np.testing.assert_allclose(inside, -1e-3, rtol=1e-6)
    outside = hx.step_reward(0.15, 0.0, 0.0, 3.0, params)
    np.testing.assert_allclose(outside, -(100.0 * 0.1 ** 2 + 0.01 * 3.0), rtol=1e-5)
    inter = hx.step_reward(0.1, 0.0, 2.0, 0.0, hx.HumanExoParams(**hx.reward_weights("interaction")))
    np.testing.assert_allclose(inter, -(0.01 + 0.05 * 4.0), rtol=1e-5)


def test_bad_flags_raise_one_clear_error():
    with pytest.raises(ValueError, match="coupling"):
        hx.HumanExoEnv(coupling="glue")
    with pytest.raises(ValueError, match="reward"):
        hx.reward_weights("fun")
    with pytest.raises(ValueError, match="mas"):
        hx.PatientDistribution(mas_high=4.0).validate()
    with pytest.raises(ValueError, match="strength"):
        hx.PatientDistribution(strength_low=0.8, strength_high=0.5).validate()
    with pytest.raises(ValueError, match="cuff_stiffness"):
        hx.HumanExoParams(cuff_stiffness_nm_rad=-1.0).validate()
    with pytest.raises(ValueError, match="law"):
        assist.make("magic")


def test_every_learner_builds_on_the_patient_env_through_the_registry():
    elbow_only = []
    for name in agents.names():
        learner = agents.get(name)
        try:
            config = learner.config(env="patient", **({"env_options": ()} if hasattr(learner.Config, "env_options")
                                                     else {}))
        except ValueError as err:  # laws that read the rigid elbow's observation say so
            assert "'elbow'" in str(err), err
            elbow_only.append(name)
            continue
        hp = learner.make_hparams(config)
        assert isinstance(learner.module.make_env(config), hx.HumanExoEnv)
        assert isinstance(hp.env, hx.HumanExoParams)
    assert not {"dqn", "td3", "ddpg", "sac", "ppo", "pqn", "apg"} & set(elbow_only)


def test_aan_feedforward_forgets_when_the_error_vanishes():
    policy = assist.assist_as_needed(assist.AANGains(forgetting=0.5, gain_nm_rad=4.0, stiffness_nm_rad=0.0,
                                                     damping_nms_rad=0.0))
    params = hx.HumanExoParams()
    obs_err = jnp.asarray([0.0, 0.0, -0.1, 0.0, 0.0, 0.0])
    tau, f = policy.act(policy.init(params), obs_err, None, params)
    np.testing.assert_allclose([tau, f], [0.4, 0.4], rtol=1e-6)
    tau, f = policy.act(f, jnp.zeros(6), None, params)
    np.testing.assert_allclose(f, 0.2, rtol=1e-6)


@pytest.mark.slow
def test_apg_trains_through_the_muscles_on_the_patient_env():
    learner = agents.get("apg")
    config = learner.config(env="patient", hidden=(16, 16), n_envs=4, unroll_steps=20, n_episodes=20,
                            steps_per_episode=60, eval_every=10, eval_episodes=4)
    hp = learner.make_hparams(config, lr=3e-3)
    _, hist = jax.jit(learner.make_train(config)[0])(jax.random.PRNGKey(0), hp)
    mste = np.asarray(hist["mste"])
    assert np.all(np.isfinite(mste)) and mste[-3:].mean() < 0.5 * mste[:3].mean()


@pytest.mark.slow
def test_tuning_a_baseline_through_the_patient_lowers_its_cost():
    params = hx.HumanExoParams(max_steps_in_episode=40)
    gains, costs = jax.jit(lambda k: assist.tune("impedance", params, k, iterations=8, n_episodes=4, lr=0.1))(
        jax.random.PRNGKey(0))
    keys = jax.random.split(jax.random.PRNGKey(9), 8)
    env = hx.HumanExoEnv(continuous=True)
    cost = jax.jit(lambda g: assist.mean_cost(env, assist.impedance, g, params, keys, 40))  # one compile for both
    before, after = float(cost(assist.ImpedanceGains())), float(cost(gains))
    assert np.all(np.isfinite(np.asarray(costs))) and after < before
