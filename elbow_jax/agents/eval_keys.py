"""The in-scan evaluation's PRNG keys as NumPy constants: ``jax.random``'s threefry2x32 ``split`` and ``fold_in``
written out in NumPy, bit for bit, so a training program holds the evaluation's fixed keys as constants.

Why: the evaluation's keys depend on :data:`elbow_jax.agents.evaluation.EVAL_SEED` and the batch size alone, yet
drawn with ``jax.random`` inside a jitted training program every derivation is a rolled threefry loop XLA compiles
(the suite-family batch: a fold-in and a split per family and the episodes' splits, ~1,400 of APG exo's ``run``'s
18,980 optimized HLO instructions), and drawn with jax eagerly at trace time they cost 1.2-1.5 CPU s of compiling
those loops anyway. Here they cost microseconds. Keys are ``(..., 2)`` uint32 arrays (``jax.random.PRNGKey``'s
raw layout); :func:`available` says whether this process's jax draws keys this way (the default threefry2x32
implementation, raw uint32 keys), else the caller keeps ``jax.random`` (tests/test_eval_compile checks the
equality in both ``jax_threefry_partitionable`` modes).
"""

from __future__ import annotations

import numpy as np

_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))
_PARITY = np.uint32(0x1BD11BDA)


def available() -> bool:
    """Whether jax's keys are threefry2x32 raw uint32 pairs (the default), the keys this module reproduces."""
    import jax

    return (jax.config.jax_default_prng_impl == "threefry2x32" and not jax.config.jax_enable_custom_prng)


def mode() -> bool:
    """What the keys depend on besides the seed: ``jax_threefry_partitionable`` (a cache key for callers)."""
    import jax

    return bool(jax.config.jax_threefry_partitionable)


def _rotl(x, d: int):
    return (x << np.uint32(d)) | (x >> np.uint32(32 - d))


def threefry2x32(k1, k2, x1, x2):
    """The 20-round threefry2x32 block of ``(x1, x2)`` under the key ``(k1, k2)`` (uint32 arrays, broadcast), as
    jax's ``threefry2x32_p`` computes it (Random123's rotations and key schedule)."""
    k1, k2, x1, x2 = (np.asarray(a, np.uint32) for a in (k1, k2, x1, x2))
    ks = (k1, k2, k1 ^ k2 ^ _PARITY)
    x = [x1 + ks[0], x2 + ks[1]]
    with np.errstate(over="ignore"):
        for i in range(5):
            for r in _ROTATIONS[i % 2]:
                x[0] = x[0] + x[1]
                x[1] = _rotl(x[1], r) ^ x[0]
            x = [x[0] + ks[(i + 1) % 3], x[1] + ks[(i + 2) % 3] + np.uint32(i + 1)]
    return x[0], x[1]


def split(key, num: int):
    """``jax.random.split(key, num)`` of one raw key ``(2,)`` uint32: ``(num, 2)`` uint32."""
    key = np.asarray(key, np.uint32)
    if mode():  # the flat index as a 64-bit counter, (high, low) words
        idx = np.arange(num, dtype=np.uint64)
        y1, y2 = threefry2x32(key[0], key[1], (idx >> np.uint64(32)).astype(np.uint32),
                              (idx & np.uint64(0xFFFFFFFF)).astype(np.uint32))
        return np.stack([y1, y2], axis=-1)
    counts = np.arange(2 * num, dtype=np.uint32)  # the original scheme: iota(2 num), halves as the two words
    y1, y2 = threefry2x32(key[0], key[1], counts[:num], counts[num:])
    return np.concatenate([y1, y2]).reshape(num, 2)


def fold_in(key, data: int):
    """``jax.random.fold_in(key, data)`` of one raw key ``(2,)`` uint32 and a uint32 ``data``: ``(2,)`` uint32."""
    key = np.asarray(key, np.uint32)
    y1, y2 = threefry2x32(key[0], key[1], np.uint32(0), np.uint32(data))  # threefry_seed(data) = (0, data)
    return np.stack([y1, y2])


def prng_key(seed: int):
    """``jax.random.PRNGKey(seed)``'s raw ``(2,)`` uint32 for a seed in ``[0, 2**32)``."""
    if not 0 <= int(seed) < 2**32:
        raise ValueError(f"seed must be in [0, 2**32), got {seed!r}")
    return np.asarray([0, int(seed)], np.uint32)


def split_each(keys):
    """``jax.vmap(jax.random.split)(keys)`` for ``(..., 2)`` raw keys: ``(..., 2, 2)`` (each key's two halves)."""
    keys = np.asarray(keys, np.uint32)
    flat = keys.reshape(-1, 2)
    return np.stack([split(k, 2) for k in flat]).reshape(keys.shape[:-1] + (2, 2))
