"""Many patients at once, the patient axis innermost: :func:`rollout_patients` (the fast form of
:func:`elbow_jax.muscles.elbow.rollout` for a batch of patients) and its muscle-major helpers.

Why it is fast on XLA:CPU: each stage of RK4 compiles to one loop kernel over patients. XLA fuses an
expensive op (sqrt, divide, exp, tanh) into its consumer only when that op has a single user, so the
step is written that way: the state is one (2 + n, P) array, every muscle quantity an (n, P) array
(muscles in rows, patients innermost), the muscle sum six explicit row adds (a reduction would be a
kernel of its own), the moment arm in closed form from the hinge coefficients (no jvp), sqrt and rsqrt
of the same squared length taken separately (one cheap op more, one kernel less), and the per-muscle
constants (1 / l_opt, the passive curve's offset, ...) computed once before the time loop.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec

from elbow_jax.dynamics import rk4_substeps
import elbow_jax.muscles.curves as curves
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


def _row(v):
    """A (1, P) body leaf as (P,); scalars and (P,) as they are."""
    return jnp.squeeze(v, 0) if jnp.ndim(v) == 2 else jnp.asarray(v)


def _row_sum(x):
    """Σ over the rows of (n, P) as n - 1 explicit adds (fuses into the consumer; a reduce would not)."""
    total = x[0]
    for i in range(1, x.shape[0]):
        total = total + x[i]
    return total


def _hinge_length_and_slope(cos_t, sin_t, geom: geo.HingeGeometry):
    """(l_MT (m), d l_MT/dθ (m/rad)), each (n, P), of a muscle-major hinge geometry in closed form:
    d/dθ sqrt(A + B cos θ + C sin θ) = ½ (C cos θ - B sin θ) / sqrt(·)."""
    length, slope = geom.fixed_m, 0.0
    for k in range(geom.weight.shape[0]):
        sq = geom.sq_const_m2[k] + geom.sq_cos_m2[k] * cos_t + geom.sq_sin_m2[k] * sin_t
        # sqrt and rsqrt each with one user: a shared sqrt would end the kernel here
        length = length + geom.weight[k] * jnp.sqrt(sq)
        rate = 0.5 * (geom.sq_sin_m2[k] * cos_t - geom.sq_cos_m2[k] * sin_t)
        slope = slope + geom.weight[k] * rate * jax.lax.rsqrt(sq)
    return length, slope


def _degroote_constants(m: me.MuscleParams):
    """The loop-invariant per-muscle constants of :func:`_degroote_tension` (each (n, P) or scalar)."""
    l_opt = jnp.asarray(m.optimal_fiber_length_m)
    k_pe = curves.PASSIVE_KPE / jnp.asarray(m.passive_strain)
    offset = jnp.exp(k_pe * (curves.MIN_NORM_FIBER_LENGTH - 1.0))
    inv_denominator = 1.0 / (jnp.exp(curves.PASSIVE_KPE) - offset)
    return {"slack_m": m.tendon_slack_length_m, "height_sq_m2": (l_opt * jnp.sin(m.pennation_angle_rad)) ** 2,
            "inv_l_opt": 1.0 / l_opt, "inv_v_max": 1.0 / (m.max_contraction_velocity * l_opt),
            "inv_width": 1.0 / jnp.asarray(m.width_scale), "k_pe": k_pe, "passive_scale": inv_denominator,
            "passive_offset": offset * inv_denominator, "damping": m.fiber_damping, "force_n": m.max_isometric_force_n}


def _degroote_tension(length_m, velocity_mps, a, c):
    """Tendon force (N), (n, P): ``muscles.elbow._rigid_tendon_degroote``'s equations
    with the constants ``c`` of :func:`_degroote_constants` (the same curves, rearranged for fusion)."""
    along = length_m - c["slack_m"]
    fiber_sq = along * along + c["height_sq_m2"]
    cos_penn = along * jax.lax.rsqrt(fiber_sq)
    norm_length = jnp.sqrt(fiber_sq) * c["inv_l_opt"]
    norm_velocity = velocity_mps * cos_penn * c["inv_v_max"]
    x = (norm_length - 1.0) * c["inv_width"] + 1.0
    active = 0.0
    for b1, b2, b3, b4 in curves.ACTIVE_FL:
        active = active + b1 * jnp.exp(-0.5 * (x - b2) ** 2 / (b3 + b4 * x) ** 2)
    d1, d2, d3, d4 = curves.FORCE_VELOCITY
    velocity_factor = d1 * jnp.arcsinh(d2 * norm_velocity + d3) + d4
    passive = jnp.exp(c["k_pe"] * (norm_length - 1.0)) * c["passive_scale"] - c["passive_offset"]
    fiber = a * active * velocity_factor + passive + c["damping"] * norm_velocity
    return c["force_n"] * fiber * cos_penn


def _lengths(theta, cos_t, sin_t, geom, batched_geom):
    """(l_MT (m), d l_MT/dθ (m/rad)), each (n, P), at θ (P,): a hinge geometry in closed form,
    any other through a vmap of :func:`~elbow_jax.muscles.geometry.length_and_moment_arm`."""
    if isinstance(geom, geo.HingeGeometry):
        return _hinge_length_and_slope(cos_t, sin_t, geom)
    length_m, arm = jax.vmap(geo.length_and_moment_arm)(theta, batched_geom)
    return length_m.T, -arm.T


def _muscle_rates(x, tau, u, major, lengths, tension):
    """(θ̈ (P,), da/dt (n, P)) at the state ``x`` (2 + n, P): :func:`~elbow_jax.muscles.elbow.derivative`'s
    equations with ``lengths(θ) -> (l_MT, d l_MT/dθ)`` and ``tension(l_MT, v_MT, a) -> F``, each (n, P), and
    ``major`` the muscle-major params (body and gravity offset (1, P) or scalars, muscles (n, P) or (n, 1))."""
    theta, theta_dot, a = x[0], x[1], x[2:]
    length_m, slope = lengths(theta)
    velocity = slope * theta_dot  # -r θ̇ with r = -d l_MT/dθ
    force = tension(length_m, velocity, a)
    body = major.body
    gravity = _row(body.mass) * _row(body.gravity) * _row(body.length) * jnp.sin(theta + _row(major.gravity_offset_rad))
    net = tau - _row_sum(force * slope) - _row(body.damping) * theta_dot - gravity
    return net / _row(body.inertia), me.activation_derivative(u, a, major.muscles)


def _derivative(x, tau, u, major, batched_geom, constants):
    """dx/dt (2 + n, P) at the state ``x`` (2 + n, P): :func:`~elbow_jax.muscles.elbow.derivative`'s equations."""
    def lengths(theta):
        return _lengths(theta, jnp.cos(theta), jnp.sin(theta), major.geometry, batched_geom)

    def tension(length_m, velocity, a):
        if constants is not None:
            return _degroote_tension(length_m, velocity, a, constants)
        return me._mujoco_muscle(length_m, velocity, a, major.muscles)

    theta_ddot, da = _muscle_rates(x, tau, u, major, lengths, tension)
    return jnp.concatenate([x[1][None], theta_ddot[None], da], axis=0)


def _check_rigid(params):
    if getattr(params.muscles, "compliant_tendon", False):
        raise ValueError("rollout_patients models rigid tendons; compliant tendons run through muscles.elbow.rollout")


def rollout_patients(x0, taus, excitations, params: me.MuscleElbowParams, dt=0.002, n_substeps: int = 1,
                     final_only: bool = False):
    """:func:`~elbow_jax.muscles.elbow.rollout` for ``P`` patients at once, laid out for speed: ``params`` batched with
    the patient axis first on every leaf (as ``jax.vmap`` returns them), best with a
    :class:`~elbow_jax.muscles.geometry.HingeGeometry` (:func:`~elbow_jax.muscles.elbow.prepare`); rigid tendons.
    Internally the state is one (2 + n, P) array and each muscle quantity an (n, P) array (patients innermost),
    so that on XLA:CPU an RK4 stage is one fused loop over patients (see the module docstring). Same equations
    as :func:`~elbow_jax.muscles.elbow.rollout` (equal to float rounding).

    ``x0`` (2 + n,) or (P, 2 + n); ``taus`` (T,) or (T, P); ``excitations`` (T, n) or
    (T, P, n). Returns the states (T + 1, P, 2 + n), or only the last (P, 2 + n) with
    ``final_only``.
    """
    _check_rigid(params)
    n_patients = jnp.shape(jax.tree.leaves(params.body)[0])[0]
    major = jax.tree.map(lambda v: _muscle_major(v, n_patients), params)
    constants = _degroote_constants(major.muscles) if isinstance(major.muscles, me.MuscleParams) else None
    dtype = jnp.result_type(*jax.tree.leaves(params.muscles))
    x0 = jnp.broadcast_to(jnp.asarray(x0, dtype), (n_patients, jnp.shape(x0)[-1]))
    taus, excitations = jnp.asarray(taus, dtype), jnp.asarray(excitations, dtype)
    excitations = excitations[..., None] if excitations.ndim == 2 else jnp.swapaxes(excitations, 1, 2)  # (T, n, 1 | P)
    h = dt / n_substeps

    def body(x, inputs):
        tau, u = inputs
        f = lambda y: _derivative(y, tau, u, major, params.geometry, constants)  # noqa: E731
        x = rk4_substeps(f, x, h, n_substeps)
        return x, (None if final_only else x)

    last, xs = jax.lax.scan(body, x0.T, (taus, excitations))
    if final_only:
        return last.T
    return jnp.concatenate([x0[None], jnp.swapaxes(xs, 1, 2)], axis=0)


def rollout_patients_sharded(x0, taus, excitations, params: me.MuscleElbowParams, dt=0.002, n_substeps: int = 1,
                             final_only: bool = False, devices=None):
    """:func:`rollout_patients` with the patients split evenly over ``devices`` (default: every local device)
    by ``jax.shard_map``; the same arguments and result. On CPU, start JAX with one host device per core
    (``XLA_FLAGS=--xla_force_host_platform_device_count=2``) to run each share on its own core: XLA:CPU runs
    one program's small loop kernels on one thread. A patient count that does not divide is padded with
    copies of the last patient (cut from the result)."""
    _check_rigid(params)
    devices = list(jax.devices() if devices is None else devices)
    n_patients = jnp.shape(jax.tree.leaves(params.body)[0])[0]
    pad = (-n_patients) % len(devices)
    grow = lambda v: jnp.concatenate([v, jnp.repeat(v[-1:], pad, axis=0)]) if pad else v  # noqa: E731
    x0 = grow(jnp.broadcast_to(jnp.asarray(x0), (n_patients, jnp.shape(x0)[-1])))
    params = jax.tree.map(lambda v: grow(jnp.asarray(v)) if jnp.ndim(v) else jnp.asarray(v), params)
    taus, excitations = jnp.asarray(taus), jnp.asarray(excitations)
    taus = jnp.swapaxes(grow(jnp.swapaxes(taus, 0, 1)), 0, 1) if taus.ndim == 2 else taus
    excitations = jnp.swapaxes(grow(jnp.swapaxes(excitations, 0, 1)), 0, 1) if excitations.ndim == 3 else excitations
    split, whole = PartitionSpec("patients"), PartitionSpec()
    over_time = PartitionSpec(None, "patients")
    in_specs = (split, over_time if taus.ndim == 2 else whole, over_time if excitations.ndim == 3 else whole,
                jax.tree.map(lambda v: split if jnp.ndim(v) else whole, params))
    run = jax.shard_map(lambda x, t, u, p: rollout_patients(x, t, u, p, dt, n_substeps, final_only),
                        mesh=Mesh(np.asarray(devices), ("patients",)), in_specs=in_specs,
                        out_specs=split if final_only else over_time)
    out = run(x0, taus, excitations, params)
    return out[:n_patients] if final_only else out[:, :n_patients]


__all__ = ["rollout_patients", "rollout_patients_sharded"]
