"""The Ray backend on a local 2-CPU Ray instance: bit-identical to the local backend, a killed worker retried,
resume across backends; without ray, ``--ray`` says how to install it."""

from __future__ import annotations

import os

import pytest

from elbow_jax.cli import sweep
from elbow_jax.cli.sweep import ray_backend
from _sweep_backends import SPEC, assert_identical, quiet


pytestmark = pytest.mark.slow  # Ray starts a cluster per module and a worker per task


@pytest.fixture(scope="module")
def ray_instance(tmp_path_factory):
    ray = pytest.importorskip("ray")
    old = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = str(tmp_path_factory.mktemp("jax_cache"))  # the workers share it
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)  # two 1-CPU task slots
    yield ray
    ray.shutdown()
    if old is None:
        os.environ.pop("JAX_COMPILATION_CACHE_DIR", None)
    else:
        os.environ["JAX_COMPILATION_CACHE_DIR"] = old


@pytest.fixture(scope="module")
def local():
    """The local backend, all 4 runs in one batch (the Ray tasks take 2 each)."""
    return sweep.run_sweep(SPEC, batch_size=4, **quiet)


@pytest.mark.slow
def test_ray_backend_is_bit_identical_to_the_local_backend(ray_instance, local, tmp_path):
    out = tmp_path / "ray"
    res = sweep.run_sweep(SPEC, out=out, batch_size=2, backend=ray_backend.RayBackend(), **quiet)
    assert res.padded_size == 2 and len(res.timings["train_s"]) == 2
    assert sorted(p.name for p in (out / "batches").iterdir()) == ["batch_0000.npz", "batch_0001.npz"]
    assert [r["run"] for r in sweep.read_csv(out / "results.csv")] == [0, 1, 2, 3]
    assert_identical(res, local)


def test_a_worker_killed_during_a_batch_is_retried(ray_instance, local, tmp_path):
    marker = tmp_path / "killed"
    res = sweep.run_sweep(SPEC, out=tmp_path / "ray", batch_size=2,
                          backend=ray_backend.RayBackend(fail_once=str(marker)), **quiet)
    assert marker.read_text().startswith("batch ")  # a worker did die after its first chunk
    assert_identical(res, local)


def test_resume_across_backends(ray_instance, local, tmp_path):
    out = tmp_path / "mixed"

    def stop(b, c):  # Ctrl-C in the local backend after batch 0 and one chunk of batch 1
        if (b, c) == (1, 0):
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        sweep.run_sweep(SPEC, out=out, batch_size=2, on_chunk=stop, **quiet)
    assert (out / "batches" / "batch_0000.npz").is_file() and (out / "checkpoints" / "batch_0001.npz").is_file()
    res = sweep.run_sweep(SPEC, out=out, batch_size=2, backend=ray_backend.RayBackend(), **quiet)
    assert not (out / "checkpoints" / "batch_0001.npz").exists()
    assert_identical(res, local)


def test_ray_flag_without_ray_says_how_to_install(monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(ray_backend, "available", lambda: False)
    assert sweep.main(["--ray", "--out", str(tmp_path / "never")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install -e .[cluster]" in err[0]
    assert not (tmp_path / "never").exists()


@pytest.mark.slow
def test_the_command_line_runs_the_grid_on_ray(ray_instance, local, tmp_path, capsys):
    tiny = ["--episodes", "4", "--steps", "40", "--buffer-size", "256", "--batch-size", "16", "--learning-starts",
            "32", "--target-update", "20", "--hidden", "16,16", "--chunk", "2"]
    out = tmp_path / "cli"
    assert sweep.main(["--ray", "--alpha", "1,10", "--n-actions", "3,5", "--seeds", "1", *tiny, "--no-progress",
                       "--no-figures", "--out", str(out)]) == 0
    assert "best: " in capsys.readouterr().out
    record = __import__("json").loads((out / "config.json").read_text())
    assert record["backend"] == "ray" and record["batch_size"] == 2 and record["status"] == "complete"
    rows = sweep.read_csv(out / "results.csv")
    for row, ref in zip(rows, local.rows):
        assert row["mste"] == ref["mste"] and row["best_mste"] == ref["best_mste"]
