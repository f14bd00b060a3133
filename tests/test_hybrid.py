"""The hybrid learner (agents.hybrid, ``pid_mlp``): the tuned law plus a zero-initialized MLP residual."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax import agents
from elbow_jax.agents import apg, hybrid, objective, tuned
from elbow_jax.controllers import tuned_laws

TINY = dict(hidden=(8,), n_envs=4, unroll_steps=10, n_episodes=4, steps_per_episode=60, eval_every=2)


def _batch(config, hp, n=6):
    env = hybrid.make_env(config)
    obs, state = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(jax.random.split(jax.random.PRNGKey(3), n), hp.env)
    return env, obs + 0.1 * jax.random.normal(jax.random.PRNGKey(4), obs.shape), state


def test_registry_and_config():
    agent = agents.get("pid_mlp")
    assert agent.module is hybrid and issubclass(agent.HParams, apg.HParams)
    config = agent.config(env_options=(("obs", "paper"),))
    assert dict(config.env_options)["integral_max_rad_s"] == tuned.INTEGRAL_MAX_RAD_S  # the law's ki needs it
    assert hybrid.law_config(config).law == "pid"
    with pytest.raises(ValueError, match="law must be one of"):
        hybrid.HybridConfig(law="lqr").validate()
    with pytest.raises(ValueError, match="hidden"):
        hybrid.HybridConfig(hidden=()).validate()


def test_zero_init_is_the_law():
    """At initialization (any key) the hybrid's torque is the tuned law's at its initial gains, to the bit."""
    config = hybrid.HybridConfig(**TINY).validate()
    hp = hybrid.make_hparams(config)
    env, obs, _ = _batch(config, hp)
    flat = hybrid.initial_params(config, jax.random.PRNGKey(7), env)
    law = tuned.make_act(hybrid.law_config(config), env)
    start = jnp.asarray(tuned_laws.initial_log_gains("pid", tuned.names(hybrid.law_config(config))))
    want = law(start, obs, hp.env)
    got = hybrid.make_act(config, env)(flat, obs, hp.env)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    assert np.any(np.asarray(flat[hybrid.n_gains(config):]) != 0)  # the hidden layers are not zero


@pytest.mark.slow
def test_gradient_reaches_both_parts():
    """From a nonzero residual head the window cost's gradient is nonzero on the log-gains and on every layer."""
    config = hybrid.HybridConfig(**TINY).validate()
    hp = hybrid.make_hparams(config, alpha=10.0, theta_desired=0.05)  # a small step: the motor does not saturate
    env, obs, state = _batch(config, hp, 4)
    flat = hybrid.initial_params(config, jax.random.PRNGKey(1), env)
    k = hybrid.n_gains(config)
    flat = flat.at[k:].add(0.05 * jax.random.normal(jax.random.PRNGKey(2), flat[k:].shape))
    act = hybrid.make_act(config, env)
    keys = jax.random.split(jax.random.PRNGKey(5), (10, 4))
    prev = jnp.zeros((4, 1))
    cost = lambda p: objective.rate_window_cost(env, lambda o: act(p, o, hp.env), obs, state, prev, keys, hp.env)[0]
    grad = jax.grad(cost)(flat)
    assert np.all(np.isfinite(np.asarray(grad)))
    assert np.any(np.asarray(grad[:k]) != 0)
    net = hybrid.params_to_save(grad, config)["net"]["params"]
    for name, layer in net.items():
        assert np.any(np.asarray(layer["kernel"]) != 0), name


@pytest.mark.slow
def test_tiny_run_saves_and_reloads_its_policy():
    agent = agents.get("pid_mlp")
    config = agent.config(**TINY)
    hp = agent.make_hparams(config)
    ts, hist = jax.jit(agent.make_train(config)[0])(jax.random.PRNGKey(0), hp)
    assert np.all(np.isfinite(np.asarray(hist["loss"])))
    saved = agent.params_to_save(agent.select_params(ts), config)
    assert set(saved["log_gains"]) == set(tuned.names(hybrid.law_config(config)))
    env, obs, state = _batch(config, hp, 1)
    a = agent.policy(ts, config).act((), obs[0], state, hp.env)[0]
    b = agent.policy_from_saved(saved, config).act((), obs[0], state, hp.env)[0]
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)
    assert hybrid.gains(saved, config)["kp"] == pytest.approx(float(np.exp(saved["log_gains"]["kp"])), rel=1e-6)


@pytest.mark.parametrize("argv, needle", [(["--law", "lqr"], "law"), (["--hidden", "8,x"], "--hidden"),
                                          (["--lr", "0"], "lr"), (["--buffer-size", "64"], "--buffer-size")])
def test_bad_flags_exit_2_with_one_line(argv, needle, tmp_path, capsys):
    from elbow_jax.cli import train as train_cli

    out = tmp_path / "run"
    status = train_cli.main(["--agent", "pid_mlp", *argv, "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1 and err[0].startswith("train.py: error:") and needle in err[0], err
    assert not out.exists()


@pytest.mark.slow
def test_train_py_run_folder_round_trip(tmp_path):
    """``train.py --agent pid_mlp --exo`` (in process) writes a run folder whose policy loads back and exports as
    itself."""
    from _train_cli import run_train
    from elbow_jax.agents import runs
    from elbow_jax.env import evaluate

    out = tmp_path / "hyb"
    status, _, stderr = run_train(["--agent", "pid_mlp", "--exo", "--hidden", "8", "--episodes", "4", "--steps", "40",
                                   "--n-envs", "4", "--unroll-steps", "10", "--eval-every", "2", "--chunk-episodes",
                                   "2", "--no-plots", "--no-compare", "--out", str(out)])
    assert status == 0, stderr[-2000:]
    run = runs.load_run(out)
    assert run.agent.name == "pid_mlp" and dict(run.config.env_options)["obs"] == "rates"
    assert dict(run.config.env_options)["delay_steps"] == 1
    policy, params = runs.load_policy(out)
    traj, _ = jax.jit(lambda k: evaluate.evaluate(policy, params, k))(jax.random.PRNGKey(0))
    assert np.all(np.isfinite(np.asarray(traj["torque"])))
    try:
        spec = run.agent.deploy_spec(run.params, run.config, run.hparams)
    except ValueError as exc:  # an export format without the feedforward term: a clear refusal
        assert "feedforward" in str(exc) or "not linear" in str(exc)
        return
    from elbow_jax.deploy.runtime import Controller

    env = hybrid.make_env(run.config)
    obs, state = env.reset(jax.random.PRNGKey(1), params)
    obs = np.asarray(obs)[None] + np.linspace(-0.05, 0.05, obs.shape[0], dtype=np.float32)
    want = np.asarray(policy.act((), jnp.asarray(obs[0]), state, params)[0]).reshape(-1)
    np.testing.assert_allclose(Controller.from_spec(spec).policy(obs).reshape(-1), want, rtol=1e-4, atol=1e-4)
