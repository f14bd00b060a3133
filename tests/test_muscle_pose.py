"""MyoSuite's elbow pose task on the JAX muscle elbow (elbow_jax.env.muscle_pose): shapes, reward and success
semantics on hand-made states, the action order, the joint limit, vmap against a loop, the registry."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import elbow_jax.agents.common as common
import elbow_jax.env.muscle_pose as mp
import elbow_jax.muscles.elbow as me


@pytest.fixture(scope="module")
def setup():
    env = mp.MusclePoseEnv()
    params = env.default_params.validate()
    reset = jax.jit(env.reset_env)
    step = jax.jit(env.step_env)
    return env, params, reset, step


def _state(theta, target, activation=0.0, theta_dot=0.0):
    x = jnp.concatenate([jnp.array([theta, theta_dot]), jnp.full((mp.N_MUSCLES,), activation)])
    return mp.MusclePoseState(x=x, target_rad=jnp.asarray(target), time=jnp.int32(0))


def test_reset_and_step_shapes(setup):
    env, params, reset, step = setup
    obs, state = reset(jax.random.PRNGKey(0), params)
    assert obs.shape == (mp.OBS_DIM,) and state.x.shape == (2 + mp.N_MUSCLES,)
    assert 0.0 <= float(state.target_rad) <= 2.27 and 0.0 <= float(state.x[0]) <= 2.26893
    np.testing.assert_allclose(obs[2], state.target_rad - state.x[0], rtol=1e-6)
    obs2, state2, reward, terminated, info = step(None, state, jnp.zeros(mp.N_MUSCLES), params)
    assert obs2.shape == (mp.OBS_DIM,) and reward.shape == () and not bool(terminated)
    assert int(state2.time) == 1 and info["excitation"].shape == (mp.N_MUSCLES,)
    assert np.all(np.asarray(state2.x[2:]) > 0)  # excited muscles activate


@pytest.mark.slow
def test_vmap_equals_loop(setup):
    env, params, reset, step = setup
    keys = jax.random.split(jax.random.PRNGKey(1), 3)
    actions = jax.random.uniform(jax.random.PRNGKey(2), (3, mp.N_MUSCLES), minval=-1.0, maxval=1.0)
    obs_v, state_v = jax.vmap(reset, in_axes=(0, None))(keys, params)
    out_v = jax.vmap(step, in_axes=(None, 0, 0, None))(None, state_v, actions, params)
    for i in range(3):
        obs, state = reset(keys[i], params)
        out = step(None, state, actions[i], params)
        np.testing.assert_allclose(obs_v[i], obs, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(out_v[0][i], out[0], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(out_v[2][i], out[2], rtol=1e-5, atol=1e-6)


def test_reward_and_success_semantics(setup):
    _, params, _, _ = setup
    thd = params.pose_threshold_rad
    near = mp.reward_terms(_state(1.0, 1.0 + 0.5 * thd, 0.1).x, 1.0 + 0.5 * thd, params)
    assert bool(near["solved"]) and float(near["bonus"]) == 2.0
    np.testing.assert_allclose(near["act_reg"], -np.sqrt(6 * 0.01) / 6, rtol=1e-6)
    np.testing.assert_allclose(near["dense"], -0.5 * thd + 8.0 + near["act_reg"], rtol=1e-6)
    middle = mp.reward_terms(_state(1.0, 1.0).x, 1.0 + 1.2 * thd, params)
    assert not bool(middle["solved"]) and float(middle["bonus"]) == 1.0
    far = mp.reward_terms(_state(1.0, 1.0).x, 1.0 + 7.0, params)
    assert bool(far["done"]) and float(far["penalty"]) == -1.0 and float(far["bonus"]) == 0.0
    solved = np.zeros((2, 100), bool)
    solved[0, :6], solved[1, :5] = True, True  # MyoSuite: more than 5 solved steps
    np.testing.assert_array_equal(mp.episode_success(solved), [True, False])


def test_ctrl_range_is_the_models():
    mm = pytest.importorskip("elbow_jax.muscles.mujoco_model")
    pytest.importorskip("mujoco")
    model = mm.load()
    np.testing.assert_array_equal(model.actuator_ctrllimited, 1)
    np.testing.assert_allclose(model.actuator_ctrlrange, np.tile(mp.CTRL_RANGE, (mp.N_MUSCLES, 1)))


def test_action_order_and_excitation():
    np.testing.assert_allclose(mp.excitation(jnp.array([0.5, -1.0, 1.0, jnp.nan])),
                               [0.5, 0.001, 1 / (1 + np.exp(-2.5)), 1 / (1 + np.exp(2.5))], rtol=1e-6)
    # the sigmoid's 1 / (1 + e^7.5) = 5.5e-4 at a = -1 is clamped to the actuators' ctrlrange, as MuJoCo clamps ctrl
    assert float(mp.excitation(jnp.array(-0.4))) == pytest.approx(1 / (1 + np.exp(4.5)), rel=1e-6)
    env = mp.MusclePoseEnv(muscles="degroote")
    params = env.default_params
    action = jnp.full((mp.N_MUSCLES,), -1.0).at[mp.ACTION_ORDER.index("BRA")].set(1.0)
    _, state, _, _, _ = jax.jit(env.step_env)(None, _state(1.0, 1.0), action, params)
    assert int(np.argmax(state.x[2:])) == me.MUSCLE_NAMES.index("BRA")
    assert int(np.argmax(env.observe(state, params)[3:])) == mp.ACTION_ORDER.index("BRA")


def test_action_order_is_mujocos():
    pytest.importorskip("mujoco")
    pytest.importorskip("myo_sim")
    import elbow_jax.muscles.mujoco_model as mm

    model = mm.load()
    assert tuple(model.actuator(i).name for i in range(model.nu)) == mp.ACTION_ORDER


def test_joint_limit_pushes_back_only(setup):
    _, params, _, _ = setup
    below = mp.limited_acceleration(jnp.float32(-0.01), jnp.float32(-1.0), jnp.float32(-50.0), params)
    assert float(below) > 0  # past the lower limit moving down: pushed up
    inside = mp.limited_acceleration(jnp.float32(1.0), jnp.float32(-1.0), jnp.float32(-50.0), params)
    assert float(inside) == -50.0
    leaving = mp.limited_acceleration(jnp.float32(2.3), jnp.float32(-5.0), jnp.float32(-50.0), params)
    assert float(leaving) == -50.0  # past the upper limit already moving back fast: no pull


def test_registry_and_bad_input():
    assert isinstance(common.make_env("muscle_pose", True, 11), mp.MusclePoseEnv)
    with pytest.raises(ValueError, match="continuous"):
        common.make_env("muscle_pose", False, 11)
    with pytest.raises(ValueError, match="muscles"):
        mp.MusclePoseEnv(muscles="hill")
    env = mp.MusclePoseEnv(muscles="degroote")
    with pytest.raises(ValueError, match="pose_threshold_rad"):
        env.default_params.replace(pose_threshold_rad=0.0).validate()
