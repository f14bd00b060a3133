"""One training run of any learner, chunk by chunk, into a run folder (the job behind ``train.py``).

:func:`execute` takes a spec from :func:`elbow_jax.cli.train.resolve`: it compiles ``init`` and the chunked ``run``
of the learner (compile time measured apart; through :mod:`elbow_jax.cli.program_store` when the compilation cache
is on, so that a second start with the same flags loads the exported programs instead of tracing the learner; with
``ELBOW_JAX_CACHE_DIR=''`` or ``ELBOW_JAX_PROGRAM_STORE=0``, :func:`_programs` and :func:`compile_programs`), trains
with a progress bar and an atomic checkpoint after every chunk, evaluates the best and the final greedy parameters,
and writes the folder (:mod:`elbow_jax.io`); the figures and the comparison tables are
:mod:`elbow_jax.cli.run_report`'s.
"""

from __future__ import annotations

import datetime
import functools
import math
import os
import shlex
import sys
import time
from pathlib import Path

from elbow_jax.cli import program_store, run_report

PROG = "train.py"
DEFAULT_CACHE_DIR = Path.home() / ".cache" / "elbow_jax" / "jax_cache"
EXIT_USAGE, EXIT_INTERRUPTED = 2, 130
PROGRESS_KEYS = (("epsilon", "eps", ".3f"), ("episode_return", "return", ".2f"), ("loss", "loss", ".3g"),
                 ("mste", "mste", ".4f"), ("eval_mste", "eval", ".4f"))

# --------------------------------------------------------------------------- runtime setup

def configure_runtime_before_jax() -> str:
    """Pin a single run the fastest way (``elbow_jax.cli.cpu``) if jax is not imported yet."""
    if "jax" in sys.modules:
        return "jax already imported: CPU settings left as they are"
    try:
        from elbow_jax.cli.cpu import configure_cpu
    except ImportError:
        return "elbow_jax.cli.cpu not available: XLA default threading"
    result = configure_cpu(single_run=True)
    return f"configure_cpu(single_run=True): {result}" if result is not None else "configure_cpu(single_run=True)"


def enable_compilation_cache() -> str | None:
    """Turn on JAX's persistent compilation cache (``$ELBOW_JAX_CACHE_DIR``, '' disables it)."""
    import jax

    path = os.environ.get("ELBOW_JAX_CACHE_DIR", str(DEFAULT_CACHE_DIR))
    if not path:
        return None
    try:
        Path(path).mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return path


def chunk_sizes(first_episode: int, n_episodes: int, chunk: int) -> list[int]:
    """Chunk lengths that cover episodes ``first_episode .. n_episodes-1`` on the grid of ``chunk``."""
    sizes, ep = [], first_episode
    while ep < n_episodes:
        n = min(chunk - ep % chunk, n_episodes - ep)
        sizes.append(n)
        ep += n
    return sizes


# --------------------------------------------------------------------------- the run

@functools.lru_cache(maxsize=4)
def _programs(learner, config):
    """Jitted ``(init, run)`` of ``learner`` for ``config``, memoized: a second run in one process reuses the traces
    (the path with the cache off; :mod:`~elbow_jax.cli.program_store` memoizes its own compiled programs)."""
    import jax

    _, init, run = learner.make_train(config)
    return jax.jit(init), jax.jit(run, static_argnums=3)


def compile_programs(init_jit, run_jit, key, hp, sizes=()):
    """``init`` compiled, and ``run`` for each chunk length in ``sizes``: ``init``'s XLA compile runs in a thread
    (XLA releases the GIL) while ``run`` is traced and compiled from ``init``'s output shapes. The same executables
    as compiled one after the other (their optimized HLO differs only in source-line metadata). On 2 quiet cores it
    gained nothing (APG rehab: 13.6 s against 13.54 s sequential; XLA's compile already keeps both cores busy); it
    can only shorten a start where a compile leaves cores idle."""
    import concurrent.futures

    import jax
    import jax.numpy as jnp

    lowered_init = init_jit.lower(key, hp)
    if not sizes:
        return lowered_init.compile(), {}
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        init_future = pool.submit(lowered_init.compile)
        shapes = jax.eval_shape(init_jit, key, hp)
        compiled = {n: run_jit.lower(shapes, hp, jnp.int32(0), n).compile() for n in sorted(set(sizes))}
        return init_future.result(), compiled


def execute(spec: dict, argv_for_record: list[str] | None = None, cpu_note: str = "") -> int:
    """Train, evaluate and write the run folder of a resolved spec; return the exit status.

    Ctrl-C at any point leaves the folder as the last completed write left it
    (every write is atomic; the checkpoint is that of the last finished chunk).
    """
    try:
        return _execute(spec, argv_for_record, cpu_note)
    except KeyboardInterrupt:
        print(f"\n{PROG}: interrupted; the folder is consistent. Continue with: "
              f"python train.py --resume {spec['out']}", file=sys.stderr)
        return EXIT_INTERRUPTED


def _start_record(spec, argv_for_record, cpu_note, cache_dir, io):
    command = [PROG, *(argv_for_record if argv_for_record is not None else sys.argv[1:])]
    record = dict(spec["record"])
    record.update(status="running", chunk_episodes=spec["chunk_episodes"], versions=io.package_versions(),
                  command=shlex.join(command), cpu_setting=cpu_note, compilation_cache=cache_dir,
                  created=datetime.datetime.now().isoformat(timespec="seconds"))
    if spec["stored"] is not None:
        record["created"] = spec["stored"].get("created", record["created"])
        record["resumed"] = [*spec["stored"].get("resumed", []), shlex.join(command)]
    return record


def _postfix(h: dict, done: int) -> dict:
    import numpy as np

    out = {"episode": done}
    for key, label, fmt in PROGRESS_KEYS:
        if key in h:
            vals = np.asarray(h[key])
            vals = vals[np.isfinite(vals)] if key == "eval_mste" else vals
            if vals.size:
                out[label] = format(float(vals[-1]), fmt)
    return out


def _execute(spec: dict, argv_for_record: list[str] | None, cpu_note: str) -> int:
    import jax
    import jax.numpy as jnp
    import numpy as np
    from tqdm import tqdm

    import elbow_jax.io as io

    out: Path = spec["out"]
    learner, config, hp = spec["learner"], spec["config"], spec["hparams"]
    seed, chunk = int(spec["resolved"]["seed"]), spec["chunk_episodes"]
    cache_dir = enable_compilation_cache()
    out.mkdir(parents=True, exist_ok=True)
    record = _start_record(spec, argv_for_record, cpu_note, cache_dir, io)
    io.write_json_atomic(out / io.CONFIG_FILE, record)
    learning_starts = getattr(config, "learning_starts", 0)
    n_transitions = config.n_episodes * config.steps_per_episode * config.n_envs
    if n_transitions < learning_starts:
        print(f"{PROG}: warning: {n_transitions} transitions < --learning-starts {learning_starts}: "
              "no gradient step will be taken", file=sys.stderr)

    key = jax.random.PRNGKey(seed)
    ckpt = out / io.CHECKPOINT_FILE
    resuming = spec["resume"] and ckpt.exists()
    t_compile = time.perf_counter()
    first_sizes = () if resuming else chunk_sizes(0, config.n_episodes, chunk)
    programs = program_store.open_programs(learner, config, hp, key, cache_dir)
    if programs is None:
        init_jit, run_jit = _programs(learner, config)
        init_c, compiled = compile_programs(init_jit, run_jit, key, hp, first_sizes)
    else:
        init_c, compiled = programs.compile_all(first_sizes)
    compile_s = time.perf_counter() - t_compile
    state = init_c(key, hp)
    done, history, prev_train_s = 0, None, 0.0
    if resuming:
        try:
            state, done, history, prev_train_s = io.load_checkpoint(ckpt, state, record["fingerprint"])
        except ValueError as exc:
            print(f"{PROG}: error: --resume {out}: {exc}", file=sys.stderr)
            return EXIT_USAGE
        state = jax.device_put(state)

    sizes = chunk_sizes(done, config.n_episodes, chunk)
    t_compile = time.perf_counter()
    for n in sorted(set(sizes) - set(compiled)):
        compiled[n] = (run_jit.lower(state, hp, jnp.int32(done), n).compile() if programs is None
                       else programs.run(n))
    compile_s += time.perf_counter() - t_compile
    print(f"{learner.name}: compiled in {compile_s:.1f} s (chunks of {sorted(set(sizes))} episodes; "
          f"cache {cache_dir or 'off'}; {program_store.describe(programs)})", file=sys.stderr)

    train_s, budget = 0.0, spec.get("stop_after")
    bar = tqdm(total=config.n_episodes, initial=done, desc=f"train {learner.name}", unit="ep", file=sys.stderr,
               dynamic_ncols=True, mininterval=0.0)
    try:
        for n in sizes:
            if budget is not None and budget <= 0:
                bar.close()
                print(f"{PROG}: stopped after {done}/{config.n_episodes} episodes (--stop-after). "
                      f"Continue with: python train.py --resume {out}", file=sys.stderr)
                return 0
            t0 = time.perf_counter()
            state, h = compiled[n](state, hp, jnp.int32(done))
            h = jax.device_get(h)
            jax.block_until_ready(state)
            train_s += time.perf_counter() - t0
            h = {k: np.asarray(v) for k, v in h.items()}
            history = h if history is None else {k: np.concatenate([history[k], h[k]]) for k in h}
            done += n
            budget = None if budget is None else budget - n
            io.save_checkpoint(ckpt, state, done, history, record["fingerprint"], prev_train_s + train_s)
            bar.update(n)
            bar.set_postfix(_postfix(h, done))
    except KeyboardInterrupt:
        bar.close()
        print(f"\n{PROG}: interrupted after {done}/{config.n_episodes} episodes; the folder is consistent. "
              f"Continue with: python train.py --resume {out}", file=sys.stderr)
        return EXIT_INTERRUPTED
    bar.close()
    train_s += prev_train_s

    t_eval = time.perf_counter()
    params = {w: learner.select_params(state, w) for w in ("best", "final")}
    trees = {w: jax.device_get(learner.params_to_save(p, config)) for w, p in params.items()}
    results = _evaluate(learner, config, hp, trees, seed)
    eval_s = time.perf_counter() - t_eval
    traj, m = results["best"]
    metrics = {k: float(v) for k, v in m.items()}
    metrics["final"] = {k: float(v) for k, v in results["final"][1].items()}
    best_episode = int(np.asarray(state.best.episode))
    metrics.update(policy="best", best_episode=best_episode if best_episode >= 0 else None,
                   train_time_s=train_s, compile_time_s=compile_s, eval_time_s=eval_s,
                   env_steps=n_transitions, env_steps_per_s=n_transitions / train_s if train_s > 0 else None,
                   final_train_episode_mste=float(history["mste"][-1]),
                   final_train_episode_return=float(history["episode_return"][-1]))
    if hasattr(config, "updates_per_step"):
        metrics["gradient_steps"] = _gradient_steps(config)

    io.save_params(out / io.PARAMS_FILE, trees["final"])
    io.save_params(out / io.BEST_PARAMS_FILE, trees["best"])
    io.write_history_csv(out / io.HISTORY_FILE, history)
    figures = run_report.figures(spec, learner, config, hp, history, traj, out) if spec["plots"] else {}
    io.write_json_atomic(out / io.METRICS_FILE, metrics)
    record.update(status="complete", figures=figures,
                  timings={"compile_s": compile_s, "train_s": train_s, "eval_s": eval_s},
                  finished=datetime.datetime.now().isoformat(timespec="seconds"))
    io.write_json_atomic(out / io.CONFIG_FILE, record)
    print(run_report.summary(out, metrics, learner.name) if config.env == "elbow"
          else run_report.arm_summary(out, metrics, learner.name) if config.env == "arm"
          else _patient_cli().run_summary(out, metrics, learner.name))
    if spec["compare"] and config.env == "patient":
        _patient_cli().print_suite(out, learner.name, learner.policy_from_saved(trees["best"], config), hp.env)
    elif spec["compare"] and config.env == "arm":
        run_report.print_arm_comparison(out, learner.name, learner.policy_from_saved(trees["best"], config), hp, seed)
    elif spec["compare"] and (hp.env.task is not None or hp.env.population is not None):
        run_report.print_rehab_suite(out, learner.name, learner.policy_from_saved(trees["best"], config), hp.env,
                           _rollout_env(config))
    elif spec["compare"]:
        run_report.print_comparison(out, learner.name, learner.policy_from_saved(trees["best"], config), hp.env,
                          float(hp.gamma), discrete=_is_discrete(learner, config), env=_rollout_env(config))
    return 0


def _evaluate(learner, config, hp, trees: dict, seed: int) -> dict:
    """``{which: (trajectory, metrics)}`` of one greedy episode per saved parameter set."""
    import jax

    import elbow_jax.env.evaluate as evaluate

    key = jax.random.PRNGKey(seed)
    if config.env == "patient":  # no single trajectory: the means over patients of the training distribution
        scores = _patient_cli().evaluate_run({w: learner.policy_from_saved(t, config) for w, t in trees.items()},
                                             hp.env, seed)
        return {w: (None, m) for w, m in scores.items()}
    if config.env == "arm":
        import elbow_jax.arm.baselines as arm_ctl

        fn = jax.jit(lambda t: _with_metrics(arm_ctl.arm_rollout(learner.policy_from_saved(t, config), hp.env, key),
                                             arm_ctl.arm_metrics, hp.gamma))
    else:
        from elbow_jax.agents.common import rollout_env

        env = rollout_env(config)
        fn = jax.jit(lambda t: evaluate.evaluate(learner.policy_from_saved(t, config), hp.env, key, gamma=hp.gamma,
                                                 env=env))
    return {w: jax.device_get(fn(t)) for w, t in trees.items()}


def _patient_cli():
    import elbow_jax.cli.patient_suite as patient_suite

    return patient_suite


def _with_metrics(traj, metrics_fn, gamma):
    return traj, metrics_fn(traj, gamma)













def _gradient_steps(config) -> int:
    total_steps = config.n_episodes * config.steps_per_episode
    first = max(0, math.ceil(config.learning_starts / config.n_envs) - 1)
    return max(0, total_steps - first) * config.updates_per_step




def _is_discrete(learner, config) -> bool:
    return bool(getattr(learner.module, "is_discrete", lambda c: learner.DISCRETE)(config))


def _rollout_env(config):
    from elbow_jax.agents.common import rollout_env

    return rollout_env(config)

