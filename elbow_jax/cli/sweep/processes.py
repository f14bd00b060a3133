"""The worker-process backend: one process per core, each training whole batches with one-thread XLA pools.

``python sweep.py --workers N``. Against one process sharded over one host
device per core, whose devices share XLA's thread pools (the small ops' work
is split over every core, so the devices contend), separate processes with
``PJRT_NPROC=1`` each keep a core to themselves: on 2 cores the README sweep
trained 1.1x faster, at the same wall time once each worker's JAX import and
compile are counted (benchmarks/README.md, "Sweep backends"). The batches are
planned so every worker gets one when memory allows; each worker checkpoints
its batch into the run folder after every chunk, so Ctrl-C or a lost worker
keeps the work of every finished chunk, and ``--resume`` completes the sweep
with any backend. Results are bit-identical to the in-process backend's.

Scripts that use this backend must guard their entry point with
``if __name__ == "__main__":`` (workers are spawned, and re-import the main module).
"""

from __future__ import annotations

import concurrent.futures as futures
import math
import multiprocessing
import os
from pathlib import Path
from typing import Callable, Iterator

from elbow_jax.cli.sweep.plan import _mb, memory_budget, plan_batches
from elbow_jax.cli.sweep.worker import FAIL_ONCE_VAR, train_batch, worker_environment


def _init_worker(env: dict) -> None:
    os.environ.update(env)  # before the worker's JAX starts its backend (its first task)


class ProcessBackend:
    """Train each batch in one of ``workers`` spawned worker processes (default: one per usable core).

    ``max_retries``: how often the pool is restarted after a worker died (the
    unfinished batches resume from their checkpoints when there is a run folder).
    """

    name = "processes"
    devices_per_batch = 1

    def __init__(self, workers: int | None = None, max_retries: int = 3, fail_once: str | None = None):
        from elbow_jax.cli.sweep.hostdev import usable_cores

        self.workers = usable_cores() if workers is None else int(workers)
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.max_retries = int(max_retries)
        self.fail_once = fail_once if fail_once is not None else os.environ.get(FAIL_ONCE_VAR) or None

    def describe(self) -> str:
        return f"{self.workers} worker process(es), one CPU device and one-thread XLA pools each"

    def plan(self, n_runs: int, per_run_bytes: int, max_batch: int | None) -> tuple[int, str]:
        """One batch per worker where memory allows; the memory budget is shared by the workers."""
        import jax

        budget, budget_from = memory_budget(jax.devices("cpu")[:1])
        per_worker = None if budget is None else budget // self.workers
        cap = math.ceil(n_runs / self.workers)
        size = plan_batches(n_runs, 1, per_run_bytes, per_worker, min(cap, max_batch or cap))
        return size, (f"{self.workers} worker(s); budget per worker "
                      f"{'unknown' if per_worker is None else _mb(per_worker)} (of {budget_from})")

    def train(self, spec, pending: list, padded: int, out: Path | None, n_batches: int, progress: bool,
              on_chunk: Callable | None, timings: dict, log: Callable) -> Iterator[tuple[int, dict]]:
        """Submit every pending batch; yield ``(batch index, part)`` in the order they finish."""
        del progress, on_chunk  # per-chunk progress stays in the workers
        import jax

        env = worker_environment(1, one_thread_pools=True)
        cache = jax.config.jax_compilation_cache_dir or os.environ.get("JAX_COMPILATION_CACHE_DIR")
        if cache:
            env["JAX_COMPILATION_CACHE_DIR"] = str(cache)
        spec_json, fingerprint = spec.to_json(), spec.fingerprint()
        remaining, failures = dict(pending), 0
        while remaining:
            n = min(self.workers, len(remaining))
            before = set(multiprocessing.active_children())
            pool = futures.ProcessPoolExecutor(n, mp_context=multiprocessing.get_context("spawn"),
                                               initializer=_init_worker, initargs=(env,))
            todo = {pool.submit(train_batch, spec_json, b, runs, padded, fingerprint, 1, None, self.fail_once,
                                None if out is None else str(out)): b for b, runs in remaining.items()}
            mine = set(multiprocessing.active_children()) - before
            log(f"processes: {len(todo)} batch(es) on {n} worker(s)")
            try:
                for fut in futures.as_completed(todo):
                    b = todo[fut]
                    part = fut.result()
                    del remaining[b]
                    timings["lowerings"] = max(timings.get("lowerings", 0), int(part.pop("chunk_lowerings")))
                    timings["compile_s"] = max(timings.get("compile_s", 0.0), float(part.pop("compile_s")))
                    log(f"processes: batch {b + 1}/{n_batches} done in worker {part.pop('node')}")
                    yield b, part
            except futures.process.BrokenProcessPool:
                failures += 1
                if failures > self.max_retries:
                    raise RuntimeError(f"sweep worker processes died {failures} times; giving up") from None
                log(f"processes: a worker died; restarting {len(remaining)} batch(es)"
                    + (" from their checkpoints" if out is not None else ""))
            finally:
                pool.shutdown(wait=not remaining, cancel_futures=True)
                for proc in mine:  # a worker still busy (the driver stopped early) would run on unobserved
                    if proc.is_alive():
                        proc.terminate()
