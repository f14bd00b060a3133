"""The pose env's two length models against MuJoCo (issue 21, item 7): the cubic Hermite table (the env's default,
gathered) and the piecewise polynomials of :mod:`elbow_jax.muscles.piecewise_paths` (``MusclePoseBatch(...,
lengths="piecewise")``, gather-free), each run through the batch env's own physics (``env.muscle_pose_batch``'s
muscle-major RK4 with MuJoCo's curves).

1. The fit: max |Δl_MT| and |Δr| against MuJoCo (``actuator_length``, ``actuator_moment``) and against the table on
   a fine grid over the joint range ± 0.1 rad.
2. MuJoCo agreement, as ``muscles_validation.py``'s check (MuJoCo RK4 at 1 ms, contacts and limits off, the held
   excitations of ``mujoco_model.PATTERNS``, 1 s, JAX float64 RK4 at 1 ms), from several start angles so the runs
   cross the wrap changes (BRA 0.78 rad, triceps 1.24 rad): RMS and max Δθ per length model; target 1e-3 rad RMS.
3. The env itself (float32, 20 ms steps, joint limits): ``MusclePoseBatch`` with each length model on the same
   random actions and resets, max |Δθ| between them over 1 s.

    python benchmarks/muscle_pose_lengths.py [--theta0 0.3,0.8,1.2,1.6,2.0] [--json]

Needs ``mujoco`` and ``myo-sim`` (the test extra). Prints a markdown table; nothing is written; bad flags exit 2.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import OneLineParser, log, start_angles  # noqa: E402


def fit_errors(paths, geom64):
    """Max |Δl| (m) and |Δr| (m) of the piecewise fit against MuJoCo (its report) and against the table."""
    import jax.numpy as jnp
    import numpy as np

    import elbow_jax.env.muscle_pose_batch as mpb
    import elbow_jax.muscles.piecewise_paths as pwp

    lo, hi = paths.report["theta_range_rad"]
    theta = jnp.asarray(np.linspace(lo, hi, 20001))
    fit_l, fit_d = pwp.lengths_fn(paths)(theta)
    tab_l, tab_d = mpb._table_lengths(geom64)(theta)
    return {"vs_mujoco_length_m": paths.report["length_err_m"], "vs_mujoco_moment_m": paths.report["moment_arm_err_m"],
            "vs_table_length_m": float(jnp.max(jnp.abs(fit_l - tab_l))),
            "vs_table_moment_m": float(jnp.max(jnp.abs(fit_d - tab_d)))}


def jax_run(params64, paths, pattern, x0, duration_s=1.0, dt=1e-3):
    """The batch env's muscle physics (no joint limits, as the MuJoCo check), float64 RK4 at ``dt`` under the held
    excitations: ``theta``, ``activation``, ``force`` (tension, N) at every step."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import elbow_jax.env.muscle_pose_batch as mpb
    import elbow_jax.muscles.batch as mbatch
    from elbow_jax.muscles.opensim_model import excitation_fn

    major, lengths, tension = mpb._model(params64, paths)
    n = int(round(duration_s / dt))
    u_all = jax.vmap(excitation_fn(pattern))(jnp.arange(n) * dt)[:, :, None]

    def f(y, u):
        theta_ddot, da = mbatch._muscle_rates(y, 0.0, u, major, lengths, tension)
        return jnp.concatenate([y[1][None], theta_ddot[None], da], axis=0)

    def body(x, u):
        k1 = f(x, u)
        k2 = f(x + 0.5 * dt * k1, u)
        k3 = f(x + 0.5 * dt * k2, u)
        k4 = f(x + dt * k3, u)
        return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4), x

    x0 = jnp.asarray(x0, jnp.float64)[:, None]
    last, xs = jax.jit(lambda x: jax.lax.scan(body, x, u_all))(x0)
    xs = jnp.concatenate([xs, last[None]])[:, :, 0]  # (n + 1, 2 + n_muscles)
    length, slope = jax.vmap(lambda x: lengths(x[:1]))(xs)
    force = jax.vmap(tension)(length, slope * xs[:, 1, None, None], xs[:, 2:, None])[:, :, 0]
    return {"theta": np.asarray(xs[:, 0]), "activation": np.asarray(xs[:, 2:]), "force": np.asarray(force)}


def mujoco_agreement(theta0s, activation0=0.05, duration_s=1.0):
    """Rows per (pattern, θ0): RMS and max Δθ (rad) and max ΔF (% of peak) of each length model against MuJoCo."""
    import jax
    import numpy as np

    import elbow_jax.muscles.elbow as me
    import elbow_jax.muscles.mujoco_model as mm
    import elbow_jax.muscles.piecewise_paths as pwp
    from elbow_jax.muscles.opensim_model import agreement

    model = mm.load(integrator="RK4", timestep=1e-3)
    paths = pwp.myoelbow_paths()
    rows = []
    with jax.enable_x64(True):
        params64 = mm.jax_params(mm.load(), fit="table")[0]  # its table built in float64
        fit = fit_errors(paths, params64.geometry)
        for name, pattern in mm.PATTERNS.items():
            for theta0 in theta0s:
                x0 = np.concatenate([[theta0, 0.0], np.full(len(me.MUSCLE_NAMES), activation0)])
                ref = mm.simulate(model, pattern, x0, duration_s)
                row = {"pattern": name, "theta0_rad": theta0,
                       "theta_span_rad": (float(ref["theta"].min()), float(ref["theta"].max()))}
                for label, p in (("table", None), ("piecewise", paths)):
                    a = agreement(ref, jax_run(params64, p, pattern, x0, duration_s))
                    row[label] = {"rms_theta_rad": a["rms_theta_rad"], "max_theta_rad": a["max_theta_rad"],
                                  "max_force_err_pct": float(np.max(a["force_err_pct"]))}
                log(f"{name} θ0={theta0}: table {row['table']['rms_theta_rad']:.2e}, "
                    f"piecewise {row['piecewise']['rms_theta_rad']:.2e} rad RMS")
                rows.append(row)
    return fit, rows


def env_difference(n_envs=256, n_steps=50, seed=0):
    """Max |Δθ| (rad) and RMS Δθ between ``MusclePoseBatch``'s two length models on the same actions and keys over
    ``n_steps`` 20 ms steps (1 s), float32, joint limits on; with the episodes' start angles spread over the range."""
    import jax
    import numpy as np

    import elbow_jax.env.muscle_pose as mp
    import elbow_jax.env.muscle_pose_batch as mpb

    env = mp.MusclePoseEnv()
    params = env.default_params
    thetas = {}
    for lengths in ("table", "piecewise"):
        batch = mpb.MusclePoseBatch(env, n_envs, lengths=lengths)

        def run(key, batch=batch):
            _, state = batch.reset(key, params)

            def body(state, k):
                k_act, k_step = jax.random.split(k)
                action = jax.random.uniform(k_act, (n_envs, mp.N_MUSCLES), minval=-1.0, maxval=1.0)
                _, state, *_ = batch.step(k_step, state, action, params)
                return state, state.x[:, 0]

            return jax.lax.scan(body, state, jax.random.split(key, n_steps))[1]

        thetas[lengths] = np.asarray(jax.jit(run)(jax.random.PRNGKey(seed)), np.float64)
    diff = thetas["piecewise"] - thetas["table"]
    return {"n_envs": n_envs, "n_steps": n_steps, "max_theta_rad": float(np.max(np.abs(diff))),
            "rms_theta_rad": float(np.sqrt(np.mean(diff ** 2)))}


def table(fit, rows, env_diff) -> str:
    lines = ["| pattern | θ0 (rad) | MuJoCo's θ span (rad) | table RMS Δθ | table max Δθ | piecewise RMS Δθ | "
             "piecewise max Δθ | table max ΔF (%) | piecewise max ΔF (%) |",
             "|---|---:|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        t, p = r["table"], r["piecewise"]
        lo, hi = r["theta_span_rad"]
        lines.append(f"| {r['pattern']} | {r['theta0_rad']:g} | {lo:.2f}-{hi:.2f} | {t['rms_theta_rad']:.2e} | "
                     f"{t['max_theta_rad']:.2e} | {p['rms_theta_rad']:.2e} | {p['max_theta_rad']:.2e} | "
                     f"{t['max_force_err_pct']:.2g} | {p['max_force_err_pct']:.2g} |")
    worst = {k: max(r[k]["rms_theta_rad"] for r in rows) for k in ("table", "piecewise")}
    lines += ["", f"Worst RMS Δθ against MuJoCo (target 1e-3 rad): table {worst['table']:.2e}, "
              f"piecewise {worst['piecewise']:.2e} rad.",
              f"Fit: against MuJoCo max |Δl| {fit['vs_mujoco_length_m']:.1e} m, "
              f"|Δr| {fit['vs_mujoco_moment_m']:.1e} m; against the table |Δl| {fit['vs_table_length_m']:.1e} m, "
              f"|Δr| {fit['vs_table_moment_m']:.1e} m.",
              f"The env (float32, 20 ms steps, limits on), {env_diff['n_envs']} envs x {env_diff['n_steps']} steps: "
              f"piecewise - table max |Δθ| {env_diff['max_theta_rad']:.1e} rad, "
              f"RMS {env_diff['rms_theta_rad']:.1e} rad."]
    return "\n".join(lines)


def main(argv=None) -> int:
    import json

    p = OneLineParser(description="the pose env's table and piecewise length models against MuJoCo")
    p.add_argument("--theta0", default="0.3,0.8,1.2,1.6,2.0", help="start angles (rad), comma-separated")
    p.add_argument("--json", action="store_true", help="print the results as one JSON line")
    a = p.parse_args(argv)
    theta0s = start_angles(a.theta0, p)
    fit, rows = mujoco_agreement(theta0s)
    env_diff = env_difference()
    if a.json:
        print(json.dumps({"fit": fit, "rows": rows, "env": env_diff}))
    else:
        print(table(fit, rows, env_diff))
    return 0


if __name__ == "__main__":
    sys.exit(main())
