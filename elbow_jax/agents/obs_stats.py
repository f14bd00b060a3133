"""Running observation mean and variance (Chan's parallel update), kept in a learner's scan carry."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class ObsStats:
    """Running observation mean and variance over ``count`` observations."""

    mean: jax.Array
    var: jax.Array
    count: jax.Array


def init_stats(obs_dim: int) -> ObsStats:
    return ObsStats(jnp.zeros((obs_dim,), jnp.float32), jnp.ones((obs_dim,), jnp.float32), jnp.float32(1e-4))


def update_stats(s: ObsStats, x) -> ObsStats:
    """Chan's parallel update of ``s`` with the rows of ``x`` (n, obs_dim)."""
    n = jnp.float32(x.shape[0])
    b_mean, b_var = jnp.mean(x, 0), jnp.var(x, 0)
    delta, total = b_mean - s.mean, s.count + n
    m2 = s.var * s.count + b_var * n + delta ** 2 * s.count * n / total
    return ObsStats(s.mean + delta * n / total, m2 / total, total)


def normalize(stats: ObsStats, obs):
    return (obs - stats.mean) / jnp.sqrt(stats.var + 1e-8)
