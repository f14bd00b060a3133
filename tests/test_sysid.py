"""System identification recovers a patient from 10 s of noisy angles, with honest error bars."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax.controllers import sysid
from elbow_jax.dynamics import ElbowParams

DT = 0.02
N_STEPS = 500  # 10 s
TRUE = ElbowParams(inertia=1.3, damping=1.5, mass=1.4, length=0.22)
TRUE_VEC = np.array([1.3, 1.5, 1.4 * 0.22])


def _recording(seed, params=TRUE, bias=0.0, noise_deg=0.5):
    k_tau, k_noise = jax.random.split(jax.random.PRNGKey(seed))
    taus = sysid.random_steps(k_tau, N_STEPS, hold_steps=25, torque_max=5.0)
    return sysid.simulate_recording(k_noise, params, taus, DT, noise_deg, bias=bias)


def _vec(d, names=sysid.NAMES[:3]):
    return np.array([float(d[k]) for k in names])


@pytest.mark.slow
def test_recovers_parameters_and_bias_within_2_percent_from_a_guess_50_percent_off():
    rec = _recording(seed=3, bias=0.3)
    init = ElbowParams(inertia=0.65, damping=2.25, mass=0.7, length=0.22)  # I, m·l 50 % low, b 50 % high
    res = sysid.fit(DT, rec.theta, rec.tau, init, fit_bias=True)
    est, se = _vec(res.estimate), _vec(res.stderr)
    rel = np.abs(est - TRUE_VEC) / TRUE_VEC
    assert np.all(rel < 0.02), rel
    assert np.all(np.abs(est - TRUE_VEC) < 4 * se), (est, se)
    assert np.all(se / TRUE_VEC < 0.01)  # the error bars are informative, not just wide
    assert abs(float(res.estimate["bias"]) - 0.3) < 4 * float(res.stderr["bias"]) + 1e-3
    assert abs(float(res.sigma) - np.deg2rad(0.5)) < 0.1 * np.deg2rad(0.5)
    # the returned ElbowParams carries m·l through init's length
    p = res.params
    np.testing.assert_allclose(float(p.mass) * float(p.length), est[2], rtol=1e-6)
    assert float(p.length) == 0.22 and float(p.gravity) == TRUE.gravity
    assert res.loss_history[-1] < 0.05 * res.loss_history[0]


@pytest.mark.slow
def test_stderr_matches_the_spread_over_noise_realisations():
    """Gauss-Newton standard errors against the empirical std of 24 independent fits."""
    estimates, stderrs = [], []
    for seed in range(24):
        k_noise = jax.random.PRNGKey(100 + seed)
        taus = sysid.random_steps(jax.random.PRNGKey(7), N_STEPS, hold_steps=25)  # same excitation
        rec = sysid.simulate_recording(k_noise, ElbowParams(), taus, DT, noise_deg=0.5)
        res = sysid.fit(DT, rec.theta, rec.tau, ElbowParams(inertia=1.5, damping=1.0, mass=1.5, length=0.2),
                         fit_bias=True)
        estimates.append(_vec(res.estimate))
        stderrs.append(_vec(res.stderr))
    spread = np.std(estimates, axis=0, ddof=1)
    ratio = spread / np.mean(stderrs, axis=0)
    # with 24 samples the sample std is within a factor 0.6..1.4 of the true one at ~99 %
    assert np.all((ratio > 0.5) & (ratio < 1.6)), ratio
    np.testing.assert_allclose(np.mean(estimates, axis=0), [1.0, 2.0, 0.2], rtol=0.01)


def test_smoothed_velocity_is_exact_on_a_line_and_close_on_a_sine():
    t = jnp.arange(200) * DT
    np.testing.assert_allclose(sysid.smoothed_velocity(0.3 + 1.7 * t, DT), np.full(200, 1.7), rtol=1e-4)
    omega = sysid.smoothed_velocity(jnp.sin(2.0 * t), DT)
    np.testing.assert_allclose(omega[10:-10], 2.0 * np.cos(2.0 * np.asarray(t))[10:-10], atol=0.02)


def test_simulate_recording_adds_the_stated_noise_and_bias():
    taus = jnp.zeros(N_STEPS)
    rec = sysid.simulate_recording(jax.random.PRNGKey(0), ElbowParams(), taus, DT, noise_deg=0.5,
                                   bias=ElbowParams().mass * 9.81 * 0.2 * np.sin(0.5))
    # a constant bias equal to the gravity torque at 0.5 rad drives the arm there and holds it
    assert abs(float(rec.x_true[-1, 0]) - 0.5) < 1e-3
    noise = np.asarray(rec.theta - rec.x_true[:, 0])
    assert abs(np.std(noise) / np.deg2rad(0.5) - 1.0) < 0.1
    assert rec.theta.shape == (N_STEPS + 1,) and rec.tau.shape == (N_STEPS,)


@pytest.mark.parametrize("kwargs, match", [
    (dict(theta=np.zeros(10), tau=np.zeros(10)), "shape"),
    (dict(dt=-0.02), "dt"),
    (dict(window=400), "window"),
])
def test_bad_input_is_refused(kwargs, match):
    args = dict(dt=DT, theta=np.zeros(501), tau=np.zeros(500), window=20)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        sysid.fit(args["dt"], args["theta"], args["tau"], window=args["window"])
