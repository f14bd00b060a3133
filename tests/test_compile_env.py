"""The env's compile-size rewrites (issue 22 item 6) keep every bit: each against the arithmetic it replaced."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import elbow_jax.env.tasks as tasks


def _family_as_before(u_fam, w):
    """The family pick as tasks.draw computed it before (a chain of compares per family, then ``w[fam] > 0``)."""
    total, acc, fam = jnp.sum(w), jnp.zeros((), u_fam.dtype), jnp.zeros((), jnp.int32)
    for i in range(len(tasks.FAMILIES) - 1):
        acc = acc + w[i]
        fam = fam + (u_fam * total >= acc).astype(jnp.int32)
    return jnp.where(w[fam] > 0, fam, jnp.argmax(w))


def _draw_family(u_fam, w):
    dist = tasks.TaskDistribution(weights=w)
    u = jnp.zeros(tasks.n_uniforms(dist), jnp.float32).at[0].set(u_fam)
    return tasks.draw(u, dist)[1]


def test_family_pick_equals_the_chain_it_replaced():
    # weights with zeros (the boundary rule), uneven floats, and u exactly at every cumulative boundary
    weights = [tasks.family("mixed").weights, tasks.family("reaches").weights,
               jnp.asarray([0.3, 0.0, 1.7, 0.2, 0.0, 0.9]), jnp.asarray([0.1, 0.2, 0.3, 0.0, 0.0, 0.0])]
    for w in weights:
        w = jnp.asarray(w, jnp.float32)
        cum = np.cumsum(np.asarray(w, np.float32)) / np.float32(np.sum(np.asarray(w, np.float32)))
        u = np.concatenate([np.linspace(0, 1, 257, endpoint=False, dtype=np.float32), cum.astype(np.float32),
                            np.nextafter(cum, 0).astype(np.float32)])
        u = jnp.asarray(np.clip(u, 0, np.nextafter(np.float32(1), 0)))
        got = jax.jit(jax.vmap(_draw_family, in_axes=(0, None)))(u, w)
        want = jax.jit(jax.vmap(_family_as_before, in_axes=(0, None)))(u, w)
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
        assert np.all(np.asarray(w)[np.asarray(got)] > 0)  # a zero-weight family is never drawn
