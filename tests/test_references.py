"""elbow_jax.env.references: closed forms, finite-difference derivatives, vmap over parameters."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax.env.references import Constant, MinimumJerk, Sinusoid

REFS = [Constant(0.7), Sinusoid(offset=1.0, amplitude=0.6, period=4.0),
        MinimumJerk(start=0.2, goal=1.4, duration=1.5)]


def test_constant_default_is_quarter_pi():
    theta, theta_dot = Constant()(jnp.asarray([0.0, 1.0, 5.0]))
    np.testing.assert_allclose(theta, np.pi / 4, rtol=1e-7)
    np.testing.assert_array_equal(theta_dot, 0.0)
    np.testing.assert_array_equal(Constant().acceleration(2.0), 0.0)


def test_sinusoid_closed_form():
    ref = Sinusoid(offset=1.0, amplitude=0.6, period=4.0)
    theta, theta_dot = ref(jnp.asarray([0.0, 1.0, 2.0, 3.0]))  # quarter periods
    np.testing.assert_allclose(theta, [1.0, 1.6, 1.0, 0.4], atol=1e-6)
    np.testing.assert_allclose(theta_dot, [0.6 * np.pi / 2, 0.0, -0.6 * np.pi / 2, 0.0], atol=1e-6)


def test_minimum_jerk_boundaries_and_hold():
    ref = MinimumJerk(start=0.2, goal=1.4, duration=1.5)
    t = jnp.asarray([0.0, 0.75, 1.5, 3.0])
    theta, theta_dot = ref(t)
    np.testing.assert_allclose(theta, [0.2, 0.8, 1.4, 1.4], atol=1e-6)  # midpoint by symmetry
    np.testing.assert_allclose(np.asarray(theta_dot)[[0, 2, 3]], 0.0, atol=1e-6)
    np.testing.assert_allclose(theta_dot[1], 1.2 * 1.875 / 1.5, rtol=1e-6)  # peak 15/8 · span / T
    np.testing.assert_allclose(ref.acceleration(t), 0.0, atol=1e-5)
    assert np.all(np.diff(np.asarray(ref(jnp.linspace(0, 1.5, 50))[0])) > 0)  # monotone reach


@pytest.mark.parametrize("ref", REFS, ids=lambda r: type(r).__name__)
def test_derivatives_match_finite_differences(x64, ref):
    t = jnp.linspace(0.05, 2.95, 30)
    h = 1e-6
    theta_p, theta_dot_p = ref(t + h)
    theta_m, theta_dot_m = ref(t - h)
    _, theta_dot = ref(t)
    np.testing.assert_allclose(theta_dot, (theta_p - theta_m) / (2 * h), rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(ref.acceleration(t), (theta_dot_p - theta_dot_m) / (2 * h),
                               rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("ref", REFS, ids=lambda r: type(r).__name__)
def test_vmap_over_parameters_and_jit(ref):
    scales = jnp.asarray([0.5, 1.0, 2.0])
    batch = jax.tree.map(lambda v: v * scales, ref)  # three references of one type
    t = 0.9
    got_theta, got_dot = jax.jit(jax.vmap(lambda r: r(t)))(batch)
    for i in range(3):
        one = jax.tree.map(lambda v: v[i], batch)
        want_theta, want_dot = one(t)
        np.testing.assert_allclose(got_theta[i], want_theta, rtol=1e-6)
        np.testing.assert_allclose(got_dot[i], want_dot, rtol=1e-6, atol=1e-7)
    assert len(set(np.round(np.asarray(got_theta), 6))) == 3


@pytest.mark.slow
def test_recorded_interpolates_smoothly_and_loads_csv(x64, tmp_path):
    from elbow_jax.env.references import Recorded

    t = np.array([0.0, 0.5, 1.2, 2.0, 3.0])
    a = np.array([0.2, 0.5, 1.3, 1.1, 0.9])
    path = tmp_path / "therapist.csv"
    path.write_text("time_s,angle_rad\n" + "\n".join(f"{x},{y}" for x, y in zip(t, a)))
    ref = Recorded.from_csv(path)
    theta, theta_dot = ref(jnp.asarray(t))
    np.testing.assert_allclose(theta, a, atol=1e-12)  # passes through the knots
    np.testing.assert_allclose(np.asarray(theta_dot)[[0, -1]], 0.0)  # at rest at the ends
    np.testing.assert_allclose(theta_dot[2], (1.1 - 0.5) / (2.0 - 0.5), rtol=1e-9)  # Catmull-Rom tangent
    np.testing.assert_allclose(ref(jnp.asarray([-1.0, 5.0]))[0], [0.2, 0.9])  # holds outside
    ts = jnp.linspace(0.01, 2.99, 157)
    h = 1e-6
    np.testing.assert_allclose(ref(ts)[1], (ref(ts + h)[0] - ref(ts - h)[0]) / (2 * h), atol=1e-6)
    np.testing.assert_allclose(ref.acceleration(ts), (ref(ts + h)[1] - ref(ts - h)[1]) / (2 * h), atol=1e-5)
    # C¹ at the knots: left and right velocities agree.
    for knot in t[1:-1]:
        np.testing.assert_allclose(ref(knot - 1e-7)[1], ref(knot + 1e-7)[1], atol=1e-5)
    bad = tmp_path / "bad.csv"
    bad.write_text("0,1\n0,2\n")
    with pytest.raises(ValueError, match="Recorded.times_s"):
        Recorded.from_csv(bad)
    with pytest.raises(ValueError, match="unreadable"):
        Recorded.from_csv(tmp_path / "missing.csv")
