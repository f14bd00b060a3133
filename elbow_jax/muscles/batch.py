"""Many patients at once, the patient axis innermost: :func:`rollout_patients` (the fast form of
:func:`elbow_jax.muscles.elbow.rollout` for a batch of patients) and its muscle-major helpers."""

from __future__ import annotations

import jax
import jax.numpy as jnp

import elbow_jax.muscles.elbow as me
import elbow_jax.muscles.geometry as geo


def _muscle_major(v, n_patients):
    """A leaf of patient-batched params, (P,) or (P, ...), with the patient axis moved last
    (P -> (1, P), (P, n) -> (n, P), (P, n, M) -> (M, n, P)): each muscle a row of patients."""
    v = jnp.asarray(v)
    if v.ndim == 0:
        return v
    if v.shape[0] != n_patients:
        raise ValueError(f"every params leaf needs the patient axis first (P = {n_patients}), got {v.shape}")
    return v[None] if v.ndim == 1 else jnp.transpose(v, tuple(range(v.ndim - 1, 0, -1)) + (0,))


def _major_lengths(theta, geom, batched_geom):
    """(l_MT, r), each (n, P), at θ (P,): a hinge geometry in muscle-major layout directly,
    any other through a vmap over the patient-first geometry (then transposed)."""
    if isinstance(geom, geo.HingeGeometry):
        def length(t):
            c, s = jnp.cos(t), jnp.sin(t)
            seg = jnp.sqrt(geom.sq_const_m2 + geom.sq_cos_m2 * c + geom.sq_sin_m2 * s)  # (M, n, P)
            return geom.fixed_m + (geom.weight[0] * seg[0] if seg.shape[0] == 1 else jnp.sum(geom.weight * seg, 0))

        length_m, dl = jax.jvp(length, (theta,), (jnp.ones_like(theta),))
        return length_m, -dl
    length_m, arm = jax.vmap(geo.length_and_moment_arm)(theta, batched_geom)
    return length_m.T, arm.T


def _major_derivative(th, thd, a, tau, u, major, batched_geom):
    """(θ̇, θ̈, da/dt) with θ, θ̇ (P,) and activations (n, P): :func:`~elbow_jax.muscles.elbow.derivative`'s equations."""
    length_m, arm = _major_lengths(th, major.geometry, batched_geom)
    velocity = -arm * thd
    if isinstance(major.muscles, me.MuscleParams):
        force = me._rigid_tendon_degroote(length_m, velocity, a, major.muscles)
    else:
        force = me._mujoco_muscle(length_m, velocity, a, major.muscles)
    body = major.body
    offset = jnp.squeeze(major.gravity_offset_rad, 0) if jnp.ndim(major.gravity_offset_rad) == 2 else major.gravity_offset_rad
    sq = lambda v: jnp.squeeze(v, 0) if jnp.ndim(v) == 2 else v  # noqa: E731  (1, P) -> (P,)
    gravity = sq(body.mass) * sq(body.gravity) * sq(body.length) * jnp.sin(th + offset)
    net = tau + jnp.sum(force * arm, axis=0) - sq(body.damping) * thd - gravity
    return thd, net / sq(body.inertia), me.activation_derivative(u, a, major.muscles)


def rollout_patients(x0, taus, excitations, params: me.MuscleElbowParams, dt=0.002, n_substeps: int = 1,
                     final_only: bool = False):
    """:func:`~elbow_jax.muscles.elbow.rollout` for ``P`` patients at once, laid out for speed: ``params`` batched with
    the patient axis first on every leaf (as ``jax.vmap`` returns them), best with a
    :class:`~elbow_jax.muscles.geometry.HingeGeometry` (:func:`~elbow_jax.muscles.elbow.prepare`); internally each
    muscle quantity is an (n, P) array (patients innermost, all muscles in one array op) and
    the state a tuple, so a step is a few fused loops over patients rather than many small
    (P, n) kernels. Same equations as :func:`~elbow_jax.muscles.elbow.rollout` (equal to float rounding).

    ``x0`` (2 + n,) or (P, 2 + n); ``taus`` (T,) or (T, P); ``excitations`` (T, n) or
    (T, P, n). Returns the states (T + 1, P, 2 + n), or only the last (P, 2 + n) with
    ``final_only``.
    """
    n_patients = jnp.shape(jax.tree.leaves(params.body)[0])[0]
    major = jax.tree.map(lambda v: _muscle_major(v, n_patients), params)
    batched_geom = params.geometry
    dtype = jnp.result_type(*jax.tree.leaves(params.muscles))
    x0 = jnp.broadcast_to(jnp.asarray(x0, dtype), (n_patients, jnp.shape(x0)[-1]))
    state = (x0[:, 0], x0[:, 1], x0[:, 2:].T)
    taus, excitations = jnp.asarray(taus, dtype), jnp.asarray(excitations, dtype)
    h = dt / n_substeps

    def pack(x):
        return jnp.concatenate([x[0][:, None], x[1][:, None], x[2].T], axis=1)

    def body(x, inputs):
        tau, u = inputs
        u = u[:, None] if u.ndim == 1 else u.T
        f = lambda y: _major_derivative(*y, tau, u, major, batched_geom)  # noqa: E731
        axpy = lambda y, k, c: tuple(yy + c * kk for yy, kk in zip(y, k))  # noqa: E731
        for _ in range(n_substeps):
            k1 = f(x)
            k2 = f(axpy(x, k1, 0.5 * h))
            k3 = f(axpy(x, k2, 0.5 * h))
            k4 = f(axpy(x, k3, h))
            x = tuple(y + (h / 6.0) * (a + 2.0 * b + 2.0 * c + d) for y, a, b, c, d in zip(x, k1, k2, k3, k4))
        return x, (None if final_only else pack(x))

    last, xs = jax.lax.scan(body, state, (taus, excitations))
    if final_only:
        return pack(last)
    return jnp.concatenate([x0[None], xs], axis=0)


__all__ = ["rollout_patients"]
