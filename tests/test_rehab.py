"""elbow_jax.evaluation.rehab: the suite's metrics on controllers with known error, outputs, CLI errors."""

import csv

import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax.cli import suite as suite_cli
from elbow_jax.env import evaluate
from elbow_jax.evaluation import rehab


def test_episode_metrics_on_hand_made_errors():
    t = np.arange(301) * 0.02
    err = np.where(t < 2.0, 1.0, 0.1 * np.sin(2 * np.pi * t))  # 201 window samples, 4 whole periods
    tau = np.where(np.arange(300) % 2 == 0, 1.0, -1.0)
    m = rehab.episode_metrics(jnp.asarray(err), jnp.asarray(tau), 0.02)
    assert float(m["rms_after_2s"]) == pytest.approx(0.1 * np.sqrt(100 / 201), rel=1e-5)  # Σ sin² = 100
    assert float(m["max_error"]) == pytest.approx(0.1 * np.sin(2 * np.pi * 0.24), rel=1e-5)  # not the 1 rad before 2 s
    assert bool(m["success"])
    assert float(m["sum_abs_dtau"]) == pytest.approx(2.0 * 299) and float(m["sum_abs_tau"]) == pytest.approx(300)
    m = rehab.episode_metrics(jnp.asarray(err + 0.07), jnp.asarray(tau), 0.02)
    assert float(m["max_error"]) == pytest.approx(0.07 + 0.1 * np.sin(2 * np.pi * 0.24), rel=1e-5)
    assert bool(m["success"])  # 0.1698 <= 0.175
    assert not bool(rehab.episode_metrics(jnp.asarray(err + 0.08), jnp.asarray(tau), 0.02)["success"])


@pytest.mark.slow
def test_suite_rows_for_controllers_with_known_error(tmp_path):
    # Zero torque from rest at θ = 0 keeps the arm hanging: e = -π/4 for every patient.
    zero = evaluate.stateless(lambda obs, state, params: jnp.zeros(()))
    hold = evaluate.stateless(lambda obs, state, params: jnp.ones(()))  # 1 N·m throughout
    details = {}
    rows = rehab.suite({"zero": rehab.fixed(zero), "hold": rehab.fixed(hold)}, n_patients=16,
                       families=("paper",), builtins=("computed_torque_true", "oracle"), n_oracle=2,
                       oracle_iter=25, details=details, keep=2)
    by = {r["controller"]: r for r in rows}
    assert set(by) == {"zero", "hold", "computed_torque_true", "oracle"}
    z = by["zero"]
    assert z["n"] == 16 and z["success_rate"] == 0.0 and z["sum_abs_tau_median"] == 0.0
    assert z["rms_after_2s_median"] == pytest.approx(np.pi / 4, rel=1e-6)
    assert z["max_error_p95"] == pytest.approx(np.pi / 4, rel=1e-6)
    assert by["hold"]["sum_abs_tau_median"] == pytest.approx(300.0) and by["hold"]["sum_abs_dtau_p95"] == 0.0
    # The true-model computed torque tracks π/4 on every patient; the oracle (2 episodes) succeeds too.
    assert by["computed_torque_true"]["success_rate"] == 1.0
    assert by["computed_torque_true"]["rms_after_2s_p95"] < 1e-3
    assert by["oracle"]["n"] == 2 and by["oracle"]["rms_after_2s_median"] < 0.05
    # Every patient differs: the zero-torque rows are equal but torque-tracking ones spread.
    m, traj = details[("computed_torque_true", "paper")]
    assert traj["theta"].shape == (2, 301) and np.ptp(m["sum_abs_tau"]) > 10
    paths = rehab.write_outputs(tmp_path, rows, details, "meta line")
    with open(paths["csv"]) as f:
        got = list(csv.DictReader(f))
    assert [r["controller"] for r in got] == [r["controller"] for r in rows]
    assert "meta line" in paths["md"].read_text() and "| paper | zero | 16 |" in paths["md"].read_text()
    assert (tmp_path / "rehab_box.png").stat().st_size > 1000
    assert (tmp_path / "rehab_tracking_paper.png").stat().st_size > 1000


@pytest.mark.slow
def test_families_draw_what_they_say():
    params, states = rehab.draw_episodes("steps", 64, rehab.EnvParams(), rehab.patients.uniform(0.3))
    theta_d = np.asarray(states.task.start)
    assert np.all((theta_d >= 0.1) & (theta_d <= 2.2)) and np.all(np.asarray(states.task.seg_t0_s) > 6.0)
    inertia = np.asarray(states.patient.physics.inertia)
    assert inertia.min() >= 0.7 - 1e-6 and inertia.max() <= 1.3 + 1e-6 and np.ptp(inertia) > 0.3
    with pytest.raises(ValueError, match="family"):
        rehab.family_distribution("walking")


@pytest.mark.parametrize("argv, needle", [
    (["--patients", "0"], "--patients"), (["--patients", "x"], "--patients"),
    (["--population", "abc"], "--patients"), (["--population", "0"], "--population"),
    (["--run", "/nonexistent/run"], "does not exist"),
])
def test_cli_bad_input_is_one_line_and_exit_2(argv, needle, capsys, tmp_path):
    assert suite_cli.main(argv + ["--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and needle in err and err.startswith("rehab:")
