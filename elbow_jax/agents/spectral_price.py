"""A differentiable training price on the torque's power above a cutoff (the exo suite's "power above 5 Hz").

The suites score ``power_above_5hz`` (:func:`elbow_jax.env.evaluate.power_fraction_above`): the share of the
power of the motor torque's ``rfft`` over an episode above 5 Hz. APG's loop sees one truncated window of
``T = unroll_steps`` steps at a time, which may straddle an episode's end, so the price is taken per window and
per episode segment: the window's motor torques (``info["torque"]``, N·m, after the actuator's delay, rate limit
and lag: the torque the suites score) are split where an episode ends; each segment of ``n`` steps is detrended
(the line through its first and last samples removed: the segment's periodic extension then has no jump, so a
ramp that the controller needs for tracking, or a slow sine cut mid-period, does not leak into the high bins) and projected onto the ``n``-point DFT's sines and cosines above ``hz`` (``k / (n·dt) > hz``);
the price is ``beta_hf · mean_envs(Σ_segments ‖P_hf D τ_seg‖²) / T``: the mean square (N·m)² per step of the
torque's part above the cutoff, weighted by ``beta_hf`` (1/(N·m)²), beside the reward's ``β τ²``.

The energy, not the share: at a given low-frequency torque they fall together, and the energy has no division
that a torque at rest (a held step's window) would make ill-conditioned. A window holds at most one episode end
(episodes at least as long as the window, as in every recipe). Built only when the hybrid's ``hf_price_hz > 0``
(:mod:`elbow_jax.agents.hybrid`); off, APG's loop is unchanged.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np


@functools.lru_cache(maxsize=8)
def segment_basis(T: int):
    """``(L, C, S, k_over_n)`` for segments of ``n = 0..T`` samples (float32): ``L[n]`` (2, T) the weights of the
    first and the last sample in the line through them (``1 - t/(n-1)``, ``t/(n-1)``; zero beyond ``n``; zero for
    ``n = 1``, whose one sample is all line), ``C[n]``, ``S[n]`` (K, T) the unit cosines and
    sines of the ``n``-point DFT's frequency indices ``k = 0..K-1`` (``K = T//2 + 1``; zero rows where ``k > n/2``
    or the vector vanishes), ``k_over_n[n, k] = k/n`` (cycles per sample)."""
    K = T // 2 + 1
    L, C, S = np.zeros((T + 1, 2, T)), np.zeros((T + 1, K, T)), np.zeros((T + 1, K, T))
    k_over_n = np.zeros((T + 1, K))
    for n in range(1, T + 1):
        t = np.arange(n, dtype=np.float64)
        if n > 1:
            L[n, :, :n] = np.stack([1 - t / (n - 1), t / (n - 1)])
        for k in range(1, min(K, n // 2 + 1)):
            for out, v in ((C, np.cos(2 * np.pi * k * t / n)), (S, np.sin(2 * np.pi * k * t / n))):
                norm = np.linalg.norm(v)
                out[n, k, :n] = v / norm if norm > 1e-6 * np.sqrt(n) else 0.0
            k_over_n[n, k] = k / n
    return tuple(np.asarray(a, np.float32) for a in (L, C, S, k_over_n))


def _segment_energy(x, n, basis, dt, hz):
    """Energy above ``hz`` of each env's detrended segment ``x[:n]`` (``x`` (n_envs, T), ``n`` (n_envs,) int)."""
    L, C, S, k_over_n = (jnp.asarray(a) for a in basis)
    ends = jnp.stack([x[:, 0], jnp.take_along_axis(x, jnp.maximum(n - 1, 0)[:, None], 1)[:, 0]], 1)  # (n_envs, 2)
    y = jnp.where(jnp.arange(x.shape[1])[None, :] < n[:, None], x - jnp.einsum("ejt,ej->et", L[n], ends), 0.0)
    high = (k_over_n[n] / dt > hz).astype(x.dtype)        # (n_envs, K)
    proj = lambda B: jnp.einsum("ekt,et->ek", B[n], y)
    return jnp.sum(high * (proj(C) ** 2 + proj(S) ** 2), -1)


def hf_energy(torque, done, dt, hz: float):
    """Per env, the energy (N·m)²·steps of the window's torque above ``hz`` Hz, summed over its episode segments.

    ``torque``, ``done``: (T, n_envs), the motor torque of each step and whether the episode ended at it (the
    steps up to and including the first ``done`` are one segment, the rest the next)."""
    T = torque.shape[0]
    basis, x = segment_basis(T), jnp.swapaxes(torque, 0, 1)  # (n_envs, T)
    ended = jnp.any(done, 0)
    a = jnp.where(ended, jnp.argmax(done, 0) + 1, T)
    t = jnp.arange(T)
    first = jnp.where(t[None, :] < a[:, None], x, 0.0)
    rest = jnp.take_along_axis(x, (t[None, :] + a[:, None]) % T, 1)
    rest = jnp.where(t[None, :] < (T - a)[:, None], rest, 0.0)
    return _segment_energy(first, a, basis, dt, hz) + _segment_energy(rest, T - a, basis, dt, hz)


def make_price(hz: float):
    """``price(torque, done, hp) -> beta_hf · mean_envs(hf_energy) / T`` for APG's loop (``hp.beta_hf``, ``hp.env.dt``;
    ``torque`` (T, n_envs, ...): its first action entry)."""

    def price(torque, done, hp):
        tau = jnp.reshape(torque, torque.shape[:2] + (-1,))[..., 0]
        return hp.beta_hf * jnp.mean(hf_energy(tau, done, hp.env.dt, hz)) / tau.shape[0]

    return price
