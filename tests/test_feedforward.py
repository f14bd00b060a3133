"""The spec's feed-forward (deploy.spec_io): validation, the .npz file, NumPy, ONNX and C against the JAX policy;
the tuned classical laws exported with their gravity compensation."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import _deploy_specs as synth
from elbow_jax import deploy
from elbow_jax.agents import tuned
from elbow_jax.controllers import tuned_laws
from elbow_jax.deploy import export, verify
from elbow_jax.deploy.c import C_FLAGS, compile_c, find_c_compiler

TINY = dict(n_envs=8, unroll_steps=20, n_episodes=12, steps_per_episode=100, eval_every=4)
needs_cc = pytest.mark.skipif(find_c_compiler() is None, reason="no C compiler")


def with_feedforward(spec, gravity=True, seed=0):
    """``spec`` plus a random feed-forward ``obs @ W + b (+ mgl · sin(θ - e))``."""
    rng = np.random.default_rng(seed)
    d, a = spec["obs_dim"], spec["action_dim"]
    ff = {"W": rng.normal(0, 1.0, (d, a)), "b": rng.normal(0, 0.5, a),
          "gravity": {"angle_weights": np.array([1.0, 0.0, -1.0]), "mgl_Nm": 1.962} if gravity else None}
    return dict(spec, feedforward=ff)


def test_numpy_feedforward_is_the_formula_single_and_batch():
    spec, _, _ = synth.make(kind="clip", seed=4, normalize=True)
    base = deploy.Controller(spec)
    ff_spec = with_feedforward(spec)
    ctrl = deploy.Controller(ff_spec)
    obs = synth.uniform_obs(2_000)
    ff = ff_spec["feedforward"]
    want_y = base.outputs(obs) + obs @ ff["W"] + ff["b"] + 1.962 * np.sin(obs[:, 0] - obs[:, 2])[:, None]
    np.testing.assert_allclose(ctrl.outputs(obs), want_y, atol=2e-5)
    np.testing.assert_allclose(ctrl(obs), np.clip(want_y, -4, 4), atol=2e-5)
    singles = np.stack([ctrl(o) for o in obs[:300]])
    np.testing.assert_allclose(singles, ctrl(obs[:300]), atol=2e-6)
    assert 0.05 < (np.abs(want_y) < 4).mean() < 0.95  # both the law and the clamp act


def test_a_pure_law_has_no_layers():
    spec, _, _ = synth.make(kind="clip")
    law = dict(spec, layers=[], obs_mean=None, obs_std=None,
               feedforward={"W": [[-10.0], [-2.0], [0.0]], "b": [0.5], "gravity": None})
    ctrl = deploy.Controller(law)
    np.testing.assert_allclose(ctrl(np.array([0.1, -0.2, 0.3], np.float32)), [-10 * 0.1 + 0.4 + 0.5], rtol=1e-6)
    assert ctrl(np.array([1.0, 0.0, 0.0], np.float32)).tolist() == [-4.0]  # clamped
    assert ctrl(np.array([np.nan, 0.0, 0.0], np.float32)).tolist() == [0.0] and ctrl.last_fault
    np.testing.assert_allclose(np.asarray(export.jax_policy_from_spec(law)(np.array([[0.1, -0.2, 0.3]]))),
                               [[-0.1]], rtol=1e-5)
    with pytest.raises(ValueError, match="layers must be a non-empty list"):
        deploy.validate_spec(dict(law, feedforward=None))


def test_npz_round_trip_keeps_the_feedforward(tmp_path):
    spec = with_feedforward(synth.make(kind="tanh", seed=2)[0])
    back = deploy.spec_from_npz(deploy.spec_to_npz(spec, tmp_path / "ff.npz"))
    want = deploy.validate_spec(spec)
    for key in ("W", "b"):
        np.testing.assert_array_equal(back["feedforward"][key], want["feedforward"][key])
    for key in ("angle_weights", "mgl_Nm"):
        np.testing.assert_array_equal(back["feedforward"]["gravity"][key], want["feedforward"]["gravity"][key])
    obs = synth.uniform_obs(1_000)
    np.testing.assert_array_equal(deploy.Controller(back)(obs), deploy.Controller(spec)(obs))
    plain = deploy.spec_from_npz(deploy.spec_to_npz(with_feedforward(spec, gravity=False), tmp_path / "g.npz"))
    assert plain["feedforward"]["gravity"] is None
    assert deploy.spec_from_npz(deploy.spec_to_npz(synth.make()[0], tmp_path / "n.npz"))["feedforward"] is None


@pytest.mark.parametrize("edit, message", [
    (lambda f: f.update(W=np.zeros((2, 1))), r"feedforward.W has shape \(2, 1\), expected \(3, 1\)"),
    (lambda f: f.update(b=np.zeros(2)), r"feedforward.b has shape \(2,\)"),
    (lambda f: f.update(W="x"), "feedforward.W is not a float array"),
    (lambda f: f["b"].__setitem__(0, np.inf), "feedforward.b has non-finite"),
    (lambda f: f.update(gain=1.0), r"feedforward has unknown fields \['gain'\]"),
    (lambda f: f.update(gravity={"theta_index": 0, "mgl_Nm": 1.0}), "angle_weights and mgl_Nm"),
    (lambda f: f.update(gravity=2.0), "feedforward.gravity must be None or a dict"),
    (lambda f: f["gravity"].update(angle_weights=[1.0, 0.0]), r"angle_weights has shape \(2,\)"),
    (lambda f: f["gravity"].update(mgl_Nm=[1.0, 2.0]), r"mgl_Nm has shape \(2,\)"),
    (lambda f: f["gravity"].update(mgl_Nm=float("nan")), "mgl_Nm has non-finite"),
])
def test_bad_feedforward_fields_are_named(edit, message):
    spec = with_feedforward(synth.make(kind="clip")[0])
    deploy.validate_spec(spec)
    edit(spec["feedforward"])
    with pytest.raises(ValueError, match=message):
        deploy.Controller(spec)


def test_feedforward_needs_a_torque_head():
    with pytest.raises(ValueError, match="needs a tanh or clip head"):
        deploy.validate_spec(with_feedforward(synth.make(kind="argmax")[0]))
    with pytest.raises(ValueError, match="feedforward must be a dict or None"):
        deploy.validate_spec(dict(synth.make(kind="clip")[0], feedforward=[1.0]))


@pytest.mark.slow
@needs_cc
def test_a_network_plus_feedforward_exports_to_onnx_and_c(tmp_path):
    pytest.importorskip("jax2onnx")
    pytest.importorskip("onnxruntime")
    spec = with_feedforward(synth.make(kind="tanh", layernorm=True, seed=5)[0])
    files = export.export(spec, "numpy", tmp_path) + export.export(spec, "onnx", tmp_path)
    files += export.export(spec, "c", tmp_path)
    results = verify.verify(spec, files, n=20_000, seed=2)
    assert [r["format"] for r in results] == ["numpy", "onnx", "c"]
    assert all(r["ok"] for r in results), [verify.describe(r) for r in results]
    wrong = dict(spec, feedforward=dict(spec["feedforward"], gravity={"angle_weights": [1.0, 0.0, 0.0],
                                                                       "mgl_Nm": 1.962}))
    assert not any(r["ok"] for r in verify.verify(wrong, files, n=2_000)), "verify must see sin θ vs sin θ_d"


# --------------------------------------------------------------------------- the tuned laws with gravity

@pytest.fixture(scope="module", params=tuned_laws.LAWS)
def law_spec(request):
    config = tuned.TunedConfig(law=request.param, **TINY)
    hp = tuned.make_hparams(config)
    log_gains = jnp.asarray(tuned_laws.initial_log_gains(request.param, tuned.names(config))) + 0.1
    spec = tuned.deploy_spec(log_gains, config, hp)
    env, pol = tuned.make_env(config), tuned.policy_from_saved(log_gains, config)
    rng = np.random.default_rng(1)
    obs = rng.uniform(-0.01, 0.01, size=(64, env.obs_shape[0])).astype(np.float32)
    obs[:, 0] = rng.uniform(0.0, 2.6, 64)  # θ over the range of motion: the sine is not linear there
    _, state = env.reset(jax.random.PRNGKey(0), hp.env)
    want = np.stack([np.asarray(pol.act((), jnp.asarray(o), state, hp.env)[0]).reshape(-1) for o in obs])
    return request.param, spec, obs, want


def test_each_tuned_law_exports_with_its_gravity_term(law_spec):
    law, spec, obs, want = law_spec
    assert spec["layers"] == [] and spec["head"]["kind"] == "clip"
    grav = spec["feedforward"]["gravity"]
    assert grav["mgl_Nm"][0] == pytest.approx(1.962 * math.exp(0.1), rel=1e-6)
    assert grav["angle_weights"].tolist() == [1.0, 0.0, -1.0 if law == "pid" else 0.0] + [0.0] * (len(obs[0]) - 3)
    assert 0.1 < (np.abs(want) < 5).mean()  # not all saturated
    assert spec["obs_names"][:3] == ["theta_rad", "theta_dot_rad_s", "error_rad"] and len(spec["obs_names"]) == 7
    ctrl = deploy.Controller(spec)
    np.testing.assert_allclose(ctrl.policy(obs), want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.stack([ctrl.policy(o) for o in obs]), want, rtol=1e-5, atol=1e-5)


@pytest.mark.slow
@needs_cc
def test_each_tuned_law_with_gravity_round_trips_through_numpy_onnx_and_c(law_spec, tmp_path):
    pytest.importorskip("jax2onnx")
    pytest.importorskip("onnxruntime")
    law, spec, obs, want = law_spec
    spec = dict(spec, safety={})  # the envelope's defaults (θ, θ̇ found by name): verify checks it too
    files = [*export.export(spec, "numpy", tmp_path), *export.export(spec, "onnx", tmp_path),
             *export.export(spec, "c", tmp_path)]
    c_path = next(p for p in files if p.suffix == ".c")
    compile_c([c_path], tmp_path / "strict.o", shared=False, flags=(*C_FLAGS, "-Werror", "-c"))  # no warnings
    for path in files:
        if path.suffix == ".h":
            continue
        fmt, fn = verify.runner(path, spec)
        np.testing.assert_allclose(np.asarray(fn(obs)).reshape(want.shape), want, rtol=1e-5, atol=2e-5,
                                   err_msg=f"{law} {fmt}")
    results = verify.verify(spec, files, n=5_000)
    assert all(r["ok"] and r["envelope_steps"] > 0 for r in results), [verify.describe(r) for r in results]
