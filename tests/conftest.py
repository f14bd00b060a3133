"""Shared fixtures: float64 without leaking x64 into other test modules."""

import jax
import pytest


@pytest.fixture
def x64():
    """Enable jax x64 for one test and restore the previous setting afterwards."""
    with jax.enable_x64(True):
        yield
