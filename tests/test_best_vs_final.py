"""benchmarks/best_vs_final.py: its flags, its verdict, and its suite metric equal to rehab.suite's."""

import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import best_vs_final as bvf  # noqa: E402


@pytest.mark.parametrize("argv", [["--learners", "nope"], ["--seeds", "0"], ["--suite-patients", "0"],
                                  ["--episodes", "0"], ["--learners", ","], ["--bogus"]])
def test_bad_flags_exit_2_in_one_line(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        bvf.parse(argv)
    assert exc.value.code == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_bad_train_flags_exit_2_in_one_line(capsys):
    with pytest.raises(SystemExit) as exc:
        bvf.check_train_flags("--eval-episodes x")
    assert exc.value.code == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    bvf.check_train_flags("--eval-episodes 64")


def test_quick_and_defaults():
    args = bvf.parse(["--quick"])
    assert args.learner_list == ("apg", "pid") and args.seed_list == (0, 1) and args.suite_patients == 16
    assert bvf.parse([]).seed_list == (0, 1, 2, 3, 4)


def test_verdict_needs_best_at_most_final_on_every_family():
    row = {"median_rms": {"best": {"a": [1.0, 2.0, 3.0], "b": [1.0, 1.0, 1.0]},
                          "final": {"a": [2.0, 2.0, 1.0], "b": [1.0, 1.0, 1.0]}}}
    met, cells = bvf.verdict(row)
    assert met and cells["a"] == (2.0, 2.0, 2) and cells["b"] == (1.0, 1.0, 3)
    row["median_rms"]["final"]["b"] = [0.5, 0.9, 2.0]
    assert not bvf.verdict(row)[0]


@pytest.mark.slow
def test_suite_rms_is_the_suites_rms_after_2s():
    """A fixed classical policy through suite_rms gives rehab.suite's medians (to float32 rounding: another program)."""
    import elbow_jax.controllers as ctl
    import elbow_jax.controllers.residual as residual
    from elbow_jax.env import EnvParams
    from elbow_jax.evaluation import rehab

    base = EnvParams()
    pid = ctl.saturated(residual.classical("pid", base.physics))
    learner = SimpleNamespace(policy=lambda ts, config, which: pid)
    config = SimpleNamespace(max_actions=11, env_options=())
    out = bvf.suite_rms(learner, config, base, [np.zeros(1), np.ones(1)], 4, ("paper",))
    row = rehab.suite({"pid": rehab.fixed(pid)}, 4, base=rehab.suite_base(base), families=("paper",),
                      builtins=())[0]
    for which in ("best", "final"):
        assert out[which]["paper"].shape == (2, 4)
        np.testing.assert_allclose(np.median(out[which]["paper"], axis=1), row["rms_after_2s_median"], rtol=1e-4)
