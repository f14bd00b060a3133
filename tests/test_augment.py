"""The ∫e dt observation and residual learning (elbow_jax.env.augment): semantics, suite equality, flags, export."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax.cli import export as export_cli
from elbow_jax.cli import suite as suite_cli
from elbow_jax.cli import task_flags
from elbow_jax.controllers.residual import BASES, env_kwargs
from elbow_jax.env import evaluate
from elbow_jax.deploy import export
from elbow_jax.evaluation import rehab
from elbow_jax.env import tasks
from elbow_jax.env import ElbowEnv, EnvParams


def test_integral_accumulates_the_error_clips_and_resets_per_episode():
    z_max, dt = 0.03, 0.02
    env = ElbowEnv(11, continuous=True, integral_max_rad_s=z_max)
    params = EnvParams(max_steps_in_episode=6)
    assert env.obs_shape == (4,)
    obs, state = env.reset(jax.random.key(0), params)
    assert float(obs[-1]) == 0.0 and float(state.aux.integral_rad_s) == 0.0
    torques = [5.0, 5.0, -2.0, 0.0, 1.0]
    z = 0.0
    for tau in torques:  # by hand: z_k = clip(z_{k-1} + e_k dt, ±Z), e_k the error after step k
        obs, state, _, _, info = env.step_torque(None, state, jnp.asarray(tau), params)
        z = float(np.clip(z + float(info["error"]) * dt, -z_max, z_max))
        assert float(state.aux.integral_rad_s) == pytest.approx(z, rel=1e-6)
        assert float(obs[-1]) == pytest.approx(z / z_max, rel=1e-6)
    assert z == -z_max  # the error from rest to π/4 saturates the integral within 5 steps
    # The step that ends the episode (step 6) auto-resets: the new episode's integral starts at 0.
    obs, state, _, _, trunc, info = env.step(jax.random.key(1), state, jnp.asarray([0.0]), params)
    assert bool(trunc) and float(state.aux.integral_rad_s) == 0.0 and float(obs[-1]) == 0.0
    assert float(info["final_observation"][-1]) == pytest.approx(-1.0)


def test_integral_band_freezes_the_integral_while_the_arm_is_far():
    env = ElbowEnv(11, continuous=True, integral_max_rad_s=1.0, integral_band_rad=0.5)
    params = EnvParams()
    _, state = env.reset(jax.random.key(0), params)
    z = 0.0
    for _ in range(40):  # from rest at 0 towards π/4 under +5 N·m: |e| > 0.5 rad first, then inside the band
        _, state, _, _, info = env.step_torque(None, state, jnp.asarray(5.0), params)
        e = float(info["error"])
        z += e * params.dt if abs(e) <= 0.5 else 0.0
        assert float(state.aux.integral_rad_s) == pytest.approx(z, rel=1e-5, abs=1e-9)
    assert z != 0.0


@pytest.mark.slow
@pytest.mark.parametrize("base, row", [("pid", "pid"), ("ct", "computed_torque")])
def test_zero_residual_is_the_suites_classical_row_to_float32_rounding(base, row):
    """The two rows run in two compiled programs (the suite's params are their argument, not constants), which XLA
    fuses differently: the angles agree to an ulp and the torques to 1e-5 N·m (the PID's gains amplify the angles'
    last bit), far below any residual's effect."""
    env = ElbowEnv(11, continuous=True, obs="rates", integral_max_rad_s=0.1, residual=base, residual_base=BASES[base])
    zero = evaluate.stateless(lambda obs, state, params: jnp.zeros(()))
    details = {}
    rehab.suite({"zero": rehab.fixed(zero)}, 4, env=env, builtins=(row,), n_oracle=0, keep=4,
                families=("steps", "reaches"), details=details)
    for fam in ("steps", "reaches"):
        (m_zero, t_zero), (m_base, t_base) = details[("zero", fam)], details[(row, fam)]
        for k, atol in (("error", 1e-6), ("theta", 1e-6), ("torque", 1e-4)):  # rad, rad, N·m; seen: 1.2e-7, 1e-5
            np.testing.assert_allclose(t_zero[k], t_base[k], rtol=0, atol=atol)
        np.testing.assert_allclose(m_zero["rms_after_2s"], m_base["rms_after_2s"], rtol=1e-5)  # seen: 7e-7
    assert np.max(np.abs(details[("zero", "reaches")][1]["torque"])) > 0.1  # the base did drive the arm


def test_residual_action_ranges_add_to_the_base_and_clip_at_the_motor_limit():
    params = EnvParams()
    discrete = ElbowEnv(11, residual="pid", residual_base=BASES["pid"], residual_scale=0.2)
    assert float(discrete.action_to_torque(jnp.asarray(10), params)) == pytest.approx(1.0)
    cont = ElbowEnv(11, continuous=True, residual="ct", residual_base=BASES["ct"], residual_scale=0.5)
    low, high = cont.torque_bounds(params)
    assert float(high[0]) == pytest.approx(2.5) and float(low[0]) == pytest.approx(-2.5)
    _, state = cont.reset(jax.random.key(0), params)
    # From rest far from π/4 the computed torque saturates at +5 N·m: the motor stays at the limit.
    _, _, _, _, info = cont.step_torque(None, state, jnp.asarray(2.0), params)
    assert float(info["torque"]) == pytest.approx(5.0)
    _, _, _, _, info = cont.step_torque(None, state, jnp.asarray(-9.0), params)  # the correction is clipped to -2.5
    assert float(info["torque"]) == pytest.approx(2.5)


def test_residual_trains_under_jit_with_traced_params():
    env = ElbowEnv(11, residual="pid", residual_base=BASES["pid"], integral_max_rad_s=0.1)
    params = EnvParams()
    _, state = env.reset(jax.random.key(0), params)
    step = jax.jit(lambda s, p: env.step(jax.random.key(1), s, jnp.asarray(5), p)[1])
    traced, concrete = step(state, params), env.step(jax.random.key(1), state, jnp.asarray(5), params)[1]
    np.testing.assert_allclose(np.asarray(traced.x), np.asarray(concrete.x), rtol=1e-5)


def test_flags_give_the_env_options_and_bad_values_name_their_flag():
    env_kw, _ = task_flags.env_options_from_flags(obs="preview", integral="0.1", residual="pid", residual_scale="0.5")
    assert env_kw == {"obs": "preview", "integral_max_rad_s": 0.1, "residual": "pid", "residual_scale": 0.5}
    assert ElbowEnv(**env_kwargs(env_kw)).obs_shape == (3 + 5 + 1,)
    assert task_flags.env_options_from_flags(integral="0", residual="none") == ({}, {})
    assert task_flags.env_options_from_flags(integral="0.02:0.05")[0] == {"integral_max_rad_s": 0.02,
                                                                      "integral_band_rad": 0.05}
    for bad, flag in [(dict(integral="-1"), "--integral"), (dict(integral="x"), "--integral"),
                      (dict(integral="0:0.1"), "--integral"), (dict(integral="0.1:-1"), "--integral"),
                      (dict(residual="lqr"), "--residual"), (dict(residual="pid", residual_scale="0"),
                                                             "--residual-scale"),
                      (dict(residual_scale="0.5"), "--residual-scale")]:
        with pytest.raises(ValueError, match=flag):
            task_flags.env_options_from_flags(**bad)
    for kwargs in (dict(integral_max_rad_s=-1.0), dict(integral_band_rad=float("nan")), dict(residual="lqr"),
                   dict(residual="pid", residual_scale=1.5)):
        with pytest.raises(ValueError, match="ElbowEnv"):
            ElbowEnv(**kwargs)


@pytest.mark.parametrize("argv, needle", [(["--integral", "-0.1"], "--integral"),
                                          (["--residual", "lqr"], "--residual"),
                                          (["--residual", "pid", "--residual-scale", "2"], "--residual-scale"),
                                          (["--env", "arm", "--residual", "pid"], "--residual")])
def test_train_py_bad_values_exit_2_with_one_line(argv, needle, tmp_path, capsys):
    from elbow_jax.cli import train as train_cli

    out = tmp_path / "run"
    status = train_cli.main([*argv, "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1 and err[0].startswith("train.py: error:") and needle in err[0]
    assert not out.exists()


@pytest.mark.slow
def test_export_of_a_residual_run_is_refused_with_one_line(tmp_path, capsys):
    from _train_cli import run_train

    run = tmp_path / "run"  # trained in-process: the worker's programs and cache shared
    status, _, err = run_train(["--episodes", "2", "--steps", "20", "--hidden", "8,8", "--buffer-size", "64",
                                "--batch-size", "16", "--learning-starts", "16", "--residual", "pid", "--integral",
                                "0.1", "--no-plots", "--no-compare", "--out", str(run)])
    assert status == 0, err[-2000:]
    status = export_cli.main([str(run), "--format", "numpy", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1 and "residual" in err[0] and "cannot be exported" in err[0]
    assert not (tmp_path / "out").exists()
    env = suite_cli._load_run(run)[2]  # the suite rebuilds the run's env, base and integral included
    assert env.residual == "pid" and env.integral_max_rad_s == 0.1 and env.obs_shape == (4,)


def test_a_residual_env_needs_its_base_handed_in():
    with pytest.raises(ValueError, match="needs residual_base"):
        ElbowEnv(11, residual="pid")
    assert ElbowEnv(11, residual="pid", residual_base=BASES["pid"]).residual_base is BASES["pid"]
