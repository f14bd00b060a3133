"""benchmarks/exo_attribution.py's flags: bad counts and the exo suite's held-out seed exit 2 with one line."""

from __future__ import annotations

import pytest


@pytest.mark.parametrize("argv", [["--patients", "0"], ["--tuned-iters", "0"], ["--seed", "9112031"]])
def test_bad_flags_exit_2(argv, capsys, load_benchmark):
    bench = load_benchmark("exo_attribution")
    with pytest.raises(SystemExit) as stop:
        bench.parse_args(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert stop.value.code == 2 and len(err) == 1 and err[0].startswith("exo_attribution.py: error:"), err


def test_defaults_stay_off_the_suite_seed(load_benchmark):
    from elbow_jax.evaluation import exo_suite

    args = load_benchmark("exo_attribution").parse_args([])
    assert args.seed == 777 != exo_suite.EXO_SUITE_SEED and args.patients == 200
