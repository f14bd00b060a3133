"""What every learner needs to meet the env: build it, and build its validated hyperparameters from flat names."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

ENVS = ("elbow", "arm", "patient", "muscle_pose")


def make_env(name: str, continuous: bool, max_actions: int, options: tuple = ()):
    """The env ``name`` (``"elbow"``, ``"arm"``, ``"patient"``, the muscle-driven patient in an exoskeleton,
    :class:`~elbow_jax.env.human_exo.HumanExoEnv`, or ``"muscle_pose"``, MyoSuite's elbow pose task on six muscle
    excitations, :class:`~elbow_jax.env.muscle_pose.MusclePoseEnv`, continuous only) in the learner's action mode.

    ``options``: static ``(keyword, value)`` pairs for the elbow's constructor (the
    observation mode, preview length, control delay: everything that changes a shape). A named residual
    (``("residual", "pid")``) gets its base controller from :mod:`elbow_jax.controllers.residual`.
    """
    if name == "elbow":
        from elbow_jax.controllers.residual import env_kwargs
        from elbow_jax.env import ElbowEnv

        return ElbowEnv(max_actions, continuous=continuous, **env_kwargs(dict(options)))
    if name == "arm":
        from elbow_jax.arm.env import ArmEnv

        return ArmEnv(arm_levels(max_actions), continuous=continuous)
    if name == "patient":
        from elbow_jax.env.human_exo import HumanExoEnv

        return HumanExoEnv(max_actions, continuous=continuous)
    if name == "muscle_pose":
        from elbow_jax.env.muscle_pose import MusclePoseEnv

        return MusclePoseEnv(max_actions, continuous=continuous)
    raise ValueError(f"unknown env {name!r}; choose one of {', '.join(ENVS)}")


def rollout_env(config):
    """The elbow env a learner's policy is evaluated on: its observation options, discrete levels of the config.

    :func:`elbow_jax.env.evaluate.rollout` applies torques, so the action mode does not matter.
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
        from elbow_jax.arm.env import ArmEnvParams as cls
    elif name == "patient":
        from elbow_jax.env.human_exo import HumanExoParams as cls
    elif name == "muscle_pose":
        from elbow_jax.env.muscle_pose import MusclePoseEnv, MusclePoseParams as cls

        flat.setdefault("muscles", MusclePoseEnv().default_params.muscles)
    else:
        from elbow_jax.env import EnvParams as cls
        from elbow_jax.env.references import Constant

        if "theta_desired" in flat:
            flat["reference"] = Constant(flat.pop("theta_desired"))
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(flat) - fields)
    if unknown:
        raise ValueError(f"unknown hyperparameter(s): {', '.join(unknown)}")
    if name in ("elbow", "patient"):
        flat.setdefault("n_actions", max_actions)
        flat["max_actions"] = max_actions
    elif name == "arm":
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


def check_eval_episodes(config, cls_name: str) -> None:
    """``ValueError`` unless ``config.eval_episodes`` (where it has one) is an int >= 0 (0: the env decides)."""
    v = getattr(config, "eval_episodes", 0)
    if not isinstance(v, int) or isinstance(v, bool) or v < 0:
        raise ValueError(f"{cls_name}.eval_episodes must be an integer >= 0, got {v!r}")


def check_config(config, positive_ints, replay: bool = False) -> None:
    """The checks every learner's ``Config`` shares, named after its class: ``positive_ints`` are positive ints,
    ``env``/``env_options`` build an env (:func:`check_env`), ``hidden`` (and ``activation`` where it has one)
    are valid, and with ``replay`` the first gradient step waits for a full minibatch."""
    from elbow_jax.agents.networks import ACTIVATIONS

    name = type(config).__name__
    check_positive_ints(config, positive_ints, name)
    check_eval_episodes(config, name)
    check_env(config, name)
    if replay and config.learning_starts < config.batch_size:
        raise ValueError(f"{name}.learning_starts must be >= batch_size ({config.batch_size}), "
                         f"got {config.learning_starts}")
    if hasattr(config, "activation") and config.activation not in ACTIVATIONS:
        raise ValueError(f"{name}.activation must be one of {tuple(ACTIVATIONS)}, got {config.activation!r}")
    check_hidden(config.hidden, name)


def check_hidden(hidden, cls_name: str, field: str = "hidden") -> None:
    if not hidden or any(not isinstance(h, int) or h < 1 for h in hidden):
        raise ValueError(f"{cls_name}.{field} must be positive integers, got {hidden!r}")


# Envs whose ``step_env`` never terminates (its ``terminated`` is a constant False): an episode ends by
# truncation only. Exact types: a subclass may terminate.
NEVER_TERMINATE = {("elbow_jax.env.elbow", "ElbowEnv"), ("elbow_jax.arm.env", "ArmEnv"),
                   ("elbow_jax.env.human_exo", "HumanExoEnv")}


def warm_up_step(env):
    """The step :func:`stagger` plays: ``env.step_env`` (no auto-reset) where the env never terminates, since
    the warm-up ends before any episode is truncated; else ``env.step``. Same values, and the warm-up
    compiles without the reset draw (a third of APG's rehabilitation ``init`` program)."""
    kind = (type(env).__module__, type(env).__name__)
    return env.step_env if kind in NEVER_TERMINATE else (lambda *a: env.step(*a)[:5])


def stagger(env, obs, env_state, env_params, action, key, horizon: int):
    """Envs spread over the episode's phases: env ``i`` of ``n`` plays ``action`` (one per env, not learned
    from) for ``i · max_steps_in_episode // n`` steps, so a many-env learner's rollouts do not all see the
    same slice of the episode. ``horizon`` (static) bounds the warm-up scan at ``horizon - 1`` steps.

    Env ``i`` is kept only while its step counter is below ``i · M // n < M`` (``M`` the horizon), so no kept
    step reaches truncation and the auto-reset never fires: :func:`warm_up_step` leaves it out."""
    import jax
    import jax.numpy as jnp

    n_envs = action.shape[0]
    lead = (jnp.arange(n_envs) * jnp.asarray(env_params.max_steps_in_episode)) // n_envs
    step = warm_up_step(env)

    def warm(carry, xs):
        t, keys = xs
        o, s = carry
        o2, s2, *_ = jax.vmap(step, in_axes=(0, 0, 0, None))(keys, s, action, env_params)
        pick = lambda new, old: jnp.where((t < lead).reshape((-1,) + (1,) * (new.ndim - 1)), new, old)
        return (pick(o2, o), jax.tree.map(pick, s2, s)), None

    (obs, env_state), _ = jax.lax.scan(warm, (obs, env_state),
                                       (jnp.arange(horizon - 1), jax.random.split(key, (horizon - 1, n_envs))))
    return obs, env_state
