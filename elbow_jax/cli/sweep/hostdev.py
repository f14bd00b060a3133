"""One XLA host device per usable core for the command line, set before JAX starts its CPU backend."""

from __future__ import annotations

import os

from elbow_jax.cli.cpu import _backend_started, usable_cores  # noqa: F401 (usable_cores: also for .processes)


def configure_host_devices(n_devices: int | None = None) -> str | None:
    """Ask XLA for ``n_devices`` CPU devices (default: one per usable core) before the backend starts.

    Used by ``python -m elbow_jax.cli.sweep`` / ``python sweep.py`` and by the Ray
    backend's workers; a library user sets ``XLA_FLAGS`` before using JAX instead.

    Appends ``--xla_force_host_platform_device_count`` to ``XLA_FLAGS`` unless
    that flag is already there or JAX's backend has already started (then
    nothing changes). Harmless on accelerators (it only shapes the host
    platform). Returns the flag it added, or None.
    """
    if _backend_started():
        return None
    flags = os.environ.get("XLA_FLAGS", "")
    if "--xla_force_host_platform_device_count" in flags:
        return None
    flag = f"--xla_force_host_platform_device_count={n_devices or usable_cores()}"
    os.environ["XLA_FLAGS"] = (flags + " " + flag).strip()
    return flag


def devices_from_argv(argv) -> int | None:
    """The value of ``--devices N`` in ``argv`` if it is a positive integer (checked again by the parser)."""
    for i, arg in enumerate(argv):
        value = arg.split("=", 1)[1] if arg.startswith("--devices=") else (
            argv[i + 1] if arg == "--devices" and i + 1 < len(argv) else None)
        if value is not None:
            try:
                return int(value) if int(value) >= 1 else None
            except ValueError:
                return None
    return None
