"""pid_mlp's ``residual_inputs`` (agents.hybrid): what the residual reads, its export, its flags; and the exo
encoder's ``straight_through`` gradient (env.exo)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax.agents import hybrid, tuned
from elbow_jax.env import exo

OPTIONS = (("delay_steps", 1), ("integral_band_rad", 0.1), ("integral_max_rad_s", 0.05), ("obs", "rates"))


def _config(inputs):
    return hybrid.HybridConfig(hidden=(6,), n_envs=2, env_options=OPTIONS, residual_inputs=inputs).validate()


def _residual_params(config, env):
    """Initial parameters with a nonzero head, so the residual is not zero."""
    flat = hybrid.initial_params(config, jax.random.PRNGKey(0), env)
    k = hybrid.n_gains(config)
    return flat.at[k:].add(0.3 * jax.random.normal(jax.random.PRNGKey(1), flat[k:].shape))


def _residual(config, env, flat, obs, hp):
    law = tuned.make_act(hybrid.law_config(config), env, clip=False)
    return hybrid.make_act(config, env)(flat, obs, hp.env) - law(flat[:hybrid.n_gains(config)], obs, hp.env)


def test_reference_residual_reads_only_the_reference():
    """``"reference"``: changing θ̇, ė, ∫e or the pending torque leaves the residual's torque unchanged; moving
    θ_d (θ and e together, the reference's angle) or θ̇_d changes it. ``"reference_error"`` also reads e."""
    config = _config("reference")
    env, hp = hybrid.make_env(config), hybrid.make_hparams(config, torque_max=50.0)
    flat = _residual_params(config, env)
    obs = jnp.asarray(np.linspace(-0.4, 0.3, env.obs_shape[0]), jnp.float32)
    r0 = _residual(config, env, flat, obs, hp)
    for i in (1, 3, 6, 7):  # θ̇, ė, the pending torque, ∫e
        np.testing.assert_allclose(_residual(config, env, flat, obs.at[i].add(0.2), hp), r0, atol=1e-6)
    assert abs(float(_residual(config, env, flat, obs.at[4].add(0.2), hp)[0] - r0[0])) > 1e-4
    moved = obs.at[0].add(0.2).at[2].add(0.2)  # θ and e up alike: the same θ_d = θ - e
    np.testing.assert_allclose(_residual(config, env, flat, moved, hp), r0, atol=1e-5)
    config_e = _config("reference_error")
    flat_e = _residual_params(config_e, env)
    r_e = _residual(config_e, env, flat_e, obs, hp)
    assert abs(float(_residual(config_e, env, flat_e, obs.at[2].add(0.05), hp)[0] - r_e[0])) > 1e-5
    np.testing.assert_allclose(_residual(config_e, env, flat_e, obs.at[1].add(0.2).at[3].add(0.2), hp), r_e, atol=1e-6)


@pytest.mark.parametrize("inputs", ["reference", "reference_error", "reference_motion"])
def test_export_folds_the_input_map_into_the_first_layer(inputs):
    """The exported controller (NumPy runtime) equals the trained policy on the full observation."""
    from elbow_jax.deploy.runtime import Controller

    config = _config(inputs)
    env, hp = hybrid.make_env(config), hybrid.make_hparams(config)
    flat = _residual_params(config, env)
    obs = np.asarray(np.linspace(-0.05, 0.05, 3 * env.obs_shape[0]), np.float32).reshape(3, -1)
    spec = hybrid.deploy_spec(flat, config, hp)
    assert spec["metadata"]["residual_inputs"] == inputs
    want = np.asarray(hybrid.make_act(config, env)(flat, jnp.asarray(obs), hp.env)).reshape(-1)
    np.testing.assert_allclose(Controller.from_spec(spec).policy(obs).reshape(-1), want, rtol=1e-4, atol=1e-5)


def test_reference_motion_is_zero_while_the_reference_rests():
    """``"reference_motion"``: no residual torque at θ̇_d = θ̈_d = 0 (any θ, e, θ̇), some once the reference
    moves."""
    config = _config("reference_motion")
    env, hp = hybrid.make_env(config), hybrid.make_hparams(config, torque_max=50.0)
    flat = _residual_params(config, env)
    obs = jnp.asarray(np.linspace(-0.4, 0.3, 5 * env.obs_shape[0]), jnp.float32).reshape(5, -1)
    at_rest = obs.at[:, 4].set(0.0).at[:, 5].set(0.0)
    np.testing.assert_array_equal(np.asarray(_residual(config, env, flat, at_rest, hp)), 0.0)
    assert np.all(np.abs(np.asarray(_residual(config, env, flat, obs, hp))) > 1e-5)


def test_default_reads_everything_and_bad_values_are_refused():
    assert hybrid.HybridConfig().residual_inputs == "all" and hybrid.input_map(_config("all")) is None
    with pytest.raises(ValueError, match="residual_inputs"):
        hybrid.HybridConfig(residual_inputs="future").validate()


def test_bad_flag_exits_2_with_one_line(tmp_path, capsys):
    from elbow_jax.cli import train as train_cli

    out = tmp_path / "run"
    status = train_cli.main(["--agent", "pid_mlp", "--residual-inputs", "future", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1 and "residual_inputs" in err[0], err
    assert not out.exists()


def test_straight_through_encoder_same_values_unit_gradient():
    """The encoder's reading is the same with ``straight_through``; its derivative is 1 instead of 0."""
    theta, q = jnp.linspace(-1.0, 1.0, 101), jnp.float32(2 * np.pi / 2 ** 14)
    np.testing.assert_array_equal(np.asarray(exo.quantize(theta, q, True)), np.asarray(exo.quantize(theta, q)))
    grad = lambda st: jax.vmap(jax.grad(lambda t: exo.quantize(t, q, st)))(theta)
    np.testing.assert_array_equal(np.asarray(grad(False)), 0.0)
    np.testing.assert_allclose(np.asarray(grad(True)), 1.0, rtol=1e-6)
    assert exo.EXO_PRESET.straight_through is False


@pytest.mark.parametrize("argv", [["--residual-inputs", "future"], ["--learner-beta-rate", "-1"]])
def test_exo_benchmark_bad_flags_exit_2(argv, capsys, load_benchmark):
    bench = load_benchmark("exo")
    with pytest.raises(SystemExit) as stop:
        bench.parse_args(argv)
    assert stop.value.code == 2 and capsys.readouterr().err.startswith("exo.py: error:")
    defaults = bench.parse_args([])
    assert (defaults.residual_inputs, defaults.start_tuned, defaults.learner_beta_rate, defaults.freeze_gains) == (
        "all", False, None, False)


def test_freeze_gains_stops_the_law_gradient_only():
    """``freeze_gains``: the same torque, a zero gradient on the law's log-gains, the residual's unchanged."""
    frozen = hybrid.HybridConfig(hidden=(6,), n_envs=2, env_options=OPTIONS, residual_inputs="reference",
                                 freeze_gains=True).validate()
    config = _config("reference")
    env, hp = hybrid.make_env(config), hybrid.make_hparams(config, torque_max=50.0)
    flat, k = _residual_params(config, env), hybrid.n_gains(config)
    obs = jnp.asarray(np.linspace(-0.4, 0.3, 4 * env.obs_shape[0]), jnp.float32).reshape(4, -1)
    loss = lambda c: jax.value_and_grad(lambda p: jnp.sum(hybrid.make_act(c, env)(p, obs, hp.env) ** 2))(flat)
    (v_free, g_free), (v_frozen, g_frozen) = loss(config), loss(frozen)
    g_free, g_frozen = np.asarray(g_free), np.asarray(g_frozen)
    np.testing.assert_array_equal(g_frozen[:k], 0.0)
    assert np.all(np.abs(g_free[:k]) > 0)
    np.testing.assert_allclose(g_frozen[k:], g_free[k:], rtol=1e-6)
    assert float(v_frozen) == float(v_free)
    assert hybrid.HybridConfig().freeze_gains is False
