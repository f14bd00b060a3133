"""The calibrated impedance of issue 21's assist cells (``assist.impedance_support``): τ = −K e − B ė + s h(φ), h the
episode's patient's own holding torque, and its tuning through the patient; the fair baseline for a learner that
observes h (``benchmarks/patient.py --patient-ff 1``)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import elbow_jax.env.human_exo as hx
from elbow_jax.controllers import assist


def test_the_support_law_adds_its_fraction_of_the_patients_own_holding_torque():
    env, params = hx.HumanExoEnv(continuous=True), hx.HumanExoParams(max_steps_in_episode=8)
    obs, state = jax.jit(env.reset)(jax.random.PRNGKey(2), params)
    gains = assist.SupportGains(stiffness_nm_rad=20.0, damping_nms_rad=3.0, support=0.5)

    @jax.jit
    def both(obs, state):
        tau = assist.make("impedance_support", gains).act((), obs, state, params)[0]
        return tau, assist.holding_torque(state.device[0], state.body, state.person)

    tau, h = both(obs, state)
    assert abs(float(h)) > 0.1
    np.testing.assert_allclose(tau, -20.0 * obs[2] - 3.0 * obs[3] + 0.5 * h, rtol=1e-5, atol=1e-6)
    assert "impedance_support" in assist.CALIBRATED_LAWS and "impedance_support" not in assist.LAWS


@pytest.mark.slow
def test_tuning_the_support_law_lowers_its_cost_on_the_training_patients():
    params = hx.HumanExoParams(max_steps_in_episode=20)
    env = hx.HumanExoEnv(continuous=True)
    keys = jax.random.split(jax.random.PRNGKey(5), 8)

    @jax.jit
    def tuned_and_costs(key):
        gains, _ = assist.tune("impedance_support", params, key, iterations=6, n_episodes=4, lr=0.1, env=env)
        cost = lambda g: assist.mean_cost(env, assist.impedance_support, g, params, keys, 20)  # noqa: E731
        return gains, cost(assist.SupportGains()), cost(gains)

    gains, before, after = tuned_and_costs(jax.random.PRNGKey(0))
    assert float(after) < float(before)
    assert float(gains.support) > 0.0 and float(gains.stiffness_nm_rad) > 0.0
