"""Compliant tendons (muscles/tendon.py): the rigid default untouched, the tendon curves, the equilibrium,
jit/vmap and gradients against finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax.muscles import curves, elbow as me, tendon

DT = 5e-4
U = np.asarray([0.3, 0.3, 0.3, 0.05, 0.05, 0.05])  # float64 under x64


@pytest.fixture(autouse=True)
def x64():
    with jax.enable_x64(True):
        yield


def compliant(params=None):
    params = me.cast(me.prepare(me.arm26()), jnp.float64) if params is None else params
    return params.replace(muscles=params.muscles.replace(compliant_tendon=True))


def test_rigid_default_is_unchanged():
    p = me.prepare(me.cast(me.arm26(), jnp.float64))
    assert not p.muscles.compliant_tendon and not me.is_compliant(p)
    x0 = me.initial_state(1.0, 0.0, 0.05, dtype=jnp.float64, params=p)
    assert x0.shape == (8,)
    u = jnp.tile(U, (50, 1))
    xs = me.rollout(x0, jnp.zeros(50), u, p, 0.002)
    # the rigid model's state before the compliant option existed (same inputs, float64)
    before = [1.3632486938466408, 6.8816853464124, 0.2974757767664115, 0.2974757767664115,
              0.2974757767664115, 0.05, 0.05, 0.05]
    np.testing.assert_allclose(np.asarray(xs[-1]), before, rtol=1e-12, atol=1e-12)
    stiffer = p.replace(muscles=p.muscles.replace(tendon_strain=jnp.full(6, 0.02)))
    assert np.array_equal(np.asarray(me.rollout(x0, jnp.zeros(50), u, stiffer, 0.002)), np.asarray(xs))


def test_tendon_curve_inverse_and_slope():
    l_t = jnp.linspace(0.99, 1.06, 15)
    for strain in (0.049, 0.1):
        f = curves.tendon_force_length(l_t, strain)
        np.testing.assert_allclose(curves.tendon_force_length_inverse(f, strain), l_t, rtol=1e-12)
        slope = jax.vmap(jax.grad(lambda x: curves.tendon_force_length(x, strain)))(l_t)
        np.testing.assert_allclose(curves.tendon_force_length_slope(l_t, strain), slope, rtol=1e-12)
    assert float(curves.tendon_force_length(1.049)) == pytest.approx(1.0, abs=1e-12)


def test_equilibrium_is_a_rest_point_of_the_tendon_state():
    p = compliant()
    rigid = p.replace(muscles=p.muscles.replace(compliant_tendon=False))

    @jax.jit
    def check(theta, a):
        x0 = me.initial_state(theta, 0.0, a, dtype=jnp.float64, params=p)
        dx = me.derivative(x0, 0.0, jnp.full(6, a), p)
        return x0, dx, me.state_forces(x0, p)[0], me.muscle_forces(theta, 0.0, jnp.full(6, a), rigid)[0]

    for theta, a in ((0.5, 0.05), (1.0, 0.3), (2.0, 0.8)):
        x0, dx, forces, rigid_f = map(np.asarray, check(theta, a))
        assert x0.shape == (14,)
        assert np.all((x0[8:] > 0) & (x0[8:] < 5))
        np.testing.assert_allclose(dx[8:], 0.0, atol=1e-6)  # 1/s: the tendon neither stretches nor slackens
        # the stretched tendon moves each fiber along its force-length curve: near, not at, the rigid force
        assert np.all(np.abs(forces - rigid_f) < 0.5 * rigid_f) and np.any(np.abs(forces - rigid_f) > 1e-3 * rigid_f)


@pytest.fixture(scope="module")
def run():
    """A jitted 30-step compliant rollout as a function of (strength, params): (final state (14,))."""
    def final(strength, p):
        p = me.weaken(p, strength)
        x0 = me.initial_state(1.0, 0.0, 0.05, dtype=jnp.float64, params=p)
        return me.rollout(x0, jnp.zeros(30), jnp.tile(U, (30, 1)), p, DT)[-1]
    return jax.jit(final)


@pytest.mark.slow
def test_vmap_over_patients_equals_a_loop_and_the_arm_moves(run):
    p = compliant()
    strengths = jnp.asarray([0.5, 1.0, 1.5])
    batched = jax.vmap(run, in_axes=(0, None))(strengths, p)
    for i, s in enumerate(strengths):
        np.testing.assert_allclose(np.asarray(batched[i]), np.asarray(run(s, p)), rtol=1e-10, atol=1e-12)
    assert np.all(np.isfinite(np.asarray(batched)))
    assert float(batched[2, 1] - batched[0, 1]) > 0.1  # stronger flexors flex faster (rad/s)


@pytest.mark.slow
def test_gradient_matches_finite_differences(run):
    p = compliant()
    f = lambda s: run(s, p)[1]  # noqa: E731  θ̇ after 15 ms (rad/s)
    g = float(jax.jit(jax.grad(f))(1.0))
    h = 1e-5
    fd = (float(f(1.0 + h)) - float(f(1.0 - h))) / (2 * h)
    assert abs(g) > 1e-3
    assert g == pytest.approx(fd, rel=1e-5)


def test_guards_keep_the_explicit_form_finite():
    p = compliant()

    @jax.jit
    def rates(p):
        x0 = me.initial_state(1.0, 0.0, 0.0, dtype=jnp.float64, params=p)  # zero activation: a f_L floored
        return me.derivative(x0.at[8:].add(0.05), 0.0, jnp.zeros(6), p)

    dx = rates(p)
    assert np.all(np.isfinite(np.asarray(dx)))
    v_max = tendon.MAX_NORM_FIBER_VELOCITY
    assert float(curves.force_velocity_inverse(curves.force_velocity(v_max))) == pytest.approx(v_max)
