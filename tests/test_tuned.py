"""Classical laws tuned by gradient (agents.tuned, controllers.tuned_laws) and the suite's smoothness metrics."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax import agents
from elbow_jax.agents import objective, tuned
from elbow_jax.controllers import classical, tuned_laws
from elbow_jax.env import EnvParams, ElbowEnv
from elbow_jax.evaluation import rehab

TINY = dict(n_envs=8, unroll_steps=20, n_episodes=12, steps_per_episode=100, eval_every=4)


@pytest.fixture(scope="module")
def pid_run():
    agent = agents.get("pid")
    config = agent.config(**TINY)
    hp = agent.make_hparams(config)
    train, init, run = agent.make_train(config)
    programs = jax.jit(train), jax.jit(init), jax.jit(run, static_argnums=3)  # the chunked test reuses them
    ts, hist = programs[0](jax.random.PRNGKey(0), hp)
    return agent, config, hp, ts, jax.device_get(hist), programs


def test_registry_names_the_three_laws_and_validate_adds_the_integral():
    for law in tuned_laws.LAWS:
        config = agents.get(law).config()
        assert config.law == law and agents.get(law).module is tuned
        plain = agents.get(law).config(env_options=(("obs", "paper"),))
        assert ("integral_max_rad_s" in dict(plain.env_options)) == (law != "impedance")  # only laws with ki
    config = agents.get("pid").config(env_options=(("obs", "paper"),))
    assert dict(config.env_options) == {"obs": "paper", "integral_max_rad_s": tuned.INTEGRAL_MAX_RAD_S,
                                        "integral_band_rad": tuned.INTEGRAL_BAND_RAD}
    assert dict(agents.get("pid").config(env_options=(("delay_steps", 1),)).env_options)["obs"] == "rates"
    assert config.validate() == config
    with pytest.raises(ValueError, match="law must be one of"):
        tuned.TunedConfig(law="lqr").validate()


def test_the_pid_law_at_its_initial_gains_is_the_paper_pid():
    """On a constant target the reference feed-forward vanishes: the law is classical.pid (without its clamp)."""
    env = ElbowEnv(continuous=True, obs="rates", integral_max_rad_s=1.0)
    layout = tuned_laws.obs_layout(env)
    gains = dict(tuned_laws.INITIAL["pid"])
    ref = classical.pid_gains(5.0, math.pi / 4)
    np.testing.assert_allclose([gains["kp"], gains["ki"], gains["kd"]], ref, rtol=2e-3)
    theta, theta_dot, z = 0.5, 0.3, 0.02
    e = theta - math.pi / 4
    obs = jnp.array([theta, theta_dot, e, theta_dot, 0.0, 0.0, z], jnp.float32)
    want = 1.962 * math.sin(math.pi / 4) - gains["kp"] * e - gains["ki"] * z - gains["kd"] * theta_dot
    assert float(tuned_laws.torque("pid", gains, obs, layout)) == pytest.approx(want, rel=1e-5)


@pytest.mark.parametrize("law", tuned_laws.LAWS)
def test_linear_weights_reproduce_the_law_without_gravity(law):
    env = ElbowEnv(continuous=True, obs="rates", integral_max_rad_s=0.5)
    layout = tuned_laws.obs_layout(env)
    gains = {k: v * 1.3 for k, v in tuned_laws.INITIAL[law].items() if k != "mgl"}
    w, b = tuned_laws.linear_weights(law, gains, layout, env.obs_shape[0])
    obs = np.random.default_rng(0).normal(size=(16, env.obs_shape[0]))
    np.testing.assert_allclose(obs @ w + b, np.asarray(tuned_laws.torque(law, gains, jnp.asarray(obs), layout)),
                               rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="not linear"):
        tuned_laws.linear_weights(law, dict(tuned_laws.INITIAL[law]), layout, env.obs_shape[0])


def test_tuning_improves_the_greedy_return_with_finite_gradients(pid_run):
    _, config, _, ts, hist, _ = pid_run
    assert np.all(np.isfinite(hist["grad_norm"])) and np.all(np.isfinite(hist["loss"]))
    evals = hist["eval_return"][np.isfinite(hist["eval_return"])]
    assert len(evals) == 3 and evals[-1] > evals[0]
    assert float(ts.best.eval_return) >= evals[0]
    start = tuned_laws.initial_log_gains("pid", tuned.names(config))
    assert not np.allclose(np.asarray(ts.params), start)  # the gains moved


def test_the_saved_gains_are_the_trained_policy(pid_run):
    agent, config, hp, ts, _, _ = pid_run
    saved = agent.params_to_save(agent.select_params(ts), config)
    assert set(saved) == set(tuned.names(config))
    env = tuned.make_env(config)
    obs, state = env.reset(jax.random.PRNGKey(3), hp.env)
    obs = obs + jnp.arange(obs.shape[0]) * 0.05
    a = agent.policy(ts, config).act((), obs, state, hp.env)[0]
    b = agent.policy_from_saved(saved, config).act((), obs, state, hp.env)[0]
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)
    assert tuned.gains(saved, config)["kp"] == pytest.approx(math.exp(float(saved["kp"])))


@pytest.mark.slow
def test_chunked_runs_equal_one_long_run(pid_run):
    """The fixture's programs (the hparams are their argument): one long run against two chunks, with a rate cost."""
    agent, config, _, _, _, (train, init, run) = pid_run
    hp = agent.make_hparams(config, beta_rate=1e-4)
    key, half = jax.random.PRNGKey(1), config.n_episodes // 2
    full, h_full = train(key, hp)
    ts = init(key, hp)
    ts, h1 = run(ts, hp, 0, half)
    ts, h2 = run(ts, hp, half, half)
    np.testing.assert_allclose(np.asarray(ts.params), np.asarray(full.params), rtol=1e-5)
    np.testing.assert_allclose(np.concatenate([h1["loss"], h2["loss"]]), h_full["loss"], rtol=1e-5)
    assert np.all(np.asarray(h_full["rate_cost"]) > 0)


def test_the_linear_law_exports_as_itself():
    from elbow_jax.deploy.runtime import Controller

    config = tuned.TunedConfig(law="impedance", gravity=False, **TINY)
    hp = tuned.make_hparams(config)
    log_gains = jnp.asarray(tuned_laws.initial_log_gains("impedance", tuned.names(config))) + 0.1
    spec = tuned.deploy_spec(log_gains, config, hp)
    assert spec["head"]["kind"] == "clip" and spec["layers"] == [] and spec["feedforward"]["gravity"] is None
    assert spec["metadata"]["gains"]["stiffness"] == pytest.approx(64.0 * math.exp(0.1), rel=1e-6)
    ctl = Controller.from_spec(spec)
    env = tuned.make_env(config)
    pol = tuned.policy_from_saved(log_gains, config)
    obs = np.random.default_rng(1).uniform(-0.3, 0.3, size=(32, env.obs_shape[0])).astype(np.float32)
    _, state = env.reset(jax.random.PRNGKey(0), hp.env)
    want = np.stack([np.asarray(pol.act((), jnp.asarray(o), state, hp.env)[0]).reshape(-1) for o in obs])
    np.testing.assert_allclose(ctl.policy(obs).reshape(want.shape), want, rtol=1e-4, atol=1e-4)


# --------------------------------------------------------------------------- smoothness metrics (rehab)

def test_smoothness_metrics_on_hand_made_torques():
    dt = 0.02
    t = np.arange(300) * dt
    metrics = lambda tau: rehab.episode_metrics(jnp.zeros(301), jnp.asarray(tau, jnp.float32), dt)
    ten = metrics(2.0 * np.sin(2 * np.pi * 10.0 * t))
    assert float(ten["power_above_5hz"]) > 0.9
    const = metrics(np.full(300, 1.3))
    assert float(const["power_above_5hz"]) == 0.0 and float(const["peak_dtau_dt"]) == 0.0
    assert float(metrics(1.0 + np.sin(2 * np.pi * 1.0 * t))["power_above_5hz"]) < 1e-6
    mixed = metrics(np.sin(2 * np.pi * 1.0 * t) + np.sin(2 * np.pi * 10.0 * t))  # equal power at 1 and 10 Hz
    assert float(mixed["power_above_5hz"]) == pytest.approx(0.5, abs=0.01)
    step = np.where(t >= 1.0, 3.0, 0.0)
    m = metrics(step)
    assert float(m["peak_dtau_dt"]) == pytest.approx(3.0 / dt) and float(m["sum_abs_dtau"]) == pytest.approx(3.0)
    row = rehab.summarize("x", "paper", {k: np.asarray(v)[None] for k, v in m.items()})
    assert "power_above_5hz_median" in row and "peak_dtau_dt_p95" in row
    assert "τ power > 5 Hz" in rehab.format_table([row])


# --------------------------------------------------------------------------- the torque-rate lever (APG and tuned)

@pytest.mark.slow
def test_apg_rate_gradient_matches_central_differences_with_beta_rate(x64):
    """d(window cost with beta_rate > 0)/d params along a random direction against central differences (float64),
    through a delay and an actuator lag (the exo preset's smooth parts: its encoder rounds, which has no
    derivative); the rate term is not vacuous."""
    from elbow_jax.agents import apg, networks
    from elbow_jax.cli import task_flags

    options, changes = task_flags.env_options_from_flags(task="mixed", patients="0.3", obs="rates", delay_steps=1,
                                                         lag=0.043)
    cfg = apg.APGConfig(hidden=(8,), env_options=tuple(sorted(options.items())))
    env, net = apg.make_env(cfg), apg.make_actor(cfg)
    hp = apg.make_hparams(cfg, alpha=10.0, beta_rate=1e-3, **changes)
    flat = networks.init_flat(net, jax.random.PRNGKey(1), env.obs_shape[0]).astype(jnp.float64) * 30.0
    apply = networks.flat_apply(net, env.obs_shape[0])
    obs, state = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(jax.random.split(jax.random.PRNGKey(2), 5), hp.env)
    keys = jax.random.split(jax.random.PRNGKey(3), (10, 5))
    prev = jnp.full((5, 1), 0.3, jnp.float64)

    def cost(p, beta_rate):  # beta_rate an argument: one program for both gradients
        act = lambda o: apg.squash(apply(p, o), *env.torque_bounds(hp.env))
        return objective.rate_window_cost(env, act, obs, state, prev, keys, hp.env, 0.99, beta_rate)[0]

    v = jax.random.normal(jax.random.PRNGKey(4), flat.shape, jnp.float64)
    grad_of, cost_of = jax.jit(jax.grad(cost)), jax.jit(cost)
    grad = grad_of(flat, hp.beta_rate)
    eps = 1e-6
    fd = (cost_of(flat + eps * v, hp.beta_rate) - cost_of(flat - eps * v, hp.beta_rate)) / (2 * eps)
    np.testing.assert_allclose(float(jnp.vdot(grad, v)), float(fd), rtol=1e-5)
    g0 = grad_of(flat, 0.0)
    assert abs(float(jnp.vdot(grad - g0, v))) > 1e-3 * abs(float(jnp.vdot(grad, v)))  # the rate term matters


def test_rate_cost_by_hand_and_one_definition():
    """The window's rate cost is beta_rate·((τ_t - τ_{t-1})/dt)² of the commands played, from prev_tau (one
    definition, agents/objective.py, for APG's loop and so for every family it trains)."""
    from elbow_jax.agents import apg

    cfg = apg.APGConfig(hidden=(4,), n_envs=2)
    env, hp = apg.make_env(cfg), apg.make_hparams(cfg)
    obs, state = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(jax.random.split(jax.random.PRNGKey(0), 2), hp.env)
    keys = jax.random.split(jax.random.PRNGKey(1), (4, 2))
    beta, prev = 1e-3, jnp.array([[0.1], [0.0]])
    cost, (_, _, end_prev, reward, _, rate) = jax.jit(lambda o, s: objective.rate_window_cost(
        env, lambda _: jnp.full((2, 1), 0.5), o, s, prev, keys, hp.env, 1.0, beta))(obs, state)
    # a constant 0.5 N·m: the first step pays (0.5 - prev)²/dt², the rest 0; the cost adds it to the -reward
    want0 = beta * ((0.5 - np.array([0.1, 0.0])) / hp.env.dt) ** 2
    np.testing.assert_allclose(np.asarray(rate[0]), want0, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(rate[1:]), 0.0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(end_prev), 0.5, rtol=1e-6)
    np.testing.assert_allclose(float(cost), float(jnp.mean(rate - reward)), rtol=1e-6)
    got = float(objective.torque_rate_cost(jnp.array([[1.0]]), jnp.array([[0.9]]), 0.02, 4e-5)[0])
    assert got == pytest.approx(4e-5 * 25.0, rel=1e-5)  # the docstring's scaling example


@pytest.mark.slow
def test_beta_rate_lowers_the_torque_variation_of_a_tiny_apg_run():
    """Same seed and tiny config, beta_rate 0 vs 1e-3: the greedy episode's Σ|Δτ| falls (direction only)."""
    from elbow_jax.agents import apg
    from elbow_jax.env import evaluate

    cfg = apg.APGConfig(hidden=(16,), n_envs=8, unroll_steps=20, n_episodes=60, steps_per_episode=100,
                        eval_every=20)
    train = jax.jit(apg.make_train(cfg)[0])
    env_params = apg.make_hparams(cfg, lr=1e-2).env  # beta_rate is no env parameter: the same MDP for both runs
    torque = jax.jit(lambda ts: evaluate.rollout(apg.policy(ts, cfg, "final"), env_params, jax.random.PRNGKey(0))[
        "torque"])  # evaluate.evaluate's trajectory, one program for both runs
    out = {}
    for b in (0.0, 1e-3):
        hp = apg.make_hparams(cfg, lr=1e-2, beta_rate=b)
        ts, _ = train(jax.random.PRNGKey(0), hp)
        out[b] = float(np.sum(np.abs(np.diff(np.asarray(torque(ts)).reshape(-1)))))
    assert out[1e-3] < out[0.0], out
