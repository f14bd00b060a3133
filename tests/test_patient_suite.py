"""The patient suite (issue 21, item 6): metrics by hand, every controller on the same episodes, outputs, and
``compare --suite patient``'s bad flags."""

import os

import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax.cli import compare
from elbow_jax.cli import patient_suite as cli
from elbow_jax.controllers import assist
from elbow_jax.env.human_exo import HumanExoParams
from elbow_jax.evaluation import patient_suite as ps


def test_episode_metrics_by_hand():
    infos = {"error": jnp.asarray([0.1, -0.1, 0.1, -0.1]), "interaction_nm": jnp.asarray([1.0, -3.0, 0.0, 2.0]),
             "device_power_w": jnp.asarray([2.0, -1.0, 2.0, 0.0]), "muscle_power_w": jnp.asarray([0.0, 4.0, -2.0, 0.0]),
             "activation": jnp.full((4, 6), 0.5)}
    m = {k: float(v) for k, v in ps.episode_metrics(infos, 0.5).items()}
    np.testing.assert_allclose(m["tracking_rms_rad"], 0.1, rtol=1e-6)
    assert m["peak_interaction_nm"] == 3.0
    np.testing.assert_allclose(m["rms_interaction_nm"], np.sqrt(14 / 4), rtol=1e-6)
    np.testing.assert_allclose(m["device_work_j"], 2.0, rtol=1e-6)
    np.testing.assert_allclose(m["muscle_effort_s"], 4 * 6 * 0.25 * 0.5, rtol=1e-6)
    np.testing.assert_allclose(m["patient_share"], 2.0 / 4.0, rtol=1e-6)
    np.testing.assert_allclose(m["max_error_rad"], 0.1, rtol=1e-6)
    assert m["in_band"] == 0.0  # 0.1 rad > 0.05 rad


def test_in_band_counts_an_episode_whose_worst_error_is_inside_the_band():
    base = {"interaction_nm": jnp.zeros(3), "device_power_w": jnp.zeros(3), "muscle_power_w": jnp.zeros(3),
            "activation": jnp.zeros((3, 6))}
    inside = ps.episode_metrics({**base, "error": jnp.asarray([0.01, -0.05, 0.02])}, 0.01)
    outside = ps.episode_metrics({**base, "error": jnp.asarray([0.01, -0.0501, 0.02])}, 0.01)
    assert float(inside["in_band"]) == 1.0 and float(outside["in_band"]) == 0.0
    assert float(ps.episode_metrics({**base, "error": jnp.asarray([0.08, 0.0, 0.0])}, 0.01, band_rad=0.1)["in_band"]) == 1.0
    rows = [{"controller": "c", "mas": 0.0, "strength": 1.0, "intent": "passive",
             **{k: float(v) for k, v in m.items()}} for m in (inside, outside, inside, inside)]
    assert ps.summary(rows)[0]["in_band"] == 0.75  # the fraction of episodes in band


def test_the_grid_covers_every_grade_strength_and_intent():
    grid = ps.cells()
    assert len(grid) == 4 * 2 * 3
    params = ps.cell_params(HumanExoParams(), 2.0, 0.5, "conflicting")
    assert params.population.mas_low == params.population.mas_high == 2.0
    assert params.population.intent_offset_low_rad == ps.CONFLICT_OFFSET_RAD


@pytest.mark.slow
def test_run_plays_the_same_episodes_for_a_controller_under_two_names(tmp_path):
    """Every name on the same keys: the one impedance under two names (one program) gives the same episodes."""
    base = HumanExoParams(max_steps_in_episode=15)
    impedance = assist.impedance()
    policies = {"impedance": impedance, "same": impedance, "aan": assist.assist_as_needed()}
    rows, episodes = ps.run(policies, base, n_per_cell=1)
    assert len(rows) == 3 * len(ps.cells())
    for metric in ps.METRICS:
        np.testing.assert_array_equal(episodes["impedance"][metric], episodes["same"][metric])
    assert not np.array_equal(episodes["impedance"]["device_work_j"], episodes["aan"]["device_work_j"])
    traces = ps.example({"impedance": policies["impedance"]}, base)
    paths = ps.write_outputs(tmp_path, rows, episodes, traces, float(base.dt), "test")
    assert all(os.path.getsize(p) > 0 for p in paths.values())
    assert "| impedance |" in (tmp_path / "patient_suite.md").read_text()


@pytest.mark.parametrize("argv", [["--patients", "0"], ["--tune-iters", "-1"], ["--run", "/nonexistent/dir"],
                                  ["--horizon", "x"], ["--tune-reward", "fun"]])
def test_bad_flags_exit_2_with_one_line(argv, capsys):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("elbow-jax compare --suite patient:")


def test_compare_offers_the_patient_suite():
    action = next(a for a in compare.build_parser()._actions if a.dest == "suite")
    assert "patient" in action.choices


def test_a_folder_that_is_no_run_exits_2_before_any_tuning(tmp_path, capsys):
    assert compare.main(["--suite", "patient", "--run", str(tmp_path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot load a policy" in err[0]
