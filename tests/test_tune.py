"""benchmarks/tune.py without training: its flags, its grid of static alternatives and its scoring."""

import sys
import types
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import _common  # noqa: E402
import tune  # noqa: E402


def _status(argv):
    try:
        return tune.main(argv)
    except SystemExit as exc:  # the argparse errors of OneLineParser
        return exc.code


@pytest.mark.parametrize("argv", [["--agent", "td3", "--bogus", "1"], ["--agent", "nope"],
                                  ["--agent", "td3", "--out", "x"], ["--agent", "td3", "--lr-actor", "abc"],
                                  ["--agent", "td3", "--tolerance", "2"], ["--agent", "td3", "--seeds", "0"]])
def test_bad_flags_exit_2(argv, capsys):
    assert _status(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error" in err[0]


def test_static_alternatives_expand_to_one_argv_each():
    variants = tune.static_variants("td3", ["--critic-layernorm", "0,1", "--hidden", "64,64/32", "--tau", "0.005,0.01"])
    assert len(variants) == 4
    assert ["--critic-layernorm=1", "--hidden=32", "--tau=0.005,0.01"] in variants
    specs = [tune._spec("td3", v, quick=True)[0] for v in variants]
    assert {(s.config.critic_layernorm, s.config.hidden) for s in specs} == {
        (False, (64, 64)), (True, (64, 64)), (False, (32,)), (True, (32,))}
    assert all(s.seeds == 2 and s.config.n_episodes == 20 for s in specs)
    assert tune._spec("td3", [], quick=False)[0].seeds == 5
    sac = tune._spec("sac", *tune.static_variants("sac", ["--target-entropy=-3,-6"]), quick=True)[0]
    assert sac.grid["target_entropy"] == (-3.0, -6.0)


def test_reach_and_keep_needs_every_later_evaluation():
    assert _common.reach_and_keep([0, 1, 2, 3], [5.0, 1.0, 3.0, 1.0], 2.0) == 3
    assert _common.reach_and_keep([0, 1, 2], [1.0, 1.0, 1.0], 2.0) == 0
    assert _common.reach_and_keep([0, 1], [1.0, 3.0], 2.0) is None


def test_score_counts_seeds_per_setting():
    spec = tune._spec("td3", ["--lr-actor", "1e-3,3e-4", "--seeds", "2", "--episodes", "4", "--eval-every", "2"],
                      quick=False)[0]
    nan = np.nan
    ev = np.array([[nan, 1.5, nan, 1.01],   # setting 0 seed 0: reached at the last evaluation, kept
                   [nan, 1.0, nan, 1.05],   # setting 0 seed 1: not within 2 % at the end
                   [nan, 1.0, nan, 1.0],    # setting 1 seed 0: from the first evaluation
                   [nan, 1.0, nan, 1.0]])
    rows = [{"run": i, "point": i // 2, "seed": i % 2, "best_mste": 1.0} for i in range(4)]
    result = types.SimpleNamespace(histories={"eval_mste": ev}, rows=rows)
    from elbow_jax.cli.sweep.grid import grid_points

    # the yardstick of both settings' (equal) env, 1 rad², without a trajopt solve
    cache = {("continuous", repr(tune.env_of(spec, p))): 1.0 for p in grid_points(spec.grid, "td3", spec.config)}
    scored = tune.score_sweep(spec, result, 0.02, cache, quick=False)
    assert [s["reached"] for s in scored] == [1, 2]
    assert scored[0]["reach_episode"] == [3, None] and scored[1]["reach_episode"] == [1, 1]
    assert scored[0]["median_final_mste"] == pytest.approx(1.03)
    table = tune.render(scored, 0.02)
    assert table.splitlines()[2].startswith("| lr_actor=0.0003") and "2/2" in table
