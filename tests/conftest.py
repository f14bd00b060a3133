"""Shared fixtures: float64 without leaking x64 into other test modules; one compilation cache per test session.

Many tests build the same program again (a fresh ``make_train`` closure, a command line run in a subprocess), and
XLA:CPU compilation is most of their time. The session shares one JAX persistent compilation cache, in-process and
with every subprocess (``JAX_COMPILATION_CACHE_DIR`` and the command lines' ``ELBOW_JAX_CACHE_DIR``): it starts
empty at every session, so a run measures a fresh machine, and the controller process removes it at the end.
Set ``ELBOW_JAX_TEST_CACHE=0`` to run without it.

The tests compile with LLVM's optimizations off (``--xla_backend_optimization_level=0`` in ``XLA_FLAGS``, in-process
and for every subprocess): the tests' programs run for milliseconds and compile for seconds, and at -O0 XLA:CPU
compiles them in about half the CPU time (PPO's test file: 102 → 60 CPU s; the margins', run-bound, 64 → 62). The
XLA:CPU elemental emitters (``--xla_cpu_use_fusion_emitters=false``) halved compile time again here, but are not used:
on CI's machine the gymnax ``step`` of the MinimumJerk env returned a tracking error of -0.93 where its own ``step_env``
(and the formula) gave 0.144 (tests/test_env.py, 2026-12-21; not reproduced on this AMD EPYC). The same wrong number
came back without that flag in one of two full-suite runs here at stop 33 (never alone, nor in 60 fresh compiles or
12,000 runs of that program): an order-dependent fault not yet found, so the flag is not what caused it.
The learners' tests check ``--resume``'s bit equality on chunks of one compiled ``run`` (what train.py and the sweeps execute), and the
fused ``train`` (init and run in one program) to float rounding. ``ELBOW_JAX_TEST_XLA_OPT=default`` keeps XLA's defaults. Modules with the most slow tests are scheduled first, so that with ``-n 2`` the longest ones do not start last,
and each module runs whole on one worker (:func:`_whole_modules_per_worker`).
"""

import collections
import os
import shutil
import tempfile

import jax
import pytest


_SESSION_VAR = "ELBOW_JAX_TEST_SESSION_CACHE"
_FAST_COMPILE = ("--xla_backend_optimization_level=0",)


def _compile_fast():
    """Append each flag of :data:`_FAST_COMPILE` to ``XLA_FLAGS`` (before any backend starts) unless opted out or set."""
    flags = os.environ.get("XLA_FLAGS", "")
    if os.environ.get("ELBOW_JAX_TEST_XLA_OPT") == "default":
        return
    for flag in _FAST_COMPILE:
        if flag.split("=")[0] not in flags:
            flags = f"{flags} {flag}".strip()
    os.environ["XLA_FLAGS"] = flags


def pytest_collection_modifyitems(config, items):
    """Modules with the most slow tests first, each module's tests kept together and in order (so a module-scoped
    fixture is built once per worker); a stable sort, the same order on every xdist worker."""
    slow = collections.Counter(item.module.__name__ for item in items if item.get_closest_marker("slow"))
    items.sort(key=lambda item: -slow[item.module.__name__])


def _whole_modules_per_worker(config):
    """With ``-n N``, send each module to one xdist worker whole (``--dist loadfile``, in the conftest's order),
    instead of xdist's default of slicing the collection into chunks: a module split between two workers traces,
    compiles and runs its module-scoped fixtures (shared trainings, shared programs) once on each. Not for the fast
    tier (``-m "not slow"``): its modules are small and xdist's slicing balances its two workers better (quiet, one
    clone: 178 and 193 s sliced against 196 and 207 s whole). ``ELBOW_JAX_TEST_DIST=load`` keeps xdist's default always."""
    fast_tier = "not slow" in (getattr(config.option, "markexpr", "") or "")
    if (getattr(config.option, "dist", "no") == "load" and not fast_tier
            and os.environ.get("ELBOW_JAX_TEST_DIST", "loadfile") != "load"):
        config.option.dist = "loadfile"
        config.option.loadscopereorder = False  # keep pytest_collection_modifyitems' order: longest modules first


def pytest_configure(config):
    _compile_fast()
    if os.environ.get("PYTEST_XDIST_WORKER") is None:
        _whole_modules_per_worker(config)
    if os.environ.get("ELBOW_JAX_TEST_CACHE", "1") == "0":
        return
    if os.environ.get("PYTEST_XDIST_WORKER") is None:  # the controller (or a run without xdist) makes the folder
        os.environ[_SESSION_VAR] = tempfile.mkdtemp(prefix="elbow_jax_test_cache_")
    path = os.environ[_SESSION_VAR]  # xdist workers inherit the controller's environment
    os.environ["JAX_COMPILATION_CACHE_DIR"] = os.environ["ELBOW_JAX_CACHE_DIR"] = path
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def pytest_unconfigure(config):
    if os.environ.get("PYTEST_XDIST_WORKER") is None and os.environ.get(_SESSION_VAR):
        shutil.rmtree(os.environ.pop(_SESSION_VAR), ignore_errors=True)


@pytest.fixture
def x64():
    """Enable jax x64 for one test and restore the previous setting afterwards."""
    with jax.enable_x64(True):
        yield


_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture
def load_benchmark():
    """``load(name)``: the module ``benchmarks/<name>.py`` loaded by its path (the benchmarks are scripts, not a
    package); each call loads it anew."""
    import importlib.util

    def load(name: str):
        spec = importlib.util.spec_from_file_location(f"benchmark_{name}", os.path.join(_ROOT, "benchmarks",
                                                                                       f"{name}.py"))
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module

    return load


@pytest.fixture
def two_host_devices():
    """``run(code)``: run the Python ``code`` in a subprocess whose CPU backend has two host devices; a failure
    shows the subprocess's stderr."""
    import subprocess
    import sys

    def run(code: str):
        env = dict(os.environ, JAX_PLATFORMS="cpu",
                   XLA_FLAGS=os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2")
        result = subprocess.run([sys.executable, "-c", code], check=False, env=env, capture_output=True, text=True,
                                timeout=300)
        assert result.returncode == 0, result.stderr[-2000:]

    return run
