"""Issue 20's benchmark: APG under the exoskeleton preset against the tuned and paper-tuned classical laws.

(a) APG trained with ``--exo --exo-spread S`` (task ``mixed``, patients ±30 %, ``--obs rates`` with the
``∫e dt`` entry ``--integral 1.0``, reward α = 1, β = 1e-3, ``beta_rate`` = :data:`BETA_RATE` = 4e-5, which prices a
0.1 N·m step per 0.02 s like a 1 N·m hold, :func:`elbow_jax.agents.apg.torque_rate_cost`) for ``--seeds`` seeds;
(b) the tuned PID / ct_integral / impedance (:mod:`elbow_jax.cli.tuned_rows`) on the same distribution;
then the exo suite (:mod:`elbow_jax.evaluation.exo_suite`, seed 911_2031) with ``--patients`` per family and the
margins on ``--margin-episodes`` per family. Prints the table and checks every issue-20 target; writes
``benchmarks/results/exo.md`` atomically. Compile times are measured apart from run times.

    python benchmarks/exo.py                       # the full benchmark (coordinator: on a quiet machine)
    python benchmarks/exo.py --seeds 1 --patients 20 --iterations 300 --tuned-iters 50 --margin-episodes 4   # smoke
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import numpy as np  # noqa: E402
from _common import RESULTS_DIR, machine_info, write_atomic  # noqa: E402

BETA_RATE = 4e-5
FAMILIES = ("steps", "reaches", "sinusoids", "recorded_style")


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--patients", type=int, default=1000, help="episodes per family of the suite")
    p.add_argument("--spread", type=float, default=0.2, help="--exo-spread of training and suite")
    p.add_argument("--iterations", type=int, default=3000, help="APG iterations")
    p.add_argument("--tuned-iters", type=int, default=200, help="iterations of each tuned law")
    p.add_argument("--beta-rate", type=float, default=BETA_RATE)
    p.add_argument("--margin-episodes", type=int, default=16)
    p.add_argument("--out", default=str(RESULTS_DIR / "exo.md"))
    a = p.parse_args(argv)
    if min(a.seeds, a.patients, a.iterations, a.tuned_iters, a.margin_episodes) < 1 or not 0 <= a.spread < 1:
        p.error("counts must be >= 1 and 0 <= --spread < 1")
    return a


def train_apg(args, seed):
    """``(policy, env, env_params, train_s, compile_s)`` of one APG run under the exo device."""
    import jax

    from elbow_jax import agents
    from elbow_jax.agents.common import rollout_env
    from elbow_jax.cli import task_flags

    agent = agents.get("apg")
    env_kw, changes = task_flags.env_options_from_flags(task="mixed", patients="0.3", obs="rates", integral="1.0",
                                                        exo="on", exo_spread=args.spread)
    config = agent.config(env_options=tuple(sorted(env_kw.items())), n_episodes=args.iterations)
    hp = agent.make_hparams(config, beta_rate=args.beta_rate, **changes)
    key = jax.random.key(seed)
    t0 = time.perf_counter()
    compiled = jax.jit(agent.make_train(config)[0]).lower(key, hp).compile()
    t1 = time.perf_counter()
    state, _ = jax.block_until_ready(compiled(key, hp))
    t2 = time.perf_counter()
    return agent.policy(state, config), rollout_env(config), hp.env, t2 - t1, t1 - t0


def check(rows, margin_rows, learned, train_s, tuned_s) -> dict:
    """Each issue-20 target of one learned row: ``"met ..."`` / ``"not met ..."``."""
    by = {(r["family"], r["controller"]): r for r in rows}
    delay = {r["controller"]: r["margin"] for r in margin_rows if r["axis"] == "delay_steps"}
    out, verdict = {}, lambda ok, text: f"{'met' if ok else 'not met'} ({text})"
    for fam in FAMILIES:
        me, pid, ct = (by[(fam, k)] for k in (learned, "pid_tuned", "ct_integral_tuned"))
        paper = by[(fam, "pid_paper")]
        r = lambda row: row["rms_after_2s_median"]
        out[f"{fam}: RMS <= tuned PID, <= 1.5x tuned CT"] = verdict(r(me) <= r(pid) and r(me) <= 1.5 * r(ct),
                                                                  f"{r(me):.3g} vs {r(pid):.3g}, {r(ct):.3g}")
        d, dp = me["sum_abs_dtau_median"], pid["sum_abs_dtau_median"]
        out[f"{fam}: Σ|Δτ| <= 1.5x tuned PID"] = verdict(d <= 1.5 * dp, f"{d:.3g} vs {dp:.3g}")
        h, hp = me["power_above_5hz_median"], pid["power_above_5hz_median"]
        out[f"{fam}: power > 5 Hz <= tuned PID"] = verdict(h <= hp, f"{h:.3g} vs {hp:.3g}")
        out[f"{fam}: success >= 99 %"] = verdict(me["success_rate"] >= 0.99, f"{100 * me['success_rate']:.1f} %")
        out[f"{fam}: tuned PID better than paper PID"] = verdict(r(pid) < r(paper), f"{r(pid):.3g} vs {r(paper):.3g}")
    if delay:
        out["delay margin >= tuned PID"] = verdict(delay.get(learned, 0) >= delay.get("pid_tuned", 0),
                                                   f"{delay.get(learned)} vs {delay.get('pid_tuned')} steps")
    out["training <= 60 s"] = verdict(train_s <= 60, f"{train_s:.1f} s")
    out["tuned PID tuned in <= 5 s"] = verdict(tuned_s <= 5, f"{tuned_s:.1f} s")
    return out


def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    from elbow_jax.cli import task_flags, tuned_rows
    from elbow_jax.evaluation import exo_suite, rehab

    t_start = time.perf_counter()
    policies, envs, timing, base = {}, {}, {}, None
    for seed in range(args.seeds):
        policy, env, params, train_s, compile_s = train_apg(args, seed)
        name = f"apg_s{seed}"
        policies[name], envs[name], base = rehab.fixed(policy), env, params
        timing[name] = (train_s, compile_s)
        print(f"{name}: trained in {train_s:.1f} s (+{compile_s:.1f} s compile)", flush=True)
    extra, extra_envs, info = tuned_rows.trained_rows(base, 1, args.tuned_iters, log=print)
    policies.update(extra)
    envs.update(extra_envs)
    population = task_flags.env_options_from_flags(patients="0.3")[1]["population"]
    rows, margin_rows = exo_suite.run(policies, envs, args.patients, args.spread, base=base, env=envs["apg_s0"],
                                      population=population, families=FAMILIES, n_oracle=0,
                                      margin_episodes=args.margin_episodes, log=print)
    cols = ("rms_after_2s_median", "success_rate", "sum_abs_dtau_median", "peak_dtau_dt_median",
            "power_above_5hz_median")
    delay = {r["controller"]: r["margin"] for r in margin_rows if r["axis"] == "delay_steps"}
    lines = ["| family | controller | median RMS after 2 s (rad) | success | Σ\\|Δτ\\| (N·m) | peak dτ/dt (N·m/s) "
             "| power > 5 Hz | delay margin (steps) |", "|---|---|---:|---:|---:|---:|---:|---:|"]
    lines += [f"| {r['family']} | {r['controller']} | " + " | ".join(f"{r[c]:.3g}" for c in cols)
              + f" | {delay.get(r['controller'], '')} |" for r in rows]
    targets = {k: check(rows, margin_rows, k, timing[k][0], info["pid_tuned"]["train_s"]) for k in timing}
    md = [f"# Issue 20: APG under the exo preset (spread ±{args.spread:g})", "",
          f"{args.seeds} APG seeds x {args.iterations} iterations (beta_rate {args.beta_rate:g}); tuned laws "
          f"{args.tuned_iters} iterations; {args.patients} held-out episodes per family (seed "
          f"{exo_suite.EXO_SUITE_SEED}); margins on {args.margin_episodes} per family. Machine: {machine_info()}", "",
          "Training (run / compile, s): " + ", ".join(f"{k} {a:.1f}/{c:.1f}" for k, (a, c) in timing.items())
          + "; " + ", ".join(f"{k} {v['train_s']:.1f}/{v['compile_s']:.1f}" for k, v in info.items()), "",
          *lines, "", "## Targets", ""]
    for k, t in targets.items():
        met = sum(v.startswith("met") for v in t.values())
        md += [f"### {k}: {met}/{len(t)} met", ""] + [f"- {name}: {v}" for name, v in t.items()] + [""]
    md.append(f"Total wall time {time.perf_counter() - t_start:.0f} s.")
    text = "\n".join(md) + "\n"
    print(text)
    write_atomic(Path(args.out), text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
