"""Cheap counter-based uniform draws from a JAX key (integer hashes that fuse into the env step).

``uniform_from_key`` is the env's reset draw since the paper MDP; ``hash_uniforms`` the
per-episode task, patient and noise draws. Both hash ``jax.random.key_data(key)``, so
any key implementation works; split keys as usual.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def _fmix32(h):
    """murmur3's 32-bit finaliser: a bijection of uint32 with full avalanche."""
    h = h ^ (h >> 16)
    h = h * jnp.uint32(0x85EBCA6B)
    h = h ^ (h >> 13)
    h = h * jnp.uint32(0xC2B2AE35)
    return h ^ (h >> 16)


def uniform_from_key(key, shape, dtype=float):
    """Floats in [0, 1) of ``shape`` (static, small), with 24-bit resolution, from ``key``.

    Hashes the key's words (``jax.random.key_data``; any key implementation,
    typed or legacy ``uint32[2]``) with a counter per element. A few integer
    ops that fuse into the caller's kernel; one key gives one draw, so split
    keys as usual.
    """
    words = jnp.asarray(jax.random.key_data(key), jnp.uint32)
    h = (jnp.arange(int(np.prod(shape)), dtype=jnp.uint32) + jnp.uint32(1)) * jnp.uint32(0x9E3779B9)
    for i in range(words.shape[-1]):
        h = _fmix32(h ^ words[..., i, None])
    u = (h >> 8).astype(jnp.result_type(dtype)) * (2.0**-24)
    return u.reshape(words.shape[:-1] + tuple(shape))


def hash_uniforms(key, n: int, salt: int):
    """``n`` floats in [0, 1) with 16-bit resolution from ``key`` and a ``salt`` (one stream per use).

    The key's words are hashed once into a seed, then each counter once, giving
    two floats per hash: a quarter of :func:`uniform_from_key`'s hashes for long draws.
    """
    words = jnp.asarray(jax.random.key_data(key), jnp.uint32)
    h = jnp.uint32((0x85EBCA77 * (salt + 1)) & 0xFFFFFFFF)
    for i in range(words.shape[-1]):
        h = _fmix32(h ^ words[..., i])
    m = (n + 1) // 2
    c = (jnp.arange(m, dtype=jnp.uint32) + jnp.uint32(1)) * jnp.uint32(0x9E3779B9)
    g = _fmix32(h[..., None] + c)
    bits = jnp.concatenate([g >> 16, g & jnp.uint32(0xFFFF)], axis=-1)[..., :n]
    return bits.astype(jnp.result_type(float)) * (2.0**-16)
