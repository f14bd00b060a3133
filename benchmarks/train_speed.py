"""Training speed: our one-scan DQN against a paper-style PyTorch DQN and SB3's DQN, in one run.

One command measures, each contender in its own process (so each gets its own
threading settings, set before jax or torch is imported):

1. the paper config (300 episodes x 300 steps, 1 env) with ``elbow_jax.agents.dqn``:
   ``jax.jit(train).lower(...).compile()`` timed apart from the run, under
   ``elbow_jax.cli.cpu.configure_cpu(single_run=True)`` (what ``train.py`` uses);
2. the plain PyTorch DQN (``torch_dqn.py``) and SB3's DQN (``sb3_dqn.py``) on
   the gymnasium wrapper with the same settings;
3. the threading study: the paper config under XLA's default threading and
   each candidate setting (core pinning outside and inside the process, NPROC,
   XLA flags);
4. the fast mode: ``n_envs`` = 4, 8, 16 (one gradient step per vectorized
   step, so n_envs transitions per update), trained in 8 chunks of about a
   quarter of the paper config's transitions each (up to twice its
   transitions), the greedy MSTE measured after each chunk; with the paper's
   ε decay per episode and with ε per transition kept equal to the paper's
   (decay 0.995^n_envs per episode). It reports the first checkpoint whose
   mean MSTE is within ``--tolerance`` (5%) of the paper-config run's.

Wall time, env steps/s and the greedy MSTE (mean e² over the 300 states after
each step, rad²) per contender over ``--seeds`` seeds; a markdown table goes
to stdout and to ``benchmarks/results/train_speed.md`` (raw numbers in
``train_speed.json``).

    python benchmarks/train_speed.py                 # full run (about 15 min on 2 cores)
    python benchmarks/train_speed.py --quick         # tiny config, < 1 min
    python benchmarks/train_speed.py --seeds 1 --skip-sb3 --skip-threads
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

from _common import RESULTS_DIR, finish, log, OneLineParser, emit_json, machine_info, package_versions  # noqa: E402

PAPER_EPISODES, PAPER_STEPS = 300, 300
FAST_N_ENVS = (4, 8, 16)
FAST_CHUNKS = 8  # checkpoints at ~25%, 50%, ..., 200% of the paper config's transitions
PAPER_EPS_DECAY = 0.995

# Threading candidates for the single run: (label, extra env vars, command prefix, worker --cpu mode).
THREAD_VARIANTS = [
    ("XLA default (no setting)", {}, [], "none"),
    ("taskset -c 0", {}, ["taskset", "-c", "0"], "none"),
    ("os.sched_setaffinity(0, {0}) in-process", {}, [], "pin"),
    ("NPROC=1", {"NPROC": "1"}, [], "none"),
    ("--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1",
     {"XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"}, [], "none"),
    ("--xla_force_host_platform_device_count=1",
     {"XLA_FLAGS": "--xla_force_host_platform_device_count=1"}, [], "none"),
    ("--xla_cpu_use_thunk_runtime=false", {"XLA_FLAGS": "--xla_cpu_use_thunk_runtime=false"}, [], "none"),
    ("configure_cpu(single_run=True): PJRT_NPROC=1", {}, [], "configure"),
]


# ----------------------------------------------------------------------------------------------
# Worker: one JAX configuration, several seeds, in this process.
# ----------------------------------------------------------------------------------------------

def _apply_cpu_mode(mode: str) -> None:
    """Threading setup of a worker; must run before jax is imported."""
    if mode == "configure":
        from elbow_jax.cli.cpu import configure_cpu

        configure_cpu(single_run=True)
    elif mode == "pin":
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})


def jax_worker(args) -> dict:
    """Compile once, then train ``args.seeds`` seeds one after another; time each."""
    _apply_cpu_mode(args.cpu)
    import jax

    jax.config.update("jax_enable_compilation_cache", False)  # compile times must be real
    from elbow_jax.env import evaluate
    from elbow_jax.agents.dqn import DQNConfig, greedy_policy, make_hparams, make_train

    cfg = DQNConfig(n_envs=args.n_envs, n_episodes=args.episodes, steps_per_episode=args.steps)
    hp = make_hparams(cfg, **({} if args.eps_decay is None else {"eps_decay": args.eps_decay}))
    train, init, run = make_train(cfg)

    @jax.jit
    def greedy_mste(q_params):
        return evaluate.evaluate(greedy_policy(q_params, cfg), hp.env)[1]["mste"]

    keys = [jax.random.PRNGKey(s) for s in range(args.seeds)]
    out = {"impl": "jax", "n_envs": args.n_envs, "episodes": args.episodes, "steps": args.steps,
           "eps_decay": float(hp.eps_decay), "cpu_mode": args.cpu, "threads_after_import": None,
           "usable_cores": len(os.sched_getaffinity(0)), "xla_flags": os.environ.get("XLA_FLAGS", ""),
           "device": str(jax.devices()[0]), "seeds": args.seeds}
    if args.chunk is None:
        t0 = time.perf_counter()
        compiled = jax.jit(train).lower(keys[0], hp).compile()
        out["compile_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        greedy_mste.lower(jax.eval_shape(train, keys[0], hp)[0].q_params).compile()
        out["eval_compile_s"] = time.perf_counter() - t0
        walls, cpus, mstes = [], [], []
        for key in keys:
            t0, c0 = time.perf_counter(), time.process_time()
            state, _ = jax.block_until_ready(compiled(key, hp))
            walls.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
            mstes.append(float(greedy_mste(state.q_params)))
        out.update(wall_s=walls, cpu_s=cpus, mste=mstes, env_steps=args.episodes * args.steps * args.n_envs)
    else:
        n_chunks = math.ceil(args.episodes / args.chunk)
        init_c = jax.jit(init).lower(keys[0], hp).compile()
        t0 = time.perf_counter()
        state0 = init_c(keys[0], hp)
        run_c = jax.jit(run, static_argnums=3).lower(state0, hp, 0, args.chunk).compile()
        out["compile_s"] = time.perf_counter() - t0
        greedy_mste.lower(state0.q_params).compile()
        checkpoints = []  # per seed: list of (episodes, cumulative wall s, greedy MSTE)
        for key in keys:
            wall, state, rows = 0.0, init_c(key, hp), []
            for c in range(n_chunks):
                t0 = time.perf_counter()
                state, _ = jax.block_until_ready(run_c(state, hp, c * args.chunk))
                wall += time.perf_counter() - t0
                rows.append(((c + 1) * args.chunk, wall, float(greedy_mste(state.q_params))))
            checkpoints.append(rows)
        out.update(chunk=args.chunk, checkpoints=checkpoints, learning_starts=cfg.learning_starts,
                   updates_per_step=cfg.updates_per_step)
    out["threads_after_import"] = len(os.listdir("/proc/self/task"))
    out.update(_flop_rate(cfg))
    return out


def _flop_rate(cfg) -> dict:
    """The run's FLOPs (``sweep_speed_report.step_flops``) and the 64x64x64 float32 product's GFLOP/s, timed here.

    The product runs in the worker's own process after training, under the same threading, so the achieved
    fraction compares like with like on whatever CPU this is (issue 22: one run at >= 70 % of the 1-thread rate).
    """
    import jax
    import jax.numpy as jnp

    from sweep_speed_machine import timeit
    from sweep_speed_report import step_flops

    f = step_flops(cfg.hidden, cfg.max_actions, cfg.batch_size, cfg.n_envs, cfg.updates_per_step)
    total_steps = cfg.n_episodes * cfg.steps_per_episode
    first_learning = max(0, math.ceil(cfg.learning_starts / cfg.n_envs) - 1)  # n_stored = (step + 1) * n_envs
    flop = total_steps * f["act"] + max(0, total_steps - first_learning) * cfg.updates_per_step * f["update"]
    a = jax.random.normal(jax.random.PRNGKey(0), (64, 64), jnp.float32)
    b = jax.random.normal(jax.random.PRNGKey(1), (64, 64), jnp.float32)
    matmul_gflops = 2 * 64**3 / timeit(jax.jit(lambda x, y: x @ y), a, b) / 1e9
    return {"run_gflop": flop / 1e9, "matmul64_gflops": matmul_gflops}


# ----------------------------------------------------------------------------------------------
# Orchestrator.
# ----------------------------------------------------------------------------------------------

def _run_worker(cmd: list[str], env_extra: dict | None = None, prefix: list[str] | None = None) -> dict:
    env = {**os.environ, **(env_extra or {})}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    full = (prefix or []) + [sys.executable] + cmd
    proc = subprocess.run(full, env=env, capture_output=True, text=True)
    results = [line[7:] for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    if proc.returncode != 0 or not results:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-5:]
        raise RuntimeError(f"worker {' '.join(full)} failed (exit {proc.returncode}): " + " | ".join(tail))
    return json.loads(results[-1])


def _jax_cmd(episodes, steps, seeds, n_envs=1, cpu="configure", chunk=None, eps_decay=None):
    cmd = [str(Path(__file__).resolve()), "--worker", "jax", "--episodes", str(episodes), "--steps",
           str(steps), "--seeds", str(seeds), "--n-envs", str(n_envs), "--cpu", cpu]
    if chunk is not None:
        cmd += ["--chunk", str(chunk)]
    if eps_decay is not None:
        cmd += ["--eps-decay", repr(eps_decay)]
    return cmd


def _mean_std(xs) -> tuple[float, float]:
    xs = [x for x in xs if x is not None and not math.isnan(x)]
    if not xs:
        return float("nan"), float("nan")
    m = sum(xs) / len(xs)
    return m, (math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1)) if len(xs) > 1 else 0.0)


def _pm(xs, fmt="{:.2f}") -> str:
    m, s = _mean_std(xs)
    return fmt.format(m) + (" ± " + fmt.format(s) if len(xs) > 1 else "")




def orchestrate(args) -> dict:
    episodes, steps = (8, 200) if args.quick else (PAPER_EPISODES, PAPER_STEPS)
    seeds = 1 if args.quick and args.seeds is None else (args.seeds or 3)
    res = {"machine": machine_info(), "versions": package_versions(), "episodes": episodes,
           "steps": steps, "seeds": seeds, "quick": args.quick, "started": time.strftime("%Y-%m-%d %H:%M:%S")}
    if res["machine"]["load_avg_1_5_15"] and res["machine"]["load_avg_1_5_15"][0] > 0.5:
        log(f"warning: load average {res['machine']['load_avg_1_5_15']}: timings will be noisy")

    log(f"elbow-jax paper config ({episodes} x {steps}, {seeds} seed(s), configure_cpu)")
    res["jax"] = _run_worker(_jax_cmd(episodes, steps, seeds))
    for name, script, skip in (("torch", "torch_dqn.py", args.skip_torch), ("sb3", "sb3_dqn.py", args.skip_sb3)):
        if skip:
            continue
        res[name] = []
        for s in range(seeds if args.peer_seeds is None else args.peer_seeds):
            log(f"{name} seed {s}")
            res[name].append(_run_worker([str(HERE / script), "--seed", str(s), "--episodes", str(episodes),
                                          "--steps", str(steps)]))
    if not args.skip_threads:
        res["threads"] = []
        variants = THREAD_VARIANTS[:1] if args.quick else THREAD_VARIANTS
        for label, env_extra, prefix, mode in variants:
            log(f"threading: {label}")
            r = _run_worker(_jax_cmd(episodes, steps, 1 if args.quick else 2, cpu=mode), env_extra, prefix)
            res["threads"].append({"label": label, **r})
    if not args.skip_fast:
        res["fast"] = []
        n_envs_list = FAST_N_ENVS[:1] if args.quick else FAST_N_ENVS
        n_chunks = 2 if args.quick else FAST_CHUNKS
        for n in n_envs_list:
            # a chunk is ~1/4 of the paper config's transitions; n_chunks of them
            chunk = max(1, round(episodes / n / 4))
            decays = [(f"0.995^{n} per episode", PAPER_EPS_DECAY**n)]
            if not args.quick:
                decays.insert(0, ("0.995 per episode", None))
            for label, decay in decays:
                log(f"fast mode: n_envs={n}, eps decay {label}, {n_chunks} chunks of {chunk} episodes")
                r = _run_worker(_jax_cmd(chunk * n_chunks, steps, seeds, n_envs=n, chunk=chunk, eps_decay=decay))
                res["fast"].append({"decay_label": label, **r})
    res["finished"] = time.strftime("%Y-%m-%d %H:%M:%S")
    return res


def render(res: dict, tolerance: float) -> str:
    """The markdown report of a :func:`orchestrate` result."""
    m, v = res["machine"], res["versions"]
    lines = [f"# Training speed ({'quick' if res['quick'] else 'paper'} config: {res['episodes']} episodes x "
             f"{res['steps']} steps, {res['seeds']} seed(s))", "",
             f"Machine: {m['cpu']}, {m['usable_cores']} usable cores, load average at start "
             f"{m['load_avg_1_5_15']}; {m['os']}; Python {m['python']}; "
             + ", ".join(f"{k} {val}" for k, val in v.items() if val) + f". Run {res['started']} - {res['finished']}.",
             "", "Wall time is training only (compile, imports and evaluation apart); MSTE is the trained greedy "
             "policy's mean e² over the states after each step (rad²), mean ± std over seeds.", "",
             "| implementation | compile (s) | train wall (s) | train CPU (s) | env steps/s | greedy MSTE (rad²) | speed-up vs SB3 | vs PyTorch |",
             "|---|---|---|---|---|---|---|---|"]
    j = res["jax"]
    rows = [("elbow-jax `train` (one jit, configure_cpu)", f"{j['compile_s']:.1f}", j["wall_s"], j["cpu_s"],
             j["env_steps"], j["mste"])]
    for name, label in (("torch", "PyTorch DQN, paper style (1 thread)"), ("sb3", "Stable-Baselines3 DQN (1 thread)")):
        if name in res:
            rs = res[name]
            rows.append((label, "-", [r["wall_s"] for r in rs], [r["cpu_s"] for r in rs], rs[0]["env_steps"],
                         [r["mste"] for r in rs]))
    means = {row[0]: _mean_std(row[2])[0] for row in rows}
    sb3 = means.get("Stable-Baselines3 DQN (1 thread)")
    tch = means.get("PyTorch DQN, paper style (1 thread)")
    for label, comp, walls, cpus, n_steps, mstes in rows:
        w = _mean_std(walls)[0]
        lines.append(f"| {label} | {comp} | {_pm(walls)} | {_pm(cpus)} | {n_steps / w:,.0f} | {_pm(mstes, '{:.4f}')} | "
                     f"{'-' if sb3 is None else f'{sb3 / w:.1f}x'} | {'-' if tch is None else f'{tch / w:.1f}x'} |")
    lines.append("")
    checks = [f"compile {j['compile_s']:.1f} s (target < 10 s): {'met' if j['compile_s'] < 10 else 'NOT met'}"]
    if sb3 is not None:
        ratio = sb3 / _mean_std(j["wall_s"])[0]
        checks.append(f"speed-up vs SB3 {ratio:.1f}x (target >= 25x): {'met' if ratio >= 25 else 'NOT met'}")
        ours, theirs = _mean_std(j["mste"])[0], _mean_std([r["mste"] for r in res["sb3"]])[0]
        checks.append(f"MSTE {ours:.4f} vs SB3 {theirs:.4f} (target: no worse): {'met' if ours <= theirs else 'NOT met'}")
    if tch is not None:
        ours, theirs = _mean_std(j["mste"])[0], _mean_std([r["mste"] for r in res["torch"]])[0]
        checks.append(f"MSTE {ours:.4f} vs PyTorch {theirs:.4f}: {'no worse' if ours <= theirs else 'worse'}")
    if "run_gflop" in j:
        achieved = j["run_gflop"] / min(j["wall_s"])
        checks.append(f"{j['run_gflop']:.0f} GFLOP per run at {achieved:.1f} GFLOP/s (fastest seed) = "
                      f"{100 * achieved / j['matmul64_gflops']:.0f}% of the 64x64x64 float32 product's "
                      f"{j['matmul64_gflops']:.1f} GFLOP/s in the same process on {m['cpu']} (target >= 70%): "
                      f"{'met' if achieved >= 0.7 * j['matmul64_gflops'] else 'NOT met'}")
    lines += ["Targets: " + "; ".join(checks) + ".", ""]

    if res.get("threads"):
        base = res["threads"][0]
        lines += ["## Threading (paper config, our `train`; each run timed; ratios of the minima)", "",
                  "| setting | usable cores | threads | compile (s) | train wall (s) | train CPU (s) | "
                  "wall vs XLA default | CPU vs XLA default |", "|---|---|---|---|---|---|---|---|"]
        for t in res["threads"]:
            lines.append(f"| {t['label']} | {t['usable_cores']} | {t['threads_after_import']} | {t['compile_s']:.1f} | "
                         f"{', '.join(f'{x:.2f}' for x in t['wall_s'])} | {', '.join(f'{x:.2f}' for x in t['cpu_s'])} | "
                         f"{min(base['wall_s']) / min(t['wall_s']):.2f}x | {min(base['cpu_s']) / min(t['cpu_s']):.2f}x |")
        lines += ["", "CPU time counts every thread of the process; on a loaded machine it is the steadier measure.", ""]

    if res.get("fast"):
        lines += _render_fast(res, tolerance)
    return "\n".join(lines)


def _render_fast(res: dict, tolerance: float) -> list[str]:
    j = res["jax"]
    paper_mste, paper_wall = _mean_std(j["mste"])[0], _mean_std(j["wall_s"])[0]
    paper_transitions = j["env_steps"]
    target = paper_mste * (1 + tolerance)
    lines = ["## Fast mode: `n_envs` envs per update, greedy MSTE after each chunk of episodes", "",
             f"Target: the paper-config MSTE above x {1 + tolerance:.2f} = {target:.4f} rad² (mean over seeds). "
             f"'Sooner' compares training wall time with the paper-config run ({paper_wall:.2f} s). "
             "ε decay 0.995^n_envs per episode keeps ε per transition equal to the paper's.", "",
             "| n_envs | ε decay | first checkpoint at target: episodes | transitions | updates | train wall (s) "
             "| sooner than paper run | MSTE there (rad²) | MSTE at the paper's transitions |",
             "|---|---|---|---|---|---|---|---|---|"]
    curves = []
    for f in res["fast"]:
        n, steps, ls = f["n_envs"], f["steps"], f["learning_starts"]
        cps = []
        for c in range(len(f["checkpoints"][0])):
            eps_done = f["checkpoints"][0][c][0]
            walls = [seed[c][1] for seed in f["checkpoints"]]
            mstes = [seed[c][2] for seed in f["checkpoints"]]
            vec_steps = eps_done * steps
            updates = max(0, vec_steps - math.ceil(ls / n) + 1) * f["updates_per_step"]
            cps.append((eps_done, eps_done * steps * n, updates, walls, mstes))
        hit = next((cp for cp in cps if _mean_std(cp[4])[0] <= target), None)
        at_paper = min(cps, key=lambda cp: abs(cp[1] - paper_transitions))
        paper_cell = f"{_pm(at_paper[4], '{:.4f}')} ({at_paper[1]:,} transitions)"
        if hit is None:
            lines.append(f"| {n} | {f['decay_label']} | not reached in {cps[-1][0]} | {cps[-1][1]:,} | - | - | - | "
                         f"best {min(_mean_std(cp[4])[0] for cp in cps):.4f} | {paper_cell} |")
        else:
            w = _mean_std(hit[3])[0]
            lines.append(f"| {n} | {f['decay_label']} | {hit[0]} | {hit[1]:,} | {hit[2]:,} | {_pm(hit[3])} | "
                         f"{paper_wall / w:.1f}x | {_pm(hit[4], '{:.4f}')} | {paper_cell} |")
        curves.append((n, f["decay_label"], cps))
    lines += ["", "Greedy MSTE (rad², mean over seeds) and cumulative training wall time at each checkpoint:", "",
              "| n_envs | ε decay | " + " | ".join(f"chunk {k + 1}" for k in range(len(curves[0][2]))) + " |",
              "|---|---|" + "---|" * len(curves[0][2])]
    for n, label, cps in curves:
        cells = [f"{_mean_std(cp[4])[0]:.4f} @ {cp[1] / 1000:.0f}k, {_mean_std(cp[3])[0]:.2f} s" for cp in cps]
        lines.append(f"| {n} | {label} | " + " | ".join(cells) + " |")
    lines.append("")
    return lines


def main(argv=None) -> int:
    parser = OneLineParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, default=None, help="seeds per contender (default 3; 1 with --quick)")
    parser.add_argument("--quick", action="store_true", help="tiny config (8 x 200 steps) to check the script")
    parser.add_argument("--peer-seeds", type=int, default=None,
                        help="seeds of the PyTorch and SB3 DQNs (default: --seeds; each SB3 run takes minutes)")
    parser.add_argument("--skip-sb3", action="store_true")
    parser.add_argument("--skip-torch", action="store_true")
    parser.add_argument("--skip-threads", action="store_true", help="skip the threading study")
    parser.add_argument("--skip-fast", action="store_true", help="skip the n_envs > 1 fast mode")
    parser.add_argument("--tolerance", type=float, default=0.05,
                        help="fast mode 'reaches' the paper-config MSTE within this fraction (default 0.05)")
    parser.add_argument("--out", type=Path, default=RESULTS_DIR / "train_speed.md")
    # worker mode (internal)
    parser.add_argument("--worker", choices=["jax"], help=argparse.SUPPRESS)
    parser.add_argument("--episodes", type=int, default=PAPER_EPISODES, help=argparse.SUPPRESS)
    parser.add_argument("--steps", type=int, default=PAPER_STEPS, help=argparse.SUPPRESS)
    parser.add_argument("--n-envs", type=int, default=1, help=argparse.SUPPRESS)
    parser.add_argument("--chunk", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--eps-decay", type=float, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--cpu", choices=["none", "pin", "configure"], default="configure", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    for name in ("seeds", "episodes", "steps", "n_envs", "chunk"):
        v = getattr(args, name)
        if v is not None and v < 1:
            print(f"error: --{name.replace('_', '-')} must be a positive integer, got {v}", file=sys.stderr)
            return 2
    if not 0 <= args.tolerance < 1:
        print(f"error: --tolerance must be in [0, 1), got {args.tolerance}", file=sys.stderr)
        return 2
    if args.worker == "jax":
        args.seeds = args.seeds or 1
        emit_json(jax_worker(args))
        return 0
    return finish(orchestrate, lambda r: render(r, args.tolerance), args)


if __name__ == "__main__":
    sys.exit(main())
