"""Winter's segment tables: the worked example, consistency, batching and validation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax.dynamics import anthropometry
from elbow_jax.dynamics import ElbowParams


def test_worked_example_75kg_175m():
    seg = anthropometry.forearm_hand(75.0, 1.75)
    assert seg.mass_kg == pytest.approx(1.65)
    assert seg.length_m == pytest.approx(0.2555)
    assert seg.com_m == pytest.approx(0.174, abs=5e-4)
    assert seg.inertia_proximal_kgm2 == pytest.approx(0.074, abs=1e-3)
    assert seg.inertia_com_kgm2 == pytest.approx(1.65 * (0.468 * 0.2555) ** 2)
    p = anthropometry.elbow_patient(75.0, 1.75)
    assert isinstance(p, ElbowParams)
    assert (p.mass, p.length, p.inertia) == pytest.approx((1.65, 0.17425, 0.07367), abs=5e-5)
    assert 0.1 <= p.damping <= 0.3 and p.gravity == 9.81


@pytest.mark.parametrize("segment", [anthropometry.forearm_hand, anthropometry.upper_arm])
def test_parallel_axis_matches_proximal_radius_of_gyration(segment):
    """Winter's two radii of gyration agree with I_prox = I_com + m c² to the tables' 3 digits."""
    seg = segment(80.0, 1.8)
    parallel = seg.inertia_com_kgm2 + seg.mass_kg * seg.com_m**2
    assert parallel == pytest.approx(seg.inertia_proximal_kgm2, rel=3e-3)


def test_upper_arm_values():
    seg = anthropometry.upper_arm(75.0, 1.75)
    assert (seg.mass_kg, seg.length_m, seg.com_m) == pytest.approx((2.1, 0.3255, 0.141918))
    assert seg.inertia_com_kgm2 == pytest.approx(2.1 * (0.322 * 0.3255) ** 2)


def test_vmaps_over_subjects_and_matches_scalar_calls():
    masses, heights = jnp.array([50.0, 75.0, 100.0]), jnp.array([1.5, 1.75, 1.95])
    batched = jax.vmap(anthropometry.elbow_patient)(masses, heights)
    jitted = jax.jit(anthropometry.forearm_hand)(masses, heights)
    for i in range(3):
        one = anthropometry.elbow_patient(float(masses[i]), float(heights[i]))
        np.testing.assert_allclose(batched.inertia[i], one.inertia, rtol=1e-6)
        np.testing.assert_allclose(jitted.inertia_proximal_kgm2[i], one.inertia, rtol=1e-6)
    # inertia scales as M H²
    np.testing.assert_allclose(batched.inertia[2] / batched.inertia[0],
                               (100 / 50) * (1.95 / 1.5) ** 2, rtol=1e-6)


@pytest.mark.parametrize("kwargs, name", [
    ({"body_mass_kg": -1.0, "height_m": 1.7}, "body_mass_kg"),
    ({"body_mass_kg": 70.0, "height_m": float("nan")}, "height_m"),
    ({"body_mass_kg": 70.0, "height_m": "tall"}, "height_m"),
    ({"body_mass_kg": np.array([70.0, 0.0]), "height_m": 1.7}, "body_mass_kg"),
])
def test_bad_subjects_raise_naming_the_argument(kwargs, name):
    for fn in (anthropometry.forearm_hand, anthropometry.upper_arm, anthropometry.elbow_patient):
        with pytest.raises(ValueError, match=name):
            fn(**kwargs)
    with pytest.raises(ValueError, match="damping"):
        anthropometry.elbow_patient(70.0, 1.7, damping=0.0)
