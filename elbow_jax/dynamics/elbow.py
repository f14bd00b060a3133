"""The elbow as a differentiable 1-DOF model: I θ̈ + b θ̇ + m g l sin θ = τ.

State ``x = [theta (rad), theta_dot (rad/s)]`` with any leading batch shape;
torque ``tau`` in N·m broadcasts against the batch shape. Every function is
pure, jittable, vmappable and differentiable in ``x``, ``tau`` and every field
of :class:`ElbowParams`, in float32 and float64. Nothing here knows about RL.
In float32 the sine is a polynomial (:func:`sin`, within 1 ulp of 1), because
XLA:CPU's own float32 sine is a scalar call that dominated the RK4 step.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

INTEGRATORS = ("euler", "semi_implicit_euler", "rk4")


@struct.dataclass
class ElbowParams:
    """Physical parameters of the forearm-hand segment (the paper's Table 5.1).

    Attributes:
      inertia: moment of inertia I about the elbow, kg·m².
      damping: viscous damping b, N·m·s/rad.
      mass: forearm-hand mass m, kg.
      length: distance l from the elbow to the centre of mass, m.
      gravity: gravitational acceleration g, m/s².
    """

    inertia: float = 1.0
    damping: float = 2.0
    mass: float = 1.0
    length: float = 0.20
    gravity: float = 9.81

    def validate(self) -> "ElbowParams":
        """Raise ``ValueError`` naming the first field that is not positive and finite."""
        for name in ("inertia", "damping", "mass", "length", "gravity"):
            _check_positive(f"ElbowParams.{name}", getattr(self, name))
        return self


def _as_checkable(name: str, value):
    """``value`` as a float64 array, ``None`` if traced (validate before jit), ValueError if no number."""
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be a number, got {value!r}") from err
    except jax.errors.TracerArrayConversionError:
        return None


def _check_positive(name: str, value) -> None:
    arr = _as_checkable(name, value)
    if arr is not None and (not np.all(np.isfinite(arr)) or not np.all(arr > 0)):
        raise ValueError(f"{name} must be positive and finite, got {value!r}")


def _check_finite(name: str, value) -> None:
    arr = _as_checkable(name, value)
    if arr is not None and not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {value!r}")


# Cody-Waite split of π/2 (the first part has 8 significant bits, so k·part is
# exact for |k| < 2**16) and Cephes' sinf/cosf minimax coefficients on [-π/4, π/4].
_PIO2 = tuple(np.float32(v) for v in (1.5703125, 4.837512969970703125e-4, 7.54978995489188216e-8))
_SIN = tuple(np.float32(v) for v in (-1.9515295891e-4, 8.3321608736e-3, -1.6666654611e-1))
_COS = tuple(np.float32(v) for v in (2.443315711809948e-5, -1.388731625493765e-3, 4.166664568298827e-2))


def _sincos_f32(x):
    """(sin x, cos x) in float32 from elementwise arithmetic only (vectorizes, fuses)."""
    k = jnp.round(x * np.float32(2.0 / np.pi))
    r = ((x - k * _PIO2[0]) - k * _PIO2[1]) - k * _PIO2[2]
    z = r * r
    s = r + r * z * ((_SIN[0] * z + _SIN[1]) * z + _SIN[2])
    c = (z * z * ((_COS[0] * z + _COS[1]) * z + _COS[2]) - 0.5 * z) + 1.0
    q = k.astype(jnp.int32) & 3  # quadrant: x = k·π/2 + r
    sin = jnp.where((q & 1) == 0, s, c)
    cos = jnp.where((q & 1) == 0, c, s)
    return jnp.where(q >= 2, -sin, sin), jnp.where((q == 1) | (q == 2), -cos, cos)


@jax.custom_jvp
def _sin_f32(x):
    return _sincos_f32(x)[0]


@_sin_f32.defjvp
def _sin_f32_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    sin, cos = _sincos_f32(x)
    return sin, cos * dx


def sin(theta):
    """sin θ; in float32 a polynomial (error ≤ 1.2e-7 for |θ| ≤ 1e4 rad), else ``jnp.sin``.

    XLA:CPU's float32 sine does not vectorize: it cost ~3x this polynomial and
    dominated the RK4 step (4 sines). Derivative: cos θ from the same polynomials.
    """
    theta = jnp.asarray(theta)
    return _sin_f32(theta) if theta.dtype == jnp.float32 else jnp.sin(theta)


def gravity_torque(theta, params: ElbowParams = ElbowParams()):
    """Gravity load m·g·l·sin θ in N·m (θ in rad, measured from hanging down)."""
    return params.mass * params.gravity * params.length * sin(theta)


def inverse_dynamics(theta, theta_dot, theta_ddot, params: ElbowParams = ElbowParams()):
    """Torque (N·m) that produces acceleration ``theta_ddot`` (rad/s²) at the given state."""
    return (
        params.inertia * theta_ddot
        + params.damping * theta_dot
        + gravity_torque(theta, params)
    )


def derivative(x, tau, params: ElbowParams = ElbowParams()):
    """Time derivative ``[θ̇, θ̈]`` of the state ``x = [θ, θ̇]`` under torque ``tau``."""
    theta, theta_dot = x[..., 0], x[..., 1]
    theta_ddot = (tau - params.damping * theta_dot - gravity_torque(theta, params)) / params.inertia
    return jnp.stack([theta_dot, theta_ddot], axis=-1)


def step(x, tau, params: ElbowParams = ElbowParams(), dt=0.02, integrator: str = "rk4"):
    """Advance ``x`` by ``dt`` seconds holding ``tau`` constant (zero-order hold).

    ``integrator`` is static: ``"euler"`` (order 1), ``"semi_implicit_euler"``
    (symplectic Euler: velocity first, then position with the new velocity;
    order 1) or ``"rk4"`` (classical Runge-Kutta, order 4, the default).
    """
    if integrator == "rk4":
        return rk4_substeps(lambda y: derivative(y, tau, params), x, dt, 1)
    if integrator == "euler":
        return x + dt * derivative(x, tau, params)
    if integrator == "semi_implicit_euler":
        theta_dot = x[..., 1] + dt * derivative(x, tau, params)[..., 1]
        theta = x[..., 0] + dt * theta_dot
        return jnp.stack([theta, theta_dot], axis=-1)
    raise ValueError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")


def rk4_substeps(f, x, h, n_substeps: int, timed: bool = False):
    """``n_substeps`` classical Runge-Kutta steps of ``h`` seconds of ``x' = f(x)`` (unrolled; ``n_substeps`` static).

    The one RK4 of the package's models. ``x`` is an array or a pytree of arrays (``f`` returns the same structure,
    e.g. :func:`elbow_jax.arm.model.step_split`'s 4-tuple of components), combined leaf by leaf in the textbook order:
    stages ``x + (h/2) k1``, ``x + (h/2) k2``, ``x + h k3``, then ``x + (h/6) (k1 + 2 k2 + 2 k3 + k4)``. With ``timed``
    (static) ``f`` takes ``(x, s)``, ``s`` the stage's time in s from its substep's start (0, h/2, h/2, h), for inputs
    that vary within a step (:func:`elbow_jax.muscles.elbow.simulate`)."""
    g = f if timed else (lambda y, _: f(y))
    axpy = lambda a, k, c: jax.tree.map(lambda ai, ki: ai + c * ki, a, k)  # noqa: E731
    for _ in range(n_substeps):
        k1 = g(x, 0.0)
        k2 = g(axpy(x, k1, 0.5 * h), 0.5 * h)
        k3 = g(axpy(x, k2, 0.5 * h), 0.5 * h)
        k4 = g(axpy(x, k3, h), h)
        x = jax.tree.map(lambda a, b, c, d, e: a + (h / 6.0) * (b + 2.0 * c + 2.0 * d + e), x, k1, k2, k3, k4)
    return x


def scan_rollout(step_fn, x0, inputs):
    """The states of ``x = step_fn(x, input)`` over the leading axis of ``inputs`` (an array or a pytree of arrays),
    ``x0`` first: shape ``(T + 1, *x0.shape)`` (one ``jax.lax.scan``)."""

    def body(x, inp):
        x_next = step_fn(x, inp)
        return x_next, x_next

    x0 = jnp.asarray(x0)
    _, xs = jax.lax.scan(body, x0, inputs)
    return jnp.concatenate([x0[None], xs], axis=0)


def rollout(x0, taus, params: ElbowParams = ElbowParams(), dt=0.02, integrator: str = "rk4"):
    """Simulate a torque sequence ``taus`` (shape ``(T, *batch)``) from ``x0``.

    Returns the whole trajectory, shape ``(T + 1, *batch, 2)``: ``x0`` first,
    then the state after each torque.
    """
    if integrator not in INTEGRATORS:
        raise ValueError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")
    return scan_rollout(lambda x, tau: step(x, tau, params, dt, integrator), x0, jnp.asarray(taus))


def mechanical_energy(x, params: ElbowParams = ElbowParams()):
    """Kinetic plus potential energy in J, zero at rest hanging down (θ = 0)."""
    theta, theta_dot = x[..., 0], x[..., 1]
    potential = params.mass * params.gravity * params.length * (1.0 - jnp.cos(theta))
    return 0.5 * params.inertia * theta_dot**2 + potential


def natural_frequency(params: ElbowParams = ElbowParams()) -> float:
    """Small-angle natural frequency sqrt(m g l / I) in rad/s (for docs and tests)."""
    return math.sqrt(params.mass * params.gravity * params.length / params.inertia)
