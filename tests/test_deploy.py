"""elbow_jax.deploy: the NumPy controller against the JAX reference, its guard rails, and the .npz file."""

import json
import subprocess
import sys

import jax
import numpy as np
import pytest

import _deploy_specs as synth
from elbow_jax import deploy
from elbow_jax.deploy.export import jax_outputs_from_spec, jax_policy_from_spec

N = 100_000

CASES = {  # name: make() kwargs
    "argmax_layernorm": dict(kind="argmax", layernorm=True),
    "argmax_2d": dict(kind="argmax", action_dim=2, seed=3),
    "tanh_1d": dict(kind="tanh", hidden=(128, 128), seed=1),
    "tanh_2d_tanh_act": dict(kind="tanh", action_dim=2, activation="tanh", seed=2, normalize=False),
    "clip_1d": dict(kind="clip", seed=4, out_scale=6.0),
    "clip_2d_layernorm": dict(kind="clip", action_dim=2, layernorm=True, seed=5, out_scale=6.0),
}


def test_import_does_not_load_jax():
    code = ("import sys, elbow_jax.deploy; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'jaxlib', 'flax', 'optax')"
            " or (m.startswith('elbow_jax') and m not in ('elbow_jax', 'elbow_jax.deploy', 'elbow_jax.deploy.runtime',"
            " 'elbow_jax.deploy.spec_io', 'elbow_jax.deploy.safety'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


@pytest.mark.parametrize("case", sorted(CASES))
def test_controller_matches_jax_reference(case):
    spec, _, _ = synth.make(**CASES[case])
    obs = synth.uniform_obs(N)
    ref = np.asarray(jax.jit(jax_policy_from_spec(spec))(obs))
    ctrl = deploy.Controller.from_spec(spec)
    got = ctrl(obs)
    assert got.shape == (N, spec["action_dim"]) and got.dtype == np.float32
    assert not ctrl.last_fault and ctrl.fault_count == 0
    if spec["head"]["kind"] == "argmax":
        y = np.asarray(jax.jit(jax_outputs_from_spec(spec))(obs))
        assert (y.argmax(1) >= spec["head"]["n_valid"]).mean() > 0.05  # the mask matters for these observations
        srt = np.sort(y[:, :spec["head"]["n_valid"]], axis=1)
        tie = srt[:, -1] - srt[:, -2] <= 1e-6 * np.abs(srt).max(axis=1)
        differ = (got != ref).any(axis=1)
        assert not (differ & ~tie).any(), obs[differ & ~tie][:3]
        assert len(np.unique(got[:, 0])) >= 5  # many levels are used: a constant output would fail
    else:
        assert np.abs(got - ref).max() <= 1e-5
        assert np.ptp(got) > 1.0
    # the single-observation path (preallocated buffers) gives the same torques
    idx = np.arange(0, N, N // 2000)
    single = np.stack([ctrl(obs[i]) for i in idx])
    assert single.shape == (len(idx), spec["action_dim"])
    if spec["head"]["kind"] == "argmax":
        assert (single == got[idx]).mean() >= 0.999
    else:
        assert np.abs(single - ref[idx]).max() <= 1e-5


def test_nan_obs_gives_zero_and_flag():
    spec, _, _ = synth.make(kind="tanh", action_dim=2)
    ctrl = deploy.Controller(spec)
    good = np.array([0.1, -0.5, 0.3], np.float32)
    tau_good = ctrl(good)
    assert not ctrl.last_fault and np.abs(tau_good).max() > 1e-3
    for bad in ([np.nan, 0, 0], [0, np.inf, 0], [0, 0, -np.inf]):
        tau = ctrl(np.array(bad, np.float32))
        assert ctrl.last_fault and tau.tolist() == [0.0, 0.0]
    assert ctrl.fault_count == 3
    np.testing.assert_array_equal(ctrl(good), tau_good)
    assert not ctrl.last_fault
    batch = np.stack([good, [np.nan, 1, 1], good]).astype(np.float32)
    out = ctrl(batch)
    assert ctrl.last_fault and ctrl.fault_count == 4
    assert out[1].tolist() == [0.0, 0.0] and np.abs(out[[0, 2]] - tau_good).max() <= 1e-6


def test_non_finite_network_output_is_a_fault():
    spec, _, _ = synth.make(kind="clip", normalize=False)
    ctrl = deploy.Controller(spec)
    huge = np.array([3e38, -3e38, 3e38], np.float32)  # finite, but the layers overflow to inf - inf = NaN
    with np.errstate(all="ignore"):
        assert np.isnan(ctrl.outputs(huge)).all()
        assert ctrl(huge).tolist() == [0.0] and ctrl.last_fault
        assert ctrl(huge[None]).tolist() == [[0.0]] and ctrl.last_fault
    assert np.asarray(jax_policy_from_spec(spec)(huge)).tolist() == [0.0]


def test_output_clamped_to_torque_range():
    spec, _, _ = synth.make(kind="clip", out_scale=20.0, seed=7)
    obs = synth.uniform_obs(20_000)
    ctrl = deploy.Controller(spec)
    y = ctrl.outputs(obs)[:, 0]
    assert (np.abs(y) > 5).mean() > 0.2  # the head's ±5 N·m and the clamp's ±4 N·m both act
    expected = np.clip(np.clip(y, -5, 5), -4, 4)
    got = ctrl(obs)[:, 0]
    np.testing.assert_array_equal(got, expected)
    assert got.max() == 4.0 and got.min() == -4.0
    singles = np.array([ctrl(o)[0] for o in obs[:500]])
    np.testing.assert_allclose(singles, expected[:500], atol=1e-5)
    assert np.abs(singles).max() <= 4.0


def test_in_distribution():
    spec, _, _ = synth.make()
    ctrl = deploy.Controller(spec)
    lo, hi = synth.OBS_LOW, synth.OBS_HIGH
    assert ctrl.in_distribution(lo) is True and ctrl.in_distribution(hi) is True
    assert ctrl.in_distribution((lo + hi) / 2) is True
    just_out = hi.copy()
    just_out[1] = np.nextafter(hi[1], np.float32(np.inf))
    assert ctrl.in_distribution(just_out) is False
    assert ctrl.in_distribution(np.array([np.nan, 0, 0], np.float32)) is False
    batch = np.stack([lo, just_out, hi, [0, -10.5, 0]]).astype(np.float32)
    np.testing.assert_array_equal(ctrl.in_distribution(batch), [True, False, True, False])


@pytest.mark.parametrize("shape", [(), (2,), (4,), (3, 1), (1, 2, 3), (0,)])
def test_wrong_shape_is_value_error(shape):
    ctrl = deploy.Controller(synth.make()[0])
    with pytest.raises(ValueError, match=r"shape \(3,\) or \(n, 3\), got"):
        ctrl(np.zeros(shape, np.float32))
    with pytest.raises(ValueError, match="shape"):
        ctrl.in_distribution(np.zeros(shape, np.float32))


def test_npz_round_trip(tmp_path):
    spec, _, _ = synth.make(kind="argmax", layernorm=True, action_dim=2)
    path = deploy.spec_to_npz(spec, tmp_path / "c.npz")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.npz"]  # no temporary file left
    with np.load(path, allow_pickle=False) as z:
        assert all(z[k].dtype != object for k in z.files)
    back = deploy.spec_from_npz(path)
    want = deploy.validate_spec(spec)
    for i, (a, b) in enumerate(zip(back["layers"], want["layers"])):
        np.testing.assert_array_equal(a["W"], b["W"])
        np.testing.assert_array_equal(a["b"], b["b"])
        assert a["activation"] == b["activation"]
        if i < 2:
            np.testing.assert_array_equal(a["layernorm"]["bias"], b["layernorm"]["bias"])
            assert a["layernorm"]["eps"] == 1e-6
    assert back["layers"][2]["layernorm"] is None
    np.testing.assert_array_equal(back["head"]["levels_Nm"], want["head"]["levels_Nm"])
    np.testing.assert_array_equal(back["obs_std"], want["obs_std"])
    assert back["metadata"] == {"seed": 0, "hidden": [64, 64], "kind": "argmax"} and back["head"]["n_valid"] == 9
    obs = synth.uniform_obs(5_000)
    np.testing.assert_array_equal(deploy.Controller.load(path)(obs), deploy.Controller(spec)(obs))


def test_npz_rejects_foreign_and_corrupt(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not an elbow_jax controller"):
        deploy.Controller.load(bad)
    other = tmp_path / "other.npz"
    np.savez(other, __meta__=np.frombuffer(json.dumps({"format": "x/1"}).encode(), np.uint8))
    with pytest.raises(ValueError, match="format"):
        deploy.Controller.load(other)
    with pytest.raises(ValueError, match="no controller file"):
        deploy.Controller.load(tmp_path / "missing.npz")


@pytest.mark.parametrize("edit, message", [
    (lambda s: s["layers"][1].update(W=np.zeros((63, 64))), r"layers\[1\].W has shape \(63, 64\)"),
    (lambda s: s["layers"][0].update(activation="gelu"), "activation"),
    (lambda s: s.update(torque_low_Nm=np.ones(1)), "must hold 0"),
    (lambda s: s["head"].update(n_valid=12), "n_valid = 12 exceeds"),
    (lambda s: s.update(obs_std=-np.ones(3)), "obs_std must be > 0"),
    (lambda s: s["layers"][0]["b"].__setitem__(0, np.nan), r"layers\[0\].b has non-finite"),
    (lambda s: s.update(format="elbow_jax.controller/0"), "format"),
])
def test_validate_spec_errors(edit, message):
    spec, _, _ = synth.make()
    deploy.validate_spec(spec)
    edit(spec)
    with pytest.raises(ValueError, match=message):
        deploy.Controller(spec)
