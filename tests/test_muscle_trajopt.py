"""Trajectory optimization of the muscle-driven elbow: a tiny reach, and exact gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax.controllers import muscle_trajopt as mt
from elbow_jax.muscles import elbow as me


@pytest.fixture(scope="module")
def params():
    """arm26 in float64 on hinge paths."""
    with jax.enable_x64(True):
        return me.prepare(me.cast(me.arm26(), jnp.float64))


@pytest.fixture(scope="module")
def reach(params):
    """A 0.2 s reach by 0.25 rad on 5 intervals (10 RK4 steps of 4 ms each), float64. Compiling the
    L-BFGS loop (two copies of the gradient through the model) is most of its ~10 s."""
    with jax.enable_x64(True):
        problem = mt.Reach(theta0_rad=0.2, target_rad=0.45, duration_s=0.2, n_intervals=5, n_substeps=10)
        result = mt.optimize(params, problem, n_iter=60)
        trivial = mt.cost(jnp.full((5, 6), problem.u_min, jnp.float64), params, problem)
        yield params, problem, result, trivial


@pytest.mark.slow
def test_reach_ends_near_its_target_cheaper_than_the_trivial_excitation(reach):
    params, problem, result, trivial = reach
    assert abs(float(result.final_error_rad)) < 0.01
    assert abs(float(result.final_speed_rad_s)) < 0.1
    assert float(result.cost) < 0.1 * float(trivial)
    u = np.asarray(result.excitation)
    assert u.shape == (5, 6) and np.all(u >= problem.u_min) and np.all(u <= problem.u_max)
    assert np.asarray(result.cost_history)[-1] <= np.asarray(result.cost_history)[0]
    # summarize replays the same cost the optimizer minimised
    with jax.enable_x64(True):
        assert float(mt.cost(result.excitation, params, problem)) == pytest.approx(float(result.cost), rel=1e-12)


@pytest.mark.slow
def test_gradient_matches_finite_differences_on_three_steps(params):
    problem = mt.Reach(theta0_rad=0.5, target_rad=0.6, duration_s=0.015, n_intervals=3, n_substeps=1)
    with jax.enable_x64(True):
        u = 0.05 + 0.3 * jax.random.uniform(jax.random.PRNGKey(0), (3, 6), jnp.float64)
        loss = jax.jit(lambda v: mt.cost(v, params, problem))
        grad = np.asarray(jax.jit(jax.grad(lambda v: mt.cost(v, params, problem)))(u))
        eps = 1e-6
        fd = np.zeros_like(grad)
        for idx in np.ndindex(u.shape):
            e = jnp.zeros_like(u).at[idx].set(eps)
            fd[idx] = (float(loss(u + e)) - float(loss(u - e))) / (2 * eps)
    assert np.abs(grad).max() > 1e-3  # the end state depends on the excitations: the check can fail
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-9)


def test_bad_initial_excitation_is_refused(params):
    with jax.enable_x64(True), pytest.raises(ValueError, match="strictly inside"):
        mt.optimize(params, mt.Reach(n_intervals=2), init_excitation=0.01)
