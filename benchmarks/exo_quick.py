"""A quick look at a pid_mlp lever of ``benchmarks/exo.py``: its learner against the tuned PID alone, as ratios.

Takes ``exo.py``'s flags (same parser, same recipe, same training: :func:`exo.train_learner`), trains the first
learner's seeds and the tuned PID (seed 0, ``--tuned-iters``, the same cost), runs the exo suite on ``--patients``
held-out episodes per family without the paper rows, the other tuned laws or the margins, and prints, per family,
each seed's median RMS after 2 s, power above 5 Hz and Σ|Δτ| over the tuned PID's on the same episodes (a target
needs ≤ 1; ≤ 1.5 for Σ|Δτ|), and success. The figures of ``docs/guide/exoskeleton.md``'s residual-inputs table.
Here ``--beta-hf``, ``--pick-hf-weight`` and ``--pick-ref-hf-factor`` may list several values (each a row per seed,
``hf<W>_s<seed>`` / ``pick<V>_s<seed>`` / ``ref<F>_s<seed>``, on one compile: the weights and the reference are
traced) and ``--which both`` adds each seed's final parameters as a row (``..._final``). ``--print-pick-batch``
(with ``--pick-ref-tuned``) prints each row's picked parameters' median RMS and power share on the pick's own batch
(``--eval-episodes`` per family, the in-scan episodes) over the tuned PID's there: where the pick's view and the
suite's ratios below differ, the batch does not carry to the suite.

    python benchmarks/exo_quick.py --learners pid_mlp --seeds 3 --patients 200 --residual-inputs reference --start-tuned
    python benchmarks/exo_quick.py --learners pid_mlp --seeds 3 --patients 200 --hf-price-hz 5 --beta-hf 0,10,100 \
        --which both --print-gains
"""

from __future__ import annotations

import sys
import time

import numpy as np
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import exo as bench  # noqa: E402


def main(argv=None) -> int:
    args = bench.parse_args(sys.argv[1:] if argv is None else argv)
    from elbow_jax.cli import task_flags, tuned_rows
    from elbow_jax.evaluation import exo_suite, rehab

    t0 = time.perf_counter()
    gains_log, params_log = {}, ({} if args.print_pick_batch else None)
    runs, env, base, compile_s = bench.train_learner(args, args.learners[0], args.seeds, gains_log, params_log)
    names = [f"s{seed}" if isinstance(seed, int) else seed for seed in runs]
    policies = {k: rehab.fixed(policy) for k, (policy, _) in zip(names, runs.values())}
    envs = {k: env for k in policies}
    print("training s per seed:", [round(t, 1) for _, t in runs.values()], f"(+{compile_s:.1f} s compile)", flush=True)
    factories, tuned_envs, info = tuned_rows.trained_rows(base, 1, args.tuned_iters, 0, laws=("pid",),
                                                       beta_rate=args.beta_rate)
    policies.update(factories)
    envs.update(tuned_envs)
    if args.print_gains and gains_log:
        print("\n".join(bench.gain_lines(gains_log, info["pid_tuned"]["gains"])), flush=True)
    if params_log:
        print("\n".join(pick_batch_lines(args, params_log)), flush=True)
    population = task_flags.env_options_from_flags(patients="0.3")[1]["population"]
    rows, _ = exo_suite.run(policies, envs, args.patients, args.spread, base=base, env=env, population=population,
                            families=bench.FAMILIES, builtins=(), n_oracle=0)
    by = {(r["family"], r["controller"]): r for r in rows}
    print(" ".join(sys.argv[1:] if argv is None else argv))
    print("ratio columns: " + " ".join(names))
    for fam in bench.FAMILIES:
        pid = by[(fam, "pid_tuned")]
        ratio = lambda col: " ".join(f"{by[(fam, k)][col] / pid[col]:.3f}" for k in names)
        success = " ".join(f"{by[(fam, k)]['success_rate']:.3f}" for k in names)
        print(f"{fam:15s} pid rms {pid['rms_after_2s_median']:.4g} hf {pid['power_above_5hz_median']:.4g} | rms x "
              f"{ratio('rms_after_2s_median')} | hf x {ratio('power_above_5hz_median')} | dtau x "
              f"{ratio('sum_abs_dtau_median')} | succ {success}")
    print(f"wall {time.perf_counter() - t0:.0f} s")
    return 0


def pick_batch_lines(args, params_log: dict) -> list[str]:
    """One line per row: its scored parameters' median RMS after 2 s and power share above ``--pick-hf-hz`` on the
    pick's batch (:func:`elbow_jax.agents.hybrid.reference_terms`), each over the tuned PID's on it, per family."""
    from elbow_jax import agents
    from elbow_jax.agents.evaluation import SUITE_AS_TRAINING

    agent, config, hp, ref = (agents.get(args.learners[0]), params_log["config"], params_log["hp"],
                              np.asarray(params_log["pick_ref"]))
    lines = ["pick batch over the tuned PID (rms x / hf x), families " + " ".join(SUITE_AS_TRAINING)]
    for key, flat in params_log.items():
        if key in ("config", "hp", "pick_ref"):
            continue
        ratio = np.exp(np.asarray(agent.reference_terms(config, flat, hp)) - ref)
        label = f"s{key}" if isinstance(key, int) else key
        lines.append(f"{label} pick batch: rms x " + " ".join(f"{v:.3f}" for v in ratio[0]) + " | hf x "
                     + " ".join(f"{v:.3f}" for v in ratio[1]))
    return lines


if __name__ == "__main__":
    sys.exit(main())
