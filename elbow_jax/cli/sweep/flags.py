"""The sweep command line's flags: a learner's traced settings as comma lists, its static settings as one value.

:func:`build_parser` makes the parser for one learner (its flags come from its
``Config`` and ``HParams`` fields); :func:`spec_from_args` turns the parsed
flags into a :class:`~elbow_jax.cli.sweep.grid.SweepSpec`. Bad input raises
:class:`UsageError` (one line on stderr and exit status 2 in :mod:`.cli`).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from typing import Any, Sequence

import elbow_jax.agents as agents
from elbow_jax.cli.sweep.grid import DEFAULT_LEARNER, SETTINGS, SweepSpec, default_settings, settings


class UsageError(Exception):
    """Bad command-line input: one line on stderr, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump
        raise UsageError(message)


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")

_FLAG_OF = {name: _flag(name) for name in SETTINGS}

#: Short flags of the DQN's static settings (kept from the first command line); other fields are --field-name.
_CONFIG_ALIASES = {"n_episodes": "--episodes", "steps_per_episode": "--steps", "target_update_period": "--target-update"}

_HELPS = {"alpha": "weight of e² in the reward (1/rad²)", "beta": "weight of τ² in the reward (1/(N·m)²)",
          "n_actions": "number of torque levels (integers >= 2)", "lr": "learning rate",
          "gamma": "discount factor", "torque_max": "torque bound (N·m)", "dt": "control period (s)",
          "theta_desired": "constant reference angle (rad)", "eps_decay": "ε factor per episode",
          "double_dqn": "0 (DQN target) or 1 (Double DQN)", "n_episodes": "training episodes",
          "steps_per_episode": "steps per episode", "n_envs": "envs per run stepped together",
          "buffer_size": "replay capacity", "batch_size": "minibatch size",
          "learning_starts": "transitions before learning", "target_update_period": "steps between target copies",
          "hidden": "hidden widths"}


def _parse_list(flag: str, text: str, kind: type, unique: bool = True) -> tuple:
    items = [t.strip() for t in text.split(",")]
    if any(t == "" for t in items):
        raise UsageError(f"{flag}: empty value in list {text!r}")
    values = []
    for t in items:
        if kind is bool:
            if t.lower() not in ("0", "1", "true", "false"):
                raise UsageError(f"{flag}: {t!r} is not 0 or 1")
            values.append(t.lower() in ("1", "true"))
        elif kind is int:
            try:
                f = float(t)
            except ValueError:
                raise UsageError(f"{flag}: {t!r} is not an integer") from None
            if not f.is_integer():
                raise UsageError(f"{flag}: {t!r} is not an integer")
            values.append(int(f))
        else:
            try:
                f = float(t)
            except ValueError:
                raise UsageError(f"{flag}: {t!r} is not a number") from None
            if not math.isfinite(f):
                raise UsageError(f"{flag}: {t!r} is not a finite number")
            values.append(f)
    if unique and len(set(values)) != len(values):
        raise UsageError(f"{flag}: repeated value in {text!r}")
    return tuple(values)


def _config_fields(learner: str) -> list[tuple[str, str, Any]]:
    """``(field, flag, default)`` of the learner's static ``Config`` fields a sweep sets (one value each)."""
    agent = agents.get(learner)
    base = agent.config()
    names = settings(learner, base)
    out = []
    for f in dataclasses.fields(base):
        default = getattr(base, f.name)
        if f.name in ("env", "max_actions") or f.name in names or not isinstance(default, (bool, int, float, str, tuple)):
            continue
        out.append((f.name, _CONFIG_ALIASES.get(f.name, _flag(f.name)), default))
    return out


def _parse_config_value(flag: str, text: str, default):
    if isinstance(default, tuple):
        return _parse_list(flag, text, int, unique=False)
    kind = type(default)
    if kind is str:
        return text
    return _parse_list(flag, text, kind)[0] if "," not in text else _one_value(flag, text)


def _one_value(flag: str, text: str):
    raise UsageError(f"{flag} takes one value (a static setting: it fixes the compiled shapes), got {text!r}")


def _fmt_default(d) -> str:
    if isinstance(d, bool):
        return str(int(d))
    if isinstance(d, tuple):
        return ",".join(map(str, d))
    return format(d, "g") if isinstance(d, (int, float)) else str(d)


def build_parser(learner: str = DEFAULT_LEARNER) -> argparse.ArgumentParser:
    """The command line of a sweep of ``learner``: its traced settings as comma lists, its static ``Config``
    fields as single values."""
    agent = agents.get(learner)
    p = _Parser(prog="sweep.py", allow_abbrev=False,
                description=f"Train a grid of {learner} runs (settings x seeds) as one vmapped, sharded call.")
    p.add_argument("--agent", default=DEFAULT_LEARNER, choices=list(agents.names()),
                   help=f"the learner (default {DEFAULT_LEARNER}); its flags are listed by --agent NAME --help")
    g = p.add_argument_group(f"grid of {learner}'s traced settings (comma lists; the Cartesian product is swept)")
    defaults = default_settings(learner)
    kinds = settings(learner)
    for name in kinds:
        where = "env" if name in {f.name for f in dataclasses.fields(agent.make_hparams(agent.config()).env)} \
            else "agent"
        g.add_argument(_flag(name), dest=f"set_{name}", metavar="LIST",
                       help=f"{_HELPS.get(name, f'{where} field {name}')} (default {_fmt_default(defaults[name])})")
    g.add_argument("--seeds", type=int, default=None, help="seeds per setting (default 4)")
    e = p.add_argument_group(f"{learner}'s static settings (one value each; they fix the compiled shapes)")
    for field, flag, default in _config_fields(learner):
        e.add_argument(flag, dest=f"cfg_{field}", metavar="LIST" if isinstance(default, tuple) else "VALUE",
                       help=f"{_HELPS.get(field, field)} (default {_fmt_default(default)})")
    if agent.Config is not None and "env_options" in {f.name for f in dataclasses.fields(agent.Config)}:
        from elbow_jax.cli.task_flags import FLAGS as TASK_HELP

        t = p.add_argument_group("movements, patients, observation and realism (one value each, shared by every "
                                 "run; see train.py --help)")
        for flag, text in TASK_HELP.items():
            if flag not in p._option_string_actions:  # a traced scalar of the env is a grid setting above
                t.add_argument(flag, dest="task_" + flag[2:].replace("-", "_"), metavar="VALUE", help=text)
    r = p.add_argument_group("execution")
    r.add_argument("--chunk", type=int, default=None, help="episodes per compiled call (divides --episodes; "
                   "default: the largest divisor <= episodes/10)")
    r.add_argument("--out", default=None, help="run folder (default runs/sweep-<time>); must be new or empty")
    r.add_argument("--resume", default=None, metavar="DIR", help="complete the interrupted sweep in DIR")
    r.add_argument("--max-batch", type=int, default=None, help="at most this many runs per compiled call")
    r.add_argument("--devices", type=int, default=None,
                   help="devices to shard over (default all; on CPU, one host device per usable core)")
    r.add_argument("--workers", type=int, default=None, metavar="N",
                   help="train the batches in N worker processes, one core and one-thread XLA pools each "
                        "(default 1: this process, sharded over --devices)")
    r.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help="run each batch as a Ray task: bare, a local Ray instance; 'auto' or HOST:PORT, a running "
                        "cluster (needs: pip install -e .[cluster])")
    r.add_argument("--ray-cpus-per-task", type=int, default=1, metavar="N",
                   help="CPUs (and XLA host devices) per Ray task (default 1)")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    return p


def _learner_from_argv(argv: Sequence[str]) -> str:
    """The ``--agent`` of ``argv`` (default dqn); ``UsageError`` naming the learners if unknown."""
    pre = _Parser(add_help=False, allow_abbrev=False)
    pre.add_argument("--agent", default=DEFAULT_LEARNER)
    name = pre.parse_known_args(list(argv))[0].agent
    if name not in agents.names():
        raise UsageError(f"--agent {name!r}: choose one of {', '.join(agents.names())}")
    return name


def spec_from_args(args, learner: str = DEFAULT_LEARNER) -> SweepSpec:
    """The resolved :class:`SweepSpec` of parsed flags (``UsageError`` with one clear line)."""
    agent = agents.get(learner)
    grid = {}
    for name, kind in settings(learner).items():
        text = getattr(args, f"set_{name}")
        if text is not None:
            grid[name] = _parse_list(_flag(name), text, kind)
    if "n_actions" in grid and min(grid["n_actions"]) < 2:
        raise UsageError(f"--n-actions: every value must be an integer >= 2, got {min(grid['n_actions'])}")
    seeds = 4 if args.seeds is None else args.seeds
    if seeds < 1:
        raise UsageError(f"--seeds must be a positive integer, got {seeds}")
    overrides = {}
    for field, flag, default in _config_fields(learner):
        text = getattr(args, f"cfg_{field}")
        if text is None:
            continue
        value = _parse_config_value(flag, text, default)
        if isinstance(value, int) and not isinstance(value, bool) and value < (0 if field == "learning_starts" else 1):
            raise UsageError(f"{flag} must be a positive integer, got {value}")
        if isinstance(value, tuple) and min(value) < 1:
            raise UsageError(f"{flag}: widths must be positive, got {text!r}")
        overrides[field] = value
    base = agent.config()
    if "learning_starts" not in overrides and "batch_size" in overrides and hasattr(base, "learning_starts"):
        overrides["learning_starts"] = max(base.learning_starts, overrides["batch_size"])
    if args.chunk is not None and args.chunk < 1:
        raise UsageError(f"--chunk must be a positive integer, got {args.chunk}")
    task = tuple(sorted((k[5:], v) for k, v in vars(args).items() if k.startswith("task_") and v is not None))
    try:
        config = agent.config(**overrides)
        return SweepSpec(grid, seeds, config, args.chunk, learner, task).resolved()
    except ValueError as exc:
        raise UsageError(str(exc)) from None
