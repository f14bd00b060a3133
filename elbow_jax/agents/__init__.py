"""The learners, one module each, and the one registry: ``agents.get(name)``.

Every learner has the same contract (see ``DESIGN.md``): a static ``Config``
(shapes, loop lengths), traced ``HParams`` (everything vmappable, the
``EnvParams`` included), ``make_hparams(config, **flat)``, ``make_train(config)
-> (train, init, run)`` whose chunked ``run`` equals one long run,
``policy(train_state, config, which="best"|"final") -> evaluate.Policy``, and
a per-episode ``history`` with at least ``episode_return``, ``mste``,
``eval_mste`` and ``eval_return``. ``DISCRETE`` says which action mode it uses.

Names and what they give:

- ``dqn``: :mod:`.dqn`, the paper's DQN on masked torque levels.
- ``td3``: :mod:`.td3`; ``ddpg`` is the same module with one critic, no target
  smoothing and no policy delay.
- ``sac``: :mod:`.sac`, soft actor-critic with a tuned temperature.
- ``ppo``, ``pqn``: many-env learners (when present).
- ``apg``: :mod:`.apg`, analytic policy gradients through the differentiable elbow (continuous torque).
- ``pid``, ``ct_integral``, ``impedance``: :mod:`.tuned`, classical laws whose few gains APG's loop tunes
  through the differentiable elbow.
- ``pid_mlp``: :mod:`.hybrid`, the tuned PID law plus a small MLP residual (zero-initialized head), trained
  jointly by APG's loop.
"""

from __future__ import annotations

import dataclasses
import importlib
from types import ModuleType
from typing import Any


@dataclasses.dataclass(frozen=True)
class Learner:
    """A registry entry: the learner module and the settings that make this name (``ddpg`` = TD3 with three)."""

    name: str
    module: ModuleType
    config_defaults: tuple = ()   # (field, value) pairs applied to Config before user overrides
    hparam_defaults: tuple = ()   # (field, value) pairs applied to HParams before user overrides

    def config(self, **overrides: Any):
        """The validated ``Config`` of this learner with ``overrides``."""
        return self.module.Config(**{**dict(self.config_defaults), **overrides}).validate()

    def make_hparams(self, config, **flat: Any):
        """Validated ``HParams`` from flat names (agent fields and env fields)."""
        return self.module.make_hparams(config, **{**dict(self.hparam_defaults), **flat})

    def __getattr__(self, attr: str):
        return getattr(self.module, attr)


_MODULES = {"dqn": "dqn", "td3": "td3", "ddpg": "td3", "sac": "sac", "ppo": "ppo", "pqn": "pqn", "apg": "apg",
            "pid": "tuned", "ct_integral": "tuned", "impedance": "tuned", "pid_mlp": "hybrid"}
_SETTINGS = {"ddpg": ((("n_critics", 1), ("policy_delay", 1)), (("policy_noise", 0.0),)),
             **{law: ((("law", law),), ()) for law in ("pid", "ct_integral", "impedance")}}


def names() -> tuple[str, ...]:
    """The registered learner names whose modules are present."""
    return tuple(n for n in _MODULES if importlib.util.find_spec(f"{__name__}.{_MODULES[n]}") is not None)


def get(name: str) -> Learner:
    """The learner called ``name``; ``ValueError`` listing the names if unknown."""
    if name not in names():
        raise ValueError(f"unknown learner {name!r}; choose one of {', '.join(names())}")
    module = importlib.import_module(f"{__name__}.{_MODULES[name]}")
    config_defaults, hparam_defaults = _SETTINGS.get(name, ((), ()))
    return Learner(name, module, config_defaults, hparam_defaults)


__all__ = ["Learner", "get", "names"]
