"""APG: its gradient against finite differences through the env, determinism, vmap, chunking, learning, export, CLI."""

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax.agents import runs
from elbow_jax.cli import task_flags
from elbow_jax import agents, deploy, io
from elbow_jax.env import evaluate
from elbow_jax.env import tasks
from elbow_jax.agents import apg, networks, objective
from _train_cli import run_train

ROOT = Path(__file__).resolve().parents[1]

CFG = apg.APGConfig(hidden=(16, 16), n_envs=4, unroll_steps=10, n_episodes=6, steps_per_episode=25, eval_every=2)
HP = apg.make_hparams(CFG, lr=1e-2)
TRAIN, INIT, RUN = apg.make_train(CFG)
INIT_JIT, RUN_JIT = jax.jit(INIT), jax.jit(RUN, static_argnums=3)


def TRAIN_JIT(key, hp):
    """``train`` as train.py and the sweeps run it: ``init`` and ``run`` compiled apart (chunks of the same ``run``
    equal it bit for bit; the fused ``train`` may round differently, and is the vmap test's)."""
    return RUN_JIT(INIT_JIT(key, hp), hp, 0, CFG.n_episodes)


def test_config_and_hparams_validation_name_the_field():
    with pytest.raises(ValueError, match="unroll_steps"):
        apg.APGConfig(unroll_steps=0).validate()
    with pytest.raises(ValueError, match="activation"):
        apg.APGConfig(activation="gelu").validate()
    with pytest.raises(ValueError, match="max_grad_norm"):
        apg.make_hparams(CFG, max_grad_norm=0.0)
    with pytest.raises(ValueError, match="gamma"):
        apg.make_hparams(CFG, gamma=1.0)
    assert agents.get("apg").module is apg and not apg.DISCRETE


# --------------------------------------------------------------------------- the gradient through the env

@pytest.mark.slow
def test_window_gradient_matches_central_differences_through_tasks_patients_and_integral(x64):
    """d cost / d params along a random direction, by reverse mode through 12 env steps (drawn movements,
    drawn patients, the rates and integral observations) against central differences, in float64."""
    options, changes = task_flags.env_options_from_flags(task="mixed", patients="0.3", obs="rates", integral="0.05")
    cfg = apg.APGConfig(hidden=(8,), env_options=tuple(sorted(options.items())))
    env = apg.make_env(cfg)
    net = apg.make_actor(cfg)
    hp = apg.make_hparams(cfg, alpha=10.0, alpha_abs=1.0, **changes)
    # the set-up jitted: eagerly its float64 ops compile one by one (~190 tiny programs, a third of the test)
    flat = jax.jit(lambda k: networks.init_flat(net, k, env.obs_shape[0]).astype(jnp.float64))(jax.random.PRNGKey(1))
    flat = flat * 30.0  # away from zero torque, still inside ±5 N·m for most steps
    apply = networks.flat_apply(net, env.obs_shape[0])
    keys = jax.random.split(jax.random.PRNGKey(2), 6)
    obs, state = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(keys, hp.env)
    step_keys = jax.random.split(jax.random.PRNGKey(3), (12, 6))

    def cost(p):
        act = lambda o: apg.squash(apply(p, o), *env.torque_bounds(hp.env))
        return objective.window_cost(env, act, obs, state, step_keys, hp.env)[0]

    v = jax.random.normal(jax.random.PRNGKey(4), flat.shape, jnp.float64)
    grad = jax.jit(jax.grad(cost))(flat)
    eps = 1e-6
    fd = (jax.jit(cost)(flat + eps * v) - jax.jit(cost)(flat - eps * v)) / (2 * eps)
    assert abs(float(jnp.vdot(grad, v))) > 1e-3  # the check is not vacuous
    np.testing.assert_allclose(float(jnp.vdot(grad, v)), float(fd), rtol=1e-5)


@pytest.mark.slow
def test_window_cost_is_the_mean_negated_reward_of_the_steps_played():
    env = apg.make_env(CFG)
    # jitted, each with its arguments closed over: eagerly their ops compile one by one (~90 tiny programs)
    obs, state = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(jax.random.split(jax.random.PRNGKey(0), 3), HP.env)
    keys = jax.random.split(jax.random.PRNGKey(1), (7, 3))
    window = lambda *gamma: jax.jit(lambda: objective.window_cost(env, lambda o: jnp.full((3, 1), 2.0), obs, state,
                                                                  keys, HP.env, *gamma))()
    cost, (_, end, reward, err2) = window()
    # constant 2 N·m from rest towards π/4: reward by hand from the env's own error
    traj, _ = jax.jit(lambda: evaluate.evaluate(evaluate.stateless(lambda o, s, p: 2.0),
                                                HP.env.replace(max_steps_in_episode=7)))()
    np.testing.assert_allclose(np.asarray(reward[:, 0]), np.asarray(traj["reward"]), rtol=1e-6)
    np.testing.assert_allclose(float(cost), -float(jnp.mean(reward)), rtol=1e-6)  # γ = 1: the plain mean
    w = 0.9 ** np.arange(7)
    disc = window(0.9)[0]
    np.testing.assert_allclose(float(disc), -np.sum(w * np.asarray(reward).mean(1)) / w.sum(), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(err2[:, 1]), np.asarray(traj["error"][1:]) ** 2, rtol=1e-5, atol=1e-9)  # after each step
    np.testing.assert_array_equal(np.asarray(end.time), [7, 7, 7])


# --------------------------------------------------------------------------- determinism, vmap, chunking

@pytest.fixture(scope="module")
def trained():
    return TRAIN_JIT(jax.random.PRNGKey(0), HP)


@pytest.mark.slow
def test_history_has_one_row_per_iteration_and_evaluates_on_the_cadence(trained):
    state, hist = trained
    for k in ("episode_return", "mste", "eval_mste", "eval_return", "loss", "grad_norm", "lr"):
        assert hist[k].shape == (CFG.n_episodes,)
    evaluated = ~np.isnan(np.asarray(hist["eval_mste"]))
    np.testing.assert_array_equal(np.where(evaluated)[0], [1, 3, 5])
    np.testing.assert_allclose(np.asarray(hist["lr"]), 1e-2 * (1 - np.arange(6) / 6), rtol=1e-5)
    assert float(state.best.eval_return) == np.nanmax(np.asarray(hist["eval_return"]))
    np.testing.assert_array_equal(np.asarray(state.env_state.time), [10, 16, 22, 3])  # leads 0, 6, 12, 18, then 60 steps mod 25


@pytest.mark.slow
def test_same_seed_same_run_and_chunked_run_equals_one_shot(trained):
    again = TRAIN_JIT(jax.random.PRNGKey(0), HP)
    np.testing.assert_array_equal(np.asarray(again[0].params), np.asarray(trained[0].params))
    run = RUN_JIT
    state = INIT_JIT(jax.random.PRNGKey(0), HP)
    state, h1 = run(state, HP, 0, 3)
    state, h2 = run(state, HP, 3, 3)
    ref_state, ref_hist = trained
    np.testing.assert_array_equal(np.asarray(state.params), np.asarray(ref_state.params))
    np.testing.assert_array_equal(np.asarray(state.best.params), np.asarray(ref_state.best.params))
    for k in ref_hist:
        np.testing.assert_array_equal(np.concatenate([h1[k], h2[k]]), np.asarray(ref_hist[k]))


@pytest.mark.slow
def test_vmap_over_two_seeds_and_two_learning_rates_equals_separate_runs():
    hps = [apg.make_hparams(CFG, lr=lr) for lr in (1e-2, 3e-3) for _ in range(2)]
    keys = jnp.stack([jax.random.PRNGKey(s) for _ in range(2) for s in (0, 1)])
    vstate, vhist = jax.jit(jax.vmap(TRAIN))(keys, jax.tree.map(lambda *x: jnp.stack(x), *hps))
    for i, hp in enumerate(hps):
        state, hist = TRAIN_JIT(keys[i], hp)
        np.testing.assert_allclose(np.asarray(vstate.params[i]), np.asarray(state.params), rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(np.asarray(vhist["loss"][i]), np.asarray(hist["loss"]), rtol=1e-4, atol=1e-7)
    assert not np.allclose(np.asarray(vstate.params[0]), np.asarray(vstate.params[1]))
    assert not np.allclose(np.asarray(vstate.params[0]), np.asarray(vstate.params[2]))


# --------------------------------------------------------------------------- learning and the saved policy

@pytest.mark.slow
def test_learns_the_paper_step_close_to_the_optimum():
    """The paper MDP (π/4 from rest, 300 steps): 16 envs x 50-step windows x 150 iterations. The optimum is
    0.03442 rad² and zero torque gives (π/4)² = 0.617 rad²."""
    cfg = apg.APGConfig(hidden=(32, 32), n_envs=16, unroll_steps=50, n_episodes=150, eval_every=50)
    hp = apg.make_hparams(cfg, lr=1e-2)
    state, hist = jax.jit(apg.make_train(cfg)[0])(jax.random.PRNGKey(0), hp)
    _, m = evaluate.evaluate(apg.policy(state, cfg, "final"), hp.env)
    assert float(m["mste"]) < 0.037, float(m["mste"])
    assert float(hist["loss"][-10:].mean()) < 0.5 * float(hist["loss"][:10].mean())


@pytest.mark.slow
def test_saved_policy_and_deploy_spec_act_like_the_trained_policy(trained):
    state, _ = trained
    tree = apg.params_to_save(apg.select_params(state, "best"), CFG)
    pol_a, pol_b = apg.policy(state, CFG, "best"), apg.policy_from_saved(jax.tree.map(np.asarray, tree), CFG)
    obs = jax.random.uniform(jax.random.PRNGKey(3), (100, 3), minval=-2.0, maxval=2.0)
    env_state = apg.make_env(CFG).reset(jax.random.PRNGKey(0), HP.env)[1]
    ta = np.asarray(jax.vmap(lambda o: pol_a.act((), o, env_state, HP.env)[0])(obs))
    tb = np.asarray(jax.vmap(lambda o: pol_b.act((), o, env_state, HP.env)[0])(obs))
    np.testing.assert_array_equal(ta, tb)
    assert np.all(np.abs(ta) <= 5.0) and len(np.unique(np.round(ta, 5))) > 50  # a continuous torque
    ctl = deploy.Controller(apg.deploy_spec(tree, CFG, HP))
    tc = np.array([ctl(np.asarray(o)) for o in np.asarray(obs)]).reshape(-1)
    np.testing.assert_allclose(tc, ta.reshape(-1), atol=1e-5)


# --------------------------------------------------------------------------- through train.py

@pytest.mark.slow
def test_train_py_trains_a_population_controller_resumes_to_the_same_run_and_loads(tmp_path, capsys, monkeypatch):
    """In process (tests/_train_cli.py): the three runs share one traced program. The end-of-run held-out suite (the
    next test checks it) on 2 patients per family instead of 200, as tests/test_readme.py runs the README's
    rehabilitation chain: the same env options and sizes, so the suite's classical rows are the same compiled
    programs (persistent-cache hits for whichever test runs second)."""
    from elbow_jax.cli import run_report

    monkeypatch.setattr(run_report, "SUITE_PATIENTS", 2)
    tiny = ["--agent", "apg", "--episodes", "6", "--steps", "30", "--hidden", "16", "--n-envs", "4",
            "--unroll-steps", "10", "--chunk-episodes", "2", "--eval-every", "2", "--seed", "3", "--no-compare",
            "--no-plots", "--task", "mixed", "--patients", "0.3", "--obs", "rates", "--integral", "0.02:0.05",
            "--alpha-abs", "10"]
    full, stopped = tmp_path / "full", tmp_path / "stopped"
    for args in ([*tiny, "--out", str(full)], [*tiny, "--out", str(stopped), "--stop-after", "2"],
                 ["--resume", str(stopped), "--no-plots"]):
        status, _, stderr = run_train(args)
        assert status == 0, stderr[-2000:]
    for name in (io.PARAMS_FILE, io.BEST_PARAMS_FILE, io.HISTORY_FILE):
        assert (full / name).read_bytes() == (stopped / name).read_bytes(), name
    ma, mb = (json.loads((d / io.METRICS_FILE).read_text()) for d in (full, stopped))
    assert ma["mste"] == mb["mste"] and ma["episode_return"] == mb["episode_return"]
    assert json.loads((full / io.CONFIG_FILE).read_text())["learner"] == "apg"
    run = runs.load_run(full)
    assert run.agent.name == "apg" and run.config.env_options
    from elbow_jax.cli import train as train_cli

    assert train_cli.main([*tiny[:-2], "--alpha-abs", "-1", "--out", str(tmp_path / "bad")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--alpha-abs" in err[0], err
    assert not (tmp_path / "bad").exists()


@pytest.mark.slow
def test_a_population_run_ends_with_the_held_out_suite(tmp_path, monkeypatch, capsys):
    """What train.py prints after a run over movements or patients: the suite on the run's own population."""
    from elbow_jax.evaluation import rehab
    from elbow_jax.cli import run_report

    real = rehab.suite
    monkeypatch.setattr(rehab, "suite", lambda *a, **k: real(*a, **k, families=("steps", "paper"), builtins=("pid",)))
    options, changes = task_flags.env_options_from_flags(task="mixed", patients="0.2", obs="rates")
    cfg = apg.APGConfig(hidden=(8,), env_options=tuple(sorted(options.items())))
    hp = apg.make_hparams(cfg, **changes)
    policy = apg.policy_from_saved(networks.init_flat(apg.make_actor(cfg), jax.random.PRNGKey(0), 6), cfg)
    monkeypatch.setattr(run_report, "SUITE_PATIENTS", 3)
    run_report.print_rehab_suite(tmp_path, "apg", policy, hp.env, apg.make_env(cfg))
    text = capsys.readouterr().out
    assert "held-out rehabilitation suite, 3 patients per family" in text
    table = (tmp_path / "rehab" / "rehab.md").read_text()
    for row in ("| steps | apg | 3 |", "| paper | pid | 3 |", "| paper | apg | 3 |"):
        assert row in table, row
