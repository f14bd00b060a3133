"""elbow_jax.env.patients: population draws, Winter's patient, passive stiffness, vmap == per-env loop."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats
from scipy.integrate import solve_ivp

from elbow_jax.env import patients
from elbow_jax.dynamics import ElbowParams
from elbow_jax.env import ElbowEnv, EnvParams, EnvState
from elbow_jax.env.patients import Patient, Population

ENV = ElbowEnv()
N = 3000
reset_many = jax.jit(jax.vmap(ENV.reset, (0, None)))


def _draw(pop, seed=0):
    _, state = reset_many(jax.random.split(jax.random.key(seed), N), EnvParams(population=pop).validate())
    return state.patient


def test_uniform_spread_draws_each_field_independently():
    phys = _draw(patients.uniform(0.3)).physics
    nominal = ElbowParams()
    factors = np.stack([np.asarray(getattr(phys, f)) / getattr(nominal, f) for f in patients.FIELDS], 1)
    assert factors.min() >= 0.7 - 1e-6 and factors.max() <= 1.3 + 1e-6
    for i in range(4):
        assert stats.kstest(factors[:, i], stats.uniform(0.7, 0.6).cdf).pvalue > 1e-3
    assert np.abs(np.corrcoef(factors.T) - np.eye(4)).max() < 0.08
    np.testing.assert_allclose(phys.gravity, 9.81, rtol=1e-6)


def test_lognormal_draws():
    phys = _draw(patients.lognormal(0.2), seed=1).physics
    log_i = np.log(np.asarray(phys.inertia) / 1.0)
    assert stats.kstest(log_i, stats.norm(0, 0.2).cdf).pvalue > 1e-3
    assert abs(np.std(np.log(np.asarray(phys.length) / 0.2)) - 0.2) < 0.01


def test_winter_patient_from_anthropometry():
    pop = patients.anthropometric_range((75.0, 75.0), (1.75, 1.75))
    phys = jax.tree.map(lambda v: float(np.asarray(v)[0]), _draw(pop).physics)
    assert phys.mass == pytest.approx(1.65, abs=1e-4)  # 0.022 · 75 kg
    assert phys.length == pytest.approx(0.682 * 0.146 * 1.75, rel=1e-5)  # 0.174 m
    assert phys.length == pytest.approx(0.174, abs=5e-4)
    assert phys.inertia == pytest.approx(1.65 * (0.827 * 0.146 * 1.75) ** 2, rel=1e-5)  # ≈ 0.074 kg·m²
    assert phys.inertia == pytest.approx(0.074, abs=1e-3) and 1.0 / phys.inertia == pytest.approx(13.6, abs=0.3)
    assert phys.damping == pytest.approx(0.2)
    ranged = _draw(patients.anthropometric_range(), seed=2).physics
    mass = np.asarray(ranged.mass)
    assert mass.min() >= 0.022 * 50 - 1e-5 and mass.max() <= 0.022 * 100 + 1e-5


def test_passive_stiffness_matches_scipy(x64):
    patient = Patient(physics=ElbowParams(inertia=0.8, damping=0.5), stiffness=3.0, rest_angle_rad=0.4)
    x = jnp.asarray([1.2, -0.5])
    for _ in range(50):
        x = patients.physics_step(x, 0.7, patient, 0.02)

    def f(t, y):
        return [y[1], (0.7 - 0.5 * y[1] - 1.0 * 9.81 * 0.2 * np.sin(y[0]) - 3.0 * (y[0] - 0.4)) / 0.8]

    want = solve_ivp(f, (0, 1.0), [1.2, -0.5], rtol=1e-11, atol=1e-12).y[:, -1]
    np.testing.assert_allclose(np.asarray(x), want, atol=1e-7)
    k = _draw(Population(stiffness_low=1.0, stiffness_high=2.0, rest_angle_low_rad=0.5, rest_angle_high_rad=1.0))
    assert 1.0 <= float(k.stiffness.min()) and float(k.stiffness.max()) <= 2.0
    assert 0.5 <= float(k.rest_angle_rad.min()) and float(k.rest_angle_rad.max()) <= 1.0


@pytest.mark.slow
def test_per_episode_patients_under_vmap_equal_a_per_env_loop():
    p = EnvParams(population=patients.uniform(0.3), max_steps_in_episode=7, theta0_high=0.5).validate()
    n, n_steps = 64, 17
    keys = jax.random.split(jax.random.key(5), n)
    actions = jax.random.randint(jax.random.key(6), (n, n_steps), 0, 11)

    def run(key, acts):
        _, s = ENV.reset(key, p)
        def body(s, ka):
            out = ENV.step(ka[0], s, ka[1], p)
            return out[1], (out[0], out[2], s.patient.physics.inertia)
        return jax.lax.scan(body, s, (jax.random.split(key, n_steps), acts))[1]

    batched = jax.jit(jax.vmap(run))(keys, actions)
    one = jax.jit(run)
    inertias = set()
    for i in (0, 1, 31, 63):
        for got, want in zip(batched, one(keys[i], actions[i])):
            np.testing.assert_allclose(np.asarray(got[i]), np.asarray(want), rtol=2e-6, atol=2e-6)
        inertias.update(np.round(np.asarray(batched[2][i]), 6))
    assert len(inertias) >= 8  # new patients at each auto-reset, different per env
    # The episode's patient is the one the dynamics use: a hand-made state with a heavy arm falls faster.
    light = Patient(physics=ElbowParams(mass=0.5))
    heavy = Patient(physics=ElbowParams(mass=2.0))
    s = EnvState(x=jnp.asarray([1.0, 0.0]), time=jnp.asarray(0, jnp.int32))
    falls = [float(ENV.step_torque(None, s.replace(patient=q), 0.0, p)[1].x[1]) for q in (light, heavy)]
    assert falls[1] < falls[0] < 0


@pytest.mark.parametrize("change, field", [
    (dict(spread=-0.1), "Population.spread"), (dict(spread=1.0), "Population.spread"),
    (dict(log_sigma=float("nan")), "Population.log_sigma"), (dict(anthropometric=2.0), "Population.anthropometric"),
    (dict(body_mass_low_kg=0.0), "Population.body_mass_low_kg"), (dict(height_low_m=2.5), "Population.height_low_m"),
    (dict(stiffness_low=-1.0), "Population.stiffness_low"),
    (dict(rest_angle_low_rad=1.0), "Population.rest_angle_low_rad"),
])
def test_bad_population_values_raise_naming_the_field(change, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        EnvParams(population=Population(**change)).validate()
