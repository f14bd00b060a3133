"""benchmarks/compile_time.py: the table's CPU seconds, init + run split and targets, its one-line refusal of an
unknown learner, and the exo option set's rate price only for the learners that take it."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import compile_time  # noqa: E402


def _row(agent, **extra):
    cold = {"lower_s": 1.0, "compile_s": 9.0, "compile_cpu_s": 8.5, "optimized_hlo_instructions": 123, **extra}
    return {"agent": agent, "variant": "rehab", "cold": cold, "warm": {"lower_s": 1.0, "compile_s": 0.5}}


def test_table_gives_cpu_seconds_init_and_run_and_the_targets():
    res = {"machine": {"cpu": "X", "usable_cores": 2, "load_avg_1_5_15": [0.1, 0.1, 0.1]}, "load_at_end": [0.2],
           "versions": {"jax": "0"}, "argv": [],
           "rows": [_row("apg", lower_cpu_s=0.5, init_compile_cpu_s=3.46, run_compile_cpu_s=5.04),
                    _row("dqn", lower_s=7.0, compile_s=9.5)]}
    text = compile_time.render(res)
    assert ("| apg | rehab | 1.00 (0.50) | 9.00 (8.50: 3.5 + 5.0) | 10.00 (9.00) | ? | 1.00 | 0.50 | 1.50 | ? | "
            "yes | no (+0.5 s) | 123 |") in text
    assert "| dqn | rehab | 7.00 | 9.50 (8.50: ?) | 16.50 | ? | 1.00 | 0.50 | 1.50 | ? | no (+1.5 s) |" in text


def test_overlapped_is_init_lowering_plus_the_longer_path():
    parts = {"init_lower_cpu_s": 0.5, "init_compile_cpu_s": 4.0, "run_lower_cpu_s": 3.0, "run_compile_cpu_s": 15.0}
    assert compile_time.overlapped_s(parts) == 18.5
    assert compile_time.overlapped_s({**parts, "init_compile_cpu_s": 20.0}) == 20.5
    row = {"lower_s": 9.0, "compile_s": 30.0, "lower_cpu_s": 3.5, "compile_cpu_s": 19.0, **parts}
    assert compile_time._met(row, 15.0) == "no (+7.5 s) (no (+3.5 s))"


def test_exo_rate_price_only_where_the_learner_takes_it():
    assert "--beta-rate" not in compile_time.VARIANTS["exo"] and "apg" in compile_time.RATE_COST_LEARNERS
    assert "dqn" not in compile_time.RATE_COST_LEARNERS


def test_unknown_learner_exits_2(capsys):
    with pytest.raises(SystemExit) as exc:
        compile_time.parse(["--learners", "nope"])
    assert exc.value.code == 2 and len(capsys.readouterr().err.strip().splitlines()) == 1
