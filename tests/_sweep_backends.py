"""What the tests of the sweep backends share: a tiny 4-run grid and the bit-identity check."""

from __future__ import annotations

import math

import numpy as np

from elbow_jax.cli import sweep
from elbow_jax.agents.dqn import DQNConfig

CFG = DQNConfig(hidden=(16, 16), buffer_size=256, batch_size=16, n_episodes=4, steps_per_episode=40,
                learning_starts=32, target_update_period=20)
SPEC = sweep.SweepSpec({"alpha": (1.0, 10.0), "n_actions": (3, 5)}, 1, CFG, 2)  # 4 runs, 2 chunks of 2 episodes
quiet = dict(progress=False, log=lambda m: None)


def assert_identical(a, b):
    """Two sweep results have the same runs, metrics, parameters and histories, bit for bit."""
    assert [r["run"] for r in a.rows] == [r["run"] for r in b.rows]
    for ra, rb in zip(a.rows, b.rows):
        for m in sweep.METRICS:
            assert (math.isnan(ra[m]) and math.isnan(rb[m])) or ra[m] == rb[m], m
    np.testing.assert_array_equal(a.params, b.params)
    np.testing.assert_array_equal(a.best_params, b.best_params)
    for k in a.histories:
        np.testing.assert_array_equal(a.histories[k], b.histories[k])
