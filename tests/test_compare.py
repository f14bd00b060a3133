"""The comparison library and the `elbow-jax compare` command."""

import csv
import os
import re
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax.agents import runs
from elbow_jax.evaluation import studies
from elbow_jax.cli import compare as compare_cli
from elbow_jax.evaluation import compare
from elbow_jax.env import evaluate
from elbow_jax import controllers as ctl
from elbow_jax.dynamics import ElbowParams
from elbow_jax.env import EnvParams


def _stub_dqn():
    """A stand-in for the trained DQN: a quantized PD, so the CLI tests need no training."""
    return ctl.quantized(ctl.pid(ctl.PIDGains(30.0, 0.0, 8.0)))


@pytest.mark.slow
def test_compare_rows_match_evaluate_and_format_table():
    params = EnvParams()
    policies = {"pd": _stub_dqn(), "lqr": ctl.quantized(ctl.lqr(params))}
    rows = compare.compare(policies, params)
    assert [r["controller"] for r in rows] == ["pd", "lqr"]
    _, direct = jax.jit(lambda: evaluate.evaluate(policies["lqr"], params))()
    for key in ("mste", "steady_state_mse", "settling_time", "overshoot", "sum_abs_tau", "discounted_return"):
        assert rows[1][key] == pytest.approx(float(direct[key]), rel=1e-6)
    table = compare.format_table(rows).splitlines()
    cells = [c.strip() for c in re.split(r"(?<!\\)\|", table[0])[1:-1]]  # "\|" is an escaped pipe
    assert len(table) == 4 and cells == ["controller"] + [h for _, h in compare.TABLE_COLUMNS]
    assert table[2].startswith("| pd |")


def test_sample_patients_stay_within_the_spread():
    nominal = ElbowParams()
    pats = studies.sample_patients(jax.random.PRNGKey(3), nominal, 500, 0.3)
    for name in ("inertia", "damping", "mass", "length"):
        ratio = np.asarray(getattr(pats, name)) / getattr(nominal, name)
        assert ratio.shape == (500,) and ratio.min() >= 0.7 and ratio.max() <= 1.3
        assert ratio.min() < 0.75 and ratio.max() > 1.25  # actually spread
    assert np.all(np.asarray(pats.gravity) == nominal.gravity)


@pytest.mark.slow
def test_robustness_rows_and_disturbance_rejection():
    params = EnvParams()
    policies = {"pid": ctl.pid(), "lqr": ctl.lqr(params)}
    rows, samples = studies.robustness(policies, params, jax.random.PRNGKey(0), n_patients=8)
    assert len(rows) == 6
    by = {(r["controller"], r["scenario"]): r for r in rows}
    nominal = by["lqr", "nominal + disturbance"]
    assert nominal["mste_median"] == nominal["mste_p95"]
    # LQR has no integral: a 1 N·m step leaves an offset; PID's integral removes it
    assert by["pid", "nominal + disturbance"]["tail_mse_median"] < 0.1 * nominal["tail_mse_median"]
    assert samples["patients"]["pid"]["mste"].shape == (8,)
    # the nominal + disturbance entry equals a plain rollout with the same disturbance
    dist = studies.Disturbance()
    traj = jax.jit(lambda: evaluate.rollout(policies["lqr"], params, jax.random.split(jax.random.PRNGKey(0))[1],
                                            disturbance=dist))()
    assert nominal["mste_median"] == pytest.approx(float(jnp.mean(traj["error"][1:] ** 2)), rel=1e-5)


def test_crossing_interpolates_in_log_log():
    xs, ys = [1.0, 10.0, 100.0], [1.0, 0.1, 0.01]  # y = 1/x
    assert studies._crossing(xs, ys, 0.02) == pytest.approx(50.0, rel=1e-9)
    assert np.isnan(studies._crossing(xs, ys, 1e-4))


@pytest.mark.slow
def test_cli_writes_every_file(tmp_path, monkeypatch, capsys):
    calls = []
    monkeypatch.setattr(compare_cli, "train_dqn", lambda *a, **k: calls.append(a) or (_stub_dqn(), EnvParams()))
    out = tmp_path / "cmp"
    assert compare_cli.main(["--quick", "--patients", "4", "--out", str(out)]) == 0
    assert calls, "without --run the DQN is trained"
    for name in ("comparison.csv", "comparison.md", "robustness.csv", "robustness.md", "tracking.png",
                 "robustness.png"):
        assert (out / name).stat().st_size > 0, name
    assert not [p for p in os.listdir(out) if p.endswith(".tmp") or ".tmp." in p]
    with open(out / "comparison.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(r["controller"] for r in rows) == compare.CONTROLLERS
    with open(out / "robustness.csv") as fh:
        assert len(list(csv.DictReader(fh))) == 3 * len(compare.CONTROLLERS)
    assert "DQN gap to the exact optimum" in capsys.readouterr().out


def _fake_run(stub, run_params, name="dqn", discrete=True):
    from types import SimpleNamespace

    from elbow_jax import io
    from elbow_jax.agents import runs

    agent = SimpleNamespace(name=name, DISCRETE=discrete, module=SimpleNamespace(),
                            policy_from_saved=lambda params, config: stub)
    return runs.Run(agent, None, SimpleNamespace(gamma=0.95, env=run_params), {}, "best", {}, "0")


def test_cli_uses_the_run_folder_policy(tmp_path, monkeypatch):
    from elbow_jax import io

    stub, run_params = _stub_dqn(), EnvParams(n_actions=7)
    seen = []
    monkeypatch.setattr(runs, "load_run", lambda d, which: seen.append((d, which)) or _fake_run(stub, run_params, "sac",
                                                                                               False))
    monkeypatch.setattr(compare_cli, "train_dqn", lambda *a, **k: pytest.fail("must not train with --run"))
    args = compare_cli.build_parser().parse_args(["--run", str(tmp_path), "--gamma", "0.9"])
    assert compare_cli._load_learner(args, print) == ("sac", stub, run_params, False)
    assert seen == [(str(tmp_path), "best")] and args.gamma == 0.9
    args = compare_cli.build_parser().parse_args(["--run", str(tmp_path), "--which", "final"])
    compare_cli._load_learner(args, print)
    assert seen[-1] == (str(tmp_path), "final") and args.gamma == 0.95  # the run's γ


@pytest.mark.parametrize("argv", [
    ["--grid", "abc"], ["--gamma", "1.5"], ["--patients", "0"], ["--bogus"], ["--spread", "1.2"],
    ["--run", "/nonexistent/run"], ["--grid-study", "51,x"], ["--disturbance-kind", "ramp"],
])
def test_bad_flags_exit_2_with_one_line(argv, tmp_path, capsys):
    out = tmp_path / "never"
    assert compare_cli.main([*argv, "--out", str(out)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("compare: error:"), lines
    assert not out.exists()


@pytest.mark.slow
def test_module_exit_status_is_2_on_bad_input(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "elbow_jax.cli.compare", "--episodes", "-3", "--out", str(tmp_path / "x")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr


def test_bad_run_folder_exits_2(tmp_path, monkeypatch, capsys):
    from elbow_jax import io

    def load_run(run_dir, which):
        raise FileNotFoundError(f"{run_dir}/config.json not found")

    monkeypatch.setattr(runs, "load_run", load_run)
    assert compare_cli.main(["--run", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "config.json" in err[0]
    assert not (tmp_path / "o").exists()
