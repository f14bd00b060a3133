"""A quick look at a pid_mlp lever of ``benchmarks/exo.py``: its learner against the tuned PID alone, as ratios.

Takes ``exo.py``'s flags (same parser, same recipe, same training: :func:`exo.train_learner`), trains the first
learner's seeds and the tuned PID (seed 0, ``--tuned-iters``, the same cost), runs the exo suite on ``--patients``
held-out episodes per family without the paper rows, the other tuned laws or the margins, and prints, per family,
each seed's median RMS after 2 s, power above 5 Hz and Σ|Δτ| over the tuned PID's on the same episodes (a target
needs ≤ 1; ≤ 1.5 for Σ|Δτ|), and success. The figures of ``docs/guide/exoskeleton.md``'s residual-inputs table.
Here ``--beta-hf``, ``--pick-hf-weight`` and ``--pick-ref-hf-factor`` may list several values (each a row per seed,
``hf<W>_s<seed>`` / ``pick<V>_s<seed>`` / ``ref<F>_s<seed>``, on one compile: the weights and the reference are
traced; ``--pick-ref-rms-factor`` too, ``rms<F>_s<seed>``), so may ``--start-blend`` and ``--start-blend-kd``
(every pair a compile of its own, its rows prefixed ``b<B>_kd<K>_``; the tuned PID and the suite once for all), and
``--which both`` adds each seed's final parameters as a row (``..._final``). ``--print-pick-batch`` (with
``--pick-ref-tuned``) prints each row's picked parameters' median RMS and power share on the pick's own batch
(``--eval-episodes`` per family, the in-scan episodes) over the tuned PID's there: where the pick's view and the
suite's ratios below differ, the batch does not carry to the suite.

    python benchmarks/exo_quick.py --learners pid_mlp --seeds 3 --patients 200 --residual-inputs reference --start-tuned
    python benchmarks/exo_quick.py --learners pid_mlp --seeds 3 --patients 200 --hf-price-hz 5 --beta-hf 0,10,100 \
        --which both --print-gains
"""

from __future__ import annotations

import copy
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
    policies, envs, names = {}, {}, []
    for blend, blend_kd in start_grid(args):  # one compile per start; the suite once, on every row
        one = copy.copy(args)
        one.start_blend, one.start_blend_kd = blend, blend_kd
        gains_one, params_one = {}, ({} if args.print_pick_batch else None)
        runs, env, base, compile_s = bench.train_learner(one, args.learners[0], args.seeds, gains_one, params_one)
        prefix = "" if len(start_grid(args)) == 1 else f"b{blend:g}_kd{'=b' if blend_kd is None else f'{blend_kd:g}'}_"
        label = lambda key: prefix + (f"s{key}" if isinstance(key, int) else key)
        names += [label(key) for key in runs]
        policies.update({label(key): rehab.fixed(policy) for key, (policy, _) in runs.items()})
        envs.update({label(key): env for key in runs})
        gains_log.update({label(key): g for key, g in gains_one.items()})
        if params_one:
            log_pick_params(params_log, params_one, label)
        print(f"{prefix or 'training '}s per seed:", [round(t, 1) for _, t in runs.values()],
              f"(+{compile_s:.1f} s compile)", flush=True)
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


def start_grid(args) -> list[tuple]:
    """The ``(--start-blend, --start-blend-kd)`` pairs (every value of each, kd's None: the other gains' blend), in
    the order given: one compile each (the start is the config's)."""
    return [(b, k) for b in args.start_blend_values for k in args.start_blend_kd_values]


def log_pick_params(params_log: dict, params_one: dict, label) -> None:
    """Add one start pair's rows to ``params_log``: ``params_one`` is :func:`exo.train_learner`'s ``params_log`` for
    that pair (``pick_ref``, ``config``, ``hp`` and each row's parameters); ``pick_ref`` (the tuned PID's terms, the
    same for every start) is kept once, and each row as ``label(key): (flat, config, hp)`` with its own pair's
    ``config`` (the start is the config's) and ``hp``."""
    params_log.setdefault("pick_ref", params_one["pick_ref"])
    params_log.update({label(key): (flat, params_one["config"], params_one["hp"]) for key, flat in params_one.items()
                       if key not in ("config", "hp", "pick_ref")})


def pick_batch_lines(args, params_log: dict) -> list[str]:
    """One line per row of ``params_log`` (:func:`log_pick_params`): its scored parameters' median RMS after 2 s and
    power share above ``--pick-hf-hz`` on the pick's batch (:func:`elbow_jax.agents.hybrid.reference_terms` with the
    row's own config and hp), each over the tuned PID's on it, per family."""
    from elbow_jax import agents
    from elbow_jax.agents.evaluation import SUITE_AS_TRAINING

    agent, ref = agents.get(args.learners[0]), np.asarray(params_log["pick_ref"])
    lines = ["pick batch over the tuned PID (rms x / hf x), families " + " ".join(SUITE_AS_TRAINING)]
    for key, row in params_log.items():
        if key == "pick_ref":
            continue
        flat, config, hp = row
        ratio = np.exp(np.asarray(agent.reference_terms(config, flat, hp)) - ref)
        label = f"s{key}" if isinstance(key, int) else key
        lines.append(f"{label} pick batch: rms x " + " ".join(f"{v:.3f}" for v in ratio[0]) + " | hf x "
                     + " ".join(f"{v:.3f}" for v in ratio[1]))
    return lines


if __name__ == "__main__":
    sys.exit(main())
