"""One batch of a sweep in a fresh worker process: a Ray task or a local worker process.

The worker builds the same program the in-process backend builds (the same
learner, config, grid split and padded batch size) on its own XLA host
devices and returns the batch's arrays (see :func:`~elbow_jax.cli.sweep.execute._train_batch`).
Runs do not depend on how they are batched or sharded (each run's arithmetic
is the same), so every backend's results are bit-identical.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

#: Testing hook: a file path; the first task to see it missing creates it and kills its own worker.
FAIL_ONCE_VAR = "ELBOW_JAX_SWEEP_FAIL_ONCE"


def worker_environment(n_devices: int, one_thread_pools: bool) -> dict:
    """The environment variables a worker needs before JAX starts: ``n_devices`` host devices on the CPU.

    ``one_thread_pools``: ``PJRT_NPROC=1`` (one-thread XLA pools), right for a
    one-device worker that shares the machine with other workers: with default
    pools each small op's work is split over all cores and the workers contend
    (measured in benchmarks/README.md, "Sweep backends").
    """
    flags = re.sub(r"--xla_force_host_platform_device_count=\S+", "", os.environ.get("XLA_FLAGS", "")).strip()
    env = {"XLA_FLAGS": f"{flags} --xla_force_host_platform_device_count={n_devices}".strip(),
           "JAX_PLATFORMS": "cpu"}
    if one_thread_pools:
        env["PJRT_NPROC"] = "1"
    return env


def train_batch(spec_json: dict, b: int, batch_runs: list, padded: int, fingerprint: str, n_devices: int,
                saved: dict | None, fail_once: str | None, out: str | None = None) -> dict:
    """Train batch ``b`` here on ``n_devices`` host devices; returns its part with timing and node fields.

    ``saved``: a checkpoint's arrays to resume from (a Ray worker has no run
    folder). ``out``: the run folder, where a worker on the driver's machine
    checkpoints the batch after every chunk (and resumes from its checkpoint).
    """
    import elbow_jax.cli.sweep.hostdev as hostdev

    hostdev.configure_host_devices(n_devices)  # a no-op where the environment already set it
    import jax
    from jax.sharding import Mesh

    import elbow_jax.cli.sweep.execute as execute
    from elbow_jax.cli.sweep.grid import SweepSpec

    if jax.config.jax_compilation_cache_dir is None and os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
    spec = SweepSpec.from_json(spec_json)
    devices = jax.devices()[:n_devices]
    mesh = Mesh(np.array(devices), (execute.MESH_AXIS,))
    programs = execute._programs(spec.learner, spec.config, mesh, execute.grid_split(spec))

    def maybe_fail(batch, chunk):
        if fail_once and not os.path.exists(fail_once):
            Path(fail_once).write_text(f"batch {batch}, chunk {chunk}, pid {os.getpid()}\n")
            os._exit(1)  # the worker dies mid-batch

    timings: dict = {}
    with execute.CompileCounter() as counter:
        part = execute._train_batch(programs, spec, mesh, batch_runs, padded, None if out is None else Path(out),
                                    b, 1, fingerprint, False, maybe_fail if fail_once else None, timings, saved)
    part["chunk_lowerings"] = np.int64(counter.lowerings("sweep_chunk"))
    part["compile_s"] = np.float64(timings.get("compile_s", 0.0))
    part["node"] = np.str_(f"{os.uname().nodename}:{os.getpid()}")
    return part
