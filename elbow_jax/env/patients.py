"""Per-episode patient populations: which arm an episode's controller drives.

:class:`Population` (``EnvParams.population``; ``None`` keeps ``EnvParams.physics``
for every episode) draws, per episode, a base patient and multiplies each of
I, b, m, l by its own factor::

    base = physics                          (anthropometric = 0)
         = anthropometry.elbow_patient(M, H) (anthropometric = 1; M, H uniform over the ranges)
    factor = (1 + spread · U[-1, 1]) · exp(log_sigma · N(0, 1))

plus an optional passive joint stiffness ``k`` (N·m/rad) about a resting angle
``θ_rest`` (rad), both uniform over their ranges: the joint torque gains
``-k (θ - θ_rest)``. Every field is traced (spreads sweep in one compile); the
defaults draw the nominal patient.

Damping of the anthropometric patients: ``anthropometry.ELBOW_DAMPING`` = 0.2 N·m·s/rad
(passive elbow viscosity, Bennett et al. 1992), ten times below the paper's b = 2.
A 75 kg, 1.75 m adult has I ≈ 0.074 kg·m² about the elbow, about 1/13 of the paper's 1 kg·m².
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
import numpy as np
from flax import struct

import elbow_jax.dynamics as dynamics
import elbow_jax.dynamics.anthropometry as anthropometry
from elbow_jax.dynamics import ElbowParams

N_UNIFORMS = 12
FIELDS = ("inertia", "damping", "mass", "length")


@struct.dataclass
class Patient:
    """One episode's arm: the rigid-body ``physics`` and a passive spring ``stiffness`` (N·m/rad) about ``rest_angle_rad``."""

    physics: ElbowParams = ElbowParams()
    stiffness: Any = 0.0
    rest_angle_rad: Any = 0.0


@struct.dataclass
class Population:
    """Per-episode patient draws (``EnvParams.population``); see the module docstring. Units in names."""

    spread: float = 0.0
    log_sigma: float = 0.0
    anthropometric: float = 0.0
    body_mass_low_kg: float = anthropometry.BODY_MASS_RANGE_KG[0]
    body_mass_high_kg: float = anthropometry.BODY_MASS_RANGE_KG[1]
    height_low_m: float = anthropometry.HEIGHT_RANGE_M[0]
    height_high_m: float = anthropometry.HEIGHT_RANGE_M[1]
    damping_anthropometric: float = anthropometry.ELBOW_DAMPING
    stiffness_low: float = 0.0
    stiffness_high: float = 0.0
    rest_angle_low_rad: float = 0.0
    rest_angle_high_rad: float = 0.0

    def validate(self) -> "Population":
        """Raise ``ValueError`` naming the first bad field; return self."""
        checks = {"spread": (0.0, 0.999), "log_sigma": (0.0, 5.0), "anthropometric": (0.0, 1.0)}
        for name, (lo, hi) in checks.items():
            v = _concrete(name, getattr(self, name))
            if v is not None and (np.any(v < lo) or np.any(v > hi)):
                raise ValueError(f"Population.{name} must be in [{lo}, {hi}], got {getattr(self, name)!r}")
        for low, high, positive in (("body_mass_low_kg", "body_mass_high_kg", True),
                                    ("height_low_m", "height_high_m", True),
                                    ("stiffness_low", "stiffness_high", False),
                                    ("rest_angle_low_rad", "rest_angle_high_rad", None)):
            lo, hi = _concrete(low, getattr(self, low)), _concrete(high, getattr(self, high))
            if lo is None or hi is None:
                continue
            if positive is not None and (np.any(lo <= 0) if positive else np.any(lo < 0)):
                raise ValueError(f"Population.{low} must be {'>' if positive else '>='} 0, got {lo}")
            if np.any(lo > hi):
                raise ValueError(f"Population.{low} must be <= Population.{high}, got {lo} > {hi}")
        dynamics._check_positive("Population.damping_anthropometric", self.damping_anthropometric)
        return self


def _concrete(name: str, value):
    arr = dynamics._as_checkable(f"Population.{name}", value)
    if arr is not None and not np.all(np.isfinite(arr)):
        raise ValueError(f"Population.{name} must be finite, got {value!r}")
    return arr


def _gaussians(u1, u2):
    """Box-Muller: two standard normals per pair of uniforms in [0, 1)."""
    r = jnp.sqrt(-2.0 * jnp.log1p(-u1))
    arg = 2 * jnp.pi * u2
    return jnp.concatenate([r * dynamics.sin(arg + jnp.pi / 2), r * dynamics.sin(arg)])


def draw(u, pop: Population, nominal: ElbowParams) -> Patient:
    """A :class:`Patient` from ``u`` (:data:`N_UNIFORMS` uniforms in [0, 1)) around ``nominal``."""
    mass_kg = pop.body_mass_low_kg + u[0] * (pop.body_mass_high_kg - pop.body_mass_low_kg)
    height_m = pop.height_low_m + u[1] * (pop.height_high_m - pop.height_low_m)
    anthro = anthropometry.elbow_patient(mass_kg, height_m, pop.damping_anthropometric, nominal.gravity)
    z = _gaussians(u[2:4], u[4:6])  # (4,)
    factor = (1.0 + pop.spread * (2.0 * u[6:10] - 1.0)) * jnp.exp(pop.log_sigma * z)
    a = pop.anthropometric
    values = {}
    for i, name in enumerate(FIELDS):
        base = (1.0 - a) * getattr(nominal, name) + a * getattr(anthro, name)
        values[name] = base * factor[i]
    physics = ElbowParams(gravity=jnp.asarray(nominal.gravity, u.dtype) + 0 * u[0], **values)
    stiffness = pop.stiffness_low + u[10] * (pop.stiffness_high - pop.stiffness_low)
    rest = pop.rest_angle_low_rad + u[11] * (pop.rest_angle_high_rad - pop.rest_angle_low_rad)
    return Patient(physics=physics, stiffness=stiffness, rest_angle_rad=rest)


def uniform(spread: float, **overrides) -> Population:
    """I, b, m, l each uniform within ±``spread`` (a fraction) of the nominal patient."""
    return Population(spread=spread, **overrides).validate()


def lognormal(sigma: float, **overrides) -> Population:
    """I, b, m, l each log-normal about the nominal with log-standard deviation ``sigma``."""
    return Population(log_sigma=sigma, **overrides).validate()


def anthropometric_range(body_mass_kg=anthropometry.BODY_MASS_RANGE_KG, height_m=anthropometry.HEIGHT_RANGE_M,
                         spread: float = 0.0, **overrides) -> Population:
    """Winter's forearm-hand of adults with body mass (kg) and height (m) uniform over the ranges."""
    return Population(anthropometric=1.0, body_mass_low_kg=body_mass_kg[0], body_mass_high_kg=body_mass_kg[1],
                      height_low_m=height_m[0], height_high_m=height_m[1], spread=spread, **overrides).validate()


def physics_step(x, tau, patient: Patient, dt, integrator: str = "rk4"):
    """:func:`elbow_jax.dynamics.step` with the passive spring ``-k (θ - θ_rest)`` added inside the integrator."""
    phys, k, rest = patient.physics, patient.stiffness, patient.rest_angle_rad

    def f(x):
        return dynamics.derivative(x, tau - k * (x[..., 0] - rest), phys)

    if integrator == "rk4":
        return dynamics.rk4_substeps(f, x, dt, 1)
    if integrator == "euler":
        return x + dt * f(x)
    if integrator == "semi_implicit_euler":
        theta_dot = x[..., 1] + dt * f(x)[..., 1]
        return jnp.stack([x[..., 0] + dt * theta_dot, theta_dot], axis=-1)
    raise ValueError(f"integrator must be one of {dynamics.INTEGRATORS}, got {integrator!r}")
