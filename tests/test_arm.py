"""The two-link arm: equations re-derived, integrator accuracy, energy, reductions, gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from elbow_jax import arm, dynamics
from elbow_jax.dynamics import anthropometry
from elbow_jax.arm import ArmParams

P = ArmParams()


def _random_states(seed, n):
    rng = np.random.default_rng(seed)
    q = rng.uniform(-3.0, 3.0, (n, 2))
    qd = rng.uniform(-5.0, 5.0, (n, 2))
    return np.concatenate([q, qd], -1), rng.uniform(-4.0, 4.0, (n, 2))


def _lagrangian_torque(q, qd, qdd, p):
    """τ from the Euler-Lagrange equations of the COM positions, by autodiff (no M, C, G)."""
    def coms(q):
        e = jnp.array([jnp.sin(q[0]), -jnp.cos(q[0])])
        f = jnp.array([jnp.sin(q[0] + q[1]), -jnp.cos(q[0] + q[1])])
        return p.lc1 * e, p.l1 * e + p.lc2 * f

    def lagrangian(q, qd):
        (c1, c2), (v1, v2) = jax.jvp(coms, (q,), (qd,))
        kinetic = 0.5 * (p.m1 * v1 @ v1 + p.m2 * v2 @ v2 + p.I1 * qd[0] ** 2 + p.I2 * (qd[0] + qd[1]) ** 2)
        potential = p.gravity * (p.m1 * c1[1] + p.m2 * c2[1])
        return kinetic - potential

    dl_dqd = jax.grad(lagrangian, 1)
    mass = jax.jacobian(dl_dqd, 1)(q, qd)
    mixed = jax.jacobian(dl_dqd, 0)(q, qd)
    passive = jnp.array([p.b1 * qd[0] + p.k1 * (q[0] - p.q1_rest), p.b2 * qd[1] + p.k2 * (q[1] - p.q2_rest)])
    return mass @ qdd + mixed @ qd - jax.grad(lagrangian, 0)(q, qd) + passive, mass


def test_equations_match_a_lagrangian_derivation(x64):
    p = ArmParams(k1=1.5, k2=0.7, q1_rest=0.3, q2_rest=1.0)
    x, qdd = _random_states(0, 8)
    tau_ref, mass_ref = jax.jit(jax.vmap(_lagrangian_torque, (0, 0, 0, None)))(x[:, :2], x[:, 2:], qdd, p)
    np.testing.assert_allclose(arm.inverse_dynamics(x[:, :2], x[:, 2:], qdd, p), tau_ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(arm.mass_matrix(x[:, :2], p), mass_ref, rtol=1e-12, atol=1e-14)
    # the pieces add up to the whole
    q, qd = x[:, :2], x[:, 2:]
    whole = arm.inverse_dynamics(q, qd, np.zeros_like(qdd), p)
    parts = arm.coriolis(q, qd, p) + arm.gravity_torque(q, p) + arm.passive_torque(q, qd, p)
    np.testing.assert_allclose(whole, parts, rtol=1e-12, atol=1e-12)


def test_inverse_then_forward_dynamics_is_identity(x64):
    x, qdd = _random_states(1, 64)
    tau = arm.inverse_dynamics(x[:, :2], x[:, 2:], qdd, P)
    xdot = arm.derivative(x, tau, P)
    np.testing.assert_allclose(xdot[:, 2:], qdd, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(xdot[:, :2], x[:, 2:], rtol=0, atol=0)


@pytest.mark.parametrize("seed", [0, 1])
def test_rk4_matches_dop853_on_random_torques(x64, seed):
    rng = np.random.default_rng(seed)
    dt, steps = 0.01, 100
    # ±2 N·m at the shoulder, ±1 at the elbow: up to ~4 rad/s. RK4's error grows as the
    # motion gets faster: ±8/±4 N·m (~9 rad/s) gives 1e-5 rad, ±4/±2 gives 2.5e-6 rad.
    taus = rng.uniform(-2.0, 2.0, (steps, 2)) * np.array([1.0, 0.5])
    x0 = np.array([rng.uniform(-1, 1), rng.uniform(0, 2), rng.uniform(-2, 2), rng.uniform(-2, 2)])
    traj = np.asarray(arm.rollout(x0, taus, P, dt))
    x, f, err = x0, jax.jit(arm.derivative), 0.0
    for k in range(steps):
        sol = solve_ivp(lambda t, y: np.asarray(f(y, taus[k], P)), (0.0, dt), x,
                        method="DOP853", rtol=1e-10, atol=1e-12)
        x = sol.y[:, -1]
        err = max(err, np.abs(traj[k + 1, :2] - x[:2]).max())
    assert err <= 1e-6  # observed 7e-7 to 8.5e-7
    assert np.abs(traj[:, 2:]).max() > 2.5  # the arm did move fast


@pytest.mark.parametrize("integrator, order", [("euler", 1), ("semi_implicit_euler", 1), ("rk4", 4)])
def test_observed_order_of_accuracy(x64, integrator, order):
    x0, tau = jnp.array([0.5, 1.0, 0.0, 0.0]), jnp.array([1.0, 0.5])
    fine = arm.rollout(x0, jnp.tile(tau, (2048, 1)), P, 0.5 / 2048)[-1]
    errs = [np.abs(arm.rollout(x0, jnp.tile(tau, (n, 1)), P, 0.5 / n, integrator)[-1] - fine).max()
            for n in (64, 128)]
    assert np.log2(errs[0] / errs[1]) == pytest.approx(order, abs=0.15)


def test_energy_is_conserved_without_damping_and_falls_with_it(x64):
    x0, taus = jnp.array([1.0, 0.5, 0.0, 0.0]), jnp.zeros((600, 2))
    free = ArmParams(b1=0.0, b2=0.0, k1=2.0, k2=1.0, q1_rest=0.2)  # springs conserve energy too
    drift = [np.abs(e - e[0]).max() / e[0] for e in
             (arm.mechanical_energy(arm.rollout(x0, taus[: int(3 / dt)], free, dt), free) for dt in (0.01, 0.005))]
    assert drift[1] <= 1e-6  # 3 s of a free double pendulum: 4.8e-7 at dt 0.005 (1.3e-5 at 0.01)
    assert drift[0] / drift[1] >= 12  # RK4: halving dt cuts the drift by ~2^4
    x0 = jnp.array([1.2, 0.8, 1.0, -2.0])
    damped = ArmParams(k1=2.0, k2=1.0, q1_rest=0.2)
    e = np.asarray(arm.mechanical_energy(arm.rollout(x0, taus, damped, 0.01), damped))
    assert np.all(np.diff(e) <= 1e-12) and e[-1] < 0.5 * e[0]
    assert float(arm.mechanical_energy(jnp.zeros(4), P)) == 0.0


def _hold_shoulder_derivative(x, tau2, p):
    """The arm with the shoulder torque that keeps q̈1 = 0 (and so q1 fixed from rest)."""
    m11, m12, m22, n1, n2 = arm._bias(x[0], x[1], x[2], x[3], p)
    qdd2 = (tau2 - n2) / m22
    return arm.derivative(x, jnp.stack([m12 * qdd2 + n1, tau2]), p)


@pytest.mark.parametrize("q1", [0.0, 0.7])
def test_fixed_shoulder_reduces_to_the_1dof_elbow(x64, q1):
    """Elbow row with q̇1 = q̈1 = 0 is the 1-DOF model in the absolute forearm angle q1 + q2,
    with I = I2 + m2 lc2² (about the elbow), b = b2, m = m2, l = lc2."""
    p = arm.arm_subject(80.0, 1.8)
    elbow = dynamics.ElbowParams(inertia=p.I2 + p.m2 * p.lc2**2, damping=p.b2, mass=p.m2,
                                 length=p.lc2, gravity=p.gravity)
    rng = np.random.default_rng(3)
    taus = rng.uniform(-3.0, 3.0, 100)
    dt = 0.01

    def body(x, tau2):
        k1 = _hold_shoulder_derivative(x, tau2, p)
        k2 = _hold_shoulder_derivative(x + 0.5 * dt * k1, tau2, p)
        k3 = _hold_shoulder_derivative(x + 0.5 * dt * k2, tau2, p)
        k4 = _hold_shoulder_derivative(x + dt * k3, tau2, p)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return x, x

    _, xs = jax.lax.scan(body, jnp.array([q1, 0.4, 0.0, 0.0]), taus)
    ref = dynamics.rollout(jnp.array([q1 + 0.4, 0.0]), taus, elbow, dt)[1:]
    np.testing.assert_allclose(xs[:, 0], q1, atol=1e-13)
    np.testing.assert_allclose(xs[:, 0] + xs[:, 1], ref[:, 0], atol=1e-12)
    np.testing.assert_allclose(xs[:, 3], ref[:, 1], atol=1e-11)
    assert np.ptp(np.asarray(ref[:, 0])) > 0.5
    # the 1-DOF patient of the same subject is exactly that elbow
    patient = anthropometry.elbow_patient(80.0, 1.8, damping=p.b2)
    assert patient.inertia == pytest.approx(elbow.inertia, rel=3e-3)  # Winter's rounding


def test_forward_kinematics_and_jacobian(x64):
    q = jnp.array([0.0, 0.0])
    elbow, hand = arm.forward_kinematics(q, P)
    np.testing.assert_allclose(elbow, [0.0, -P.l1], atol=1e-15)
    np.testing.assert_allclose(hand, [0.0, -P.l1 - P.l2], atol=1e-15)
    _, hand = arm.forward_kinematics(jnp.array([np.pi / 2, np.pi / 2]), P)  # forward, forearm up
    np.testing.assert_allclose(hand, [P.l1, P.l2], atol=1e-15)
    qs = jnp.asarray(_random_states(4, 16)[0][:, :2])
    ad = jax.vmap(jax.jacobian(lambda q: arm.forward_kinematics(q, P)[1]))(qs)
    np.testing.assert_allclose(arm.jacobian(qs, P), ad, rtol=1e-12, atol=1e-14)
    eps = 1e-6
    fd = np.stack([(arm.forward_kinematics(qs + eps * np.eye(2)[j], P)[1]
                    - arm.forward_kinematics(qs - eps * np.eye(2)[j], P)[1]) / (2 * eps)
                   for j in range(2)], -1)
    np.testing.assert_allclose(arm.jacobian(qs, P), fd, atol=1e-9)
    # inverse kinematics round trip on elbow-flexed poses
    q = jnp.array([[0.3, 0.5], [-0.5, 2.0], [1.5, 1.0]])
    np.testing.assert_allclose(arm.inverse_kinematics(arm.forward_kinematics(q, P)[1], P), q, atol=1e-10)


@pytest.mark.slow
def test_gradients_wrt_every_param_match_finite_differences(x64):
    p = ArmParams(k1=1.0, k2=0.5, q1_rest=0.1, q2_rest=0.2)
    x0, taus = jnp.array([0.4, 0.9, 0.5, -0.3]), jnp.tile(jnp.array([2.0, 1.0]), (20, 1))

    @jax.jit
    def loss(p):
        return jnp.sum(arm.rollout(x0, taus, p, 0.01)[-1] ** 2)

    grads = jax.jit(jax.grad(loss))(p)
    names = ["m1", "l1", "lc1", "I1", "m2", "lc2", "I2", "b1", "b2", "k1", "k2", "q1_rest", "q2_rest", "gravity"]
    for name in names:
        h = 1e-6 * max(1.0, abs(getattr(p, name)))
        fd = (loss(p.replace(**{name: getattr(p, name) + h})) - loss(p.replace(**{name: getattr(p, name) - h}))) / (2 * h)
        np.testing.assert_allclose(getattr(grads, name), fd, rtol=1e-6, atol=1e-9, err_msg=name)
    assert abs(grads.I2) > 1e-3 and abs(grads.gravity) > 1e-3
    # state and torque Jacobians of one step
    x, tau = x0, jnp.array([1.0, -0.5])
    jx, ju = jax.jit(jax.jacobian(arm.step, (0, 1)))(x, tau, p)
    step = jax.jit(jax.vmap(arm.step, (0, 0, None)))
    ex, eu = 1e-6 * np.eye(4), 1e-6 * np.eye(2)
    fd_x = (step(x + ex, jnp.tile(tau, (4, 1)), p) - step(x - ex, jnp.tile(tau, (4, 1)), p)) / 2e-6
    fd_u = (step(jnp.tile(x, (2, 1)), tau + eu, p) - step(jnp.tile(x, (2, 1)), tau - eu, p)) / 2e-6
    np.testing.assert_allclose(jx, fd_x.T, atol=1e-8)
    np.testing.assert_allclose(ju, fd_u.T, atol=1e-8)


@pytest.mark.slow
def test_jit_and_vmap_agree_with_plain_calls():
    x, tau = (jnp.asarray(a, jnp.float32) for a in _random_states(5, 4))
    plain = np.stack([arm.step(x[i], tau[i], P) for i in range(4)])
    np.testing.assert_allclose(jax.jit(jax.vmap(arm.step, (0, 0, None)))(x, tau, P), plain, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(arm.step(x, tau, P), plain, rtol=1e-6, atol=1e-6)
    # a batch of subjects through vmap over params
    subjects = arm.arm_subject(jnp.array([55.0, 90.0]), jnp.array([1.55, 1.9]))
    subjects = jax.tree.map(lambda v: jnp.broadcast_to(v, (2,)), subjects)
    out = jax.vmap(arm.step, (None, None, 0))(x[0], tau[0], subjects)
    for i, (m, h) in enumerate(((55.0, 1.55), (90.0, 1.9))):
        np.testing.assert_allclose(out[i], arm.step(x[0], tau[0], arm.arm_subject(m, h)), rtol=1e-5)


def test_float32_tracks_float64():
    x0 = np.array([0.4, 0.9, 0.5, -0.3])
    taus = np.tile([3.0, 1.0], (100, 1))
    out32 = arm.rollout(jnp.asarray(x0, jnp.float32), jnp.asarray(taus, jnp.float32), P)
    assert out32.dtype == jnp.float32
    with jax.enable_x64(True):
        out64 = np.asarray(arm.rollout(jnp.asarray(x0), jnp.asarray(taus), P))
        assert arm.step(jnp.asarray(x0), jnp.asarray(taus[0]), P).dtype == jnp.float64
    np.testing.assert_allclose(out32, out64, atol=2e-4)


def test_params_validate_naming_the_field():
    assert P.validate() is P
    assert P.m2 == pytest.approx(1.65) and P.lc2 == pytest.approx(0.174251)
    for field, value in (("m1", 0.0), ("I2", -1.0), ("b1", -0.1), ("gravity", np.nan), ("q2_max", -1.0)):
        with pytest.raises(ValueError, match=f"ArmParams.{field}"):
            P.replace(**{field: value}).validate()


def test_joint_limits_stop_inelastically():
    x = jnp.array([[4.0, 0.5, 1.0, 0.3], [0.0, -0.1, -1.0, -2.0], [0.0, 1.0, 1.0, -2.0]])
    out = arm.apply_joint_limits(x, P)
    np.testing.assert_allclose(out, [[np.pi, 0.5, 0.0, 0.3], [0.0, 0.0, -1.0, 0.0], [0.0, 1.0, 1.0, -2.0]], atol=1e-6)


@pytest.mark.parametrize("integrator", ["euler", "semi_implicit_euler", "rk4"])
def test_step_split_equals_step(integrator):
    x, tau = (jnp.asarray(a, jnp.float32) for a in _random_states(6, 8))
    whole = arm.step(x, tau, P, 0.01, integrator)
    split = arm.step_split(tuple(x.T), tuple(tau.T), P, 0.01, integrator)
    np.testing.assert_allclose(jnp.stack(split, -1), whole, rtol=1e-6, atol=1e-6)
    assert np.abs(whole - x).max() > 1e-3
