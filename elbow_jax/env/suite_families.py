"""The held-out suite's task families and its metric window, defined below both their users.

The rehabilitation suite (:mod:`elbow_jax.evaluation.rehab`) plays these families, and a learner trained over a task
distribution picks its best parameters on a batch of the same families (:mod:`elbow_jax.agents.evaluation`), so
the definitions live in the env package, which both may import.
"""

from __future__ import annotations

import elbow_jax.env.tasks as tasks

SUITE_FAMILIES = ("steps", "reaches", "sinusoids", "recorded_style", "paper")
WINDOW_S = 2.0  # s: the suite's error metrics (rms_after_2s, max_error) count the states at t >= WINDOW_S


def family_distribution(name: str) -> tasks.TaskDistribution:
    """The suite's :class:`~elbow_jax.env.tasks.TaskDistribution` of family ``name``."""
    if name == "steps":  # one step per episode (held past the horizon)
        return tasks.family("steps", step_hold_low_s=1e3, step_hold_high_s=1e3)
    if name == "recorded_style":
        return tasks.family("submovements")
    if name in ("reaches", "sinusoids", "paper"):
        return tasks.family(name)
    raise ValueError(f"family must be one of {SUITE_FAMILIES}, got {name!r}")
