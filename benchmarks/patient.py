"""Issue 21's learned-control targets: a learned exoskeleton controller against the tuned baselines on muscle patients.

Two target cells of :class:`~elbow_jax.env.human_exo.HumanExoEnv` (:data:`CELLS`), each with its own training
distribution and reward, and its held-out patients from the patient suite's grid and seed
(:data:`~elbow_jax.evaluation.patient_suite.PATIENT_SUITE_SEED`, never a training seed):

- ``spasticity``: passive patients of Ashworth grade 2-3, strength 0.5-1; reward tracking plus the cuff's
  interaction torque (α e² + β τ² + γ τ_int² + γ_peak max(0, |τ_int| − τ_peak)², γ = ``--gamma-int``, γ_peak =
  ``--gamma-peak`` 0.1 over τ_peak = ``--peak-threshold`` 3 N·m: the hinge charges the peaks that the target
  measures, which τ_int² (an RMS charge) does not single out; without it the learner lowered the RMS, not the peak);
  held out: MAS 2 and 3 × strength 1 and 0.5.
  Target: the learned controller's mean peak |τ_int| at least 10.6 % below the tuned impedance's, at no worse
  tracking RMS (the RMS change is reported).
- ``assist``: cooperative (volitional) patients at half strength, MAS 0-3; the ``assist`` reward preset
  (α_band on the error outside ``--band`` rad, β_power on the device's positive power, α = ``--alpha-assist``
  on e²); held out: MAS 0, 1, 2, 3 × strength 0.5 × cooperative. Target: in-band fraction (max |e| over the whole
  episode <= 0.05 rad, :data:`~elbow_jax.evaluation.patient_suite.IN_BAND_RAD`) >= 99 % with less positive
  device work than the tuned impedance; the patient's share of the work is reported.
- ``assist_volitional``: the assist target in the issue's own words, "Assist-as-needed with a volitional patient at
  half strength": volitional (cooperative) patients at half strength, no spasticity named, so MAS 0 (trained and
  held out); the same reward and target as ``assist``, whose MAS 0-3 figure stays beside it (not a default cell:
  ``--cells assist,assist_volitional``).

``--learner-reward FIELD=VALUE,...`` gives the learner an objective of its own (the baselines keep the cell's, so
the tuned impedance the target names is unchanged): e.g. ``alpha=0,beta=0,beta_power=5,band_rad=0.035``, the
target's own terms: no tracking cost inside a dead band, the hinge outside it, and a steep price on the device's
positive power (max(0, τ φ̇), one-sided: braking is free). ``--laws ...,impedance_learner_reward`` tunes an
impedance on that objective too, beside the rest.

``--laws`` picks the baselines tuned (impedance always, the learner starts from it); ``impedance_cuff``
(:func:`~elbow_jax.controllers.assist.impedance_cuff`, not a default row) gives the impedance the learner's cuff
sensor: the law about the forearm angle the cuff implies, φ − τ_int / k_cuff. ``--cuff-ff 1`` starts the learner's
c_i at K / k_cuff, so its law starts as that impedance. ``impedance_support``
(:func:`~elbow_jax.controllers.assist.impedance_support`, not a default row) is the impedance plus a tuned fraction of
the patient's own holding torque: the same per-patient calibration as the learner's ``--patient-ff 1``, so a
learner that observes it meets an impedance that has it.

The learned controller (:func:`hybrid_family`): impedance plus feed-forward plus an MLP residual,
``τ = clip(−K e − B ė + c_a θ̈_d + c_i τ_int + c_v θ̇_d + g_s sin φ + g_c cos φ + g_0 + net(obs), ±τ_max)``, the
log-gains starting at the same seed's tuned impedance, the gravity feed-forward at the average training patient's
holding torque (:func:`holding_torque_fit`; ``--gravity-ff F`` starts it at the fraction F), or with
``--patient-ff 1`` at F times the patient's own (a 7th observation, :func:`with_patient_obs`), the other feed-forward at 0 and the
net's head near 0, all trained jointly by APG's loop
(:func:`elbow_jax.agents.apg.make_loop`: gradients through the muscles, truncated windows, the best greedy batch
kept). The baselines (:mod:`elbow_jax.controllers.assist`: impedance, PID, Emken AAN) are tuned per seed on the
cell's distribution and reward by :func:`~elbow_jax.controllers.assist.tune` with about the learner's env-step
budget (iterations × episodes × horizon ≈ learner iterations × envs × window); ``impedance_tracking`` (tuned on
the tracking preset) is shown beside them. Every seed is vmapped: one compile per controller and cell.

    python benchmarks/patient.py            # the full benchmark: 5 seeds, 200 held-out episodes per cell
    python benchmarks/patient.py --quick    # a smoke run (tiny sizes)

``--work-split`` adds where the device's positive work goes (by phase and patient weight, ``patient_work.py``).
Prints one table per cell (median [min-max] over seeds) and each target as met / not met with its margin; writes
``benchmarks/results/patient.json`` atomically. Bad flags: one line, exit status 2.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from _common import RESULTS_DIR, OneLineParser, machine_info, write_atomic  # noqa: E402
from patient_learner import (LAW_SCALE, N_LAW, OBS_SCALE, holding_torque, holding_torque_fit,  # noqa: E402,F401
                             hybrid_family, patient_obs_env, train_hybrid, with_patient_obs)

PEAK_DROP_TARGET = 0.106
IN_BAND_TARGET = 0.99
CELLS = {
    "spasticity": {"train": dict(mas_low=2.0, mas_high=3.0, strength_low=0.5, strength_high=1.0),
                   "held_out": [(2.0, 1.0, "passive"), (2.0, 0.5, "passive"), (3.0, 1.0, "passive"),
                                (3.0, 0.5, "passive")]},
    "assist": {"train": dict(mas_low=0.0, mas_high=3.0, strength_low=0.5, strength_high=0.5, intent_low=1.0,
                             intent_high=1.0),
               "held_out": [(m, 0.5, "cooperative") for m in (0.0, 1.0, 2.0, 3.0)]},
    # The issue's own words for the assist target, "Assist-as-needed with a volitional patient at half strength":
    # volition and half strength, no spasticity named (the spasticity target is a cell of its own), so MAS 0.
    "assist_volitional": {"train": dict(mas_low=0.0, mas_high=0.0, strength_low=0.5, strength_high=0.5,
                                        intent_low=1.0, intent_high=1.0),
                          "held_out": [(0.0, 0.5, "cooperative")]},
}
ASSIST_CELLS = ("assist", "assist_volitional")
BASELINES = ("impedance", "pid", "aan", "impedance_tracking", "impedance_cuff", "impedance_learner_reward",
             "impedance_support")
# The reward fields --learner-reward may set (HumanExoParams' names): the learner's objective apart from the cell's.
LEARNER_REWARD_FIELDS = ("alpha", "beta", "alpha_band", "band_rad", "beta_power", "gamma_interaction", "gamma_peak",
                         "peak_threshold_nm")
DEFAULT_LAWS = BASELINES[:4]
METRICS = ("tracking_rms_rad", "peak_interaction_nm", "rms_interaction_nm", "device_work_j", "patient_share",
           "max_error_rad", "in_band")


def _usage(message: str):
    print(f"patient.py: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def parse_args(argv):
    p = OneLineParser(prog="patient.py", description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=5, help="training seeds (every controller) [5]")
    p.add_argument("--iterations", type=int, default=300, help="learner iterations [300]")
    p.add_argument("--n-envs", type=int, default=32, help="learner envs per iteration [32]")
    p.add_argument("--window", type=int, default=20, help="learner backpropagation window (steps) [20]")
    p.add_argument("--horizon", type=int, default=200, help="steps per episode (10 ms each) [200]")
    p.add_argument("--episodes", type=int, default=200, help="held-out episodes per target cell [200]")
    p.add_argument("--lr", type=float, default=1e-3, help="learner Adam rate [1e-3]")
    p.add_argument("--gamma-int", type=float, default=2e-3, help="spasticity reward weight on τ_int² [2e-3]")
    p.add_argument("--gamma-peak", type=float, default=0.1,
                   help="spasticity reward weight on max(0, |τ_int| - --peak-threshold)² [0.1]")
    p.add_argument("--peak-threshold", type=float, default=3.0, help="spasticity hinge threshold (N·m) [3]")
    p.add_argument("--band", type=float, default=0.04, help="assist reward band (rad) [0.04]")
    p.add_argument("--alpha-band", type=float, default=100.0,
                   help="assist reward weight on max(0, |e| - --band)² [100, the preset's]")
    p.add_argument("--alpha-assist", type=float, default=1.0, help="assist reward weight on e² [1]")
    p.add_argument("--gravity-ff", type=float, default=1.0,
                   help="start the learner's gravity feed-forward at this fraction (0-1) of the average patient's "
                        "holding torque (of the patient's own with --patient-ff 1) [1]")
    p.add_argument("--patient-ff", type=int, choices=(0, 1), default=0,
                   help="give the learner the patient's own holding torque at the device angle (a 7th observation, "
                        "a calibrated per-patient support) and a gain c_h on it (1) [0]")
    p.add_argument("--cuff-ff", type=int, choices=(0, 1), default=0,
                   help="start the learner's c_i at K / k_cuff, its law the impedance on the cuff-inferred forearm "
                        "angle (1), or at 0 (0) [0]")
    p.add_argument("--cells", default="spasticity,assist", help="comma-separated cells [spasticity,assist]")
    p.add_argument("--laws", default=",".join(DEFAULT_LAWS),
                   help=f"comma-separated baselines to tune, impedance among them, of {','.join(BASELINES)} "
                        f"[{','.join(DEFAULT_LAWS)}]")
    p.add_argument("--learner-reward", default="",
                   help="the learner's reward apart from the cell's (the baselines keep the cell's): comma-separated "
                        f"FIELD=VALUE of {','.join(LEARNER_REWARD_FIELDS)}, e.g. beta_power=5,alpha=0 [none]")
    p.add_argument("--work-split", action="store_true",
                   help="also split the device's positive work by phase and patient weight (patient_work.py)")
    p.add_argument("--quick", action="store_true", help="tiny sizes for a smoke run")
    p.add_argument("--out", default=str(RESULTS_DIR / "patient.json"))
    a = p.parse_args(argv)
    if min(a.seeds, a.iterations, a.n_envs, a.window, a.horizon, a.episodes) < 1:
        _usage("--seeds, --iterations, --n-envs, --window, --horizon and --episodes must be >= 1")
    if not (a.lr > 0 and a.gamma_int >= 0 and a.band > 0 and a.alpha_assist >= 0 and a.alpha_band >= 0 and a.gamma_peak >= 0
            and a.peak_threshold >= 0):
        _usage("--lr and --band must be > 0, --gamma-int, --gamma-peak, --peak-threshold, --alpha-band and --alpha-assist >= 0")
    if not 0.0 <= a.gravity_ff <= 1.0:
        _usage(f"--gravity-ff must be a fraction in [0, 1], got {a.gravity_ff:g}")
    a.cells = tuple(c for c in a.cells.split(",") if c)
    if not a.cells or any(c not in CELLS for c in a.cells):
        _usage(f"--cells takes some of {','.join(CELLS)}, got {','.join(a.cells) or 'none'}")
    a.laws = tuple(x for x in a.laws.split(",") if x)
    if "impedance" not in a.laws or any(x not in BASELINES for x in a.laws):
        _usage(f"--laws takes impedance and any of {','.join(BASELINES)}, got {','.join(a.laws) or 'none'}")
    a.learner_reward = _learner_reward(a.learner_reward)
    if "impedance_learner_reward" in a.laws and not a.learner_reward:
        _usage("--laws impedance_learner_reward needs --learner-reward")
    if os.path.isdir(a.out):
        _usage(f"--out {a.out!r} is a directory (a file path is expected)")
    if a.quick:
        a.seeds, a.iterations, a.n_envs, a.horizon, a.episodes = min(a.seeds, 2), min(a.iterations, 4), \
            min(a.n_envs, 4), min(a.horizon, 40), min(a.episodes, 8)
    return a


def _learner_reward(text: str) -> dict:
    """``{field: value}`` of ``--learner-reward``'s ``FIELD=VALUE,...``; exit 2 on a bad one."""
    out = {}
    for item in (x for x in text.split(",") if x):
        name, _, value = item.partition("=")
        try:
            out[name] = float(value)
        except ValueError:
            _usage(f"--learner-reward takes FIELD=VALUE items, got {item!r}")
        if name not in LEARNER_REWARD_FIELDS or not (out[name] >= 0 and out[name] < float("inf")):
            _usage(f"--learner-reward: {item!r}: the field must be one of {','.join(LEARNER_REWARD_FIELDS)} and "
                   "the value finite and >= 0")
        if name == "band_rad" and out[name] <= 0:
            _usage("--learner-reward: band_rad must be > 0")
    return out


def cell_reward(cell: str, args) -> dict:
    """The reward of ``cell`` as :class:`~elbow_jax.env.human_exo.HumanExoParams` fields."""
    from elbow_jax.env.human_exo import reward_weights

    if cell not in ASSIST_CELLS:
        return {**reward_weights("tracking"), "gamma_interaction": args.gamma_int, "gamma_peak": args.gamma_peak,
                "peak_threshold_nm": args.peak_threshold}
    return {**reward_weights("assist", band_rad=args.band), "alpha": args.alpha_assist, "alpha_band": args.alpha_band}


def tune_law(args, law: str, objective):
    """``(gains batched over seeds, tune_s)``: :func:`~elbow_jax.controllers.assist.tune` per seed, with about
    the learner's env-step budget."""
    import jax
    import jax.numpy as jnp

    from elbow_jax.controllers import assist

    n_episodes = 16
    iters = max(1, round(args.iterations * args.n_envs * args.window / (n_episodes * args.horizon)))
    keys = jax.vmap(jax.random.PRNGKey)(1000 + jnp.arange(args.seeds))
    t0 = time.perf_counter()
    gains, _ = jax.block_until_ready(jax.jit(jax.vmap(
        lambda k: assist.tune(law, objective, k, iters, n_episodes=n_episodes)))(keys))
    return gains, time.perf_counter() - t0


def evaluate_cell(args, cell: str, base, make_policy, batched):
    """``{metric: (S,)}``: the means over the cell's held-out episodes of ``make_policy(one seed's leaf)``,
    for every seed of ``batched`` (a pytree with a leading seed axis)."""
    import jax
    import numpy as np

    from elbow_jax.controllers import assist
    from elbow_jax.env.human_exo import HumanExoEnv
    import elbow_jax.evaluation.patient_suite as ps
    import patient_work as pw

    env = HumanExoEnv(continuous=True)
    held = CELLS[cell]["held_out"]
    n = max(1, -(-args.episodes // len(held)))
    keys = jax.random.split(jax.random.PRNGKey(ps.PATIENT_SUITE_SEED), (len(held), n))

    def one(leaf, p, k):
        _, infos = assist.episode(env, make_policy(leaf), p, k, args.horizon)
        out = ps.episode_metrics(infos, p.dt)
        return {**out, **pw.episode_split(env, infos, k, p)} if args.work_split else out

    fn = jax.jit(jax.vmap(jax.vmap(one, in_axes=(None, None, 0)), in_axes=(0, None, None)))
    per = [fn(batched, ps.cell_params(base, *c), keys[i]) for i, c in enumerate(held)]
    every = lambda m: np.concatenate([np.asarray(x[m]) for x in per], axis=1)  # noqa: E731  (S, N) per episode
    out = {m: np.mean(every(m), axis=1) for m in METRICS}
    out["in_band_by_row"] = np.stack([np.mean(np.asarray(x["in_band"]), axis=1) for x in per], axis=1)
    if args.work_split:
        out.update({m: np.mean(every(m), axis=1) for m in pw.SPLIT_METRICS})
        out["by_mass"] = pw.by_mass({m: every(m) for m in (*pw.SPLIT_METRICS, "mgl_nm")}, every("in_band"),
                                    every("device_work_j"))
    return out


def run_cell(args, cell: str, log):
    """``(rows {controller: {metric: per-seed list}}, timings)`` of one target cell."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from elbow_jax.controllers import assist
    from elbow_jax.env.human_exo import HumanExoParams, reward_weights
    import elbow_jax.env.evaluate as evaluate

    base = HumanExoParams(max_steps_in_episode=args.horizon).validate()
    train = base.replace(population=base.population.replace(**CELLS[cell]["train"]), **cell_reward(cell, args))
    rows, timings = {}, {}
    laws = [(law, law, train) for law in assist.LAWS] + [("impedance_tracking", "impedance",
                                                          train.replace(**reward_weights("tracking")))]
    laws += [(law, law, train) for law in assist.SENSED_LAWS + assist.CALIBRATED_LAWS]
    learner_train = train.replace(**args.learner_reward)
    laws += [("impedance_learner_reward", "impedance", learner_train)]
    gains = {}
    for name, law, objective in (x for x in laws if x[0] in args.laws):
        gains[name], timings[f"tune {name} s"] = tune_law(args, law, objective)
        rows[name] = evaluate_cell(args, cell, base, lambda g, law=law: assist.make(law, g), gains[name])
        log(f"{cell}: {name} tuned in {timings[f'tune {name} s']:.1f} s (compile included): " + ", ".join(
            f"{k} {float(jnp.median(v)):.3g}" for k, v in vars(gains[name]).items()))
    log_gains = jnp.log(jnp.stack([gains["impedance"].stiffness_nm_rad, gains["impedance"].damping_nms_rad], -1))
    flat, act, train_s, compile_s = train_hybrid(args, learner_train, log_gains)
    timings.update({"learner train s": train_s, "learner compile s": compile_s})
    log(f"{cell}: learner ({args.seeds} seeds vmapped) trained in {train_s:.1f} s after a {compile_s:.1f} s compile")
    hp_like = type("HP", (), {"env": base})

    see = with_patient_obs if args.patient_ff else (lambda obs, state: obs)

    def learned(leaf):
        return evaluate.stateless(lambda obs, state, p: act(leaf, see(obs, state), hp_like)[..., 0])

    rows["learned"] = evaluate_cell(args, cell, base, learned, flat)
    listed = lambda v: {m: listed(x) for m, x in v.items()} if isinstance(v, dict) else np.asarray(v).tolist()  # noqa: E731
    return {k: listed(r) for k, r in rows.items()}, timings, \
        {"learned_gains": (jax.device_get(flat[:, :N_LAW]) * jnp.asarray(LAW_SCALE)).tolist(),
         **({"learned_c_h": jax.device_get(flat[:, N_LAW]).tolist()} if args.patient_ff else {})}


def _stat(values) -> str:
    import numpy as np

    v = np.asarray(values)
    return f"{np.median(v):.4g} [{v.min():.4g}-{v.max():.4g}]"


def format_table(cell: str, rows: dict) -> str:
    cols = ("controller",) + METRICS
    lines = [f"### {cell}", "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for name, r in rows.items():
        lines.append("| " + " | ".join([name] + [_stat(r[m]) for m in METRICS]) + " |")
    held = CELLS[cell]["held_out"]
    if len(held) > 1:
        heads = [f"MAS {m:g} × {s:g} {i}" for m, s, i in held]
        lines += ["", "in band per held-out row:", "", "| controller | " + " | ".join(heads) + " |",
                  "|" + "---|" * (len(heads) + 1)]
        for name, r in rows.items():
            by = list(zip(*r["in_band_by_row"]))
            lines.append("| " + " | ".join([name] + [_stat(v) for v in by]) + " |")
    return "\n".join(lines)


def targets(results: dict) -> dict:
    """Each target as ``"met ..."`` / ``"not met ..."`` on the seeds' medians, with its margin and the seeds that
    meet it alone."""
    import numpy as np

    out, med = {}, lambda r, m: float(np.median(r[m]))
    if "spasticity" in results:
        r = results["spasticity"]["rows"]
        me, imp = r["learned"], r["impedance"]
        drop = 1 - np.asarray(me["peak_interaction_nm"]) / np.asarray(imp["peak_interaction_nm"])
        rms = np.asarray(me["tracking_rms_rad"]) / np.asarray(imp["tracking_rms_rad"]) - 1
        ok = (drop >= PEAK_DROP_TARGET) & (rms <= 0)
        d, c = float(np.median(drop)), float(np.median(rms))
        out["spasticity: peak τ_int -10.6 % vs tuned impedance at no worse RMS"] = (
            f"{'met' if d >= PEAK_DROP_TARGET and c <= 0 else 'not met'} (peak {-100 * d:+.1f} %, margin "
            f"{100 * (d - PEAK_DROP_TARGET):+.1f} points; RMS {100 * c:+.1f} %; {int(ok.sum())}/{ok.size} seeds)")
    for cell in (c for c in ASSIST_CELLS if c in results):
        r = results[cell]["rows"]
        me, imp = r["learned"], r["impedance"]
        band, work, work_imp = med(me, "in_band"), med(me, "device_work_j"), med(imp, "device_work_j")
        ok = (np.asarray(me["in_band"]) >= IN_BAND_TARGET) & (np.asarray(me["device_work_j"])
                                                              < np.asarray(imp["device_work_j"]))
        out[f"{cell}: in band on >= 99 % with less work than tuned impedance"] = (
            f"{'met' if band >= IN_BAND_TARGET and work < work_imp else 'not met'} (in band {100 * band:.1f} %, "
            f"margin {100 * (band - IN_BAND_TARGET):+.1f} points; device work {work:.3g} J vs {work_imp:.3g} J "
            f"({100 * (work / work_imp - 1):+.1f} %); patient's share {med(me, 'patient_share'):.2f} vs "
            f"{med(imp, 'patient_share'):.2f}; {int(ok.sum())}/{ok.size} seeds)")
    return out


def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    log = lambda s: print(s, flush=True)  # noqa: E731
    t_start = time.perf_counter()
    results = {}
    for cell in args.cells:
        t0 = time.perf_counter()
        rows, timings, extra = run_cell(args, cell, log)
        timings["cell wall s"] = time.perf_counter() - t0
        results[cell] = {"rows": rows, "timings": timings, **extra}
        log(format_table(cell, rows))
        if args.work_split:
            import patient_work

            log(patient_work.format_split(cell, rows))
    verdicts = targets(results)
    wall_s = time.perf_counter() - t_start
    for k, v in verdicts.items():
        log(f"{k}: {v}")
    log(f"wall {wall_s:.0f} s (load average {os.getloadavg()[0]:.1f})")
    record = {"args": {k: v for k, v in vars(args).items()}, "results": results, "targets": verdicts,
              "wall_s": wall_s, "load_average": os.getloadavg()[0], "machine": machine_info()}
    write_atomic(Path(args.out), json.dumps(record, indent=2) + "\n")
    log(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
