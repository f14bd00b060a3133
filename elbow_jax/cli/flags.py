"""Command-line flags for every learner, built from the learners' own ``Config`` and ``HParams``.

A learner's flags are its dataclass fields (``lr_actor`` -> ``--lr-actor``);
their help is the field's line under ``Attributes:`` in the class docstring and
their ``[default]`` is the learner's own. A field two learners share is one
flag, listed in the group of the first and marked with the others. A few
names keep the paper-era spelling (:data:`RENAMED`). Nothing here imports jax.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import re

RENAMED = {"n_episodes": "episodes", "steps_per_episode": "steps", "target_update_period": "target_update"}
COMMON = ("n_episodes", "steps_per_episode", "n_envs", "hidden", "eval_every",
          "eval_episodes")  # every learner has them
# set through other flags (--polyak TAU, --max-actions), or arrays a script computes (pid_mlp's pick_ref: a reference
# controller's per-family terms, benchmarks/exo.py --pick-ref-tuned)
SKIP = {"env", "env_options", "polyak", "target_tau", "max_actions", "initial_log_gains", "pick_ref"}


class UsageError(Exception):
    """Bad command-line input: reported as one line, exit status 2."""


class Parser(argparse.ArgumentParser):
    def error(self, message):  # one clear line instead of usage + message
        raise UsageError(message)


def number(kind, check=None, what=""):
    """An argparse type: an int or a finite float, optionally checked."""
    def parse(text):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'}, got {text!r}")
        if kind is float and not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
        if check is not None and not check(value):
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
        return value

    return parse


def span(low: float, high: float, what: str):
    """An argparse type: ``LOW[:HIGH]``, a number or a range of numbers within ``[low, high]`` (``what`` names
    them in the error), parsed to ``(lo, hi)`` (one number: ``lo == hi``)."""
    def parse(text):
        parts = text.split(":")
        try:
            values = tuple(float(v) for v in parts)
        except ValueError:
            values = ()
        if len(values) not in (1, 2) or not all(math.isfinite(v) and low <= v <= high for v in values) \
                or values[0] > values[-1]:
            raise argparse.ArgumentTypeError(f"expected {what} as LOW[:HIGH] within [{low:g}, {high:g}] with "
                                             f"LOW <= HIGH, got {text!r}")
        return (values[0], values[-1])

    return parse


def widths(text):
    """Comma-separated positive layer widths, such as ``64,64``."""
    try:
        out = tuple(int(w) for w in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers such as 64,64, got {text!r}")
    if not out or any(w < 1 for w in out):
        raise argparse.ArgumentTypeError(f"widths must be positive integers, got {text!r}")
    return out


def field_docs(cls) -> dict:
    """``{field: help}`` from the ``Attributes:`` section of ``cls``'s docstring (``a, b: text`` lines too)."""
    doc = cls.__doc__ or ""
    out, current = {}, None
    for line in doc.split("Attributes:", 1)[-1].splitlines()[1:]:
        m = re.match(r"\s{4,8}([a-z_0-9, ]+):\s*(.*)", line)
        if m and not line.startswith(" " * 10):
            current = [n.strip() for n in m.group(1).split(",")]
            for n in current:
                out[n] = m.group(2).strip()
        elif current and line.strip():
            for n in current:
                out[n] += " " + line.strip()
        elif not line.strip() and out:
            current = None
    return out


def dest(field: str) -> str:
    return RENAMED.get(field, field)


def flag(field: str) -> str:
    return "--" + dest(field).replace("_", "-")


def learner_fields(learner) -> dict:
    """``{field: (default, help)}`` of a registry entry's ``Config`` and ``HParams`` (not the env)."""
    cfg, hp_cls = learner.Config, learner.HParams
    config_defaults, hp_defaults = dict(learner.config_defaults), dict(learner.hparam_defaults)
    out = {}
    for cls, over in ((cfg, config_defaults), (hp_cls, hp_defaults)):
        docs = field_docs(cls)
        for f in dataclasses.fields(cls):
            if f.name in SKIP:
                continue
            default = over.get(f.name, f.default)
            out[f.name] = (default, docs.get(f.name, f.name.replace("_", " ")))
    return out


def _type_of(default):
    if isinstance(default, bool):
        return None
    if isinstance(default, int):
        return number(int, lambda v: v >= 0, "an integer >= 0")
    if isinstance(default, float):
        return number(float)
    if isinstance(default, tuple):
        return widths
    return str


def _show(value) -> str:
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, tuple):
        return ",".join(str(v) for v in value)
    return f"{value:g}" if isinstance(value, float) else str(value)


def add_learner_groups(parser: argparse.ArgumentParser, learners: list) -> dict:
    """Add every learner's flags in its own group; return ``{dest: {learner name: field}}``."""
    owners: dict = {}
    fields = {lr.name: learner_fields(lr) for lr in learners}
    for lr in learners:
        for field in fields[lr.name]:
            owners.setdefault(dest(field), {})[lr.name] = field
    added = set()
    common = parser.add_argument_group("training (every learner)")
    groups = {lr.name: parser.add_argument_group(f"{lr.name} (--agent {lr.name})") for lr in learners}
    for lr in learners:
        for field, (default, text) in fields[lr.name].items():
            d = dest(field)
            if d in added:
                continue
            added.add(d)
            users = owners[d]
            defaults = {name: fields[name][users[name]][0] for name in users}
            if len(set(map(_show, defaults.values()))) == 1:
                shown = f"[{_show(default)}]"
            else:
                shown = "[" + ", ".join(f"{n} {_show(v)}" for n, v in defaults.items()) + "]"
            also = [n for n in users if n != lr.name]
            group = common if field in COMMON else groups[lr.name]
            note = "" if field in COMMON or not also else f" (also {', '.join(also)})"
            kind = _type_of(default)
            if kind is None:
                group.add_argument(flag(field), dest=d, action=argparse.BooleanOptionalAction,
                                   help=f"{text}{note} {shown}")
            else:
                group.add_argument(flag(field), dest=d, type=kind, metavar=d.upper(), help=f"{text}{note} {shown}")
    return owners
