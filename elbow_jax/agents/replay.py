"""One-array circular replay buffer for transitions of any observation and action width.

Row layout (``layout(obs_dim, action_dim)``): obs | action | reward | next_obs | terminated.
``next_obs`` is the true successor, ``info["final_observation"]`` at a
truncation, so time limits bootstrap; ``terminated`` alone stops bootstrapping.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class Layout(NamedTuple):
    """Column slices of a buffer row."""

    obs: slice
    action: slice
    reward: int
    next_obs: slice
    terminated: int
    width: int


def layout(obs_dim: int, action_dim: int) -> Layout:
    """The row layout for ``obs_dim``-wide observations and ``action_dim``-wide actions."""
    a0 = obs_dim
    r = a0 + action_dim
    n0 = r + 1
    t = n0 + obs_dim
    return Layout(slice(0, obs_dim), slice(a0, r), r, slice(n0, t), t, t + 1)


def rows(lay: Layout, obs, action, reward, next_obs, terminated):
    """Transitions ``(n, ...)`` packed as ``(n, lay.width)`` float32 rows."""
    n = obs.shape[0]
    action = jnp.reshape(action, (n, -1)).astype(jnp.float32)
    return jnp.concatenate([obs, action, reward[:, None], next_obs, terminated[:, None].astype(jnp.float32)], -1)


def unpack(lay: Layout, batch):
    """``(obs, action, reward, next_obs, terminated)`` of packed rows (action stays float)."""
    return (batch[:, lay.obs], batch[:, lay.action], batch[:, lay.reward], batch[:, lay.next_obs],
            batch[:, lay.terminated])


def buffer_add(buffer, new_rows, write_index):
    """Write ``new_rows`` (n, width) at circular positions starting at ``write_index``."""
    idx = (write_index + jnp.arange(new_rows.shape[0])) % buffer.shape[0]
    return buffer.at[idx].set(new_rows)


def buffer_gather(buffer, u, n_valid):
    """Rows ``floor(u · n_valid)`` for uniforms ``u`` in [0, 1): a uniform draw over the stored rows.

    Training loops draw ``u`` for a whole episode at once and gather here.
    """
    return buffer[jnp.minimum((u * n_valid).astype(jnp.int32), n_valid - 1)]


def buffer_sample(key, buffer, n_valid, batch_size):
    """Uniform minibatch over the first ``n_valid`` rows (the stored transitions)."""
    return buffer_gather(buffer, jax.random.uniform(key, (batch_size,)), n_valid)
