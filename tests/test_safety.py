"""The safety envelope (elbow_jax.deploy.safety) in closed loop with the elbow plant, NumPy and C alike.

Deliberately bad policies, built by hand as 1-layer specs (clip head, ±5 N·m): one that always drives +5 N·m into
the upper limit (or −5 N·m into the lower), one that alternates ±5 N·m every step (it reads a ±1 "phase" entry the
loop appends to the observation). The plant is the paper's patient (``elbow_jax.dynamics.step``, RK4, dt 0.02 s).
"""

import math

import jax
import numpy as np
import pytest

from elbow_jax import dynamics
from elbow_jax.deploy import export, runtime, safety
from elbow_jax.deploy.c import find_c_compiler

TAU_MAX_NM, DT_S, THETA_D_RAD = 5.0, 0.02, math.pi / 4
ROM_TOL_RAD = 1e-3  # the plant may sit on the limit within RK4 and float32 rounding; measured overshoot is 0
PLANT = jax.jit(lambda x, tau: dynamics.step(x, tau, dynamics.ElbowParams(), DT_S))


def bad_spec(kind: str, **safety_fields) -> dict:
    """``kind`` ``"push_up"`` / ``"push_down"``: a constant ±5 N·m; ``"alternate"``: 5 N·m × sign(obs[3])."""
    names = ["theta_rad", "theta_dot_rad_s", "error_rad"] + (["phase"] if kind == "alternate" else [])
    d = len(names)
    W, b = np.zeros((d, 1), np.float32), np.zeros(1, np.float32)
    if kind == "alternate":
        W[3, 0] = 1e3  # clipped to ±5 N·m
    else:
        b[0] = 1e3 if kind == "push_up" else -1e3
    lim = np.array([TAU_MAX_NM], np.float32)
    return {"format": runtime.FORMAT, "learner": "bad", "env": "elbow", "obs_dim": d, "action_dim": 1,
            "obs_names": names, "obs_mean": None, "obs_std": None,
            "layers": [{"W": W, "b": b, "layernorm": None, "activation": "none"}],
            "head": {"kind": "clip", "low_Nm": -lim, "high_Nm": lim}, "torque_low_Nm": -lim, "torque_high_Nm": lim,
            "obs_low": np.full(d, -10, np.float32), "obs_high": np.full(d, 10, np.float32), "metadata": {},
            "safety": dict(safety_fields)}


def closed_loop(ctrl, spec, theta0=0.0, n_steps=500):
    """``(theta_rad (n+1,), theta_dot_rad_s (n+1,), tau_Nm (n,), codes (n,))`` of ``ctrl`` driving the plant."""
    x, alt = np.array([theta0, 0.0], np.float32), spec["obs_dim"] == 4
    xs, taus, codes = [x], [], []
    for k in range(n_steps):
        obs = [x[0], x[1], x[0] - THETA_D_RAD] + ([(-1.0) ** k] if alt else [])
        tau = float(np.asarray(ctrl(np.array(obs, np.float32))).reshape(-1)[0])
        codes.append(_code(ctrl))
        taus.append(tau)
        x = np.asarray(PLANT(x, np.float32(tau)))
        xs.append(x)
    xs = np.array(xs, np.float64)
    return xs[:, 0], xs[:, 1], np.array(taus), np.array(codes)


def _code(ctrl):
    owner = getattr(ctrl, "__self__", ctrl)
    return getattr(owner, "fault_code", getattr(owner, "last_code", 0))


_C_CACHE = {}


def controllers(spec, tmp_path_factory):
    """The NumPy controller and, with a compiler, the C one (``CPolicy.step``), fresh."""
    out = [("numpy", runtime.Controller(spec))]
    if find_c_compiler() is not None:
        from elbow_jax.deploy.verify import CPolicy

        key = repr(runtime.validate_spec(spec)["safety"]) + spec["learner"] + repr(spec["obs_names"]) + repr(
            spec["layers"][0]["b"].tolist())
        if key not in _C_CACHE:
            c_path, _ = export.to_c(spec, tmp_path_factory.mktemp("c"))
            _C_CACHE[key] = CPolicy(c_path, spec["obs_dim"], 1)
        c = _C_CACHE[key]
        c.reset()
        out.append(("c", c.step))
    return out


@pytest.mark.parametrize("kind, theta0", [("push_up", 0.0), ("push_down", 2.0)])
def test_a_policy_driving_into_a_limit_stays_inside_the_range(kind, theta0, tmp_path_factory):
    spec = bad_spec(kind)
    s = runtime.validate_spec(spec)["safety"]
    lo, hi, step_Nm = s["theta_min_rad"], s["theta_max_rad"], s["torque_rate_max_Nm_s"] * s["dt_s"]
    bare = runtime.Controller(dict(spec, safety=None))
    theta_bare, *_ = closed_loop(bare, spec, theta0)
    assert (theta_bare.max() > hi + 0.3) if kind == "push_up" else (theta_bare.min() < lo - 0.3)  # it would leave
    trajectories = {}
    for fmt, ctrl in controllers(spec, tmp_path_factory):
        theta, theta_dot, tau, codes = closed_loop(ctrl, spec, theta0)
        trajectories[fmt] = tau
        assert (codes == 0).all(), fmt
        assert theta.min() >= lo - ROM_TOL_RAD and theta.max() <= hi + ROM_TOL_RAD, (fmt, theta.min(), theta.max())
        assert np.abs(np.diff(np.r_[0.0, tau])).max() <= step_Nm * (1 + 1e-6), fmt
        edge = hi - theta[-1] if kind == "push_up" else theta[-1] - lo
        assert 0 <= edge < 0.6, (fmt, edge)  # it does get near the limit: the guard, not a dead controller
    if "c" in trajectories:
        np.testing.assert_allclose(trajectories["c"], trajectories["numpy"], rtol=0, atol=1e-5)


def test_maximal_alternating_torque_is_rate_limited(tmp_path_factory):
    spec = bad_spec("alternate", torque_rate_max_Nm_s=50.0)
    step_Nm = 50.0 * DT_S
    raw = runtime.Controller(dict(spec, safety=None))
    _, _, tau_raw, _ = closed_loop(raw, spec, 1.0, 200)
    assert np.abs(np.diff(tau_raw)).min() == 2 * TAU_MAX_NM  # the bad policy: ±5 N·m, flipping every step
    for fmt, ctrl in controllers(spec, tmp_path_factory):
        theta, _, tau, codes = closed_loop(ctrl, spec, 1.0, 200)
        dtau = np.abs(np.diff(np.r_[0.0, tau]))
        assert (codes == 0).all() and dtau.max() <= step_Nm * (1 + 1e-6), (fmt, dtau.max())
        assert dtau[20:].min() >= step_Nm * (1 - 1e-6), fmt  # it still follows the demand as fast as allowed
        assert 0 <= theta.min() and theta.max() <= 2.6, fmt


@pytest.mark.parametrize("latch", [True, False])
def test_the_velocity_fault_trips_and_latches_at_zero_torque(latch, tmp_path_factory):
    spec = bad_spec("push_up", theta_dot_max_rad_s=1.0, latch=latch)
    for fmt, ctrl in controllers(spec, tmp_path_factory):
        _, theta_dot, tau, codes = closed_loop(ctrl, spec, 0.0, 300)
        trip = int(np.argmax(codes != 0))
        assert codes[trip] == safety.FAULT_VELOCITY and abs(theta_dot[trip]) > 1.0 >= abs(theta_dot[trip - 1]), fmt
        assert tau[trip] == 0.0, fmt
        if latch:
            assert (tau[trip:] == 0).all() and (codes[trip:] == safety.FAULT_VELOCITY).all(), fmt
            assert np.abs(theta_dot[-1]) < 1.0  # the plant slowed down, the fault stayed
        else:
            assert (tau[trip:] != 0).any() and (codes[trip:] == 0).any(), fmt  # it clears when the speed drops


@pytest.mark.parametrize("repeats", [1, 10])
def test_the_watchdog_trips_on_repeated_observations(repeats, tmp_path_factory):
    spec = bad_spec("push_up", watchdog_repeats=repeats)
    obs = np.array([1.0, 0.0, 1.0 - THETA_D_RAD], np.float32)
    for fmt, ctrl in controllers(spec, tmp_path_factory):
        taus, codes = [], []
        for _ in range(repeats + 3):
            taus.append(float(np.asarray(ctrl(obs)).reshape(-1)[0]))
            codes.append(_code(ctrl))
        assert codes[:repeats] == [0] * repeats and taus[0] == pytest.approx(2.0), fmt  # rate-limited from 0 N·m
        assert codes[repeats:] == [safety.FAULT_WATCHDOG] * 3 and taus[repeats:] == [0.0] * 3, fmt
        ctrl(obs + 0.1)  # a fresh observation: still latched
        assert _code(ctrl) == safety.FAULT_WATCHDOG, fmt
        getattr(ctrl, "__self__", ctrl).reset()
        assert float(np.asarray(ctrl(obs)).reshape(-1)[0]) == pytest.approx(2.0) and _code(ctrl) == 0, fmt


def test_a_nan_observation_is_a_transient_fault(tmp_path_factory):
    spec = bad_spec("push_up")
    obs = np.array([1.0, 0.0, 0.2], np.float32)
    for fmt, ctrl in controllers(spec, tmp_path_factory):
        assert float(ctrl(obs)[0]) == pytest.approx(2.0)
        assert float(ctrl(np.array([np.nan, 0, 0], np.float32))[0]) == 0.0 and _code(ctrl) == safety.FAULT_NONFINITE
        assert float(ctrl(obs * 1.01)[0]) == pytest.approx(2.0) and _code(ctrl) == 0, fmt  # not latched; ramps from 0


def test_old_specs_load_without_an_envelope_and_the_npz_keeps_it(tmp_path):
    spec = bad_spec("push_up")
    old = {k: v for k, v in spec.items() if k != "safety"}
    ctrl = runtime.Controller(old)
    assert ctrl.envelope is None and float(ctrl(np.zeros(3, np.float32))[0]) == TAU_MAX_NM
    assert ctrl(np.zeros((4, 3), np.float32)).shape == (4, 1)
    path = runtime.spec_to_npz(dict(spec, safety={"theta_max_rad": 2.0, "latch": False}), tmp_path / "s.npz")
    s = runtime.Controller.load(path).spec["safety"]
    assert s == dict(safety.DEFAULTS, theta_max_rad=2.0, latch=False, theta_index=0, theta_dot_index=1)
    with pytest.raises(ValueError, match="stateful"):
        runtime.Controller(spec)(np.zeros((2, 3), np.float32))


@pytest.mark.parametrize("change, message", [
    ({"obs_names": ["a", "b", "c"]}, "safety.theta_index is needed"),
    ({"safety": {"theta_index": 5}}, "safety.theta_index must be an int"),
    ({"safety": {"ramp_rad": 0.0}}, "safety.ramp_rad must be > 0"),
    ({"safety": {"theta_min_rad": 2.3}}, "theta_min_rad must be < "),
    ({"safety": {"latch": 1}}, "safety.latch must be true or false"),
    ({"safety": {"watchdog_repeats": -1}}, "watchdog_repeats must be an int >= 0"),
    ({"safety": {"speed": 1.0}}, "unknown fields"),
])
def test_bad_safety_fields_are_named(change, message):
    with pytest.raises(ValueError, match=message):
        runtime.validate_spec(dict(bad_spec("push_up"), **change))


def test_explicit_indices_serve_specs_without_the_names():
    spec = dict(bad_spec("push_up"), obs_names=["a", "b", "c"])
    spec["safety"] = {"theta_index": 0, "theta_dot_index": 1, "theta_dot_max_rad_s": 1.0}
    ctrl = runtime.Controller(spec)
    ctrl(np.array([1.0, 1.5, 0.0], np.float32))
    assert ctrl.fault_code == safety.FAULT_VELOCITY


def test_verify_catches_a_c_envelope_that_disagrees(tmp_path):
    if find_c_compiler() is None:
        pytest.skip("no C compiler")
    from elbow_jax.deploy import verify

    spec = bad_spec("alternate")
    c_path, _ = export.to_c(spec, tmp_path)
    text = c_path.read_text()
    assert text.count("+ 2.0f;") == 1
    c_path.write_text(text.replace("+ 2.0f;", "+ 2.5f;"))  # a rate limit 25 % too loose on the way up
    (r,) = verify.verify(spec, [c_path], n=500)
    assert r["mismatches"] == 0 and r["envelope_mismatches"] > 0 and not r["ok"]


def test_runtime_spec_io_and_safety_copied_alone_run_the_envelope(tmp_path):
    import shutil
    import subprocess
    import sys

    from elbow_jax.deploy import spec_io

    for mod in (runtime, spec_io, safety):
        shutil.copy(mod.__file__, tmp_path)
    runtime.spec_to_npz(bad_spec("push_up"), tmp_path / "bad.npz")
    code = ("import sys; sys.path.insert(0, '.'); sys.modules['elbow_jax'] = None; "  # no package to fall back on
            "import numpy as np, runtime; c = runtime.Controller.load('bad.npz'); "
            "print(float(c(np.array([1.0, 0.0, 0.2], np.float32))[0]), c.fault_code, "
            "sorted(m for m in sys.modules if m.startswith(('elbow_jax.', 'jax'))))")
    out = subprocess.run([sys.executable, "-I", "-c", code], capture_output=True, text=True, cwd=tmp_path, check=True)
    assert out.stdout.split() == ["2.0", "0", "[]"]


def test_cli_safety_flags(tmp_path, monkeypatch, capsys):
    import types

    from elbow_jax.agents import runs
    from elbow_jax.cli import export as export_cli

    spec = bad_spec("push_up")
    spec["metadata"] = {"hparams": {"env.dt": 0.01, "env.theta_min": 0.1, "env.theta_max": 2.4,
                                    "env.physics.inertia": 0.074, "env.physics.damping": 0.5}}
    agent = types.SimpleNamespace(__name__="fake", deploy_spec=lambda p, c, h: dict(spec))
    run = types.SimpleNamespace(agent=agent, config=None, hparams=None, params={}, record={}, fingerprint="f")
    monkeypatch.setattr(runs, "load_run", lambda d, which: run, raising=False)
    out = tmp_path / "out"
    argv = [str(tmp_path), "--format", "numpy", "--out", str(out), "--verify", "0"]
    assert export_cli.main(argv + ["--torque-rate-max", "40", "--no-latch"]) == 0
    s = runtime.Controller.load(out / "elbow_policy.npz").spec["safety"]
    assert (s["dt_s"], s["theta_min_rad"], s["theta_max_rad"], s["torque_rate_max_Nm_s"], s["latch"]) == (
        0.01, 0.1, 2.4, 40.0, False)
    assert s["lookahead_s"] == pytest.approx(0.074 / 0.5) and s["theta_dot_max_rad_s"] == safety.DEFAULTS["theta_dot_max_rad_s"]
    assert export_cli.main(argv + ["--theta-range", "1:2", "--no-safety"]) == 2
    assert capsys.readouterr().err.strip() == "error: --no-safety with envelope flags (theta_max_rad, theta_min_rad)"
    assert export_cli.main(argv + ["--torque-rate-max", "-1"]) == 2
    assert capsys.readouterr().err.strip() == "error: spec: safety.torque_rate_max_Nm_s must be > 0, got -1.0"
    assert export_cli.main(argv + ["--no-safety"]) == 0
    assert runtime.Controller.load(out / "elbow_policy.npz").envelope is None


@pytest.mark.slow
def test_verify_passes_every_format_with_an_envelope(tmp_path):
    pytest.importorskip("jax2onnx")
    from elbow_jax.deploy import verify

    spec = bad_spec("alternate", theta_dot_max_rad_s=3.0, watchdog_repeats=3)
    formats = ["numpy", "onnx"] + (["c"] if find_c_compiler() else [])
    files = [f for fmt in formats for f in export.export(spec, fmt, tmp_path)]
    results = verify.verify(spec, files, n=500)
    assert [r["format"] for r in results] == formats
    for r in results:
        assert r["ok"] and r["envelope_steps"] == 10_000 and r["envelope_mismatches"] == 0, verify.describe(r)
