"""The grid: a learner's sweepable settings, their Cartesian product times seeds, and each run's ``HParams``.

A sweep varies the learner's *traced* hyperparameters: every scalar field of
its ``HParams`` and of its env params (:func:`settings`), each given as a list
of values. Static ``Config`` fields fix the compiled shapes and take one value.
Run ``i`` is grid point ``i // seeds`` with seed ``i % seeds``; the last
setting varies fastest. :class:`SweepSpec` is everything that fixes a sweep's
results (learner, grid, seeds, config, chunk).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import itertools
import json
from typing import Any, Mapping, Sequence

import jax
import numpy as np

import elbow_jax.agents as agents
from elbow_jax.agents.runs import config_from_dict
from elbow_jax.io import config_to_dict
from elbow_jax.env.references import Constant

DEFAULT_LEARNER = "dqn"

#: Grid order of the settings the first sweeps knew (kept so old folders keep their run order);
#: a learner's other traced fields follow in ``HParams`` order, then the env's.
_ORDER = ("alpha", "beta", "n_actions", "lr", "gamma", "torque_max", "theta_desired", "eps_decay", "double_dqn")

#: Env fields that are fixed by the learner's static ``Config`` (horizon, network width) or not numbers.
_ENV_FIXED = ("max_steps_in_episode", "max_actions", "integrator")


def _scalar_type(value) -> type | None:
    """bool / int / float for a scalar hyperparameter value; None for anything else (pytrees, arrays)."""
    if value is None or dataclasses.is_dataclass(value):
        return None
    arr = np.asarray(value)
    if arr.ndim != 0:
        return None
    return {"b": bool, "i": int, "u": int, "f": float}.get(arr.dtype.kind)


def _base_config(learner: str, config=None):
    agent = agents.get(learner)
    return agent.config() if config is None else config


@functools.lru_cache(maxsize=32)
def _settings(learner: str, config) -> tuple[tuple[str, type, Any, str], ...]:
    """``(name, type, default, "agent"|"env")`` of every traced scalar the sweep can vary, in grid order."""
    agent = agents.get(learner)
    hp = agent.make_hparams(config)
    found: dict[str, tuple[type, Any, str]] = {}
    for f in dataclasses.fields(hp):
        kind = _scalar_type(getattr(hp, f.name)) if f.name != "env" else None
        if kind is not None:
            found[f.name] = (kind, kind(np.asarray(getattr(hp, f.name)).item()), "agent")
    env = hp.env
    for f in dataclasses.fields(env):
        if f.name in _ENV_FIXED or f.name in found or (f.name == "n_actions" and not agent.DISCRETE):
            continue
        kind = _scalar_type(getattr(env, f.name))
        if kind is not None:
            found[f.name] = (kind, kind(np.asarray(getattr(env, f.name)).item()), "env")
    if isinstance(getattr(env, "reference", None), Constant):
        found["theta_desired"] = (float, float(np.asarray(env.reference.theta)), "env")
    names = [n for n in _ORDER if n in found]
    names += [n for n, v in found.items() if v[2] == "agent" and n not in names]
    names += [n for n in found if n not in names]
    return tuple((n, *found[n]) for n in names)


def settings(learner: str = DEFAULT_LEARNER, config=None) -> dict[str, type]:
    """The vmappable settings a sweep of ``learner`` can vary: name -> value type, in grid order.

    Every scalar (bool/int/float) field of the learner's ``HParams`` and of its
    env params (``alpha``, ``beta``, ``n_actions`` for discrete learners,
    ``torque_max``, ``dt``, ...), plus ``theta_desired`` (a constant reference).
    Static ``Config`` fields are not settings: they fix the compiled shapes.
    """
    return {n: t for n, t, _, _ in _settings(learner, _base_config(learner, config))}


def default_settings(learner: str = DEFAULT_LEARNER, config=None) -> dict:
    """Each setting's value when a sweep does not vary it (``make_hparams(config)``'s values)."""
    return {n: d for n, _, d, _ in _settings(learner, _base_config(learner, config))}

#: The DQN's settings (the default learner): name -> value type. Order fixes the grid order.
SETTINGS: dict[str, type] = settings()


def full_grid(grid: Mapping[str, Sequence], learner: str = DEFAULT_LEARNER, config=None) -> dict[str, tuple]:
    """``grid`` with every setting of :func:`settings` (defaults for the missing), values typed, in order.

    Raises ``ValueError`` for an unknown setting, an empty list or a repeated value.
    """
    known = settings(learner, config)
    unknown = sorted(set(grid) - set(known))
    if unknown:
        raise ValueError(f"unknown sweep setting(s) for {learner}: {', '.join(unknown)}")
    defaults = default_settings(learner, config)
    out = {}
    for name, kind in known.items():
        values = tuple(kind(v) for v in grid.get(name, (defaults[name],)))
        if not values:
            raise ValueError(f"{name}: empty list of values")
        if len(set(values)) != len(values):
            raise ValueError(f"{name}: repeated value in {list(values)}")
        out[name] = values
    return out


def grid_points(grid: Mapping[str, Sequence], learner: str = DEFAULT_LEARNER, config=None) -> list[dict]:
    """The Cartesian product of :func:`full_grid` as dicts, the last setting varying fastest."""
    full = full_grid(grid, learner, config)
    return [dict(zip(full, combo)) for combo in itertools.product(*full.values())]


def expand_grid(grid: Mapping[str, Sequence], seeds: int, learner: str = DEFAULT_LEARNER,
                config=None) -> list[dict]:
    """Every run of the sweep: ``{"run", "point", "seed", **settings}``; run = point · seeds + seed."""
    if seeds < 1:
        raise ValueError(f"seeds must be >= 1, got {seeds}")
    return [{"run": p * seeds + s, "point": p, "seed": s, **point}
            for p, point in enumerate(grid_points(grid, learner, config)) for s in range(seeds)]


def varied_settings(grid: Mapping[str, Sequence], learner: str = DEFAULT_LEARNER, config=None) -> list[str]:
    """Settings with more than one value, most values first (ties in grid order)."""
    full = full_grid(grid, learner, config)
    names = [n for n in full if len(full[n]) > 1]
    return sorted(names, key=lambda n: -len(full[n]))


def run_config(base, grid: Mapping[str, Sequence], learner: str = DEFAULT_LEARNER):
    """``base`` with ``max_actions`` = the largest ``n_actions`` of the grid (discrete learners; validated)."""
    full = full_grid(grid, learner, base)
    if "n_actions" in full and "max_actions" in {f.name for f in dataclasses.fields(base)}:
        base = dataclasses.replace(base, max_actions=max(full["n_actions"]))
    return base.validate()


def _canonical(x: np.ndarray) -> np.ndarray:
    """float32 / int32 / bool: the dtypes a traced hyperparameter has in a single run."""
    if x.dtype == np.bool_:
        return x
    if np.issubdtype(x.dtype, np.integer):
        return x.astype(np.int32)
    return x.astype(np.float32)


def task_options(task: Sequence[tuple[str, Any]]) -> tuple[dict, dict]:
    """``(ElbowEnv options, EnvParams fields)`` of a sweep's rehabilitation flags (:mod:`elbow_jax.cli.task_flags`)."""
    if not task:
        return {}, {}
    from elbow_jax.cli.task_flags import env_options_from_flags

    return env_options_from_flags(**dict(task))


def point_hparams(config, point: Mapping[str, Any], learner: str = DEFAULT_LEARNER, task=()):
    """The validated ``HParams`` of one grid point (``ValueError`` names a bad value); ``task`` as in :class:`SweepSpec`."""
    hp = agents.get(learner).make_hparams(config, **{k: point[k] for k in settings(learner, config)})
    changes = task_options(task)[1]
    return hp.replace(env=hp.env.replace(**changes).validate()) if changes else hp


def stack_hparams(config, runs: Sequence[Mapping[str, Any]], learner: str = DEFAULT_LEARNER, task=()):
    """The runs' ``HParams`` stacked on a leading axis (NumPy leaves, float32/int32/bool)."""
    points = sorted({r["point"] for r in runs})
    by_point = {p: point_hparams(config, next(r for r in runs if r["point"] == p), learner, task) for p in points}
    stacked = jax.tree.map(lambda *xs: _canonical(np.stack([np.asarray(x) for x in xs])),
                           *[by_point[p] for p in points])
    index = np.array([points.index(r["point"]) for r in runs])
    return jax.tree.map(lambda x: x[index], stacked)


def default_chunk(n_episodes: int) -> int:
    """Episodes per chunk: the largest divisor of ``n_episodes`` not above a tenth of it (at least 1)."""
    target = max(1, n_episodes // 10)
    return max(d for d in range(1, target + 1) if n_episodes % d == 0)


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """Everything that fixes a sweep's results.

    Attributes:
      grid: setting -> values (see :func:`settings`); missing settings keep their defaults.
      seeds: seeds per grid point (0 .. seeds-1).
      config: the learner's static ``Config`` (None: its defaults); a discrete learner's
        ``max_actions`` is replaced by the grid's largest ``n_actions``.
      chunk: episodes per compiled call (progress and checkpoint granularity); must divide
        ``config.n_episodes``; None picks :func:`default_chunk`.
      learner: the registry name (:func:`elbow_jax.agents.get`), ``"dqn"`` by default.
      task: the rehabilitation flags every run shares, ``(name, value)`` pairs as
        :func:`elbow_jax.cli.task_flags.env_options_from_flags` takes them (``("task", "mixed")``,
        ``("patients", "0.3")``, ``("obs", "preview")``, ...): shape-changing options go into the
        learner's ``Config.env_options``, the rest into every run's ``EnvParams``.
    """

    grid: Mapping[str, Sequence]
    seeds: int
    config: Any = None
    chunk: int | None = None
    learner: str = DEFAULT_LEARNER
    task: tuple = ()

    def resolved(self) -> "SweepSpec":
        """Grid filled and typed, ``max_actions`` and ``chunk`` set; ``ValueError`` on a bad value."""
        agent = agents.get(self.learner)
        base = agent.config() if self.config is None else self.config
        if not isinstance(base, agent.Config):
            raise ValueError(f"config is a {type(base).__name__}, not {self.learner}'s Config")
        task = tuple(sorted((str(k), v) for k, v in dict(self.task).items()))
        options = task_options(task)[0]
        if options:
            if "env_options" not in {f.name for f in dataclasses.fields(base)}:
                raise ValueError(f"{self.learner} takes no env options (--obs, --delay-steps, --integral, --residual)")
            base = dataclasses.replace(base, env_options=tuple(sorted({**dict(base.env_options), **options}.items())))
        grid = full_grid(self.grid, self.learner, base)
        if not isinstance(self.seeds, int) or self.seeds < 1:
            raise ValueError(f"seeds must be a positive integer, got {self.seeds!r}")
        config = run_config(base, grid, self.learner)
        chunk = default_chunk(config.n_episodes) if self.chunk is None else self.chunk
        if chunk < 1 or config.n_episodes % chunk:
            raise ValueError(f"chunk must be a positive divisor of the {config.n_episodes} episodes, got {chunk}")
        for point in grid_points(grid, self.learner, config):
            point_hparams(config, point, self.learner, task)
        return SweepSpec(grid, self.seeds, config, chunk, self.learner, task)

    @property
    def settings(self) -> dict[str, type]:
        return settings(self.learner, self.config)

    def runs(self) -> list[dict]:
        return expand_grid(self.grid, self.seeds, self.learner, self.config)

    def varied(self) -> list[str]:
        return varied_settings(self.grid, self.learner, self.config)

    def to_json(self) -> dict:
        return {"learner": self.learner, "grid": {k: list(v) for k, v in full_grid(self.grid, self.learner,
                                                                                    self.config).items()},
                "seeds": self.seeds, "learner_config": config_to_dict(self.config), "chunk": self.chunk,
                **({"task": [list(kv) for kv in self.task]} if self.task else {})}

    @staticmethod
    def from_json(d: Mapping) -> "SweepSpec":
        """Inverse of :meth:`to_json`; sweeps written before the learner registry (``dqn_config``) load as DQN."""
        learner = str(d.get("learner", DEFAULT_LEARNER))
        config = config_from_dict(d["learner_config"] if "learner_config" in d else d["dqn_config"], learner)
        task = tuple(tuple(kv) for kv in d.get("task", ()))
        return SweepSpec(d["grid"], int(d["seeds"]), config, d["chunk"], learner, task).resolved()

    def fingerprint(self) -> str:
        return hashlib.sha256(json.dumps(self.to_json(), sort_keys=True).encode()).hexdigest()[:16]
