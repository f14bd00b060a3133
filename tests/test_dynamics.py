"""elbow_jax.dynamics against scipy, finite differences and closed forms."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from elbow_jax import dynamics
from elbow_jax.dynamics import ElbowParams

FIELDS = [f.name for f in dataclasses.fields(ElbowParams)]
PATIENT = ElbowParams(inertia=0.8, damping=1.5, mass=1.3, length=0.25, gravity=9.81)
# One jitted rollout for the whole module: eager calls would retrace the scan every time.
rollout = jax.jit(dynamics.rollout, static_argnames="integrator")


def reference_rollout(x0, taus, params, dt, rtol=1e-10, atol=1e-13):
    """Zero-order-hold torques integrated by DOP853, restarted at each step."""
    p = {name: float(getattr(params, name)) for name in FIELDS}

    def rhs(_, y, tau):
        theta, theta_dot = y
        return [theta_dot, (tau - p["damping"] * theta_dot
                            - p["mass"] * p["gravity"] * p["length"] * np.sin(theta)) / p["inertia"]]

    xs = [np.asarray(x0, dtype=np.float64)]
    for tau in np.asarray(taus, dtype=np.float64):
        sol = solve_ivp(rhs, (0.0, dt), xs[-1], method="DOP853", rtol=rtol, atol=atol, args=(tau,))
        xs.append(sol.y[:, -1])
    return np.stack(xs)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rk4_matches_dop853_on_random_torques(x64, seed):
    # RK4's global error is O(dt^4): observed <= 1.2e-7 over these runs at
    # dt = 0.02 s (dt^4 = 1.6e-7); the bound 1e-6 rad (rad/s) is ~6 dt^4.
    # Explicit Euler misses by ~1e-2 here, so the bound discriminates.
    rng = np.random.default_rng(seed)
    x0 = rng.uniform([-2.0, -5.0], [2.0, 5.0])
    taus = rng.uniform(-5.0, 5.0, size=100)
    params, dt = (ElbowParams(), PATIENT)[seed % 2], 0.02
    got = np.asarray(rollout(jnp.asarray(x0), jnp.asarray(taus), params, dt))
    want = reference_rollout(x0, taus, params, dt)
    assert got.dtype == np.float64 and got.shape == (101, 2)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)
    euler = np.asarray(rollout(jnp.asarray(x0), jnp.asarray(taus), params, dt, integrator="euler"))
    assert np.abs(euler - want).max() > 1e-4


@pytest.mark.parametrize(
    "integrator, dts, order",
    [("euler", (0.01, 0.005, 0.0025), 1), ("semi_implicit_euler", (0.01, 0.005, 0.0025), 1),
     ("rk4", (0.1, 0.05, 0.025), 4)],
)
def test_observed_order_of_accuracy(x64, integrator, dts, order):
    # Piecewise-constant torque on 0.2 s segments (aligned with every dt), 1 s horizon.
    segment, taus_seg = 0.2, np.array([3.0, -4.0, 1.5, 5.0, -2.0])
    x0 = np.array([0.5, 1.0])
    want = reference_rollout(x0, taus_seg, ElbowParams(), segment, rtol=1e-12, atol=1e-14)[-1]
    errors = []
    for dt in dts:
        taus = np.repeat(taus_seg, round(segment / dt))
        final = rollout(jnp.asarray(x0), jnp.asarray(taus), ElbowParams(), dt, integrator=integrator)[-1]
        errors.append(np.abs(np.asarray(final) - want).max())
    observed = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    np.testing.assert_allclose(observed, order, atol=0.1)


def _loss(x0, taus, params, integrator="rk4"):
    """A scalar that weights every state of the trajectory differently."""
    xs = dynamics.rollout(x0, taus, params, 0.05, integrator)
    w = jnp.linspace(0.5, 1.5, xs.shape[0])[:, None] * jnp.array([1.0, -0.3])
    return jnp.sum(w * jnp.sin(xs))


def _central_diff(f, x, h=1e-6):
    x = np.asarray(x, dtype=np.float64)
    grad = np.zeros_like(x)
    for i in np.ndindex(x.shape):
        e = np.zeros_like(x)
        e[i] = h
        grad[i] = (f(x + e) - f(x - e)) / (2 * h)
    return grad


@pytest.mark.parametrize("integrator", ["rk4", "semi_implicit_euler"])
def test_grad_of_rollout_matches_finite_differences(x64, integrator):
    rng = np.random.default_rng(3)
    x0 = jnp.asarray([0.4, -0.7])
    taus = jnp.asarray(rng.uniform(-3, 3, size=20))
    loss = jax.jit(lambda x0, taus, params: _loss(x0, taus, params, integrator))
    g_x0, g_taus, g_params = jax.grad(loss, argnums=(0, 1, 2))(x0, taus, PATIENT)

    fd = lambda v: float(loss(jnp.asarray(v), taus, PATIENT))  # noqa: E731
    np.testing.assert_allclose(g_x0, _central_diff(fd, x0), rtol=1e-6, atol=1e-8)
    fd = lambda v: float(loss(x0, jnp.asarray(v), PATIENT))  # noqa: E731
    np.testing.assert_allclose(g_taus, _central_diff(fd, taus), rtol=1e-6, atol=1e-8)
    for name in FIELDS:
        base = float(getattr(PATIENT, name))
        fd = lambda v: float(loss(x0, taus, PATIENT.replace(**{name: float(v)})))  # noqa: E731,B023
        want = _central_diff(fd, np.array(base), h=1e-6 * base)
        got = getattr(g_params, name)
        assert abs(want) > 1e-4, name  # each field really matters
        np.testing.assert_allclose(got, want, rtol=1e-6, err_msg=name)


def test_jacobian_of_final_state_matches_finite_differences(x64):
    final = jax.jit(lambda x0, taus: dynamics.rollout(x0, taus, PATIENT, 0.05)[-1])
    x0, taus = jnp.asarray([1.0, 0.5]), jnp.linspace(-2.0, 3.0, 15)
    jac_x0, jac_tau = jax.jit(jax.jacobian(final, argnums=(0, 1)))(x0, taus)
    assert jac_x0.shape == (2, 2) and jac_tau.shape == (2, 15)
    h = 1e-6
    fd_x0 = np.stack([(final(x0 + h * e, taus) - final(x0 - h * e, taus)) / (2 * h)
                      for e in jnp.eye(2)], axis=1)
    np.testing.assert_allclose(jac_x0, fd_x0, rtol=1e-7, atol=1e-9)
    for i in (0, 7, 14):
        e = jnp.zeros(15).at[i].set(h)
        fd_tau = (final(x0, taus + e) - final(x0, taus - e)) / (2 * h)
        np.testing.assert_allclose(jac_tau[:, i], fd_tau, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(jac_tau[:, 14], [0.05**2 / 2 / 0.8, 0.05 / 0.8], rtol=0.1)  # last-step impulse


@pytest.mark.parametrize("integrator", dynamics.INTEGRATORS)
def test_jit_and_vmap_agree_with_plain_calls(x64, integrator):
    rng = np.random.default_rng(4)
    xs = jnp.asarray(rng.uniform(-2, 2, size=(6, 2)))
    taus = jnp.asarray(rng.uniform(-5, 5, size=6))
    patients = jax.tree.map(lambda *v: jnp.asarray(v), *[
        ElbowParams(inertia=0.5 + 0.2 * i, mass=0.8 + 0.1 * i) for i in range(6)])
    plain = np.stack([dynamics.step(xs[i], taus[i], jax.tree.map(lambda v: v[i], patients), 0.02,
                                    integrator) for i in range(6)])
    vmapped = jax.vmap(dynamics.step, (0, 0, 0, None, None))(xs, taus, patients, 0.02, integrator)
    jitted = jax.jit(dynamics.step, static_argnames="integrator")(
        xs, taus, patients, 0.02, integrator=integrator)  # batch shape via broadcasting
    np.testing.assert_allclose(vmapped, plain, rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(jitted, plain, rtol=1e-14, atol=1e-15)
    assert len({tuple(np.round(r, 12)) for r in plain}) == 6  # the patients really differ

    # Leading batch shape (2, 3) and a (T, 2, 3) torque sequence through rollout.
    taus_seq = jnp.asarray(rng.uniform(-5, 5, size=(8, 2, 3)))
    batched = rollout(xs.reshape(2, 3, 2), taus_seq, PATIENT, 0.02, integrator=integrator)
    assert batched.shape == (9, 2, 3, 2)
    one = dynamics.rollout(xs[4], taus_seq[:, 1, 1], PATIENT, 0.02, integrator)
    np.testing.assert_allclose(batched[:, 1, 1], one, rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(rollout(xs[4], taus_seq[:, 1, 1], PATIENT, 0.02, integrator=integrator),
                               one, rtol=1e-14, atol=1e-15)


@pytest.mark.parametrize("integrator", dynamics.INTEGRATORS)
def test_gravity_compensation_holds_equilibrium(x64, integrator):
    thetas = jnp.asarray([0.3, jnp.pi / 4, 1.2, 2.5])
    tau = dynamics.gravity_torque(thetas, PATIENT)
    np.testing.assert_allclose(tau, 1.3 * 9.81 * 0.25 * np.sin(np.asarray(thetas)), rtol=1e-14)
    x0 = jnp.stack([thetas, jnp.zeros(4)], axis=-1)
    xs = rollout(x0, jnp.broadcast_to(tau, (200, 4)), PATIENT, 0.02, integrator=integrator)
    np.testing.assert_allclose(xs[-1], x0, atol=1e-12)
    # Without the compensation the arm falls: the test can fail.
    falls = rollout(x0, jnp.zeros((200, 4)), PATIENT, 0.02, integrator=integrator)
    assert np.all(np.abs(falls[-1, :, 0] - thetas) > 0.1)


@settings(max_examples=25, deadline=None)
@given(theta=st.floats(-3.0, 3.0), theta_dot=st.floats(-10.0, 10.0), theta_ddot=st.floats(-20.0, 20.0))
def test_inverse_dynamics_inverts_derivative(theta, theta_dot, theta_ddot):
    with jax.enable_x64(True):
        tau = dynamics.inverse_dynamics(theta, theta_dot, theta_ddot, PATIENT)
        x = jnp.asarray([theta, theta_dot])
        np.testing.assert_allclose(dynamics.derivative(x, tau, PATIENT), [theta_dot, theta_ddot],
                                   rtol=1e-12, atol=1e-11)


_energy_rollout = jax.jit(lambda x0: dynamics.mechanical_energy(
    rollout(x0, jnp.zeros(250), PATIENT, 0.02), PATIENT))


@settings(max_examples=40, deadline=None)
@given(theta=st.floats(-3.0, 3.0), theta_dot=st.floats(-10.0, 10.0))
def test_energy_never_increases_without_torque(theta, theta_dot):
    # dE/dt = -b θ̇² <= 0 under zero torque; RK4 keeps it per step (observed
    # max step increase over 20,000 random starts: -1e-13 J, i.e. none).
    with jax.enable_x64(True):
        energy = np.asarray(_energy_rollout(jnp.asarray([theta, theta_dot])))
    assert np.all(np.diff(energy) <= 1e-12 * max(1.0, energy[0]))
    if theta_dot ** 2 + theta ** 2 > 1e-2:
        assert energy[-1] < 0.9 * energy[0]  # and it does dissipate


def test_energy_closed_form():
    x = jnp.asarray([[jnp.pi / 2, 2.0], [0.0, 0.0]])
    np.testing.assert_allclose(dynamics.mechanical_energy(x, PATIENT),
                               [0.5 * 0.8 * 4.0 + 1.3 * 9.81 * 0.25, 0.0], rtol=1e-6)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_float32_and_float64(dtype):
    def final_theta(x0, taus):
        return dynamics.rollout(x0, taus, ElbowParams(), 0.02)[-1, 0]

    with jax.enable_x64(True):
        ref = np.asarray(rollout(jnp.asarray([0.2, 0.0]), jnp.full((50,), 2.0), ElbowParams(), 0.02))
    with jax.enable_x64(dtype == jnp.float64):
        x0, taus = jnp.asarray([0.2, 0.0], dtype), jnp.full((50,), 2.0, dtype)
        xs = rollout(x0, taus, ElbowParams(), 0.02)
        g = jax.jit(jax.grad(final_theta, argnums=1))(x0, taus)
        assert xs.dtype == dtype and g.dtype == dtype
        xs, g = np.asarray(xs, np.float64), np.asarray(g)
    assert np.all(np.isfinite(g)) and np.all(g > 0)  # more torque at any step, larger final angle
    np.testing.assert_allclose(xs, ref,
                               atol=1e-5 if dtype == jnp.float32 else 1e-14)


@pytest.mark.parametrize("name", FIELDS)
@pytest.mark.parametrize("bad", [-1.0, 0.0, float("nan"), float("inf")])
def test_validate_names_the_bad_field(name, bad):
    with pytest.raises(ValueError, match=rf"ElbowParams\.{name}\b"):
        ElbowParams(**{name: bad}).validate()
    assert ElbowParams().validate() == ElbowParams()


def test_unknown_integrator_raises():
    with pytest.raises(ValueError, match="integrator"):
        dynamics.step(jnp.zeros(2), 0.0, integrator="rk45")
    with pytest.raises(ValueError, match="integrator"):
        dynamics.rollout(jnp.zeros(2), jnp.zeros(3), integrator="midpoint")


def test_float32_sine_polynomial_is_accurate():
    # dynamics.sin replaces XLA:CPU's scalar float32 sine (see its docstring).
    x = np.concatenate([np.linspace(-7, 7, 200_001), np.linspace(-1e4, 1e4, 200_001)]).astype(np.float32)
    x64 = x.astype(np.float64)
    sin = np.asarray(jax.jit(dynamics.sin)(x))
    cos = np.asarray(jax.jit(jax.vmap(jax.grad(dynamics.sin)))(x))
    assert sin.dtype == np.float32
    ulp = np.spacing(np.float32(1.0))  # 1.19e-7
    assert np.abs(sin - np.sin(x64)).max() <= 1.0 * ulp  # observed 0.65 ulp of 1
    assert np.abs(cos - np.cos(x64)).max() <= 1.0 * ulp
    tiny = np.float32([1e-30, -3e-8, 0.0])  # relative accuracy near zero
    np.testing.assert_allclose(np.asarray(dynamics.sin(tiny)), tiny, rtol=1e-7)
    assert np.isnan(np.asarray(dynamics.sin(np.float32([np.nan, np.inf])))).all()
    with jax.enable_x64(True):  # float64 keeps jnp.sin
        x = jnp.linspace(-10.0, 10.0, 101)
        np.testing.assert_array_equal(dynamics.sin(x), jnp.sin(x))
