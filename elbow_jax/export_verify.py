"""Run an exported controller (``.npz``, ``.onnx``, ``.c``) and verify it against the JAX reference.

- :func:`runner`: a callable ``obs (n, obs_dim) -> torque (n, action_dim)`` of any exported file.
- :func:`float64_torque`: the exact (float64) torque of a continuous head, what every float32 implementation rounds.
- :func:`verify`, :func:`describe`: each file against the reference on random observations over the spec's
  ``[obs_low, obs_high]``, plus the guard rows; one line per file.
"""

from __future__ import annotations

import ctypes
import tempfile
from pathlib import Path

import jax
import numpy as np

from elbow_jax import deploy
from elbow_jax.export import CONTINUOUS_TOL_NM, TIE_REL, jax_outputs_from_spec, jax_policy_from_spec
from elbow_jax.export_c import compile_c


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

    def __call__(self, obs) -> np.ndarray:
        """``(n, obs_dim)`` observations to ``(n, action_dim)`` torques (N·m)."""
        obs = np.ascontiguousarray(obs, np.float32).reshape(-1, self.obs_dim)
        out = np.empty((obs.shape[0], self.action_dim), np.float32)
        fp = ctypes.POINTER(ctypes.c_float)
        self.batch(obs.ctypes.data_as(fp), obs.shape[0], out.ctypes.data_as(fp))
        return out


def runner(path, spec: dict):
    """``(format, fn)`` for an exported file: ``fn((n, obs_dim) float32) -> (n, action_dim)`` torques (N·m)."""
    path = Path(path)
    if path.suffix == ".npz":
        return "numpy", deploy.Controller.load(path)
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
    results = []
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
    return results


def describe(r: dict) -> str:
    """One line for a :func:`verify` result."""
    line = (f"{r['format']}: {'ok' if r['ok'] else 'FAILED'} on {r['n']:,} observations, max |Δτ| "
            f"{r['max_abs_diff_Nm']:.3g} N·m (tolerance {r['tolerance_Nm']:.3g}), {r['ties']} ties, {r['mismatches']} mismatches, guards "
            f"{'ok' if r['guards_ok'] else 'FAILED'}")
    m = r["first_mismatch"]
    return line if m is None else f"{line}; first at obs {m['obs']}: expected {m['expected_Nm']}, got {m['got_Nm']}"
