"""gymnax-compatible action and observation spaces, used when gymnax is not imported."""

from __future__ import annotations

import sys

import jax
import jax.numpy as jnp


class Discrete:
    """``n`` integer actions, gymnax-compatible (``sample``, ``contains``, ``n``)."""

    def __init__(self, n: int):
        self.n, self.shape, self.dtype = n, (), jnp.int32

    def sample(self, key):
        return jax.random.randint(key, (), 0, self.n)

    def contains(self, x):
        return (x >= 0) & (x < self.n)


class Box:
    """Real vectors in ``[low, high]``, gymnax-compatible."""

    def __init__(self, low, high, shape, dtype=jnp.float32):
        self.low, self.high, self.shape, self.dtype = low, high, shape, dtype

    def sample(self, key):
        return jax.random.uniform(key, self.shape, minval=self.low, maxval=self.high)

    def contains(self, x):
        return jnp.all((x >= self.low) & (x <= self.high))


def _spaces_module():
    """gymnax's spaces if the caller has imported gymnax, else this module.

    gymnax wrappers check ``isinstance(space, gymnax.environments.spaces.Box)``;
    returning gymnax's classes when gymnax is already loaded satisfies them
    without making gymnax a dependency (or paying its import time).
    """
    spaces = sys.modules.get("gymnax.environments.spaces")
    return spaces if spaces is not None else sys.modules[__name__]
