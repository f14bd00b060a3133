"""pid_mlp's residual low-pass and residual rate price (agents.residual_filter, agents.hybrid): off is the plain
hybrid, on filters the residual alone, the carry env hands the env the torque, the price is the residual's rate."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax.agents import hybrid, objective, residual_filter, tuned

OPTIONS = (("delay_steps", 1), ("integral_band_rad", 0.1), ("integral_max_rad_s", 0.05), ("obs", "rates"))


def _setup(**kw):
    config = hybrid.HybridConfig(hidden=(6,), n_envs=2, env_options=OPTIONS, **kw).validate()
    env, hp = hybrid.make_env(config), hybrid.make_hparams(config, torque_max=50.0)
    flat = hybrid.initial_params(config, jax.random.PRNGKey(0), env)
    k = hybrid.n_gains(config)
    flat = flat.at[k:].add(0.3 * jax.random.normal(jax.random.PRNGKey(1), flat[k:].shape))
    obs = jnp.asarray(np.linspace(-0.4, 0.3, env.obs_shape[0]), jnp.float32)
    return config, env, hp, flat, obs


def test_defaults_build_no_carry_and_a_price_alone_keeps_the_torque():
    """Off by default; with a rate price and no filter the carried action's torque is the plain hybrid's and its
    second entry is s·(the residual)."""
    assert not hybrid.has_carry(hybrid.HybridConfig())
    config, env, hp, flat, obs = _setup(residual_rate_scale=4.0)
    act, scale = hybrid.make_carry_act(config, env)
    out = jax.jit(act)(flat, jnp.concatenate([obs, jnp.asarray([0.7])]), hp.env)  # jitted: one program, not op by op
    tau = jax.jit(hybrid.make_act(config, env))(flat, obs, hp.env)
    law = jax.jit(tuned.make_act(hybrid.law_config(config), env, clip=False))(flat[:hybrid.n_gains(config)], obs,
                                                                               hp.env)
    assert scale == 2.0
    np.testing.assert_allclose(out[:1], tau, rtol=1e-6)
    np.testing.assert_allclose(out[1:] / scale, tau - law, rtol=1e-5, atol=1e-6)


def test_filter_lags_the_residual_alone():
    """At 5 Hz the policy's residual part approaches the unfiltered residual as 1 - (1 - a)^n on a held
    observation; the law's part is there from the first step."""
    config, env, hp, flat, obs = _setup(residual_filter_hz=5.0)
    plain = _setup()[0]
    tau = float(hybrid.make_act(plain, env)(flat, obs, hp.env)[0])
    law = tuned.make_act(hybrid.law_config(plain), env, clip=False)(flat[:hybrid.n_gains(plain)], obs, hp.env)
    law = float(jnp.reshape(law, (-1,))[0])
    policy = hybrid.policy_from_saved(flat, config)
    carry, a = policy.init(hp.env), 1.0 - np.exp(-2 * np.pi * 5.0 * float(hp.env.dt))
    assert abs(tau - law) > 1e-3
    for n in range(1, 6):
        out, carry = policy.act(carry, obs, None, hp.env)
        np.testing.assert_allclose(float(jnp.squeeze(out)), law + (tau - law) * (1 - (1 - a) ** n), rtol=1e-5, atol=1e-6)


def test_carry_env_steps_the_torque_and_restarts_the_filter():
    """The wrapped env receives the first action entry; the observation carries the second over s; a reset
    (and an episode's end through ``step``) starts the filter at 0."""
    config, env, hp, _, _ = _setup(residual_filter_hz=5.0)
    wrapped = residual_filter.CarryEnv(env, 0.5)
    key = jax.random.PRNGKey(3)
    obs, state = jax.jit(wrapped.reset)(key, hp.env)  # jitted: one program each, not op by op
    obs0, state0 = jax.jit(env.reset)(key, hp.env)
    assert wrapped.obs_shape == (env.obs_shape[0] + 1,) and float(obs[-1]) == 0.0
    np.testing.assert_array_equal(obs[:-1], obs0)
    o1, s1, r1, *_ = jax.jit(wrapped.step_env)(key, state, jnp.asarray([1.5, 0.2]), hp.env)
    o2, s2, r2, *_ = jax.jit(env.step_env)(key, state0, jnp.asarray([1.5]), hp.env)
    np.testing.assert_array_equal(o1[:-1], o2)
    assert float(r1) == float(r2) and float(o1[-1]) == pytest.approx(0.4) and int(s1.time) == int(s2.time)
    last = state.replace(inner=state.inner.replace(time=jnp.asarray(hp.env.max_steps_in_episode - 1, jnp.int32)))
    o3, *_ = jax.jit(wrapped.step)(key, last, jnp.asarray([1.5, 0.2]), hp.env)
    assert float(o3[-1]) == 0.0


def test_the_loop_prices_the_residual_rate():
    """The loop's rate cost on the carried action is the total torque's plus c times the residual's."""
    tau, prev = jnp.asarray([[1.0, 3.0 * 0.2]]), jnp.asarray([[0.5, 3.0 * 0.1]])
    dt, beta = 0.02, 4e-5
    cost = objective.torque_rate_cost(tau, prev, dt, beta)
    np.testing.assert_allclose(cost, beta * ((0.5 / dt) ** 2 + 9.0 * (0.1 / dt) ** 2), rtol=1e-6)
    assert residual_filter.action_scale(9.0) == 3.0 and residual_filter.alpha(0.0, dt) == 1.0


def test_filtered_hybrid_refuses_export_and_bad_values():
    config, _, hp, flat, _ = _setup(residual_filter_hz=5.0)
    with pytest.raises(ValueError, match="residual_filter_hz"):
        hybrid.deploy_spec(flat, config, hp)
    with pytest.raises(ValueError, match="residual_filter_hz"):
        hybrid.HybridConfig(residual_filter_hz=-1.0).validate()


@pytest.mark.parametrize("flag", ["--residual-filter-hz=-1", "--residual-rate-scale=-2"])
def test_exo_benchmark_refuses_negative_lever_values(flag):
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "exo.py"
    out = subprocess.run([sys.executable, str(script), flag], capture_output=True, text=True)
    assert out.returncode == 2 and "must be >= 0" in out.stderr
