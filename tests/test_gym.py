"""The gymnasium wrapper: env_checker, and transitions equal to ElbowEnv's."""

import subprocess
import sys
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")
from gymnasium.utils.env_checker import check_env  # noqa: E402

from elbow_jax.env import ElbowEnv, EnvParams, EnvState  # noqa: E402
from elbow_jax.env.gym import ElbowGymEnv, _enable_x64, register  # noqa: E402
from elbow_jax.env.references import Constant, Sinusoid  # noqa: E402

# check_env's warnings that are expected: the observation is unbounded (θ can
# wind up past ±π under torques above m·g·l), and there is nothing to render.
EXPECTED_WARNINGS = ("minimum value is -infinity", "maximum value is infinity", "render")


def _check_env_warnings(env) -> list[str]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True)
    return [str(w.message) for w in caught]


def test_check_env_passes_with_only_expected_warnings():
    messages = _check_env_warnings(ElbowGymEnv())
    unexpected = [m for m in messages if not any(s in m for s in EXPECTED_WARNINGS)]
    assert unexpected == []


def test_check_env_passes_through_gymnasium_make():
    env_id = register()
    assert register() == env_id  # idempotent
    env = gymnasium.make(env_id, params=EnvParams(n_actions=5, theta0_high=0.3))
    assert env.action_space.n == 5
    messages = _check_env_warnings(env.unwrapped)
    assert [m for m in messages if not any(s in m for s in EXPECTED_WARNINGS)] == []


def _jax_trajectory(params: EnvParams, x0, actions):
    """ElbowEnv.step_env over ``actions`` from ``x0``: obs (T, 3), reward (T,), time (T,)."""
    env = ElbowEnv(params.max_actions)

    def body(state, a):
        obs, state, reward, terminated, _ = env.step_env(None, state, a, params)
        truncated = env.is_truncated(state, params)
        return state, (obs, reward, terminated, truncated)

    state0 = EnvState(x=jnp.asarray(x0), time=jnp.zeros((), jnp.int32))
    _, out = jax.jit(lambda s, a: jax.lax.scan(body, s, a))(state0, jnp.asarray(actions))
    return [np.asarray(v) for v in out]


def _gym_trajectory(params: EnvParams, x0, actions):
    env = ElbowGymEnv(params)
    obs0, _ = env.reset(seed=0, options={"state": x0})
    obs, rewards, terms, truncs = [], [], [], []
    for a in actions:
        o, r, te, tr, _ = env.step(int(a))
        obs.append(o), rewards.append(r), terms.append(te), truncs.append(tr)
    return obs0, np.array(obs), np.array(rewards), np.array(terms), np.array(truncs)


CASES = {
    "paper_defaults": EnvParams(),
    "seven_levels_sinusoid_limits": EnvParams(
        n_actions=7, torque_max=8.0, alpha=2.0, beta=0.01, reference=Sinusoid(1.0, 0.8, 2.0),
        use_joint_limits=True, theta_min=-0.1, theta_max=0.3, max_steps_in_episode=250,
    ),
    "euler": EnvParams(integrator="euler", dt=0.05, reference=Constant(1.0), max_steps_in_episode=120),
    "semi_implicit_euler": EnvParams(integrator="semi_implicit_euler", n_actions=3,
                                     max_steps_in_episode=120),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_transitions_equal_elbow_env_in_float64(name):
    params = CASES[name]
    rng = np.random.default_rng(1)
    n_steps = int(params.max_steps_in_episode)
    actions = rng.integers(0, int(params.n_actions), n_steps)
    x0 = [0.2, -0.5]
    with _enable_x64(True):
        j_obs, j_rew, j_term, j_trunc = _jax_trajectory(params, np.array(x0, np.float64), actions)
    obs0, g_obs, g_rew, g_term, g_trunc = _gym_trajectory(params, x0, actions)
    assert j_obs.dtype == np.float64
    # the gym obs is float32 of a float64 state: compare to float32 rounding
    np.testing.assert_allclose(g_obs, j_obs, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(g_rew, j_rew, rtol=1e-10, atol=1e-12)
    assert not g_term.any() and not j_term.any()
    np.testing.assert_array_equal(g_trunc, j_trunc)
    assert g_trunc[-1] and not g_trunc[:-1].any()
    theta_d0 = float(params.reference(0.0)[0])
    np.testing.assert_allclose(obs0, [0.2, -0.5, 0.2 - theta_d0], rtol=1e-6)
    if name == "seven_levels_sinusoid_limits":
        theta = g_obs[:, 0]
        assert (theta >= -0.1 - 1e-6).all() and (theta <= 0.3 + 1e-6).all()
        assert np.isclose(theta, 0.3).any() and np.isclose(theta, -0.1).any()  # both stops are hit


def test_transitions_match_float32_elbow_env():
    params = EnvParams()
    actions = np.random.default_rng(2).integers(0, 11, 300)
    j_obs, j_rew, _, _ = _jax_trajectory(params, np.zeros(2, np.float32), actions)
    _, g_obs, g_rew, _, _ = _gym_trajectory(params, [0.0, 0.0], actions)
    assert j_obs.dtype == np.float32
    np.testing.assert_allclose(g_obs, j_obs, atol=2e-4)
    np.testing.assert_allclose(g_rew, j_rew, rtol=1e-3, atol=1e-5)


def test_reset_samples_the_initial_distribution():
    from scipy import stats

    params = EnvParams(theta0_low=-0.2, theta0_high=0.4, theta_dot0_low=1.0, theta_dot0_high=3.0)
    env = ElbowGymEnv(params)
    starts = np.array([env.reset(seed=s)[0] for s in range(400)], dtype=np.float64)
    # uniform on the ranges (Kolmogorov-Smirnov), and e = θ - π/4 at t = 0
    assert stats.kstest(starts[:, 0], stats.uniform(-0.2, 0.6).cdf).pvalue > 1e-3
    assert stats.kstest(starts[:, 1], stats.uniform(1.0, 2.0).cdf).pvalue > 1e-3
    np.testing.assert_allclose(starts[:, 2], starts[:, 0] - np.pi / 4, atol=1e-6)
    np.testing.assert_array_equal(env.reset(seed=7)[0], env.reset(seed=7)[0])
    assert not np.array_equal(env.reset(seed=7)[0], env.reset(seed=8)[0])
    at_rest = ElbowGymEnv().reset(seed=3)[0]
    np.testing.assert_allclose(at_rest, [0.0, 0.0, -np.pi / 4], atol=1e-7)


def test_spaces_and_bad_input():
    env = ElbowGymEnv(EnvParams(n_actions=5))
    assert env.action_space == gymnasium.spaces.Discrete(5)
    assert env.observation_space.shape == (3,) and env.observation_space.dtype == np.float32
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(5)
    with pytest.raises(ValueError, match="n_actions"):
        ElbowGymEnv(EnvParams(n_actions=1))
    with pytest.raises(ValueError, match="unbatched"):
        ElbowGymEnv(EnvParams(alpha=jnp.ones(2)))


@pytest.mark.slow
def test_importing_elbow_jax_does_not_import_gymnasium():
    code = ("import sys, elbow_jax, elbow_jax.env, elbow_jax.env.evaluate, elbow_jax.dynamics; "
            "assert 'gymnasium' not in sys.modules, 'gymnasium imported'")
    subprocess.run([sys.executable, "-c", code], check=True)


# --------------------------------------------------------------------------- continuous torque

def test_continuous_check_env_passes_with_only_expected_warnings():
    env = ElbowGymEnv(EnvParams(torque_max=4.0), continuous=True)
    assert env.action_space == gymnasium.spaces.Box(-4.0, 4.0, (1,), np.float32)
    messages = _check_env_warnings(env)
    # the Box is in N·m, not normalised to [-1, 1]: check_env recommends a normalised one
    expected = EXPECTED_WARNINGS + ("symmetric and normalized", "normalized")
    assert [m for m in messages if not any(s in m for s in expected)] == []
    env_id = register()
    made = gymnasium.make(env_id, params=EnvParams(), continuous=True)
    assert made.action_space.shape == (1,) and made.unwrapped.continuous


def _jax_continuous_trajectory(params, x0, torques):
    env = ElbowEnv(params.max_actions, continuous=True)

    def body(state, a):
        obs, state, reward, _, info = env.step_env(None, state, a, params)
        return state, (obs, reward, info["torque"])

    state0 = EnvState(x=jnp.asarray(x0), time=jnp.zeros((), jnp.int32))
    _, out = jax.jit(lambda s, a: jax.lax.scan(body, s, a))(state0, jnp.asarray(torques))
    return [np.asarray(v) for v in out]


def test_continuous_transitions_equal_elbow_env_continuous_in_float64_with_clip_and_nan():
    params = EnvParams(reference=Sinusoid(0.5, 0.6, 1.5), max_steps_in_episode=200)
    torques = np.random.default_rng(3).uniform(-8.0, 8.0, (200, 1))  # a third of them out of range
    torques[[5, 50, 120]] = np.nan
    with _enable_x64(True):
        j_obs, j_rew, j_tau = _jax_continuous_trajectory(params, np.array([0.1, 0.0]), torques)
    env = ElbowGymEnv(params, continuous=True)
    env.reset(seed=0, options={"state": [0.1, 0.0]})
    g = [env.step(a.astype(np.float32) if not np.isnan(a).any() else a) for a in torques]
    g_obs = np.array([s[0] for s in g])
    g_tau = np.array([s[4]["torque"] for s in g])
    assert j_obs.dtype == np.float64
    np.testing.assert_allclose(g_tau, j_tau, atol=1e-6)  # float32 actions: rounding only
    np.testing.assert_array_equal(g_tau[[5, 50, 120]], 0.0)
    assert g_tau.max() == 5.0 and g_tau.min() == -5.0 and (np.abs(torques[:, 0]) > 5).sum() > 30
    np.testing.assert_allclose(g_obs, j_obs, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose([s[1] for s in g], j_rew, rtol=1e-5, atol=1e-6)
    assert [s[3] for s in g][-1] and not any(s[3] for s in g[:-1]) and not any(s[2] for s in g)
    with pytest.raises(ValueError, match="one torque"):
        env.step(np.zeros(2))


def test_sb3_td3_sac_and_ppo_run_on_the_continuous_env():
    sb3 = pytest.importorskip("stable_baselines3")
    import torch

    torch.set_num_threads(1)
    params = EnvParams(dt=0.05, max_steps_in_episode=50)
    for algo, kw in ((sb3.TD3, dict(learning_starts=100, batch_size=32)),
                     (sb3.SAC, dict(learning_starts=100, batch_size=32)),
                     (sb3.PPO, dict(n_steps=100, batch_size=50, n_epochs=1))):
        env = ElbowGymEnv(params, continuous=True)
        # a fresh policy_kwargs each: SB3 writes into the dict it is given
        model = algo("MlpPolicy", env, policy_kwargs={"net_arch": [16, 16]}, seed=0, device="cpu", **kw)
        model.learn(total_timesteps=200)
        action, _ = model.predict(np.zeros(3, np.float32), deterministic=True)
        assert action.shape == (1,) and -5.0 <= float(action[0]) <= 5.0
        assert model.num_timesteps == 200
