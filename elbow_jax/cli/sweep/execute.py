"""Execution: the compiled programs, their sharding over devices, chunks of episodes, checkpoints.

The runs of a batch differ only in traced values: the ``HParams`` leaves the
grid varies and the PRNG key. The chunked ``run`` of the learner's
``make_train`` is ``jax.vmap``-ed over (state, varying leaves) with the episode
counter unbatched, the constant leaves closed over (:class:`HParamsSplit`),
and ``jax.jit``-ed once. The run axis is sharded over the devices with a
``NamedSharding`` on a 1-D mesh axis ``"runs"`` (padded with copies of the
last run; padded runs are dropped). After every chunk a batch's state is
checkpointed (``checkpoints/batch_NNNN.npz``, atomic).
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import sys
import time
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

import elbow_jax.agents as agents
import elbow_jax.env.evaluate as evaluate
from elbow_jax.cli.sweep.grid import SweepSpec, grid_points, stack_hparams
from elbow_jax.cli.sweep.results import (_BEST_EVAL_NAMES, _EVAL_NAMES, _batch_path, _load_npz, _log_stderr,
                                     _save_npz)

MESH_AXIS = "runs"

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
    from elbow_jax.agents.common import rollout_env

    steps = config.steps_per_episode
    env = rollout_env(config)  # the run's observation and residual options

    def one(ts, hp):
        gamma = getattr(hp, "gamma", 0.99)
        out = {}
        for which in ("final", "best"):
            traj = evaluate.rollout(agent.policy(ts, config, which), hp.env, jax.random.PRNGKey(0), n_steps=steps,
                                    env=env)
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
        """Greedy-policy metrics of every run (vmapped :func:`elbow_jax.env.evaluate.metrics`)."""
        return jax.vmap(one_eval)(state, hparams)

    hp = agent.make_hparams(config)
    state = jax.eval_shape(init, jax.random.PRNGKey(0), hp)
    history_keys = tuple(jax.eval_shape(lambda s: run(s, hp, 0, 1)[1], state))
    chunk_fn = jax.jit(sweep_chunk, static_argnums=3, donate_argnums=0, out_shardings=shard)
    return _Programs(learner, config, jax.jit(init), chunk_fn, jax.jit(sweep_evaluate), history_keys, {}, split)


def grid_split(spec: "SweepSpec") -> HParamsSplit:
    """The :class:`HParamsSplit` of a resolved spec's grid (one ``HParams`` per grid point, no seeds)."""
    points = [{"point": p, **pt} for p, pt in enumerate(grid_points(spec.grid, spec.learner, spec.config))]
    return HParamsSplit.of(stack_hparams(spec.config, points, spec.learner, spec.task))


def _compiled_chunk(programs: _Programs, state, hparams, chunk: int):
    key = (jax.tree.leaves(state)[0].shape[0], chunk)
    if key not in programs.compiled:
        programs.compiled[key] = programs.chunk_fn.lower(state, hparams, 0, chunk).compile()
    return programs.compiled[key]


def _put(tree, mesh: Mesh):
    """NumPy leaves with a leading run axis -> arrays sharded over ``mesh``."""
    shard = NamedSharding(mesh, PartitionSpec(MESH_AXIS))

    def one(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, shard, lambda idx: x[idx])

    return jax.tree.map(one, tree)


def _fetch(tree):
    """Sharded arrays -> NumPy."""
    return jax.device_get(tree)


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


def _params_of(programs: _Programs, state, which: str):
    return jax.vmap(lambda ts: agents.get(programs.learner).select_params(ts, which))(state)


def _train_batch(programs: _Programs, spec: SweepSpec, mesh: Mesh, runs: list, padded: int,
                 out: Path | None, b: int, n_batches: int, fingerprint: str, progress: bool,
                 on_chunk: Callable | None, timings: dict, saved: dict | None = None) -> dict:
    """Train one batch of runs and evaluate it; returns the batch's part (NumPy arrays, see :func:`part_file`).

    With ``out`` the batch's state is checkpointed after every chunk and an
    existing checkpoint resumes it; ``saved`` (a checkpoint's arrays) resumes it
    where no folder is at hand (a Ray worker).
    """
    config, chunk = spec.config, spec.chunk
    keys = programs.history_keys
    n_real, n_chunks = len(runs), config.n_episodes // chunk
    hp_np = _pad(stack_hparams(config, runs, spec.learner, spec.task), padded)
    seeds = [r["seed"] for r in runs]
    ckpt = None if out is None else _batch_path(out, "checkpoints", b)
    history = {k: np.zeros((n_real, 0), np.float32) for k in keys}
    done, train_s = 0, 0.0
    if saved is None and ckpt is not None and ckpt.is_file():
        saved = _load_npz(ckpt)
    if saved is not None:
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
               desc=f"batch {b + 1}/{n_batches} ({n_real} runs)", disable=not progress)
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


def _params_tree(learner: str, config, parts: list, which: str):
    """The ``which`` params of every batch, concatenated over runs, as the learner's pytree."""
    agent = agents.get(learner)
    hp = agent.make_hparams(config)
    init = agent.make_train(config)[1]
    shape = jax.eval_shape(lambda: agent.select_params(init(jax.random.PRNGKey(0), hp), which))
    treedef = jax.tree.structure(shape)
    leaves = [np.concatenate([p[f"params_{which}_{i}"] for _, p in parts]) for i in range(treedef.num_leaves)]
    return jax.tree.unflatten(treedef, leaves)
