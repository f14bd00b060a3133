"""``--set KEY.FIELD=VALUE`` overrides for benchmarks/time_to_quality.py, parsed and validated before any run.

``KEY`` is a row's slug (``td3``, ``ppo_continuous``, ``dqn_fast``, ...) or a registry name, which applies to every
row of that learner (``ppo.lr`` sets both PPO rows). ``FIELD`` is a field of the learner's ``Config`` (static) or of
its ``HParams`` (traced; ``env`` excluded), or a flat name its ``make_hparams`` accepts beside them (TD3's ``lr``).
The value is read as the default's type: bool ``0/1/true/false``, int, float, a tuple as ``64/64``, else a string.
Every override is checked by building the row's config and hparams with it; any failure is a :class:`UsageError`.
"""

from __future__ import annotations

import dataclasses
from typing import Any


class UsageError(Exception):
    """Bad command-line input: one line on stderr, exit status 2."""


def slug(label: str) -> str:
    """A row label's command-line name: ``"PPO continuous"`` -> ``ppo_continuous``, ``"DQN fast mode (8 envs)"`` ->
    ``dqn_fast``, ``"DQN paper config"`` -> ``dqn_paper``."""
    words = label.lower().replace("(", " ").split()
    return "_".join(words[:2]) if len(words) > 1 else words[0]


def _read(text: str, default: Any, what: str):
    """``text`` as the type of ``default``."""
    try:
        if isinstance(default, bool):
            low = text.lower()
            if low not in ("0", "1", "true", "false"):
                raise ValueError
            return low in ("1", "true")
        if isinstance(default, int):
            return int(text)
        if isinstance(default, float):
            return float(text)
        if isinstance(default, tuple):
            return tuple(int(x) for x in text.split("/")) if text else ()
    except ValueError:
        raise UsageError(f"--set {what}: bad value {text!r} for a {type(default).__name__} field") from None
    return text


def _defaults(learner, config) -> tuple[dict, dict]:
    """``(Config field defaults, HParams field defaults)`` of a registry learner at ``config``."""
    cfg = {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}
    hp = learner.make_hparams(config)
    hps = {f.name: getattr(hp, f.name) for f in dataclasses.fields(hp) if f.name != "env"}
    return cfg, {k: (float(v) if hasattr(v, "dtype") and "float" in str(v.dtype) else v) for k, v in hps.items()}


def parse(items: list[str], rows: dict, learner_of) -> dict[str, tuple[dict, dict]]:
    """``{label: (config overrides, hparams overrides)}`` of ``items`` (``KEY.FIELD=VALUE``) over ``rows``.

    ``rows`` maps each label to ``(registry name, config overrides, hparams overrides)``, already resolved (no
    preset names); ``learner_of(name)`` is ``agents.get``. Each override is validated on its row.
    """
    slugs = {slug(label): label for label in rows}
    out: dict[str, tuple[dict, dict]] = {label: ({}, {}) for label in rows}
    touched = set()
    for item in items:
        key, sep, value = item.partition("=")
        target, dot, field = key.partition(".")
        if not sep or not dot or not field:
            raise UsageError(f"--set {item!r}: expected KEY.FIELD=VALUE (e.g. td3.policy_noise=0.4)")
        labels = [slugs[target]] if target in slugs else [lb for lb, r in rows.items() if r[0] == target]
        if not labels:
            raise UsageError(f"--set {item!r}: {target!r} names no selected row; choose one of "
                             f"{', '.join(sorted(set(slugs) | {r[0] for r in rows.values()}))}")
        for label in labels:
            name, cfg0, hp0 = rows[label]
            learner = learner_of(name)
            cfg_d, hp_d = _defaults(learner, learner.config(**cfg0))
            if field in cfg_d:
                out[label][0][field] = _read(value, cfg_d[field], key)
            elif field in hp_d or field == "lr":
                out[label][1][field] = _read(value, hp_d.get(field, 0.0), key)
            else:
                raise UsageError(f"--set {item!r}: {name} has no Config or HParams field {field!r}")
            touched.add(label)
    for label in touched:
        name, cfg0, hp0 = rows[label]
        learner = learner_of(name)
        try:
            config = learner.config(**{**cfg0, **out[label][0]})
            learner.make_hparams(config, **{**hp0, **out[label][1]})
        except (ValueError, TypeError) as err:
            raise UsageError(f"--set on {slug(label)}: {str(err).splitlines()[0]}") from None
    return {label: ov for label, ov in out.items() if label in touched}
