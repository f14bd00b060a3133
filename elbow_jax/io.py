"""Run folders: writing and reading ``config.json``, ``metrics.json``, ``history.csv``, params, checkpoints.

A run folder written by ``train.py`` holds:

- ``config.json``: ``{"format": RUN_FORMAT, "status": "running"|"complete", "args": the resolved
  flags, "learner": its registry name, "learner_config": its Config fields, "hparams": HParams
  flattened to dotted keys, "seed", "versions", "command", "timings"}``. Folders from before the
  learner registry have ``"dqn_config"`` instead of the two learner keys and load as ``dqn``;
- ``checkpoint.msgpack``: the ``TrainState``, the number of episodes done and the history so far
  (flax msgpack), rewritten after every chunk of episodes;
- ``params.msgpack`` and ``params_best.msgpack``: the final and the best-evaluated policy
  parameters (the learner's ``params_to_save`` pytree, flax msgpack); :func:`elbow_jax.agents.runs.load_run`
  and :func:`~elbow_jax.agents.runs.load_policy` read them through the registry (``which="best"`` by default);
- ``history.csv`` (one row per episode), ``metrics.json`` (strict JSON: ``null`` where a metric is
  undefined, such as the settling time of an episode that never settles) and the figures.

Every file is written to a temporary name in the same folder and renamed, so an
interrupted write leaves the previous version (or nothing), never half a file.
Flattening: a dataclass becomes dotted keys (``env.physics.inertia``) plus a
``<path>._type`` key naming its class, so any reference type round-trips.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import importlib
import io as _stdio
import json
import os
import tempfile
from importlib import metadata
from pathlib import Path

import numpy as np

RUN_FORMAT = "elbow_jax.run/1"
CHECKPOINT_FORMAT = "elbow_jax.checkpoint/1"
CONFIG_FILE, METRICS_FILE, HISTORY_FILE = "config.json", "metrics.json", "history.csv"
PARAMS_FILE, BEST_PARAMS_FILE, CHECKPOINT_FILE = "params.msgpack", "params_best.msgpack", "checkpoint.msgpack"
HISTORY_KEYS = ("episode_return", "loss", "epsilon", "mste", "eval_mste", "eval_return")  # first CSV columns
_TYPE = "_type"


# --------------------------------------------------------------------------- atomic writes

def write_bytes_atomic(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; result files are ordinary readable files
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


def write_text_atomic(path, text: str) -> Path:
    return write_bytes_atomic(path, text.encode("utf-8"))


def write_json_atomic(path, obj) -> Path:
    """Strict JSON (NaN and infinities become ``null``), written atomically."""
    return write_text_atomic(path, json.dumps(_finite_or_none(to_jsonable(obj)), indent=2, allow_nan=False) + "\n")


def _finite_or_none(obj):
    if isinstance(obj, dict):
        return {k: _finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_finite_or_none(v) for v in obj]
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def to_jsonable(obj):
    """``obj`` with numpy/jax scalars and arrays turned into Python numbers and lists."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, (str, bool, int, float)) or obj is None:
        return obj
    arr = np.asarray(obj)
    return arr.item() if arr.ndim == 0 else arr.tolist()


# --------------------------------------------------------------------------- dataclass flattening

def flatten_dataclass(obj, prefix: str = "") -> dict:
    """A (flax struct) dataclass as ``{dotted.name: scalar}`` plus ``<path>._type`` class names."""
    out = {f"{prefix}{_TYPE}": f"{type(obj).__module__}.{type(obj).__qualname__}"}
    for field in dataclasses.fields(obj):
        value = getattr(obj, field.name)
        if dataclasses.is_dataclass(value):
            out.update(flatten_dataclass(value, f"{prefix}{field.name}."))
        else:
            out[f"{prefix}{field.name}"] = to_jsonable(value)
    return out


def _import_class(name: str):
    module, _, qualname = name.rpartition(".")
    if not module.startswith("elbow_jax"):
        raise ValueError(f"refusing to build class {name!r} outside elbow_jax")
    return getattr(importlib.import_module(module), qualname)


def unflatten_dataclass(flat: dict, prefix: str = ""):
    """Inverse of :func:`flatten_dataclass` (lists become numpy arrays)."""
    cls = _import_class(flat[f"{prefix}{_TYPE}"])
    kwargs = {}
    for field in dataclasses.fields(cls):
        key = f"{prefix}{field.name}"
        if f"{key}.{_TYPE}" in flat:
            kwargs[field.name] = unflatten_dataclass(flat, f"{key}.")
        elif key in flat:
            value = flat[key]
            kwargs[field.name] = np.asarray(value) if isinstance(value, list) else value
    return cls(**kwargs)


def config_to_dict(config) -> dict:
    """A learner's frozen ``Config`` as JSON-able fields."""
    return {f.name: to_jsonable(getattr(config, f.name)) for f in dataclasses.fields(config)}


dqn_config_to_dict = config_to_dict  # the names before the learner registry


def learner_of(record: dict) -> str:
    """The registry name of the learner of a ``config.json`` record (``dqn`` for old folders)."""
    return str(record.get("learner", "dqn"))


def _learner_config(record: dict) -> dict:
    return record["learner_config"] if "learner_config" in record else record["dqn_config"]


def fingerprint(record: dict) -> str:
    """SHA-256 (16 hex digits) of what fixes a run's result: learner, its config, hparams, seed."""
    names = ("learner", "learner_config", "hparams", "seed") if "learner" in record else ("dqn_config", "hparams", "seed")
    key = {k: record.get(k) for k in names}
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]


def package_versions() -> dict:
    out = {}
    for name in ("elbow-jax", "jax", "jaxlib", "flax", "optax", "numpy", "matplotlib"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    import platform
    import sys

    out["python"] = sys.version.split()[0]
    out["platform"] = platform.platform()
    return out


# --------------------------------------------------------------------------- config.json

def config_record(config, hparams, seed: int, args: dict | None = None, learner: str = "dqn", **extra) -> dict:
    """The ``config.json`` content of a run (everything that defines it, resolved)."""
    record = {"format": RUN_FORMAT, "args": dict(args or {}), "learner": learner,
              "learner_config": config_to_dict(config), "hparams": flatten_dataclass(hparams), "seed": int(seed)}
    record["fingerprint"] = fingerprint(record)
    record.update(extra)
    return record


def read_config(run_dir) -> dict:
    """The parsed ``config.json`` of ``run_dir``; ``ValueError`` if missing or not a run folder."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ValueError(f"run folder {str(run_dir)!r} does not exist")
    path = run_dir / CONFIG_FILE
    if not path.is_file():
        raise ValueError(f"{str(run_dir)!r} is not an elbow_jax run folder (no {CONFIG_FILE})")
    try:
        record = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{str(path)!r} is not valid JSON: {exc}") from None
    if not isinstance(record, dict) or record.get("format") != RUN_FORMAT:
        raise ValueError(f"{str(path)!r} is not an elbow_jax run config (format != {RUN_FORMAT!r})")
    for key in ("hparams", "seed"):
        if key not in record:
            raise ValueError(f"{str(path)!r} lacks {key!r}")
    if "learner_config" not in record and "dqn_config" not in record:
        raise ValueError(f"{str(path)!r} lacks 'learner_config'")
    return record


def _upgrade_hparams(flat: dict) -> dict:
    """Class paths of folders written before the registry (``elbow_jax.dqn`` moved to ``elbow_jax.agents.dqn``)."""
    return {k: (v.replace("elbow_jax.dqn.", "elbow_jax.agents.dqn.") if k.endswith(_TYPE) and isinstance(v, str)
                else v) for k, v in flat.items()}


# --------------------------------------------------------------------------- params, checkpoints

def save_params(path, params_tree) -> Path:
    """Write a flax parameter pytree with ``flax.serialization`` (msgpack)."""
    from flax import serialization

    return write_bytes_atomic(path, serialization.to_bytes(params_tree))


def load_params(path):
    """The flax parameter pytree (nested dicts of numpy arrays) from :func:`save_params`."""
    from flax import serialization

    return serialization.msgpack_restore(Path(path).read_bytes())


def save_checkpoint(path, state, episodes_done: int, history: dict, fingerprint_: str,
                    train_time_s: float = 0.0) -> Path:
    """Write the training state after ``episodes_done`` episodes, with the history so far."""
    import jax
    from flax import serialization

    payload = {
        "format": CHECKPOINT_FORMAT, "fingerprint": fingerprint_, "episodes_done": int(episodes_done),
        "train_time_s": float(train_time_s),
        "state": serialization.to_state_dict(jax.device_get(state)),
        "history": {k: np.asarray(v) for k, v in history.items()},
    }
    return write_bytes_atomic(path, serialization.msgpack_serialize(payload))


def _read_checkpoint(path: Path, fingerprint_: str | None) -> dict:
    """The decoded checkpoint payload, checked; ``ValueError`` if corrupt, foreign or from another config."""
    from flax import serialization

    try:
        payload = serialization.msgpack_restore(path.read_bytes())
    except Exception as exc:  # msgpack raises several types on corrupt input
        raise ValueError(f"checkpoint {str(path)!r} is unreadable: {exc}") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{str(path)!r} is not an elbow_jax checkpoint")
    if fingerprint_ is not None and payload.get("fingerprint") != fingerprint_:
        raise ValueError(f"checkpoint {str(path)!r} was written by another config")
    return payload


def checkpoint_header(path, fingerprint_: str | None = None) -> dict:
    """``{"episodes_done", "train_time_s"}`` of a checkpoint, checked; ``ValueError`` if foreign or corrupt."""
    payload = _read_checkpoint(Path(path), fingerprint_)
    return {"episodes_done": int(payload["episodes_done"]), "train_time_s": float(payload.get("train_time_s", 0.0))}


def load_checkpoint(path, template, fingerprint_: str | None = None):
    """``(state, episodes_done, history, train_time_s)`` from :func:`save_checkpoint`.

    ``template`` is a ``TrainState`` of the right structure (e.g. ``init(key, hparams)``).
    ``ValueError`` if the file is missing, corrupt, or from another config.
    """
    from flax import serialization

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"no checkpoint {str(path)!r}")
    payload = _read_checkpoint(path, fingerprint_)
    try:
        state = serialization.from_state_dict(template, payload["state"])
    except (KeyError, ValueError, TypeError) as exc:
        raise ValueError(f"checkpoint {str(path)!r} does not match the config: {exc}") from None
    import jax

    shapes_ok = jax.tree.all(jax.tree.map(lambda a, b: np.shape(a) == np.shape(b), template, state))
    if not shapes_ok:
        raise ValueError(f"checkpoint {str(path)!r} does not match the config (array shapes differ)")
    history = {k: np.asarray(v) for k, v in payload["history"].items()}
    return state, int(payload["episodes_done"]), history, float(payload.get("train_time_s", 0.0))


# --------------------------------------------------------------------------- history.csv

def write_history_csv(path, history: dict) -> Path:
    """One row per episode: ``episode`` (0-based) then the history arrays."""
    keys = [k for k in HISTORY_KEYS if k in history] + sorted(set(history) - set(HISTORY_KEYS))
    n = len(np.asarray(history[keys[0]])) if keys else 0
    buf = _stdio.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["episode", *keys])
    cols = [np.asarray(history[k], dtype=np.float64) for k in keys]
    for i in range(n):
        writer.writerow([i, *(repr(float(c[i])) for c in cols)])
    return write_text_atomic(path, buf.getvalue())


def read_history_csv(path) -> dict:
    """The per-episode arrays of :func:`write_history_csv` (float64; ``episode`` int)."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    header, body = rows[0], rows[1:]
    out = {name: np.array([float(r[i]) for r in body]) for i, name in enumerate(header)}
    out["episode"] = out["episode"].astype(int)
    return out


__all__ = [
    "RUN_FORMAT", "CONFIG_FILE", "METRICS_FILE", "HISTORY_FILE", "PARAMS_FILE", "CHECKPOINT_FILE",
    "write_bytes_atomic", "write_text_atomic", "write_json_atomic", "to_jsonable", "flatten_dataclass",
    "unflatten_dataclass", "config_to_dict", "dqn_config_to_dict",
    "learner_of", "fingerprint", "package_versions", "BEST_PARAMS_FILE",
    "config_record", "read_config", "save_params", "load_params", "save_checkpoint",
    "checkpoint_header", "load_checkpoint", "write_history_csv", "read_history_csv",
]
