"""Trajectory optimization reaches the optimum of the MDP's cost, within the torque bound."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax import controllers, dynamics
from elbow_jax.env import evaluate
from elbow_jax.controllers import trajopt
from elbow_jax.env import EnvParams
from elbow_jax.env.references import Constant

GAMMA = 0.99


def _lq_optimum(params: EnvParams, n_steps: int, gamma: float):
    """Closed-form optimum of the cost for the dynamics linearised at rest (no bound): a linear solve."""
    step = lambda x, u: dynamics.step(x, u, params.physics, params.dt, params.integrator)
    a = np.asarray(jax.jacfwd(step, 0)(jnp.zeros(2), 0.0))
    b = np.asarray(jax.jacfwd(step, 1)(jnp.zeros(2), 0.0))
    # theta_{k+1} = sum_{j<=k} c A^{k-j} B tau_j
    impulse = [b]
    for _ in range(n_steps - 1):
        impulse.append(a @ impulse[-1])
    h = np.array([v[0] for v in impulse])
    g = np.zeros((n_steps, n_steps))
    for k in range(n_steps):
        g[k, : k + 1] = h[k::-1]
    w = np.diag(gamma ** np.arange(n_steps))
    target = np.full(n_steps, float(params.reference.theta))
    return np.linalg.solve(params.alpha * g.T @ w @ g + params.beta * w, params.alpha * g.T @ w @ target)


@pytest.mark.slow
def test_small_move_matches_the_closed_form_linear_quadratic_optimum():
    with jax.enable_x64(True):
        params = EnvParams(reference=Constant(0.02), max_steps_in_episode=150)
        tau_lq = _lq_optimum(params, 150, GAMMA)
        assert np.max(np.abs(tau_lq)) < 0.2 * params.torque_max  # the bound is inactive
        res = trajopt.optimize(params, GAMMA, n_iter=300)
        # sin(0.02) = 0.02 to 7e-5 relative: the nonlinear optimum is the linear one
        np.testing.assert_allclose(np.asarray(res.torque), tau_lq, atol=1e-3 * np.max(np.abs(tau_lq)))
        lq_cost = float(trajopt.cost(jnp.asarray(tau_lq), params, GAMMA))
        assert abs(float(res.cost) / lq_cost - 1.0) < 1e-4
        assert res.cost_history[-1] < 0.2 * res.cost_history[0]


@pytest.mark.slow
def test_cost_matches_evaluate_and_its_gradient_finite_differences():
    with jax.enable_x64(True):
        params = EnvParams(max_steps_in_episode=40)
        tau = 3.0 * jnp.sin(jnp.arange(40) / 5.0)
        res = trajopt.summarize(tau, params, GAMMA)
        traj = res.trajectory
        e, r = np.asarray(traj["error"]), np.asarray(traj["torque"])
        by_hand = np.sum(GAMMA ** np.arange(40) * (params.alpha * e[1:] ** 2 + params.beta * r**2))
        np.testing.assert_allclose(float(trajopt.cost(tau, params, GAMMA)), by_hand, rtol=1e-12)
        np.testing.assert_allclose(float(res.cost), by_hand, rtol=1e-12)
        np.testing.assert_allclose(float(res.mste), np.mean(e[1:] ** 2), rtol=1e-12)
        grad = jax.grad(trajopt.cost)(tau, params, GAMMA)
        for k in (0, 7, 39):
            d = jnp.zeros(40).at[k].set(1e-6)
            fd = (trajopt.cost(tau + d, params, GAMMA) - trajopt.cost(tau - d, params, GAMMA)) / 2e-6
            np.testing.assert_allclose(float(grad[k]), float(fd), rtol=1e-6)


@pytest.mark.slow
def test_paper_task_beats_every_controller_and_the_discrete_optimum():
    params = EnvParams()  # rest at 0 -> pi/4, ±5 N·m, 300 steps, alpha 1, beta 1e-3
    res = trajopt.optimize(params, GAMMA, n_iter=300)
    cost = float(res.cost)
    assert np.max(np.abs(np.asarray(res.torque))) <= params.torque_max
    assert np.abs(np.asarray(res.torque[:10])).min() > 0.95 * params.torque_max  # it saturates at first
    solution = controllers.value_iteration(params, controllers.Grid(n_theta=101, n_theta_dot=101), GAMMA)
    policies = {
        "pd_saturated": controllers.saturated(controllers.pid(gravity_ff=False)),
        "pid": controllers.pid(),
        "computed_torque": controllers.saturated(controllers.computed_torque()),
        "lqr": controllers.lqr(params, GAMMA),
        "value_iteration": controllers.optimum_policy(solution),
    }
    # one program for the five episodes (eager, each rollout and metric op is compiled on its own)
    returns = jax.jit(lambda: {name: evaluate.evaluate(policy, params, gamma=GAMMA)[1]["discounted_return"]
                               for name, policy in policies.items()})()
    costs = {name: -float(r) for name, r in returns.items()}
    assert all(cost < c for c in costs.values()), (cost, costs)
    # continuous torque can only do better than 11 levels; the DP optimum is close
    assert costs["value_iteration"] - cost < 0.01 * cost, (cost, costs)
    quantized = trajopt.quantize(res, params, GAMMA)
    levels = np.asarray(controllers.quantize_torque(quantized.torque, params))
    np.testing.assert_allclose(np.asarray(quantized.torque), levels, atol=1e-5)
    assert cost <= float(quantized.cost) < 1.01 * cost
    # the MSTE is bounded below by the open-loop MSTE floor (which ignores beta and gamma)
    floor, _ = controllers.mste_floor(params)
    assert floor - 1e-6 <= float(res.mste) < 1.05 * floor


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="init_torque"):
        trajopt.optimize(EnvParams(max_steps_in_episode=10), init_torque=jnp.full(10, 5.0))
    with pytest.raises(ValueError, match="tail_steps"):
        trajopt.optimize(EnvParams(max_steps_in_episode=10), tail_steps=-1)
    with pytest.raises(ValueError, match="dt"):
        trajopt.optimize(EnvParams(dt=-0.1))


@pytest.mark.slow
def test_a_planning_tail_removes_the_end_of_episode_relaxation():
    params = EnvParams(max_steps_in_episode=100)
    exact = trajopt.optimize(params, GAMMA, n_iter=200)
    planned = trajopt.optimize(params, GAMMA, n_iter=200, tail_steps=50)
    assert exact.torque.shape == planned.torque.shape == (100,)
    # the episode optimum lets the arm sag once holding it no longer pays; the tail plan holds on
    assert abs(float(exact.trajectory["error"][-1])) > 0.02
    assert abs(float(planned.trajectory["error"][-1])) < 0.01  # ~ the static α-β trade-off, -0.002 rad
    assert float(exact.cost) <= float(planned.cost) < 1.002 * float(exact.cost)
