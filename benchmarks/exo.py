"""Issue 20's benchmark: the learned controllers under the exoskeleton preset against the tuned and paper-tuned laws.

The recipe (:data:`RECIPE`), the same for every learner and for the tuned laws: task ``mixed``, patients ±30 %,
``--exo --exo-spread S``, observation ``--obs rates`` with the ``∫e dt`` entry ``--integral 0.05:0.1`` (clip 0.05
rad·s, integrating within 0.1 rad: the tuned laws' anti-windup, :mod:`elbow_jax.agents.tuned`), reward
(:data:`REWARD`) α = 1 on e² and α_abs = 1 on |e| (without it the e² of the large steps' saturated transients
outweighs the small errors that the RMS after 2 s measures), β = 1e-3, training cost ``beta_rate`` =
:data:`BETA_RATE` = 4e-5 (prices a 0.1 N·m step per 0.02 s like a 1 N·m hold,
:func:`elbow_jax.agents.objective.torque_rate_cost`). The learners' objective window (``--reward-window-s``,
``--early-weight``: the rewards before the window weighted by the early weight, in the training cost and the in-scan
best, :func:`elbow_jax.agents.objective.reward_weight`) and pid_mlp's ``--gain-lr-scale`` default to off (:data:`WINDOW`,
:data:`GAIN_LR_SCALE`: preliminary 3-seed runs found no setting that meets every target, see
``docs/guide/exoskeleton.md``); the tuned laws never get the window. Learners (``--learners``; ``--seeds`` seeds of the first,
``--other-seeds`` of the others), one compile per learner:

- ``pid_mlp`` (:mod:`elbow_jax.agents.hybrid`), the candidate: the PID law with gravity and reference
  feed-forward plus a 32-32 tanh MLP residual whose head starts at zero, trained jointly by APG's loop (lr 1e-3);
- ``apg``: plain APG (a 64-64 MLP from scratch), kept as the row to beat.

pid_mlp's levers, off by default (preliminary 3-seed runs met no more targets than the recipe, see
``docs/guide/exoskeleton.md``): ``--residual-inputs`` (what the residual reads:
:data:`elbow_jax.agents.hybrid.RESIDUAL_INPUTS`), ``--start-tuned`` (the law starts at the PID tuned first, exactly as
the ``pid_tuned`` row, its tuning time counted in the learner's), ``--freeze-gains`` (the law's gains held at their
start, the residual alone trained), ``--residual-filter-hz`` (a low-pass on the residual's output, its state in the
controller), ``--residual-rate-scale`` (a training price on the residual's own torque rate,
:mod:`elbow_jax.agents.residual_filter`), ``--hf-price-hz F --beta-hf W`` (a training price on the motor torque's
energy above F Hz, :mod:`elbow_jax.agents.spectral_price`), ``--learner-beta-rate`` (the learners' torque-rate price
apart from the tuned laws'), ``--which final`` (the learners' final parameters in the suite, not the in-scan best).
``--pick-hf-hz F --pick-hf-weight V`` (the in-scan best pick also charges each family V times the log of its median
share of torque power above F Hz, :func:`elbow_jax.agents.evaluation.family_batch`; ``--pick-ref-tuned``: and
its shortfall against the tuned PID's on the same batch; ``--pick-ref-hf-factor F``: against F times the tuned PID's
share, a margin, :func:`elbow_jax.agents.hybrid.lower_reference_share`; ``--pick-ref-rms-factor F``: against F times
its RMS, :func:`elbow_jax.agents.pick_terms.lower_reference_rms`; ``--pick-ref-exo-only``: on the exo suite's
four families only, not the paper family), ``--eval-episodes N`` (the
learners' in-scan evaluation batch per family). ``--start-blend B`` (with ``--start-tuned``: the law starts at
``tuned + B·(paper − tuned)`` in log-gains; ``--start-blend-kd``: the derivative gain's own B). ``--print-gains`` prints pid_mlp's law gains at the start, the best pick (and its iteration) and the end of each
seed's training, beside the tuned PID's.

Then the tuned PID / ct_integral / impedance (:mod:`elbow_jax.cli.tuned_rows`) on the same distribution and reward,
with the same ``beta_rate`` (without it the tuned PID's derivative gain grows and it lost to the paper PID on steps),
the exo suite (:mod:`elbow_jax.evaluation.exo_suite`, seed 911_2031) with ``--patients`` per family, and the margins
on ``--margin-episodes`` per family. Prints the table and checks every issue-20 target for each learned row;
writes ``benchmarks/results/exo.md`` atomically. Compile times are measured apart from run times.

    python benchmarks/exo.py              # the full benchmark (coordinator: on a quiet machine; ~15 min on 2 cores)
    python benchmarks/exo.py --seeds 2 --other-seeds 1 --patients 50 --iterations 600 --margin-episodes 8  # smoke
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from _common import machine_info, write_atomic  # noqa: E402
from exo_args import (BETA_RATE, FAMILIES, GAIN_LR_SCALE, LEARNERS, RECIPE, RESIDUAL_INPUTS, REWARD,  # noqa: E402,F401
                      WINDOW, _usage, parse_args)


def train_learner(args, name: str, n_seeds: int, gains_log: dict | None = None, params_log: dict | None = None):
    """``{seed: (policy, train_s)}``, the env, the training MDP and the compile time of ``name`` under the device.
    For pid_mlp, ``gains_log`` (when given) gets ``{seed: {"start"|"best"|"final": {gain: value}}}``, the law's
    gains in physical units (:func:`elbow_jax.agents.hybrid.gains`); ``params_log`` (when given) gets
    ``{"config": the config, "hp": the hyperparameters, seed: the scored (best or final) parameters}`` and, with
    ``--pick-ref-tuned``, ``"pick_ref"``: the tuned PID's terms on the pick's batch (no margin)."""
    import jax

    from elbow_jax import agents
    from elbow_jax.agents.common import rollout_env
    from elbow_jax.cli import task_flags

    agent = agents.get(name)
    env_kw, changes = task_flags.env_options_from_flags(**RECIPE, exo_spread=args.spread)
    own = {"gain_lr_scale": args.gain_lr_scale, "residual_inputs": args.residual_inputs,
           "freeze_gains": args.freeze_gains, "residual_filter_hz": args.residual_filter_hz,
           "residual_rate_scale": args.residual_rate_scale, "hf_price_hz": args.hf_price_hz,
           "pick_hf_hz": args.pick_hf_hz} if name == "pid_mlp" else {}
    own_hp = {"beta_hf": args.beta_hf[0], "pick_hf_weight": args.pick_hf_weight[0]} if name == "pid_mlp" else {}
    config = agent.config(env_options=tuple(sorted(env_kw.items())), n_episodes=args.iterations,
                          eval_episodes=args.eval_episodes, **own)
    beta_rate = args.beta_rate if args.learner_beta_rate is None else args.learner_beta_rate
    hp = agent.make_hparams(config, beta_rate=beta_rate, reward_window_s=args.reward_window_s,
                            early_weight=args.early_weight, **REWARD, **changes, **own_hp)
    first_s = compile_first = 0.0
    if (args.start_tuned or args.pick_ref_tuned) and name == "pid_mlp":  # the PID tuned as the tuned row is, seed 0
        import numpy as np

        from elbow_jax.agents import tuned
        from elbow_jax.cli import tuned_rows
        from elbow_jax.controllers import tuned_laws as laws

        law = tuned_rows.train_law("pid", hp.env, dict(config.env_options).get("delay_steps", 0), args.tuned_iters, 0,
                                   args.beta_rate)
        pid = np.asarray(jax.device_get(tuned.select_params(law["state"], "best")), np.float64)
        first_s, compile_first = law["train_s"], law["compile_s"]
        if args.pick_ref_tuned:  # the tuned PID's terms on the pick's batch: the law with a zero residual
            ref = dataclasses.replace(config, initial_log_gains=tuple(float(v) for v in pid))
            pick_ref = agent.reference_terms(ref, agent.initial_params(ref, jax.random.key(0)), hp)
            hp = hp.replace(pick_ref=charged_reference(args, agent, pick_ref, args.pick_ref_hf_factor[0],
                                                       args.pick_ref_rms_factor[0]))
            if params_log is not None:  # exo_quick.py --print-pick-batch: the tuned PID's own terms (no margin)
                params_log["pick_ref"] = pick_ref
        if args.start_tuned:
            paper = np.asarray(laws.initial_log_gains("pid", tuned.names(agent.law_config(config))), np.float64)
            blend = np.full(pid.shape, args.start_blend)
            if args.start_blend_kd is not None:  # the derivative gain's own blend
                blend[list(tuned.names(agent.law_config(config))).index("kd")] = args.start_blend_kd
            start = pid + blend * (paper - pid)  # 0: the tuned PID's log-gains, 1: the paper design's
            config = dataclasses.replace(config, initial_log_gains=tuple(float(v) for v in start))
    t0 = time.perf_counter()
    compiled = jax.jit(agent.make_train(config)[0]).lower(jax.random.key(0), hp).compile()
    compile_s, out = time.perf_counter() - t0 + compile_first, {}
    weights = ([(w, v, f, r) for w in args.beta_hf for v in args.pick_hf_weight for f in args.pick_ref_hf_factor
                for r in args.pick_ref_rms_factor] if name == "pid_mlp" else [None])
    for weight, seed in ((w, s) for w in weights for s in range(n_seeds)):  # one compile: the weights are traced
        t1 = time.perf_counter()
        run_hp = hp if weight is None else hp.replace(beta_hf=weight[0], pick_hf_weight=weight[1])
        if weight is not None and len(args.pick_ref_hf_factor) * len(args.pick_ref_rms_factor) > 1:  # a sweep:
            run_hp = run_hp.replace(pick_ref=charged_reference(args, agent, pick_ref, weight[2], weight[3]))  # one ref
        state, _ = jax.block_until_ready(compiled(jax.random.key(seed), run_hp))
        key = seed if len(weights) == 1 else sweep_label(args, weight) + f"_s{seed}"
        train_s = time.perf_counter() - t1 + first_s
        out[key] = (agent.policy(state, config, "final" if args.which == "final" else "best"), train_s)
        if params_log is not None:
            params_log.update({"config": config, "hp": hp, key: agent.select_params(state, "final" if args.which
                                                                                    == "final" else "best")})
        if args.which == "both":  # exo_quick.py: the final parameters as a row of their own
            out[f"s{key}_final" if isinstance(key, int) else f"{key}_final"] = (agent.policy(state, config, "final"),
                                                                               train_s)
        if gains_log is not None and name == "pid_mlp":
            start = agent.initial_params(config, jax.random.key(0))
            gains_log[key] = {w: agent.gains(p, config) for w, p in
                              (("start", start), (f"best (iteration {int(state.best.episode)})",
                                                  agent.select_params(state, "best")),
                               ("final", agent.select_params(state, "final")))}
    return out, rollout_env(config), hp.env, compile_s


def charged_reference(args, agent, pick_ref, share_factor: float, rms_factor: float = 1.0):
    """The ``pick_ref`` the pick charges: the tuned PID's terms with its share lowered by ``share_factor``
    (:func:`elbow_jax.agents.hybrid.lower_reference_share`), its RMS by ``rms_factor``
    (:func:`elbow_jax.agents.pick_terms.lower_reference_rms`; both 1: the terms themselves) and, with
    ``--pick-ref-exo-only``, the paper family's terms set out of reach (1e6 in log: no shortfall there)."""
    from elbow_jax.agents.evaluation import SUITE_AS_TRAINING
    from elbow_jax.agents.pick_terms import lower_reference_rms

    ref = lower_reference_rms(agent.lower_reference_share(pick_ref, share_factor), rms_factor)
    return ref.at[:, SUITE_AS_TRAINING.index("paper")].set(1e6) if args.pick_ref_exo_only else ref


def sweep_label(args, weight: tuple) -> str:
    """``hf<W>``, ``pick<V>``, ``ref<F>`` and/or ``rms<F>``: the swept weights and factors of one row (those given
    more than one value)."""
    parts = [f"{tag}{v:g}" for tag, v, values in (("hf", weight[0], args.beta_hf),
                                                  ("pick", weight[1], args.pick_hf_weight),
                                                  ("ref", weight[2], args.pick_ref_hf_factor),
                                                  ("rms", weight[3], args.pick_ref_rms_factor))
             if len(values) > 1]
    return "_".join(parts)


def gain_lines(gains_log: dict, tuned_gains: dict) -> list[str]:
    """One line per seed and stage: the law's gains and, in brackets, each over the tuned PID's."""
    fmt = lambda g: ", ".join(f"{k} {v:.4g} [x{v / tuned_gains[k]:.2f}]" if k in tuned_gains else f"{k} {v:.4g}"
                              for k, v in g.items())
    lines = ["pid_tuned gains: " + ", ".join(f"{k} {v:.4g}" for k, v in tuned_gains.items())]
    for seed, stages in gains_log.items():
        label = f"s{seed}" if isinstance(seed, int) else seed
        lines += [f"{label} {stage} gains: {fmt(g)}" for stage, g in stages.items()]
    return lines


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
    if len(args.beta_hf) > 1 or len(args.pick_hf_weight) > 1 or len(args.pick_ref_hf_factor) > 1 \
            or len(args.pick_ref_rms_factor) > 1 \
            or len(args.start_blend_values) > 1 or len(args.start_blend_kd_values) > 1 \
            or args.which == "both" or args.print_pick_batch:
        _usage("exo.py takes one --beta-hf, one --pick-hf-weight, one --pick-ref-hf-factor, one --pick-ref-rms-factor, "
               "one --start-blend, one "
               "--start-blend-kd and --which best or final (exo_quick.py sweeps several, does both and "
               "--print-pick-batch)")
    from elbow_jax.cli import task_flags, tuned_rows
    from elbow_jax.evaluation import exo_suite, rehab

    t_start = time.perf_counter()
    policies, envs, timing, base, first, gains_log = {}, {}, {}, None, None, {}
    for learner in args.learners:
        runs, env, params, compile_s = train_learner(args, learner, args.seeds if first is None else args.other_seeds,
                                                     gains_log if first is None else None)
        base = params if base is None else base  # every learner trains on the same MDP (RECIPE)
        for seed, (policy, train_s) in runs.items():
            name = f"{learner}_s{seed}"
            first = first or name
            policies[name], envs[name], timing[name] = rehab.fixed(policy), env, (train_s, compile_s)
            print(f"{name}: trained in {train_s:.1f} s (+{compile_s:.1f} s compile, once per learner)", flush=True)
    t_learned = time.perf_counter()
    tuned_factories, tuned_envs, info = tuned_rows.trained_rows(base, 1, args.tuned_iters, 0, log=print,
                                                                beta_rate=args.beta_rate)  # the learners' cost
    policies.update(tuned_factories)
    envs.update(tuned_envs)
    gains_md = gain_lines(gains_log, info["pid_tuned"]["gains"]) if args.print_gains and gains_log else []
    print("\n".join(gains_md), flush=True)
    population = task_flags.env_options_from_flags(patients="0.3")[1]["population"]
    t_tuned = time.perf_counter()
    rows, margin_rows = exo_suite.run(policies, envs, args.patients, args.spread, base=base, env=envs[first],
                                      population=population, families=FAMILIES, n_oracle=0,
                                      margin_episodes=args.margin_episodes, log=print)
    t_suite = time.perf_counter()
    cols = ("rms_after_2s_median", "success_rate", "sum_abs_dtau_median", "peak_dtau_dt_median",
            "power_above_5hz_median")
    delay = {r["controller"]: r["margin"] for r in margin_rows if r["axis"] == "delay_steps"}
    lines = ["| family | controller | median RMS after 2 s (rad) | success | Σ\\|Δτ\\| (N·m) | peak dτ/dt (N·m/s) "
             "| power > 5 Hz | delay margin (steps) |", "|---|---|---:|---:|---:|---:|---:|---:|"]
    lines += [f"| {r['family']} | {r['controller']} | " + " | ".join(f"{r[c]:.3g}" for c in cols)
              + f" | {delay.get(r['controller'], '')} |" for r in rows]
    targets = {k: check(rows, margin_rows, k, timing[k][0], info["pid_tuned"]["train_s"]) for k in timing}
    md = [f"# Issue 20: learned controllers under the exo preset (spread ±{args.spread:g})", "",
          f"Recipe: {RECIPE}, reward {REWARD}, beta_rate {args.beta_rate:g}; learners' objective window from "
          f"{args.reward_window_s:g} s (early weight {args.early_weight:g}), pid_mlp gain_lr_scale "
          f"{args.gain_lr_scale:g}{' (gains frozen)' if args.freeze_gains else ''}, residual inputs "
          f"{args.residual_inputs}, residual low-pass {args.residual_filter_hz:g} Hz (0: none), residual rate price "
          f"{args.residual_rate_scale:g}x, power price above {args.hf_price_hz:g} Hz (0: none) weight "
          f"{args.beta_hf[0]:g}, best pick's power term above {args.pick_hf_hz:g} Hz (0: none) weight "
          f"{args.pick_hf_weight[0]:g}{' against the tuned PID' if args.pick_ref_tuned else ''}"
          f"{f' (its share x{args.pick_ref_hf_factor[0]:g})' if args.pick_ref_hf_factor[0] != 1 else ''}"
          f"{f' (its RMS x{args.pick_ref_rms_factor[0]:g})' if args.pick_ref_rms_factor[0] != 1 else ''}"
          f"{' (the exo families only)' if args.pick_ref_exo_only else ''}, "
          f"in-scan evaluation episodes {args.eval_episodes} (0: 16), {args.which} parameters, start at the tuned PID "
          f"{'on' if args.start_tuned else 'off'} (blend {args.start_blend:g} toward the paper design"
          f"{'' if args.start_blend_kd is None else f', kd {args.start_blend_kd:g}'}), learners' beta_rate "
          f"{args.beta_rate if args.learner_beta_rate is None else args.learner_beta_rate:g}. "
          f"{args.seeds} seeds of {args.learners[0]}, "
          f"{args.other_seeds} of each other learner ({', '.join(args.learners[1:]) or 'none'}), "
          f"{args.iterations} iterations each; tuned laws "
          f"{args.tuned_iters} iterations; {args.patients} held-out episodes per family (seed "
          f"{exo_suite.EXO_SUITE_SEED}); margins on {args.margin_episodes} per family. Machine: {machine_info()}", "",
          "Training (run / compile, s): " + ", ".join(f"{k} {a:.1f}/{c:.1f}" for k, (a, c) in timing.items())
          + "; " + ", ".join(f"{k} {v['train_s']:.1f}/{v['compile_s']:.1f}" for k, v in info.items()), "",
          *lines, "", *([f"- {g}" for g in gains_md] + [""] if gains_md else []), "## Targets", ""]
    for k, t in targets.items():
        met = sum(v.startswith("met") for v in t.values())
        md += [f"### {k}: {met}/{len(t)} met", ""] + [f"- {name}: {v}" for name, v in t.items()] + [""]
    for learner in args.learners:
        mine = [t for k, t in targets.items() if k.startswith(f"{learner}_s")]
        every = sum(all(v.startswith("met") for v in t.values()) for t in mine)
        md.append(f"{learner}: {every}/{len(mine)} seeds meet every target.")
    md.append("")
    md.append(f"Wall time {time.perf_counter() - t_start:.0f} s: learners {t_learned - t_start:.0f}, tuned laws "
              f"{t_tuned - t_learned:.0f}, suite and margins {t_suite - t_tuned:.0f}.")
    text = "\n".join(md) + "\n"
    print(text)
    write_atomic(Path(args.out), text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
