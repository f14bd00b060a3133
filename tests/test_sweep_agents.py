"""Every registered learner sweeps: its traced settings on the grid, one compile, best-params metrics per run."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from elbow_jax import agents
from elbow_jax.cli import sweep

#: Shrinks tried in order; the first one the learner's Config accepts is used (fields it lacks are left out).
_TINY = ({"hidden": (8, 8), "n_episodes": 2, "steps_per_episode": 20, "buffer_size": 128, "batch_size": 8,
          "learning_starts": 16, "eval_every": 1, "n_envs": 2, "rollout_steps": 10, "n_minibatches": 2, "n_epochs": 1,
          "unroll_steps": 10},
         {"hidden": (8, 8), "n_episodes": 2, "steps_per_episode": 20, "eval_every": 1})


def _tiny_config(agent):
    fields = {f.name for f in dataclasses.fields(agent.Config)}
    for shrink in _TINY:
        try:
            return agent.config(**{k: v for k, v in shrink.items() if k in fields})
        except ValueError:
            continue
    return agent.config()


@pytest.mark.slow
@pytest.mark.parametrize("name", list(agents._MODULES))
def test_every_learner_sweeps_in_one_compile(name):
    if name not in agents.names():
        pytest.skip(f"agents.{agents._MODULES[name]} is not there yet")
    if name == "dqn":
        pytest.skip("the DQN's sweeps are tested in test_sweep.py (same code path, stronger checks)")
    agent = agents.get(name)
    config = _tiny_config(agent)
    names = sweep.settings(name, config)
    assert {"alpha", "beta"} <= set(names) and ("n_actions" in names) == bool(agent.DISCRETE)
    assert ("gamma" in names) == ("gamma" in {f.name for f in dataclasses.fields(agent.HParams)})
    spec = sweep.SweepSpec({"alpha": (1.0, 10.0)}, 1, config, 1, learner=name)
    assert spec.resolved().to_json()["learner"] == name
    assert sweep.SweepSpec.from_json(spec.resolved().to_json()) == spec.resolved()
    result = sweep.run_sweep(spec, progress=False, log=lambda m: None)
    assert result.lowerings == 1
    assert [r["alpha"] for r in result.rows] == [1.0, 10.0]
    for row in result.rows:
        assert row["best_episode"] >= 0 and math.isfinite(row["best_eval_return"]) and math.isfinite(row["mste"])
        assert math.isfinite(row["best_mste"])
    # reward weight 10x larger: the in-scan greedy return must differ
    assert result.rows[0]["best_eval_return"] != result.rows[1]["best_eval_return"]
    for k in ("episode_return", "mste", "eval_return"):
        assert result.histories[k].shape == (2, config.n_episodes)
    for tree in (result.params, result.best_params):
        assert all(np.asarray(x).shape[0] == 2 for x in __import__("jax").tree.leaves(tree))
