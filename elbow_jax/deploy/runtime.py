"""A trained policy as a NumPy controller: :class:`Controller` of a spec (:mod:`elbow_jax.deploy.spec_io`).

This module imports only NumPy, the standard library and its two siblings :mod:`elbow_jax.deploy.spec_io` (the
spec's format, :func:`validate_spec`, the ``.npz`` file; re-exported here) and :mod:`elbow_jax.deploy.safety` (the
envelope), so ``runtime.py``, ``spec_io.py`` and ``safety.py`` can be copied alone onto the computer that runs the
control loop (``from runtime import Controller``).

The controller computes what the spec says, in float32: ``x = (obs - obs_mean) / obs_std``, the layers, plus the
``feedforward`` of the raw observation, then the head and the clamp to ``[torque_low_Nm, torque_high_Nm]``; a
non-finite observation or output gives 0 N·m (a *fault*). With ``safety`` the envelope follows.
"""

from __future__ import annotations

import math

import numpy as np

try:
    import elbow_jax.deploy.safety as _safety
    from elbow_jax.deploy.spec_io import ACTIVATIONS, FORMAT, HEADS, spec_from_npz, spec_to_npz, validate_spec
except ImportError:  # runtime.py, spec_io.py and safety.py copied alone
    import safety as _safety
    from spec_io import ACTIVATIONS, FORMAT, HEADS, spec_from_npz, spec_to_npz, validate_spec

_F32 = np.float32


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
        self._y = self._layers[-1][4] if self._layers else np.zeros(self.action_dim, _F32)
        ff = s["feedforward"]
        grav = None if ff is None or ff["gravity"] is None else (ff["gravity"]["angle_weights"], ff["gravity"]["mgl_Nm"])
        self._ff = None if ff is None else (ff["W"], ff["b"], grav, np.zeros(self.action_dim, _F32))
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
        if self._ff is not None:
            self._add_feedforward(obs)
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

    def _add_feedforward(self, obs: np.ndarray) -> None:
        """``y += obs @ W``, ``+ b``, ``+ mgl · sin(obs @ angle_weights)`` in place (``y`` = 0 without layers)."""
        W, b, grav, buf = self._ff
        y = self._y
        if not self._layers:
            y.fill(0.0)
        np.add(y, np.dot(obs, W, out=buf), out=y)
        np.add(y, b, out=y)
        if grav is not None:
            np.multiply(grav[1], np.sin(np.dot(obs, grav[0])), out=buf)
            np.add(y, buf, out=y)

    def _fault(self) -> np.ndarray:
        self.last_fault = True
        return self._zero.copy()

    def outputs(self, obs) -> np.ndarray:
        """The network outputs ``y`` (feed-forward included, before the head) for ``(n, obs_dim)`` observations,
        float32 ``(n, n_outputs)``."""
        x = raw = self._check(obs).reshape(-1, self.obs_dim)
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
        if self._ff is None:
            return x
        W, b, grav, _ = self._ff
        y = (x if self._layers else np.zeros((len(raw), self.action_dim), _F32)) + raw @ W + b
        return y if grav is None else y + grav[1] * np.sin(raw @ grav[0])[:, None]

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
