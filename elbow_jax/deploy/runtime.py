"""A trained policy as a NumPy controller: the deployable spec, its ``.npz`` file, and :class:`Controller`.

This module imports only NumPy and the standard library (no jax, no flax, nothing else of
elbow_jax), so the file can be copied alone onto the computer that runs the control loop.

The spec (``format`` ``"elbow_jax.controller/1"``) is a plain dict of NumPy arrays and JSON-able
values; every exporter (NumPy, ONNX, C in :mod:`elbow_jax.deploy.export`) reads it and nothing else:

- ``format``: ``"elbow_jax.controller/1"``; ``learner``: registry name (``"dqn"``, ``"sac"``, ...);
  ``env``: ``"elbow"`` or ``"arm"``.
- ``obs_dim``, ``action_dim``: positive ints; ``obs_names``: ``obs_dim`` strings with units
  (``["theta_rad", "theta_dot_rad_s", "error_rad"]`` for the elbow).
- ``obs_mean``, ``obs_std``: float32 ``(obs_dim,)`` or both ``None``. Applied first:
  ``x = (obs - obs_mean) / obs_std`` (``obs_std > 0``).
- ``layers``: a list of ``{"W": float32 (in, out), "b": float32 (out,), "layernorm": None or
  {"scale": (out,), "bias": (out,), "eps": float > 0}, "activation": "relu" | "tanh" | "none"}``;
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
- ``torque_low_Nm``, ``torque_high_Nm``: float32 ``(action_dim,)``, the final clamp, with
  ``low <= 0 <= high`` so that the fault torque, 0 N·m, is always allowed.
- ``obs_low``, ``obs_high``: float32 ``(obs_dim,)``, the observation ranges seen in training
  (what :meth:`Controller.in_distribution` checks and what the exporters verify over).
- ``metadata``: JSON-able dict (env settings, hparams, run fingerprint, ``which``, versions, ...).
- ``safety``: ``None`` (absent: the bare policy) or the safety envelope's limits, documented with their defaults in
  :mod:`elbow_jax.deploy.safety` (range-of-motion guard, velocity fault, torque-rate limit, watchdog, latch).

Guard rails (the same in every exported artefact): a non-finite observation, or a non-finite
network output, gives 0 N·m (a *fault*); the torque is clamped to
``[torque_low_Nm, torque_high_Nm]``. With ``safety`` the envelope follows; copy ``safety.py`` beside this file.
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
except ImportError:  # runtime.py and safety.py copied alone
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
    """``obj`` with NumPy scalars and arrays turned into Python numbers and lists."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (str, bool, int, float)) or obj is None:
        return obj
    arr = np.asarray(obj)
    return arr.item() if arr.ndim == 0 else arr.tolist()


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
    layers = spec.get("layers")
    if not isinstance(layers, (list, tuple)) or not layers:
        raise ValueError("spec: layers must be a non-empty list")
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
    head = {k: v for k, v in s["head"].items() if not isinstance(v, np.ndarray)}
    for k, v in s["head"].items():
        if isinstance(v, np.ndarray):
            arrays[f"head.{k}"] = v
    meta = {k: s[k] for k in ("format", "learner", "env", "obs_dim", "action_dim", "obs_names", "metadata", "safety")}
    meta.update(normalized=s["obs_mean"] is not None, layers=layers, head=head)
    arrays[_META_KEY] = np.frombuffer(json.dumps(meta, allow_nan=False).encode("utf-8"), dtype=np.uint8)
    buf = _stdio.BytesIO()
    np.savez(buf, **arrays)
    return _write_bytes_atomic(Path(path), buf.getvalue())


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
    except (KeyError, TypeError) as exc:
        raise ValueError(f"{str(path)!r} is an incomplete controller file: missing {exc}") from None
    return validate_spec(spec)


# --------------------------------------------------------------------------- the controller

class Controller:
    """The controller of a spec in NumPy (float32): ``controller(obs) -> torque_Nm``.

    :meth:`policy` is the bare policy: ``obs`` ``(obs_dim,)`` gives a new float32 array ``(action_dim,)`` (N·m; for
    the 1-DOF elbow take ``[0]``); ``(n, obs_dim)`` gives ``(n, action_dim)``. Anything else: ``ValueError``.
    Calling the controller is :meth:`policy` when the spec has no ``safety``; with one, it is one control period
    inside the envelope (:class:`~elbow_jax.deploy.safety.Envelope`; one ``(obs_dim,)`` observation per call, the
    envelope's state in ``envelope``, :meth:`reset` to start again) and ``fault_code`` holds its fault bits.
    After each call ``last_fault`` is True if the call faulted (non-finite observation or network output, for a
    batch in any row; with the envelope also a velocity or watchdog fault); those rows get 0 N·m.
    ``fault_count`` counts the faulty calls (rows for a batch). A single observation runs on preallocated buffers.
    """

    def __init__(self, spec: dict):
        s = validate_spec(spec)
        self.spec = s
        self.obs_dim, self.action_dim = s["obs_dim"], s["action_dim"]
        self.metadata = s["metadata"]
        self.last_fault, self.fault_count, self.fault_code = False, 0, 0
        self.envelope = None if s["safety"] is None else _safety.Envelope(
            s["safety"], s["torque_low_Nm"], s["torque_high_Nm"], self.obs_dim)
        self._mean, self._std = s["obs_mean"], s["obs_std"]
        self._x = np.zeros(self.obs_dim, _F32)
        self._layers = []
        for layer in s["layers"]:
            ln = layer["layernorm"]
            ln = None if ln is None else (ln["scale"], ln["bias"], _F32(ln["eps"]), np.zeros_like(ln["scale"]))
            self._layers.append((layer["W"], layer["b"], ln, layer["activation"], np.zeros(layer["b"].shape, _F32)))
        self._y = self._layers[-1][4]
        head = s["head"]
        self._kind = head["kind"]
        if self._kind == "argmax":
            self._n_valid, self._levels = head["n_valid"], head["levels_Nm"]
            self._y_valid = self._y[: self._n_valid]
        else:
            self._hlo, self._hhi = head["low_Nm"], head["high_Nm"]
            self._half = ((head["high_Nm"] - head["low_Nm"]) * _F32(0.5)).astype(_F32)
        self._tlo, self._thi = s["torque_low_Nm"], s["torque_high_Nm"]
        self._olo, self._ohi = s["obs_low"], s["obs_high"]
        self._t = np.zeros(self.action_dim, _F32)
        self._zero = np.zeros(self.action_dim, _F32)

    @classmethod
    def from_spec(cls, spec: dict) -> "Controller":
        return cls(spec)

    @classmethod
    def load(cls, path) -> "Controller":
        """The controller of a ``.npz`` written by :func:`spec_to_npz` (read without pickle)."""
        return cls(spec_from_npz(path))

    def _check(self, obs) -> np.ndarray:
        x = np.asarray(obs, dtype=_F32)
        if x.shape != (self.obs_dim,) and (x.ndim != 2 or x.shape[1] != self.obs_dim):
            raise ValueError(f"observation must have shape ({self.obs_dim},) or (n, {self.obs_dim}), got {x.shape}")
        return x

    def policy(self, obs) -> np.ndarray:
        """The bare policy's torque (N·m) of ``(obs_dim,)`` or ``(n, obs_dim)`` observations; stateless."""
        x = self._check(obs)
        if x.ndim == 2:
            return self._batch(x)
        t = self._one(x)
        self.fault_count += self.last_fault
        return t

    def __call__(self, obs) -> np.ndarray:
        if self.envelope is None:
            return self.policy(obs)
        x = self._check(obs)
        if x.ndim != 1:
            raise ValueError("the safety envelope is stateful: one (obs_dim,) observation per call "
                             "(Controller.policy for a batch of the bare policy)")
        t, self.fault_code = self.envelope.step(x, self._raw)
        self.last_fault = self.fault_code != 0
        self.fault_count += self.last_fault
        return t

    def reset(self) -> None:
        """Start the envelope afresh (torque 0 N·m, no history, faults cleared)."""
        self.envelope is None or self.envelope.reset()
        self.last_fault, self.fault_code = False, 0

    def _raw(self, obs: np.ndarray) -> np.ndarray:  # the envelope's policy: NaN on a network fault
        t = self._one(obs)
        return np.full(self.action_dim, np.nan, _F32) if self.last_fault else t

    def _one(self, obs: np.ndarray) -> np.ndarray:
        """The bare policy of one observation; a fault sets ``last_fault`` (the caller counts it)."""
        if not math.isfinite(obs.sum()) and not np.isfinite(obs).all():  # a finite sum implies finite entries
            return self._fault()
        h = obs
        if self._mean is not None:
            h = np.subtract(obs, self._mean, out=self._x)
            np.divide(h, self._std, out=h)
        for W, b, ln, act, buf in self._layers:
            np.dot(h, W, out=buf)
            np.add(buf, b, out=buf)
            if ln is not None:
                scale, bias, eps, mul = ln
                m = buf.mean(dtype=_F32)
                v = max(_F32(0.0), np.dot(buf, buf) / _F32(buf.size) - m * m)
                np.multiply(scale, _F32(1.0) / np.sqrt(v + eps), out=mul)
                np.subtract(buf, m, out=buf)
                np.multiply(buf, mul, out=buf)
                np.add(buf, bias, out=buf)
            if act == "relu":
                np.maximum(buf, _F32(0.0), out=buf)
            elif act == "tanh":
                np.tanh(buf, out=buf)
            h = buf
        if not math.isfinite(self._y.sum()) and not np.isfinite(self._y).all():
            return self._fault()
        t = self._t
        if self._kind == "argmax":
            t[:] = self._levels[int(np.argmax(self._y_valid))]
        elif self._kind == "tanh":
            np.tanh(self._y, out=t)
            np.add(t, _F32(1.0), out=t)
            np.multiply(t, self._half, out=t)
            np.add(t, self._hlo, out=t)
        else:
            np.minimum(np.maximum(self._y, self._hlo, out=t), self._hhi, out=t)
        np.minimum(np.maximum(t, self._tlo, out=t), self._thi, out=t)
        self.last_fault = False
        return t.copy()

    def _fault(self) -> np.ndarray:
        self.last_fault = True
        return self._zero.copy()

    def outputs(self, obs) -> np.ndarray:
        """The network outputs ``y`` (before the head) for ``(n, obs_dim)`` observations, float32 ``(n, n_outputs)``."""
        x = self._check(obs).reshape(-1, self.obs_dim)
        if self._mean is not None:
            x = (x - self._mean) / self._std
        for W, b, ln, act, _ in self._layers:
            x = x @ W + b
            if ln is not None:
                scale, bias, eps, _ = ln
                m = x.mean(axis=-1, keepdims=True, dtype=_F32)
                v = np.maximum(_F32(0.0), (x * x).mean(axis=-1, keepdims=True, dtype=_F32) - m * m)
                x = (x - m) * (scale * (_F32(1.0) / np.sqrt(v + eps))) + bias
            if act == "relu":
                x = np.maximum(x, _F32(0.0))
            elif act == "tanh":
                x = np.tanh(x)
        return x

    def _batch(self, obs: np.ndarray) -> np.ndarray:
        bad = ~np.isfinite(obs).all(axis=1)
        with np.errstate(all="ignore"):
            y = self.outputs(np.where(bad[:, None], _F32(0.0), obs))
            bad |= ~np.isfinite(y).all(axis=1)
            if self._kind == "argmax":
                t = self._levels[np.argmax(y[:, : self._n_valid], axis=1)]
            elif self._kind == "tanh":
                t = (np.tanh(y) + _F32(1.0)) * self._half + self._hlo
            else:
                t = np.minimum(np.maximum(y, self._hlo), self._hhi)
        t = np.minimum(np.maximum(t, self._tlo), self._thi).astype(_F32)
        t[bad] = 0.0
        n_bad = int(bad.sum())
        self.last_fault = n_bad > 0
        self.fault_count += n_bad
        return t

    def in_distribution(self, obs):
        """Whether ``obs`` lies within the trained ranges ``[obs_low, obs_high]`` (inclusive; NaN is outside).

        ``(obs_dim,)`` gives a bool, ``(n, obs_dim)`` a bool array ``(n,)``.
        """
        x = self._check(obs)
        inside = ((x >= self._olo) & (x <= self._ohi)).all(axis=-1)
        return bool(inside) if x.ndim == 1 else inside


__all__ = ["FORMAT", "ACTIVATIONS", "HEADS", "validate_spec", "spec_to_npz", "spec_from_npz", "Controller"]
