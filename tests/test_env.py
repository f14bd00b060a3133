"""elbow_jax.env: the MDP's formulas, auto-reset, batching and gymnax compatibility."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from elbow_jax import dynamics
from elbow_jax.dynamics import ElbowParams
from elbow_jax.env import (ElbowEnv, EnvParams, EnvState, action_to_torque, torque_levels,
                           uniform_from_key, valid_action_mask)
from elbow_jax.env.references import Constant, MinimumJerk, Sinusoid

ENV = ElbowEnv()
PATIENT = ElbowParams(inertia=0.8, damping=1.5, mass=1.3, length=0.25)
RANDOM_START = ENV.default_params.replace(theta0_low=0.1, theta0_high=0.5, theta_dot0_low=-1.0,
                                          theta_dot0_high=2.0)
step = jax.jit(ENV.step)
step_env = jax.jit(ENV.step_env)
reset = jax.jit(ENV.reset)


def expected_transition(x, time, action, p: EnvParams):
    """The documented MDP, written out: level, RK4, error after the step, reward."""
    n = int(p.n_actions)
    tau = float(np.linspace(-p.torque_max, p.torque_max, n)[min(int(action), n - 1)])
    x_next = np.asarray(dynamics.step(jnp.asarray(x), tau, p.physics, p.dt))
    theta_d, _ = p.reference((time + 1) * p.dt)
    e = x_next[0] - float(theta_d)
    return x_next, e, -p.alpha * e**2 - p.beta * tau**2, tau


@pytest.mark.parametrize("reference", [Constant(0.9), Sinusoid(1.0, 0.5, 2.0), MinimumJerk(0.0, 1.2, 1.0)],
                         ids=lambda r: type(r).__name__)
def test_reward_observation_and_info(reference):
    p = EnvParams(physics=PATIENT, dt=0.05, torque_max=4.0, n_actions=7, alpha=2.5, beta=0.01,
                  reference=reference)
    state = EnvState(x=jnp.asarray([0.3, -0.5]), time=jnp.asarray(4, jnp.int32))
    for action in (0, 3, 5, 6):
        x_next, e, reward, tau = expected_transition([0.3, -0.5], 4, action, p)
        obs, new_state, r, terminated, info = step_env(jax.random.key(0), state, action, p)
        np.testing.assert_allclose(obs, [x_next[0], x_next[1], e], rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(new_state.x, x_next, rtol=1e-6)
        assert int(new_state.time) == 5 and not bool(terminated)
        np.testing.assert_allclose(r, reward, rtol=1e-5)
        np.testing.assert_allclose(info["torque"], tau, rtol=1e-6)
        np.testing.assert_allclose(info["error"], e, rtol=1e-5, atol=1e-7)
        # The gymnax step agrees away from the horizon.
        out = step(jax.random.key(1), state, action, p)
        np.testing.assert_allclose(out[0], obs, rtol=1e-6)
        np.testing.assert_allclose(out[2], r, rtol=1e-6)
        assert not bool(out[3]) and not bool(out[4])
    # e is taken after the step: with the state before it, the reward would differ.
    e_before = 0.3 - float(reference(4 * p.dt)[0])
    assert abs(e_before - float(obs[2])) > 1e-3


@pytest.mark.parametrize("max_actions, n", [(11, 2), (11, 3), (11, 11), (21, 5), (21, 21)])
def test_action_to_torque_and_mask(max_actions, n):
    env = ElbowEnv(max_actions)
    p = env.default_params.replace(n_actions=n, torque_max=3.0).validate()
    levels = np.asarray(torque_levels(p))
    assert levels.shape == (max_actions,) and env.num_actions == max_actions
    np.testing.assert_allclose(levels[:n], np.linspace(-3.0, 3.0, n), atol=1e-6)
    np.testing.assert_allclose(levels[n:], 3.0)  # invalid indices clip to the top level
    mask = np.asarray(valid_action_mask(p))
    np.testing.assert_array_equal(mask, np.arange(max_actions) < n)
    assert env.action_space(p).n == max_actions
    # An invalid action behaves as the top valid one; masking is the agent's job.
    s = EnvState(x=jnp.asarray([0.2, 0.0]), time=jnp.asarray(0, jnp.int32))
    if n < max_actions:
        np.testing.assert_array_equal(step_env(None, s, max_actions - 1, p)[0], step_env(None, s, n - 1, p)[0])


def test_n_actions_is_traced():
    p = ENV.default_params
    ns = jnp.asarray([2, 3, 6, 11])
    levels = jax.jit(jax.vmap(lambda n: torque_levels(p.replace(n_actions=n))))(ns)
    masks = jax.vmap(lambda n: valid_action_mask(p.replace(n_actions=n)))(ns)
    for row, mask, n in zip(levels, masks, [2, 3, 6, 11]):
        np.testing.assert_allclose(row[:n], np.linspace(-5, 5, n), atol=1e-6)
        assert int(mask.sum()) == n
    np.testing.assert_allclose(action_to_torque(jnp.asarray([0, 1, 2]), p.replace(n_actions=3)),
                               [-5.0, 0.0, 5.0])


def _run(params, key, actions):
    """Scan env.step from a reset; returns per-step (obs, state, reward, term, trunc, info)."""
    k_reset, k_steps = jax.random.split(key)
    _, state0 = ENV.reset(k_reset, params)
    keys = jax.random.split(k_steps, actions.shape[0])

    def body(state, ka):
        k, a = ka
        out = ENV.step(k, state, a, params)
        return out[1], (out, k, state)

    _, (outs, keys, before) = jax.lax.scan(body, state0, (keys, actions))
    return outs, keys, before


def test_truncation_and_auto_reset():
    p = RANDOM_START.replace(max_steps_in_episode=5, reference=Sinusoid())
    actions = jax.random.randint(jax.random.key(3), (13,), 0, 11)
    (obs, state, reward, terminated, truncated, info), keys, before = jax.jit(_run)(p, jax.random.key(2), actions)
    np.testing.assert_array_equal(truncated, (np.arange(13) + 1) % 5 == 0)  # time reaches 5
    assert not np.any(terminated) and not np.any(info["terminated"])
    np.testing.assert_array_equal(info["truncated"], truncated)
    np.testing.assert_array_equal(state.time, (np.arange(13) + 1) % 5)
    for t in range(13):
        prev = jax.tree.map(lambda v: v[t], before)
        o_st, s_st, r_st, _, _ = step_env(keys[t], prev, actions[t], p)
        np.testing.assert_allclose(info["final_observation"][t], o_st, rtol=1e-6)
        np.testing.assert_allclose(reward[t], r_st, rtol=1e-6)  # reward of the old episode's last step
        if bool(truncated[t]):
            o_re, s_re = reset(keys[t], p)
            np.testing.assert_allclose(obs[t], o_re, rtol=1e-6)
            np.testing.assert_allclose(state.x[t], s_re.x, rtol=1e-6)
            assert not np.allclose(obs[t], o_st)
        else:
            np.testing.assert_allclose(obs[t], o_st, rtol=1e-6)
    # Auto-reset starts come from the reset distribution.
    starts = np.asarray(state.x[truncated])
    assert np.all((starts >= [0.1, -1.0]) & (starts <= [0.5, 2.0]))


@pytest.mark.parametrize("keys", ["split", "sequential", "legacy"])
def test_reset_distribution(keys):
    n = 4000
    if keys == "split":
        ks = jax.random.split(jax.random.key(7), n)
    elif keys == "sequential":  # raw seeds 0..n-1: the hash must still decorrelate them
        ks = jax.vmap(jax.random.key)(jnp.arange(n))
    else:
        ks = jax.vmap(jax.random.PRNGKey)(jnp.arange(n))
    obs, state = jax.jit(jax.vmap(ENV.reset, (0, None)))(ks, RANDOM_START)
    x = np.asarray(state.x)
    assert x.shape == (n, 2) and np.all(state.time == 0)
    assert np.all((x >= [0.1, -1.0]) & (x < [0.5, 2.0]))
    assert stats.kstest(x[:, 0], stats.uniform(0.1, 0.4).cdf).pvalue > 1e-3
    assert stats.kstest(x[:, 1], stats.uniform(-1.0, 3.0).cdf).pvalue > 1e-3
    counts = np.histogram2d(x[:, 0], x[:, 1], bins=4, range=[[0.1, 0.5], [-1.0, 2.0]])[0]
    assert stats.chisquare(counts.ravel()).pvalue > 1e-3  # joint uniformity, no correlation
    np.testing.assert_allclose(obs[:, :2], x)
    np.testing.assert_allclose(obs[:, 2], x[:, 0] - np.pi / 4, rtol=1e-6)


def test_default_reset_is_rest_at_zero_and_draws_differ():
    obs, state = reset(jax.random.key(0), ENV.default_params)
    np.testing.assert_array_equal(state.x, [0.0, 0.0])
    np.testing.assert_allclose(obs, [0.0, 0.0, -np.pi / 4], rtol=1e-6)
    u = uniform_from_key(jax.random.split(jax.random.key(0), 3), (2,))
    assert u.shape == (3, 2) and len(set(np.asarray(u).ravel())) == 6


@pytest.mark.parametrize("limit, start, tau", [("max", [2.5, 2.0], 5.0), ("min", [0.1, -2.0], -5.0)])
def test_joint_limits_are_inelastic_stops(limit, start, tau):
    p = ENV.default_params.replace(use_joint_limits=True, theta_min=0.0, theta_max=2.6)
    bound = 2.6 if limit == "max" else 0.0
    push = jax.jit(lambda s, tau, p: ENV.step_torque(None, s, tau, p)[1])
    s = EnvState(x=jnp.asarray(start), time=jnp.asarray(0, jnp.int32))
    thetas = []
    for _ in range(30):
        s = push(s, tau, p)
        thetas.append(float(s.x[0]))
        assert 0.0 <= thetas[-1] <= 2.6
    np.testing.assert_allclose(s.x, [bound, 0.0], atol=1e-7)  # held at the stop, no velocity into it
    for _ in range(5):
        s = push(s, -tau, p)  # pulling away leaves the stop
    assert abs(float(s.x[0]) - bound) > 1e-3 and np.sign(float(s.x[1])) == -np.sign(tau)
    free = EnvState(x=jnp.asarray(start), time=jnp.asarray(0, jnp.int32))
    for _ in range(30):
        free = push(free, tau, p.replace(use_joint_limits=False))
    assert not 0.0 <= float(free.x[0]) <= 2.6  # without limits the same push goes past


@pytest.mark.slow
def test_1024_vmapped_envs_equal_per_env_loop():
    n, n_steps = 1024, 25
    p = RANDOM_START.replace(max_steps_in_episode=10, reference=Sinusoid())
    keys = jax.random.split(jax.random.key(11), n)
    actions = jax.random.randint(jax.random.key(12), (n, n_steps), 0, 11)
    run = jax.jit(lambda k, a: _run(p, k, a)[0])
    batched = jax.jit(jax.vmap(lambda k, a: _run(p, k, a)[0]))(keys, actions)
    assert batched[0].shape == (n, n_steps, 3) and int(batched[4].sum()) == 2 * n  # 2 resets each
    for i in [0, 1, 2, 100, 511, 777, 1000, 1023]:
        one = run(keys[i], actions[i])
        for got, want in zip(jax.tree.leaves(jax.tree.map(lambda v: v[i], batched)), jax.tree.leaves(one)):
            np.testing.assert_allclose(np.asarray(got, float), np.asarray(want, float), rtol=2e-6, atol=2e-6)
    assert np.unique(np.asarray(batched[0][:, -1, 0])).size > n // 2  # the envs really differ


def test_per_env_params_under_vmap():
    patients = [EnvParams(physics=ElbowParams(inertia=0.5 + 0.3 * i, mass=0.8 + 0.2 * i),
                          alpha=1.0 + i, beta=0.001 * (i + 1), n_actions=5 + 2 * i,
                          torque_max=3.0 + i, reference=Constant(0.5 + 0.2 * i)) for i in range(4)]
    batch = jax.tree.map(lambda *v: jnp.asarray(v), *patients)
    state = EnvState(x=jnp.tile(jnp.asarray([0.4, 0.3]), (4, 1)), time=jnp.zeros(4, jnp.int32))
    action = jnp.full(4, 3)
    keys = jax.random.split(jax.random.key(0), 4)
    obs, new_state, reward, _, _, info = jax.jit(jax.vmap(ENV.step))(keys, state, action, batch)
    for i, p in enumerate(patients):
        x_next, e, r, tau = expected_transition([0.4, 0.3], 0, 3, p)
        np.testing.assert_allclose(obs[i], [x_next[0], x_next[1], e], rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(reward[i], r, rtol=1e-5)
        np.testing.assert_allclose(info["torque"][i], tau, rtol=1e-6)
    assert len(set(np.round(np.asarray(reward), 6))) == 4 and len(set(np.asarray(info["torque"]))) == 4


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_float32_and_float64(dtype):
    with jax.enable_x64(dtype == jnp.float64):
        p = RANDOM_START.replace(max_steps_in_episode=3)
        outs, _, _ = jax.jit(_run)(p, jax.random.key(0), jnp.arange(7) % 11)
        assert outs[0].dtype == dtype and outs[1].x.dtype == dtype and outs[2].dtype == dtype
        assert np.all(np.isfinite(np.asarray(outs[0])))


@pytest.mark.parametrize("change, field", [
    (dict(dt=0.0), "EnvParams.dt"), (dict(dt=-0.02), "EnvParams.dt"), (dict(dt=float("nan")), "EnvParams.dt"),
    (dict(n_actions=1), "EnvParams.n_actions"), (dict(n_actions=12), "EnvParams.n_actions"),
    (dict(n_actions=float("nan")), "EnvParams.n_actions"), (dict(n_actions=2.5), "EnvParams.n_actions"),
    (dict(physics=ElbowParams(inertia=-1.0)), "ElbowParams.inertia"),
    (dict(physics=ElbowParams(mass=float("nan"))), "ElbowParams.mass"),
    (dict(torque_max=0.0), "EnvParams.torque_max"), (dict(alpha=float("nan")), "EnvParams.alpha"),
    (dict(beta=-1.0), "EnvParams.beta"), (dict(max_steps_in_episode=0), "EnvParams.max_steps_in_episode"),
    (dict(theta0_low=float("nan")), "EnvParams.theta0_low"), (dict(theta0_low=1.0), "EnvParams.theta0_low"),
    (dict(theta_min=3.0), "EnvParams.theta_min"), (dict(reference=Sinusoid(period=0.0)), "Sinusoid.period"),
    (dict(reference=MinimumJerk(duration=float("nan"))), "MinimumJerk.duration"),
])
def test_bad_values_raise_naming_the_field(change, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        ENV.default_params.replace(**change).validate()


def test_default_params_validate_and_none_params():
    assert ENV.default_params.validate() is not None
    obs, state = reset(jax.random.key(0))  # params=None: the defaults
    out = step(jax.random.key(1), state, 10)
    assert out[0].shape == (3,) and float(out[1].x[1]) > 0  # +5 N·m lifts the arm


@pytest.mark.slow
def test_gymnax_wrappers_accept_the_env():
    from gymnax.environments import spaces
    from gymnax.wrappers.purerl import FlattenObservationWrapper, LogWrapper

    p = RANDOM_START.replace(max_steps_in_episode=6)
    env = LogWrapper(FlattenObservationWrapper(ENV))
    assert isinstance(env.observation_space(p), spaces.Box) and env.observation_space(p).shape == (3,)
    assert isinstance(ENV.action_space(p), spaces.Discrete)
    n_envs, n_steps = 4, 14

    @jax.jit
    def run(key):
        k_reset, k_steps = jax.random.split(key)
        obs, state = jax.vmap(env.reset, (0, None))(jax.random.split(k_reset, n_envs), p)

        def body(carry, k):
            state = carry
            ka, ks = jax.random.split(k)
            a = jax.random.randint(ka, (n_envs,), 0, 11)
            obs, state, reward, term, trunc, info = jax.vmap(env.step, (0, 0, 0, None))(
                jax.random.split(ks, n_envs), state, a, p)
            return state, (obs, reward, info["returned_episode"], info["returned_episode_returns"])

        return jax.lax.scan(body, state, jax.random.split(k_steps, n_steps))

    state, (obs, reward, done, returned) = run(jax.random.key(5))
    assert obs.shape == (n_steps, n_envs, 3)
    np.testing.assert_array_equal(done[:, 0], (np.arange(n_steps) + 1) % 6 == 0)
    np.testing.assert_allclose(returned[5], reward[:6].sum(0), rtol=1e-5)  # first episode's return
    np.testing.assert_allclose(returned[11], reward[6:12].sum(0), rtol=1e-5)
    np.testing.assert_array_equal(state.returned_episode_lengths, 6)


# --------------------------------------------------------------------------- continuous torque

def test_continuous_mode_clips_and_zeroes_nan():
    env = ElbowEnv(continuous=True)
    params = env.default_params
    _, state = env.reset(jax.random.PRNGKey(0), params)
    for action, expected in (([2.5], 2.5), ([9.0], 5.0), ([-7.0], -5.0), ([np.nan], 0.0)):
        out = env.step(jax.random.PRNGKey(1), state, jnp.asarray(action), params)
        assert float(out[5]["torque"]) == pytest.approx(expected)
        assert np.all(np.isfinite(np.asarray(out[0])))
    ref = env.step_torque(None, state, 2.5, params)
    got = env.step_env(None, state, jnp.asarray([2.5]), params)
    np.testing.assert_array_equal(np.asarray(got[0]), np.asarray(ref[0]))
    space = env.action_space(params)
    assert space.shape == (1,) and space.low == -5.0 and space.high == 5.0
    low, high = env.torque_bounds(params)
    assert float(low[0]) == -5.0 and float(high[0]) == 5.0


def test_discrete_mode_unchanged_by_action_to_torque_method():
    env = ElbowEnv(11)
    params = env.default_params
    np.testing.assert_allclose(np.asarray(env.action_to_torque(jnp.arange(11), params)),
                               np.linspace(-5, 5, 11), atol=1e-6)
    assert not env.continuous and env.action_dim == 1


# --------------------------------------------------------------------------- rehabilitation options

from elbow_jax.env import realism as realism_mod  # noqa: E402
from elbow_jax.env import tasks as tasks_mod  # noqa: E402


def _torques(env, params, commands):
    """Motor torques (info["torque"]) and observations for a hand-made command sequence (N·m)."""
    _, s = env.reset(jax.random.key(0), params)
    out = []
    for c in commands:
        obs, s, _, _, info = env.step_torque(None, s, jnp.asarray(c), params)
        out.append((float(info["torque"]), np.asarray(obs)))
    return [t for t, _ in out], [o for _, o in out]


def test_control_delay_applies_commands_k_steps_later_and_observes_them():
    env = ElbowEnv(delay_steps=2)
    assert env.obs_shape == (5,) and env.observation_space().shape == (5,)
    torques, obs = _torques(env, env.default_params, [1.0, 2.0, 3.0, -1.0, 0.5])
    assert torques == [0.0, 0.0, 1.0, 2.0, 3.0]
    np.testing.assert_allclose(obs[0][3:], [0.0, 1.0])  # pending, oldest first
    np.testing.assert_allclose(obs[3][3:], [3.0, -1.0])
    # The discrete step goes through the same queue.
    _, s = env.reset(jax.random.key(0), env.default_params)
    first = [float(env.step(jax.random.key(1), s, 10, env.default_params)[5]["torque"])]
    assert first == [0.0]


def test_rate_limit_and_first_order_lag():
    p = EnvParams(realism=realism_mod.Realism(rate_limit_nm_s=50.0)).validate()  # 1 N·m per 0.02 s step
    torques, _ = _torques(ElbowEnv(), p, [5.0, 5.0, 5.0, -5.0, -5.0, 0.3])
    np.testing.assert_allclose(torques, [1.0, 2.0, 3.0, 2.0, 1.0, 0.3], atol=1e-6)
    tau_s = realism_mod.LAG_3P7_HZ_S
    assert tau_s == pytest.approx(0.043, abs=5e-4)
    p = EnvParams(realism=realism_mod.Realism(lag_s=tau_s)).validate()
    torques, _ = _torques(ElbowEnv(), p, [2.0] * 10)
    # Step response: the mean over step k of 2 (1 - e^{-t/T}), exactly.
    k = np.arange(10)
    want = 2.0 * (1 - tau_s / 0.02 * (np.exp(-k * 0.02 / tau_s) - np.exp(-(k + 1) * 0.02 / tau_s)))
    np.testing.assert_allclose(torques, want, rtol=1e-5)
    # Off (the defaults): commands pass through unchanged.
    torques, _ = _torques(ElbowEnv(), EnvParams(realism=realism_mod.Realism()), [1.0, -3.0])
    np.testing.assert_allclose(torques, [1.0, -3.0])


def test_sensor_noise_statistics_and_true_error():
    p = EnvParams(realism=realism_mod.Realism(noise_theta_rad=0.01, noise_theta_dot_rad_s=0.05)).validate()
    s = EnvState(x=jnp.asarray([0.3, 0.2]), time=jnp.asarray(0, jnp.int32))
    s = s.replace(actuator=realism_mod.init(jnp.zeros(4), p.realism, 0, jnp.float32))
    keys = jax.random.split(jax.random.key(3), 4000)
    obs, new, _, _, info = jax.jit(jax.vmap(lambda k: ENV.step_torque(k, s, 0.0, p)))(keys)
    x = np.asarray(new.x[0])
    d_theta, d_dot = np.asarray(obs[:, 0]) - x[0], np.asarray(obs[:, 1]) - x[1]
    assert stats.kstest(d_theta, stats.norm(0, 0.01).cdf).pvalue > 1e-3
    assert stats.kstest(d_dot, stats.norm(0, 0.05).cdf).pvalue > 1e-3
    assert abs(np.corrcoef(d_theta, d_dot)[0, 1]) < 0.06
    np.testing.assert_allclose(np.asarray(obs[:, 2]) - np.asarray(obs[:, 0]), -np.pi / 4 + 0 * d_theta, atol=1e-6)
    np.testing.assert_allclose(info["error"], x[0] - np.pi / 4, rtol=1e-6)  # the reward sees the truth


def test_volitional_torque_moves_the_arm_unseen():
    p = EnvParams(realism=realism_mod.Realism(volitional_nm=2.0)).validate()
    _, s = ENV.reset(jax.random.key(0), p)
    w1, ph1, w2, ph2 = np.asarray(s.actuator.volitional)
    assert 2 * np.pi * 0.2 <= min(w1, w2) and max(w1, w2) <= 2 * np.pi * 1.0
    s = s.replace(time=jnp.asarray(10, jnp.int32))
    _, with_vol, _, _, info = ENV.step_torque(None, s, 0.0, p)
    t = 10 * 0.02
    vol = 1.0 * (np.sin(w1 * t + ph1) + np.sin(w2 * t + ph2))
    want = dynamics.step(s.x, vol, p.physics, 0.02)
    np.testing.assert_allclose(with_vol.x, want, rtol=1e-5, atol=1e-7)
    assert float(info["torque"]) == 0.0  # the motor's torque, not the patient's


@pytest.mark.slow
@pytest.mark.parametrize("obs, width", [("rates", 6), ("preview", 8)])
def test_observation_options(obs, width):
    env = ElbowEnv(obs=obs, preview_steps=5, preview_dt_s=0.1)
    ref = MinimumJerk(0.2, 1.4, 1.5)
    p = EnvParams(reference=ref)
    s = EnvState(x=jnp.asarray([0.5, 0.3]), time=jnp.asarray(20, jnp.int32))
    o = np.asarray(env.observe(None, s, p))
    assert env.obs_shape == (width,) and o.shape == (width,)
    t = 0.4
    theta_d, theta_d_dot = ref(t)
    np.testing.assert_allclose(o[:3], [0.5, 0.3, 0.5 - theta_d], rtol=1e-6)
    if obs == "rates":
        np.testing.assert_allclose(o[3:], [0.3 - theta_d_dot, theta_d_dot, ref.acceleration(t)], rtol=1e-5)
    else:
        np.testing.assert_allclose(o[3:], [0.5 - ref(t + 0.1 * j)[0] for j in range(1, 6)], rtol=1e-5)
    # With a drawn task, the observation follows the episode's reference.
    pt = EnvParams(task=tasks_mod.family("sinusoids"))
    o, st = env.reset(jax.random.key(2), pt)
    np.testing.assert_allclose(o[2], st.x[0] - st.task.evaluate(0.0)[0], atol=1e-6)


@pytest.mark.parametrize("kwargs, field", [
    (dict(obs="full"), "ElbowEnv.obs"), (dict(delay_steps=-1), "ElbowEnv.delay_steps"),
    (dict(preview_steps=0), "ElbowEnv.preview_steps"), (dict(preview_dt_s=0.0), "ElbowEnv.preview_dt_s"),
])
def test_bad_env_options_raise(kwargs, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        ElbowEnv(**kwargs)


@pytest.mark.parametrize("change, field", [
    (dict(noise_theta_rad=-0.1), "Realism.noise_theta_rad"), (dict(lag_s=float("nan")), "Realism.lag_s"),
    (dict(rate_limit_nm_s=-1.0), "Realism.rate_limit_nm_s"),
    (dict(volitional_freq_low_hz=2.0), "Realism.volitional_freq_low_hz"),
])
def test_bad_realism_values_raise(change, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        EnvParams(realism=realism_mod.Realism(**change)).validate()
