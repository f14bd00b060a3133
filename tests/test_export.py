"""elbow_jax.deploy.export: the JAX reference against flax, ONNX and C artefacts verified on 100k observations, the CLI."""

import ctypes
import json
import subprocess
import sys
import types

import jax
import numpy as np
import pytest

import _deploy_specs as synth
from elbow_jax.cli import export as export_cli
from elbow_jax.agents import runs
from elbow_jax import deploy, io
from elbow_jax.deploy import export
from elbow_jax.deploy import verify as export_verify
from elbow_jax.deploy.c import C_FLAGS, compile_c, find_c_compiler

N = 100_000
needs_cc = pytest.mark.skipif(find_c_compiler() is None, reason="no C compiler (cc, gcc, clang or $CC) on this machine")


@pytest.mark.slow
@pytest.mark.parametrize("kw", [dict(layernorm=True), dict(activation="tanh", normalize=False)])
def test_reference_is_the_flax_network(kw):
    spec, module, params = synth.make(kind="argmax", **kw)
    obs = synth.uniform_obs(4_096)
    x = obs if spec["obs_mean"] is None else (obs - spec["obs_mean"]) / spec["obs_std"]
    want = np.asarray(module.apply(params, x))
    got = np.asarray(jax.jit(export.jax_outputs_from_spec(spec))(obs))
    assert np.abs(want).max() > 0.5
    np.testing.assert_allclose(got, want, rtol=0, atol=2e-6)
    tau = np.asarray(export.jax_policy_from_spec(spec)(obs))[:, 0]
    levels = np.clip(spec["head"]["levels_Nm"][:, 0], -4, 4)
    np.testing.assert_array_equal(tau, levels[want[:, :9].argmax(1)])


@pytest.mark.slow
@pytest.mark.parametrize("layernorm, activation", [(True, "relu"), (False, "tanh")])
def test_mlp_layers_of_the_learners_network(layernorm, activation):
    from elbow_jax.agents.networks import MLP
    from elbow_jax.agents.spec import mlp_layers

    net = MLP(hidden=(32, 16), n_outputs=5, activation=activation, layernorm=layernorm)
    tree = jax.tree.map(lambda p: p + 0.1, net.init(jax.random.key(1), np.zeros(3, np.float32)))  # ln bias != 0
    spec, _, _ = synth.make(kind="argmax", normalize=False)
    spec.update(layers=mlp_layers(tree, activation), head={"kind": "argmax", "n_valid": 5,
                                                                 "levels_Nm": np.linspace(-4, 4, 5)[:, None]})
    assert [la["activation"] for la in spec["layers"]] == [activation, activation, "none"]
    assert (spec["layers"][0]["layernorm"] is not None) == layernorm
    obs = synth.uniform_obs(2_048)
    np.testing.assert_allclose(np.asarray(export.jax_outputs_from_spec(spec)(obs)), np.asarray(net.apply(tree, obs)),
                               rtol=0, atol=2e-6)
    np.testing.assert_allclose(deploy.Controller(spec).outputs(obs), np.asarray(net.apply(tree, obs)), rtol=0, atol=1e-5)
    with pytest.raises(ValueError, match="not an MLP"):
        mlp_layers({"params": {"Conv_0": {}}})


def _check(results, kind):
    assert len(results) == 1
    r = results[0]
    assert r["ok"], export_verify.describe(r)
    assert r["n"] == N and r["mismatches"] == 0 and r["guards_ok"] and r["first_mismatch"] is None
    if kind == "argmax":
        assert r["ties"] <= 10 and (r["max_abs_diff_Nm"] == 0 or r["ties"] > 0)
    else:  # against the float64 torque, within twice the float32 reference's own rounding (at least 1e-5 N·m)
        assert r["tolerance_Nm"] == max(export.CONTINUOUS_TOL_NM, 2 * r["float32_floor_Nm"])
        assert r["max_abs_diff_Nm"] <= r["tolerance_Nm"] and r["float32_floor_Nm"] < 1e-4


ONNX_CASES = {"argmax_layernorm": dict(kind="argmax", layernorm=True),
              "tanh_2d": dict(kind="tanh", action_dim=2, seed=2),
              "clip_1d": dict(kind="clip", seed=4, out_scale=6.0, normalize=False)}


@pytest.mark.slow
@pytest.mark.parametrize("case", sorted(ONNX_CASES))
def test_onnx_matches_reference(case, tmp_path):
    pytest.importorskip("jax2onnx")
    pytest.importorskip("onnxruntime")
    import onnx

    spec, _, _ = synth.make(**ONNX_CASES[case])
    path = export.to_onnx(spec, tmp_path)
    assert path.name == "elbow_policy.onnx" and sorted(p.name for p in tmp_path.iterdir()) == [path.name]
    meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    summary = json.loads(meta["elbow_jax.controller"])
    assert summary["obs_names"][2] == "error_rad" and summary["torque_high_Nm"] == [4.0 * spec["action_dim"]] * spec["action_dim"]
    _check(export_verify.verify(spec, [path], n=N, seed=3), spec["head"]["kind"])


def test_onnx_without_jax2onnx_says_what_to_install(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "jax2onnx", None)  # import jax2onnx now raises ImportError
    with pytest.raises(RuntimeError, match=r"pip install -e '\.\[deploy\]'"):
        export.to_onnx(synth.make()[0], tmp_path)
    assert list(tmp_path.iterdir()) == []


C_CASES = {"argmax_layernorm": dict(kind="argmax", layernorm=True),
           "argmax_2d": dict(kind="argmax", action_dim=2, seed=3, normalize=False),
           "tanh_1d_256": dict(kind="tanh", hidden=(256, 256), seed=1),
           "clip_2d_layernorm": dict(kind="clip", action_dim=2, layernorm=True, seed=5, out_scale=6.0)}


@pytest.mark.slow
@needs_cc
@pytest.mark.parametrize("case", sorted(C_CASES))
def test_c_matches_reference(case, tmp_path):
    spec, _, _ = synth.make(**C_CASES[case])
    c_path, h_path = export.to_c(spec, tmp_path)
    compile_c([c_path], tmp_path / "strict.o", shared=False, flags=(*C_FLAGS, "-Werror", "-c"))  # no warnings
    assert "static const float L0_W[" in c_path.read_text()
    assert (f"float elbow_policy(const float *obs);" in h_path.read_text()) == (spec["action_dim"] == 1)
    _check(export_verify.verify(spec, [c_path, h_path], n=N, seed=3), spec["head"]["kind"])


@needs_cc
def test_c_entry_points(tmp_path):
    spec, _, _ = synth.make(kind="tanh", seed=6)
    c_path, _ = export.to_c(spec, tmp_path)
    pol = export_verify.CPolicy(c_path, 3, 1)
    ctrl = deploy.Controller(spec)
    fp = ctypes.POINTER(ctypes.c_float)
    obs = synth.uniform_obs(200)
    obs[::7] *= 3  # some out of the trained range
    tau = np.zeros(1, np.float32)
    for o in obs:
        o = np.ascontiguousarray(o)
        assert pol.checked(o.ctypes.data_as(fp), tau.ctypes.data_as(fp)) == 0
        assert abs(pol.scalar(o.ctypes.data_as(fp)) - tau[0]) == 0.0
        assert abs(tau[0] - ctrl(o)[0]) <= 1e-5
        assert bool(pol.in_distribution(o.ctypes.data_as(fp))) == ctrl.in_distribution(o)
    assert sum(ctrl.in_distribution(o) for o in obs) not in (0, len(obs))
    nan = np.array([0.0, np.nan, 0.0], np.float32)
    tau[0] = 1.0
    assert pol.checked(nan.ctypes.data_as(fp), tau.ctypes.data_as(fp)) == 1 and tau[0] == 0.0
    assert pol.scalar(nan.ctypes.data_as(fp)) == 0.0 and pol.in_distribution(nan.ctypes.data_as(fp)) == 0


@pytest.mark.parametrize("kw", [dict(kind="tanh", layernorm=True, activation="tanh"), dict(kind="clip", out_scale=6.0)])
def test_float64_torque_is_the_jax_reference_without_its_rounding(kw):
    spec, _, _ = synth.make(**kw)
    obs = synth.uniform_obs(4_096)
    exact = export_verify.float64_torque(spec, obs)
    ref = np.asarray(export.jax_policy_from_spec(spec)(obs), np.float64)
    assert exact.dtype == np.float64 and exact.shape == ref.shape
    np.testing.assert_allclose(ref, exact, rtol=0, atol=5e-6)
    assert np.abs(ref - exact).max() > 0  # float32 does round: the comparison is not with itself


def test_verify_reports_a_mismatch(tmp_path):
    spec, _, _ = synth.make(kind="tanh")
    wrong = deploy.validate_spec(spec)
    wrong["layers"][2]["b"] = wrong["layers"][2]["b"] + np.float32(1e-3)  # a 1e-3 shift before the tanh
    path = export.to_numpy(wrong, tmp_path)
    (r,) = export_verify.verify(spec, [path], n=2_000)
    assert not r["ok"] and r["guards_ok"] and 0 < r["mismatches"] <= 2_000 and r["max_abs_diff_Nm"] > 1e-5
    m = r["first_mismatch"]
    ref = np.asarray(export.jax_policy_from_spec(spec)(np.array(m["obs"], np.float32)))
    assert abs(float(ref[0]) - m["expected_Nm"][0]) <= 1e-5  # expected: the float64 torque
    np.testing.assert_allclose(export_verify.float64_torque(spec, np.array([m["obs"]], np.float32))[0], m["expected_Nm"])
    assert abs(deploy.Controller(wrong)(np.array(m["obs"], np.float32))[0] - m["got_Nm"][0]) <= 1e-6
    assert "FAILED" in export_verify.describe(r) and "first at obs" in export_verify.describe(r)


def _closed_loop_mste(act, params, key, n_steps):
    """MSTE (rad²) of ``act(obs) -> torque (N·m)`` driving the env from ``reset(key)``, one Python step at a time
    (the states after each step, as ``evaluate.metrics``)."""
    from elbow_jax.env import ElbowEnv

    env = ElbowEnv(params.max_actions)
    step = jax.jit(lambda state, tau: env.step_torque(None, state, tau, params))
    obs, state = jax.jit(env.reset)(key, params)
    errors, torques = [], []
    for _ in range(n_steps):
        torques.append(np.float32(np.asarray(act(np.asarray(obs))).reshape(-1)[0]))
        obs, state, *_ = step(state, torques[-1])
        errors.append(float(obs[2]))
    return float(np.mean(np.square(errors))), np.array(torques)


def test_closed_loop_numpy_controller_gives_the_jax_mste():
    from elbow_jax.env import EnvParams

    spec, _, _ = synth.make(kind="argmax", layernorm=True, seed=8)
    params, key = EnvParams(), jax.random.key(0)  # the paper scenario: θ_d = π/4 from rest, 300 steps
    n = int(params.max_steps_in_episode)
    mste_jax, tau_jax = _closed_loop_mste(jax.jit(export.jax_policy_from_spec(spec)), params, key, n)
    mste_np, tau_np = _closed_loop_mste(deploy.Controller(spec), params, key, n)
    assert np.ptp(tau_jax) >= 1.0 and mste_jax > 1e-3  # the policy acts, so a wrong torque changes the MSTE
    np.testing.assert_array_equal(tau_np, tau_jax)
    assert mste_np == mste_jax


# --------------------------------------------------------------------------- command line

def _fake_run(spec, params=True):
    agent = types.SimpleNamespace(__name__="fake", deploy_spec=lambda p, c, h: dict(spec, metadata={"lr": h}))
    return types.SimpleNamespace(agent=agent, config=None, hparams=1e-3, params={} if params else None,
                                 record={}, fingerprint="abc123")


def test_cli_with_a_stand_in_load_run(tmp_path, monkeypatch, capsys):
    spec, _, _ = synth.make(kind="argmax", layernorm=True)
    calls = []
    monkeypatch.setattr(runs, "load_run", lambda d, which: calls.append(which) or _fake_run(spec), raising=False)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    out = tmp_path / "out"
    assert export_cli.main([str(run_dir), "--format", "numpy", "--which", "final", "--out", str(out), "--verify", "3000"]) == 0
    text = capsys.readouterr().out
    assert calls == ["final"] and "numpy: ok on 3,000 observations" in text
    ctrl = deploy.Controller.load(out / "elbow_policy.npz")
    assert ctrl.metadata["fingerprint"] == "abc123" and ctrl.metadata["which"] == "final" and ctrl.metadata["lr"] == 1e-3
    monkeypatch.setattr(runs, "load_run", lambda d, which: _fake_run(spec, params=False), raising=False)
    assert export_cli.main([str(run_dir), "--format", "c", "--out", str(out)]) == 2
    assert capsys.readouterr().err.strip() == f"error: the run in {str(run_dir)!r} has no best params"


@pytest.mark.slow
def test_cli_missing_folder_is_one_line_exit_2(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "elbow_jax.cli.export", "does/not/exist", "--format", "numpy", "--out",
                           "x"], capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr == "error: run folder 'does/not/exist' does not exist\n"
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("args, message", [
    (["--format", "tflite"], "argument --format: invalid choice: 'tflite'"),
    (["--format", "c", "--verify", "-1"], "error: --verify must be >= 0, got -1"),
    (["--format", "numpy", "--name", "../up"], "error: --name must be a C identifier"),
    (["--format", "numpy", "--theta-range", "0-2"], "argument --theta-range: expected LO:HI in rad, got '0-2'"),
    (["--format", "numpy", "--torque-rate-max", "fast"], "argument --torque-rate-max: invalid float value"),
])
def test_cli_bad_flags_are_one_line_exit_2(args, message, tmp_path, capsys):
    try:
        rc = export_cli.main([str(tmp_path), "--out", str(tmp_path / "x"), *args])
    except SystemExit as exc:
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1 and message in err
    assert not (tmp_path / "x").exists()


@pytest.mark.slow
def test_cli_on_a_trained_run(tmp_path, capsys):
    """train.py and the export command in process (the real export command's exit status: the test above)."""
    from _train_cli import run_train

    run = tmp_path / "run"
    status, _, stderr = run_train(["--episodes", "2", "--steps", "20", "--no-plots", "--no-compare", "--out", str(run)])
    assert status == 0, stderr[-2000:]
    for fmt in ["numpy", "onnx"] + (["c"] if find_c_compiler() else []):
        assert export_cli.main([str(run), "--format", fmt, "--out", str(tmp_path / "out"), "--verify", "5000"]) == 0
        assert f"{fmt}: ok on 5,000 observations" in capsys.readouterr().out
    ctrl = deploy.Controller.load(tmp_path / "out" / "elbow_policy.npz")
    assert ctrl.spec["learner"] == "dqn" and ctrl.obs_dim == 3 and ctrl.metadata["which"] == "best"
    from elbow_jax.env import evaluate

    policy, params = runs.load_policy(run)  # the closed-loop check: the paper scenario, same MSTE
    key = jax.random.key(0)
    mste_jax = float(evaluate.metrics(jax.jit(lambda k: evaluate.rollout(policy, params, k))(key))["mste"])
    mste_np, _ = _closed_loop_mste(ctrl.policy, params, key, int(params.max_steps_in_episode))  # the bare policy
    assert mste_np == pytest.approx(mste_jax, rel=1e-6, abs=0)


@pytest.mark.slow
def test_onnx_export_leaves_jax_as_it_found_it(tmp_path):
    """jax2onnx patches jnp functions while tracing; after the export, plain JAX code must run unchanged."""
    pytest.importorskip("jax2onnx")
    import jax.numpy as jnp

    before = jnp.cumsum
    export.to_onnx(synth.make()[0], tmp_path)
    assert jnp.cumsum is before
    np.testing.assert_array_equal(np.asarray(jnp.cumsum(jnp.ones(3, bool), -1)), [1, 2, 3])
