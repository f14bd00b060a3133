"""Rehabilitation benchmark: one controller trained over movements and patients, on the held-out suite.

Trains each of ``--agent`` (comma list of registered learners, or ``all``) with
``--task mixed --patients 0.3`` once per observation option in ``--obs`` (paper,
rates, preview[:K]; with ``--integral Z``, ``--residual pid|ct`` and
``--residual-scale S`` as in train.py), plus a specialist per learner and option
on the paper scenario alone (same learner, options and budget; the nominal patient),
then runs :func:`elbow_jax.evaluation.rehab.suite` on every trained policy. The classical rows
(PID, computed torque, LQR + feed-forward, the true-model computed torque, the
trajopt oracle) are computed once on the same held-out episodes, and everything
goes into one combined table. Prints and writes ``benchmarks/results/rehab.md``
and ``.json`` with the targets of issue 11:

- median RMS error after 2 s <= PID's and <= 1.5x computed torque's (nominal) on every family;
- success rate within 0.175 rad >= 99 %;
- paper-scenario MSTE <= 1.02x the specialist's;
- training <= 60 s.

    python benchmarks/rehab.py                      # ppo, 3 obs options, 1000 patients per family
    python benchmarks/rehab.py --quick              # small: validates the pipeline in a few minutes
    python benchmarks/rehab.py --agent sac --obs rates --episodes 200
    python benchmarks/rehab.py --agent all --obs rates --integral 0.1 --residual pid \
        --set ppo.discrete=False --set ppo.n_episodes=1000

``--set AGENT.NAME=VALUE`` (repeatable; VALUE a Python literal) sets a field of that
learner's ``Config`` or ``HParams``; ``--episodes N`` sets every learner's ``n_episodes``.
Training seconds exclude compilation (the run is lowered and compiled first, then timed).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import numpy as np  # noqa: E402
from _common import RESULTS_DIR, machine_info, write_atomic  # noqa: E402


def _literal(text):
    import ast

    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def parse_sets(items, agent_names) -> dict:
    """``{agent: {field: value}}`` of ``--set AGENT.NAME=VALUE`` items (``ValueError`` on a bad one)."""
    out: dict = {}
    for item in items or ():
        key, eq, value = item.partition("=")
        agent, dot, field = key.partition(".")
        if not eq or not dot or not field:
            raise ValueError(f"--set must be AGENT.NAME=VALUE, got {item!r}")
        if agent not in agent_names:
            raise ValueError(f"--set {item!r}: {agent!r} is not among --agent {','.join(agent_names)}")
        out.setdefault(agent, {})[field] = _literal(value)
    return out


def parse_args(argv):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agent", default="ppo", help="learners, comma list or 'all' (elbow_jax.agents.names()) [ppo]")
    ap.add_argument("--obs", default="paper,rates,preview", help="observation options to compare [paper,rates,preview]")
    ap.add_argument("--integral", default="0", help="observe ∫e dt clipped to ±Z rad·s (0: off) [0]")
    ap.add_argument("--residual", default="none", help="learn a correction on a base controller: none, pid, ct [none]")
    ap.add_argument("--residual-scale", default="1", help="the correction's range / torque_max, in (0, 1] [1]")
    ap.add_argument("--task", default="mixed", help="training task distribution [mixed]")
    ap.add_argument("--patients", default="0.3", help="training population [0.3]")
    ap.add_argument("--episodes", type=int, default=None, help="every learner's n_episodes [learner default]")
    ap.add_argument("--set", action="append", default=[], metavar="AGENT.NAME=VALUE",
                    help="a Config or HParams field of one learner (repeatable)")
    ap.add_argument("--alpha", type=float, default=10.0, help="reward weight on e² [10]")
    ap.add_argument("--beta", type=float, default=1e-3, help="reward weight on τ² [0.001]")
    ap.add_argument("--alpha-abs", type=float, default=0.0, help="reward weight on |e| (1/rad) [0]")
    ap.add_argument("--suite-patients", type=int, default=1000, help="episodes per suite family [1000]")
    ap.add_argument("--oracle", type=int, default=32, help="oracle episodes per family [32]")
    ap.add_argument("--which", choices=("best", "final"), default="best",
                    help="the best in-scan greedy evaluation's parameters or the final ones [best]")
    ap.add_argument("--no-specialist", action="store_true", help="skip the specialists (no MSTE target)")
    ap.add_argument("--seed", type=int, default=0, help="first training seed [0]")
    ap.add_argument("--seeds", type=int, default=1, help="training seeds per learner and option, seed..seed+N-1; "
                    "with N > 1 a summary gives each family's median over seeds and the seeds meeting each target [1]")
    ap.add_argument("--quick", action="store_true", help="tiny budget and suite (pipeline check)")
    ap.add_argument("--out", default=str(RESULTS_DIR / "rehab.md"))
    args = ap.parse_args(argv)
    from elbow_jax import agents
    from elbow_jax.cli import task_flags as tasks

    try:
        args.agents = list(agents.names()) if args.agent == "all" else [a.strip() for a in args.agent.split(",")]
        for name in args.agents:
            agents.get(name)
        args.obs_list = [o.strip() for o in args.obs.split(",") if o.strip()]
        for o in args.obs_list:
            tasks.env_options_from_flags(obs=o, **options(args))
        tasks.env_options_from_flags(task=args.task, patients=args.patients)
        if args.suite_patients < 1 or args.oracle < 0 or args.seeds < 1 or args.seed < 0 or \
                (args.episodes is not None and args.episodes < 1):
            raise ValueError("--suite-patients, --seeds and --episodes must be >= 1, --oracle and --seed >= 0")
        args.sets = parse_sets(args.set, args.agents)
    except (ValueError, KeyError) as err:
        ap.exit(2, f"rehab.py: {err.args[0] if isinstance(err, KeyError) else err}\n")
    if args.quick:
        args.suite_patients, args.oracle = min(args.suite_patients, 32), min(args.oracle, 4)
        args.episodes = args.episodes or 20
    return args


def options(args) -> dict:
    """The memory and residual flags of ``args`` as :func:`elbow_jax.cli.task_flags.env_options_from_flags` keywords."""
    return {"integral": args.integral, "residual": args.residual, "residual_scale": args.residual_scale}


def train_one(agent, args, obs: str, task: str, patients: str, seed: int):
    """``(policy, env, env_params, train_s, compile_s)`` of one training run."""
    import dataclasses

    import jax

    from elbow_jax.cli import task_flags as tasks
    from elbow_jax.agents.common import rollout_env

    env_kw, changes = tasks.env_options_from_flags(task=task, patients=patients, obs=obs, **options(args))
    overrides, hp_over = {}, {}
    fields = {f.name for f in dataclasses.fields(agent.module.Config)}
    if env_kw:
        if "env_options" not in fields:
            raise SystemExit(f"rehab.py: {agent.name}'s Config has no env_options; cannot use --obs {obs}")
        overrides["env_options"] = tuple(sorted(env_kw.items()))
    if args.episodes is not None:
        overrides["n_episodes"] = args.episodes
    for k, v in args.sets.get(agent.name, {}).items():
        (overrides if k in fields else hp_over)[k] = v
    config = agent.config(**overrides)
    hp = agent.make_hparams(config, alpha=args.alpha, beta=args.beta, alpha_abs=args.alpha_abs, **hp_over, **changes)
    train, _, _ = agent.make_train(config)
    key = jax.random.key(seed)
    t0 = time.perf_counter()
    compiled = jax.jit(train).lower(key, hp).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    state, history = compiled(key, hp)
    jax.block_until_ready(state)
    train_s = time.perf_counter() - t0
    return agent.policy(state, config, which=args.which), rollout_env(config), hp.env, train_s, compile_s


def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    from elbow_jax import agents
    from elbow_jax.evaluation import rehab
    from elbow_jax.cli import task_flags as tasks

    population = tasks.env_options_from_flags(patients=args.patients)[1]["population"]
    t_start = time.perf_counter()
    results = {"runs": {}, "load_start": list(os.getloadavg())}
    learned_rows, targets_md, run_lines, base = [], [], [], None
    for name in args.agents:
        agent = agents.get(name)
        for obs in args.obs_list:
            for seed in range(args.seed, args.seed + args.seeds):
                label = f"{name}_{obs.replace(':', '')}" + (f"_s{seed}" if args.seeds > 1 else "")
                run, rows = evaluate_one(agent, args, obs, seed, label, population)
                params = run.pop("params")
                base = params if base is None else base
                results["runs"][label] = {**run, "base": f"{name}_{obs.replace(':', '')}", "seed": seed,
                                          "rows": rows}
                learned_rows += rows
                run_lines.append(f"- {label}: trained {run['train_s']:.1f} s (compile {run['compile_s']:.1f} s), "
                                 f"paper MSTE {run['paper_mste']:.5f} rad²" +
                                 ("" if run["specialist_mste"] is None else
                                  f", specialist {run['specialist_mste']:.5f} rad² ({run['specialist_train_s']:.1f} s)"))
    classical = rehab.suite({}, args.suite_patients, population=population, base=base, n_oracle=args.oracle, log=print)
    by_family = {}
    for r in learned_rows + classical:
        by_family.setdefault(r["family"], []).append(r)
    rows = [r for fam in by_family.values() for r in fam]
    for label, run in results["runs"].items():
        run["targets"] = check_targets(rows, label, run["paper_mste"], run["specialist_mste"], run["train_s"])
        targets_md.append(f"**{label}**: " + "; ".join(f"{k}: {v}" for k, v in run["targets"].items()))
    results["classical_rows"] = classical
    info = machine_info()
    load_start = results["load_start"]
    md = "\n".join([
        "### Rehabilitation suite", "",
        f"Machine: {info['cpu']}, {info['usable_cores']} usable cores, load average (1, 5, 15 min) at start "
        f"{[round(v, 2) for v in load_start]}, at end {info['load_avg_1_5_15']}; "
        f"agents {','.join(args.agents)}, obs {args.obs}, integral {args.integral}, residual {args.residual} "
        f"(scale {args.residual_scale}), task {args.task}, patients {args.patients}, α = {args.alpha}, "
        f"β = {args.beta}, α_abs = {args.alpha_abs}, episodes {args.episodes or 'default'}, "
        f"sets {args.set or 'none'}, "
        f"params {args.which}, seed {args.seed}; "
        f"suite {args.suite_patients} episodes per family, oracle on {args.oracle}. "
        f"Total {time.perf_counter() - t_start:.0f} s.", "", *run_lines, "",
        rehab.format_table(rows), *targets_md, *seed_summary(results["runs"], rows, args.seeds)]) + "\n"
    print(md)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(out, md)
    write_atomic(out.with_suffix(".json"), json.dumps({"machine": info, "args": vars(args), **results},
                                                      indent=2, default=lambda o: np.asarray(o).tolist()))
    print(f"wrote {out} and {out.with_suffix('.json')}")
    return 0


def paper_scenario(params):
    """The paper's step (nominal patient, π/4 from rest, 6 s) with a run's reward, levels, control period and
    torque bound (a run trained at another ``dt`` is evaluated at its own)."""
    from elbow_jax.env import EnvParams

    dt = float(params.dt)
    return EnvParams(alpha=params.alpha, beta=params.beta, max_actions=params.max_actions, n_actions=params.n_actions,
                     dt=dt, torque_max=params.torque_max, max_steps_in_episode=int(round(6.0 / dt)))


def evaluate_one(agent, args, obs: str, seed: int, label: str, population):
    """``(run, rows)``: train ``agent`` (and its specialist) with ``seed``, then the suite on its policy."""
    import jax

    from elbow_jax.env import evaluate
    from elbow_jax.evaluation import rehab

    spec_mste = spec_s = paper = None
    if not args.no_specialist:
        policy, env, spec_params, spec_s, spec_c = train_one(agent, args, obs, "paper", "0", seed)
        paper = paper_scenario(spec_params)
        spec_mste = float(evaluate.evaluate(policy, paper, env=env)[1]["mste"])
        print(f"{label} specialist (paper scenario): MSTE {spec_mste:.5f} rad², trained in {spec_s:.1f} s "
              f"(compile {spec_c:.1f} s)", flush=True)
    policy, env, params, train_s, compile_s = train_one(agent, args, obs, args.task, args.patients, seed)
    paper = paper or paper_scenario(params)
    traj = jax.jit(lambda k: evaluate.rollout(policy, paper, k, env=env))(jax.random.key(0))
    mste = float(evaluate.metrics(traj)["mste"])
    print(f"{label}: trained in {train_s:.1f} s (compile {compile_s:.1f} s); paper MSTE {mste:.5f}", flush=True)
    rows = rehab.suite({label: rehab.fixed(policy)}, args.suite_patients, population=population,
                       base=params, env=env, builtins=(), log=print)
    return {"train_s": train_s, "compile_s": compile_s, "paper_mste": mste, "specialist_mste": spec_mste,
            "specialist_train_s": spec_s, "params": params}, rows


def seed_summary(runs: dict, rows: list, n_seeds: int) -> list:
    """Markdown lines: per learner and option, each family's median RMS over seeds (median [min-max]) and the
    number of seeds meeting each target; nothing for one seed."""
    if n_seeds < 2:
        return []
    fams = list(dict.fromkeys(r["family"] for r in rows))
    ref = {(r["family"], r["controller"]): r["rms_after_2s_median"] for r in rows}
    out = ["", f"#### Over {n_seeds} training seeds", "",
           "Median RMS after 2 s (rad): median [min-max] over seeds of each seed's median over the family's "
           "patients; then how many seeds meet each target.", "",
           "| learner | " + " | ".join(fams) + " | all RMS targets | success ≥ 99 % | MSTE ≤ 1.02x | ≤ 60 s |",
           "|---|" + "---:|" * (len(fams) + 4)]
    bases = list(dict.fromkeys(run["base"] for run in runs.values()))
    for b in bases + ["pid", "computed_torque"]:
        mine = {k: v for k, v in runs.items() if v.get("base") == b}
        if not mine:
            cells = [f"{ref[(f, b)]:.2g}" for f in fams]
            out.append(f"| {b} | " + " | ".join(cells) + " | | | | |")
            continue
        cells = []
        for f in fams:
            v = np.array([ref[(f, k)] for k in mine])
            cells.append(f"{np.median(v):.2g} [{v.min():.2g}-{v.max():.2g}]")
        count = lambda pred: f"{sum(pred(run) for run in mine.values())}/{len(mine)}"
        rms_ok = lambda run: all(t.startswith("met") for k, t in run["targets"].items() if "RMS" in k)
        succ_ok = lambda run: all(t.startswith("met") for k, t in run["targets"].items() if "success" in k)
        mste_ok = lambda run: run["targets"].get("paper MSTE <= 1.02x specialist", "not met").startswith("met")
        time_ok = lambda run: run["targets"]["training <= 60 s"].startswith("met")
        out.append(f"| {b} | " + " | ".join(cells) + f" | {count(rms_ok)} | {count(succ_ok)} | {count(mste_ok)} "
                   f"| {count(time_ok)} |")
    return out


def check_targets(rows, name, mste, spec_mste, train_s) -> dict:
    """Each target of issue 11 as ``"met"``/``"not met"`` with the figures."""
    out = {}
    fams = dict.fromkeys(r["family"] for r in rows)
    for fam in fams:
        by = {r["controller"]: r for r in rows if r["family"] == fam}
        mine, pid, ct = (by[k]["rms_after_2s_median"] for k in (name, "pid", "computed_torque"))
        ok = mine <= pid and mine <= 1.5 * ct
        out[f"{fam}: RMS <= PID, <= 1.5x CT"] = (f"{'met' if ok else 'not met'} "
                                                 f"({mine:.3g} vs PID {pid:.3g}, CT {ct:.3g})")
        rate = by[name]["success_rate"]
        out[f"{fam}: success >= 99 %"] = f"{'met' if rate >= 0.99 else 'not met'} ({100 * rate:.1f} %)"
    if spec_mste is not None:
        out["paper MSTE <= 1.02x specialist"] = (f"{'met' if mste <= 1.02 * spec_mste else 'not met'} "
                                                 f"({mste:.5f} vs {spec_mste:.5f})")
    out["training <= 60 s"] = f"{'met' if train_s <= 60 else 'not met'} ({train_s:.1f} s)"
    return out


if __name__ == "__main__":
    raise SystemExit(main())
