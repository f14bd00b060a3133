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
import math
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from _common import RESULTS_DIR, finish, log, emit_json, machine_info, package_versions  # noqa: E402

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


def _timeit(fn, *xs, min_s: float = 0.5) -> float:
    import jax

    jax.block_until_ready(fn(*xs))
    n, t = 1, 0.0
    while True:
        t0 = time.perf_counter()
        for _ in range(n):
            out = fn(*xs)
        jax.block_until_ready(out)
        t = time.perf_counter() - t0
        if t >= min_s:
            return t / n
        n *= 4


def worker_machine(args) -> dict:
    """Matrix-multiply rates and the FLOPs of one training update (XLA cost analysis)."""
    import jax
    import jax.numpy as jnp
    import optax

    from elbow_jax.agents import dqn

    out = {"kind": "machine", "device": str(jax.devices()[0]), "matmul": {}}
    for n in (64, 512):
        a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
        b = jax.random.normal(jax.random.PRNGKey(1), (n, n), jnp.float32)
        f = jax.jit(lambda x, y: x @ y)
        out["matmul"][str(n)] = 2 * n**3 / _timeit(f, a, b) / 1e9

    cfg = dqn.DQNConfig(max_actions=int(args.max_actions))
    net, tx = dqn.make_network(cfg), dqn.make_optimizer()
    params = net.init(jax.random.PRNGKey(0), jnp.zeros((3,)))
    opt_state = tx.init(params)
    batch = cfg.batch_size

    def update(params, target, opt_state, obs, action, reward, next_obs):
        def loss_fn(p):
            q = jnp.take_along_axis(net.apply(p, obs), action[:, None], -1)[:, 0]
            q_next = net.apply(target, next_obs)
            y = dqn.td_target(reward, jnp.zeros_like(reward), 0.99, q_next, q_next, cfg.max_actions, False)
            return jnp.mean((q - jax.lax.stop_gradient(y)) ** 2)

        loss, grads = jax.value_and_grad(loss_fn)(params)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    obs = jnp.zeros((batch, 3))
    lowered = jax.jit(update).lower(params, params, opt_state, obs, jnp.zeros((batch,), jnp.int32),
                                    jnp.zeros((batch,)), obs)
    cost = lowered.compile().cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    out["update_flops_xla"] = float(cost.get("flops", float("nan")))
    act = jax.jit(lambda p, o: jnp.argmax(net.apply(p, o), -1)).lower(params, jnp.zeros((1, 3))).compile()
    cost = act.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    out["act_flops_xla"] = float(cost.get("flops", float("nan")))
    return out


def step_flops(hidden, max_actions, batch_size, n_envs=1, updates_per_step=1, double_dqn=False) -> dict:
    """FLOPs of one env step of the DQN, counted from its matrix products (biases, ReLU, Adam included).

    A forward pass of ``b`` samples costs ``2·b·Σ in·out + 2·b·Σ out`` (products and
    bias/ReLU); a gradient update runs the online net forward and backward (about
    3 forward passes) on the minibatch and the target net forward once on s' (one
    more with Double DQN), then Adam (about 12 FLOPs per parameter).
    """
    widths = (3, *hidden, max_actions)
    macs = sum(i * o for i, o in zip(widths[:-1], widths[1:]))
    outs = sum(widths[1:])
    n_par = macs + outs

    def fwd(b):
        return 2 * b * macs + 2 * b * outs

    act = fwd(n_envs)
    update = fwd(batch_size) * (3 + 1 + (1 if double_dqn else 0)) + 12 * n_par
    return {"act": act, "update": update, "per_learning_step": act + updates_per_step * update, "n_params": n_par}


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


def _render_backends(res) -> list:
    import numpy as np

    b = {k: [dict(x) for x in v] for k, v in res["backends"].items()}
    for x in b["single"]:  # the single worker times its training call; wall = compile + that call
        x.update(train_s=x["wall_s"][0], wall_s=x["compile_s"] + x["wall_s"][0], mste_mean=x["mste"][0],
                 n_batches=1)
    one = np.median([w["train_s"] for w in b["single"]])
    lines = [f"### Backends: the README sweep ({res['backend_episodes']} episodes x 300 steps, 16 runs) and one "
             f"paper-config run, alternated {len(b['single'])} times", "",
             "Median [min-max] over the repeats; train = the training calls only (per batch, summed), wall = the "
             "whole call (worker start, compile, training, evaluation; Ray's start included).", "",
             "| case | batches x runs | compile (s) | train (s) | wall (s) | sweep train / one run's | "
             "greedy MSTE (mean) |", "|---|---|---|---|---|---|---|"]

    def cell(xs):
        return f"{np.median(xs):.1f} [{min(xs):.1f}-{max(xs):.1f}]"

    for name, ws in b.items():
        w = ws[0]
        shape = "-" if name == "single" else f"{w['n_batches']} x {w['batch_size']}"
        trains = [x["train_s"] / (x["n_batches"] if name in ("processes", "ray") else 1) for x in ws]
        ratio = "-" if name == "single" else f"{np.median(trains) / one:.2f}x"
        mste = w["mste_mean"]
        lines.append(f"| {name} | {shape} | {cell([x['compile_s'] for x in ws])} | {cell(trains)} | "
                     f"{cell([x['wall_s'] for x in ws])} | {ratio} | {mste:.6g} |")
    walls = {k: np.median([x["wall_s"] for x in v]) for k, v in b.items()}
    same = len({round(b[k][0]["mste_mean"], 12) for k in ("in-process", "processes", "ray")}) == 1
    lines += ["", "Train of processes and Ray: one batch's (the batches run at the same time). "
              f"Ray wall / in-process wall: {walls['ray'] / walls['in-process']:.2f}, Ray / processes: "
              f"{walls['ray'] / walls['processes']:.2f} (target <= 1.15); processes / in-process: "
              f"{walls['processes'] / walls['in-process']:.2f}; results identical across backends: {same}.", ""]
    return lines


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


def render_extra(res: dict) -> str:
    """The scaling, Ray and learner tables (whichever were measured)."""
    lines = []
    if "scale" in res:
        ref = res["scale"][0]
        ref_per_run = ref["train_s"] / ref["runs"]
        lines += [f"### Scaling: sweeps of paper-config runs ({res['scale_episodes']} episodes each)", "",
                  "Load average at the start: " + str(res["machine"]["load_avg_1_5_15"]) + ".", "",
                  "| runs | batches x runs | estimate per batch (MB) | train (s) | wall (s) | train per run (s) | "
                  "vs 16 runs | peak RSS (MB) | chunk compiles | plan |", "|---|---|---|---|---|---|---|---|---|---|"]
        for w in res["scale"]:
            per_run = w["train_s"] / w["runs"]
            plan = (w.get("plan") or [""])[0].split("; ", 1)[-1]
            lines.append(f"| {w['runs']} | {w['n_batches']} x {w['batch_size']} | {w['estimate_mb']:.0f} | "
                         f"{w['train_s']:.1f} | {w['wall_s']:.1f} | {per_run:.2f} | {per_run / ref_per_run:.2f}x | "
                         f"{w['peak_rss_mb']:.0f} | {w['lowerings']} | {plan} |")
        lines.append("")
    if "ray" in res:
        r, loc = res["ray"], res["ray_local"]
        same = r["mste_mean"] == loc["mste_mean"] and r["best_mste_median"] == loc["best_mste_median"]
        lines += [f"### Ray: the README sweep ({res['ray_episodes']} episodes) on a local Ray instance against the "
                  "local backend (same run)", "",
                  "| backend | batches x runs | train (s) | wall incl. start (s) | greedy MSTE (mean) |",
                  "|---|---|---|---|---|",
                  f"| local | {loc['n_batches']} x {loc['batch_size']} | {loc['train_s']:.1f} | {loc['wall_s']:.1f} | "
                  f"{loc['mste_mean']:.6g} |",
                  f"| ray | {r['n_batches']} x {r['batch_size']} | {r['train_s']:.1f} | {r['wall_s']:.1f} | "
                  f"{r['mste_mean']:.6g} |", "",
                  f"Ray wall / local wall: {r['wall_s'] / loc['wall_s']:.2f} (target <= 1.15: "
                  f"{'met' if r['wall_s'] <= 1.15 * loc['wall_s'] else 'NOT met'}); results identical: {same}.", ""]
    if res.get("backends"):
        lines += _render_backends(res)
    if res.get("learners"):
        lines += ["### Other learners: 4 seeds at their default config", "",
                  "| learner | episodes | train (s) | train per run (s) | wall (s) | median best-params MSTE (rad²) | "
                  "peak RSS (MB) |", "|---|---|---|---|---|---|---|"]
        for w in res["learners"]:
            if "error" in w:
                lines.append(f"| {w['learner']} | failed: {w['error']} | | | | | |")
                continue
            lines.append(f"| {w['learner']} | {w['episodes']} | {w['train_s']:.1f} | {w['train_s'] / w['runs']:.2f} | "
                         f"{w['wall_s']:.1f} | {w['best_mste_median']:.4g} | {w['peak_rss_mb']:.0f} |")
        lines.append("")
    return "\n".join(lines)


def _mean(xs):
    xs = [x for x in xs if x is not None and not math.isnan(x)]
    return sum(xs) / len(xs) if xs else float("nan")


def _gflops(res: dict, w: dict, max_actions: int, n_envs: int = 1) -> float:
    """Achieved GFLOP/s of the training steps of sweep worker ``w``."""
    from elbow_jax.agents.dqn import DQNConfig

    cfg = DQNConfig()
    fl = step_flops(cfg.hidden, max_actions, cfg.batch_size, n_envs)
    steps = w["episodes"] * res["steps"]
    learning_starts = 200 if res["quick"] else cfg.learning_starts
    learn_steps = max(0, steps - math.ceil(learning_starts / n_envs))
    total = w["runs"] * (steps * fl["act"] + learn_steps * fl["update"])
    return total / w["train_s"] / 1e9


def render(res: dict) -> str:
    if "single" not in res:
        m = res["machine"]
        return (f"## Sweep speed: scaling, Ray, learners\n\nMachine: {m['cpu']}, {m['usable_cores']} usable cores, "
                f"load average at start {m['load_avg_1_5_15']}. Run {res['started']} - {res['finished']}.\n\n"
                + render_extra(res))
    return _render_base(res) + "\n" + render_extra(res)


def _render_base(res: dict) -> str:
    m, v = res["machine"], res["versions"]
    single, s16, seq = res["single"], res["sweep16"], res["sequential"]
    one_train = _mean(single["wall_s"])
    one_wall = single["compile_s"] + one_train
    seq_per_run = _mean(seq["wall_s"])
    seq16_train = 16 * seq_per_run
    seq_note = f"{seq['runs']} measured, x16/{seq['runs']} extrapolated" if seq["runs"] < 16 else "all 16 measured"
    lines = [f"## Sweep speed ({'quick' if res['quick'] else 'paper'} episode settings: {res['episodes']} episodes x "
             f"{res['steps']} steps)", "",
             f"Machine: {m['cpu']}, {m['usable_cores']} usable cores, load average at start {m['load_avg_1_5_15']}; "
             + ", ".join(f"{k} {val}" for k, val in v.items() if val and k in ("jax", "jaxlib", "flax", "optax"))
             + f". Run {res['started']} - {res['finished']}.", "",
             "Train = the training calls only; wall = the whole sweep call (init, compile, training, greedy "
             "evaluation); peak RSS = the process's maximum resident memory (JAX runtime included). Greedy MSTE in "
             "rad² (mean over the runs).", "",
             "| what | runs | devices | compile (s) | train (s) | wall (s) | runs/min (train) | peak RSS (MB) | "
             "chunk compiles | greedy MSTE |",
             "|---|---|---|---|---|---|---|---|---|---|"]

    def row(label, runs, devices, comp, train, wall, rss, compiles, mste):
        rate = runs / train * 60 if train else float("nan")
        lines.append(f"| {label} | {runs} | {devices} | {comp:.1f} | {train:.1f} | {wall:.1f} | {rate:.1f} | "
                     f"{rss:.0f} | {compiles} | {mste:.4f} |")

    row("one paper-config run (`jit(train)`, configure_cpu single run)", 1, single["devices"], single["compile_s"],
        one_train, one_wall, single["peak_rss_mb"], "-", _mean(single["mste"]))
    row("**README sweep, one call** (`run_sweep`)", s16["runs"], s16["devices"], s16["compile_s"], s16["train_s"],
        s16["wall_s"], s16["peak_rss_mb"], s16["lowerings"], s16["mste_mean"])
    if "sweep16_nproc1" in res:
        w = res["sweep16_nproc1"]
        row("README sweep, one call, PJRT_NPROC=1", w["runs"], w["devices"], w["compile_s"], w["train_s"],
            w["wall_s"], w["peak_rss_mb"], w["lowerings"], w["mste_mean"])
    row(f"the 16 runs one after another ({seq_note})", 16, seq["devices"], seq["compile_s"], seq16_train,
        seq["compile_s"] + seq16_train, seq["peak_rss_mb"], "-", _mean(seq["mste"]))
    for b in res["batches"]:
        row(f"batch of {b['runs']} (paper config{'' if res['batch_episodes'] == res['episodes'] else ', %d episodes' % res['batch_episodes']})",
            b["runs"], b["devices"], b["compile_s"], b["train_s"], b["wall_s"], b["peak_rss_mb"], b["lowerings"],
            b["mste_mean"])
    if "fast" in res:
        f = res["fast"]
        row(f"fast mode: README sweep, {f['n_envs']} envs/run, {f['episodes']} episodes", f["runs"], f["devices"],
            f["compile_s"], f["train_s"], f["wall_s"], f["peak_rss_mb"], f["lowerings"], f["mste_mean"])
    lines.append("")

    mr = res["machine_rates"]
    fl = step_flops((64, 64), 21, 64)
    g16 = _gflops(res, s16, 21)
    g1 = _gflops(res, {"episodes": res["episodes"], "runs": 1, "train_s": one_train}, 11)
    lines += ["Memory: the estimate (replay buffers dominate) was "
              f"{s16['estimate_mb']:.1f} MB for the 16-run sweep; the peak RSS above includes about "
              f"{s16['rss_after_import_mb']:.0f} MB of JAX runtime after imports.", "",
              f"FLOPs: one gradient update (batch 64, hidden 64-64, 21 outputs) is {fl['update'] / 1e6:.2f} MFLOP by "
              f"count, {mr['update_flops_xla'] / 1e6:.2f} MFLOP by XLA's cost analysis; greedy action "
              f"{fl['act'] / 1e3:.1f} kFLOP (XLA {mr['act_flops_xla'] / 1e3:.1f}). Achieved: "
              f"{g1:.2f} GFLOP/s for one run, {g16:.2f} GFLOP/s for the 16-run sweep; jitted float32 matmul on "
              f"this machine: {mr['matmul']['64']:.1f} GFLOP/s (64x64), {mr['matmul']['512']:.1f} GFLOP/s "
              f"(512x512), so the sweep reaches {100 * g16 / mr['matmul']['512']:.1f}% of the 512x512 rate "
              "(small matrices, per-op overhead bound).", ""]

    ratio = s16["train_s"] / one_train
    wall_ratio = s16["wall_s"] / one_wall
    checks = [f"16-run sweep train time {ratio:.1f}x one run (wall {wall_ratio:.1f}x incl. compile; target <= 6x): "
              f"{'met' if ratio <= 6 else 'NOT met'}",
              f"chunk compiles {s16['lowerings']} (target 1): {'met' if s16['lowerings'] == 1 else 'NOT met'}",
              f"vs 16 in a row {seq16_train / s16['train_s']:.1f}x faster (train)"]
    sb3 = res.get("sb3_per_run_s")
    if sb3:
        sp = 16 * sb3 / s16["wall_s"]
        checks.append(f"vs 16 sequential SB3 runs ({sb3:.1f} s each, {res['sb3_source']}): {sp:.0f}x faster "
                      f"(sweep wall incl. compile; target >= 100x): {'met' if sp >= 100 else 'NOT met'}")
        if "fast" in res:
            checks.append(f"fast mode vs 16 SB3 runs: {16 * sb3 / res['fast']['wall_s']:.0f}x")
    else:
        checks.append(f"SB3: {res['sb3_source']}")
    lines += ["Targets: " + "; ".join(checks) + ".", ""]
    total_flop = g16 * 1e9 * s16["train_s"]
    floor_s = total_flop / (mr["matmul"]["512"] * 1e9)
    note = (f"Roofline: the 16-run sweep's training is {total_flop / 1e12:.2f} TFLOP; at this machine's 512x512 "
            f"matmul rate it needs at least {floor_s:.1f} s of training")
    if sb3:
        note += f"; 100x faster than 16 SB3 runs would need the whole sweep in {16 * sb3 / 100:.1f} s"
    lines += [note + ".", ""]
    return "\n".join(lines)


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
