"""A hyperparameter grid of DQN runs as one compiled, vmapped, sharded call.

    python sweep.py --alpha 1,10 --n-actions 11,21 --seeds 4
    python -m elbow_jax.sweep --lr 3e-4,1e-3 --double-dqn 0,1 --episodes 100 --out runs/lr-ddqn
    python sweep.py --resume runs/lr-ddqn          # complete an interrupted sweep

The Cartesian grid of the list flags times ``--seeds`` seeds is a list of
runs. Every run shares one static :class:`~elbow_jax.agents.dqn.DQNConfig` (the
network has ``max(n_actions)`` outputs; a run's own ``n_actions`` masks the
rest), so the runs differ only in traced values: their ``HParams`` and PRNG key
are stacked on a leading "run" axis and the chunked ``run`` of
:func:`elbow_jax.agents.dqn.make_train` is ``jax.vmap``-ed over (state, hparams),
with the episode counter unbatched (so the ``lax.cond``s it gates stay real
branches), and ``jax.jit``-ed once. The run axis is sharded over the devices
with a ``NamedSharding`` on a 1-D mesh axis ``"runs"`` (padded to a multiple of
the device count with copies of the last run; padded runs are dropped). On
CPU the command line gives XLA one host device per usable core
(``--xla_force_host_platform_device_count``, set before JAX is imported,
appended to ``XLA_FLAGS`` unless that flag is already there), so the runs
train in parallel on all cores.

Run ``i`` is grid point ``i // seeds`` with seed ``i % seeds``, trained from
``jax.random.PRNGKey(seed)``: it equals ``train(PRNGKey(seed), make_hparams(config,
**settings))`` run on its own. Its trained greedy policy is evaluated by
:mod:`elbow_jax.evaluate` (one episode from the env's reset with
``PRNGKey(0)``, vmapped over runs).

Memory: replay buffers dominate (``runs x buffer_size x 9 x 4`` bytes, plus
the network, target and Adam moments); the estimate is printed, and the runs
are split into equal batches when it exceeds half of the free memory (or
``--max-batch``). Each batch is one compiled call; all batches have the same
padded size, so the whole sweep compiles the training chunk once.

Progress and resume: each batch trains in chunks of ``--chunk`` episodes with a
progress bar. After every chunk the batch's state is checkpointed
(``checkpoints/batch_NNNN.npz``); a finished batch is written to
``batches/batch_NNNN.npz`` and ``results.csv`` is rewritten with every
finished run. Every file is written to a temporary name and renamed, so Ctrl-C
at any moment leaves a consistent folder, and ``--resume DIR`` completes it
with the same results as an uninterrupted sweep (chunked training equals one
long run).

The run folder: ``config.json`` (grid, seeds, DQN config, batch plan,
status), ``results.csv`` (a row per run), ``summary.csv`` (per setting over
seeds: mean, std, 95% CI, interquartile mean), ``histories.npz`` (per-episode
training curves, runs x episodes), ``params.npz`` (flat trained Q-network
parameters, runs x n_params; :func:`elbow_jax.agents.dqn.params_tree` gives the flax
tree), and the figures ``mste_heatmap.png``, ``tradeoff.png`` and
``learning_curves.png``. A table of the best settings is printed at the end.

Several hosts (``jax.distributed``): start the same command on every host with
``--distributed``; it calls ``jax.distributed.initialize()`` (which reads the
cluster from the environment: SLURM, Open MPI, TPU pods, or
``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID``),
after which ``jax.devices()`` lists every host's devices and the run axis is
sharded over all of them. Each process builds the same inputs and places its
own shards (``jax.make_array_from_callback``); results are gathered with
``multihost_utils.process_allgather``; only process 0 writes the folder, which
must be on a file system every host sees for ``--resume``.

The persistent compilation cache (``JAX_COMPILATION_CACHE_DIR``, default
``~/.cache/elbow_jax/jax``) makes a repeated sweep of the same shapes skip the
compile.
"""

from __future__ import annotations

import os
import sys


def _usable_cores() -> int:
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def _configure_host_devices(n_devices: int | None = None) -> str | None:
    """Ask XLA for ``n_devices`` CPU devices (default: one per usable core); runs before JAX is imported.

    Used by ``python -m elbow_jax.sweep`` / ``python sweep.py`` only (importing
    this module imports JAX, too late for the flag); a library user sets
    ``XLA_FLAGS`` before importing JAX instead.

    Appends ``--xla_force_host_platform_device_count`` to ``XLA_FLAGS`` unless
    that flag is already there or JAX is already imported (then nothing
    changes). Harmless on accelerators (it only shapes the host platform).
    Returns the flag it added, or None.
    """
    if "jax" in sys.modules:
        return None
    flags = os.environ.get("XLA_FLAGS", "")
    if "--xla_force_host_platform_device_count" in flags:
        return None
    flag = f"--xla_force_host_platform_device_count={n_devices or _usable_cores()}"
    os.environ["XLA_FLAGS"] = (flags + " " + flag).strip()
    return flag


def _devices_from_argv(argv) -> int | None:
    """The value of ``--devices N`` in ``argv`` if it is a positive integer (checked again by the parser)."""
    for i, arg in enumerate(argv):
        value = arg.split("=", 1)[1] if arg.startswith("--devices=") else (
            argv[i + 1] if arg == "--devices" and i + 1 < len(argv) else None)
        if value is not None:
            try:
                return int(value) if int(value) >= 1 else None
            except ValueError:
                return None
    return None


if __name__ == "__main__":  # `python -m elbow_jax.sweep`: host devices must be set before JAX loads
    _configure_host_devices(_devices_from_argv(sys.argv[1:]))

import argparse  # noqa: E402
import csv  # noqa: E402
import collections  # noqa: E402
import dataclasses  # noqa: E402
import functools  # noqa: E402
import hashlib  # noqa: E402
import io as _stdio  # noqa: E402
import itertools  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import shutil  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any, Callable, Mapping, Sequence  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import Mesh, NamedSharding, PartitionSpec  # noqa: E402

from elbow_jax import agents, evaluate, stats  # noqa: E402
from elbow_jax.agents.dqn import DQNConfig  # noqa: E402
from elbow_jax.io import (config_from_dict, config_to_dict, package_versions,  # noqa: E402
                          write_bytes_atomic, write_json_atomic, write_text_atomic)
from elbow_jax.references import Constant  # noqa: E402

FORMAT = "elbow_jax.sweep/2"  # /2: any learner ("learner", "learner_config"); /1 folders are DQN sweeps
READABLE_FORMATS = ("elbow_jax.sweep/1", FORMAT)
MESH_AXIS = "runs"

DEFAULT_LEARNER = "dqn"
#: Grid order of the settings the first sweeps knew (kept so old folders keep their run order);
#: a learner's other traced fields follow in ``HParams`` order, then the env's.
_ORDER = ("alpha", "beta", "n_actions", "lr", "gamma", "torque_max", "theta_desired", "eps_decay", "double_dqn")
#: Env fields that are fixed by the learner's static ``Config`` (horizon, network width) or not numbers.
_ENV_FIXED = ("max_steps_in_episode", "max_actions", "integrator")
#: Per-run result columns (besides settings, run, point, seed, batch): units in the names.
#: Final greedy policy (``evaluate.metrics`` of ``policy(state, config, "final")``) ...
FINAL_METRICS = ("mste", "steady_state_mse", "settling_time_s", "sum_abs_tau", "overshoot_rad",
                 "total_variation", "n_switches", "greedy_return", "final_return")
#: ... and the best parameters of the in-scan greedy evaluation (``policy(state, config, "best")``).
BEST_METRICS = ("best_mste", "best_sum_abs_tau", "best_greedy_return", "best_eval_return", "best_episode")
METRICS = FINAL_METRICS + BEST_METRICS
HISTORY_KEYS = ("episode_return", "loss", "epsilon", "mste")  # the DQN's; a learner's own keys are all kept
_EVAL_NAMES = {"mste": "mste", "steady_state_mse": "steady_state_mse", "settling_time_s": "settling_time",
               "sum_abs_tau": "sum_abs_tau", "overshoot_rad": "overshoot", "total_variation": "total_variation",
               "n_switches": "n_switches", "greedy_return": "episode_return"}
_BEST_EVAL_NAMES = {"best_mste": "mste", "best_sum_abs_tau": "sum_abs_tau", "best_greedy_return": "episode_return"}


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


def point_hparams(config, point: Mapping[str, Any], learner: str = DEFAULT_LEARNER):
    """The validated ``HParams`` of one grid point (``ValueError`` names a bad value)."""
    return agents.get(learner).make_hparams(config, **{k: point[k] for k in settings(learner, config)})


def stack_hparams(config, runs: Sequence[Mapping[str, Any]], learner: str = DEFAULT_LEARNER):
    """The runs' ``HParams`` stacked on a leading axis (NumPy leaves, float32/int32/bool)."""
    points = sorted({r["point"] for r in runs})
    by_point = {p: point_hparams(config, next(r for r in runs if r["point"] == p), learner) for p in points}
    stacked = jax.tree.map(lambda *xs: _canonical(np.stack([np.asarray(x) for x in xs])),
                           *[by_point[p] for p in points])
    index = np.array([points.index(r["point"]) for r in runs])
    return jax.tree.map(lambda x: x[index], stacked)


# ----------------------------------------------------------------------------------------------
# Memory and batches.
# ----------------------------------------------------------------------------------------------

def n_params(config: DQNConfig) -> int:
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


def default_chunk(n_episodes: int) -> int:
    """Episodes per chunk: the largest divisor of ``n_episodes`` not above a tenth of it (at least 1)."""
    target = max(1, n_episodes // 10)
    return max(d for d in range(1, target + 1) if n_episodes % d == 0)


def _mb(n_bytes: float) -> str:
    if n_bytes < 2**20:
        return f"{n_bytes / 2**10:.0f} KB"
    return f"{n_bytes / 2**20:.1f} MB" if n_bytes < 2**30 else f"{n_bytes / 2**30:.2f} GB"


# ----------------------------------------------------------------------------------------------
# Compile counting.
# ----------------------------------------------------------------------------------------------

_LOWER_EVENT = "/jax/core/compile/jaxpr_to_mlir_module_duration"
_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"


class CompileCounter:
    """Counts lowerings and XLA compilations per function name while active (``jax.monitoring``).

    ``with CompileCounter() as cc: ...`` then ``cc.lowerings("sweep_chunk")``.
    A jitted function lowers once per new input signature, so a recompile shows
    up here whether or not the persistent cache then serves the executable.
    """

    def __init__(self):
        self.lowered: collections.Counter = collections.Counter()
        self.compiled: collections.Counter = collections.Counter()

    def _listen(self, event, duration, **kwargs):
        del duration
        name = str(kwargs.get("fun_name", "?"))
        if event == _LOWER_EVENT:
            self.lowered[name] += 1
        elif event == _COMPILE_EVENT:
            self.compiled[name] += 1

    def __enter__(self):
        jax.monitoring.register_event_duration_secs_listener(self._listen)
        return self

    def __exit__(self, *exc):
        from jax._src import monitoring

        monitoring.unregister_event_duration_listener(self._listen)
        return False

    def lowerings(self, name_part: str) -> int:
        return sum(n for k, n in self.lowered.items() if name_part in k)

    def compilations(self, name_part: str) -> int:
        return sum(n for k, n in self.compiled.items() if name_part in k)


# ----------------------------------------------------------------------------------------------
# The compiled programs.
# ----------------------------------------------------------------------------------------------

@dataclasses.dataclass
class _Programs:
    learner: str
    config: Any
    init_one: Callable
    chunk_fn: Callable
    evaluate_fn: Callable
    history_keys: tuple
    compiled: dict  # (padded size, chunk) -> compiled training chunk
    split: Any = None  # HParamsSplit: the leaves the chunk is vmapped over


def _evaluation(agent, config):
    """``(state, hparams) -> metrics`` of one run: the final and the best greedy policy, and the in-scan record."""
    steps = config.steps_per_episode

    def one(ts, hp):
        gamma = getattr(hp, "gamma", 0.99)
        out = {}
        for which in ("final", "best"):
            traj = evaluate.rollout(agent.policy(ts, config, which), hp.env, jax.random.PRNGKey(0), n_steps=steps)
            out[which] = evaluate.metrics(traj, gamma)
        best = ts.best
        out["in_scan"] = {"eval_return": best.eval_return, "eval_mste": best.eval_mste, "episode": best.episode}
        return out

    return one


@dataclasses.dataclass(frozen=True, eq=False)
class HParamsSplit:
    """Which ``HParams`` leaves vary across a sweep's grid, and the values of those that do not.

    The training chunk is vmapped over the varying leaves only (``in_axes`` from
    the grid); the constant leaves are closed over as compile-time constants,
    so a flag the grid does not vary (``double_dqn``, ``huber``) stays a real
    branch of its ``lax.cond`` / ``jnp.where`` (XLA folds it), not a select
    that pays for both sides.
    """

    treedef: Any
    varies: tuple[bool, ...]
    constants: tuple  # one NumPy array per leaf that does not vary, None where it does

    @staticmethod
    def of(stacked) -> "HParamsSplit":
        """From the ``HParams`` of every grid point stacked on a leading axis (:func:`stack_hparams`)."""
        leaves, treedef = jax.tree.flatten(stacked)

        def same(x):
            x = np.asarray(x)
            eq = x == x[:1]
            if np.issubdtype(x.dtype, np.floating):
                eq |= np.isnan(x) & np.isnan(x[:1])
            return bool(np.all(eq))

        varies = tuple(not same(x) for x in leaves)
        constants = tuple(None if v else np.asarray(x)[0] for x, v in zip(leaves, varies))
        return HParamsSplit(treedef, varies, constants)

    def _key(self):
        return (self.treedef, self.varies, tuple(None if c is None else (c.dtype.str, c.shape, c.tobytes())
                                                 for c in self.constants))

    def __hash__(self):
        return hash(self._key())

    def __eq__(self, other):
        return isinstance(other, HParamsSplit) and self._key() == other._key()

    def batched(self, stacked) -> list:
        """The varying leaves of stacked ``HParams`` (what the training chunk takes)."""
        return [x for x, v in zip(jax.tree.leaves(stacked), self.varies) if v]

    def merge(self, varying):
        """One run's ``HParams`` from its varying leaves and the constants."""
        it = iter(varying)
        return jax.tree.unflatten(self.treedef, [next(it) if v else c for v, c in zip(self.varies, self.constants)])

    def names(self) -> list[str]:
        """Key paths of the varying leaves (for logs)."""
        paths = jax.tree_util.tree_flatten_with_path(jax.tree.unflatten(self.treedef, list(self.varies)))[0]
        return [jax.tree_util.keystr(p) for (p, _), v in zip(paths, self.varies) if v]


@functools.lru_cache(maxsize=16)
def _programs(learner: str, config, mesh: Mesh, split: HParamsSplit) -> _Programs:
    """The jitted init, training chunk and evaluation of ``learner`` for ``config`` on ``mesh`` (memoized).

    The memo only avoids retracing when one process runs several sweeps of the
    same config and grid; it holds no results.
    """
    agent = agents.get(learner)
    _, init, run = agent.make_train(config)
    shard = NamedSharding(mesh, PartitionSpec(MESH_AXIS))

    def sweep_chunk(state, varying, first_episode, n_episodes):
        """``n_episodes`` (static) more episodes of every run; ``first_episode`` is shared (unbatched).

        ``varying``: the batched leaves of :class:`HParamsSplit`; the others are constants.
        """
        def one(ts, var):
            return run(ts, split.merge(var), first_episode, n_episodes)

        return jax.vmap(one)(state, varying)

    one_eval = _evaluation(agent, config)

    def sweep_evaluate(state, hparams):
        """Greedy-policy metrics of every run (vmapped :func:`elbow_jax.evaluate.metrics`)."""
        return jax.vmap(one_eval)(state, hparams)

    hp = agent.make_hparams(config)
    state = jax.eval_shape(init, jax.random.PRNGKey(0), hp)
    history_keys = tuple(jax.eval_shape(lambda s: run(s, hp, 0, 1)[1], state))
    chunk_fn = jax.jit(sweep_chunk, static_argnums=3, donate_argnums=0, out_shardings=shard)
    return _Programs(learner, config, jax.jit(init), chunk_fn, jax.jit(sweep_evaluate), history_keys, {}, split)


def grid_split(spec: "SweepSpec") -> HParamsSplit:
    """The :class:`HParamsSplit` of a resolved spec's grid (one ``HParams`` per grid point, no seeds)."""
    points = [{"point": p, **pt} for p, pt in enumerate(grid_points(spec.grid, spec.learner, spec.config))]
    return HParamsSplit.of(stack_hparams(spec.config, points, spec.learner))


def _compiled_chunk(programs: _Programs, state, hparams, chunk: int):
    key = (jax.tree.leaves(state)[0].shape[0], chunk)
    if key not in programs.compiled:
        programs.compiled[key] = programs.chunk_fn.lower(state, hparams, 0, chunk).compile()
    return programs.compiled[key]


def _put(tree, mesh: Mesh):
    """NumPy leaves with a leading run axis -> global arrays sharded over ``mesh`` (multi-host safe)."""
    shard = NamedSharding(mesh, PartitionSpec(MESH_AXIS))

    def one(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, shard, lambda idx: x[idx])

    return jax.tree.map(one, tree)


def _fetch(tree):
    """Global arrays -> NumPy on every process."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    return jax.tree.map(lambda x: np.asarray(multihost_utils.process_allgather(x, tiled=True)), tree)


def _pad(tree, n: int):
    """Pad the leading axis to ``n`` with copies of the last entry."""
    def one(x):
        x = np.asarray(x)
        return x if x.shape[0] == n else np.concatenate([x, np.repeat(x[-1:], n - x.shape[0], axis=0)])

    return jax.tree.map(one, tree)


def _initial_state(programs: _Programs, hparams, seeds):
    """Each run's ``init(PRNGKey(seed), hparams)`` (one compile of the unbatched init), stacked in NumPy."""
    states = []
    for i, seed in enumerate(seeds):
        hp = jax.tree.map(lambda x: x[i], hparams)
        states.append(jax.device_get(programs.init_one(jax.random.PRNGKey(int(seed)), hp)))
    return jax.tree.map(lambda *xs: np.stack(xs), *states)


# ----------------------------------------------------------------------------------------------
# The sweep.
# ----------------------------------------------------------------------------------------------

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
    """

    grid: Mapping[str, Sequence]
    seeds: int
    config: Any = None
    chunk: int | None = None
    learner: str = DEFAULT_LEARNER

    def resolved(self) -> "SweepSpec":
        """Grid filled and typed, ``max_actions`` and ``chunk`` set; ``ValueError`` on a bad value."""
        agent = agents.get(self.learner)
        base = agent.config() if self.config is None else self.config
        if not isinstance(base, agent.Config):
            raise ValueError(f"config is a {type(base).__name__}, not {self.learner}'s Config")
        grid = full_grid(self.grid, self.learner, base)
        if not isinstance(self.seeds, int) or self.seeds < 1:
            raise ValueError(f"seeds must be a positive integer, got {self.seeds!r}")
        config = run_config(base, grid, self.learner)
        chunk = default_chunk(config.n_episodes) if self.chunk is None else self.chunk
        if chunk < 1 or config.n_episodes % chunk:
            raise ValueError(f"chunk must be a positive divisor of the {config.n_episodes} episodes, got {chunk}")
        for point in grid_points(grid, self.learner, config):
            point_hparams(config, point, self.learner)
        return SweepSpec(grid, self.seeds, config, chunk, self.learner)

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
                "seeds": self.seeds, "learner_config": config_to_dict(self.config), "chunk": self.chunk}

    @staticmethod
    def from_json(d: Mapping) -> "SweepSpec":
        """Inverse of :meth:`to_json`; sweeps written before the learner registry (``dqn_config``) load as DQN."""
        learner = str(d.get("learner", DEFAULT_LEARNER))
        config = config_from_dict(d["learner_config"] if "learner_config" in d else d["dqn_config"], learner)
        return SweepSpec(d["grid"], int(d["seeds"]), config, d["chunk"], learner).resolved()

    def fingerprint(self) -> str:
        return hashlib.sha256(json.dumps(self.to_json(), sort_keys=True).encode()).hexdigest()[:16]


@dataclasses.dataclass
class SweepResult:
    """What :func:`run_sweep` returns (every array over runs in run order).

    Attributes:
      spec: the resolved :class:`SweepSpec`.
      rows: one dict per run: run, point, seed, batch, settings, :data:`METRICS`, train_time_s.
      histories: ``{key: (n_runs, n_episodes)}`` training curves (every key of the learner's history).
      params: the trained (``"final"``) policy parameters, ``agent.select_params(state, "final")``
        with a leading run axis (the DQN's: ``(n_runs, n_params)`` flat vectors,
        :func:`elbow_jax.agents.dqn.params_tree` gives the flax tree).
      best_params: the same for the best parameters of the in-scan greedy evaluation.
      timings: ``compile_s`` (chunk compile, this process), ``train_s`` per batch, ``eval_s``, ``wall_s``.
      lowerings: lowerings of the training chunk in this call (1 for a whole sweep; 0 if memoized).
      batch_size, padded_size, n_devices: the batch plan used.
    """

    spec: SweepSpec
    rows: list
    histories: dict
    params: Any
    timings: dict
    lowerings: int
    batch_size: int
    padded_size: int
    n_devices: int
    best_params: Any = None

    @property
    def q_params(self):
        """The DQN's name for :attr:`params`."""
        return self.params


def _log_stderr(msg: str) -> None:
    if jax.process_index() == 0:
        print(msg, file=sys.stderr, flush=True)


def _batch_path(out: Path, kind: str, b: int) -> Path:
    return out / kind / f"batch_{b:04d}.npz"


def _save_npz(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    if jax.process_index() != 0:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = _stdio.BytesIO()
    np.savez(buf, **arrays)
    write_bytes_atomic(path, buf.getvalue())


def _load_npz(path: Path) -> dict:
    with np.load(path, allow_pickle=False) as f:
        return {k: f[k] for k in f.files}


def _params_of(programs: _Programs, state, which: str):
    return jax.vmap(lambda ts: agents.get(programs.learner).select_params(ts, which))(state)


def _train_batch(programs: _Programs, spec: SweepSpec, mesh: Mesh, runs: list, padded: int,
                 out: Path | None, b: int, n_batches: int, fingerprint: str, progress: bool,
                 on_chunk: Callable | None, timings: dict) -> dict:
    """Train one batch of runs (checkpointing after every chunk) and evaluate it."""
    config, chunk = spec.config, spec.chunk
    keys = programs.history_keys
    n_real, n_chunks = len(runs), config.n_episodes // chunk
    hp_np = _pad(stack_hparams(config, runs, spec.learner), padded)
    seeds = [r["seed"] for r in runs]
    ckpt = None if out is None else _batch_path(out, "checkpoints", b)
    history = {k: np.zeros((n_real, 0), np.float32) for k in keys}
    done, train_s = 0, 0.0
    if ckpt is not None and ckpt.is_file():
        saved = _load_npz(ckpt)
        if str(saved["fingerprint"]) != fingerprint:
            raise ValueError(f"checkpoint {ckpt} was written by another sweep")
        treedef = jax.tree.structure(jax.eval_shape(programs.init_one, jax.random.PRNGKey(0),
                                                    jax.tree.map(lambda x: x[0], hp_np)))
        state_np = jax.tree.unflatten(treedef, [saved[f"state_{i}"] for i in range(treedef.num_leaves)])
        history = {k: saved[f"hist_{k}"] for k in keys}
        done, train_s = int(saved["episodes_done"]), float(saved["train_time_s"])
    else:
        state_np = _initial_state(programs, hp_np, seeds)
    hp = _put(hp_np, mesh)
    hp_var = _put(programs.split.batched(hp_np), mesh)
    state = _put(_pad(state_np, padded), mesh)

    if not programs.compiled.get((padded, chunk)):
        t0 = time.perf_counter()
        _compiled_chunk(programs, state, hp_var, chunk)
        timings["compile_s"] = timings.get("compile_s", 0.0) + time.perf_counter() - t0
        _log_stderr(f"compiled the training chunk ({padded} runs x {chunk} episodes) in "
                    f"{time.perf_counter() - t0:.1f} s")
    compiled = _compiled_chunk(programs, state, hp_var, chunk)

    from tqdm.auto import tqdm

    bar = tqdm(total=n_chunks, initial=done // chunk, unit="chunk", file=sys.stderr, dynamic_ncols=True,
               desc=f"batch {b + 1}/{n_batches} ({n_real} runs)", disable=not progress or jax.process_index() != 0)
    try:
        for c in range(done // chunk, n_chunks):
            t0 = time.perf_counter()
            state, hist = compiled(state, hp_var, c * chunk)
            hist = _fetch(hist)
            train_s += time.perf_counter() - t0
            history = {k: np.concatenate([history[k], np.asarray(hist[k])[:n_real]], axis=1) for k in keys}
            done = (c + 1) * chunk
            if ckpt is not None and done < config.n_episodes:
                state_host = jax.tree.map(lambda x: np.asarray(x)[:n_real], _fetch(state))
                arrays = {f"state_{i}": leaf for i, leaf in enumerate(jax.tree.leaves(state_host))}
                arrays.update({f"hist_{k}": v for k, v in history.items()})
                _save_npz(ckpt, {**arrays, "episodes_done": np.int64(done), "train_time_s": np.float64(train_s),
                                 "fingerprint": np.str_(fingerprint)})
            bar.update(1)
            bar.set_postfix(episodes=done, ret=f"{np.nanmean(history['episode_return'][:, -1]):.1f}")
            if on_chunk is not None:
                on_chunk(b, c)
    finally:
        bar.close()

    t0 = time.perf_counter()
    metrics = _fetch(programs.evaluate_fn(state, hp))
    params = {which: jax.tree.map(lambda x: np.asarray(x)[:n_real], _fetch(_params_of(programs, state, which)))
              for which in ("final", "best")}
    timings["eval_s"] = timings.get("eval_s", 0.0) + time.perf_counter() - t0
    result = {"run": np.array([r["run"] for r in runs]), "train_time_s": np.float64(train_s),
              **{f"hist_{k}": v for k, v in history.items()}}
    for which, tree in params.items():
        result.update({f"params_{which}_{i}": leaf for i, leaf in enumerate(jax.tree.leaves(tree))})
    for col, name in _EVAL_NAMES.items():
        result[f"metric_{col}"] = np.asarray(metrics["final"][name], np.float64)[:n_real]
    for col, name in _BEST_EVAL_NAMES.items():
        result[f"metric_{col}"] = np.asarray(metrics["best"][name], np.float64)[:n_real]
    result["metric_best_eval_return"] = np.asarray(metrics["in_scan"]["eval_return"], np.float64)[:n_real]
    result["metric_best_episode"] = np.asarray(metrics["in_scan"]["episode"], np.float64)[:n_real]
    result["metric_final_return"] = np.asarray(history["episode_return"][:, -1], np.float64)
    return result


def _upgrade_part(part: dict) -> dict:
    """A finished batch written before the learner registry (DQN ``q_params``, no best parameters)."""
    if "q_params" in part and "params_final_0" not in part:
        part = {**part, "params_final_0": part["q_params"], "params_best_0": part["q_params"]}
    return part


def _params_tree(programs: _Programs, parts: list, which: str):
    """The ``which`` params of every batch, concatenated over runs, as the learner's pytree."""
    agent = agents.get(programs.learner)
    hp = agent.make_hparams(programs.config)
    shape = jax.eval_shape(lambda: agent.select_params(programs.init_one(jax.random.PRNGKey(0), hp), which))
    treedef = jax.tree.structure(shape)
    leaves = [np.concatenate([p[f"params_{which}_{i}"] for _, p in parts]) for i in range(treedef.num_leaves)]
    return jax.tree.unflatten(treedef, leaves)


def run_sweep(spec: SweepSpec, out: str | Path | None = None, devices=None, max_batch: int | None = None,
              batch_size: int | None = None, progress: bool = True, on_chunk: Callable | None = None,
              log: Callable[[str], None] = _log_stderr) -> SweepResult:
    """Train and evaluate every run of ``spec``; write batches into ``out`` as they finish.

    ``devices``: the devices to shard over (default ``jax.devices()``).
    ``batch_size``: runs per compiled call (default from memory and
    ``max_batch``, see :func:`plan_batches`). ``on_chunk(batch, chunk)`` is
    called after every chunk (raise ``KeyboardInterrupt`` there to stop).
    With ``out``, finished batches in ``out/batches`` are loaded, not rerun,
    and a batch's checkpoint resumes it; ``out`` must hold this sweep (see
    :func:`main`). Returns a :class:`SweepResult`; writes no summary or figures
    (:func:`write_outputs` does).
    """
    t_start = time.perf_counter()
    spec = spec.resolved()
    devices = list(jax.devices() if devices is None else devices)
    mesh = Mesh(np.array(devices), (MESH_AXIS,))
    runs = spec.runs()
    mem = memory_per_run(spec.config, spec.learner)
    budget, budget_from = memory_budget(devices)
    if batch_size is None:
        batch_size = plan_batches(len(runs), len(devices), mem["total"], budget, max_batch)
    padded = padded_size(batch_size, len(devices))
    batches = [runs[i:i + batch_size] for i in range(0, len(runs), batch_size)]
    out = None if out is None else Path(out)
    n_points = len(runs) // spec.seeds
    log(f"sweep ({spec.learner}): {n_points} setting(s) x {spec.seeds} seed(s) = {len(runs)} runs on "
        f"{len(devices)} {devices[0].platform} device(s); {spec.config.n_episodes} episodes x "
        f"{spec.config.steps_per_episode} steps x {getattr(spec.config, 'n_envs', 1)} env(s), "
        f"chunks of {spec.chunk} episodes")
    log(f"memory: about {_mb(mem['total'])} per run (replay buffer {_mb(mem['replay'])}), "
        f"{_mb(mem['total'] * len(runs))} for all {len(runs)} runs; budget "
        f"{'unknown' if budget is None else _mb(budget)} ({budget_from}): {len(batches)} batch(es) of "
        f"{batch_size} run(s), {_mb(mem['total'] * padded)} each"
        + (f" (padded to {padded} for {len(devices)} devices)" if padded != batch_size else ""))

    split = grid_split(spec)
    programs = _programs(spec.learner, spec.config, mesh, split)
    log(f"batched hyperparameters: {', '.join(split.names()) or 'none (seeds only)'}; the others are constants")
    timings: dict = {"train_s": []}
    fingerprint = spec.fingerprint()
    parts = []
    with CompileCounter() as counter:
        for b, batch_runs in enumerate(batches):
            done_path = None if out is None else _batch_path(out, "batches", b)
            if done_path is not None and done_path.is_file():
                part = _upgrade_part(_load_npz(done_path))
                if not np.array_equal(part["run"], [r["run"] for r in batch_runs]):
                    raise ValueError(f"{done_path} holds other runs than batch {b} of this sweep")
                log(f"batch {b + 1}/{len(batches)}: already done, loaded")
            else:
                part = _train_batch(programs, spec, mesh, batch_runs, padded, out, b, len(batches), fingerprint,
                                    progress, on_chunk, timings)
                if out is not None:
                    _save_npz(done_path, part)
                    ckpt = _batch_path(out, "checkpoints", b)
                    if ckpt.is_file() and jax.process_index() == 0:
                        ckpt.unlink()
                log(f"batch {b + 1}/{len(batches)}: {len(batch_runs)} runs trained in "
                    f"{float(part['train_time_s']):.1f} s")
            timings["train_s"].append(float(part["train_time_s"]))
            parts.append((b, part))
            if out is not None and jax.process_index() == 0:
                write_results_csv(out / "results.csv", _rows(spec, runs, parts))
    timings["wall_s"] = time.perf_counter() - t_start
    rows = _rows(spec, runs, parts)
    histories = {k: np.concatenate([p[f"hist_{k}"] for _, p in parts]) for k in programs.history_keys}
    return SweepResult(spec, rows, histories, _params_tree(programs, parts, "final"), timings,
                       counter.lowerings("sweep_chunk"), batch_size, padded, len(devices),
                       _params_tree(programs, parts, "best"))


def _rows(spec: SweepSpec, runs: list, parts: list) -> list[dict]:
    names = spec.settings
    rows = []
    for b, part in parts:
        for j, r in enumerate(part["run"]):
            run = runs[int(r)]
            row = {"run": run["run"], "point": run["point"], "seed": run["seed"], "batch": b}
            row.update({k: run[k] for k in names})
            row.update({m: float(part[f"metric_{m}"][j]) for m in METRICS if f"metric_{m}" in part})
            row["train_time_s"] = float(part["train_time_s"])
            rows.append(row)
    return sorted(rows, key=lambda row: row["run"])


# ----------------------------------------------------------------------------------------------
# Tables and files.
# ----------------------------------------------------------------------------------------------

def _csv_text(rows: list[dict]) -> str:
    buf = _stdio.StringIO()
    if rows:
        writer = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (repr(v) if isinstance(v, float) else int(v) if isinstance(v, bool) else v)
                             for k, v in row.items()})
    return buf.getvalue()


def write_results_csv(path: Path, rows: list[dict]) -> None:
    """``results.csv``: a row per run (booleans as 0/1, floats at full precision, NaN as ``nan``)."""
    write_text_atomic(path, _csv_text(rows))


def read_csv(path) -> list[dict]:
    """Rows of a CSV written here, numbers parsed (ints stay ints)."""
    def parse(v: str):
        try:
            return int(v)
        except ValueError:
            return float(v)

    with open(path, newline="") as f:
        return [{k: parse(v) for k, v in row.items()} for row in csv.DictReader(f)]


_NOT_SETTINGS = frozenset({"run", "point", "seed", "batch", "train_time_s", *METRICS})


def _setting_names(row: Mapping) -> list[str]:
    return [k for k in row if k not in _NOT_SETTINGS]


def summarize(rows: list[dict]) -> list[dict]:
    """Per grid point over its seeds: settings, ``n_seeds``, ``settled`` and for each metric
    ``<metric>_mean``, ``_std``, ``_ci95`` (half-width), ``_iqm`` (NaN entries left out)."""
    by_point: dict[int, list[dict]] = collections.defaultdict(list)
    for row in rows:
        by_point[row["point"]].append(row)
    out = []
    for p in sorted(by_point):
        group = by_point[p]
        s = {"point": p, **{k: group[0][k] for k in _setting_names(group[0])}, "n_seeds": len(group),
             "settled": int(sum(not math.isnan(r["settling_time_s"]) for r in group))}
        for m in METRICS:
            if m in group[0]:
                st = stats.summarize([r[m] for r in group])
                s.update({f"{m}_{k}": st[k] for k in ("mean", "std", "ci95", "iqm")})
        out.append(s)
    return out


def _rank_metric(summary: list[dict]) -> str:
    """``best_mste`` (the best in-scan-evaluated parameters) where the rows have it, else ``mste``."""
    return "best_mste" if summary and "best_mste_mean" in summary[0] else "mste"


def _rank_key(s: Mapping, metric: str):
    tau = s.get(f"{'best_' if metric == 'best_mste' else ''}sum_abs_tau_mean", s["sum_abs_tau_mean"])
    v = s[f"{metric}_mean"]
    return (math.inf if math.isnan(v) else v, tau)


def best_point(summary: list[dict]) -> dict:
    """The grid point with the lowest mean MSTE of its best parameters (``mste`` for rows without them;
    ties: lower mean Σ|τ|)."""
    metric = _rank_metric(summary)
    return min(summary, key=lambda s: _rank_key(s, metric))


def _fmt(v: float, spec: str = ".4g") -> str:
    return "nan" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def _label(point: Mapping, names: Sequence[str]) -> str:
    def value(k):
        v = point[k]
        return str(int(v)) if isinstance(v, bool) else format(v, "g")

    return ", ".join(f"{k}={value(k)}" for k in names) or "(single setting)"


def format_table(summary: list[dict], varied: Sequence[str], top: int = 10) -> str:
    """The terminal table: the ``top`` settings by mean MSTE of their best parameters, then a line naming the best.

    Columns: the best parameters' greedy MSTE (mean ± 95% CI, IQM) and the final
    parameters' MSTE, steady-state MSE, settling time and Σ|τ|.
    """
    metric = _rank_metric(summary)
    ranked = sorted(summary, key=lambda s: _rank_key(s, metric))
    names = list(varied)
    first = "best-params MSTE (rad²) mean ± 95% CI" if metric == "best_mste" else "MSTE (rad²) mean ± 95% CI"
    header = ["rank", *names, first, "IQM", *(["final MSTE"] if metric == "best_mste" else []), "steady MSE",
              "settle (s)", "Σ|τ| (N·m)", "seeds"]
    body = []
    for i, s in enumerate(ranked[:top]):
        cells = [str(i + 1)] + [_label(s, [k]).split("=", 1)[1] for k in names]
        ci = "" if math.isnan(s[f"{metric}_ci95"]) else f" ± {_fmt(s[f'{metric}_ci95'], '.2g')}"
        cells += [f"{_fmt(s[f'{metric}_mean'])}{ci}", _fmt(s[f"{metric}_iqm"])]
        cells += [_fmt(s["mste_mean"])] if metric == "best_mste" else []
        cells += [_fmt(s["steady_state_mse_mean"], ".3g"),
                  _fmt(s["settling_time_s_mean"], ".3g"), _fmt(s["sum_abs_tau_mean"], ".4g"),
                  f"{s['n_seeds']}" + (f" ({s['settled']} settled)" if s["settled"] < s["n_seeds"] else "")]
        body.append(cells)
    widths = [max(len(r[j]) for r in [header, *body]) for j in range(len(header))]
    line = lambda r: "| " + " | ".join(c.ljust(w) for c, w in zip(r, widths)) + " |"  # noqa: E731
    lines = [line(header), "|" + "|".join("-" * (w + 2) for w in widths) + "|", *map(line, body)]
    if len(ranked) > top:
        lines.append(f"... {len(ranked) - top} more in summary.csv")
    b = ranked[0]
    ci = "" if math.isnan(b[f"{metric}_ci95"]) else f" ± {_fmt(b[f'{metric}_ci95'], '.2g')} (95% CI)"
    what = "MSTE of the best parameters" if metric == "best_mste" else "MSTE"
    lines.append(f"best: {_label(b, names)}: {what} {_fmt(b[f'{metric}_mean'])}{ci} rad² over {b['n_seeds']} "
                 f"seed(s), Σ|τ| {_fmt(b['sum_abs_tau_mean'], '.4g')} N·m")
    return "\n".join(lines)


def param_arrays(params, prefix: str) -> dict[str, np.ndarray]:
    """A params pytree with a leading run axis as named arrays: ``prefix`` for one array, else ``prefix/<path>``."""
    leaves = jax.tree_util.tree_leaves_with_path(params)
    if len(leaves) == 1 and not leaves[0][0]:
        return {prefix: np.asarray(leaves[0][1])}
    return {f"{prefix}/{jax.tree_util.keystr(path)}": np.asarray(leaf) for path, leaf in leaves}


def write_outputs(out: Path, result: SweepResult) -> dict:
    """``results.csv``, ``summary.csv``, ``histories.npz``, ``params.npz`` and the figures; returns the summary.

    ``params.npz`` holds ``final`` and ``best`` (``final/<path>`` for a pytree; the DQN's
    ``final`` is also saved as ``q_params``), each with a leading run axis.
    """
    out = Path(out)
    summary = summarize(result.rows)
    if jax.process_index() != 0:
        return {"summary": summary}
    write_results_csv(out / "results.csv", result.rows)
    write_text_atomic(out / "summary.csv", _csv_text(summary))
    _save_npz(out / "histories.npz", {**result.histories, "run": np.array([r["run"] for r in result.rows])})
    arrays = {**param_arrays(result.params, "final"), **param_arrays(result.best_params, "best")}
    if result.spec.learner == "dqn":
        arrays["q_params"] = np.asarray(result.params)
    _save_npz(out / "params.npz", arrays)
    varied = result.spec.varied()
    figures = {}
    try:
        from elbow_jax.plots import sweep as sweep_plots

        figures = sweep_plots.all_figures(out, result.rows, summary, result.histories, varied)
    except Exception as exc:  # a figure must never cost the results
        _log_stderr(f"warning: figures not written: {type(exc).__name__}: {exc}")
    return {"summary": summary, "figures": figures}


# ----------------------------------------------------------------------------------------------
# Command line.
# ----------------------------------------------------------------------------------------------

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
    r = p.add_argument_group("execution")
    r.add_argument("--chunk", type=int, default=None, help="episodes per compiled call (divides --episodes; "
                   "default: the largest divisor <= episodes/10)")
    r.add_argument("--out", default=None, help="run folder (default runs/sweep-<time>); must be new or empty")
    r.add_argument("--resume", default=None, metavar="DIR", help="complete the interrupted sweep in DIR")
    r.add_argument("--max-batch", type=int, default=None, help="at most this many runs per compiled call")
    r.add_argument("--devices", type=int, default=None,
                   help="devices to shard over (default all; on CPU, one host device per usable core)")
    r.add_argument("--distributed", action="store_true", help="call jax.distributed.initialize() (multi-host)")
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
    try:
        config = agent.config(**overrides)
        return SweepSpec(grid, seeds, config, args.chunk, learner).resolved()
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def enable_compilation_cache() -> None:
    """Use JAX's persistent compilation cache (``JAX_COMPILATION_CACHE_DIR``, default ``~/.cache/elbow_jax/jax``).

    Called by the command line only (it changes a process-wide JAX setting).
    """
    if jax.config.jax_compilation_cache_dir is None:
        path = os.environ.get("JAX_COMPILATION_CACHE_DIR") or str(Path.home() / ".cache" / "elbow_jax" / "jax")
        jax.config.update("jax_compilation_cache_dir", path)


def _select_devices(n: int | None, distributed: bool):
    devices = jax.devices()
    if n is None or distributed:
        return devices
    if n > len(devices):
        raise UsageError(f"--devices {n}: only {len(devices)} {devices[0].platform} device(s) available "
                         "(on CPU set XLA_FLAGS=--xla_force_host_platform_device_count before starting)")
    return devices[:n]


def _prepare_folder(args, argv) -> tuple[Path, SweepSpec, int | None, bool]:
    """Validate the flags and the folder; returns ``(out, spec, batch_size, resuming)``. Writes nothing."""
    if args.resume is not None:
        given = [_FLAG_OF.get(k[4:], _flag(k[4:])) if k.startswith("set_") else
                 dict((f"cfg_{f}", fl) for f, fl, _ in _config_fields(args.agent)).get(k, _flag(k))
                 for k, v in vars(args).items()
                 if v is not None and (k.startswith(("set_", "cfg_")) or k in ("seeds", "chunk", "out"))]
        given += ["--agent"] if any(a == "--agent" or a.startswith("--agent=") for a in argv) else []
        if given:
            raise UsageError(f"--resume takes every setting from DIR/config.json; do not pass {' '.join(given)}")
        out = Path(args.resume)
        cfg_path = out / "config.json"
        if not cfg_path.is_file():
            raise UsageError(f"--resume {args.resume}: no sweep there (no config.json)")
        try:
            record = json.loads(cfg_path.read_text())
            if record.get("format") not in READABLE_FORMATS:
                raise ValueError(f"format is {record.get('format')!r}, not {FORMAT!r}")
            spec = SweepSpec.from_json(record["spec"])
            batch_size = int(record["batch_size"])
        except (ValueError, KeyError, TypeError, json.JSONDecodeError) as exc:
            raise UsageError(f"--resume {args.resume}: not a readable sweep folder ({exc})") from None
        return out, spec, batch_size, True
    spec = spec_from_args(args, args.agent)
    out = Path(args.out) if args.out else Path("runs") / time.strftime("sweep-%Y%m%d-%H%M%S")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise UsageError(f"--out {out}: exists and is not an empty folder (use --resume {out} to complete a sweep)")
    return out, spec, None, False


def _resume_learner(argv: Sequence[str]) -> str | None:
    """The learner of the sweep ``--resume DIR`` names (None without ``--resume`` or a readable record)."""
    pre = _Parser(add_help=False, allow_abbrev=False)
    pre.add_argument("--resume", default=None)
    path = pre.parse_known_args(list(argv))[0].resume
    try:
        learner = json.loads((Path(path) / "config.json").read_text())["spec"].get("learner", DEFAULT_LEARNER)
    except (TypeError, OSError, ValueError, KeyError, AttributeError):
        return None
    return learner if learner in agents.names() else None


def main(argv: Sequence[str] | None = None) -> int:
    """The command line (see the module docstring); returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = build_parser(_resume_learner(argv) or _learner_from_argv(argv)).parse_args(argv)
        if args.devices is not None and args.devices < 1:
            raise UsageError(f"--devices must be a positive integer, got {args.devices}")
        if args.max_batch is not None and args.max_batch < 1:
            raise UsageError(f"--max-batch must be a positive integer, got {args.max_batch}")
        out, spec, batch_size, resuming = _prepare_folder(args, argv)
        if args.distributed:
            jax.distributed.initialize()
        devices = _select_devices(args.devices, args.distributed)
    except UsageError as exc:
        print(f"sweep.py: error: {exc}", file=sys.stderr)
        return 2
    if resuming:
        old = json.loads((out / "config.json").read_text())
        if old.get("status") == "complete" and (out / "summary.csv").is_file():
            _log_stderr(f"{out} holds a complete sweep; its table:")
            print(format_table(read_csv(out / "summary.csv"), old.get("varied", [])))
            return 0
    if batch_size is None:
        budget, _ = memory_budget(devices)
        batch_size = plan_batches(len(spec.runs()), len(devices),
                                  memory_per_run(spec.config, spec.learner)["total"], budget, args.max_batch)
    record = {"format": FORMAT, "status": "running", "learner": spec.learner, "spec": spec.to_json(),
              "batch_size": batch_size, "n_runs": len(spec.runs()), "varied": spec.varied(),
              "memory_per_run_bytes": memory_per_run(spec.config, spec.learner), "command": ["sweep.py", *argv],
              "devices": [str(d) for d in devices], "versions": package_versions(),
              "created": time.strftime("%Y-%m-%d %H:%M:%S")}
    if resuming:
        old = json.loads((out / "config.json").read_text())
        record = {**old, "format": FORMAT, "learner": spec.learner, "spec": spec.to_json(), "status": "running",
                  "resumed": [*old.get("resumed", []), time.strftime("%Y-%m-%d %H:%M:%S")]}
    if jax.process_index() == 0:
        out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(out / "config.json", record)
    try:
        result = run_sweep(spec, out, devices=devices, batch_size=batch_size, progress=not args.no_progress)
    except KeyboardInterrupt:
        _log_stderr(f"\ninterrupted: finished batches and the last checkpoint are in {out}; "
                    f"complete with: python sweep.py --resume {out}")
        return 130
    except ValueError as exc:
        print(f"sweep.py: error: {exc}", file=sys.stderr)
        return 2
    if args.no_figures:
        summary = summarize(result.rows)
        if jax.process_index() == 0:
            write_results_csv(out / "results.csv", result.rows)
            write_text_atomic(out / "summary.csv", _csv_text(summary))
    else:
        summary = write_outputs(out, result)["summary"]
    if jax.process_index() == 0:
        record.update(status="complete", timings=result.timings, chunk_lowerings=result.lowerings,
                      padded_size=result.padded_size, finished=time.strftime("%Y-%m-%d %H:%M:%S"),
                      best=_label(best_point(summary), spec.varied()))
        write_json_atomic(out / "config.json", record)
        for sub in ("checkpoints", "batches"):  # the finished sweep's files hold everything they did
            shutil.rmtree(out / sub, ignore_errors=True)
        print(format_table(summary, spec.varied()))
        _log_stderr(f"wrote {out}/: results.csv, summary.csv, config.json, histories.npz, params.npz"
                    + ("" if args.no_figures else ", mste_heatmap.png, tradeoff.png, learning_curves.png"))
    return 0


__all__ = ["SETTINGS", "METRICS", "FINAL_METRICS", "BEST_METRICS", "SweepSpec", "SweepResult", "CompileCounter",
           "settings", "default_settings", "HParamsSplit", "grid_split", "full_grid", "grid_points", "expand_grid", "varied_settings", "stack_hparams",
           "memory_per_run", "memory_budget", "plan_batches", "run_sweep", "enable_compilation_cache", "summarize", "best_point",
           "format_table", "write_outputs", "read_csv", "main"]


if __name__ == "__main__":
    enable_compilation_cache()
    sys.exit(main())
