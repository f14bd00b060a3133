"""The pose env's two integrators against MuJoCo run with each of its own (issue 21, item 7).

``MusclePoseEnv(integrator="rk4")`` (the default: RK4, 4 substeps of 5 ms a 20 ms control period) and
``integrator="euler"`` (MuJoCo's semi-implicit Euler with its implicit joint damping, ten 2 ms steps:
:func:`elbow_jax.env.muscle_pose.integrate`) against MuJoCo on ``myoelbow_1dof6muscles.xml`` with its own
integrator (Euler, what MyoSuite runs) and with RK4, both at the model's 2 ms, joint limits on (as in MyoSuite;
``--no-limits`` turns them off on both sides), contacts off (the model has none).

1. Trajectories, 1 s (50 control periods), float64: excitations held over each 20 ms period (MyoSuite's
   ``frame_skip`` 10), from ``mujoco_model.PATTERNS`` (sampled at each period's start) and uniform random actions
   through MyoSuite's ``normalize_act`` map, from several start angles at rest, activations 0. RMS and max Δθ over
   the 51 period boundaries, for each JAX integrator (the env's physics with the table lengths, and
   ``MusclePoseBatch``'s with the piecewise lengths) against MuJoCo-Euler and MuJoCo-RK4.
2. The task's success rate (solved on more than 5 of 100 steps), the same start states (the JAX env's resets)
   and actions in MuJoCo-Euler (MyoSuite's physics, stepped here without MyoSuite) and in the env with each
   integrator: uniform random actions and a fixed proportional rule on the observation
   (:func:`p_policy`), with the episodes whose verdict differs from MuJoCo's.

    python benchmarks/muscle_pose_integrator.py [--theta0 0.3,1.0,1.6,2.0] [--episodes 200] [--no-limits] [--json]

Needs ``mujoco`` and ``myo-sim`` (the test extra). Prints markdown tables; nothing is written; bad flags exit 2.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import OneLineParser, log, start_angles  # noqa: E402

N_PERIODS = 50  # 1 s of 20 ms control periods
JAX_RUNS = (("rk4", "table"), ("euler", "table"), ("rk4", "piecewise"), ("euler", "piecewise"))


def mujoco_model(integrator: str, limits: bool):
    """MyoSuite's compiled model at its own 2 ms with ``integrator`` (``"Euler"`` is the file's), contacts off."""
    import elbow_jax.muscles.mujoco_model as mm

    return mm.load(integrator=integrator.upper(), timestep=None, contacts=False, limits=limits)


def mujoco_run(model, x0, u_periods, frame_skip=10):
    """θ (rad) at each period boundary (P + 1,) of MuJoCo from ``x0`` (model order) under the excitations
    ``u_periods`` (P, n; model order) each held for ``frame_skip`` steps."""
    import mujoco
    import numpy as np

    import elbow_jax.muscles.elbow as me
    import elbow_jax.muscles.mujoco_model as mm

    data = mujoco.MjData(model)
    ids = mm._order(model, me.MUSCLE_NAMES)
    data.qpos[0], data.qvel[0] = x0[0], x0[1]
    data.act[ids] = x0[2:]
    theta = [data.qpos[0]]
    for u in u_periods:
        data.ctrl[ids] = u
        mujoco.mj_step(model, data, nstep=frame_skip)
        theta.append(data.qpos[0])
    return np.asarray(theta)


def jax_runner(params64, integrator: str, lengths: str):
    """``run(x0 (B, 2 + n), u (B, P, n)) -> θ (B, P + 1)``: the env's physics (``lengths="table"``:
    ``muscle_pose.physics_step``) or the batch's (``"piecewise"``: ``muscle_pose_batch.physics_step``), jitted."""
    import jax
    import jax.numpy as jnp

    import elbow_jax.env.muscle_pose as mp
    import elbow_jax.env.muscle_pose_batch as mpb
    import elbow_jax.muscles.piecewise_paths as pwp

    n_sub = 4 if integrator == "rk4" else int(round(params64.dt / mp.MUJOCO_TIMESTEP_S))
    params = params64.replace(integrator=integrator, n_substeps=n_sub).validate()
    paths = pwp.myoelbow_paths() if lengths == "piecewise" else None

    def run(x0, u):
        def body(x, u_t):
            if paths is None:
                x = jax.vmap(lambda xi, ui: mp.physics_step(xi, ui, params))(x, u_t)
            else:
                x = mpb.physics_step(x.T, u_t.T, params, paths).T
            return x, x[:, 0]

        _, theta = jax.lax.scan(body, x0, jnp.swapaxes(u, 0, 1))
        return jnp.concatenate([x0[None, :, 0], theta]).T

    return jax.jit(run)


def cases(theta0s, seed=0):
    """(names, x0 (B, 2 + n), u (B, P, n)): every pattern and a random-action run from every start angle."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import elbow_jax.env.muscle_pose as mp
    import elbow_jax.muscles.mujoco_model as mm
    from elbow_jax.muscles.opensim_model import excitation_fn

    t = jnp.arange(N_PERIODS) * 0.02
    patterns = {name: np.asarray(jax.vmap(excitation_fn(p))(t)) for name, p in mm.PATTERNS.items()}
    rng = np.random.default_rng(seed)
    names, x0s, us = [], [], []
    for theta0 in theta0s:
        actions = rng.uniform(-1.0, 1.0, (N_PERIODS, mp.N_MUSCLES))
        patterns["random"] = np.asarray(mp.excitation(jnp.asarray(actions)))[:, mp._ACTION_TO_MODEL]
        for name, u in patterns.items():
            names.append((name, theta0))
            x0s.append(np.concatenate([[theta0, 0.0], np.zeros(mp.N_MUSCLES)]))
            us.append(u)
    return names, np.asarray(x0s), np.asarray(us, np.float64)


def params64_with(limits: bool):
    """The env's default params in float64 (call under ``jax.enable_x64``); ``limits=False`` moves them away."""
    import elbow_jax.env.muscle_pose as mp
    import elbow_jax.muscles.elbow as me
    import elbow_jax.muscles.mujoco_model as mm

    import jax.numpy as jnp

    params = mp.MusclePoseParams(muscles=me.cast(mm.jax_params(mm.load(), fit="table")[0], jnp.float64))
    return params if limits else params.replace(limit_low_rad=-1e3, limit_high_rad=1e3)


def trajectories(theta0s, limits: bool = True):
    """Per excitation input (``"clamped"``: the excitations clipped to the model's ``ctrlrange`` [0.001, 1] before
    either side sees them, so only the integration differs; ``"env"``: as the env makes them, which MuJoCo then
    clamps and the env does not), rows per JAX run: RMS and max Δθ (rad) against MuJoCo-Euler and MuJoCo-RK4."""
    import jax
    import numpy as np

    import elbow_jax.muscles.elbow as me
    import elbow_jax.muscles.mujoco_model as mm

    names, x0, u = cases(theta0s)
    models = {integ: mujoco_model(integ, limits) for integ in ("Euler", "RK4")}
    ctrlrange = models["Euler"].actuator_ctrlrange[mm._order(models["Euler"], me.MUSCLE_NAMES)]
    inputs = {"clamped": np.clip(u, ctrlrange[:, 0], ctrlrange[:, 1]), "env": u}
    with jax.enable_x64(True):
        params64 = params64_with(limits)
        runners = {run: jax_runner(params64, *run) for run in JAX_RUNS}
        out = {}
        for label, u_in in inputs.items():
            refs = {integ: np.stack([mujoco_run(model, x0[i], u_in[i]) for i in range(len(names))])
                    for integ, model in models.items()}
            ours = {run: np.asarray(runner(x0, u_in)) for run, runner in runners.items()}
            out[label] = _rows(names, refs, ours, label)
    out["n_cases"] = len(names)
    return out


def _rows(names, refs, ours, label):
    """:func:`trajectories`' rows of one excitation input."""
    import numpy as np

    rows = []
    for (integrator, lengths), theta in ours.items():
        row = {"integrator": integrator, "lengths": lengths}
        for integ, ref in refs.items():
            d = theta - ref
            per_case = np.sqrt(np.mean(d ** 2, axis=1))
            row[f"vs_mujoco_{integ.lower()}"] = {"rms_theta_rad": float(np.sqrt(np.mean(d ** 2))),
                                                 "worst_case_rms_theta_rad": float(per_case.max()),
                                                 "worst_case": list(names[int(per_case.argmax())]),
                                                 "max_theta_rad": float(np.max(np.abs(d)))}
        log(f"{label} excitations, JAX {integrator} ({lengths}): RMS Δθ vs MuJoCo-Euler {row['vs_mujoco_euler']['rms_theta_rad']:.2e}, "
            f"vs MuJoCo-RK4 {row['vs_mujoco_rk4']['rms_theta_rad']:.2e} rad")
        rows.append(row)
    d = refs["Euler"] - refs["RK4"]
    peer = {"rms_theta_rad": float(np.sqrt(np.mean(d ** 2))), "max_theta_rad": float(np.max(np.abs(d)))}
    return {"rows": rows, "mujoco_euler_vs_rk4": peer}


GAIN_PER_RAD = 0.3  # the proportional rule's gain: ~0.8 success, so the rates can differ both ways


def p_policy(obs):
    """A fixed proportional rule on the pose observation ``[θ, θ̇·dt, θ* − θ, a..]`` (..., 9): flexor actions
    ``clip(0.5 + k e)``, extensor actions ``clip(0.5 − k e)`` in [-1, 1], e = θ* − θ, k = :data:`GAIN_PER_RAD`."""
    import numpy as np

    drive = GAIN_PER_RAD * obs[..., 2]
    flex, ext = np.clip(0.5 + drive, -1.0, 1.0), np.clip(0.5 - drive, -1.0, 1.0)
    # ACTION_ORDER: TRIlong, TRIlat, TRImed (extensors), BIClong, BICshort, BRA (flexors)
    return np.stack([ext, ext, ext, flex, flex, flex], axis=-1)


def success_rates(n_episodes: int, limits: bool = True, seed: int = 0):
    """Success rates (and per-episode verdict differences from MuJoCo-Euler) under random actions and
    :func:`p_policy`, float32 JAX envs (as trained) against float64 MuJoCo-Euler."""
    import jax
    import jax.numpy as jnp
    import mujoco
    import numpy as np

    import elbow_jax.env.muscle_pose as mp
    import elbow_jax.muscles.mujoco_model as mm

    steps = mp.MusclePoseParams.max_steps_in_episode
    envs = {k: mp.MusclePoseEnv(integrator=k) for k in mp.INTEGRATORS}
    params = {k: e.default_params for k, e in envs.items()}
    if not limits:
        params = {k: p.replace(limit_low_rad=-1e3, limit_high_rad=1e3) for k, p in params.items()}
    keys = jax.random.split(jax.random.PRNGKey(seed), n_episodes)
    _, start = jax.vmap(envs["rk4"].reset_env, in_axes=(0, None))(keys, params["rk4"])
    theta0, target = np.asarray(start.x[:, 0], np.float64), np.asarray(start.target_rad, np.float64)
    random_actions = np.random.default_rng(seed).uniform(-1.0, 1.0, (n_episodes, steps, mp.N_MUSCLES))
    thd = float(params["rk4"].pose_threshold_rad)

    def jax_solved(name, policy):
        """Per-step ``solved`` (E, T) of the JAX env ``name`` under the random actions or ``p_policy_jnp``."""
        env, p = envs[name], params[name]

        def run(state, acts):
            def body(carry, a_t):
                obs, state = carry
                a = a_t if policy is None else p_policy_jnp(obs)
                obs, state, _, _, info = jax.vmap(env.step_env, in_axes=(None, 0, 0, None))(None, state, a, p)
                return (obs, state), info["solved"]

            return jax.lax.scan(body, (env.observe(state, p), state), jnp.swapaxes(acts, 0, 1))[1].T

        return np.asarray(jax.jit(run)(start, jnp.asarray(random_actions, jnp.float32)))

    def mujoco_solved(policy):
        model = mujoco_model("Euler", limits)
        data = mujoco.MjData(model)
        ids = mm._order(model, mp.ACTION_ORDER)
        solved = np.zeros((n_episodes, steps), bool)
        for e in range(n_episodes):
            mujoco.mj_resetData(model, data)
            data.qpos[0] = theta0[e]
            mujoco.mj_forward(model, data)
            for k in range(steps):
                if policy is None:
                    a = random_actions[e, k]
                else:
                    obs = np.concatenate([[data.qpos[0], data.qvel[0] * 0.02, target[e] - data.qpos[0]], data.act[ids]])
                    a = policy(obs)
                data.ctrl[ids] = 1.0 / (1.0 + np.exp(-5.0 * (np.clip(a, -1.0, 1.0) - 0.5)))
                mujoco.mj_step(model, data, nstep=10)
                solved[e, k] = abs(target[e] - data.qpos[0]) < thd
        return solved

    out = {}
    for label, policy in (("random", None), ("proportional", p_policy)):
        ref = mujoco_solved(policy).sum(1) > mp.SUCCESSFUL_STEPS
        row = {"mujoco_euler": float(ref.mean())}
        for name in mp.INTEGRATORS:
            ok = jax_solved(name, policy).sum(1) > mp.SUCCESSFUL_STEPS
            row[f"jax_{name}"] = float(ok.mean())
            row[f"jax_{name}_verdicts_differing"] = int(np.sum(ok != ref))
        log(f"success ({label}): " + ", ".join(f"{k} {v}" for k, v in row.items()))
        out[label] = row
    out["n_episodes"] = n_episodes
    return out


def p_policy_jnp(obs):
    """:func:`p_policy` in JAX (the same rule)."""
    import jax.numpy as jnp

    drive = GAIN_PER_RAD * obs[..., 2]
    flex, ext = jnp.clip(0.5 + drive, -1.0, 1.0), jnp.clip(0.5 - drive, -1.0, 1.0)
    return jnp.stack([ext, ext, ext, flex, flex, flex], axis=-1)


def table(traj, succ) -> str:
    lines = ["| excitations | JAX integrator | lengths | vs MuJoCo-Euler RMS Δθ | max Δθ | vs MuJoCo-RK4 RMS Δθ | "
             "max Δθ |", "|---|---|---|---:|---:|---:|---:|"]
    for label in ("clamped", "env"):
        for r in traj[label]["rows"]:
            e, k = r["vs_mujoco_euler"], r["vs_mujoco_rk4"]
            lines.append(f"| {label} | {r['integrator']} | {r['lengths']} | {e['rms_theta_rad']:.2e} | "
                         f"{e['max_theta_rad']:.2e} | {k['rms_theta_rad']:.2e} | {k['max_theta_rad']:.2e} |")
    peer = traj["clamped"]["mujoco_euler_vs_rk4"]
    lines += ["", f"{traj['n_cases']} runs of 1 s (rad, over the 51 period boundaries); MuJoCo-Euler against "
              f"MuJoCo-RK4 (clamped): RMS {peer['rms_theta_rad']:.2e}, max {peer['max_theta_rad']:.2e} rad. "
              "clamped: excitations clipped to the model's ctrlrange [0.001, 1] on both sides; env: as "
              "MusclePoseEnv makes them (down to 5.5e-4), which MuJoCo clamps and the env does not.", "",
              "| actions | MuJoCo-Euler success | JAX rk4 | verdicts differing | JAX euler | verdicts differing |",
              "|---|---:|---:|---:|---:|---:|"]
    for label in ("random", "proportional"):
        r = succ[label]
        lines.append(f"| {label} | {r['mujoco_euler']:.3f} | {r['jax_rk4']:.3f} | {r['jax_rk4_verdicts_differing']} | "
                     f"{r['jax_euler']:.3f} | {r['jax_euler_verdicts_differing']} |")
    lines.append(f"\n{succ['n_episodes']} episodes of 100 steps, the same starts and actions on every side.")
    return "\n".join(lines)


def main(argv=None) -> int:
    import json

    p = OneLineParser(description="the pose env's RK4 and Euler integrators against MuJoCo's Euler and RK4")
    p.add_argument("--theta0", default="0.3,1.0,1.6,2.0", help="start angles (rad), comma-separated")
    p.add_argument("--episodes", type=int, default=200, help="episodes per success rate")
    p.add_argument("--no-limits", action="store_true", help="joint limits off on both sides")
    p.add_argument("--json", action="store_true", help="print the results as one JSON line")
    a = p.parse_args(argv)
    theta0s = start_angles(a.theta0, p)
    if a.episodes < 1:
        p.error(f"--episodes must be a positive integer, got {a.episodes}")
    traj = trajectories(theta0s, limits=not a.no_limits)
    succ = success_rates(a.episodes, limits=not a.no_limits)
    if a.json:
        print(json.dumps({"limits": not a.no_limits, "trajectories": traj, "success": succ}))
    else:
        print(table(traj, succ))
    return 0


if __name__ == "__main__":
    sys.exit(main())
