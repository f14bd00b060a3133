"""Run folders through the learner registry: a run's ``Config`` and ``HParams``, its saved parameters, and its
greedy policy bound to the env it was trained on (:func:`load_policy`).

:mod:`elbow_jax.io` reads and writes the files; this module knows which learner made them.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import NamedTuple

import elbow_jax.agents as agents
from elbow_jax.agents.common import rollout_env
from elbow_jax.io import (BEST_PARAMS_FILE, PARAMS_FILE, _learner_config, _upgrade_hparams, fingerprint, learner_of,
                          load_params, read_config, unflatten_dataclass)


def config_from_dict(d: dict, learner: str = "dqn"):
    """The ``Config`` of ``learner`` from :func:`config_to_dict` fields (tuples restored, unknown keys dropped)."""
    cls = agents.get(learner).Config
    tupled = lambda v: tuple(tupled(x) for x in v) if isinstance(v, list) else v
    return cls(**{f.name: tupled(d[f.name]) for f in dataclasses.fields(cls) if f.name in d})


def dqn_config_from_dict(d: dict):
    return config_from_dict(d, "dqn")


def config_objects(record: dict):
    """``(Config, HParams)`` of the record's learner, rebuilt from a ``config.json`` record."""
    learner = learner_of(record)
    try:
        agent = agents.get(learner)
    except ValueError as exc:
        raise ValueError(f"the run's learner: {exc}") from None
    try:
        config = config_from_dict(_learner_config(record), learner).validate()
        hparams = unflatten_dataclass(_upgrade_hparams(record["hparams"]))
    except (KeyError, TypeError, ImportError, AttributeError) as exc:
        raise ValueError(f"cannot rebuild the run's config: {exc}") from None
    if not isinstance(hparams, agent.HParams):
        raise ValueError(f"hparams of the run are a {type(hparams).__name__}, not {learner}'s HParams")
    hparams.env.validate()
    return config, hparams


class Run(NamedTuple):
    """A loaded run folder: ``agent`` (registry entry), ``config``, ``hparams``, policy ``params`` (pytree),
    ``which`` params were loaded (``"best"`` or ``"final"``), the ``record`` (config.json) and its ``fingerprint``."""

    agent: object
    config: object
    hparams: object
    params: object
    which: str
    record: dict
    fingerprint: str


def load_run(run_dir, which: str = "best") -> Run:
    """The run folder's learner, config and saved policy parameters, through the registry.

    ``which="best"`` reads ``params_best.msgpack``; a folder written before best
    tracking has none and gives its final parameters (``Run.which == "final"``).
    ``ValueError`` (one line) if the folder is missing, foreign or unfinished.
    """
    if which not in ("best", "final"):
        raise ValueError(f"which must be 'best' or 'final', got {which!r}")
    run_dir = Path(run_dir)
    record = read_config(run_dir)
    config, hparams = config_objects(record)
    path, loaded = run_dir / (BEST_PARAMS_FILE if which == "best" else PARAMS_FILE), which
    if which == "best" and not path.is_file() and (run_dir / PARAMS_FILE).is_file() and "learner" not in record:
        path, loaded = run_dir / PARAMS_FILE, "final"
    if not path.is_file():
        raise ValueError(f"run folder {str(run_dir)!r} has no {path.name} (unfinished run? resume it)")
    try:
        params = load_params(path)
    except Exception as exc:  # msgpack raises several types on corrupt input
        raise ValueError(f"{str(path)!r} is unreadable: {exc}") from None
    return Run(agents.get(learner_of(record)), config, hparams, params, loaded, record,
               record.get("fingerprint") or fingerprint(record))


def load_policy(run_dir, which: str = "best"):
    """``(policy, env_params)``: the greedy (jittable) policy of a run folder, bound to the env it was trained on
    (``policy.env``: its observation options), and the MDP it was trained on.

    So ``evaluate.evaluate(*load_policy(run))`` works for any run, whatever its observation.
    """
    run = load_run(run_dir, which)
    policy = run.agent.policy_from_saved(run.params, run.config)
    return policy._replace(env=rollout_env(run.config) if run.config.env == "elbow" else None), run.hparams.env
