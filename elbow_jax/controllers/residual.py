"""The base controllers of residual learning (:mod:`elbow_jax.env.augment`), handed to the env as ``residual_base``.

The env knows no controller; whoever builds a residual env (:func:`elbow_jax.agents.common.make_env`, the suites)
passes ``BASES[name]``. Each base is a module-level function, so two envs built from the same options share it.
"""

from __future__ import annotations

import math

from elbow_jax.controllers.classical import PID_POLE, computed_torque, pid, pid_gains, saturated
from elbow_jax.env.evaluate import Policy


def classical(name: str, nominal) -> Policy:
    """The suite's unsaturated ``"pid"`` or ``"ct"`` (computed torque) :class:`~elbow_jax.env.evaluate.Policy` for the
    nominal model ``nominal`` (an :class:`~elbow_jax.dynamics.ElbowParams`; its leaves may be traced)."""
    if name == "pid":
        return pid(pid_gains(PID_POLE, math.pi / 4, nominal), nominal)
    if name == "ct":
        return computed_torque(model=nominal)
    raise ValueError(f"the base controller must be 'pid' or 'ct', got {name!r}")


def pid_base(nominal) -> Policy:
    """The saturated paper-tuned PID on the nominal model: the ``residual="pid"`` base."""
    return saturated(classical("pid", nominal))


def ct_base(nominal) -> Policy:
    """The saturated computed torque on the nominal model: the ``residual="ct"`` base."""
    return saturated(classical("ct", nominal))


BASES = {"pid": pid_base, "ct": ct_base}


def env_kwargs(options: dict) -> dict:
    """``options`` (``ElbowEnv`` keyword arguments by name) with the named residual's ``residual_base`` added."""
    name = options.get("residual", "none")
    if name == "none" or options.get("residual_base") is not None:
        return dict(options)
    if name not in BASES:
        raise ValueError(f"ElbowEnv.residual must be one of {('none', *BASES)}, got {name!r}")
    return {**options, "residual_base": BASES[name]}
