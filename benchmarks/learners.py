"""Every learner side by side on the paper scenario: ours (DQN, DDPG, TD3, SAC), SB3's TD3/SAC, rejax's TD3/SAC.

Each contender runs in its own process (its own threading settings, a cold
compile: the persistent compilation cache is off in the workers):

- ours: ``elbow_jax.agents`` with their defaults, under ``configure_cpu(single_run=True)``;
  one single-seed run (compile timed apart: ``jit(train).lower(...).compile()``) and
  the ``--seeds`` seeds vmapped as one call (compiled apart too);
- rejax 0.1.x TD3 and SAC through the gymnax-0.0.x adapter (``rejax_peers.py``), timed the same way;
- SB3 TD3 and SAC on ``elbow_jax.env.gym.ElbowGymEnv(continuous=True)`` (``sb3_continuous.py``),
  one process per seed, ``--sb3-seeds`` of them (slow: one seed is ~7 min on a quiet core);
- the ``trajopt`` row: ``elbow_jax.controllers.trajopt.optimize`` of the same discounted cost (the
  continuous-torque optimum, as ``compare`` plans it), the yardstick of the MSTE.

Same env steps, updates per step, batch, buffer, network sizes and hyperparameters for
every implementation of an algorithm (see each peer's docstring for what cannot match).
Quality: one greedy episode from rest per seed, scored by ``elbow_jax.env.evaluate.metrics``
(ours: the ``best`` evaluated parameters, the default a run folder loads, and the final
ones). Reported per learner: compile time, training time per run and for the vmapped
seeds, greedy MSTE, steady-state MSE, Σ|Δτ|, Σ|τ| as the median [min–max] over seeds.

The result goes to ``benchmarks/results/learners.md`` (and ``.json``), written after
every worker, so an interrupted run keeps what it measured. ``--part`` runs one group
and merges it with the groups already in the JSON (to run SB3 beside the rest).

    python benchmarks/learners.py                      # everything (hours on a loaded 2-core machine)
    python benchmarks/learners.py --quick              # 20 x 300 steps, 2 seeds, 1 SB3 seed
    python benchmarks/learners.py --part sb3 --sb3-seeds 2
    python benchmarks/learners.py --render             # rewrite learners.md from learners.json
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from _common import RESULTS_DIR, OneLineParser, emit_json, log, machine_info, package_versions  # noqa: E402

OURS = ("dqn", "ddpg", "td3", "sac")
PEERS = (("rejax", "td3"), ("rejax", "sac"), ("sb3", "td3"), ("sb3", "sac"))
METRICS = ("mste", "steady_state_mse", "total_variation", "sum_abs_tau", "n_switches")


# ----------------------------------------------------------------------------------------------- workers

def ours_worker(name: str, seeds: int, episodes: int, steps: int) -> dict:
    from elbow_jax.cli.cpu import configure_cpu

    configure_cpu(single_run=True)
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_compilation_cache", False)  # cold compiles
    from elbow_jax import agents
    from elbow_jax.env import evaluate

    learner = agents.get(name)
    cfg = learner.config(n_episodes=episodes, steps_per_episode=steps)
    hp = learner.make_hparams(cfg)
    train = learner.make_train(cfg)[0]
    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    hps = jax.tree.map(lambda x: jnp.stack([jnp.asarray(x)] * seeds), hp)
    out = {"impl": f"ours {name}", "seeds": seeds, "episodes": episodes, "steps": steps,
           "env_steps": episodes * steps * cfg.n_envs, "device": str(jax.devices()[0])}
    t0 = time.perf_counter()
    one = jax.jit(train).lower(keys[0], hp).compile()
    out["compile_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(one(keys[0], hp))
    out["run_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    many = jax.jit(jax.vmap(train)).lower(keys, hps).compile()
    out["compile_vmap_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    ts, hist = jax.block_until_ready(many(keys, hps))
    out["vmap_s"] = time.perf_counter() - t0

    def score(ts, which):
        return evaluate.evaluate(learner.policy(ts, cfg, which), hp.env)[1]

    for which in ("best", "final"):
        m = jax.jit(jax.vmap(lambda t: score(t, which)))(ts)
        out["metrics" if which == "best" else "metrics_final"] = {k: [float(v) for v in m[k]] for k in m}
    out["best_episode"] = [int(v) for v in ts.best.episode]
    out["machine"] = machine_info()
    return out


def trajopt_worker() -> dict:
    import jax

    from elbow_jax import agents
    from elbow_jax.controllers import trajopt
    from elbow_jax.evaluation.compare import TRAJOPT_TAIL_STEPS

    cfg = agents.get("sac").config()
    hp = agents.get("sac").make_hparams(cfg)
    res = trajopt.optimize(hp.env, 0.99, tail_steps=TRAJOPT_TAIL_STEPS)
    return {"impl": "trajopt", "metrics": {k: [float(v)] for k, v in jax.device_get(res.metrics).items()}}


# ----------------------------------------------------------------------------------------------- orchestrator

def _run(cmd: list[str]) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    proc = subprocess.run([sys.executable] + cmd, env=env, capture_output=True, text=True)
    results = [line[7:] for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    if proc.returncode != 0 or not results:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-5:]
        raise RuntimeError(f"worker {' '.join(cmd)} failed (exit {proc.returncode}): " + " | ".join(tail))
    return json.loads(results[-1])


def _stats(xs) -> tuple[float, float, float]:
    xs = sorted(x for x in xs if x is not None and not math.isnan(x))
    if not xs:
        return (float("nan"),) * 3
    n = len(xs)
    med = xs[n // 2] if n % 2 else 0.5 * (xs[n // 2 - 1] + xs[n // 2])
    return med, xs[0], xs[-1]


def _cell(xs, fmt: str, n: int | None = None) -> str:
    n = len(xs) if n is None else n
    med, lo, hi = _stats(xs)
    n_ok = sum(1 for x in xs if x is not None and not math.isnan(x))
    if n_ok == 0:
        return "never settles" if xs else "–"
    s = fmt.format(med) if n_ok == 1 else f"{fmt.format(med)} [{fmt.format(lo)}–{fmt.format(hi)}]"
    return s + (f" ({n - n_ok} unsettled)" if n_ok < n else "")


def _f(x, fmt="{:.1f}") -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else fmt.format(x)


def render(res: dict) -> str:
    m = res.get("machine", {})
    lines = [f"# Learners on the paper scenario ({res['episodes']} episodes x {res['steps']} steps, 1 update per env step)",
             "", f"Machine: {m.get('cpu')}, {m.get('usable_cores')} usable cores; load average (1, 5, 15 min) at start "
             f"{m.get('load_avg_1_5_15')}; started {res.get('started')}. Every timing below is on this shared, "
             "loaded machine: compare ratios within the table, not absolute numbers across runs.", "",
             "| learner | seeds | compile s (1 run / vmapped) | train s per run | train s, all seeds | greedy MSTE rad² "
             "| steady-state MSE rad² | Σ|Δτ| N·m | Σ|τ| N·m | switches > 0.1 N·m | load at end |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    rows = res.get("rows", {})
    order = [f"ours {n}" for n in OURS] + [f"{p} {a}" for p, a in PEERS] + ["trajopt"]
    for key in order:
        r = rows.get(key)
        if r is None:
            continue
        mt = r["metrics"]
        n = len(mt["mste"])
        if key.startswith("sb3"):
            comp, per_run, all_s = "–", _cell(r["wall_s"], "{:.0f}"), "–"
        elif key == "trajopt":
            comp = per_run = all_s = "–"
        else:
            comp = f"{_f(r['compile_s'])} / {_f(r['compile_vmap_s'])}"
            per_run, all_s = _f(r["run_s"], "{:.0f}"), f"{_f(r['vmap_s'], '{:.0f}')} ({_f(r['vmap_s'] / n, '{:.0f}')} per seed)"
        load = (r.get("machine") or {}).get("load_avg_1_5_15", ["–"])[0]
        lines.append(f"| {key} | {n} | {comp} | {per_run} | {all_s} | {_cell(mt['mste'], '{:.5f}')} | "
                     f"{_cell(mt['steady_state_mse'], '{:.2e}')} | {_cell(mt['total_variation'], '{:.1f}')} | "
                     f"{_cell(mt['sum_abs_tau'], '{:.0f}')} | {_cell(mt['n_switches'], '{:.0f}')} | {load} |")
    lines += ["", "Greedy episode from rest, θ_d = π/4; ours: the `best` evaluated parameters (what a run folder "
              "loads by default); median [min–max] over seeds. Steady-state MSE: mean e² after the error "
              "stays within 0.02 rad (\"unsettled\": never does)."]
    final = [(k, rows[k]) for k in order if k in rows and "metrics_final" in rows[k]]
    if final:
        lines += ["", "Ours with the final parameters instead of the best evaluated ones:", "",
                  "| learner | greedy MSTE rad² | steady-state MSE rad² | Σ|Δτ| N·m |", "|---|---|---|---|"]
        for k, r in final:
            mt = r["metrics_final"]
            lines.append(f"| {k} | {_cell(mt['mste'], '{:.5f}')} | {_cell(mt['steady_state_mse'], '{:.2e}')} | "
                         f"{_cell(mt['total_variation'], '{:.1f}')} |")
    lines += ["", *targets(rows)]
    return "\n".join(lines)


def targets(rows: dict) -> list[str]:
    """The issue's targets, each met or not, from the rows present."""
    out = ["## Targets", ""]
    traj = rows.get("trajopt")
    ref = traj["metrics"]["mste"][0] if traj else float("nan")
    dqn_tv = _stats(rows["ours dqn"]["metrics"]["total_variation"])[0] if "ours dqn" in rows else float("nan")
    for algo in ("td3", "sac"):
        r = rows.get(f"ours {algo}")
        if r is None:
            continue
        mt = r["metrics"]
        # an unsettled seed (steady-state MSE NaN) counts as the worst
        mste, ss, tv = (_stats([math.inf if math.isnan(x) else x for x in mt[k]])[0]
                        for k in ("mste", "steady_state_mse", "total_variation"))
        within = sum(1 for x in mt["mste"] if x <= 1.02 * ref)
        ok = lambda c: "met" if c else "NOT met"
        out.append(f"- {algo.upper()}: median MSTE {mste:.5f} ≤ 0.0350: {ok(mste <= 0.0350)}; median steady-state MSE "
                   f"{ss:.2e} ≤ 1e-5: {ok(ss <= 1e-5)}; median Σ|Δτ| {tv:.1f} ≤ DQN/10 = {dqn_tv / 10:.1f}: "
                   f"{ok(tv <= dqn_tv / 10)}; {within}/{len(mt['mste'])} seeds within 2 % of trajopt "
                   f"({1.02 * ref:.5f}): {ok(within >= math.ceil(0.8 * len(mt['mste'])))}; "
                   f"compile {r['compile_s']:.1f} s ≤ 15 s: {ok(r['compile_s'] <= 15)}.")
        for peer, factor in (("sb3", 10), ("rejax", 2)):
            p = rows.get(f"{peer} {algo}")
            if p is None:
                continue
            theirs = _stats(p["wall_s"])[0] if peer == "sb3" else p["run_s"]
            pm = _stats(p["metrics"]["mste"])[0]
            out.append(f"  - vs {peer}: {theirs / r['run_s']:.1f}x faster per run (target ≥ {factor}x: "
                       f"{ok(theirs / r['run_s'] >= factor)}), {theirs / (r['vmap_s'] / len(mt['mste'])):.1f}x per "
                       f"seed vmapped; median MSTE {mste:.5f} vs {pm:.5f} (equal or better: {ok(mste <= pm)}).")
    return out


def orchestrate(args) -> dict:
    episodes, steps = (20, 300) if args.quick else (args.episodes, args.steps)
    seeds = 2 if args.quick and args.seeds is None else (args.seeds or 5)
    json_path = args.out.with_suffix(".json")
    res = {"episodes": episodes, "steps": steps, "rows": {}}
    if args.part != "all" and json_path.exists():
        old = json.loads(json_path.read_text())
        if (old.get("episodes"), old.get("steps")) == (episodes, steps):
            res = old
    res.update(machine=machine_info(), versions=package_versions(names=(
        "jax", "jaxlib", "flax", "optax", "numpy", "torch", "stable-baselines3", "gymnasium", "rejax", "gymnax")),
        started=time.strftime("%Y-%m-%d %H:%M:%S"), quick=args.quick)
    me = str(Path(__file__).resolve())
    jobs = []
    if args.part in ("all", "ours"):
        jobs += [("trajopt", [me, "--worker", "trajopt"])]
        jobs += [(f"ours {n}", [me, "--worker", "ours", "--agent", n, "--seeds", str(seeds), "--episodes",
                                str(episodes), "--steps", str(steps)]) for n in OURS]
    if args.part in ("all", "rejax"):
        jobs += [(f"rejax {a}", [str(HERE / "rejax_peers.py"), "--algo", a, "--seeds", str(seeds), "--episodes",
                                 str(episodes), "--steps", str(steps)]) for a in ("td3", "sac")]
    sb3_seeds = 1 if args.quick and args.sb3_seeds is None else (args.sb3_seeds or 1)
    for name, cmd in jobs:
        log(f"{name}")
        res["rows"][name] = _run(cmd)
        _write(res, args)
    if args.part in ("all", "sb3"):
        for a in ("td3", "sac"):
            runs = []
            for s in range(sb3_seeds):
                log(f"sb3 {a} seed {s}")
                runs.append(_run([str(HERE / "sb3_continuous.py"), "--algo", a, "--seed", str(s), "--episodes",
                                  str(episodes), "--steps", str(steps)]))
                res["rows"][f"sb3 {a}"] = {"impl": f"sb3 {a}", "wall_s": [r["wall_s"] for r in runs],
                                           "metrics": {k: [r["metrics"][k] for r in runs] for k in runs[0]["metrics"]},
                                           "machine": runs[-1]["machine"]}
                _write(res, args)
    return res


def _write(res: dict, args) -> None:
    """Write the report; rows another ``--part`` process wrote meanwhile (same budget) are kept."""
    from elbow_jax.io import write_text_atomic

    json_path = args.out.with_suffix(".json")
    if json_path.exists():
        try:
            old = json.loads(json_path.read_text())
        except ValueError:
            old = {}
        if (old.get("episodes"), old.get("steps")) == (res["episodes"], res["steps"]):
            res["rows"] = {**old.get("rows", {}), **res["rows"]}
    write_text_atomic(args.out, render(res) + "\n")
    write_text_atomic(args.out.with_suffix(".json"), json.dumps(res, indent=1) + "\n")


def main(argv=None) -> int:
    p = OneLineParser(description=__doc__.splitlines()[0])
    p.add_argument("--worker", choices=("ours", "trajopt"), help=argparse_hide())
    p.add_argument("--agent", choices=OURS)
    p.add_argument("--part", choices=("all", "ours", "rejax", "sb3"), default="all")
    p.add_argument("--seeds", type=int, default=None, help="seeds of ours and rejax (default 5; --quick 2)")
    p.add_argument("--sb3-seeds", type=int, default=None, help="SB3 seeds, one process each (default 1)")
    p.add_argument("--episodes", type=int, default=300)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--quick", action="store_true", help="20 episodes x 300 steps, 2 seeds, 1 SB3 seed")
    p.add_argument("--out", type=Path, default=RESULTS_DIR / "learners.md")
    p.add_argument("--render", action="store_true", help="only rewrite the report from its JSON")
    a = p.parse_args(argv)
    for name in ("seeds", "sb3_seeds", "episodes", "steps"):
        v = getattr(a, name)
        if v is not None and v < 1:
            p.error(f"--{name.replace('_', '-')} must be a positive integer, got {v}")
    if a.worker == "ours":
        emit_json(ours_worker(a.agent, a.seeds or 5, a.episodes, a.steps))
        return 0
    if a.worker == "trajopt":
        emit_json(trajopt_worker())
        return 0
    if a.render:
        res = json.loads(a.out.with_suffix(".json").read_text())
        _write(res, a)
        print(render(res))
        return 0
    try:
        res = orchestrate(a)
    except RuntimeError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    print(render(res))
    log(f"wrote {a.out} and {a.out.with_suffix('.json')}")
    return 0


def argparse_hide():
    import argparse

    return argparse.SUPPRESS


if __name__ == "__main__":
    sys.exit(main())
