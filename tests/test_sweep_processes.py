"""The worker-process backend: bit-identical to the in-process backend, a killed worker's batch resumed from its
checkpoint, resume across backends, and ``sweep.py --workers N``."""

from __future__ import annotations

import json

import pytest

from elbow_jax.cli import sweep
from elbow_jax.cli.sweep.processes import ProcessBackend
from _sweep_backends import SPEC, assert_identical, quiet


@pytest.fixture(scope="module")
def local():
    """The in-process backend, all 4 runs in one batch (the workers take 2 each)."""
    return sweep.run_sweep(SPEC, batch_size=4, **quiet)


def test_plan_gives_every_worker_a_batch():
    size, note = ProcessBackend(2).plan(16, 1_000_000, None)
    assert size == 8 and "2 worker(s)" in note
    assert ProcessBackend(2).plan(16, 1_000_000, 3)[0] == 3  # --max-batch still caps it
    with pytest.raises(ValueError, match="workers must be >= 1"):
        ProcessBackend(0)


@pytest.mark.slow
def test_a_killed_worker_is_restarted_and_its_batch_resumes_from_its_checkpoint(local, tmp_path):
    marker = tmp_path / "killed"
    logs = []
    res = sweep.run_sweep(SPEC, out=tmp_path / "proc", batch_size=2,
                          backend=ProcessBackend(2, fail_once=str(marker)), progress=False, log=logs.append)
    assert marker.read_text().startswith("batch ")  # a worker did die after its first chunk
    assert any("a worker died; restarting" in m for m in logs)
    assert len(res.timings["train_s"]) == 2 and res.lowerings == 1
    assert sorted(p.name for p in (tmp_path / "proc" / "batches").iterdir()) == ["batch_0000.npz", "batch_0001.npz"]
    assert_identical(res, local)  # bit-identical to the in-process backend, the retried batch included


@pytest.mark.slow
def test_resume_from_the_in_process_backend(local, tmp_path):
    out = tmp_path / "mixed"

    def stop(b, c):  # Ctrl-C in the in-process backend after batch 0 and one chunk of batch 1
        if (b, c) == (1, 0):
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        sweep.run_sweep(SPEC, out=out, batch_size=2, on_chunk=stop, **quiet)
    assert (out / "checkpoints" / "batch_0001.npz").is_file()
    res = sweep.run_sweep(SPEC, out=out, batch_size=2, backend=ProcessBackend(2), **quiet)
    assert not (out / "checkpoints" / "batch_0001.npz").exists()
    assert_identical(res, local)


TINY = ["--episodes", "4", "--steps", "40", "--buffer-size", "256", "--batch-size", "16", "--learning-starts",
        "32", "--target-update", "20", "--hidden", "16,16", "--chunk", "2", "--no-progress", "--no-figures"]


@pytest.mark.slow
def test_the_command_line_trains_on_worker_processes(local, tmp_path):
    out = tmp_path / "cli"
    assert sweep.main(["--alpha", "1,10", "--n-actions", "3,5", "--seeds", "1", "--workers", "2", *TINY,
                       "--out", str(out)]) == 0
    record = json.loads((out / "config.json").read_text())
    assert record["backend"] == "processes" and record["batch_size"] == 2
    rows = sweep.read_csv(out / "results.csv")
    for m in ("mste", "best_mste", "greedy_return", "sum_abs_tau"):
        assert [r[m] for r in rows] == [r[m] for r in local.rows], m
    out1 = tmp_path / "default"  # the fixture's grid: its program, already built in this process
    assert sweep.main(["--alpha", "1,10", "--n-actions", "3,5", "--seeds", "1", *TINY, "--out", str(out1)]) == 0
    assert json.loads((out1 / "config.json").read_text())["backend"] == "local"  # in-process by default
    assert [r["mste"] for r in sweep.read_csv(out1 / "results.csv")] == [r["mste"] for r in local.rows]


@pytest.mark.parametrize("flags, message", [
    (["--workers", "0"], "--workers must be a positive integer"),
    (["--workers", "2", "--devices", "1"], "do not pass it with --workers"),
])
def test_bad_worker_flags_are_one_line_and_exit_2(flags, message, tmp_path, capsys):
    assert sweep.main([*flags, "--out", str(tmp_path / "never")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]
    assert not (tmp_path / "never").exists()
