"""XLA:CPU threading for the command-line tools; must run before JAX starts its CPU backend.

Why (measured by ``benchmarks/train_speed.py``, see ``benchmarks/README.md``):
a DQN run is one jitted ``lax.scan`` over hundreds of thousands of tiny ops.
XLA:CPU sizes its thread pools (the PJRT client pool and the intra-op "Eigen"
pool) to the number of usable cores, and handing each small op's work to those
threads costs more than the op: with the default pools the paper-config run
spends about 1.5x the CPU time of a run with one-thread pools. Pinning the
process to one core (``taskset -c 0``) helped only because XLA then sizes the
pools to one thread; ``PJRT_NPROC=1`` does the same without pinning, so several
single runs started side by side still spread over the cores. The XLA flags
``--xla_cpu_multi_thread_eigen=false``, ``intra_op_parallelism_threads=1``,
``--xla_force_host_platform_device_count=1`` and
``--xla_cpu_use_thunk_runtime=false`` do not change the pool size and change
nothing measurable.
"""

from __future__ import annotations

import importlib.util
import os
import sys

_POOL_VARS = ("PJRT_NPROC", "NPROC")  # read by XLA's DefaultThreadPoolSize(), in this order
_ACCELERATOR_PLUGINS = ("jax_cuda12_plugin", "jax_cuda13_plugin", "jax_rocm60_plugin", "libtpu")
OPT_OUT_VAR = "ELBOW_JAX_NO_CPU_CONFIG"


def usable_cores() -> int:
    """Cores this process may run on (its affinity mask; ``os.cpu_count()`` where unknown)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def _backend_started() -> bool:
    xb = sys.modules.get("jax._src.xla_bridge")
    return bool(xb is not None and getattr(xb, "_backends", None))


def _cpu_is_the_platform() -> bool:
    platforms = os.environ.get("JAX_PLATFORMS", os.environ.get("JAX_PLATFORM_NAME", "")).strip().lower()
    if platforms:
        return platforms.split(",")[0] == "cpu"
    return not any(importlib.util.find_spec(name) is not None for name in _ACCELERATOR_PLUGINS)


def configure_cpu(single_run: bool) -> dict:
    """Set the threading of JAX's CPU backend for this process; return what was set.

    Contract:

    - Call it before JAX creates its CPU backend (the first ``jax.devices()``,
      array creation or jitted call); calling it before ``import jax`` is the
      safe rule. If the backend already exists it raises ``RuntimeError``:
      the settings could no longer take effect.
    - It changes only environment variables of this process (so child
      processes inherit them), never the affinity mask and never a variable or
      flag the user has already set: an existing ``PJRT_NPROC``/``NPROC`` or an
      ``--xla_force_host_platform_device_count`` in ``XLA_FLAGS`` wins.
    - It does nothing (returns ``{}``) when the environment variable
      ``ELBOW_JAX_NO_CPU_CONFIG`` is set to a non-empty value other than ``0``,
      or when CPU is not the platform JAX will use (``JAX_PLATFORMS`` names
      another first, or a CUDA/ROCm/TPU plugin is installed and
      ``JAX_PLATFORMS`` is unset).
    - ``single_run=True`` (``train.py``: one run, one device): sets
      ``PJRT_NPROC=1``, one-thread XLA pools, the fastest setting for the
      one-scan DQN on a CPU.
    - ``single_run=False`` (``sweep.py``: a vmapped batch of runs sharded over
      devices): appends ``--xla_force_host_platform_device_count=<usable cores>``
      to ``XLA_FLAGS``, one host device per core, over which the caller shards
      the run axis; the pools are left at their default size (they must hold
      one thread per device for the devices to run concurrently; one-thread
      pools measured no CPU saving there).
    - Idempotent: a second call changes nothing and returns ``{}``.

    Returns a dict ``{variable: value}`` of what it set.
    """
    if os.environ.get(OPT_OUT_VAR, "") not in ("", "0"):
        return {}
    if _backend_started():
        raise RuntimeError("configure_cpu() must run before JAX starts its backend (call it before `import jax`)")
    if not _cpu_is_the_platform():
        return {}
    changed = {}
    if single_run and not any(v in os.environ for v in _POOL_VARS):
        os.environ["PJRT_NPROC"] = changed["PJRT_NPROC"] = "1"
    if not single_run:
        flags = os.environ.get("XLA_FLAGS", "")
        if "--xla_force_host_platform_device_count" not in flags:
            flag = f"--xla_force_host_platform_device_count={usable_cores()}"
            os.environ["XLA_FLAGS"] = changed["XLA_FLAGS"] = (flags + " " + flag).strip()
    return changed
