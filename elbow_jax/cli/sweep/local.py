"""The sweep driver and the local backend: every batch of runs on this process's devices, one after another.

:func:`run_sweep` plans the batches, loads the finished ones from the run
folder, has a backend train the others (:class:`LocalBackend`, the default:
one vmapped, sharded call per chunk here; a
:class:`~elbow_jax.cli.sweep.ray_backend.RayBackend`: one Ray task per batch on a
cluster), writes each finished batch (``batches/batch_NNNN.npz``) and
``results.csv`` atomically as it lands, and gathers the :class:`SweepResult`.
Both backends run the same compiled program on the same batches, so their
results are bit-identical; a folder started by one can be resumed by the other.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable, Iterator

import jax
import numpy as np
from jax.sharding import Mesh

from elbow_jax.cli.sweep.execute import (MESH_AXIS, CompileCounter, _batch_path, _load_npz, _params_tree, _programs,
                                     _save_npz, _train_batch, _upgrade_part, grid_split)
from elbow_jax.cli.sweep.grid import SweepSpec
from elbow_jax.cli.sweep.plan import _mb, memory_budget, memory_per_run, padded_size, plan_batches
from elbow_jax.cli.sweep.results import SweepResult, _log_stderr, _rows, write_results_csv


class LocalBackend:
    """Train the batches here, one after another, sharded over ``devices`` (default ``jax.devices()``)."""

    name = "local"

    def __init__(self, devices=None):
        self.devices = list(jax.devices() if devices is None else devices)

    @property
    def devices_per_batch(self) -> int:
        return len(self.devices)

    def describe(self) -> str:
        return f"{len(self.devices)} {self.devices[0].platform} device(s)"

    def plan(self, n_runs: int, per_run_bytes: int, max_batch: int | None) -> tuple[int, str]:
        """Runs per batch and a note on the budget it was planned against."""
        budget, budget_from = memory_budget(self.devices)
        size = plan_batches(n_runs, len(self.devices), per_run_bytes, budget, max_batch)
        return size, f"budget {'unknown' if budget is None else _mb(budget)} ({budget_from})"

    def train(self, spec: SweepSpec, pending: list, padded: int, out: Path | None, n_batches: int,
              progress: bool, on_chunk: Callable | None, timings: dict, log: Callable) -> Iterator[tuple[int, dict]]:
        """Yield ``(batch index, part)`` for each of the ``pending`` ``(index, runs)`` as it finishes."""
        mesh = Mesh(np.array(self.devices), (MESH_AXIS,))
        split = grid_split(spec)
        programs = _programs(spec.learner, spec.config, mesh, split)
        log(f"batched hyperparameters: {', '.join(split.names()) or 'none (seeds only)'}; the others are constants")
        fingerprint = spec.fingerprint()
        with CompileCounter() as counter:
            for b, batch_runs in pending:
                part = _train_batch(programs, spec, mesh, batch_runs, padded, out, b, n_batches, fingerprint,
                                    progress, on_chunk, timings)
                timings["lowerings"] = counter.lowerings("sweep_chunk")
                yield b, part


def run_sweep(spec: SweepSpec, out: str | Path | None = None, devices=None, max_batch: int | None = None,
              batch_size: int | None = None, progress: bool = True, on_chunk: Callable | None = None,
              log: Callable[[str], None] = _log_stderr, backend=None) -> SweepResult:
    """Train and evaluate every run of ``spec``; write batches into ``out`` as they finish.

    ``backend``: :class:`LocalBackend` (default, on ``devices``, default
    ``jax.devices()``) or a :class:`~elbow_jax.cli.sweep.ray_backend.RayBackend`.
    ``batch_size``: runs per compiled call (default from memory and
    ``max_batch``, see :func:`plan_batches`). ``on_chunk(batch, chunk)`` is
    called after every chunk of the local backend (raise ``KeyboardInterrupt``
    there to stop). With ``out``, finished batches in ``out/batches`` are
    loaded, not rerun, and a batch's checkpoint resumes it; ``out`` must hold
    this sweep (see :func:`main`). Returns a :class:`SweepResult`; writes no
    summary or figures (:func:`write_outputs` does).
    """
    t_start = time.perf_counter()
    spec = spec.resolved()
    backend = LocalBackend(devices) if backend is None else backend
    runs = spec.runs()
    mem = memory_per_run(spec.config, spec.learner)
    if batch_size is None:
        batch_size, budget_note = backend.plan(len(runs), mem["total"], max_batch)
    else:
        budget_note = "batch size given"
    n_dev = backend.devices_per_batch
    padded = padded_size(batch_size, n_dev)
    batches = [runs[i:i + batch_size] for i in range(0, len(runs), batch_size)]
    out = None if out is None else Path(out)
    log(f"sweep ({spec.learner}): {len(runs) // spec.seeds} setting(s) x {spec.seeds} seed(s) = {len(runs)} runs "
        f"on {backend.describe()}; {spec.config.n_episodes} episodes x {spec.config.steps_per_episode} steps x "
        f"{getattr(spec.config, 'n_envs', 1)} env(s), chunks of {spec.chunk} episodes")
    log(f"memory: about {_mb(mem['total'])} per run (replay buffer {_mb(mem['replay'])}), "
        f"{_mb(mem['total'] * len(runs))} for all {len(runs)} runs; {budget_note}: {len(batches)} batch(es) of "
        f"{batch_size} run(s), {_mb(mem['total'] * padded)} each"
        + (f" (padded to {padded} for {n_dev} devices)" if padded != batch_size else ""))

    timings: dict = {"train_s": []}
    parts, pending = [], []
    for b, batch_runs in enumerate(batches):
        done_path = None if out is None else _batch_path(out, "batches", b)
        if done_path is not None and done_path.is_file():
            part = _upgrade_part(_load_npz(done_path))
            if not np.array_equal(part["run"], [r["run"] for r in batch_runs]):
                raise ValueError(f"{done_path} holds other runs than batch {b} of this sweep")
            log(f"batch {b + 1}/{len(batches)}: already done, loaded")
            parts.append((b, part))
        else:
            pending.append((b, batch_runs))
    for b, part in backend.train(spec, pending, padded, out, len(batches), progress, on_chunk, timings, log):
        if out is not None:
            _save_npz(_batch_path(out, "batches", b), part)
            ckpt = _batch_path(out, "checkpoints", b)
            if ckpt.is_file():
                ckpt.unlink()
        log(f"batch {b + 1}/{len(batches)}: {len(batches[b])} runs trained in {float(part['train_time_s']):.1f} s")
        parts.append((b, part))
        if out is not None:
            write_results_csv(out / "results.csv", _rows(spec, runs, sorted(parts, key=lambda p: p[0])))
    parts.sort(key=lambda p: p[0])
    timings["train_s"] = [float(p["train_time_s"]) for _, p in parts]
    timings["wall_s"] = time.perf_counter() - t_start
    rows = _rows(spec, runs, parts)
    keys = [k[5:] for k in parts[0][1] if k.startswith("hist_")]
    histories = {k: np.concatenate([p[f"hist_{k}"] for _, p in parts]) for k in keys}
    return SweepResult(spec, rows, histories, _params_tree(spec.learner, spec.config, parts, "final"), timings,
                       int(timings.pop("lowerings", 0)), batch_size, padded, n_dev,
                       _params_tree(spec.learner, spec.config, parts, "best"))
