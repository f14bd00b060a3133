"""The plan: memory per run, the memory budget, batches of runs, padding to the devices, chunks of episodes.

Replay buffers dominate a run's memory (``jax.eval_shape`` of the learner's
``init``, no compute). The runs are split into equal batches when they would
exceed half of the free memory (or ``--max-batch``); every batch has the same
padded size (a multiple of the device count), so the whole sweep compiles the
training chunk once.
"""

from __future__ import annotations

import functools
import math
import os
from pathlib import Path

import jax
import numpy as np

import elbow_jax.agents as agents
from elbow_jax.cli.sweep.grid import DEFAULT_LEARNER


def n_params(config) -> int:
    """Number of the DQN's Q-network parameters (weights and biases)."""
    widths = (3, *config.hidden, config.max_actions)
    return sum(i * o + o for i, o in zip(widths[:-1], widths[1:]))


def _nbytes(tree) -> int:
    return int(sum(np.prod(x.shape, dtype=np.int64) * np.dtype(x.dtype).itemsize for x in jax.tree.leaves(tree)))


@functools.lru_cache(maxsize=32)
def memory_per_run(config, learner: str = DEFAULT_LEARNER) -> dict:
    """Estimated bytes one run holds on its device while training.

    From the shapes of the learner's ``TrainState`` (``jax.eval_shape`` of its
    ``init``, no compute): ``replay``, the leaves whose path names a buffer;
    ``networks``, everything else (parameters, targets, optimizer moments,
    best parameters, env states); ``episode``: one episode's random numbers and
    per-episode history; ``total``: twice (replay + networks), since a chunk's
    input and output states can both be live, plus ``episode``.
    """
    agent = agents.get(learner)
    hp = agent.make_hparams(config)
    _, init, _ = agent.make_train(config)
    state = jax.eval_shape(init, jax.random.PRNGKey(0), hp)
    replay = sum(_nbytes(leaf) for path, leaf in jax.tree_util.tree_leaves_with_path(state)
                 if "buffer" in jax.tree_util.keystr(path))
    networks = _nbytes(state) - replay
    n_envs = getattr(config, "n_envs", 1)
    minibatch = getattr(config, "updates_per_step", 1) * getattr(config, "batch_size", 0)
    episode = config.steps_per_episode * (n_envs * 16 + minibatch * 4) + 64
    return {"replay": replay, "networks": networks, "episode": episode, "total": 2 * (replay + networks) + episode}


def memory_budget(devices) -> tuple[int | None, str]:
    """Half of the memory free for the runs: ``(bytes, where from)``; ``(None, why)`` if unknown."""
    dev = devices[0]
    if dev.platform == "cpu":
        try:
            for line in Path("/proc/meminfo").read_text().splitlines():
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024 // 2, "half of the available RAM"
        except OSError:
            pass
        try:
            return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") // 2, "half of the free RAM"
        except (ValueError, OSError, AttributeError):
            return None, "free RAM unknown"
    try:
        free = sum(d.memory_stats()["bytes_limit"] - d.memory_stats().get("bytes_in_use", 0) for d in devices)
        return free // 2, f"half of the free memory of {len(devices)} {dev.platform} device(s)"
    except (TypeError, KeyError, AttributeError, RuntimeError):
        return None, "device memory unknown"


def plan_batches(n_runs: int, n_devices: int, per_run_bytes: int, budget_bytes: int | None,
                 max_batch: int | None) -> int:
    """Runs per batch: all in one unless memory or ``max_batch`` forbid; batches as equal as possible."""
    cap = n_runs if max_batch is None else min(n_runs, max_batch)
    if budget_bytes is not None:
        cap = min(cap, max(1, budget_bytes // max(per_run_bytes, 1)))
    n_batches = math.ceil(n_runs / cap)
    return math.ceil(n_runs / n_batches)


def padded_size(batch_size: int, n_devices: int) -> int:
    """``batch_size`` rounded up to a multiple of ``n_devices``."""
    return math.ceil(batch_size / n_devices) * n_devices


def _mb(n_bytes: float) -> str:
    if n_bytes < 2**20:
        return f"{n_bytes / 2**10:.0f} KB"
    return f"{n_bytes / 2**20:.1f} MB" if n_bytes < 2**30 else f"{n_bytes / 2**30:.2f} GB"
