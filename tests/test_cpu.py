"""configure_cpu: what it sets, what it leaves alone, and that JAX sees it."""

import json
import subprocess
import sys

import jax
import pytest

from elbow_jax.cli import cpu as _cpu
from elbow_jax.cli.cpu import configure_cpu, usable_cores


@pytest.fixture
def fresh(monkeypatch):
    """A process state as before JAX starts: no pool or platform variables, no XLA_FLAGS."""
    for var in ("PJRT_NPROC", "NPROC", "XLA_FLAGS", "JAX_PLATFORMS", "JAX_PLATFORM_NAME", _cpu.OPT_OUT_VAR):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setattr(_cpu, "_backend_started", lambda: False)
    monkeypatch.setattr(_cpu, "_cpu_is_the_platform", lambda: True)
    return monkeypatch


def test_single_run_sets_one_thread_pools_only(fresh):
    import os

    assert configure_cpu(single_run=True) == {"PJRT_NPROC": "1"}
    assert os.environ["PJRT_NPROC"] == "1" and "XLA_FLAGS" not in os.environ
    assert configure_cpu(single_run=True) == {}  # idempotent


def test_sweep_sets_one_device_per_core_and_keeps_user_flags(fresh):
    import os

    fresh.setenv("XLA_FLAGS", "--xla_cpu_enable_fast_math=false")
    changed = configure_cpu(single_run=False)
    assert changed == {"XLA_FLAGS": f"--xla_cpu_enable_fast_math=false --xla_force_host_platform_device_count={usable_cores()}"}
    assert "PJRT_NPROC" not in os.environ
    assert configure_cpu(single_run=False) == {}


def test_user_settings_and_opt_out_win(fresh):
    import os

    fresh.setenv("NPROC", "2")
    assert configure_cpu(single_run=True) == {}
    assert "PJRT_NPROC" not in os.environ
    fresh.delenv("NPROC")
    fresh.setenv(_cpu.OPT_OUT_VAR, "1")
    assert configure_cpu(single_run=True) == {} and "PJRT_NPROC" not in os.environ


def test_not_cpu_platform_is_left_alone(monkeypatch):
    monkeypatch.setenv("JAX_PLATFORMS", "cuda,cpu")
    assert not _cpu._cpu_is_the_platform()
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    assert _cpu._cpu_is_the_platform()


def test_raises_once_the_backend_exists():
    jax.devices()  # make sure this process's backend is up
    with pytest.raises(RuntimeError, match="before"):
        configure_cpu(single_run=True)


@pytest.mark.slow
def test_jax_sees_the_settings_in_a_fresh_process():
    code = (
        "import json, os\n"
        "from elbow_jax.cli.cpu import configure_cpu, usable_cores\n"
        "changed = configure_cpu(single_run=False)\n"
        "import jax\n"
        "print(json.dumps({'changed': changed, 'devices': len(jax.devices()), 'cores': usable_cores()}))\n"
    )
    env = {k: v for k, v in __import__("os").environ.items()
           if k not in ("XLA_FLAGS", "PJRT_NPROC", "NPROC", _cpu.OPT_OUT_VAR)}
    env["JAX_PLATFORMS"] = "cpu"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["devices"] == res["cores"] >= 1
    assert "PJRT_NPROC" not in res["changed"]
