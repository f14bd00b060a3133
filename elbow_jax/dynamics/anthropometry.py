"""Segment parameters from body mass and height: one place for Winter's tables.

D. A. Winter, *Biomechanics and Motor Control of Human Movement* (4th ed., Wiley 2009),
Table 4.1: segment mass as a fraction of body mass M, segment length as a fraction of
height H, centre of mass (COM) and radii of gyration as fractions of the segment length.

Every function is plain arithmetic: it takes Python floats (returns floats) or arrays
of any shape (broadcasts, jits and vmaps); concrete inputs are validated (``ValueError``
naming the argument), traced ones are not. Units: kg, m, kg·m², N·m·s/rad.
"""

from __future__ import annotations

from typing import NamedTuple

import jax

import elbow_jax.dynamics.elbow as dynamics
from elbow_jax.dynamics.elbow import ElbowParams

# Winter Table 4.1: (mass / M, length / H, COM from the proximal joint / length,
# radius of gyration about the COM / length, about the proximal joint / length).
FOREARM_HAND = (0.022, 0.146, 0.682, 0.468, 0.827)
UPPER_ARM = (0.028, 0.186, 0.436, 0.322, 0.542)

# Passive elbow viscosity, N·m·s/rad. Measured values in relaxed or lightly active
# subjects are of the order of 0.1-0.3 N·m·s/rad (e.g. Bennett, Hollerbach, Xu & Hunter
# 1992, Exp. Brain Res. 88:433, elbow viscosity during slow cyclic movement); we take
# the middle. The shoulder, moving the whole arm, gets a somewhat larger value.
ELBOW_DAMPING = 0.2
SHOULDER_DAMPING = 0.3


class Segment(NamedTuple):
    """One limb segment (a pytree; every field broadcasts over the inputs' shape).

    Fields: ``mass_kg``; ``length_m`` (proximal to distal joint); ``com_m`` (COM
    distance from the proximal joint); ``inertia_com_kgm2`` (about the COM);
    ``inertia_proximal_kgm2`` (about the proximal joint; Winter's own radius of
    gyration, equal to the parallel-axis value within the tables' rounding).
    """

    mass_kg: object
    length_m: object
    com_m: object
    inertia_com_kgm2: object
    inertia_proximal_kgm2: object


def _check_positive(name: str, value) -> None:
    """``ValueError`` naming ``name`` unless positive and finite; traced values pass."""
    if not isinstance(value, jax.core.Tracer):
        dynamics._check_positive(name, value)


def _check_subject(body_mass_kg, height_m) -> None:
    for name, value in (("body_mass_kg", body_mass_kg), ("height_m", height_m)):
        _check_positive(name, value)


def _segment(table, body_mass_kg, height_m) -> Segment:
    _check_subject(body_mass_kg, height_m)
    mass_frac, length_frac, com_frac, rog_com, rog_prox = table
    mass = mass_frac * body_mass_kg
    length = length_frac * height_m
    return Segment(
        mass_kg=mass,
        length_m=length,
        com_m=com_frac * length,
        inertia_com_kgm2=mass * (rog_com * length) ** 2,
        inertia_proximal_kgm2=mass * (rog_prox * length) ** 2,
    )


def forearm_hand(body_mass_kg, height_m) -> Segment:
    """Forearm and hand as one rigid segment, proximal joint the elbow.

    Mass 0.022 M, length (elbow to wrist) 0.146 H, COM at 0.682 of the length,
    radius of gyration 0.468 (about the COM) and 0.827 (about the elbow) of the length.
    75 kg, 1.75 m: 1.65 kg, COM 0.174 m from the elbow, 0.0737 kg·m² about the elbow.
    """
    return _segment(FOREARM_HAND, body_mass_kg, height_m)


def upper_arm(body_mass_kg, height_m) -> Segment:
    """Upper arm, proximal joint the shoulder.

    Mass 0.028 M, length (shoulder to elbow) 0.186 H, COM at 0.436 of the length,
    radius of gyration 0.322 (about the COM) and 0.542 (about the shoulder) of the length.
    """
    return _segment(UPPER_ARM, body_mass_kg, height_m)


def elbow_patient(body_mass_kg, height_m, damping=ELBOW_DAMPING, gravity=9.81) -> ElbowParams:
    """The 1-DOF elbow model of a subject: forearm-hand inertia about the elbow (kg·m²),
    mass (kg), COM distance from the elbow as ``length`` (m); ``damping`` in N·m·s/rad
    (default: passive elbow viscosity, see ``ELBOW_DAMPING``), ``gravity`` in m/s²."""
    _check_positive("damping", damping)
    _check_positive("gravity", gravity)
    seg = forearm_hand(body_mass_kg, height_m)
    return ElbowParams(inertia=seg.inertia_proximal_kgm2, damping=damping, mass=seg.mass_kg,
                       length=seg.com_m, gravity=gravity)


# The adult population the envs draw subjects from (issue 12): body mass in kg, height in m.
BODY_MASS_RANGE_KG = (50.0, 100.0)
HEIGHT_RANGE_M = (1.5, 1.95)


__all__ = ["Segment", "forearm_hand", "upper_arm", "elbow_patient",
           "ELBOW_DAMPING", "SHOULDER_DAMPING", "FOREARM_HAND", "UPPER_ARM",
           "BODY_MASS_RANGE_KG", "HEIGHT_RANGE_M"]
