"""The exo suite (evaluation.exo_suite, elbow-jax suite --exo): tiny sizes; every row through the same device, tuned
rows present, paper-tuned rows named so, bad flags exit 2 with one line."""

from __future__ import annotations

import numpy as np
import pytest

from elbow_jax.cli import suite as suite_cli
from elbow_jax.cli import tuned_rows
from elbow_jax.evaluation import exo_suite, rehab


@pytest.mark.slow
def test_rows_see_the_device_and_tuned_rows_appear():
    params = exo_suite.exo_params(spread=0.2)
    extra, envs, info = tuned_rows.trained_rows(params.replace(task=rehab.family_distribution("paper")), 1,
                                                iterations=2, laws=("pid",))
    assert info["pid_tuned"]["gains"]["kp"] > 0
    rows, margin_rows = exo_suite.run(extra, envs, n_patients=3, families=("paper",),
                                      builtins=("pid", "computed_torque_true"), n_oracle=0)
    names = [r["controller"] for r in rows]
    assert names == ["pid_tuned", "pid_paper", "computed_torque_true"] and margin_rows == []
    ideal = rehab.suite({}, 3, families=("paper",), builtins=("pid",), n_oracle=0)
    exo_pid = next(r for r in rows if r["controller"] == "pid_paper")
    # the same paper PID, the same patients' seed family: the device (delay, lag, encoder, friction) changes it
    assert exo_pid["rms_after_2s_median"] != pytest.approx(ideal[0]["rms_after_2s_median"], rel=1e-3)
    assert all(np.isfinite(r["sum_abs_dtau_median"]) and "power_above_5hz_median" in r for r in rows)


@pytest.mark.parametrize("argv, needle", [
    (["--exo-spread", "0.1"], "--exo-spread needs --exo"),
    (["--exo", "--exo-spread", "1.5"], "--exo-spread must be in [0, 1)"),
    (["--exo", "maybe"], "--exo must be on or off"),
    (["--margins"], "--margins needs --exo"),
    (["--tuned-iters", "0"], "--tuned-iters must be an integer >= 1"),
    (["--families", "walking"], "--families must be among"),
    (["--tuned", "x", "--no-tuned"], "contradict"),
    (["--bogus"], "unrecognized arguments"),
])
def test_bad_flags_exit_2_with_one_line(argv, needle, capsys, tmp_path):
    assert suite_cli.main(argv + ["--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and needle in err and err.startswith("rehab:")
    assert not any(tmp_path.iterdir())
