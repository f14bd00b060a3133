"""The Ray backend: each batch of runs is one Ray task, trained on its node as one vmapped call per chunk.

    python sweep.py --ray --alpha 1,10 --n-actions 11,21          # a local Ray instance on this machine
    python sweep.py --ray auto --alpha 1,10,100 --seeds 8          # join the cluster this node belongs to
    python sweep.py --ray 10.0.0.1:6379 --ray-cpus-per-task 4 ...  # a cluster by its head's address

Each pending batch becomes one task (``num_cpus`` = ``--ray-cpus-per-task``,
default 1). The task's worker gets that many XLA host devices
(``XLA_FLAGS=--xla_force_host_platform_device_count``, through the task's
``runtime_env``), builds the same program the local backend builds (the same
learner, config, grid split and padded batch size) and returns the batch's
arrays; the driver writes each batch into the run folder (atomic rename) as it
finishes, so an interrupted sweep keeps every finished batch and
``--resume`` completes it with either backend. A task lost with its worker
or node is retried (``max_retries``, default 3) from the batch's start (or
from the batch's local checkpoint, which the driver sends with it). Runs do not
depend on how they are batched or sharded (each run's arithmetic is the same),
so results are bit-identical to the local backend's.

Ray is an optional extra: ``pip install -e .[cluster]``. Every node needs this
package (and its dependencies) installed; only the driver writes files, so the
run folder need not be on a shared file system.

Starting a cluster uses Ray's own tools (https://docs.ray.io/en/latest/cluster/getting-started.html):

- one machine: ``--ray`` with no address starts a local instance sized to its cores;
- by hand or on SLURM: ``ray start --head --port=6379 --num-cpus=$SLURM_CPUS_ON_NODE`` on the first node,
  ``ray start --address=HEAD:6379 --num-cpus=...`` on the others (e.g. with ``srun`` per node), then
  ``python sweep.py --ray auto ...`` on the head; see
  https://docs.ray.io/en/latest/cluster/vms/user-guides/community/slurm.html;
- Kubernetes: a KubeRay ``RayCluster`` (https://docs.ray.io/en/latest/cluster/kubernetes/index.html), then
  ``ray job submit -- python sweep.py --ray auto ...`` or the command on the head pod.
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path
from typing import Callable, Iterator

from elbow_jax.cli.sweep.plan import _mb, plan_batches
from elbow_jax.cli.sweep.worker import FAIL_ONCE_VAR, train_batch, worker_environment

INSTALL_HINT = "the Ray backend needs ray: pip install -e .[cluster]"


def available() -> bool:
    """Whether ray can be imported."""
    import importlib.util

    return importlib.util.find_spec("ray") is not None


class RayBackend:
    """Run each batch as one Ray task (``cpus_per_task`` CPUs, one XLA host device each).

    ``address``: None starts (or reuses) a local Ray instance; ``"auto"`` or
    ``"HOST:PORT"`` joins a running cluster. ``max_retries``: retries of a task
    whose worker or node died.
    """

    name = "ray"

    def __init__(self, address: str | None = None, cpus_per_task: int = 1, max_retries: int = 3,
                 fail_once: str | None = None):
        if not available():
            raise ImportError(INSTALL_HINT)
        if cpus_per_task < 1:
            raise ValueError(f"cpus_per_task must be >= 1, got {cpus_per_task}")
        self.address, self.cpus_per_task, self.max_retries = address, int(cpus_per_task), int(max_retries)
        self.fail_once = fail_once if fail_once is not None else os.environ.get(FAIL_ONCE_VAR) or None

    def _ray(self):
        import ray

        if not ray.is_initialized():
            ray.init(address=self.address, include_dashboard=False, log_to_driver=False)
        return ray

    @property
    def devices_per_batch(self) -> int:
        return self.cpus_per_task

    def slots(self) -> int:
        """Tasks the cluster runs at once: its CPUs // ``cpus_per_task`` (at least 1)."""
        cpus = int(self._ray().cluster_resources().get("CPU", 1))
        return max(1, cpus // self.cpus_per_task)

    def describe(self) -> str:
        ray = self._ray()
        n_nodes = len([n for n in ray.nodes() if n.get("Alive")])
        return (f"Ray ({n_nodes} node(s), {int(ray.cluster_resources().get('CPU', 0))} CPU(s)), tasks of "
                f"{self.cpus_per_task} CPU(s)")

    def plan(self, n_runs: int, per_run_bytes: int, max_batch: int | None) -> tuple[int, str]:
        """Enough batches to keep every slot busy, each within the driver's memory budget per node."""
        from elbow_jax.cli.sweep.plan import memory_budget
        import jax

        budget, budget_from = memory_budget(jax.devices("cpu")[:1])
        slots = self.slots()
        cap = math.ceil(n_runs / slots)
        size = plan_batches(n_runs, self.cpus_per_task, per_run_bytes, budget, min(cap, max_batch or cap))
        return size, (f"{slots} task slot(s); budget per task {'unknown' if budget is None else _mb(budget)} "
                      f"({budget_from} of this node)")

    def train(self, spec, pending: list, padded: int, out: Path | None, n_batches: int, progress: bool,
              on_chunk: Callable | None, timings: dict, log: Callable) -> Iterator[tuple[int, dict]]:
        """Submit every pending batch; yield ``(batch index, part)`` in the order they finish."""
        del progress, on_chunk  # per-chunk progress stays on the workers
        from elbow_jax.cli.sweep.execute import _batch_path, _load_npz

        ray = self._ray()
        env_vars = worker_environment(self.cpus_per_task, one_thread_pools=self.cpus_per_task == 1)
        import jax

        cache = jax.config.jax_compilation_cache_dir or os.environ.get("JAX_COMPILATION_CACHE_DIR")
        if cache:  # the driver's persistent compilation cache (on a cluster: a path every node can use)
            env_vars["JAX_COMPILATION_CACHE_DIR"] = str(cache)
        task = ray.remote(train_batch).options(num_cpus=self.cpus_per_task, max_retries=self.max_retries,
                                               retry_exceptions=False, runtime_env={"env_vars": env_vars})
        spec_json, fingerprint = spec.to_json(), spec.fingerprint()
        refs = {}
        for b, batch_runs in pending:
            ckpt = None if out is None else _batch_path(out, "checkpoints", b)
            saved = _load_npz(ckpt) if ckpt is not None and ckpt.is_file() else None
            refs[task.remote(spec_json, b, batch_runs, padded, fingerprint, self.cpus_per_task, saved,
                             self.fail_once)] = b
        log(f"ray: {len(refs)} task(s) submitted")
        t0 = time.perf_counter()
        lowerings = 0
        try:
            while refs:
                ready, _ = ray.wait(list(refs), num_returns=1)
                b = refs.pop(ready[0])
                part = ray.get(ready[0])
                lowerings = max(lowerings, int(part.pop("chunk_lowerings")))
                timings["compile_s"] = max(timings.get("compile_s", 0.0), float(part.pop("compile_s")))
                log(f"ray: batch {b + 1}/{n_batches} done on {part.pop('node')} after "
                    f"{time.perf_counter() - t0:.1f} s")
                timings["lowerings"] = lowerings
                yield b, part
        finally:
            for ref in refs:
                ray.cancel(ref, force=True)
