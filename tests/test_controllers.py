"""Reference controllers and the exact optimum against scipy, closed forms and each other."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
import scipy.optimize

from elbow_jax import controllers as ctl
from elbow_jax.env import evaluate
from elbow_jax.controllers import optimum
from elbow_jax.dynamics import ElbowParams
from elbow_jax.env import EnvParams, torque_levels
from elbow_jax.env.references import Constant, MinimumJerk, Sinusoid


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield


def _run(policy, params):
    return jax.jit(lambda: evaluate.evaluate(policy, params))()


# --------------------------------------------------------------------------- LQR

def test_dare_matches_scipy_on_random_systems(x64):
    rng = np.random.default_rng(0)
    for n, m in ((2, 1), (3, 2)):
        a = rng.normal(size=(n, n)) * 0.6
        b = rng.normal(size=(n, m))
        c = rng.normal(size=(n + m, n + m))
        w = c @ c.T + 0.1 * np.eye(n + m)  # positive definite joint weight
        q, s, r = w[:n, :n], w[:n, n:], w[n:, n:]
        expected = scipy.linalg.solve_discrete_are(a, b, q, r, s=s)
        np.testing.assert_allclose(np.asarray(ctl.dare(a, b, q, r, s)), expected, rtol=1e-8, atol=1e-10)


def test_lqr_gain_equals_scipy_solve_discrete_are(x64):
    params = EnvParams()
    gamma = 0.99
    d = ctl.lqr_design(params, gamma)
    a, b, q, r, n = (np.asarray(m) for m in (d.a, d.b, d.q, d.r, d.n))
    sg = np.sqrt(gamma)
    p = scipy.linalg.solve_discrete_are(sg * a, sg * b, q, r, s=n)
    k = np.linalg.solve(r + gamma * b.T @ p @ b, gamma * b.T @ p @ a + n.T)
    np.testing.assert_allclose(np.asarray(d.p), p, rtol=1e-9)
    np.testing.assert_allclose(np.asarray(d.k), k, rtol=1e-9)
    # the linearization is that of dynamics.step: check B against a central difference
    from elbow_jax import dynamics

    h = 1e-6
    fd = (dynamics.step(d.x_target, d.tau_target + h) - dynamics.step(d.x_target, d.tau_target - h)) / (2 * h)
    np.testing.assert_allclose(np.asarray(d.b[:, 0]), np.asarray(fd), rtol=1e-6)
    # Q, N, R are the reward's e' = θ' - θ_d after the step: e'^2 = (C(A dx + B du))^2
    dx, du = np.array([0.1, -0.3]), 0.7
    e_next = (a @ dx + b[:, 0] * du)[0]
    quad = dx @ q @ dx + 2 * dx @ n[:, 0] * du + r[0, 0] * du**2
    np.testing.assert_allclose(quad, params.alpha * e_next**2 + params.beta * du**2, rtol=1e-10)
    # the gain uses the controller's own model
    heavy = ctl.lqr_design(params, gamma, model=ElbowParams(mass=1.5))
    assert not np.allclose(np.asarray(heavy.k), np.asarray(d.k))
    assert float(heavy.tau_target) == pytest.approx(1.5 * 9.81 * 0.2 * np.sin(np.pi / 4))


def test_value_iteration_approaches_lqr_cost_on_a_near_linear_case(x64):
    """Gravity 1e-3 (validate wants > 0), target 0: V*(x) = -xᵀPx with P from scipy's DARE."""
    gamma = 0.95
    params = EnvParams(physics=ElbowParams(gravity=1e-3), reference=Constant(0.0), beta=0.01,
                       torque_max=3.0, n_actions=41, max_actions=41)
    d = ctl.lqr_design(params, gamma)
    sg = np.sqrt(gamma)
    p = scipy.linalg.solve_discrete_are(sg * np.asarray(d.a), sg * np.asarray(d.b), np.asarray(d.q),
                                        np.asarray(d.r), s=np.asarray(d.n))
    states = np.array([[0.2, 0.0], [0.1, 0.3], [-0.15, -0.2], [0.0, 0.5]])
    v_lqr = -np.einsum("ki,ij,kj->k", states, p, states)
    errors = []
    for n in (41, 81):
        sol = ctl.value_iteration(params, ctl.Grid(n, n, 0.5, 1.5, warp=0.0), gamma, tol=1e-9, dtype=jnp.float64)
        assert float(sol.residual) <= 1e-9
        v_vi = np.asarray(ctl.value_at(sol, states))
        assert np.all(v_vi <= v_lqr + 1e-9)  # discrete levels and concave interpolation can only lose
        errors.append(np.max(np.abs(v_vi / v_lqr - 1)))
    assert errors[1] < errors[0]
    assert errors[1] < 0.08  # measured: 10.8% at 61, 6.4% at 81, 3.8% at 101 points per axis


# --------------------------------------------------------------------------- the optimum

@pytest.mark.slow
def test_optimum_return_is_at_least_every_controllers_on_the_same_mdp():
    """5 torque levels, 61 points per axis: the greedy VI policy beats every quantized controller.

    (On 11 levels the margin over quantized LQR is ~5e-4 and needs >= 121 points per axis;
    the grid study in `elbow-jax compare --grid-study` shows it.)
    """
    params = EnvParams(n_actions=5)
    sol = ctl.value_iteration(params, ctl.Grid(61, 61))
    traj, m = _run(ctl.optimum_policy(sol), params)
    opt = float(m["discounted_return"])
    others = {
        "lqr": ctl.quantized(ctl.lqr(params)),
        "pid": ctl.quantized(ctl.pid()),
        "computed_torque": ctl.quantized(ctl.computed_torque()),
    }
    for name, policy in others.items():
        ret = float(_run(policy, params)[1]["discounted_return"])
        assert opt >= ret, (name, opt, ret)
    # its torques are the MDP's levels
    levels = np.asarray(torque_levels(params))[:5]
    assert np.all(np.min(np.abs(np.asarray(traj["torque"])[:, None] - levels[None]), axis=1) < 1e-6)


def test_value_iteration_refuses_a_time_varying_reference():
    with pytest.raises(ValueError, match="Constant reference"):
        ctl.value_iteration(EnvParams(reference=Sinusoid()), ctl.Grid(5, 5))


@pytest.mark.slow
def test_mste_floor_is_below_every_controller_and_zero_at_the_target():
    params = EnvParams(max_steps_in_episode=100)
    floor, taus = ctl.mste_floor(params)
    bang, _ = optimum.bang_bang_search(params)
    assert floor <= bang
    assert np.all(np.abs(taus) <= params.torque_max + 1e-9)
    for policy in (ctl.saturated(ctl.lqr(params)), ctl.saturated(ctl.computed_torque(20.0)), ctl.saturated(ctl.pid())):
        assert floor <= float(_run(policy, params)[1]["mste"])
    at_target, _ = ctl.mste_floor(params, x0=[np.pi / 4, 0.0])
    assert at_target < 1e-10


# --------------------------------------------------------------------------- computed torque, PID

def test_computed_torque_with_perfect_model_tracks_minimum_jerk():
    params = EnvParams(reference=MinimumJerk(0.0, np.pi / 4, 2.0))
    traj, m = _run(ctl.saturated(ctl.computed_torque(model=params.physics)), params)
    err_perfect = float(np.max(np.abs(traj["error"])))
    assert err_perfect < 1e-3  # zero-order hold over dt = 0.02 s is the only error left
    assert float(np.max(np.abs(traj["torque"]))) < params.torque_max  # never saturated
    traj_bad, _ = _run(ctl.saturated(ctl.computed_torque(model=ElbowParams(inertia=1.3, mass=1.3))), params)
    assert float(np.max(np.abs(traj_bad["error"]))) > 5 * err_perfect  # the model dependence


def test_pd_without_feedforward_settles_at_the_gravity_offset():
    """Closed form: kp·(θ_d - θ) = m g l sin θ at rest."""
    kp = 40.0
    params = EnvParams()
    traj, _ = _run(ctl.saturated(ctl.pid(ctl.PIDGains(kp, 0.0, 10.0), gravity_ff=False)), params)
    mgl = 1.0 * 9.81 * 0.2
    theta_ss = scipy.optimize.brentq(lambda th: kp * (np.pi / 4 - th) - mgl * np.sin(th), 0.0, np.pi / 4)
    assert float(traj["theta"][-1]) == pytest.approx(theta_ss, abs=1e-4)
    with_ff, _ = _run(ctl.saturated(ctl.pid(ctl.PIDGains(kp, 0.0, 10.0), gravity_ff=True)), params)
    assert abs(float(with_ff["error"][-1])) < 1e-4


def test_pid_gains_place_a_triple_pole():
    g = ctl.pid_gains(3.0, np.pi / 4)
    k = 9.81 * 0.2 * np.cos(np.pi / 4)
    # I s³ + (b + kd) s² + (k + kp) s + ki = (s + 3)³
    np.testing.assert_allclose([1.0, 2.0 + g.kd, k + g.kp, g.ki], np.poly([-3.0] * 3), rtol=1e-12)


def test_anti_windup_limits_overshoot_and_integral_rejects_a_step_disturbance():
    params = EnvParams()
    over = {aw: float(_run(ctl.pid(anti_windup=aw), params)[1]["overshoot"]) for aw in ctl.ANTI_WINDUP}
    assert over["clamp"] < over["none"] / 3
    assert over["back_calculation"] < over["none"] / 3
    with pytest.raises(ValueError, match="anti_windup"):
        ctl.pid(anti_windup="bogus")
    dist = lambda t: jnp.where(t >= 3.0, 1.0, 0.0)
    key = jax.random.PRNGKey(0)
    pid, lqr = ctl.pid(), ctl.lqr(params)
    e_pid = jax.jit(lambda: evaluate.rollout(pid, params, key, disturbance=dist)["error"])()
    e_lqr = jax.jit(lambda: evaluate.rollout(lqr, params, key, disturbance=dist)["error"])()
    assert abs(float(e_pid[-1])) < 1e-3  # the integral removes the offset
    k_theta = float(ctl.lqr_design(params).k[0, 0]) + 9.81 * 0.2 * np.cos(np.pi / 4)
    assert float(e_lqr[-1]) == pytest.approx(1.0 / k_theta, rel=0.05)  # static offset d / (K_θ + k)


# --------------------------------------------------------------------------- wrappers

@pytest.mark.parametrize("n_actions", [2, 3, 5, 11])
def test_quantization_maps_to_the_nearest_valid_level(n_actions):
    params = EnvParams(n_actions=n_actions)
    taus = jnp.linspace(-7.0, 7.0, 1401)
    q = np.asarray(jax.vmap(lambda t: ctl.quantize_torque(t, params))(taus))
    levels = np.asarray(torque_levels(params))[:n_actions]
    nearest = levels[np.argmin(np.abs(np.clip(np.asarray(taus), -5, 5)[:, None] - levels[None]), axis=1)]
    dist_q = np.abs(q - np.clip(np.asarray(taus), -5, 5))
    dist_n = np.abs(nearest - np.clip(np.asarray(taus), -5, 5))
    assert np.all(np.min(np.abs(q[:, None] - levels[None]), axis=1) < 1e-6)  # valid levels only
    np.testing.assert_allclose(dist_q, dist_n, atol=1e-5)  # and the nearest one (ties either way)


def test_wrappers_quantize_and_saturate_a_policy():
    params = EnvParams(n_actions=5)
    levels = np.asarray(torque_levels(params))[:5]
    traj, _ = _run(ctl.quantized(ctl.lqr(params)), params)
    assert np.all(np.min(np.abs(np.asarray(traj["torque"])[:, None] - levels[None]), axis=1) < 1e-6)
    assert len(np.unique(np.asarray(traj["torque"]))) >= 3
    big = evaluate.stateless(lambda obs, state, p: jnp.asarray(100.0))
    tau, _ = ctl.saturated(big, 2.0).act((), None, None, params)
    assert float(tau) == 2.0
