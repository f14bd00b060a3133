"""cli/sweep/hostdev takes its core count and its backend check from cli/cpu (one copy), and its flag from them."""

import os

import elbow_jax.cli.cpu as cpu
import elbow_jax.cli.sweep.hostdev as hostdev


def test_one_core_count_and_one_backend_check():
    assert hostdev.usable_cores is cpu.usable_cores and hostdev._backend_started is cpu._backend_started
    want = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    assert hostdev.usable_cores() == want


def test_the_flag_uses_the_shared_count(monkeypatch):
    monkeypatch.setattr(hostdev, "_backend_started", lambda: False)
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_fast_math=false")
    assert hostdev.configure_host_devices() == f"--xla_force_host_platform_device_count={cpu.usable_cores()}"
    assert os.environ["XLA_FLAGS"].endswith(f"device_count={cpu.usable_cores()}")
    assert hostdev.configure_host_devices(3) is None  # the flag is there already: nothing changes
    monkeypatch.setenv("XLA_FLAGS", "")
    assert hostdev.configure_host_devices(3) == "--xla_force_host_platform_device_count=3"
