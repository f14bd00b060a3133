"""The exoskeleton device model (elbow_jax.env.exo): encoder, velocity filter, friction, per-episode draws, flags."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax import dynamics
from elbow_jax.cli import train
from elbow_jax.cli.task_flags import env_options_from_flags
from elbow_jax.env import ElbowEnv, EnvParams, exo, realism

Q14 = 2 * math.pi / 16384  # rad: one count of a 14-bit encoder


def test_resolution_of_bits(x64):
    assert float(exo.resolution_rad(14.0)) == pytest.approx(Q14, rel=1e-15)
    assert float(exo.resolution_rad(17.0)) == pytest.approx(Q14 / 8, rel=1e-15)
    assert float(exo.resolution_rad(0.0)) == 0.0


def test_encoder_quantizes_hand_made_angles(x64):
    theta = jnp.array([0.0, 0.49 * Q14, 0.51 * Q14, 2.4 * Q14, -1.6 * Q14, 1000.3 * Q14])
    expected = np.array([0.0, 0.0, 1.0, 2.0, -2.0, 1000.0]) * Q14
    np.testing.assert_allclose(exo.quantize(theta, Q14), expected, rtol=1e-12, atol=0)
    np.testing.assert_array_equal(exo.quantize(theta, 0.0), theta)  # q = 0: no quantization


def test_velocity_filter_on_a_ramp_matches_the_closed_form(x64):
    """θ_k = ω k dt from v_0 = 0: the first-order filter gives v_n = ω (1 - (1 - a)^n)."""
    omega, dt, fc = 0.7, 0.02, 10.0
    a = 1 - math.exp(-2 * math.pi * fc * dt)
    assert float(exo.filter_gain(fc, dt)) == pytest.approx(a, rel=1e-14)
    v, theta_prev = 0.0, 0.0
    for n in range(1, 30):
        theta = omega * n * dt
        v = exo.velocity_estimate(theta_prev, theta, v, fc, dt)
        theta_prev = theta
        assert float(v) == pytest.approx(omega * (1 - (1 - a) ** n), rel=1e-10)
    # cutoff 0: the raw difference, exactly
    assert float(exo.velocity_estimate(0.1, 0.1 + omega * dt, 5.0, 0.0, dt)) == pytest.approx(omega, rel=1e-12)


def test_encoder_velocity_of_a_slow_arm_is_staircase_differences(x64):
    """Unfiltered: the estimate is (count change)·q/dt, zero between counts."""
    dev = exo.draw(jnp.full(exo.N_UNIFORMS, 0.5), exo.Exo(velocity_cutoff_hz=0.0), jnp.float64)
    prev = exo.Sensor(jnp.float64(0.0), jnp.float64(0.0))
    s = exo.sense(jnp.array([0.4 * Q14, 1.0]), prev, None, realism.Realism(), dev, 0.02)
    assert float(s.theta_rad) == 0.0 and float(s.theta_dot_rad_s) == 0.0  # the true θ̇ = 1 is not seen
    s = exo.sense(jnp.array([1.6 * Q14, 1.0]), s, None, realism.Realism(), dev, 0.02)
    assert float(s.theta_rad) == pytest.approx(2 * Q14) and float(s.theta_dot_rad_s) == pytest.approx(2 * Q14 / 0.02)


def test_friction_closed_form_and_sign(x64):
    dev = exo.draw(jnp.full(exo.N_UNIFORMS, 0.5), exo.EXO_PRESET, jnp.float64)
    for v in (-2.0, -0.01, 0.0, 0.03, 1.5):
        expected = -(0.1 * math.tanh(v / exo.COULOMB_SMOOTHING_RAD_S) + 0.02 * v)
        assert float(exo.friction_torque_nm(v, dev)) == pytest.approx(expected, rel=1e-12, abs=1e-15)
        assert float(exo.friction_torque_nm(v, dev)) * v <= 0
    assert exo.friction_torque_nm(1.0, None) == 0.0


@pytest.mark.slow
def test_friction_acts_on_the_plant_and_is_not_charged(x64):
    env = ElbowEnv(delay_steps=1)
    params = EnvParams(theta_dot0_low=1.0, theta_dot0_high=1.0, realism=realism.Realism(exo=exo.EXO_PRESET))
    _, s0 = env.reset(jax.random.key(0), params)
    _, s1, reward, _, info = env.step_torque(None, s0, 0.0, params)
    dev = s0.actuator.device
    expected = dynamics.step(s0.x, exo.friction_torque_nm(1.0, dev), params.physics, params.dt, "rk4")
    np.testing.assert_allclose(s1.x, expected, rtol=1e-12)
    assert float(info["torque"]) == 0.0 and float(reward) == pytest.approx(-float(info["error"]) ** 2)


@pytest.mark.slow
def test_device_draws_under_vmap_lie_in_the_spread_and_match_plain_calls():
    env = ElbowEnv(delay_steps=1)
    s = 0.3
    params = EnvParams(realism=realism.Realism(exo=exo.EXO_PRESET.replace(spread=s)))
    keys = jax.random.split(jax.random.key(3), 64)
    reset = jax.jit(jax.vmap(env.reset, (0, None)))  # the params an argument: one program for both presets
    _, states = reset(keys, params)
    dev = states.actuator.device
    nominal = {"resolution_rad": Q14, "velocity_cutoff_hz": 10.0, "lag_s": realism.LAG_3P7_HZ_S,
               "rate_limit_nm_s": 100.0, "coulomb_nm": 0.1, "viscous_nm_s_rad": 0.02}
    for name, v in nominal.items():
        d = np.asarray(getattr(dev, name))
        assert d.shape == (64,), name
        assert np.all(d >= v * (1 - s) * (1 - 1e-6)) and np.all(d <= v * (1 + s) * (1 + 1e-6)), name
        assert d.std() > 0.1 * v * s, name  # actually drawn
    one = jax.jit(env.reset)(keys[5], params)[1].actuator.device
    for name in nominal:
        assert float(getattr(one, name)) == pytest.approx(float(getattr(dev, name)[5]), rel=1e-6)
    # no spread: every episode the preset's device; the draws differ between the six values
    _, fixed = reset(keys, params.replace(realism=params.realism.replace(exo=exo.EXO_PRESET)))
    np.testing.assert_allclose(fixed.actuator.device.lag_s, realism.LAG_3P7_HZ_S, rtol=1e-6)  # float32
    assert not np.allclose(dev.lag_s / nominal["lag_s"], dev.coulomb_nm / nominal["coulomb_nm"])


@pytest.mark.slow
def test_vmapped_params_over_spreads():
    env = ElbowEnv(delay_steps=1)
    base = EnvParams(realism=realism.Realism(exo=exo.EXO_PRESET))
    params = jax.vmap(lambda sp: base.replace(realism=base.realism.replace(exo=base.realism.exo.replace(spread=sp))))(
        jnp.array([0.0, 0.5]))
    _, st = jax.jit(jax.vmap(env.reset, (None, 0)))(jax.random.key(1), params)
    assert float(st.actuator.device.lag_s[0]) == pytest.approx(realism.LAG_3P7_HZ_S)
    assert float(st.actuator.device.lag_s[1]) != pytest.approx(realism.LAG_3P7_HZ_S)


def test_device_lag_and_rate_limit_drive_the_actuator(x64):
    dev = exo.draw(jnp.full(exo.N_UNIFORMS, 0.5), exo.Exo(lag_s=0.0, rate_limit_nm_s=50.0), jnp.float64)
    act = realism.init(jnp.zeros(4), realism.Realism(), 0, jnp.float64, dev)
    tau, act = realism.actuate(act, 5.0, realism.Realism(), 0.02)
    assert float(tau) == pytest.approx(1.0)  # 50 N·m/s · 0.02 s


def test_exo_validate_names_the_field():
    with pytest.raises(ValueError, match="Exo.spread"):
        exo.Exo(spread=1.0).validate()
    with pytest.raises(ValueError, match="Exo.coulomb_nm"):
        realism.Realism(exo=exo.Exo(coulomb_nm=-0.1)).validate()


def test_flags_give_the_preset():
    env_kw, changes = env_options_from_flags(exo="on", exo_spread="0.2")
    assert env_kw == {"delay_steps": 1}
    assert changes["realism"].exo == exo.EXO_PRESET.replace(spread=0.2)
    assert env_options_from_flags(exo="off") == ({}, {})
    env_kw, changes = env_options_from_flags(exo="on", lag="0.1", delay_steps="3")
    assert env_kw == {"delay_steps": 3} and changes["realism"].exo.lag_s == 0.1 and changes["realism"].lag_s == 0


@pytest.mark.parametrize("kw, needle", [({"exo": "maybe"}, "--exo"), ({"exo_spread": "0.1"}, "--exo-spread needs"),
                                        ({"exo": "on", "exo_spread": "1"}, "--exo-spread"),
                                        ({"exo": "on", "exo_spread": "x"}, "--exo-spread")])
def test_bad_exo_flags(kw, needle):
    with pytest.raises(ValueError, match=needle):
        env_options_from_flags(**kw)


@pytest.mark.parametrize("argv", [["--exo", "maybe"], ["--exo-spread", "0.5"], ["--exo", "--exo-spread", "2"]])
def test_train_cli_bad_exo_flags_exit_2(argv, tmp_path, capsys):
    status = train.main([*argv, "--episodes", "1", "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1 and "--exo" in err[0], err
    assert not (tmp_path / "run").exists()
