"""The muscle models against independent references: published equations, OpenSim's and
MuJoCo's own curve values, finite differences, hand-computed steps, plain loops."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax.dynamics import ElbowParams
from elbow_jax.muscles import activation as act
from elbow_jax.muscles import curves
from elbow_jax.muscles import elbow as me
from elbow_jax.muscles import geometry as geo

# The paper's Gaussian constants, written out here independently (DeGroote et al. 2016, suppl.)
_B = [(0.815, 1.055, 0.162, 0.063), (0.433, 0.717, -0.030, 0.200), (0.100, 1.000, 0.354, 0.000)]


def test_active_force_length_matches_the_published_sum_of_gaussians(x64):
    lengths = np.array([0.4, 0.7, 1.0, 1.2, 1.5])
    paper = sum(b1 * np.exp(-0.5 * (lengths - b2) ** 2 / (b3 + b4 * lengths) ** 2) for b1, b2, b3, b4 in _B)
    ours = np.asarray(curves.active_force_length(jnp.asarray(lengths)))
    np.testing.assert_allclose(ours, paper, atol=3e-3)  # the paper's 3-digit rounding
    assert float(curves.active_force_length(1.0)) == pytest.approx(1.0, abs=1e-12)
    # OpenSim 4.6 DeGrooteFregly2016Muscle.calcActiveForceLengthMultiplier(0.5), (1.3)
    assert float(curves.active_force_length(0.5)) == pytest.approx(0.05411215301427433, rel=1e-12)
    assert float(curves.active_force_length(1.3)) == pytest.approx(0.5811888983785027, rel=1e-12)


def test_force_velocity_closed_form_known_values_and_inverse(x64):
    d1, d2, d3, d4 = -0.3211346127989808, -8.149, -0.374, 0.8825327733249912  # OpenSim's digits
    v = np.array([-0.9, -0.5, 0.0, 0.3, 0.8])
    paper = d1 * np.log(d2 * v + d3 + np.sqrt((d2 * v + d3) ** 2 + 1)) + d4  # the paper's log form
    np.testing.assert_allclose(np.asarray(curves.force_velocity(jnp.asarray(v))), paper, atol=1e-12)
    assert float(curves.force_velocity(0.0)) == pytest.approx(1.0, abs=1e-12)
    assert float(curves.force_velocity(-0.5)) == pytest.approx(0.2340363935488039, rel=1e-12)  # OpenSim
    assert float(curves.force_velocity(0.3)) == pytest.approx(1.4475690711602773, rel=1e-12)  # OpenSim
    np.testing.assert_allclose(np.asarray(curves.force_velocity_inverse(curves.force_velocity(jnp.asarray(v)))),
                               v, atol=1e-12)


def test_passive_and_tendon_curves(x64):
    # OpenSim 4.6: calcPassiveForceMultiplier(1.0), (1.3); calcTendonForceMultiplier(1.02)
    assert float(curves.passive_force_length(1.0)) == pytest.approx(0.01822882382007152, rel=1e-12)
    assert float(curves.passive_force_length(1.3)) == pytest.approx(0.13525881677781024, rel=1e-12)
    assert float(curves.passive_force_length(1.6)) == pytest.approx(1.0, abs=1e-12)
    assert float(curves.passive_force_length(0.2)) == pytest.approx(0.0, abs=1e-12)
    assert float(curves.tendon_force_length(1.02)) == pytest.approx(0.21556862460054138, rel=1e-12)
    assert float(curves.tendon_force_length(1.049)) == pytest.approx(1.0, abs=1e-12)


def test_mujoco_curves_match_mujoco_itself(x64):
    mujoco = pytest.importorskip("mujoco")
    prm = np.array([0.75, 1.05, 300.0, 1.0, 0.5, 1.6, 1.5, 1.3, 1.2])
    lr = np.array([0.2, 0.3])
    lengths, vels = np.linspace(0.17, 0.36, 23), np.linspace(-0.15, 0.12, 23)
    mj = np.array([[-mujoco.mju_muscleGain(l, v, lr, 1.0, prm) for v in vels] for l in lengths])
    mj_bias = np.array([-mujoco.mju_muscleBias(l, lr, 1.0, prm) for l in lengths])
    L, V, l0 = curves.mujoco_normalize(jnp.asarray(lengths)[:, None], jnp.asarray(vels)[None, :], lr, prm[:2])
    ours = 300.0 * curves.mujoco_force_length(L, 0.5, 1.6) * curves.mujoco_force_velocity(V / 1.5, 1.2)
    np.testing.assert_allclose(np.asarray(ours), mj, atol=1e-10)
    np.testing.assert_allclose(np.asarray(300.0 * curves.mujoco_passive_force(L[:, 0], 1.6, 1.3)), mj_bias, atol=1e-10)
    assert float(curves.mujoco_force_length(1.0, 0.5, 1.6)) == 1.0
    assert float(curves.mujoco_force_velocity(0.0, 1.2)) == 1.0
    for u, a in [(0.9, 0.2), (0.1, 0.5), (0.5, 0.5), (1.3, -0.1)]:
        for width in (0.0, 0.3):
            ref = mujoco.mju_muscleDynamics(u, a, np.array([0.01, 0.04, width]))
            assert float(act.mujoco_derivative(u, a, 0.01, 0.04, width)) == pytest.approx(ref, rel=1e-12)


def test_degroote_activation_against_a_hand_computed_step(x64):
    u, a, tau_a, tau_d, dt = 0.9, 0.2, 0.015, 0.060, 1e-3
    f = 0.5 * math.tanh(0.1 * (u - a))
    rate = (f + 0.5) / (tau_a * (0.5 + 1.5 * a)) + (0.5 - f) * (0.5 + 1.5 * a) / tau_d
    assert float(act.degroote_derivative(u, a)) == pytest.approx(rate * (u - a), rel=1e-12)
    assert float(act.degroote_derivative(u, a)) == pytest.approx(35.54553764608584, rel=1e-10)  # OpenSim 4.6
    # one Euler step of the model moves every activation by dt · da/dt and nothing else
    x = me.initial_state(1.0, 0.0, a)
    x1 = x + dt * jax.jit(me.derivative)(x, 0.0, jnp.full(6, u), me.cast(me.arm26(), jnp.float64))
    np.testing.assert_allclose(np.asarray(x1[2:]), a + dt * rate * (u - a), rtol=1e-12)
    assert float(act.degroote_derivative(0.3, 0.3)) == 0.0


def test_moment_arms_are_minus_the_finite_difference_of_path_length(x64):
    g = me.cast(me.arm26(), jnp.float64).geometry
    h = 1e-6
    theta = jnp.asarray([0.2, 1.0, 1.9])
    moment_arm, length = jax.jit(geo.moment_arm), jax.jit(geo.muscle_tendon_length)  # one program each, not op by op
    r = np.asarray(moment_arm(theta, g))
    fd = -(np.asarray(length(theta + h, g)) - np.asarray(length(theta - h, g))) / (2 * h)
    np.testing.assert_allclose(r, fd, atol=1e-9)
    r = np.asarray(moment_arm(jnp.asarray(1.57), g))
    assert np.all(r[:3] > 0.015) and np.all(r[3:] < -0.01)  # flexors flex, extensors extend
    # batched angles against one angle at a time
    np.testing.assert_allclose(np.asarray(moment_arm(theta, g))[1], np.asarray(moment_arm(theta[1], g)))


def test_polynomial_and_table_reproduce_a_path(x64):
    g = me.cast(me.arm26(), jnp.float64).geometry
    theta = np.linspace(0.0, 2.3, 47)
    lengths, arms = (np.asarray(v) for v in jax.jit(geo.length_and_moment_arm)(jnp.asarray(theta), g))
    poly = geo.fit_polynomial(theta, lengths, 8)
    table = geo.tabulate(theta[0], theta[1] - theta[0], lengths, -arms)
    fine = jnp.asarray(np.linspace(0.01, 2.29, 91))
    both = jax.jit(geo.length_and_moment_arm)
    ref_l, ref_r = both(fine, g)
    for fit, tol_l, tol_r in ((poly, 5e-6, 2e-4), (table, 1e-7, 2e-5)):
        fl, fr = both(fine, fit)
        np.testing.assert_allclose(np.asarray(fl), np.asarray(ref_l), atol=tol_l)
        np.testing.assert_allclose(np.asarray(fr), np.asarray(ref_r), atol=tol_r)
    with pytest.raises(ValueError):
        geo.fit_polynomial(theta[:5], lengths[:5], 8)
    with pytest.raises(ValueError):
        geo.path_geometry([[("humerus", (0, 0, 0))]], (0, 0, 0))


def _final_theta(strength, excitation, params, n_steps=25, dt=0.008):
    p = me.weaken(params, strength)
    dtype = params.muscles.max_isometric_force_n.dtype
    x0 = me.initial_state(1.0, 0.0, 0.05, dtype=dtype)
    u = jnp.broadcast_to(jnp.asarray(excitation, dtype), (n_steps, 6))
    xs = me.rollout(x0, jnp.zeros(n_steps, dtype), u, p, dt)
    return xs[-1, 0]


@pytest.mark.slow
def test_gradients_through_a_rollout_match_central_differences(x64):
    params = me.prepare(me.cast(me.arm26(), jnp.float64))  # the exact hinge form of the paths: light to compile
    u = jnp.asarray([0.2, 0.2, 0.2, 0.1, 0.1, 0.1])
    f = jax.jit(_final_theta)
    g_strength, g_u = jax.grad(f, argnums=(0, 1))(1.0, u, params)
    h = 1e-6
    fd_s = (f(1.0 + h, u, params) - f(1.0 - h, u, params)) / (2 * h)
    assert float(g_strength) == pytest.approx(float(fd_s), rel=1e-6)
    for i in (0, 4):
        e = jnp.zeros(6).at[i].set(h)
        fd = (f(1.0, u + e, params) - f(1.0, u - e, params)) / (2 * h)
        assert float(g_u[i]) == pytest.approx(float(fd), rel=1e-5)
    assert abs(float(g_u[0])) > 0.1  # the excitation matters: the test can fail


@pytest.mark.slow
def test_vmap_over_patients_equals_a_loop_and_float32_tracks_float64(x64):
    base = me.prepare(me.cast(me.arm26(), jnp.float64))
    masses, coms, strengths = jnp.asarray([1.2, 1.6, 2.0]), jnp.asarray([0.16, 0.18, 0.2]), jnp.asarray([0.5, 1.0, 1.5])

    def patient(mass, com, strength):
        body = ElbowParams(inertia=mass * com ** 2 * 1.4, damping=0.2, mass=mass, length=com, gravity=9.81)
        return me.scale_to_segment(base, body, mass, com, strength=strength)

    u = jnp.asarray([0.15, 0.15, 0.15, 0.1, 0.1, 0.1])
    run = jax.jit(lambda p: _final_theta(1.0, u, p, n_steps=10))
    batched = jax.jit(jax.vmap(lambda m, c, s: run(patient(m, c, s))))(masses, coms, strengths)
    looped = [run(patient(m, c, s)) for m, c, s in zip(masses, coms, strengths)]
    np.testing.assert_allclose(np.asarray(batched), np.asarray(looped), rtol=1e-12)
    assert float(jnp.ptp(batched)) > 1e-3
    f32 = run(me.cast(patient(masses[1], coms[1], strengths[1]), jnp.float32))
    assert f32.dtype == jnp.float32 and float(f32) == pytest.approx(float(looped[1]), abs=1e-4)


def test_scaling_to_a_segment_follows_cross_section(x64):
    base = me.cast(me.arm26(), jnp.float64)
    same = me.scale_to_segment(base, base.body, me.ARM26_FOREARM_MASS_KG, me.ARM26_FOREARM_COM_M)
    np.testing.assert_allclose(np.asarray(same.muscles.max_isometric_force_n),
                               np.asarray(base.muscles.max_isometric_force_n))
    heavy = me.scale_to_segment(base, base.body, 2 * me.ARM26_FOREARM_MASS_KG, me.ARM26_FOREARM_COM_M)
    np.testing.assert_allclose(np.asarray(heavy.muscles.max_isometric_force_n),
                               2 * np.asarray(base.muscles.max_isometric_force_n))
    long = me.scale_to_segment(base, base.body, me.ARM26_FOREARM_MASS_KG, 1.1 * me.ARM26_FOREARM_COM_M,
                               strength=0.5)
    np.testing.assert_allclose(np.asarray(long.muscles.max_isometric_force_n),
                               0.5 / 1.1 * np.asarray(base.muscles.max_isometric_force_n))
    # geometric similarity: lengths x1.1 at the same angle, moment arms too
    np.testing.assert_allclose(np.asarray(geo.moment_arm(jnp.asarray(1.0), long.geometry)),
                               1.1 * np.asarray(geo.moment_arm(jnp.asarray(1.0), base.geometry)), rtol=1e-12)


def test_hinge_geometry_equals_the_via_point_paths(x64):
    """(rollout_patients on it against the plain rollout: tests/test_muscles_batch.py)"""
    base = me.cast(me.arm26(), jnp.float64)
    theta = jnp.linspace(-0.3, 2.5, 29)
    hinge = geo.hinge_geometry(base.geometry)
    for a, b in zip(geo.length_and_moment_arm(theta, base.geometry), geo.length_and_moment_arm(theta, hinge)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), atol=1e-14)
