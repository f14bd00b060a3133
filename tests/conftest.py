"""Shared fixtures: float64 without leaking x64 into other test modules; one compilation cache per test session.

Many tests build the same program again (a fresh ``make_train`` closure, a command line run in a subprocess), and
XLA:CPU compilation is most of their time. The session shares one JAX persistent compilation cache, in-process and
with every subprocess (``JAX_COMPILATION_CACHE_DIR`` and the command lines' ``ELBOW_JAX_CACHE_DIR``): it starts
empty at every session, so a run measures a fresh machine, and the controller process removes it at the end.
Set ``ELBOW_JAX_TEST_CACHE=0`` to run without it.
"""

import os
import shutil
import tempfile

import jax
import pytest


_SESSION_VAR = "ELBOW_JAX_TEST_SESSION_CACHE"


def pytest_configure(config):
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
