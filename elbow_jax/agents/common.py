"""What every learner needs to meet the env: build it, and build its validated hyperparameters from flat names."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

ENVS = ("elbow", "arm")


def make_env(name: str, continuous: bool, max_actions: int):
    """The env ``name`` (``"elbow"`` or ``"arm"``) in the learner's action mode."""
    if name == "elbow":
        from elbow_jax.env import ElbowEnv

        return ElbowEnv(max_actions, continuous=continuous)
    if name == "arm":
        from elbow_jax.arm_env import ArmEnv

        return ArmEnv.for_learner(max_actions, continuous=continuous)
    raise ValueError(f"unknown env {name!r}; choose one of {', '.join(ENVS)}")


def env_params(name: str, max_actions: int, horizon: int, flat: dict):
    """Validated env params from flat field names (``theta_desired`` sets a constant elbow target)."""
    if name == "arm":
        from elbow_jax.arm_env import ArmEnvParams as cls
    else:
        from elbow_jax.env import EnvParams as cls
        from elbow_jax.references import Constant

        if "theta_desired" in flat:
            flat["reference"] = Constant(flat.pop("theta_desired"))
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(flat) - fields)
    if unknown:
        raise ValueError(f"unknown hyperparameter(s): {', '.join(unknown)}")
    if name == "elbow":
        flat.setdefault("n_actions", max_actions)
        flat["max_actions"] = max_actions
    return cls(**flat, max_steps_in_episode=horizon).validate()


def split_agent_fields(flat: dict, names) -> tuple[dict, dict]:
    """``(agent, rest)``: the entries of ``flat`` named in ``names`` and the others."""
    agent = {k: v for k, v in flat.items() if k in names}
    return agent, {k: v for k, v in flat.items() if k not in names}


def check_ranges(obj: Any, checks: dict, cls_name: str) -> None:
    """``ValueError`` naming the first field of ``obj`` whose values fail its check (or are not finite)."""
    for name, ok in checks.items():
        v = np.asarray(getattr(obj, name), dtype=np.float64)
        if not np.all(np.isfinite(v)) or not np.all(ok(v)):
            raise ValueError(f"{cls_name}.{name} is out of range: {getattr(obj, name)!r}")


def check_positive_ints(config, names, cls_name: str) -> None:
    """``ValueError`` naming the first of ``names`` that is not a positive int."""
    for name in names:
        value = getattr(config, name)
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ValueError(f"{cls_name}.{name} must be a positive integer, got {value!r}")


def check_hidden(hidden, cls_name: str, field: str = "hidden") -> None:
    if not hidden or any(not isinstance(h, int) or h < 1 for h in hidden):
        raise ValueError(f"{cls_name}.{field} must be positive integers, got {hidden!r}")
