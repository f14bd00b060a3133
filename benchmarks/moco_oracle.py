"""OpenSim Moco as an oracle for the muscle-driven elbow: one reach, both solvers, side by side.

The problem (``elbow_jax.controllers.muscle_trajopt.Reach``): the arm26 elbow from rest at
``--theta0`` to rest at ``--target`` (rad) in ``--duration`` s, the six excitations in
[0.01, 1], every activation 0.01 at t = 0, minimum ∫ Σ u² dt. Moco (``elbow_jax.muscles.moco``:
MocoCasADiSolver, Hermite-Simpson on ``--intervals`` mesh intervals, end state as hard bounds)
and the library's trajopt (single shooting through ``muscles.elbow.rollout`` in float64,
``--intervals`` held excitations, RK4 steps of at most 5 ms, end state as penalties, ``--iters``
L-BFGS steps) solve it. Both solutions are scored by the same definition, the JAX model's
``cost_terms`` (Moco's excitations held over each 5 ms RK4 step at its midpoint value and replayed), so
the objectives compare; beside them Moco's own objective, the RMS difference of the two θ(t),
the end-state errors, and wall times (JAX's compile apart; Moco's problem set-up inside its
wall). Writes ``benchmarks/results/moco_oracle.json`` and ``docs/moco_oracle.png`` atomically.

    python benchmarks/moco_oracle.py [--quick] [--intervals 60] [--iters 1500]
"""

from __future__ import annotations

import argparse
import io as _io
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS_DIR, OneLineParser, machine_info

ROOT = Path(__file__).resolve().parents[1]
OUT_JSON = RESULTS_DIR / "moco_oracle.json"
OUT_PNG = ROOT / "docs" / "moco_oracle.png"
RK4_STEP_S = 0.005  # the JAX model's largest RK4 step (3e-6 rad RMS against OpenSim)


def _number(kind, positive=True):
    def parse(text):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a {kind.__name__}: {text!r}") from None
        if not math.isfinite(value) or (positive and value <= 0):
            raise argparse.ArgumentTypeError(f"must be {'positive and ' if positive else ''}finite, got {text!r}")
        return value
    return parse


def parse_args(argv=None):
    p = OneLineParser(prog="moco_oracle", description=__doc__.splitlines()[0])
    p.add_argument("--theta0", type=_number(float, positive=False), default=0.2, help="start angle, rad (0.2)")
    p.add_argument("--target", type=_number(float, positive=False), default=1.4, help="end angle, rad (1.4)")
    p.add_argument("--duration", type=_number(float), default=0.6, help="movement time, s (0.6)")
    p.add_argument("--intervals", type=_number(int), default=None, help="JAX control intervals = Moco mesh (60)")
    p.add_argument("--iters", type=_number(int), default=None, help="L-BFGS steps (1500)")
    p.add_argument("--tolerance", type=_number(float), default=1e-6, help="IPOPT tolerance (1e-6)")
    p.add_argument("--quick", action="store_true", help="20 intervals, 200 L-BFGS steps")
    p.add_argument("--out", type=Path, default=OUT_JSON)
    p.add_argument("--figure", type=Path, default=OUT_PNG)
    args = p.parse_args(argv)
    for name, full, quick in (("intervals", 60, 20), ("iters", 1500, 200)):
        if getattr(args, name) is None:
            setattr(args, name, quick if args.quick else full)
    lo, hi = 0.0, 2.26893  # arm26's elbow range, Moco's path bound on θ
    if not (lo <= args.theta0 <= hi and lo <= args.target <= hi):
        p.error(f"--theta0 and --target must lie in arm26's elbow range [{lo}, {hi}] rad")
    return args


def run_jax(problem, params, n_iter):
    """The library's trajopt, compile timed apart: (result, compile_s, solve_s)."""
    import jax
    import jax.numpy as jnp

    from elbow_jax.controllers import muscle_trajopt as mt

    shape = (problem.n_intervals, params.muscles.max_isometric_force_n.shape[-1])
    z0 = mt.logits_from_excitation(jnp.full(shape, 0.05, jnp.float64), problem)
    start = time.perf_counter()
    compiled = mt.solve.lower(z0, params, problem, n_iter=n_iter).compile()
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    u, history = jax.block_until_ready(compiled(z0, params, problem))
    solve_s = time.perf_counter() - start
    return mt.summarize(u, params, problem, history), compile_s, solve_s


def _scored(result, label):
    return {"solver": label, "cost": float(result.cost), "effort": float(result.effort),
            "final_error_rad": float(result.final_error_rad),
            "final_speed_rad_s": float(result.final_speed_rad_s)}


def compare(args):
    """Solve with both, score both by the JAX model; returns (record, series for the figure)."""
    import jax
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    from elbow_jax.controllers import muscle_trajopt as mt
    from elbow_jax.muscles import elbow as me
    from elbow_jax.muscles import moco

    problem = mt.Reach(theta0_rad=args.theta0, target_rad=args.target, duration_s=args.duration,
                       n_intervals=args.intervals,
                       n_substeps=max(1, math.ceil(args.duration / args.intervals / RK4_STEP_S - 1e-9)))
    params = me.prepare(me.cast(me.arm26(), np.float64))
    ours, compile_s, jax_s = run_jax(problem, params, args.iters)
    oracle = moco.solve_reach(me.arm26(), args.theta0, args.target, args.duration, float(problem.activation0),
                              float(problem.u_min), float(problem.u_max), args.intervals, args.tolerance)
    # Moco's piecewise-linear controls held over every RK4 step (not every interval): the replay
    # then sees Moco's controls to 5 ms, and Σ u² Δt is the same definition on a finer grid.
    fine = problem.replace(n_intervals=args.intervals * problem.n_substeps, n_substeps=1)
    replay = mt.summarize(moco.hold_on_intervals(oracle, args.duration, fine.n_intervals), params, fine)
    t = np.asarray(ours.times_s)
    moco_theta = np.interp(t, oracle["times_s"], oracle["theta"])
    rms = lambda d: float(np.sqrt(np.mean(np.square(d))))
    record = {
        "problem": {"theta0_rad": args.theta0, "target_rad": args.target, "duration_s": args.duration,
                    "activation0": float(problem.activation0), "excitation_bounds": [float(problem.u_min),
                                                                                     float(problem.u_max)],
                    "intervals": args.intervals, "jax_rk4_substeps": problem.n_substeps,
                    "jax_penalties": {"w_theta": float(problem.w_theta), "w_speed": float(problem.w_speed)},
                    "moco_end_state": "hard bounds", "cost": "∫ Σ u² dt (+ JAX end-state penalties)"},
        "jax": {**_scored(ours, "JAX trajopt"), "lbfgs_iters": args.iters, "compile_s": compile_s,
                "solve_s": jax_s},
        "moco_scored_by_jax": _scored(replay, "Moco, replayed in JAX"),
        "moco": {"objective": oracle["objective"], "success": oracle["success"], "status": oracle["status"],
                 "iterations": oracle["iterations"], "solver_s": oracle["solver_s"], "wall_s": oracle["wall_s"],
                 "final_error_rad": float(oracle["theta"][-1] - args.target),
                 "final_speed_rad_s": float(oracle["theta_dot"][-1])},
        "theta_rms_diff_rad": rms(np.asarray(ours.states[:, 0]) - moco_theta),
        "theta_max_diff_rad": float(np.max(np.abs(np.asarray(ours.states[:, 0]) - moco_theta))),
        "moco_replay_theta_rms_rad": rms(np.asarray(replay.states[::problem.n_substeps, 0]) - moco_theta),
        "excitation_rms_diff": rms(np.asarray(ours.excitation) - moco.hold_on_intervals(oracle, args.duration,
                                                                                          args.intervals)),
        "quick": args.quick, "machine": machine_info(),
    }
    return record, {"ours": ours, "oracle": oracle, "names": me.MUSCLE_NAMES}


def figure(record, series, path):
    """θ(t) and the six excitations of both solvers, written atomically as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from elbow_jax.io import write_bytes_atomic

    ours, oracle, names = series["ours"], series["oracle"], series["names"]
    t, u = np.asarray(ours.times_s), np.asarray(ours.excitation)
    fig = plt.figure(figsize=(11, 7))
    grid = fig.add_gridspec(3, 3, height_ratios=[1.4, 1, 1])
    ax = fig.add_subplot(grid[0, :])
    ax.plot(t, np.asarray(ours.states[:, 0]), label=f"JAX trajopt, L-BFGS through the model (J = {record['jax']['cost']:.5f})")
    ax.plot(oracle["times_s"], oracle["theta"], "--", label=f"Moco (J = {record['moco_scored_by_jax']['cost']:.5f}"
            f" replayed in JAX; its own {record['moco']['objective']:.5f})")
    ax.axhline(record["problem"]["target_rad"], color="grey", lw=0.8, ls=":")
    ax.set(xlabel="t (s)", ylabel="θ (rad)")
    ax.legend(loc="lower right")
    for i, name in enumerate(names):
        axi = fig.add_subplot(grid[1 + i // 3, i % 3])
        axi.step(t[:-1], u[:, i], where="post", label="JAX (held)")
        axi.plot(oracle["times_s"], oracle["excitation"][:, i], "--", label="Moco")
        axi.set_title(name, fontsize=9)
        axi.set_ylim(0.0, max(0.15, 1.1 * float(max(u[:, i].max(), oracle["excitation"][:, i].max()))))
        if i == 0:
            axi.legend(fontsize=7)
        if i >= 3:
            axi.set_xlabel("t (s)")
        if i % 3 == 0:
            axi.set_ylabel("excitation")
    p = record["problem"]
    fig.suptitle(f"Minimum-effort reach {p['theta0_rad']:g} → {p['target_rad']:g} rad in {p['duration_s']:g} s: "
                 f"JAX trajopt vs OpenSim Moco (θ RMS diff {record['theta_rms_diff_rad']:.1e} rad)")
    fig.tight_layout()
    buf = _io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(path, buf.getvalue())


def report(record):
    j, m, r = record["jax"], record["moco"], record["moco_scored_by_jax"]
    print(f"load average {record['machine']['load_avg_1_5_15']}")
    print("| solver | J (JAX's definition) | effort ∫Σu² | θ(T) − θ* (rad) | θ̇(T) (rad/s) | wall (s) |")
    print("|---|---:|---:|---:|---:|---:|")
    print(f"| JAX trajopt ({j['lbfgs_iters']} L-BFGS) | {j['cost']:.6f} | {j['effort']:.6f} | "
          f"{j['final_error_rad']:.1e} | {j['final_speed_rad_s']:.1e} | {j['solve_s']:.2f} (+{j['compile_s']:.1f} compile) |")
    print(f"| Moco, replayed in JAX | {r['cost']:.6f} | {r['effort']:.6f} | {r['final_error_rad']:.1e} | "
          f"{r['final_speed_rad_s']:.1e} | |")
    print(f"| Moco ({m['status']}, {m['iterations']} IPOPT its) | (own) {m['objective']:.6f} | {m['objective']:.6f} "
          f"| {m['final_error_rad']:.1e} | {m['final_speed_rad_s']:.1e} | {m['wall_s']:.2f} |")
    print(f"θ RMS difference JAX vs Moco {record['theta_rms_diff_rad']:.2e} rad (max {record['theta_max_diff_rad']:.2e}); "
          f"Moco's controls replayed in JAX vs Moco's θ {record['moco_replay_theta_rms_rad']:.2e} rad")


def main(argv=None):
    args = parse_args(argv)
    try:
        import opensim  # noqa: F401
    except ImportError:
        sys.stderr.write("moco_oracle: needs opensim (pip install '.[opensim]')\n")
        return 2
    from elbow_jax.io import write_json_atomic

    record, series = compare(args)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(args.out, record)
    figure(record, series, args.figure)
    report(record)
    print(f"wrote {args.out} and {args.figure}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
