"""The deployable spec of a controller: its format, :func:`validate_spec`, and its ``.npz`` file.

This module imports only NumPy, the standard library and :mod:`elbow_jax.deploy.safety`; with ``safety.py`` and
``runtime.py`` (:class:`~elbow_jax.deploy.runtime.Controller`) it can be copied onto the computer that runs the
control loop.

The spec (``format`` ``"elbow_jax.controller/1"``) is a plain dict of NumPy arrays and JSON-able
values; every exporter (NumPy, ONNX, C in :mod:`elbow_jax.deploy.export`) reads it and nothing else:

- ``format``: ``"elbow_jax.controller/1"``; ``learner``: registry name (``"dqn"``, ``"sac"``, ...);
  ``env``: ``"elbow"`` or ``"arm"``.
- ``obs_dim``, ``action_dim``: positive ints; ``obs_names``: ``obs_dim`` strings with units
  (``["theta_rad", "theta_dot_rad_s", "error_rad"]`` for the elbow).
- ``obs_mean``, ``obs_std``: float32 ``(obs_dim,)`` or both ``None``. Applied first:
  ``x = (obs - obs_mean) / obs_std`` (``obs_std > 0``).
- ``layers``: a list (empty only with a ``feedforward``: a pure law) of ``{"W": float32 (in, out), "b": float32
  (out,), "layernorm": None or {"scale": (out,), "bias": (out,), "eps": float > 0}, "activation": "relu" | "tanh" |
  "none"}``;
  each layer computes ``y = x @ W + b``, then LayerNorm if given (flax's ``nn.LayerNorm``:
  ``m = mean(y)``, ``v = max(0, mean(y²) - m²)``, ``y = (y - m) * (rsqrt(v + eps) * scale) + bias``,
  over the features), then the activation. The first ``in`` is ``obs_dim``.
- ``head``, one of:
  ``{"kind": "argmax", "n_valid": int, "levels_Nm": float32 (n_outputs, action_dim)}``:
  torque = ``levels_Nm[argmax(y[:n_valid])]``, ties to the lowest index (NumPy's argmax);
  ``{"kind": "tanh", "low_Nm": (action_dim,), "high_Nm": (action_dim,)}``:
  torque = ``low + (tanh(y) + 1) / 2 * (high - low)``;
  ``{"kind": "clip", "low_Nm": (action_dim,), "high_Nm": (action_dim,)}``: torque = ``clip(y, low, high)``.
  ``n_outputs`` (the last layer's ``out``) is ``action_dim`` for ``tanh`` and ``clip``.
- ``feedforward``: ``None`` (absent: none) or ``{"W": float32 (obs_dim, action_dim), "b": (action_dim,),
  "gravity": None or {"angle_weights": (obs_dim,), "mgl_Nm": (action_dim,)}}``, added to the network's output
  before the head: ``y = net(obs) + obs @ W + b + mgl_Nm · sin(obs @ angle_weights)``, on the *raw* observation
  (not normalized; ``net`` is 0 without layers). A classical law with gravity compensation is
  ``angle_weights`` picking θ (or θ_d = θ - e) and ``mgl_Nm`` its m·g·l. Only for ``tanh`` and ``clip`` heads.
- ``torque_low_Nm``, ``torque_high_Nm``: float32 ``(action_dim,)``, the final clamp, with
  ``low <= 0 <= high`` so that the fault torque, 0 N·m, is always allowed.
- ``obs_low``, ``obs_high``: float32 ``(obs_dim,)``, the observation ranges seen in training
  (what :meth:`~elbow_jax.deploy.runtime.Controller.in_distribution` checks and what the exporters verify over).
- ``metadata``: JSON-able dict (env settings, hparams, run fingerprint, ``which``, versions, ...).
- ``safety``: ``None`` (absent: the bare policy) or the safety envelope's limits, documented with their defaults in
  :mod:`elbow_jax.deploy.safety` (range-of-motion guard, velocity fault, torque-rate limit, watchdog, latch).

Guard rails (the same in every exported artefact): a non-finite observation, or a non-finite
network output (feed-forward included), gives 0 N·m (a *fault*); the torque is clamped to
``[torque_low_Nm, torque_high_Nm]``. With ``safety`` the envelope follows.
"""

from __future__ import annotations

import io as _stdio
import json
import math
import os
import tempfile
from pathlib import Path

import numpy as np

try:
    import elbow_jax.deploy.safety as _safety
except ImportError:  # spec_io.py and safety.py copied alone
    import safety as _safety

FORMAT = "elbow_jax.controller/1"
ACTIVATIONS = ("relu", "tanh", "none")
HEADS = ("argmax", "tanh", "clip")
_META_KEY = "__meta__"
_F32 = np.float32


# --------------------------------------------------------------------------- the spec

def _farray(value, shape, name) -> np.ndarray:
    try:
        arr = np.array(value, dtype=_F32, order="C")  # a copy: the spec never aliases the caller's arrays
    except (TypeError, ValueError) as exc:
        raise ValueError(f"spec: {name} is not a float array: {exc}") from None
    if arr.shape != tuple(shape):
        raise ValueError(f"spec: {name} has shape {arr.shape}, expected {tuple(shape)}")
    if not np.isfinite(arr).all():
        raise ValueError(f"spec: {name} has non-finite values")
    return arr


def _posint(value, name) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"spec: {name} must be a positive int, got {value!r}")
    return int(value)


def _jsonable(obj):
    """``obj`` with NumPy scalars and arrays turned into Python numbers and lists.

    The same logic as :func:`elbow_jax.io.to_jsonable`, kept as a copy on purpose: this module must run with NumPy
    and the standard library alone (copied onto the control computer, see the module docstring), so it cannot
    import :mod:`elbow_jax.io`, and ``io`` is the package's bottom layer, so it cannot import ``deploy``."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (str, bool, int, float)) or obj is None:
        return obj
    arr = np.asarray(obj)
    return arr.item() if arr.ndim == 0 else arr.tolist()


def _feedforward(ff, obs_dim: int, action_dim: int, kind: str) -> dict | None:
    """The checked ``feedforward`` field (``None`` stays ``None``); ``ValueError`` naming the bad field."""
    if ff is None:
        return None
    if not isinstance(ff, dict):
        raise ValueError(f"spec: feedforward must be a dict or None, got {type(ff).__name__}")
    unknown = sorted(set(ff) - {"W", "b", "gravity"})
    if unknown:
        raise ValueError(f"spec: feedforward has unknown fields {unknown}")
    if kind == "argmax":
        raise ValueError("spec: a feedforward adds torques (N·m): it needs a tanh or clip head, not argmax")
    out = {"W": _farray(ff.get("W"), (obs_dim, action_dim), "feedforward.W"),
           "b": _farray(ff.get("b"), (action_dim,), "feedforward.b"), "gravity": None}
    g = ff.get("gravity")
    if g is not None:
        if not isinstance(g, dict) or set(g) != {"angle_weights", "mgl_Nm"}:
            raise ValueError("spec: feedforward.gravity must be None or a dict of angle_weights and mgl_Nm, got "
                             f"{sorted(g) if isinstance(g, dict) else type(g).__name__}")
        mgl = g["mgl_Nm"]
        mgl = np.full(action_dim, mgl) if isinstance(mgl, (int, float, np.number)) and not isinstance(mgl, bool) else mgl
        out["gravity"] = {"angle_weights": _farray(g["angle_weights"], (obs_dim,), "feedforward.gravity.angle_weights"),
                          "mgl_Nm": _farray(mgl, (action_dim,), "feedforward.gravity.mgl_Nm")}
    return out


def validate_spec(spec: dict) -> dict:
    """A checked copy of ``spec`` (float32 C-contiguous arrays, Python scalars); ``ValueError`` naming the field."""
    if not isinstance(spec, dict):
        raise ValueError(f"spec must be a dict, got {type(spec).__name__}")
    if spec.get("format") != FORMAT:
        raise ValueError(f"spec: format is {spec.get('format')!r}, expected {FORMAT!r}")
    for key in ("learner", "env"):
        if not isinstance(spec.get(key), str) or not spec[key]:
            raise ValueError(f"spec: {key} must be a non-empty string, got {spec.get(key)!r}")
    obs_dim, action_dim = _posint(spec.get("obs_dim"), "obs_dim"), _posint(spec.get("action_dim"), "action_dim")
    names = spec.get("obs_names")
    if not isinstance(names, (list, tuple)) or len(names) != obs_dim or not all(isinstance(n, str) for n in names):
        raise ValueError(f"spec: obs_names must be {obs_dim} strings, got {names!r}")
    out = {"format": FORMAT, "learner": spec["learner"], "env": spec["env"], "obs_dim": obs_dim,
           "action_dim": action_dim, "obs_names": list(names)}
    mean, std = spec.get("obs_mean"), spec.get("obs_std")
    if (mean is None) != (std is None):
        raise ValueError("spec: obs_mean and obs_std must both be given or both be None")
    out["obs_mean"] = None if mean is None else _farray(mean, (obs_dim,), "obs_mean")
    out["obs_std"] = None if std is None else _farray(std, (obs_dim,), "obs_std")
    if std is not None and not (out["obs_std"] > 0).all():
        raise ValueError("spec: obs_std must be > 0")
    layers, feedforward = spec.get("layers"), spec.get("feedforward")
    if not isinstance(layers, (list, tuple)) or not (layers or feedforward is not None):
        raise ValueError("spec: layers must be a non-empty list (or empty with a feedforward)")
    out["layers"], width = [], obs_dim
    for i, layer in enumerate(layers):
        if not isinstance(layer, dict):
            raise ValueError(f"spec: layers[{i}] must be a dict")
        w = np.asarray(layer.get("W"))
        if w.ndim != 2 or w.shape[0] != width:
            raise ValueError(f"spec: layers[{i}].W has shape {w.shape}, expected ({width}, out)")
        width = w.shape[1]
        new = {"W": _farray(w, w.shape, f"layers[{i}].W"), "b": _farray(layer.get("b"), (width,), f"layers[{i}].b")}
        act = layer.get("activation")
        if act not in ACTIVATIONS:
            raise ValueError(f"spec: layers[{i}].activation is {act!r}, expected one of {ACTIVATIONS}")
        new["activation"] = act
        ln = layer.get("layernorm")
        if ln is not None:
            eps = ln.get("eps") if isinstance(ln, dict) else None
            if isinstance(eps, bool) or not isinstance(eps, (int, float)) or not eps > 0 or not math.isfinite(eps):
                raise ValueError(f"spec: layers[{i}].layernorm.eps must be a float > 0, got {eps!r}")
            ln = {"scale": _farray(ln.get("scale"), (width,), f"layers[{i}].layernorm.scale"),
                  "bias": _farray(ln.get("bias"), (width,), f"layers[{i}].layernorm.bias"), "eps": float(eps)}
        new["layernorm"] = ln
        out["layers"].append(new)
    head = spec.get("head")
    kind = head.get("kind") if isinstance(head, dict) else None
    if kind not in HEADS:
        raise ValueError(f"spec: head.kind is {kind!r}, expected one of {HEADS}")
    if not layers:
        width = action_dim  # a pure law: the network's output is 0
    out["feedforward"] = _feedforward(feedforward, obs_dim, action_dim, kind)
    if kind == "argmax":
        n_valid = _posint(head.get("n_valid"), "head.n_valid")
        if n_valid > width:
            raise ValueError(f"spec: head.n_valid = {n_valid} exceeds the network's {width} outputs")
        out["head"] = {"kind": kind, "n_valid": n_valid,
                       "levels_Nm": _farray(head.get("levels_Nm"), (width, action_dim), "head.levels_Nm")}
    else:
        if width != action_dim:
            raise ValueError(f"spec: a {kind} head needs {action_dim} network outputs, the last layer has {width}")
        lo, hi = (_farray(head.get(k), (action_dim,), f"head.{k}") for k in ("low_Nm", "high_Nm"))
        if not (lo <= hi).all():
            raise ValueError("spec: head.low_Nm must be <= head.high_Nm")
        out["head"] = {"kind": kind, "low_Nm": lo, "high_Nm": hi}
    tlo, thi = (_farray(spec.get(k), (action_dim,), k) for k in ("torque_low_Nm", "torque_high_Nm"))
    if not ((tlo <= 0) & (0 <= thi)).all():
        raise ValueError("spec: the torque range must hold 0 N·m (torque_low_Nm <= 0 <= torque_high_Nm)")
    olo, ohi = (_farray(spec.get(k), (obs_dim,), k) for k in ("obs_low", "obs_high"))
    if not (olo <= ohi).all():
        raise ValueError("spec: obs_low must be <= obs_high")
    out.update(torque_low_Nm=tlo, torque_high_Nm=thi, obs_low=olo, obs_high=ohi)
    metadata = _jsonable(spec.get("metadata") or {})
    if not isinstance(metadata, dict):
        raise ValueError("spec: metadata must be a dict")
    try:
        json.dumps(metadata, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"spec: metadata is not strict JSON: {exc}") from None
    out["metadata"] = metadata
    out["safety"] = _safety.validate_safety(spec.get("safety"), out["obs_names"], action_dim)
    return out


# --------------------------------------------------------------------------- the .npz file

def _write_bytes_atomic(path: Path, data: bytes) -> Path:
    """Write through a temporary file in the same folder and a rename (as ``elbow_jax.io.write_bytes_atomic``,
    repeated here so that this module stands alone)."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.chmod(tmp, 0o644)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def spec_to_npz(spec: dict, path) -> Path:
    """Write ``spec`` (validated) to ``path``: its arrays plus one JSON string (uint8) for the rest; atomic."""
    s = validate_spec(spec)
    arrays = {k: s[k] for k in ("torque_low_Nm", "torque_high_Nm", "obs_low", "obs_high")}
    if s["obs_mean"] is not None:
        arrays.update(obs_mean=s["obs_mean"], obs_std=s["obs_std"])
    layers = []
    for i, layer in enumerate(s["layers"]):
        arrays[f"layer{i}.W"], arrays[f"layer{i}.b"] = layer["W"], layer["b"]
        ln = layer["layernorm"]
        if ln is not None:
            arrays[f"layer{i}.ln_scale"], arrays[f"layer{i}.ln_bias"] = ln["scale"], ln["bias"]
        layers.append({"activation": layer["activation"], "layernorm_eps": None if ln is None else ln["eps"]})
    ff = s["feedforward"]
    if ff is not None:
        arrays["ff.W"], arrays["ff.b"] = ff["W"], ff["b"]
        if ff["gravity"] is not None:
            arrays["ff.angle_weights"], arrays["ff.mgl_Nm"] = ff["gravity"]["angle_weights"], ff["gravity"]["mgl_Nm"]
    head = {k: v for k, v in s["head"].items() if not isinstance(v, np.ndarray)}
    for k, v in s["head"].items():
        if isinstance(v, np.ndarray):
            arrays[f"head.{k}"] = v
    meta = {k: s[k] for k in ("format", "learner", "env", "obs_dim", "action_dim", "obs_names", "metadata", "safety")}
    meta.update(normalized=s["obs_mean"] is not None, layers=layers, head=head,
                feedforward=None if ff is None else {"gravity": ff["gravity"] is not None})
    arrays[_META_KEY] = np.frombuffer(json.dumps(meta, allow_nan=False).encode("utf-8"), dtype=np.uint8)
    buf = _stdio.BytesIO()
    np.savez(buf, **arrays)
    return _write_bytes_atomic(Path(path), buf.getvalue())


def _feedforward_from(meta, arrays: dict) -> dict | None:
    if meta is None:
        return None
    gravity = {k: arrays[f"ff.{k}"] for k in ("angle_weights", "mgl_Nm")} if meta["gravity"] else None
    return {"W": arrays["ff.W"], "b": arrays["ff.b"], "gravity": gravity}


def spec_from_npz(path) -> dict:
    """The validated spec of a file written by :func:`spec_to_npz`; ``ValueError`` if foreign or corrupt."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"no controller file {str(path)!r}")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        meta = json.loads(arrays.pop(_META_KEY).tobytes().decode("utf-8"))
    except (OSError, ValueError, KeyError, EOFError) as exc:
        raise ValueError(f"{str(path)!r} is not an elbow_jax controller file: {exc}") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ValueError(f"{str(path)!r} is not an elbow_jax controller file (format != {FORMAT!r})")
    try:
        spec = {k: meta[k] for k in ("format", "learner", "env", "obs_dim", "action_dim", "obs_names", "metadata")}
        spec["safety"] = meta.get("safety")  # absent in files written before the envelope: None
        spec.update({k: arrays[k] for k in ("torque_low_Nm", "torque_high_Nm", "obs_low", "obs_high")})
        norm = meta["normalized"]
        spec["obs_mean"], spec["obs_std"] = (arrays["obs_mean"], arrays["obs_std"]) if norm else (None, None)
        spec["layers"] = []
        for i, layer in enumerate(meta["layers"]):
            eps = layer["layernorm_eps"]
            ln = None if eps is None else {"scale": arrays[f"layer{i}.ln_scale"], "bias": arrays[f"layer{i}.ln_bias"],
                                           "eps": eps}
            spec["layers"].append({"W": arrays[f"layer{i}.W"], "b": arrays[f"layer{i}.b"], "layernorm": ln,
                                   "activation": layer["activation"]})
        head = dict(meta["head"])
        for k in ("levels_Nm",) if head.get("kind") == "argmax" else ("low_Nm", "high_Nm"):
            head[k] = arrays[f"head.{k}"]
        spec["head"] = head
        spec["feedforward"] = _feedforward_from(meta.get("feedforward"), arrays)  # absent in older files: None
    except (KeyError, TypeError) as exc:
        raise ValueError(f"{str(path)!r} is an incomplete controller file: missing {exc}") from None
    return validate_spec(spec)


__all__ = ["FORMAT", "ACTIVATIONS", "HEADS", "validate_spec", "spec_to_npz", "spec_from_npz"]
