"""benchmarks/compile_time.py: the table's init + run split, and its one-line refusal of an unknown learner."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import compile_time  # noqa: E402


def _row(agent, **extra):
    cold = {"lower_s": 1.0, "compile_s": 9.0, "compile_cpu_s": 8.5, "optimized_hlo_instructions": 123, **extra}
    return {"agent": agent, "variant": "rehab", "cold": cold, "warm": {"lower_s": 1.0, "compile_s": 0.5}}


def test_table_gives_init_and_run_compile_cpu():
    res = {"machine": {"cpu": "X", "usable_cores": 2, "load_avg_1_5_15": [0.1, 0.1, 0.1]}, "load_at_end": [0.2],
           "versions": {"jax": "0"}, "argv": [],
           "rows": [_row("apg", init_compile_cpu_s=3.46, run_compile_cpu_s=5.04), _row("dqn")]}
    text = compile_time.render(res)
    assert "| apg | rehab | 1.00 | 9.00 | 10.00 | 8.50 (3.5 + 5.0) | 1.00 | 0.50 | 1.50 | 123 |" in text
    assert "| dqn | rehab | 1.00 | 9.00 | 10.00 | 8.50 (?) |" in text


def test_unknown_learner_exits_2(capsys):
    with pytest.raises(SystemExit) as exc:
        compile_time.parse(["--learners", "nope"])
    assert exc.value.code == 2 and len(capsys.readouterr().err.strip().splitlines()) == 1
