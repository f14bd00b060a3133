"""benchmarks/exo_quick.py's start grid: each row of ``--print-pick-batch`` keeps its own start pair's config and
hp (before, every row read the last pair's)."""

import sys
import types
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import exo_quick  # noqa: E402


def _pair(prefix, start):
    """What exo.train_learner logs for one pair: the reference, the pair's config and hp, a row per seed."""
    return {"pick_ref": np.zeros((2, 3)), "config": {"start": start}, "hp": {"hp_of": start},
            0: np.full(2, start), 1: np.full(2, start + 0.01)}, (lambda key: prefix + f"s{key}")


def test_each_row_keeps_its_own_pairs_config_and_hp(monkeypatch):
    log = {}
    for prefix, start in (("b0.3_kd=b_", 0.3), ("b0.5_kd=b_", 0.5)):
        one, label = _pair(prefix, start)
        exo_quick.log_pick_params(log, one, label)
    assert list(log) == ["pick_ref", "b0.3_kd=b_s0", "b0.3_kd=b_s1", "b0.5_kd=b_s0", "b0.5_kd=b_s1"]
    assert [row[1]["start"] for key, row in log.items() if key != "pick_ref"] == [0.3, 0.3, 0.5, 0.5]
    assert [row[2]["hp_of"] for key, row in log.items() if key != "pick_ref"] == [0.3, 0.3, 0.5, 0.5]
    np.testing.assert_array_equal(log["b0.5_kd=b_s1"][0], np.full(2, 0.51))

    seen = []

    def reference_terms(config, flat, hp):  # the pick's terms as a function of the row's own start
        seen.append((config["start"], hp["hp_of"]))
        return np.full((2, 3), np.log(config["start"]))

    import elbow_jax.agents as agents

    monkeypatch.setattr(agents, "get", lambda name: types.SimpleNamespace(reference_terms=reference_terms))
    lines = exo_quick.pick_batch_lines(types.SimpleNamespace(learners=["pid_mlp"]), log)
    assert seen == [(0.3, 0.3), (0.3, 0.3), (0.5, 0.5), (0.5, 0.5)]
    assert lines[1].startswith("b0.3_kd=b_s0 pick batch: rms x 0.300 0.300 0.300 | hf x 0.300")
    assert lines[4].startswith("b0.5_kd=b_s1 pick batch: rms x 0.500")
