"""Sweeps: grid expansion, one compile, equality with separate train calls, devices, resume, bad flags, stats."""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from scipy import stats as sps

from elbow_jax.env import evaluate
from elbow_jax.evaluation import stats
from elbow_jax.cli import sweep
from elbow_jax.agents.dqn import DQNConfig, greedy_policy, make_hparams, make_train

REPO = Path(__file__).resolve().parents[1]

# Tiny but learning: 4 episodes x 40 steps, learning from transition 32 on.
CFG = DQNConfig(hidden=(16, 16), buffer_size=256, batch_size=16, n_episodes=4, steps_per_episode=40,
                learning_starts=32, target_update_period=20)
GRID = {"alpha": (1.0, 10.0), "n_actions": (3, 5)}
SEEDS, BATCH, CHUNK = 2, 4, 2  # 8 runs in 2 batches of 4, each in 2 chunks of 2 episodes
CLI_TINY = ["--episodes", "4", "--steps", "40", "--buffer-size", "256", "--batch-size", "16",
            "--learning-starts", "32", "--target-update", "20", "--hidden", "16,16", "--chunk", "2"]


@pytest.fixture(scope="module")
def swept():
    """The 8-run sweep of GRID in memory, with a compile count of this call."""
    sweep._programs.cache_clear()  # count this sweep's compiles, not a memo from another test
    spec = sweep.SweepSpec(GRID, SEEDS, CFG, CHUNK)
    chunks = []
    with sweep.CompileCounter() as counter:
        result = sweep.run_sweep(spec, batch_size=BATCH, progress=False, log=lambda m: None,
                                 on_chunk=lambda b, c: chunks.append((b, c)))
    return result, counter, chunks


# ---------------------------------------------------------------------------------------- grid

def test_grid_expansion_is_the_cartesian_product_times_seeds():
    runs = sweep.expand_grid({"alpha": [1, 10], "n_actions": [3, 5, 7], "double_dqn": [0, 1]}, 3)
    assert len(runs) == 2 * 3 * 2 * 3
    assert [r["run"] for r in runs] == list(range(len(runs)))
    combos = {(r["alpha"], r["n_actions"], r["double_dqn"], r["seed"]) for r in runs}
    assert combos == {(a, n, d, s) for a in (1.0, 10.0) for n in (3, 5, 7) for d in (False, True) for s in range(3)}
    for r in runs:  # run = point * seeds + seed; the last setting varies fastest
        assert r["run"] == r["point"] * 3 + r["seed"]
    assert [(r["alpha"], r["n_actions"], r["double_dqn"]) for r in runs[:9:3]] == [
        (1.0, 3, False), (1.0, 3, True), (1.0, 5, False)]
    defaults = sweep.default_settings()
    assert all(r["beta"] == defaults["beta"] and r["lr"] == defaults["lr"] for r in runs)
    assert isinstance(runs[0]["n_actions"], int) and isinstance(runs[0]["double_dqn"], bool)
    assert sweep.varied_settings({"alpha": [1, 10], "n_actions": [3, 5, 7], "beta": [0.1]}) == ["n_actions", "alpha"]


@pytest.mark.parametrize("grid, message", [({"alpha": []}, "empty"), ({"alpha": [1, 1]}, "repeated"),
                                           ({"kappa": [1]}, "unknown")])
def test_bad_grids_raise(grid, message):
    with pytest.raises(ValueError, match=message):
        sweep.expand_grid(grid, 1)


def test_stacked_hparams_hold_each_runs_settings():
    spec = sweep.SweepSpec({"alpha": (1.0, 10.0), "n_actions": (3, 7)}, 2, CFG).resolved()
    assert spec.config.max_actions == 7 and spec.chunk == 1
    runs = sweep.expand_grid(spec.grid, 2)
    hp = sweep.stack_hparams(spec.config, runs)
    np.testing.assert_array_equal(hp.env.alpha, [r["alpha"] for r in runs])
    np.testing.assert_array_equal(hp.env.n_actions, [r["n_actions"] for r in runs])
    assert hp.env.n_actions.dtype == np.int32 and hp.env.alpha.dtype == np.float32
    assert hp.env.max_actions == 7
    np.testing.assert_allclose(hp.env.reference.theta, np.pi / 4, rtol=1e-7)


def test_batch_plan_and_memory_estimate():
    mem = sweep.memory_per_run(CFG)
    assert mem["replay"] == 256 * 9 * 4
    n_par = 3 * 16 + 16 + 16 * 16 + 16 + 16 * 11 + 11
    assert sweep.n_params(CFG) == n_par
    # online, target, Adam's two moments and the best parameters, float32; plus env state, key, scalars
    assert 5 * 4 * n_par <= mem["networks"] < 5 * 4 * n_par + 1024
    assert sweep.plan_batches(16, 2, 100, None, None) == 16
    assert sweep.plan_batches(16, 2, 100, 100 * 5, None) == 4  # 5 fit: 4 batches of 4, not 5+5+5+1
    assert sweep.plan_batches(10, 1, 100, None, 4) == 4  # 3 batches: 4, 4, 2 (padded to 4)
    assert sweep.padded_size(3, 2) == 4 and sweep.padded_size(4, 2) == 4
    assert sweep.default_chunk(300) == 30 and sweep.default_chunk(7) == 1 and sweep.default_chunk(50) == 5


# ---------------------------------------------------------------------------------------- the sweep

@pytest.mark.slow
def test_mixed_n_actions_grid_compiles_the_training_chunk_once(swept):
    result, counter, chunks = swept
    assert sorted({r["n_actions"] for r in result.rows}) == [3, 5]
    assert chunks == [(0, 0), (0, 1), (1, 0), (1, 1)]  # 4 calls: 2 batches x 2 chunks
    assert result.lowerings == 1
    assert counter.lowerings("sweep_chunk") == 1 and counter.compilations("sweep_chunk") == 1
    assert counter.lowerings("sweep_evaluate") == 1 and counter.lowerings("jit(init)") == 1


@pytest.mark.slow
def test_each_run_equals_a_separate_train_call(swept):
    result, _, _ = swept
    config = result.spec.config
    train = jax.jit(make_train(config)[0])
    for row in (result.rows[0], result.rows[3], result.rows[6]):  # both n_actions, both alphas, both seeds
        hp = make_hparams(config, **{k: row[k] for k in sweep.SETTINGS})
        state, hist = train(jax.random.PRNGKey(row["seed"]), hp)
        i = row["run"]
        np.testing.assert_allclose(result.q_params[i], np.asarray(state.q_params), rtol=1e-5, atol=1e-6)
        for k in sweep.HISTORY_KEYS:
            np.testing.assert_allclose(result.histories[k][i], np.asarray(hist[k]), rtol=1e-5, atol=1e-6)
        m = evaluate.evaluate(greedy_policy(state.q_params, config), hp.env, gamma=float(hp.gamma))[1]
        for col, name in (("mste", "mste"), ("sum_abs_tau", "sum_abs_tau"), ("greedy_return", "episode_return")):
            np.testing.assert_allclose(row[col], float(m[name]), rtol=1e-5)
        assert row["final_return"] == pytest.approx(float(hist["episode_return"][-1]), rel=1e-5)
    # the learning happened: parameters moved away from their initial values
    init = make_train(config)[1](jax.random.PRNGKey(0), make_hparams(config, alpha=1.0, n_actions=3))  # eager: no compile
    assert np.max(np.abs(result.q_params[0] - np.asarray(init.q_params))) > 1e-3


@pytest.mark.slow
def test_rehabilitation_flags_reach_every_run_and_the_folder(tmp_path, capsys):
    """``--task/--patients/--obs/--integral`` go into Config.env_options and every run's EnvParams; a run equals the
    same run trained on its own, and ``--resume`` refuses them (they come from the folder)."""
    from elbow_jax.cli import task_flags

    out = tmp_path / "rehab"
    flags = ["--task", "mixed", "--patients", "0.3", "--obs", "preview", "--integral", "0.02:0.05"]
    assert sweep.main(["--alpha", "1,10", "--seeds", "1", *flags, *CLI_TINY, "--no-progress", "--no-figures",
                       "--out", str(out)]) == 0
    spec = sweep.SweepSpec.from_json(json.loads((out / "config.json").read_text())["spec"])
    options, changes = task_flags.env_options_from_flags(task="mixed", patients="0.3", obs="preview",
                                                         integral="0.02:0.05")
    assert dict(spec.config.env_options) == options and dict(spec.task)["obs"] == "preview"
    hp = sweep.point_hparams(spec.config, spec.runs()[1], "dqn", spec.task)
    assert hp.env.population is not None and hp.env.task is not None and float(hp.env.alpha) == 10.0
    _, hist = jax.jit(make_train(spec.config)[0])(jax.random.PRNGKey(0), hp)
    row = sweep.read_csv(out / "results.csv")[1]
    assert row["final_return"] == pytest.approx(float(hist["episode_return"][-1]), rel=1e-5)
    capsys.readouterr()
    assert sweep.main(["--resume", str(out), "--obs", "paper"]) == 2
    assert "do not pass --obs" in capsys.readouterr().err


def _resume_argv(out):
    return ["--alpha", "1,10", "--n-actions", "3,5", "--seeds", "2", "--max-batch", "4", *CLI_TINY,
            "--no-progress", "--no-figures", "--out", str(out)]


@pytest.mark.slow
def test_resume_after_interruption_gives_the_uninterrupted_results(swept, tmp_path, monkeypatch, capsys):
    result, _, _ = swept
    out = tmp_path / "sweep"
    real_run = sweep.run_sweep
    seen = []

    def interrupt_in_batch_1(b, c):  # Ctrl-C after the first chunk of the second batch
        seen.append((b, c))
        if (b, c) == (1, 0):
            raise KeyboardInterrupt

    monkeypatch.setattr(sweep, "run_sweep", lambda *a, **k: real_run(*a, **k, on_chunk=interrupt_in_batch_1))
    assert sweep.main(_resume_argv(out)) == 130
    assert json.loads((out / "config.json").read_text())["status"] == "running"
    assert (out / "batches" / "batch_0000.npz").is_file() and not (out / "batches" / "batch_0001.npz").exists()
    with np.load(out / "checkpoints" / "batch_0001.npz") as ck:
        assert int(ck["episodes_done"]) == 2
    with open(out / "results.csv") as f:
        assert [int(r["run"]) for r in csv.DictReader(f)] == [0, 1, 2, 3]

    seen.clear()
    monkeypatch.setattr(sweep, "run_sweep", lambda *a, **k: real_run(*a, **k, on_chunk=lambda b, c: seen.append((b, c))))
    capsys.readouterr()
    assert sweep.main(["--resume", str(out), "--no-progress", "--no-figures"]) == 0
    assert seen == [(1, 1)]  # only the missing chunk was trained
    assert "best:" in capsys.readouterr().out
    rows = sweep.read_csv(out / "results.csv")
    assert [r["run"] for r in rows] == list(range(8))
    for row, ref in zip(rows, result.rows):
        for m in sweep.METRICS:
            if math.isnan(ref[m]):
                assert math.isnan(row[m])
            else:
                assert row[m] == pytest.approx(ref[m], rel=1e-5, abs=1e-7), m
    assert json.loads((out / "config.json").read_text())["status"] == "complete"
    assert not (out / "checkpoints").exists()
    summary = sweep.read_csv(out / "summary.csv")
    assert len(summary) == 4 and all(s["n_seeds"] == 2 for s in summary)


# ---------------------------------------------------------------------------------------- devices

@pytest.mark.slow
def test_two_cpu_devices_give_the_results_of_one(tmp_path, capsys):
    """The command in a process with 2 host devices against ``main`` here on one; 3 runs, so 2 devices pad to 4."""
    argv = ["--alpha", "1,10,100", "--n-actions", "4", "--seeds", "1", *CLI_TINY, "--no-progress"]
    env = {**os.environ, "JAX_PLATFORMS": "cpu",  # the session's XLA flags (conftest) and compilation cache
           "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2".strip()}
    proc = subprocess.Popen([sys.executable, "-m", "elbow_jax.cli.sweep", *argv, "--out", str(tmp_path / "d2")],
                            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert sweep.main([*argv, "--devices", "1", "--out", str(tmp_path / "d1")]) == 0
    finally:
        outputs = {2: proc.communicate(timeout=600)}
    outputs[1] = (capsys.readouterr().out, "")
    assert proc.returncode == 0, outputs[2][1][-2000:]
    for n in (1, 2):
        assert "best: alpha=" in outputs[n][0]
    cfg = {n: json.loads((tmp_path / f"d{n}" / "config.json").read_text()) for n in (1, 2)}
    assert len(cfg[1]["devices"]) == 1 and len(cfg[2]["devices"]) == 2
    assert cfg[1]["padded_size"] == 3 and cfg[2]["padded_size"] == 4
    assert cfg[1]["chunk_lowerings"] == 1 and cfg[2]["chunk_lowerings"] == 1
    rows = {n: sweep.read_csv(tmp_path / f"d{n}" / "results.csv") for n in (1, 2)}
    assert len(rows[1]) == len(rows[2]) == 3
    for a, b in zip(rows[1], rows[2]):
        for m in sweep.METRICS:
            assert (math.isnan(a[m]) and math.isnan(b[m])) or a[m] == pytest.approx(b[m], rel=1e-5, abs=1e-7), m
    with np.load(tmp_path / "d1" / "params.npz") as p1, np.load(tmp_path / "d2" / "params.npz") as p2:
        assert p1["q_params"].shape[0] == 3
        np.testing.assert_allclose(p1["q_params"], p2["q_params"], rtol=1e-5, atol=1e-6)
    for name in ("mste_heatmap.png", "tradeoff.png", "learning_curves.png", "summary.csv", "histories.npz"):
        assert (tmp_path / "d2" / name).stat().st_size > 0


# ---------------------------------------------------------------------------------------- bad flags

@pytest.mark.parametrize("argv, needle", [
    (["--alpha", "a,1"], "'a' is not a number"),
    (["--n-actions", "1"], ">= 2"),
    (["--n-actions", "2.5"], "not an integer"),
    (["--seeds", "0"], "--seeds"),
    (["--alpha", ""], "empty value"),
    (["--lr", "1e-3,,1e-2"], "empty value"),
    (["--double-dqn", "2"], "not 0 or 1"),
    (["--gamma", "1.5"], "gamma"),
    (["--bogus", "3"], "unrecognized arguments"),
    (["--episodes", "10", "--chunk", "3"], "chunk"),
    (["--resume", "/nonexistent/sweep"], "no sweep there"),
    (["--task", "nope"], "--task must be one of"),
    (["--obs", "preview:x"], "--obs"),
    (["--agent", "sac", "--n-actions", "3"], "unrecognized arguments"),
])
def test_bad_flags_exit_2_with_one_line_and_write_nothing(argv, needle, tmp_path, capsys):
    out = tmp_path / "never"
    assert sweep.main([*argv, "--out", str(out)] if "--resume" not in argv else argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
    assert not out.exists()


def test_out_folder_that_holds_files_is_refused(tmp_path, capsys):
    (tmp_path / "keep.txt").write_text("x")
    assert sweep.main(["--out", str(tmp_path)]) == 2
    assert "--resume" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.txt"]


# ---------------------------------------------------------------------------------------- stats

def test_statistics_match_scipy():
    rng = np.random.default_rng(0)
    for df in (1, 2, 7, 30, 31, 45, 200):
        assert stats.t_quantile_975(df) == pytest.approx(sps.t.ppf(0.975, df), abs=2e-6)
    for n in (1, 2, 3, 4, 5, 8, 13):
        x = rng.normal(size=n)
        assert stats.iqm(x) == pytest.approx(sps.trim_mean(x, 0.25))
        s = stats.summarize(np.append(x, np.nan))
        assert s["n"] == n and s["mean"] == pytest.approx(np.mean(x))
        if n > 1:
            lo, hi = sps.t.interval(0.95, n - 1, loc=np.mean(x), scale=sps.sem(x))
            assert s["ci95"] == pytest.approx((hi - lo) / 2, rel=1e-5)
            assert s["std"] == pytest.approx(np.std(x, ddof=1))
    assert stats.summarize([np.nan])["n"] == 0


def test_pareto_front_against_brute_force():
    rng = np.random.default_rng(1)
    a, b = rng.integers(0, 5, 40).astype(float), rng.integers(0, 5, 40).astype(float)
    a[3] = np.nan
    front = stats.pareto_front(a, b)
    for i in range(40):
        dominated = any(a[j] <= a[i] and b[j] <= b[i] and (a[j] < a[i] or b[j] < b[i]) for j in range(40) if j != i)
        assert front[i] == (not np.isnan(a[i]) and not dominated)
    assert front.any()


def test_summary_and_best_point():
    rows = [{"point": p, "seed": s, **sweep.default_settings(), "alpha": float(p), "mste": m, "steady_state_mse": 0.0,
             "settling_time_s": t, "sum_abs_tau": 1.0, "overshoot_rad": 0.0, "greedy_return": -m, "final_return": -m}
            for p, s, m, t in [(0, 0, 0.3, 1.0), (0, 1, 0.5, np.nan), (1, 0, 0.2, 2.0), (1, 1, 0.2, 3.0)]]
    summary = sweep.summarize(rows)
    assert summary[0]["mste_mean"] == pytest.approx(0.4) and summary[0]["settled"] == 1
    assert summary[0]["settling_time_s_mean"] == 1.0 and math.isnan(summary[0]["settling_time_s_std"])
    assert summary[0]["mste_ci95"] == pytest.approx(12.706205 * np.std([0.3, 0.5], ddof=1) / np.sqrt(2))
    assert sweep.best_point(summary)["point"] == 1
    table = sweep.format_table(summary, ["alpha"])
    assert table.splitlines()[-1].startswith("best: alpha=1:")


def test_only_the_leaves_the_grid_varies_are_batched():
    spec = sweep.SweepSpec({"alpha": (1.0, 10.0), "n_actions": (3, 5)}, 2, CFG).resolved()
    split = sweep.grid_split(spec)
    assert split.names() == [".env.n_actions", ".env.alpha"]
    hp = sweep.stack_hparams(spec.config, spec.runs())
    assert [x.shape for x in split.batched(hp)] == [(8,), (8,)]
    one = split.merge([np.int32(5), np.float32(10.0)])
    assert one.double_dqn == np.False_ and one.env.alpha == 10.0 and one.env.n_actions == 5 and one.lr == np.float32(1e-3)
    # a flag the grid does not vary is a constant (a real branch), one it varies is batched
    assert sweep.grid_split(sweep.SweepSpec({"double_dqn": (0, 1)}, 1, CFG).resolved()).names() == [".double_dqn"]
    assert sweep.grid_split(sweep.SweepSpec({}, 3, CFG).resolved()).names() == []
    assert split == sweep.grid_split(spec) and hash(split) == hash(sweep.grid_split(spec))
