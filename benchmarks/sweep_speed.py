"""Sweep speed: a grid of DQN runs as one vmapped, sharded call against one run and against runs in a row.

One command measures, each part in its own process (each with its own XLA
threading and host-device settings, set before jax is imported):

1. one paper-config run (300 episodes x 300 steps): ``jax.jit(train)``, one
   device, ``elbow_jax.cli.cpu.configure_cpu(single_run=True)`` (what ``train.py`` uses);
2. the README sweep, ``--alpha 1,10 --n-actions 11,21 --seeds 4`` (16 runs,
   paper episode settings), as one call of :func:`elbow_jax.cli.sweep.run_sweep`
   with the command line's default devices (one host device per usable core);
   also with ``PJRT_NPROC=1`` (one-thread XLA pools);
3. the same 16 runs one after another with one compiled ``train`` (measured for
   ``--sequential-runs`` of them, extrapolated to 16 when fewer: the runs have
   the same shapes, so each costs the same);
4. batches of 1, 4, 16 and 64 runs (seeds of the paper config): runs per
   minute and the peak resident memory of the process;
5. the fast mode: the README sweep with 4 envs per run, 75 episodes (the same
   90,000 transitions) and ε decay 0.995^4 per episode;
6. the machine's float32 matrix-multiply rate (jitted 64x64 and 512x512
   products) against the achieved rate of the training step: FLOPs of one
   env step counted analytically (checked against XLA's ``cost_analysis`` of
   one gradient update) times the steps, over the training time.

Train time excludes compile, init and evaluation; wall time is the whole
``run_sweep`` call (init, compile, training, evaluation). Stable-Baselines3:
the per-run time from ``benchmarks/results/train_speed.json`` (scaled per env
step when it was measured at another size), or ``--sb3-seconds``.

    python benchmarks/sweep_speed.py                  # full size (about 20-30 min on 2 cores)
    python benchmarks/sweep_speed.py --quick          # tiny config, a few minutes
    python benchmarks/sweep_speed.py --sequential-runs 16 --sb3-seconds 112

Parts (``--only``): ``base`` (1-6 above), ``scale`` (16-, 64- and 256-run
sweeps of the paper config: time per run, peak RSS, the batches planned
against the memory budget, and 256 runs under a budget of about 64 runs per
batch), ``ray`` (the README sweep on a local Ray instance against the local
backend, side by side; the Ray start counts in its wall time) and ``learners``
(each other learner present, PQN, PPO, TD3, SAC: a 4-seed sweep at its default
config, time per run and median best-params MSTE).

    python benchmarks/sweep_speed.py --only scale ray learners --scale-episodes 20 --out benchmarks/results/sweep_scaling.md

Writes a markdown table to stdout and ``benchmarks/results/sweep_speed.md``
(raw numbers in ``sweep_speed.json``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from _common import RESULTS_DIR, finish, log, emit_json, machine_info, package_versions  # noqa: E402
from sweep_speed_machine import worker_machine  # noqa: E402
from sweep_speed_report import render  # noqa: E402

PAPER_EPISODES, PAPER_STEPS = 300, 300
README_GRID = {"alpha": [1.0, 10.0], "n_actions": [11, 21]}
README_SEEDS = 4
BATCHES = (1, 4, 16, 64)
FAST_N_ENVS = 4


# ----------------------------------------------------------------------------------------------
# Workers.
# ----------------------------------------------------------------------------------------------

def _rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _config(args, n_envs: int = 1):
    from elbow_jax.agents.dqn import DQNConfig

    kw = {} if args.learning_starts is None else {"learning_starts": args.learning_starts}
    return DQNConfig(n_episodes=args.episodes, steps_per_episode=args.steps, n_envs=n_envs, **kw)


def worker_single(args) -> dict:
    """Compile ``train`` once and run the first ``args.runs`` runs of the README grid (or the paper config)."""
    try:
        from elbow_jax.cli.cpu import configure_cpu

        configure_cpu(single_run=True)
    except ImportError:
        pass
    import jax

    jax.config.update("jax_enable_compilation_cache", False)  # compile times must be real
    from elbow_jax.env import evaluate
    from elbow_jax.cli import sweep
    from elbow_jax.agents.dqn import greedy_policy, make_hparams, make_train

    grid = json.loads(args.grid)
    spec = sweep.SweepSpec(grid, args.seeds, _config(args)).resolved()
    runs = sweep.expand_grid(spec.grid, spec.seeds)[: args.runs]
    train = jax.jit(make_train(spec.config)[0])
    hps = [make_hparams(spec.config, **{k: r[k] for k in sweep.SETTINGS}) for r in runs]
    with sweep.CompileCounter() as cc:
        t0 = time.perf_counter()
        compiled = train.lower(jax.random.PRNGKey(0), hps[0]).compile()
        compile_s = time.perf_counter() - t0
        walls, mstes = [], []
        for r, hp in zip(runs, hps):
            t0 = time.perf_counter()
            state, _ = jax.block_until_ready(compiled(jax.random.PRNGKey(r["seed"]), hp))
            walls.append(time.perf_counter() - t0)
            mstes.append(float(evaluate.evaluate(greedy_policy(state.q_params, spec.config), hp.env)[1]["mste"]))
    return {"kind": "single", "runs": len(runs), "compile_s": compile_s, "wall_s": walls, "mste": mstes,
            "train_lowerings": cc.lowerings("jit(train)"), "devices": len(jax.devices()),
            "device": str(jax.devices()[0]), "peak_rss_mb": _rss_mb(), "env_steps": spec.config.n_episodes
            * spec.config.steps_per_episode * spec.config.n_envs}


def worker_sweep(args) -> dict:
    """One :func:`run_sweep` over the grid x seeds (the command line's device setting)."""
    rss_start = _rss_mb()
    import jax

    jax.config.update("jax_enable_compilation_cache", False)
    import numpy as np

    from elbow_jax.cli import sweep

    kw = {} if args.eps_decay is None else {"eps_decay": [args.eps_decay]}
    if args.learner == "dqn":
        config = _config(args, args.n_envs)
    else:
        from elbow_jax import agents

        config = agents.get(args.learner).config(n_episodes=args.episodes)
    spec = sweep.SweepSpec({**json.loads(args.grid), **kw}, args.seeds, config, learner=args.learner)
    rss_import = _rss_mb()
    plan_log = []
    if args.budget_mb is not None:  # a smaller memory budget than half the free RAM: memory-bounded batches
        import elbow_jax.cli.sweep.local as local

        local.memory_budget = lambda devices: (int(args.budget_mb * 2**20), f"--budget-mb {args.budget_mb:g}")
    backend = None
    if args.processes:
        from elbow_jax.cli.sweep.processes import ProcessBackend

        backend = ProcessBackend()
    if args.ray:
        import ray

        from elbow_jax.cli.sweep.ray_backend import RayBackend

        t0 = time.perf_counter()
        ray.init(num_cpus=len(os.sched_getaffinity(0)), include_dashboard=False, log_to_driver=False)
        ray_init_s = time.perf_counter() - t0
        backend = RayBackend()
    with sweep.CompileCounter() as cc:
        t0 = time.perf_counter()
        res = sweep.run_sweep(spec, progress=False, log=plan_log.append, backend=backend)
        if args.ray:
            res.timings["wall_s"] = time.perf_counter() - t0 + ray_init_s  # the Ray start counts
    mste = np.array([r["mste"] for r in res.rows])
    best = np.array([r["best_mste"] for r in res.rows])
    return {"kind": "sweep", "runs": len(res.rows), "devices": res.n_devices, "padded": res.padded_size,
            "batch_size": res.batch_size, "compile_s": res.timings.get("compile_s", 0.0),
            "train_s": sum(res.timings["train_s"]), "eval_s": res.timings.get("eval_s", 0.0),
            "wall_s": res.timings["wall_s"], "lowerings": res.lowerings,
            "compilations": cc.compilations("sweep_chunk"), "mste_mean": float(np.nanmean(mste)),
            "best_mste_median": float(np.nanmedian(best)), "learner": args.learner, "backend": backend.name if backend
            else "local", "n_batches": len(res.timings["train_s"]), "plan": [m for m in plan_log if "memory" in m],
            "mste_min": float(np.nanmin(mste)), "peak_rss_mb": _rss_mb(), "rss_start_mb": rss_start,
            "rss_after_import_mb": rss_import, "estimate_mb": sweep.memory_per_run(res.spec.config, res.spec.learner)["total"]
            * res.padded_size / 2**20, "n_envs": res.spec.config.n_envs, "episodes": res.spec.config.n_episodes,
            "xla_flags": os.environ.get("XLA_FLAGS", ""), "pjrt_nproc": os.environ.get("PJRT_NPROC"),
            "env_steps_per_run": res.spec.config.n_episodes * res.spec.config.steps_per_episode
            * res.spec.config.n_envs}


# ----------------------------------------------------------------------------------------------
# Orchestrator.
# ----------------------------------------------------------------------------------------------


def _run_worker(args_list: list[str], env_extra: dict | None = None) -> dict:
    env = {**os.environ, **(env_extra or {})}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    for k, v in list(env.items()):
        if v is None:
            env.pop(k)
    cmd = [sys.executable, str(Path(__file__).resolve()), *args_list]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    results = [line[7:] for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    if proc.returncode != 0 or not results:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-6:]
        raise RuntimeError(f"worker {' '.join(args_list)} failed (exit {proc.returncode}): " + " | ".join(tail))
    return json.loads(results[-1])


def _sweep_env(extra: dict | None = None) -> dict:
    """The command line's device setting: one host device per usable core (unless XLA_FLAGS has a count)."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "--xla_force_host_platform_device_count" not in flags:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
        flags = (flags + f" --xla_force_host_platform_device_count={cores}").strip()
    return {"XLA_FLAGS": flags, **(extra or {})}


def _size_args(episodes, steps, learning_starts):
    out = ["--episodes", str(episodes), "--steps", str(steps)]
    return out + ([] if learning_starts is None else ["--learning-starts", str(learning_starts)])


def _sb3_per_run(args, episodes, steps) -> tuple[float | None, str]:
    if args.sb3_seconds is not None:
        return args.sb3_seconds, "--sb3-seconds"
    path = RESULTS_DIR / "train_speed.json"
    try:
        res = json.loads(path.read_text())
        walls = [r["wall_s"] for r in res["sb3"]]
        per_step = sum(walls) / len(walls) / (res["episodes"] * res["steps"])
    except (OSError, KeyError, ValueError, ZeroDivisionError, TypeError):
        return None, "no SB3 time (run benchmarks/train_speed.py or pass --sb3-seconds)"
    scaled = res["episodes"] * res["steps"] != episodes * steps
    how = (f"train_speed.json ({res['episodes']}x{res['steps']}, {len(walls)} run(s)"
           + (", scaled per env step)" if scaled else ")"))
    return per_step * episodes * steps, how


def _backends(args, res, steps, learning_starts, episodes, grid) -> None:
    """The README sweep on each backend and one run, alternated ``--repeats`` times (each in its own process)."""
    size = _size_args(args.backend_episodes or episodes, steps, learning_starts)
    res["backend_episodes"] = args.backend_episodes or episodes
    sweep_args = ["--worker", "sweep", "--grid", grid, "--seeds", str(README_SEEDS), *size]
    cases = {"single": (["--worker", "single", "--grid", "{}", "--seeds", "1", "--runs", "1", *size], None),
             "in-process": (sweep_args, _sweep_env()), "processes": ([*sweep_args, "--processes"], _sweep_env()),
             "ray": ([*sweep_args, "--ray"], _sweep_env())}
    res["backends"] = {name: [] for name in cases}
    for rep in range(args.repeats):
        for name, (flags, env) in cases.items():
            log(f"backends, repeat {rep + 1}/{args.repeats}: {name} (load {os.getloadavg()[0]:.1f})")
            res["backends"][name].append(_run_worker(flags, env) if env is not None else _run_worker(flags))


def orchestrate(args) -> dict:
    quick = args.quick
    episodes, steps = (6, 100) if quick else (PAPER_EPISODES, PAPER_STEPS)
    learning_starts = 200 if quick else None
    batch_episodes = args.batch_episodes or episodes
    size = _size_args(episodes, steps, learning_starts)
    grid = json.dumps(README_GRID)
    res = {"machine": machine_info(), "versions": package_versions(), "episodes": episodes, "steps": steps,
           "quick": quick, "started": time.strftime("%Y-%m-%d %H:%M:%S"), "batch_episodes": batch_episodes}
    load = res["machine"]["load_avg_1_5_15"]
    if load and load[0] > 0.5:
        log(f"warning: load average {load}: timings will be noisy")

    parts = set(args.only or PARTS)
    if "scale" in parts:
        _scaling(args, res, steps, learning_starts, episodes)
    if "ray" in parts:
        log("README sweep on a local Ray instance (one task per batch) and the same sweep locally, side by side")
        ray_size = _size_args(args.scale_episodes or episodes, steps, learning_starts)
        res["ray_episodes"] = args.scale_episodes or episodes
        grid_args = ["--worker", "sweep", "--grid", grid, "--seeds", str(README_SEEDS), *ray_size]
        res["ray_local"] = _run_worker(grid_args, _sweep_env())
        res["ray"] = _run_worker([*grid_args, "--ray"], _sweep_env())
    if "backends" in parts:
        _backends(args, res, steps, learning_starts, episodes, grid)
    if "learners" in parts:
        _learners(args, res)
    if "base" not in parts:
        res["finished"] = time.strftime("%Y-%m-%d %H:%M:%S")
        return res
    log(f"one paper-config run ({episodes} x {steps})")
    res["single"] = _run_worker(["--worker", "single", "--grid", "{}", "--seeds", "1", "--runs", "1", *size])
    log("README sweep: 2 alpha x 2 n_actions x 4 seeds = 16 runs, one call")
    res["sweep16"] = _run_worker(["--worker", "sweep", "--grid", grid, "--seeds", str(README_SEEDS), *size],
                                 _sweep_env())
    if not args.skip_variants:
        log("README sweep with PJRT_NPROC=1")
        res["sweep16_nproc1"] = _run_worker(["--worker", "sweep", "--grid", grid, "--seeds", str(README_SEEDS),
                                             *size], _sweep_env({"PJRT_NPROC": "1"}))
    k = min(16, args.sequential_runs or (2 if quick else 4))
    log(f"the same 16 runs one after another: {k} measured" + (", extrapolated to 16" if k < 16 else ""))
    res["sequential"] = _run_worker(["--worker", "single", "--grid", grid, "--seeds", str(README_SEEDS),
                                     "--runs", str(k), *size])
    res["batches"] = []
    bsize = _size_args(batch_episodes, steps, learning_starts)
    for n in BATCHES:
        log(f"batch of {n} run(s) ({batch_episodes} x {steps})")
        res["batches"].append(_run_worker(["--worker", "sweep", "--grid", "{}", "--seeds", str(n), *bsize],
                                          _sweep_env()))
    if not args.skip_fast:
        fast_eps = max(1, round(episodes / FAST_N_ENVS))
        log(f"fast mode: README sweep, {FAST_N_ENVS} envs per run, {fast_eps} episodes, ε decay 0.995^{FAST_N_ENVS}")
        res["fast"] = _run_worker(["--worker", "sweep", "--grid", grid, "--seeds", str(README_SEEDS),
                                   *_size_args(fast_eps, steps, learning_starts), "--n-envs", str(FAST_N_ENVS),
                                   "--eps-decay", repr(0.995**FAST_N_ENVS)], _sweep_env())
    log("matrix-multiply rate and the FLOPs of one update")
    res["machine_rates"] = _run_worker(["--worker", "machine", "--max-actions", "21"])
    res["sb3_per_run_s"], res["sb3_source"] = _sb3_per_run(args, episodes, steps)
    res["finished"] = time.strftime("%Y-%m-%d %H:%M:%S")
    return res


PARTS = ("base", "scale", "ray", "backends", "learners")
SCALE_RUNS = (64, 256)
OTHER_LEARNERS = ("pqn", "ppo", "td3", "sac")


def _scaling(args, res, steps, learning_starts, episodes) -> None:
    """64- and 256-run sweeps (seeds of the paper config): time per run, peak RSS, batches planned."""
    eps = args.scale_episodes or episodes
    size = _size_args(eps, steps, learning_starts)
    res["scale_episodes"] = eps
    res["scale"] = []
    log(f"16 runs ({eps} episodes), the per-run reference of the scaling rows")
    res["scale"].append(_run_worker(["--worker", "sweep", "--grid", "{}", "--seeds", "16", *size], _sweep_env()))
    for n in SCALE_RUNS:
        log(f"{n} runs ({eps} episodes), the default memory plan")
        res["scale"].append(_run_worker(["--worker", "sweep", "--grid", "{}", "--seeds", str(n), *size],
                                        _sweep_env()))
    from elbow_jax.agents.dqn import DQNConfig
    from elbow_jax.cli.sweep.plan import memory_per_run

    per_run = memory_per_run(DQNConfig(n_episodes=eps, steps_per_episode=steps, **(
        {} if learning_starts is None else {"learning_starts": learning_starts})))["total"]
    budget = 64.5 * per_run / 2**20  # MB: room for 64 runs per batch
    log(f"256 runs ({eps} episodes), memory budget {budget:g} MB: memory-bounded batches")
    res["scale"].append(_run_worker(["--worker", "sweep", "--grid", "{}", "--seeds", "256", *size,
                                     "--budget-mb", repr(budget)], _sweep_env()))


def _learners(args, res) -> None:
    """Each other learner present: a 4-seed sweep at its default config (time per run, median quality)."""
    from elbow_jax import agents

    res["learners"] = []
    for name in OTHER_LEARNERS:
        if name not in agents.names():
            continue
        log(f"{name}: 4 seeds, {args.learner_episodes} episodes, its default config")
        try:
            res["learners"].append(_run_worker(["--worker", "sweep", "--grid", "{}", "--seeds", "4", "--learner", name,
                                                "--episodes", str(args.learner_episodes)], _sweep_env()))
        except RuntimeError as err:
            res["learners"].append({"learner": name, "error": str(err)[:300]})


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="tiny config (6 episodes x 100 steps) to check the script")
    p.add_argument("--sequential-runs", type=int, default=None,
                   help="sequential runs measured (default 4, 2 with --quick), extrapolated to 16")
    p.add_argument("--batch-episodes", type=int, default=None, help="episodes of the batch study (default: all)")
    p.add_argument("--sb3-seconds", type=float, default=None, help="SB3 seconds per paper-config run")
    p.add_argument("--skip-fast", action="store_true")
    p.add_argument("--skip-variants", action="store_true", help="skip the PJRT_NPROC=1 sweep")
    p.add_argument("--out", type=Path, default=RESULTS_DIR / "sweep_speed.md")
    # worker mode (internal)
    p.add_argument("--only", nargs="+", choices=PARTS, default=None,
                   help="run only these parts (base: the tables above; scale: 64 and 256 runs; ray; learners)")
    p.add_argument("--scale-episodes", type=int, default=None, help="episodes of the scaling rows (default: all)")
    p.add_argument("--learner-episodes", type=int, default=30, help="episodes of the other learners' rows")
    p.add_argument("--worker", choices=["single", "sweep", "machine"], help=argparse.SUPPRESS)
    p.add_argument("--learner", default="dqn", help=argparse.SUPPRESS)
    p.add_argument("--budget-mb", type=float, default=None, help=argparse.SUPPRESS)
    p.add_argument("--ray", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--processes", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--repeats", type=int, default=3, help="repeats of the backends part (alternated)")
    p.add_argument("--backend-episodes", type=int, default=None, help="episodes of the backends part (default all)")
    p.add_argument("--grid", default="{}", help=argparse.SUPPRESS)
    p.add_argument("--seeds", type=int, default=1, help=argparse.SUPPRESS)
    p.add_argument("--runs", type=int, default=1, help=argparse.SUPPRESS)
    p.add_argument("--episodes", type=int, default=PAPER_EPISODES, help=argparse.SUPPRESS)
    p.add_argument("--steps", type=int, default=PAPER_STEPS, help=argparse.SUPPRESS)
    p.add_argument("--learning-starts", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--n-envs", type=int, default=1, help=argparse.SUPPRESS)
    p.add_argument("--eps-decay", type=float, default=None, help=argparse.SUPPRESS)
    p.add_argument("--max-actions", type=int, default=21, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    for name in ("sequential_runs", "batch_episodes"):
        val = getattr(args, name)
        if val is not None and val < 1:
            print(f"error: --{name.replace('_', '-')} must be a positive integer, got {val}", file=sys.stderr)
            return 2
    if args.sb3_seconds is not None and not args.sb3_seconds > 0:
        print(f"error: --sb3-seconds must be positive, got {args.sb3_seconds}", file=sys.stderr)
        return 2
    if args.worker:
        emit_json({"single": worker_single, "sweep": worker_sweep, "machine": worker_machine}[args.worker](args))
        return 0
    return finish(orchestrate, render, args)


if __name__ == "__main__":
    sys.exit(main())
