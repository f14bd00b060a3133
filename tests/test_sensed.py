"""Every controller sees the sensor: the classical controllers, the residual bases and ∫e read EnvState.measured."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax.controllers import classical as ctl
from elbow_jax.controllers import residual
from elbow_jax.env import ElbowEnv, EnvParams, exo, realism
from elbow_jax.env.evaluate import Policy
from elbow_jax.env.observations import measured_error, state_error


def _controllers(params):
    return {"pid": ctl.saturated(residual.classical("pid", params.physics)),
            "ct": ctl.saturated(residual.classical("ct", params.physics)),
            "lqr": ctl.saturated(ctl.lqr(params))}


def _play(env, policy: Policy, params, key, n=60, noisy=True):
    """Torques and true angles of ``policy`` over ``n`` steps, sensor noise from ``key`` when ``noisy``."""
    obs, state = env.reset(key, params)

    def body(carry, k):
        obs, state, pc = carry
        tau, pc = policy.act(pc, obs, state, params)
        obs, state, _, _, info = env.step_torque(k if noisy else None, state, tau, params)
        return (obs, state, pc), (info["torque"], state.x[0])

    return jax.lax.scan(body, (obs, state, policy.init(params)), jax.random.split(key, n))[1]


def test_without_realism_the_truth_is_the_measurement():
    env, params = ElbowEnv(), EnvParams()
    _, state = env.reset(jax.random.key(0), params)
    assert state.measured is None and ctl.measured_x(state) is state.x
    _, state, *_ = env.step_torque(jax.random.key(1), state, 1.0, params)
    assert state.measured is None and ctl.measured_x(state) is state.x


@pytest.mark.slow
@pytest.mark.parametrize("name", ["pid", "ct", "lqr"])
def test_sensed_baselines_are_bit_identical_with_an_ideal_sensor(name):
    """Realism() (all off) engages the measured path; it must give today's trajectory to the bit."""
    env, params = ElbowEnv(), EnvParams()
    policy = _controllers(params)[name]
    key = jax.random.key(2)
    tau0, th0 = _play(env, policy, params, key)
    tau1, th1 = _play(env, policy, params.replace(realism=realism.Realism()), key)
    np.testing.assert_array_equal(tau0, tau1)
    np.testing.assert_array_equal(th0, th1)


@pytest.mark.parametrize("name", ["pid", "ct", "lqr"])
def test_sensed_baselines_differ_with_noise_and_act_on_the_observation(name):
    env = ElbowEnv()
    params = EnvParams(realism=realism.Realism(noise_theta_rad=0.02, noise_theta_dot_rad_s=0.2))
    policy = _controllers(params)[name]
    key = jax.random.key(3)
    tau_noisy, _ = _play(env, policy, params, key)
    tau_clean, _ = _play(env, policy, params, key, noisy=False)
    assert float(jnp.max(jnp.abs(tau_noisy - tau_clean))) > 1e-3
    # one step: the controller's torque is the one it computes on the observed θ, θ̇ taken as the truth
    obs, state = env.reset(key, params)
    obs, state, *_ = env.step_torque(jax.random.key(4), state, 0.5, params)
    assert float(jnp.abs(obs[0] - state.x[0])) > 0
    np.testing.assert_array_equal(ctl.measured_x(state), obs[:2])
    seen = state.replace(x=obs[:2], measured=None)
    carry = policy.init(params)
    np.testing.assert_allclose(policy.act(carry, obs, state, params)[0], policy.act(carry, obs, seen, params)[0],
                               rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(obs[2], measured_error(state, params), rtol=1e-6)


def test_integral_observation_integrates_the_measured_error():
    env = ElbowEnv(integral_max_rad_s=1.0)
    params = EnvParams(realism=realism.Realism(noise_theta_rad=0.05))
    _, state = env.reset(jax.random.key(5), params)
    _, state, _, _, info = env.step_torque(jax.random.key(6), state, 0.0, params)
    e_m = measured_error(state, params)
    np.testing.assert_allclose(state.aux.integral_rad_s, e_m * params.dt, rtol=1e-6)
    assert float(jnp.abs(e_m - info["error"])) > 1e-4 and float(info["error"]) == float(state_error(state, params))


def test_residual_base_acts_on_the_measured_state():
    env = ElbowEnv(residual="pid", residual_base=residual.BASES["pid"])
    params = EnvParams(theta0_low=0.78, theta0_high=0.79,  # near π/4: the base is not saturated
                       realism=realism.Realism(noise_theta_rad=0.05))
    _, state = env.reset(jax.random.key(7), params)
    _, state, *_ = env.step_torque(jax.random.key(8), state, 0.0, params)
    _, _, _, _, info = env.step_torque(None, state, 0.0, params)
    base = residual.BASES["pid"](params.physics)
    expected, _ = base.act(state.aux.base, None, state, params)
    truth, _ = base.act(state.aux.base, None, state.replace(measured=None), params)
    np.testing.assert_allclose(info["torque"], expected, rtol=1e-6)
    assert float(jnp.abs(expected - truth)) > 1e-3


def test_exo_sensor_is_what_the_pid_sees():
    """With the exo preset the PID reads the encoder's θ and the filtered-difference θ̇."""
    env = ElbowEnv(delay_steps=1)
    params = EnvParams(realism=realism.Realism(exo=exo.EXO_PRESET))
    _, state = env.reset(jax.random.key(9), params)
    q = float(state.actuator.device.resolution_rad)
    for tau in (5.0, 5.0, 5.0):
        obs, state, *_ = env.step_torque(None, state, tau, params)
    theta_m = float(state.measured.theta_rad)
    assert abs(theta_m / q - round(theta_m / q)) < 1e-3 and theta_m != float(state.x[0])
    np.testing.assert_array_equal(ctl.measured_x(state), obs[:2])
