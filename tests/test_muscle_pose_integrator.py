"""The pose env's integrator option (issue 21): MuJoCo's Euler against a NumPy Euler step written out, the RK4
default unchanged, unknown integrators rejected. arm26's DeGroote muscles: no MuJoCo needed."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import elbow_jax.env.muscle_pose as mp
import elbow_jax.env.muscle_pose_batch as mpb


def _state(dtype):
    return jnp.asarray([1.1, -0.7, 0.2, 0.05, 0.6, 0.3, 0.0, 0.9], dtype)


def _excitation(dtype):
    return jnp.asarray([0.9, 0.01, 0.5, 0.3, 0.75, 0.2], dtype)


def test_euler_step_matches_numpy_euler():
    """Ten 2 ms steps: θ̈ scaled by I / (I + h b) (implicit damping), a += h ȧ, θ̇ += h θ̈, θ += h θ̇_new."""
    with jax.enable_x64(True):
        params = mp.MusclePoseEnv(muscles="degroote", integrator="euler").default_params
        assert (params.integrator, params.n_substeps) == ("euler", 10)
        params = params.replace(muscles=jax.tree.map(lambda v: jnp.asarray(v, jnp.float64), params.muscles))
        x0, u = _state(jnp.float64), _excitation(jnp.float64)
        ours = np.asarray(jax.jit(mp.physics_step)(x0, u, params))
        rates = jax.jit(lambda y: mp.derivative(y, u, params))

        inertia, damping = float(params.muscles.body.inertia), float(params.muscles.body.damping)
        h = 0.002
        x = np.asarray(x0)
        for _ in range(10):
            dx = np.asarray(rates(jnp.asarray(x)))  # the rates; the scheme below is NumPy's
            theta_ddot = dx[1] * inertia / (inertia + h * damping)
            act = x[2:] + h * dx[2:]
            vel = x[1] + h * theta_ddot
            x = np.concatenate([[x[0] + h * vel, vel], act])
        rk4 = jax.jit(mp.physics_step)(x0, u, params.replace(integrator="rk4", n_substeps=4))
    np.testing.assert_allclose(ours, x, rtol=1e-12, atol=1e-12)
    assert not np.allclose(ours, np.asarray(rk4), atol=1e-6)  # the two schemes differ, so the check above can fail


@pytest.mark.slow
def test_default_is_rk4_unchanged_and_batch_follows_params():
    env = mp.MusclePoseEnv(muscles="degroote")
    params = env.default_params
    assert (env.integrator, params.integrator, params.n_substeps) == ("rk4", "rk4", 4)
    x, u = _state(jnp.float32), _excitation(jnp.float32)
    params = params.replace(n_substeps=1)  # one RK4 substep: the same code path as 4, a quarter of the compile
    h = params.dt / params.n_substeps

    def old_step(x, u, params):  # the RK4 the env had before the option, written out
        f = lambda y: mp.derivative(y, u, params)  # noqa: E731
        for _ in range(params.n_substeps):
            k1 = f(x)
            k2 = f(x + 0.5 * h * k1)
            k3 = f(x + 0.5 * h * k2)
            k4 = f(x + h * k3)
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return x

    np.testing.assert_array_equal(np.asarray(jax.jit(mp.physics_step)(x, u, params)),
                                  np.asarray(jax.jit(old_step)(x, u, params)))

    euler = mp.MusclePoseEnv(muscles="degroote", integrator="euler").default_params.replace(dt=0.004, n_substeps=2)
    xs = jnp.stack([x, x.at[0].set(0.4)], axis=1)  # (2 + n, N) muscle-major
    us = jnp.stack([u, u[::-1]], axis=1)
    batch = np.asarray(jax.jit(mpb.physics_step)(xs, us, euler))
    single = np.asarray(jax.jit(jax.vmap(mp.physics_step, in_axes=(1, 1, None), out_axes=1))(xs, us, euler))
    np.testing.assert_allclose(batch, single, rtol=1e-5, atol=1e-5)


def test_unknown_integrator_rejected():
    with pytest.raises(ValueError, match="integrator"):
        mp.MusclePoseEnv(integrator="rk45")
    params = mp.MusclePoseEnv(muscles="degroote").default_params
    with pytest.raises(ValueError, match="integrator"):
        params.replace(integrator="implicit").validate()
    with pytest.raises(ValueError, match="integrator"):
        mp.physics_step(_state(jnp.float32), _excitation(jnp.float32), params.replace(integrator="Euler"))
