"""Rehabilitation benchmark: one controller trained over movements and patients, on the held-out suite.

Trains ``--agent`` (any registered learner) with ``--task mixed --patients 0.3``
once per observation option in ``--obs`` (paper, rates, preview), plus a
specialist on the paper scenario alone, then runs :func:`elbow_jax.rehab.suite`
on every trained policy beside PID, computed torque, LQR + feed-forward, the
true-model computed torque and the trajopt oracle. Prints and writes
``benchmarks/results/rehab.md`` and ``.json`` with the targets of issue 11:

- median RMS error after 2 s <= PID's and <= 1.5x computed torque's (nominal) on every family;
- success rate within 0.175 rad >= 99 %;
- paper-scenario MSTE <= 1.02x the specialist's;
- training <= 60 s.

    python benchmarks/rehab.py                      # ppo, 3 obs options, 1000 patients per family
    python benchmarks/rehab.py --quick              # small: validates the pipeline in a few minutes
    python benchmarks/rehab.py --agent sac --obs rates --episodes 200
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from _common import RESULTS_DIR, machine_info, write_atomic  # noqa: E402


def parse_args(argv):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agent", default="ppo", help="learner name (elbow_jax.agents.names()) [ppo]")
    ap.add_argument("--obs", default="paper,rates,preview", help="observation options to compare [paper,rates,preview]")
    ap.add_argument("--task", default="mixed", help="training task distribution [mixed]")
    ap.add_argument("--patients", default="0.3", help="training population [0.3]")
    ap.add_argument("--episodes", type=int, default=None, help="learner n_episodes (iterations) [learner default]")
    ap.add_argument("--alpha", type=float, default=10.0, help="reward weight on e² [10]")
    ap.add_argument("--beta", type=float, default=1e-3, help="reward weight on τ² [0.001]")
    ap.add_argument("--suite-patients", type=int, default=1000, help="episodes per suite family [1000]")
    ap.add_argument("--oracle", type=int, default=32, help="oracle episodes per family [32]")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="tiny budget and suite (pipeline check)")
    ap.add_argument("--out", default=str(RESULTS_DIR / "rehab.md"))
    args = ap.parse_args(argv)
    from elbow_jax import agents, tasks

    try:
        agents.get(args.agent)
        args.obs_list = [o.strip() for o in args.obs.split(",") if o.strip()]
        for o in args.obs_list:
            tasks.env_options_from_flags(obs=o)
        tasks.env_options_from_flags(task=args.task, patients=args.patients)
        if args.suite_patients < 1 or args.oracle < 0 or (args.episodes is not None and args.episodes < 1):
            raise ValueError("--suite-patients and --episodes must be >= 1, --oracle >= 0")
    except ValueError as err:
        ap.exit(2, f"rehab.py: {err}\n")
    if args.quick:
        args.suite_patients, args.oracle = min(args.suite_patients, 32), min(args.oracle, 4)
        args.episodes = args.episodes or 20
    return args


def train_one(agent, args, obs: str, task: str, patients: str):
    """``(policy, env, env_params, train_s, compile_s)`` of one training run."""
    import dataclasses

    import jax

    from elbow_jax import tasks
    from elbow_jax.env import ElbowEnv

    env_kw, changes = tasks.env_options_from_flags(task=task, patients=patients, obs=obs)
    overrides = {}
    fields = {f.name for f in dataclasses.fields(agent.module.Config)}
    if env_kw:
        if "env_options" not in fields:
            raise SystemExit(f"rehab.py: {agent.name}'s Config has no env_options; cannot use --obs {obs}")
        overrides["env_options"] = tuple(sorted(env_kw.items()))
    if args.episodes is not None:
        overrides["n_episodes"] = args.episodes
    config = agent.config(**overrides)
    hp = agent.make_hparams(config, alpha=args.alpha, beta=args.beta, **changes)
    train, _, _ = agent.make_train(config)
    key = jax.random.key(args.seed)
    t0 = time.perf_counter()
    compiled = jax.jit(train).lower(key, hp).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    state, history = compiled(key, hp)
    jax.block_until_ready(state)
    train_s = time.perf_counter() - t0
    env = ElbowEnv(config.max_actions, **env_kw)
    return agent.policy(state, config, which="best"), env, hp.env, train_s, compile_s


def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    import jax
    import numpy as np

    from elbow_jax import agents, evaluate, rehab, tasks
    from elbow_jax.env import EnvParams

    agent = agents.get(args.agent)
    population = tasks.env_options_from_flags(patients=args.patients)[1]["population"]
    t_start = time.perf_counter()
    policy, _, spec_params, spec_s, _ = train_one(agent, args, "paper", "paper", "0")
    paper = EnvParams(alpha=spec_params.alpha, beta=spec_params.beta, max_actions=spec_params.max_actions,
                      n_actions=spec_params.n_actions)
    spec_mste = float(evaluate.evaluate(policy, paper)[1]["mste"])
    print(f"specialist (paper scenario): MSTE {spec_mste:.5f} rad², trained in {spec_s:.1f} s", flush=True)
    results = {"specialist_mste": spec_mste, "specialist_train_s": spec_s, "runs": {}}
    tables = []
    for obs in args.obs_list:
        policy, env, params, train_s, compile_s = train_one(agent, args, obs, args.task, args.patients)
        traj = jax.jit(lambda k: evaluate.rollout(policy, paper, k, env=env))(jax.random.key(0))
        mste = float(evaluate.metrics(traj)["mste"])
        print(f"obs={obs}: trained in {train_s:.1f} s (compile {compile_s:.1f} s); paper MSTE {mste:.5f}", flush=True)
        rows = rehab.suite({f"{args.agent}_{obs}": rehab.fixed(policy)}, args.suite_patients, population=population,
                           base=params, env=env, n_oracle=args.oracle, log=print)
        targets = check_targets(rows, f"{args.agent}_{obs}", mste, spec_mste, train_s)
        results["runs"][obs] = {"train_s": train_s, "compile_s": compile_s, "paper_mste": mste, "rows": rows,
                                "targets": targets}
        tables.append(f"#### {args.agent}, obs = {obs} (trained {train_s:.1f} s, compile {compile_s:.1f} s)\n\n"
                      + rehab.format_table(rows) + "\n" + "\n".join(f"- {k}: {v}" for k, v in targets.items()))
    info = machine_info()
    md = "\n".join([
        "### Rehabilitation suite", "",
        f"Machine: {info['cpu']}, {info['usable_cores']} usable cores, load average {info['load_avg_1_5_15']}; "
        f"agent {args.agent}, task {args.task}, patients {args.patients}, α = {args.alpha}, β = {args.beta}, "
        f"episodes {args.episodes or 'default'}, suite {args.suite_patients} episodes per family, oracle on "
        f"{args.oracle}. Specialist MSTE {spec_mste:.5f} rad². Total {time.perf_counter() - t_start:.0f} s.", "",
        *tables]) + "\n"
    print(md)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(out, md)
    write_atomic(out.with_suffix(".json"), json.dumps({"machine": info, "args": vars(args), **results},
                                                      indent=2, default=lambda o: np.asarray(o).tolist()))
    print(f"wrote {out} and {out.with_suffix('.json')}")
    return 0


def check_targets(rows, name, mste, spec_mste, train_s) -> dict:
    """Each target of issue 11 as ``"met"``/``"not met"`` with the figures."""
    out = {}
    fams = dict.fromkeys(r["family"] for r in rows)
    for fam in fams:
        by = {r["controller"]: r for r in rows if r["family"] == fam}
        mine, pid, ct = (by[k]["rms_after_2s_median"] for k in (name, "pid", "computed_torque"))
        ok = mine <= pid and mine <= 1.5 * ct
        out[f"{fam}: median RMS <= PID and <= 1.5x CT"] = (f"{'met' if ok else 'not met'} "
                                                          f"({mine:.3g} vs PID {pid:.3g}, CT {ct:.3g})")
        rate = by[name]["success_rate"]
        out[f"{fam}: success >= 99 %"] = f"{'met' if rate >= 0.99 else 'not met'} ({100 * rate:.1f} %)"
    out["paper MSTE <= 1.02x specialist"] = (f"{'met' if mste <= 1.02 * spec_mste else 'not met'} "
                                             f"({mste:.5f} vs {spec_mste:.5f})")
    out["training <= 60 s"] = f"{'met' if train_s <= 60 else 'not met'} ({train_s:.1f} s)"
    return out


if __name__ == "__main__":
    raise SystemExit(main())
