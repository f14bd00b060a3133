"""A planar two-link shoulder-elbow arm in the sagittal plane, under gravity.

State ``x = [q1, q2, q̇1, q̇2]`` (rad, rad/s) with any leading batch shape: ``q1`` the
shoulder angle of the upper arm from hanging straight down (absolute), ``q2`` the elbow
angle of the forearm relative to the upper arm (0 = straight; positive = flexion, the same
sense as ``q1``). Torques ``tau = [τ1, τ2]`` in N·m, shape ``(..., 2)``. The model is

    M(q) q̈ + C(q, q̇) q̇ + G(q) + B q̇ + K (q - q_rest) = τ

(Spong, Hutchinson & Vidyasagar, *Robot Modeling and Control*, the planar elbow manipulator,
with the angle measured from the downward vertical; ``tests/test_arm.py`` re-derives M, C
and G from the Lagrangian by automatic differentiation). Every function is pure, jittable,
vmappable and differentiable in ``x``, ``tau`` and every field of :class:`ArmParams`, in
float32 and float64. Nothing here knows about RL. Joint limits are data here, applied by
the env (:func:`apply_joint_limits`), never inside the smooth dynamics.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

import elbow_jax.dynamics as dynamics
import elbow_jax.dynamics.anthropometry as anthropometry
from elbow_jax.dynamics import INTEGRATORS

_UA = anthropometry.upper_arm(75.0, 1.75)
_FH = anthropometry.forearm_hand(75.0, 1.75)


@struct.dataclass
class ArmParams:
    """Physical parameters; defaults: a 75 kg, 1.75 m subject (Winter's tables).

    Attributes:
      m1, l1, lc1, I1: upper-arm mass (kg), length (m), COM distance from the shoulder (m),
        inertia about its COM (kg·m²).
      m2, l2, lc2, I2: forearm-hand mass, length (elbow to wrist; the "hand" point), COM
        distance from the elbow, inertia about its COM.
      b1, b2: passive viscous damping of shoulder and elbow, N·m·s/rad.
      k1, k2: passive stiffness, N·m/rad, about ``q1_rest``, ``q2_rest`` (rad).
      gravity: m/s² (0 allowed: a horizontal plane).
      q1_min, q1_max, q2_min, q2_max: joint range in rad (shoulder -60° to 180°,
        elbow 0 to 150°), used by the env's optional inelastic stops.
    """

    m1: float = _UA.mass_kg
    l1: float = _UA.length_m
    lc1: float = _UA.com_m
    I1: float = _UA.inertia_com_kgm2
    m2: float = _FH.mass_kg
    l2: float = _FH.length_m
    lc2: float = _FH.com_m
    I2: float = _FH.inertia_com_kgm2
    b1: float = anthropometry.SHOULDER_DAMPING
    b2: float = anthropometry.ELBOW_DAMPING
    k1: float = 0.0
    k2: float = 0.0
    q1_rest: float = 0.0
    q2_rest: float = 0.0
    gravity: float = 9.81
    q1_min: float = -np.pi / 3
    q1_max: float = np.pi
    q2_min: float = 0.0
    q2_max: float = 2.6

    def validate(self) -> "ArmParams":
        """Raise ``ValueError`` naming the first invalid field; return self."""
        for name in ("m1", "l1", "lc1", "I1", "m2", "l2", "lc2", "I2"):
            dynamics._check_positive(f"ArmParams.{name}", getattr(self, name))
        for name in ("b1", "b2", "k1", "k2", "gravity"):
            _check_nonnegative(f"ArmParams.{name}", getattr(self, name))
        for name in ("q1_rest", "q2_rest", "q1_min", "q1_max", "q2_min", "q2_max"):
            dynamics._check_finite(f"ArmParams.{name}", getattr(self, name))
        for low, high in (("q1_min", "q1_max"), ("q2_min", "q2_max")):
            if np.any(np.asarray(getattr(self, low)) >= np.asarray(getattr(self, high))):
                raise ValueError(f"ArmParams.{low} must be < ArmParams.{high}")
        return self


def _check_nonnegative(name: str, value) -> None:
    dynamics._check_finite(name, value)
    if not isinstance(value, jax.core.Tracer) and np.any(np.asarray(value) < 0):
        raise ValueError(f"{name} must be >= 0, got {value!r}")


def _sin(a):
    return dynamics.sin(a)  # float32: the vectorizing polynomial of the 1-DOF model


def _cos(a):
    a = jnp.asarray(a)
    return dynamics.sin(a + np.asarray(np.pi / 2, a.dtype)) if a.dtype == jnp.float32 else jnp.cos(a)


def _terms(q1, q2, p: ArmParams):
    """(M11, M12, M22, h, G1, G2) at the angles; h = m2 l1 lc2 sin q2."""
    c2 = _cos(q2)
    a = p.I2 + p.m2 * p.lc2**2
    m12 = a + p.m2 * p.l1 * p.lc2 * c2
    m11 = p.I1 + p.m1 * p.lc1**2 + p.m2 * p.l1**2 + a + 2.0 * p.m2 * p.l1 * p.lc2 * c2
    h = p.m2 * p.l1 * p.lc2 * _sin(q2)
    g12 = p.gravity * p.m2 * p.lc2 * _sin(q1 + q2)
    g1 = p.gravity * (p.m1 * p.lc1 + p.m2 * p.l1) * _sin(q1) + g12
    return m11, m12, a, h, g1, g12


def mass_matrix(q, params: ArmParams = ArmParams()):
    """M(q) in kg·m², shape ``(..., 2, 2)``, for angles ``q = [q1, q2]``."""
    m11, m12, m22, *_ = _terms(q[..., 0], q[..., 1], params)
    m22 = jnp.broadcast_to(m22, m11.shape)
    return jnp.stack([jnp.stack([m11, m12], -1), jnp.stack([m12, m22], -1)], -2)


def coriolis(q, q_dot, params: ArmParams = ArmParams()):
    """Coriolis and centrifugal torques C(q, q̇) q̇ in N·m, shape ``(..., 2)``."""
    h = params.m2 * params.l1 * params.lc2 * _sin(q[..., 1])
    qd1, qd2 = q_dot[..., 0], q_dot[..., 1]
    return jnp.stack([-h * qd2 * (2.0 * qd1 + qd2), h * qd1**2], -1)


def gravity_torque(q, params: ArmParams = ArmParams()):
    """Gravity load G(q) in N·m, shape ``(..., 2)``."""
    *_, g1, g2 = _terms(q[..., 0], q[..., 1], params)
    return jnp.stack([g1, g2], -1)


def passive_torque(q, q_dot, params: ArmParams = ArmParams()):
    """Joint damping and stiffness B q̇ + K (q - q_rest) in N·m, shape ``(..., 2)``."""
    return jnp.stack([
        params.b1 * q_dot[..., 0] + params.k1 * (q[..., 0] - params.q1_rest),
        params.b2 * q_dot[..., 1] + params.k2 * (q[..., 1] - params.q2_rest),
    ], -1)


def _bias(q1, q2, qd1, qd2, p: ArmParams):
    """(M11, M12, M22, n1, n2): n = C q̇ + G + B q̇ + K (q - q_rest), per component."""
    m11, m12, m22, h, g1, g2 = _terms(q1, q2, p)
    n1 = -h * qd2 * (2.0 * qd1 + qd2) + g1 + p.b1 * qd1 + p.k1 * (q1 - p.q1_rest)
    n2 = h * qd1**2 + g2 + p.b2 * qd2 + p.k2 * (q2 - p.q2_rest)
    return m11, m12, m22, n1, n2


def inverse_dynamics(q, q_dot, q_ddot, params: ArmParams = ArmParams()):
    """Torques (N·m, ``(..., 2)``) that produce accelerations ``q_ddot`` (rad/s²) at (q, q̇)."""
    m11, m12, m22, n1, n2 = _bias(q[..., 0], q[..., 1], q_dot[..., 0], q_dot[..., 1], params)
    a1, a2 = q_ddot[..., 0], q_ddot[..., 1]
    return jnp.stack([m11 * a1 + m12 * a2 + n1, m12 * a1 + m22 * a2 + n2], -1)


def derivative(x, tau, params: ArmParams = ArmParams()):
    """Time derivative ``[q̇1, q̇2, q̈1, q̈2]`` of ``x`` under torques ``tau`` (N·m, ``(..., 2)``)."""
    tau = jnp.asarray(tau)
    out = derivative_split((x[..., 0], x[..., 1], x[..., 2], x[..., 3]), (tau[..., 0], tau[..., 1]), params)
    return jnp.stack(out, -1)


def derivative_split(s, tau, params: ArmParams = ArmParams()):
    """:func:`derivative` on components: ``s = (q1, q2, q̇1, q̇2)``, ``tau = (τ1, τ2)``, tuples out."""
    q1, q2, qd1, qd2 = s
    m11, m12, m22, n1, n2 = _bias(q1, q2, qd1, qd2, params)
    r1, r2 = tau[0] - n1, tau[1] - n2
    det = m11 * m22 - m12 * m12  # > 0: M is positive definite
    return qd1, qd2, (m22 * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det


def _integrate(f, x, dt, integrator):
    """One step of ``x' = f(x)`` for an array ``x`` (..., 4) or a 4-tuple of components."""
    axpy = lambda a, k, h: jax.tree.map(lambda ai, ki: ai + h * ki, a, k)
    if integrator == "rk4":
        return dynamics.rk4_substeps(f, x, dt, 1)
    if integrator == "euler":
        return axpy(x, f(x), dt)
    if integrator == "semi_implicit_euler":
        if isinstance(x, tuple):
            acc = f(x)[2:]
            qd = tuple(v + dt * a for v, a in zip(x[2:], acc))
            return tuple(q + dt * v for q, v in zip(x[:2], qd)) + qd
        qd = x[..., 2:] + dt * f(x)[..., 2:]
        return jnp.concatenate([x[..., :2] + dt * qd, qd], -1)
    raise ValueError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")


def step(x, tau, params: ArmParams = ArmParams(), dt=0.01, integrator: str = "rk4"):
    """Advance ``x`` by ``dt`` seconds holding ``tau`` constant (zero-order hold).

    ``integrator`` (static): ``"euler"``, ``"semi_implicit_euler"`` (velocities first,
    then angles with the new velocities) or ``"rk4"`` (the default).
    """
    return _integrate(lambda x: derivative(x, tau, params), x, dt, integrator)


def step_split(s, tau, params: ArmParams = ArmParams(), dt=0.01, integrator: str = "rk4"):
    """:func:`step` on components (``s = (q1, q2, q̇1, q̇2)``, ``tau = (τ1, τ2)``; tuple out).

    Same arithmetic. Under vmap this keeps each component a contiguous array: a batch of
    (n, 4) states stacked and sliced every stage ran 2-5x slower on XLA:CPU.
    """
    return _integrate(lambda s: derivative_split(s, tau, params), tuple(s), dt, integrator)


def rollout(x0, taus, params: ArmParams = ArmParams(), dt=0.01, integrator: str = "rk4"):
    """Simulate torques ``taus`` (shape ``(T, *batch, 2)``) from ``x0`` (``(*batch, 4)``).

    Returns the trajectory, shape ``(T + 1, *batch, 4)``: ``x0`` first.
    """
    if integrator not in INTEGRATORS:
        raise ValueError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")
    return dynamics.scan_rollout(lambda x, tau: step(x, tau, params, dt, integrator), x0, jnp.asarray(taus))


def mechanical_energy(x, params: ArmParams = ArmParams()):
    """Kinetic + gravitational + elastic energy in J; zero at rest hanging down with K = 0.

    Conserved when b1 = b2 = 0 and τ = 0; with damping it never increases.
    """
    q1, q2, qd1, qd2 = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
    m11, m12, m22, *_ = _terms(q1, q2, params)
    kinetic = 0.5 * (m11 * qd1**2 + 2.0 * m12 * qd1 * qd2 + m22 * qd2**2)
    p = params
    potential = p.gravity * ((p.m1 * p.lc1 + p.m2 * p.l1) * (1.0 - jnp.cos(q1))
                             + p.m2 * p.lc2 * (1.0 - jnp.cos(q1 + q2)))
    elastic = 0.5 * (p.k1 * (q1 - p.q1_rest) ** 2 + p.k2 * (q2 - p.q2_rest) ** 2)
    return kinetic + potential + elastic


def forward_kinematics(q, params: ArmParams = ArmParams()):
    """(elbow, hand) positions in m, each ``(..., 2)`` as ``[x forward, y up]`` from the
    shoulder; the "hand" point is the distal end of link 2 (``l2`` from the elbow)."""
    q1, q12 = q[..., 0], q[..., 0] + q[..., 1]
    elbow = jnp.stack([params.l1 * jnp.sin(q1), -params.l1 * jnp.cos(q1)], -1)
    hand = elbow + jnp.stack([params.l2 * jnp.sin(q12), -params.l2 * jnp.cos(q12)], -1)
    return elbow, hand


def jacobian(q, params: ArmParams = ArmParams()):
    """∂hand/∂q in m/rad, shape ``(..., 2, 2)`` (rows x, y; columns q1, q2)."""
    q1, q12 = q[..., 0], q[..., 0] + q[..., 1]
    c1, s1 = params.l1 * jnp.cos(q1), params.l1 * jnp.sin(q1)
    c12, s12 = params.l2 * jnp.cos(q12), params.l2 * jnp.sin(q12)
    return jnp.stack([jnp.stack([c1 + c12, c12], -1), jnp.stack([s1 + s12, s12], -1)], -2)


def inverse_kinematics(hand, params: ArmParams = ArmParams()):
    """Angles ``[q1, q2]`` (rad, elbow flexed: q2 >= 0) that put the hand at ``hand``
    (m, ``(..., 2)``); points out of reach are pulled onto the reachable annulus."""
    x, y = hand[..., 0], hand[..., 1]
    r2 = x**2 + y**2
    c2 = jnp.clip((r2 - params.l1**2 - params.l2**2) / (2.0 * params.l1 * params.l2), -1.0, 1.0)
    q2 = jnp.arccos(c2)
    # hand direction from straight down is atan2(x, -y); link 2 bends it by the offset angle
    q1 = jnp.arctan2(x, -y) - jnp.arctan2(params.l2 * jnp.sin(q2), params.l1 + params.l2 * c2)
    return jnp.stack([q1, q2], -1)


def apply_joint_limits(x, params: ArmParams = ArmParams()):
    """Inelastic stops: angles clipped to the range, velocity into a limit set to zero."""
    return jnp.stack(apply_joint_limits_split(tuple(x[..., i] for i in range(4)), params), -1)


def apply_joint_limits_split(s, params: ArmParams = ArmParams()):
    """:func:`apply_joint_limits` on the components ``(q1, q2, q̇1, q̇2)`` (tuple out)."""
    out = []
    for i, (lo, hi) in enumerate(((params.q1_min, params.q1_max), (params.q2_min, params.q2_max))):
        q, qd = s[i], s[2 + i]
        into = ((q <= lo) & (qd < 0)) | ((q >= hi) & (qd > 0))
        out.append((jnp.clip(q, lo, hi), jnp.where(into, 0.0, qd)))
    return out[0][0], out[1][0], out[0][1], out[1][1]


def arm_subject(body_mass_kg, height_m, **overrides):
    """The two-link shoulder-elbow arm (:class:`ArmParams`) of a subject.

    Link 1 is the upper arm, link 2 the forearm and hand (inertias about each COM);
    ``overrides`` set the remaining fields (damping, stiffness, q_rest, gravity).
    Shapes of ``body_mass_kg`` and ``height_m`` broadcast; the result batches with them.
    """
    ua, fh = anthropometry.upper_arm(body_mass_kg, height_m), anthropometry.forearm_hand(body_mass_kg, height_m)
    return ArmParams(
        m1=ua.mass_kg, l1=ua.length_m, lc1=ua.com_m, I1=ua.inertia_com_kgm2,
        m2=fh.mass_kg, l2=fh.length_m, lc2=fh.com_m, I2=fh.inertia_com_kgm2,
        **overrides,
    )
