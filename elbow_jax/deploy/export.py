"""Export a controller spec (:mod:`elbow_jax.deploy.runtime`) to NumPy, ONNX or C, and verify it against JAX.

- ``elbow_jax.agents.spec.mlp_layers``: the spec's ``layers`` from a flax MLP parameter tree (the learners'
  ``deploy_spec``).
- :func:`jax_policy_from_spec`: the reference, a pure ``jnp`` function ``obs (..., obs_dim) -> torque (..., action_dim)``
  (N·m) with the guard rails of the spec (fault -> 0 N·m, clamp).
- :func:`to_numpy`, :func:`to_onnx`, :func:`to_c`: write ``<out_dir>/<name>.npz | .onnx | .c + .h`` (atomically).
- :func:`elbow_jax.deploy.verify.verify`: each artefact against the reference on random observations over
  ``[obs_low, obs_high]`` (the command line runs it after every export).

Command line (reads a run folder through ``elbow_jax.agents.runs.load_run`` and the learner's ``deploy_spec``)::

    elbow-jax export RUN_DIR --format numpy|onnx|c [--which best|final] --out DIR [--verify N]

Bad input is one line on stderr and exit status 2; a failed verification is exit status 1.
"""

from __future__ import annotations

import contextlib

import json
from pathlib import Path

import jax.numpy as jnp
from jax import lax

import elbow_jax.io as io
import elbow_jax.deploy.runtime as deploy
from elbow_jax.deploy.c import c_sources

FORMATS = ("numpy", "onnx", "c")
CONTINUOUS_TOL_NM = 1e-5
TIE_REL = 1e-6


# --------------------------------------------------------------------------- building specs


# --------------------------------------------------------------------------- the JAX reference

def jax_outputs_from_spec(spec: dict):
    """The network of ``spec``, feed-forward included, as a ``jnp`` function ``obs (..., obs_dim) -> y (...,
    n_outputs)`` (no guards)."""
    s = deploy.validate_spec(spec)
    ff, n_out = s["feedforward"], s["action_dim"]
    mean, std = (None, None) if s["obs_mean"] is None else (jnp.asarray(s["obs_mean"]), jnp.asarray(s["obs_std"]))
    layers = [(jnp.asarray(la["W"]), jnp.asarray(la["b"]), la["layernorm"], la["activation"]) for la in s["layers"]]

    def outputs(obs):
        x = raw = jnp.asarray(obs, jnp.float32)
        if mean is not None:
            x = (x - mean) / std
        for W, b, ln, act in layers:
            x = x @ W + b
            if ln is not None:  # flax nn.LayerNorm (use_fast_variance)
                m = jnp.mean(x, axis=-1, keepdims=True)
                var = jnp.maximum(0.0, jnp.mean(lax.square(x), axis=-1, keepdims=True) - lax.square(m))
                x = (x - m) * (lax.rsqrt(var + ln["eps"]) * jnp.asarray(ln["scale"])) + jnp.asarray(ln["bias"])
            if act == "relu":
                x = jnp.maximum(x, 0.0)
            elif act == "tanh":
                x = jnp.tanh(x)
        if ff is None:
            return x
        y = (x if layers else jnp.zeros(raw.shape[:-1] + (n_out,), jnp.float32)) + raw @ ff["W"] + ff["b"]
        g = ff["gravity"]
        return y if g is None else y + g["mgl_Nm"] * jnp.sin(raw @ g["angle_weights"])[..., None]

    return outputs


def _all_finite(x):
    """Whether every entry of each row is finite, ``(..., 1)``: ``sum(x * 0) == 0`` (NaN for any NaN or ±inf, never an
    overflow); the same as ``all(isfinite(x))`` in 3 ONNX nodes instead of 7."""
    return jnp.sum(x * 0.0, axis=-1, keepdims=True) == 0.0


def jax_policy_from_spec(spec: dict):
    """The controller of ``spec`` as a pure ``jnp`` function ``obs (..., obs_dim) -> torque (..., action_dim)`` (N·m).

    A row whose observation or network output is not finite gives 0 N·m; the torque is clamped
    to ``[torque_low_Nm, torque_high_Nm]``. Jittable, vmappable, and what :func:`to_onnx` converts.
    """
    s = deploy.validate_spec(spec)
    outputs, head = jax_outputs_from_spec(s), s["head"]
    tlo, thi = jnp.asarray(s["torque_low_Nm"]), jnp.asarray(s["torque_high_Nm"])
    if head["kind"] == "argmax":
        levels, n_valid = jnp.asarray(head["levels_Nm"]), head["n_valid"]
    else:
        lo, hi = jnp.asarray(head["low_Nm"]), jnp.asarray(head["high_Nm"])

    def policy(obs):
        obs = jnp.asarray(obs, jnp.float32)
        ok = _all_finite(obs)
        y = outputs(jnp.where(ok, obs, 0.0))
        ok = ok & _all_finite(y)
        if head["kind"] == "argmax":
            t = jnp.take(levels, jnp.argmax(y[..., :n_valid], axis=-1), axis=0)
        elif head["kind"] == "tanh":
            t = lo + (jnp.tanh(y) + 1.0) / 2.0 * (hi - lo)
        else:
            t = jnp.minimum(jnp.maximum(y, lo), hi)
        return jnp.where(ok, jnp.minimum(jnp.maximum(t, tlo), thi), 0.0)

    return policy


# --------------------------------------------------------------------------- writers

def _out(out_dir) -> Path:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    return out_dir


def to_numpy(spec: dict, out_dir, name: str = "elbow_policy") -> Path:
    """``<out_dir>/<name>.npz`` for :meth:`elbow_jax.deploy.runtime.Controller.load`."""
    return deploy.spec_to_npz(spec, _out(out_dir) / f"{name}.npz")


def _summary(s: dict) -> dict:
    """The spec without its weights (what an ONNX file carries as metadata)."""
    keys = ("format", "learner", "env", "obs_dim", "action_dim", "obs_names", "torque_low_Nm", "torque_high_Nm",
            "obs_low", "obs_high", "metadata", "safety")
    return io.to_jsonable({k: s[k] for k in keys} | {"head": s["head"]["kind"]})


def to_onnx(spec: dict, out_dir, name: str = "elbow_policy") -> Path:
    """``<out_dir>/<name>.onnx``: input ``obs`` float32 ``(batch, obs_dim)``, output ``tau_Nm`` ``(batch, action_dim)``.

    Converts :func:`jax_policy_from_spec` with ``jax2onnx`` (head, guards and clamp inside the graph);
    the spec without weights is in the model's ``metadata_props["elbow_jax.controller"]`` (JSON), its ``safety``
    included. The safety envelope is stateful and stays outside the graph (an ONNX Runtime session keeps no state
    between runs, so the caller would thread it in and out anyway): wrap the session in
    :class:`elbow_jax.deploy.safety.EnvelopedPolicy` (:func:`elbow_jax.deploy.verify.onnx_controller` does).
    """
    try:
        import jax2onnx
    except ImportError:
        raise RuntimeError("ONNX export needs jax2onnx: pip install -e '.[deploy]'") from None
    s = deploy.validate_spec(spec)
    with _jax_namespaces_restored():
        model = jax2onnx.to_onnx(jax_policy_from_spec(s), inputs=[("B", s["obs_dim"])], model_name=name,
                                 input_names=["obs"], output_names=["tau_Nm"])
    prop = model.metadata_props.add()
    prop.key, prop.value = "elbow_jax.controller", json.dumps(_summary(s))
    return io.write_bytes_atomic(_out(out_dir) / f"{name}.onnx", model.SerializeToString())


@contextlib.contextmanager
def _jax_namespaces_restored():
    """Undo what jax2onnx's conversion leaves patched in jax's namespaces.

    jax2onnx 0.17 monkey-patches functions such as ``jnp.cumsum`` while it traces and leaves
    some in place afterwards (its ``cumsum`` then refuses a positional axis), which breaks
    ordinary JAX code run later in the same process.
    """
    import jax
    import jax.numpy as jnp

    spaces = [jnp, jax.lax, jax.nn, jax.numpy.linalg]
    saved = [dict(vars(m)) for m in spaces]
    try:
        yield
    finally:
        for module, before in zip(spaces, saved):
            for key, value in before.items():
                if vars(module).get(key) is not value:
                    setattr(module, key, value)


def to_c(spec: dict, out_dir, name: str = "elbow_policy") -> tuple[Path, Path]:
    """``(<out_dir>/<name>.c, <out_dir>/<name>.h)``, see :mod:`elbow_jax.deploy.c`."""
    c_text, h_text = c_sources(spec, name)
    out_dir = _out(out_dir)
    return io.write_text_atomic(out_dir / f"{name}.c", c_text), io.write_text_atomic(out_dir / f"{name}.h", h_text)


def export(spec: dict, fmt: str, out_dir, name: str = "elbow_policy") -> list[Path]:
    """Write ``spec`` in format ``fmt`` (one of :data:`FORMATS`); the files written."""
    if fmt not in FORMATS:
        raise ValueError(f"unknown format {fmt!r}, expected one of {FORMATS}")
    out = {"numpy": to_numpy, "onnx": to_onnx, "c": to_c}[fmt](spec, out_dir, name)
    return list(out) if isinstance(out, tuple) else [out]


# --------------------------------------------------------------------------- command line


