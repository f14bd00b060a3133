"""The local backend: every batch of runs, one after another, on this process's devices.

:func:`run_sweep` plans the batches, loads the finished ones from the run
folder, trains the others (``backend=None``: here, one vmapped, sharded call
per chunk; a :class:`~elbow_jax.sweep.ray_backend.RayBackend`: one Ray task per
batch), writes each finished batch (``batches/batch_NNNN.npz``) and
``results.csv`` atomically as it lands, and gathers the :class:`SweepResult`.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

import jax
import numpy as np
from jax.sharding import Mesh

from elbow_jax.sweep.execute import (MESH_AXIS, CompileCounter, _batch_path, _load_npz, _params_tree, _programs,
                                     _save_npz, _train_batch, _upgrade_part, grid_split)
from elbow_jax.sweep.grid import SweepSpec
from elbow_jax.sweep.plan import _mb, memory_budget, memory_per_run, padded_size, plan_batches
from elbow_jax.sweep.results import SweepResult, _log_stderr, _rows, write_results_csv

def run_sweep(spec: SweepSpec, out: str | Path | None = None, devices=None, max_batch: int | None = None,
              batch_size: int | None = None, progress: bool = True, on_chunk: Callable | None = None,
              log: Callable[[str], None] = _log_stderr) -> SweepResult:
    """Train and evaluate every run of ``spec``; write batches into ``out`` as they finish.

    ``devices``: the devices to shard over (default ``jax.devices()``).
    ``batch_size``: runs per compiled call (default from memory and
    ``max_batch``, see :func:`plan_batches`). ``on_chunk(batch, chunk)`` is
    called after every chunk (raise ``KeyboardInterrupt`` there to stop).
    With ``out``, finished batches in ``out/batches`` are loaded, not rerun,
    and a batch's checkpoint resumes it; ``out`` must hold this sweep (see
    :func:`main`). Returns a :class:`SweepResult`; writes no summary or figures
    (:func:`write_outputs` does).
    """
    t_start = time.perf_counter()
    spec = spec.resolved()
    devices = list(jax.devices() if devices is None else devices)
    mesh = Mesh(np.array(devices), (MESH_AXIS,))
    runs = spec.runs()
    mem = memory_per_run(spec.config, spec.learner)
    budget, budget_from = memory_budget(devices)
    if batch_size is None:
        batch_size = plan_batches(len(runs), len(devices), mem["total"], budget, max_batch)
    padded = padded_size(batch_size, len(devices))
    batches = [runs[i:i + batch_size] for i in range(0, len(runs), batch_size)]
    out = None if out is None else Path(out)
    n_points = len(runs) // spec.seeds
    log(f"sweep ({spec.learner}): {n_points} setting(s) x {spec.seeds} seed(s) = {len(runs)} runs on "
        f"{len(devices)} {devices[0].platform} device(s); {spec.config.n_episodes} episodes x "
        f"{spec.config.steps_per_episode} steps x {getattr(spec.config, 'n_envs', 1)} env(s), "
        f"chunks of {spec.chunk} episodes")
    log(f"memory: about {_mb(mem['total'])} per run (replay buffer {_mb(mem['replay'])}), "
        f"{_mb(mem['total'] * len(runs))} for all {len(runs)} runs; budget "
        f"{'unknown' if budget is None else _mb(budget)} ({budget_from}): {len(batches)} batch(es) of "
        f"{batch_size} run(s), {_mb(mem['total'] * padded)} each"
        + (f" (padded to {padded} for {len(devices)} devices)" if padded != batch_size else ""))

    split = grid_split(spec)
    programs = _programs(spec.learner, spec.config, mesh, split)
    log(f"batched hyperparameters: {', '.join(split.names()) or 'none (seeds only)'}; the others are constants")
    timings: dict = {"train_s": []}
    fingerprint = spec.fingerprint()
    parts = []
    with CompileCounter() as counter:
        for b, batch_runs in enumerate(batches):
            done_path = None if out is None else _batch_path(out, "batches", b)
            if done_path is not None and done_path.is_file():
                part = _upgrade_part(_load_npz(done_path))
                if not np.array_equal(part["run"], [r["run"] for r in batch_runs]):
                    raise ValueError(f"{done_path} holds other runs than batch {b} of this sweep")
                log(f"batch {b + 1}/{len(batches)}: already done, loaded")
            else:
                part = _train_batch(programs, spec, mesh, batch_runs, padded, out, b, len(batches), fingerprint,
                                    progress, on_chunk, timings)
                if out is not None:
                    _save_npz(done_path, part)
                    ckpt = _batch_path(out, "checkpoints", b)
                    if ckpt.is_file() and jax.process_index() == 0:
                        ckpt.unlink()
                log(f"batch {b + 1}/{len(batches)}: {len(batch_runs)} runs trained in "
                    f"{float(part['train_time_s']):.1f} s")
            timings["train_s"].append(float(part["train_time_s"]))
            parts.append((b, part))
            if out is not None and jax.process_index() == 0:
                write_results_csv(out / "results.csv", _rows(spec, runs, parts))
    timings["wall_s"] = time.perf_counter() - t_start
    rows = _rows(spec, runs, parts)
    histories = {k: np.concatenate([p[f"hist_{k}"] for _, p in parts]) for k in programs.history_keys}
    return SweepResult(spec, rows, histories, _params_tree(programs, parts, "final"), timings,
                       counter.lowerings("sweep_chunk"), batch_size, padded, len(devices),
                       _params_tree(programs, parts, "best"))
