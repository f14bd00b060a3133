"""benchmarks/compile_time.py: the table (cold CPU seconds split init + run, train.py's first and warm starts through
the program store, the targets judged on those starts), its one-line refusal of an unknown learner, and the exo
option set's rate price only for the learners that take it."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import compile_time  # noqa: E402


def _row(agent, warm_s=0.8, **extra):
    cold = {"lower_s": 1.0, "lower_cpu_s": 0.5, "compile_s": 9.0, "compile_cpu_s": 8.5, "init_compile_cpu_s": 3.46,
            "run_compile_cpu_s": 5.04, "optimized_hlo_instructions": 123, **extra}
    first = {"start_s": 12.0, "start_cpu_s": 11.0, "loaded": 0, "exported": 2, "notes": []}
    warm = {"start_s": warm_s, "start_cpu_s": 0.4, "loaded": 2, "exported": 0, "notes": []}
    return {"agent": agent, "variant": "rehab", "cold": cold, "first": first, "warm": warm}


def _result(rows):
    return {"machine": {"cpu": "X", "usable_cores": 2, "load_avg_1_5_15": [0.1, 0.1, 0.1]}, "load_at_end": [0.2],
            "versions": {"jax": "0"}, "argv": [], "rows": rows}


def test_table_gives_cold_first_and_warm_with_the_targets_on_train_pys_starts():
    slow = _row("dqn", warm_s=1.7, lower_s=7.0, compile_s=9.5)
    slow["first"] = {**slow["first"], "start_s": 16.5, "loaded": 1, "exported": 1, "notes": ["run: fell back"]}
    text = compile_time.render(_result([_row("apg"), slow]))
    assert ("| apg | rehab | 1.00 (0.50) | 9.00 (8.50: 3.5 + 5.0) | 10.00 (9.00) | 12.00 (11.00) | 0.80 (0.40) | "
            "yes | yes | 2 loaded, 0 exported | 123 |") in text
    assert ("| dqn | rehab | 7.00 (0.50) | 9.50 (8.50: 3.5 + 5.0) | 16.50 (9.00) | 16.50 (11.00) | 1.70 (0.40) | "
            "no (+1.5 s) | no (+0.7 s) | 2 loaded, 0 exported | 123 |") in text


def test_a_row_without_a_cold_process_or_a_warm_start_still_renders():
    no_cold = {**_row("apg"), "cold": None}
    no_warm = {**_row("sac"), "warm": None}
    refused = {**_row("ppo"), "first": {"error": "UsageError: --exo needs the elbow env"}}
    text = compile_time.render(_result([no_cold, no_warm, refused]))
    assert "| apg | rehab | - | - | - | 12.00 (11.00) | 0.80 (0.40) | yes | yes | 2 loaded, 0 exported | - |" in text
    assert "| sac | rehab | n/a: no first or warm start measured |" in text
    assert "| ppo | rehab | n/a: UsageError: --exo needs the elbow env |" in text


def test_exo_rate_price_only_where_the_learner_takes_it():
    assert "--beta-rate" not in compile_time.VARIANTS["exo"] and "apg" in compile_time.RATE_COST_LEARNERS
    assert "dqn" not in compile_time.RATE_COST_LEARNERS


def test_unknown_learner_exits_2(capsys):
    with pytest.raises(SystemExit) as exc:
        compile_time.parse(["--learners", "nope"])
    assert exc.value.code == 2 and len(capsys.readouterr().err.strip().splitlines()) == 1
