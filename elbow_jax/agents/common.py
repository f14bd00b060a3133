"""What every learner needs to meet the env: build it, and build its validated hyperparameters from flat names."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

ENVS = ("elbow", "arm")


def make_env(name: str, continuous: bool, max_actions: int, options: tuple = ()):
    """The env ``name`` (``"elbow"`` or ``"arm"``) in the learner's action mode.

    ``options``: static ``(keyword, value)`` pairs for the elbow's constructor (the
    observation mode, preview length, control delay: everything that changes a shape).
    """
    if name == "elbow":
        from elbow_jax.env import ElbowEnv

        return ElbowEnv(max_actions, continuous=continuous, **dict(options))
    if name == "arm":
        from elbow_jax.arm_env import ArmEnv

        return ArmEnv(arm_levels(max_actions), continuous=continuous)
    raise ValueError(f"unknown env {name!r}; choose one of {', '.join(ENVS)}")


def rollout_env(config):
    """The elbow env a learner's policy is evaluated on: its observation options, discrete levels of the config.

    :func:`elbow_jax.evaluate.rollout` applies torques, so the action mode does not matter.
    """
    return make_env("elbow", False, getattr(config, "max_actions", 11), getattr(config, "env_options", ()))


def check_env(config, cls_name: str) -> None:
    """``ValueError`` unless ``config.env`` is known and its ``env_options`` build an env."""
    if config.env not in ENVS:
        raise ValueError(f"{cls_name}.env must be one of {ENVS}, got {config.env!r}")
    options = getattr(config, "env_options", ())
    if options and config.env != "elbow":
        raise ValueError(f"{cls_name}.env_options apply to the elbow only, got {options!r}")
    try:
        dict(options)
    except (TypeError, ValueError):
        raise ValueError(f"{cls_name}.env_options must be (keyword, value) pairs, got {options!r}") from None


def arm_levels(max_actions: int) -> int:
    """Levels per joint of the arm's product action set of ``max_actions`` (a square), else the default 5."""
    import math

    n = math.isqrt(max(int(max_actions), 0))
    return n if n >= 2 and n * n == max_actions else 5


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
    else:
        levels = arm_levels(max_actions)
        flat.setdefault("n_levels", (levels, levels))
        flat["levels_per_joint"] = levels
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


# Observation box of the elbow (θ rad, θ̇ rad/s, e rad): what exported controllers call in-distribution
# and what their verification samples. It covers every state the paper scenario's learners visit.
ELBOW_OBS_LOW, ELBOW_OBS_HIGH = (-0.5, -6.0, -3.2), (3.2, 6.0, 3.2)
EXTRA_OBS_BOUND = 10.0  # for any further observation entries (rates, previews, pending actions)


def observation_box(env, env_params=None):
    """``(low, high)`` float32 arrays of the env's observation width (see ``ELBOW_OBS_LOW``)."""
    import numpy as np

    box = getattr(env, "observation_box", None)
    if box is not None:
        return tuple(np.asarray(b, np.float32) for b in box(env_params))
    n = env.obs_shape[0]
    low = np.full((n,), -EXTRA_OBS_BOUND, np.float32)
    high = np.full((n,), EXTRA_OBS_BOUND, np.float32)
    low[:3], high[:3] = ELBOW_OBS_LOW, ELBOW_OBS_HIGH
    return low, high


def spec_base(name: str, config, hparams, env, layers, head: dict) -> dict:
    """The learner-independent part of an export spec (``elbow_jax.deploy``'s format)."""
    import numpy as np

    from elbow_jax import io

    low, high = env.torque_bounds(hparams.env)
    obs_low, obs_high = observation_box(env, hparams.env)
    names = getattr(env, "obs_names", ("theta_rad", "theta_dot_rad_s", "error_rad"))
    n = env.obs_shape[0]
    return {
        "format": "elbow_jax.controller/1", "learner": name, "env": config.env,
        "obs_dim": int(n), "action_dim": int(env.action_dim),
        "obs_names": list(names)[:n] + [f"obs_{i}" for i in range(len(names), n)],
        "obs_mean": None, "obs_std": None, "layers": layers, "head": head,
        "torque_low_Nm": np.asarray(low, np.float32).reshape(-1), "torque_high_Nm": np.asarray(high, np.float32).reshape(-1),
        "obs_low": obs_low, "obs_high": obs_high,
        "metadata": {"learner_config": io.config_to_dict(config), "hparams": io.flatten_dataclass(hparams)},
    }
