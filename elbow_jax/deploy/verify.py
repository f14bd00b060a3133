"""Run an exported controller (``.npz``, ``.onnx``, ``.c``) and verify it against the JAX reference.

- :func:`runner`: a callable ``obs (n, obs_dim) -> torque (n, action_dim)`` of any exported file.
- :func:`float64_torque`: the exact (float64) torque of a continuous head, what every float32 implementation rounds.
- :func:`verify`, :func:`describe`: each file against the reference on random observations over the spec's
  ``[obs_low, obs_high]``, plus the guard rows, and with a ``safety`` envelope on random observation sequences
  (:func:`envelope_sequences`); one line per file.
- :func:`controller`: the stateful deployed controller of a file, envelope included (:func:`onnx_controller` for ONNX).
"""

from __future__ import annotations

import ctypes
import json
import tempfile
from pathlib import Path

import jax
import numpy as np

import elbow_jax.deploy.runtime as deploy
import elbow_jax.deploy.safety as _safety
from elbow_jax.deploy.export import CONTINUOUS_TOL_NM, TIE_REL, jax_outputs_from_spec, jax_policy_from_spec
from elbow_jax.deploy.c import compile_c


def float64_torque(spec: dict, obs) -> np.ndarray:
    """The torque (N·m) of a continuous head (``tanh``/``clip``) for finite ``obs (n, obs_dim)``, computed in float64
    with NumPy from the spec's float32 weights: the exact value every float32 implementation rounds."""
    s = deploy.validate_spec(spec)
    x = np.asarray(obs, np.float64)
    if s["obs_mean"] is not None:
        x = (x - s["obs_mean"]) / s["obs_std"].astype(np.float64)
    for la in s["layers"]:
        x = x @ la["W"].astype(np.float64) + la["b"]
        ln = la["layernorm"]
        if ln is not None:
            m = x.mean(axis=-1, keepdims=True)
            x = (x - m) / np.sqrt(x.var(axis=-1, keepdims=True) + ln["eps"]) * ln["scale"] + ln["bias"]
        if la["activation"] == "relu":
            x = np.maximum(x, 0.0)
        elif la["activation"] == "tanh":
            x = np.tanh(x)
    ff, raw = s["feedforward"], np.asarray(obs, np.float64)
    if ff is not None:
        x = (x if s["layers"] else 0.0) + raw @ ff["W"].astype(np.float64) + ff["b"]
        g = ff["gravity"]
        if g is not None:
            x = x + g["mgl_Nm"].astype(np.float64) * np.sin(raw @ g["angle_weights"].astype(np.float64))[:, None]
    head = s["head"]
    lo, hi = head["low_Nm"].astype(np.float64), head["high_Nm"].astype(np.float64)
    t = lo + (np.tanh(x) + 1.0) / 2.0 * (hi - lo) if head["kind"] == "tanh" else np.clip(x, lo, hi)
    return np.clip(t, s["torque_low_Nm"], s["torque_high_Nm"])



def onnx_session(path):
    """An ``onnxruntime.InferenceSession`` on one thread (intra- and inter-op), sequential execution."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads, opts.inter_op_num_threads = 1, 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])


class CPolicy:
    """A generated ``<name>.c`` compiled to a shared library, called through ``ctypes``."""

    def __init__(self, c_path, obs_dim: int, action_dim: int):
        c_path = Path(c_path)
        self._tmp = tempfile.TemporaryDirectory(prefix="elbow_policy_")
        self.lib = ctypes.CDLL(str(compile_c([c_path], Path(self._tmp.name) / f"lib{c_path.stem}.so")))
        self.obs_dim, self.action_dim, name = obs_dim, action_dim, c_path.stem
        fp, n = ctypes.POINTER(ctypes.c_float), ctypes.c_long
        self.batch = getattr(self.lib, f"{name}_batch")
        self.batch.argtypes, self.batch.restype = [fp, n, fp], None
        self.checked = getattr(self.lib, f"{name}_checked")
        self.checked.argtypes, self.checked.restype = [fp, fp], ctypes.c_int
        self.in_distribution = getattr(self.lib, f"{name}_in_distribution")
        self.in_distribution.argtypes, self.in_distribution.restype = [fp], ctypes.c_int
        if action_dim == 1:
            self.scalar = getattr(self.lib, name)
            self.scalar.argtypes, self.scalar.restype = [fp], ctypes.c_float
        self._step = getattr(self.lib, f"{name}_step", None)  # the safety envelope, if the spec has one
        if self._step is not None:
            class State(ctypes.Structure):
                _fields_ = [("tau_prev_Nm", ctypes.c_float), ("obs_prev", ctypes.c_float * obs_dim),
                            ("has_prev", ctypes.c_int), ("repeats", ctypes.c_int), ("latched", ctypes.c_int)]

            self.state, self.last_code = State(), 0
            self._step.argtypes, self._step.restype = [ctypes.POINTER(State), fp, fp], ctypes.c_int
            self._reset = getattr(self.lib, f"{name}_reset")
            self._reset.argtypes, self._reset.restype = [ctypes.POINTER(State)], None
            self.reset()

    def reset(self) -> None:
        """``<name>_reset`` on this object's envelope state."""
        self._reset(ctypes.byref(self.state))
        self.last_code = 0

    def step(self, obs) -> np.ndarray:
        """``<name>_step``: one control period inside the envelope, torque ``(1,)`` (N·m); the fault bits in
        ``last_code``."""
        if self._step is None:
            raise ValueError("this C controller has no safety envelope (its spec has safety None)")
        obs = np.ascontiguousarray(obs, np.float32).reshape(self.obs_dim)
        out = np.zeros(1, np.float32)
        fp = ctypes.POINTER(ctypes.c_float)
        self.last_code = int(self._step(ctypes.byref(self.state), obs.ctypes.data_as(fp), out.ctypes.data_as(fp)))
        return out

    def __call__(self, obs) -> np.ndarray:
        """``(n, obs_dim)`` observations to ``(n, action_dim)`` torques (N·m)."""
        obs = np.ascontiguousarray(obs, np.float32).reshape(-1, self.obs_dim)
        out = np.empty((obs.shape[0], self.action_dim), np.float32)
        fp = ctypes.POINTER(ctypes.c_float)
        self.batch(obs.ctypes.data_as(fp), obs.shape[0], out.ctypes.data_as(fp))
        return out


def onnx_controller(path):
    """The deployed ONNX controller: the session's bare policy in :class:`~elbow_jax.deploy.safety.EnvelopedPolicy`
    built from the file's own ``metadata_props`` (the session alone if its spec has no ``safety``)."""
    sess = onnx_session(path)
    summary = json.loads(sess.get_modelmeta().custom_metadata_map["elbow_jax.controller"])
    bare = lambda obs: sess.run(None, {"obs": np.asarray(obs, np.float32).reshape(1, -1)})[0][0]
    return bare if summary.get("safety") is None else _safety.EnvelopedPolicy(bare, summary)


def controller(path, spec: dict):
    """The stateful controller of an exported file, one ``(obs_dim,)`` observation per call, torque ``(1,)`` (N·m),
    the envelope of ``spec["safety"]`` included; fault bits in ``fault_code`` / ``last_code``."""
    path = Path(path)
    if path.suffix == ".npz":
        return deploy.Controller.load(path)
    if path.suffix == ".onnx":
        return onnx_controller(path)
    if path.suffix == ".c":
        c = CPolicy(path, spec["obs_dim"], spec["action_dim"])
        return c.step if spec.get("safety") is not None else (lambda obs: c(obs)[0])
    raise ValueError(f"{str(path)!r} is not an exported controller (.npz, .onnx or .c)")


def runner(path, spec: dict):
    """``(format, fn)`` for an exported file: ``fn((n, obs_dim) float32) -> (n, action_dim)`` torques (N·m)."""
    path = Path(path)
    if path.suffix == ".npz":
        return "numpy", deploy.Controller.load(path).policy
    if path.suffix == ".onnx":
        sess = onnx_session(path)
        return "onnx", lambda obs: sess.run(None, {"obs": np.ascontiguousarray(obs, np.float32)})[0]
    if path.suffix == ".c":
        return "c", CPolicy(path, spec["obs_dim"], spec["action_dim"])
    raise ValueError(f"{str(path)!r} is not an exported controller (.npz, .onnx or .c)")


def _guard_obs(s: dict) -> np.ndarray:
    """Rows that must give 0 N·m (the first four: non-finite) or a torque within the clamp (far outside the range)."""
    d, span = s["obs_dim"], np.maximum(s["obs_high"] - s["obs_low"], 1.0)
    rows = [np.full(d, np.nan), np.full(d, np.inf), np.full(d, -np.inf), np.r_[np.nan, np.zeros(d - 1)],
            s["obs_high"] + 100 * span, s["obs_low"] - 100 * span, s["obs_high"] + 1e4 * span]
    return np.asarray(rows, np.float32)


def _guards_ok(g: np.ndarray, s: dict) -> bool:
    return bool((g[:4] == 0).all() and np.isfinite(g).all()
                and ((g >= s["torque_low_Nm"]) & (g <= s["torque_high_Nm"])).all())


def envelope_sequences(s: dict, n_seq: int = 40, length: int = 250, seed: int = 0) -> np.ndarray:
    """``(n_seq, length, obs_dim)`` float32 observation sequences that exercise the envelope of ``s["safety"]``: θ a
    random walk over the range of motion ± 0.5 rad, θ̇ mostly within the velocity limit (0.5 % of steps beyond it),
    the other entries uniform over ``[obs_low, obs_high]``, runs of repeated observations (up to the watchdog's
    count + 2), 0.5 % NaN rows."""
    sf, rng = s["safety"], np.random.default_rng(seed)
    lo, hi = sf["theta_min_rad"] - 0.5, sf["theta_max_rad"] + 0.5
    obs = rng.uniform(s["obs_low"], s["obs_high"], size=(n_seq, length, s["obs_dim"]))
    theta = np.clip(rng.uniform(lo, hi, (n_seq, 1)) + np.cumsum(rng.normal(0, 0.05, (n_seq, length)), 1), lo, hi)
    vmax = sf["theta_dot_max_rad_s"]
    theta_dot = rng.uniform(-0.95 * vmax, 0.95 * vmax, (n_seq, length))
    theta_dot = np.where(rng.random((n_seq, length)) < 0.005, 1.5 * vmax * np.sign(theta_dot), theta_dot)
    obs[..., sf["theta_index"]], obs[..., sf["theta_dot_index"]] = theta, theta_dot
    for q in range(n_seq):
        for start in rng.choice(length - 1, size=3, replace=False):
            k = int(rng.integers(1, sf["watchdog_repeats"] + 3))
            obs[q, start + 1:start + 1 + k] = obs[q, start]
    obs[rng.random((n_seq, length)) < 0.005] = np.nan
    return obs.astype(np.float32)


def _envelope_check(s: dict, fn, seqs: np.ndarray, raw: np.ndarray, ok: np.ndarray, tol: float) -> dict:
    """Run each sequence through controller ``fn`` (reset before each); compare with the NumPy envelope around
    ``raw`` (the reference torques, ``ok``: no fault)."""
    n_seq, length, _ = seqs.shape
    max_diff, bad, codes_bad = 0.0, 0, 0
    owner = getattr(fn, "__self__", fn)  # a bound CPolicy.step: its CPolicy
    ref_env = _safety.Envelope(s["safety"], s["torque_low_Nm"], s["torque_high_Nm"], s["obs_dim"])
    for q in range(n_seq):
        ref_env.reset()
        owner.reset()
        for k in range(length):
            want, want_code = ref_env.step(seqs[q, k], lambda o: raw[q, k] if ok[q, k] else np.nan)
            got = np.asarray(fn(seqs[q, k]), np.float32).reshape(-1)
            code = getattr(owner, "fault_code", getattr(owner, "last_code", None))
            d = float(abs(np.float64(got[0]) - np.float64(want[0])))
            max_diff, bad = max(max_diff, d), bad + (not d <= tol)
            codes_bad += code is not None and code != want_code
    return {"envelope_steps": n_seq * length, "envelope_max_abs_diff_Nm": max_diff,
            "envelope_mismatches": bad, "envelope_code_mismatches": int(codes_bad)}


def verify(spec: dict, files, n: int = 100_000, seed: int = 0) -> list[dict]:
    """Compare each exported file in ``files`` (``.npz``, ``.onnx``, ``.c``; others ignored) with the JAX reference.

    Observations: ``n`` uniform over ``[obs_low, obs_high]`` (float32, ``seed``); apart, guard rows: NaN and ±inf must
    give 0 N·m, and rows far outside the range a finite torque within the clamp (``guards_ok``).

    Continuous heads are compared with the float64 torque (:func:`float64_torque`) and pass if ``max |Δτ| <=
    tolerance_Nm = max(1e-5, 2 · float32_floor_Nm)``, where ``float32_floor_Nm`` is the JAX float32 reference's own
    largest deviation from float64 on the same observations: an export may round no worse than twice what float32
    itself does on this network (a high-gain policy amplifies rounding past 1e-5 N·m). Argmax heads pass if the
    torque is the reference level, or, at a tie (an output within ``1e-6 · max|y|`` of the best), the level of one
    of the tied outputs. One dict per file: ``format, path, n, max_abs_diff_Nm, tolerance_Nm, float32_floor_Nm,
    ties, mismatches, first_mismatch`` (``{"obs", "expected_Nm", "got_Nm"}`` or ``None``), ``guards_ok``, ``ok``.

    With a ``safety`` envelope, each file's deployed controller (:func:`controller`) also runs the sequences of
    :func:`envelope_sequences`; the reference is the NumPy :class:`~elbow_jax.deploy.safety.Envelope` around the JAX
    policy's torques. It passes if every torque is within ``tolerance_Nm`` (exactly equal for argmax heads) and every
    fault code equal: ``envelope_steps, envelope_max_abs_diff_Nm, envelope_mismatches, envelope_code_mismatches``.
    """
    s = deploy.validate_spec(spec)
    rng = np.random.default_rng(seed)
    obs = rng.uniform(s["obs_low"], s["obs_high"], size=(n, s["obs_dim"])).astype(np.float32)
    ref = np.asarray(jax.jit(jax_policy_from_spec(s))(obs))
    guard_obs = _guard_obs(s)
    allowed, tol, floor = None, CONTINUOUS_TOL_NM, 0.0
    if s["head"]["kind"] != "argmax":
        exact = float64_torque(s, obs)
        floor = float(np.abs(ref.astype(np.float64) - exact).max())
        ref, tol = exact, max(CONTINUOUS_TOL_NM, 2.0 * floor)
    else:
        y = np.asarray(jax.jit(jax_outputs_from_spec(s))(obs))[:, : s["head"]["n_valid"]]
        top = y.max(axis=1, keepdims=True)
        near = top - y <= TIE_REL * np.abs(y).max(axis=1, keepdims=True)  # (n, n_valid): the tied outputs
        levels = np.clip(s["head"]["levels_Nm"][: y.shape[1]], s["torque_low_Nm"], s["torque_high_Nm"])
        allowed, n_ties = near, int((near.sum(axis=1) > 1).sum())
    results, seqs = [], None
    for path in files:
        if Path(path).suffix not in (".npz", ".onnx", ".c"):
            continue
        fmt, fn = runner(path, s)
        got = np.asarray(fn(obs), np.float32).reshape(n, s["action_dim"])
        diff = np.abs(got.astype(np.float64) - ref).max(axis=1)
        if allowed is None:
            bad, ties = ~(diff <= tol), 0
        else:
            match = (got[:, None, :] == levels[None, :, :]).all(axis=2) & allowed
            bad, ties = ~match.any(axis=1), n_ties
        g = np.asarray(fn(guard_obs), np.float32).reshape(len(guard_obs), s["action_dim"])
        i = int(np.argmax(bad)) if bad.any() else None
        results.append({
            "format": fmt, "path": str(path), "n": n, "max_abs_diff_Nm": float(diff.max()), "tolerance_Nm": tol,
            "float32_floor_Nm": floor, "ties": ties,
            "mismatches": int(bad.sum()), "guards_ok": _guards_ok(g, s),
            "first_mismatch": None if i is None else {"obs": obs[i].tolist(), "expected_Nm": ref[i].tolist(),
                                                       "got_Nm": got[i].tolist()},
        })
        results[-1]["ok"] = results[-1]["mismatches"] == 0 and results[-1]["guards_ok"]
        if s["safety"] is not None:
            if seqs is None:
                seqs = envelope_sequences(s, seed=seed)
                flat = seqs.reshape(-1, s["obs_dim"])
                raw = np.asarray(jax.jit(jax_policy_from_spec(s))(flat))[:, 0].reshape(seqs.shape[:2])
                y = np.asarray(jax.jit(jax_outputs_from_spec(s))(np.where(np.isfinite(flat), flat, 0.0)))
                ok = (np.isfinite(flat).all(1) & np.isfinite(y).all(1)).reshape(seqs.shape[:2])
            env = _envelope_check(s, controller(path, s), seqs, raw, ok, tol if allowed is None else 0.0)
            results[-1].update(env)
            results[-1]["ok"] &= env["envelope_mismatches"] == 0 and env["envelope_code_mismatches"] == 0
    return results


def describe(r: dict) -> str:
    """One line for a :func:`verify` result."""
    line = (f"{r['format']}: {'ok' if r['ok'] else 'FAILED'} on {r['n']:,} observations, max |Δτ| "
            f"{r['max_abs_diff_Nm']:.3g} N·m (tolerance {r['tolerance_Nm']:.3g}), {r['ties']} ties, {r['mismatches']} mismatches, guards "
            f"{'ok' if r['guards_ok'] else 'FAILED'}")
    if "envelope_steps" in r:
        line += (f"; envelope on {r['envelope_steps']:,} steps: max |Δτ| {r['envelope_max_abs_diff_Nm']:.3g} N·m, "
                 f"{r['envelope_mismatches']} mismatches, {r['envelope_code_mismatches']} fault-code mismatches")
    m = r["first_mismatch"]
    return line if m is None else f"{line}; first at obs {m['obs']}: expected {m['expected_Nm']}, got {m['got_Nm']}"
