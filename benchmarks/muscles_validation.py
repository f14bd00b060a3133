"""The muscle-driven elbow (issue 21) against OpenSim 4.6 and MuJoCo (MyoSuite), and its speed.

Agreement: for each excitation pattern (constant, steps, co-contraction, sine; 1 s from
θ0 = 1 rad) the RMS and max joint-angle difference (rad) and each muscle's max force
difference as % of its peak, JAX (float64 RK4) against OpenSim (DeGrooteFregly2016Muscle,
rigid tendon, Runge-Kutta-Merson at accuracy 1e-9) and against MuJoCo on MyoSuite's
``myoelbow_1dof6muscles.xml`` (RK4, the JAX model with MuJoCo's curves and paths).
Speed: N patients (strength 0.5-1.5, forearm mass and COM ±20 %) vmapped for T s in JAX
(float32, RK4) against one OpenSim patient simulated serially and against MuJoCo's own
elbow (as shipped: Euler, 2 ms) for N patients with ``mujoco.rollout`` (C loop of mj_step,
one thread) and a Python loop of ``mj_step`` (a few patients, scaled), in patient-seconds
simulated per wall-second; compile time apart.

    python benchmarks/muscles_validation.py [--patients 1000] [--seconds 6] [--dt 0.002]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from pathlib import Path

OUT = Path(__file__).resolve().parent / "results" / "muscles_validation.md"


def _positive(kind):
    def parse(text):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a {kind.__name__}: {text!r}") from None
        if not (value > 0 and math.isfinite(value)):
            raise argparse.ArgumentTypeError(f"must be positive, got {text!r}")
        return value
    return parse


def parse_args(argv=None):
    class Parser(argparse.ArgumentParser):
        def error(self, message):  # one line, exit 2
            sys.stderr.write(f"muscles_validation: {message}\n")
            sys.exit(2)

    p = Parser(description=__doc__.splitlines()[0])
    p.add_argument("--patients", type=_positive(int), default=1000, help="JAX and MuJoCo batch (1000)")
    p.add_argument("--seconds", type=_positive(float), default=6.0, help="simulated time per patient, s (6)")
    p.add_argument("--dt", type=_positive(float), default=0.002, help="JAX RK4 step of the speed run, s")
    p.add_argument("--validate-seconds", type=_positive(float), default=1.0, help="agreement runs, s (1)")
    p.add_argument("--loop-patients", type=_positive(int), default=5, help="Python mj_step loop patients")
    p.add_argument("--skip-opensim", action="store_true")
    p.add_argument("--skip-mujoco", action="store_true")
    p.add_argument("--out", type=Path, default=OUT)
    return p.parse_args(argv)


def _row(name, a, names):
    errs = " | ".join(f"{e:.2g}" for e in a["force_err_pct"])
    return f"| {name} | {a['rms_theta_rad']:.2e} | {a['max_theta_rad']:.2e} | {errs} |"


def validate_opensim(args, lines, names):
    from elbow_jax.muscles import opensim_model as om
    from elbow_jax.muscles import elbow as me

    lines += ["## JAX vs OpenSim 4.6 (DeGrooteFregly2016Muscle, rigid tendon, arm26 paths)", "",
              f"{args.validate_seconds:g} s from θ0 = 1 rad, activations 0.05; OpenSim RK-Merson accuracy 1e-9; "
              "JAX float64 RK4 at dt = 1 ms with the excitations evaluated at each stage. Targets: "
              "1e-3 rad RMS, 2 % of peak force.", "",
              "| pattern | RMS Δθ (rad) | max Δθ (rad) | " + " | ".join(f"ΔF {n} (%)" for n in names) + " |",
              "|---" * (3 + len(names)) + "|"]
    refs = {}
    for name in om.PATTERNS:
        a, ref, _ = om.compare(pattern=name, duration_s=args.validate_seconds)
        refs[name] = ref
        lines.append(_row(name, a, names))
        print(lines[-1], flush=True)
    lines += ["", "JAX time step against the same OpenSim reference (pattern `steps`, float64 RK4, "
              "excitations at each stage):", "", "| dt (s) | RMS Δθ (rad) | max ΔF (% of peak) |", "|---|---|---|"]
    x0 = [1.0, 0.0] + [0.05] * len(names)
    for dt in (0.001, 0.002, 0.005, 0.01, 0.02):
        ours = om.jax_simulate(me.arm26(), om.PATTERNS["steps"], x0, args.validate_seconds, dt)
        ref = refs["steps"]
        stride = int(round(dt / 1e-3))
        sub = {k: v[::stride] for k, v in ref.items() if k != "wall_s"}
        a = om.agreement(sub, ours)
        lines.append(f"| {dt:g} | {a['rms_theta_rad']:.2e} | {max(a['force_err_pct']):.2g} |")
        print(lines[-1], flush=True)
    lines.append("")


def validate_mujoco(args, lines, names):
    from elbow_jax.muscles import mujoco_model as mm

    lines += ["## JAX (MuJoCo's curves) vs MuJoCo on MyoSuite's myoelbow_1dof6muscles", "",
              "MuJoCo RK4 at 1 ms, contacts and joint limits off, the same held excitations; JAX float64 RK4 at "
              "1 ms. Paths: a cubic Hermite table of MuJoCo's actuator_length and actuator_moment every "
              "0.01 rad (`table`) or a degree-8 polynomial fit of the lengths (`polynomial`).", "",
              "| pattern (fit) | RMS Δθ (rad) | max Δθ (rad) | " + " | ".join(f"ΔF {n} (%)" for n in names) + " |",
              "|---" * (3 + len(names)) + "|"]
    reports = {}
    for fit in ("table", "polynomial"):
        for name in mm.PATTERNS:
            a, _, _, rep = mm.compare(pattern=name, duration_s=args.validate_seconds, fit=fit)
            reports[fit] = rep
            lines.append(_row(f"{name} ({fit})", a, names))
            print(lines[-1], flush=True)
    lines += [""] + [f"- `{fit}` fit over θ ∈ [{rep['theta_range_rad'][0]:.2f}, {rep['theta_range_rad'][1]:.2f}] rad: "
                     f"max length error {rep['length_err_m']:.1e} m, max moment-arm error {rep['moment_arm_err_m']:.1e} m"
                     for fit, rep in reports.items()] + [""]


def _patients(n, base):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from elbow_jax.dynamics import ElbowParams
    from elbow_jax.muscles import elbow as me

    rng = np.random.default_rng(0)
    mass = me.ARM26_FOREARM_MASS_KG * rng.uniform(0.8, 1.2, n)
    com = me.ARM26_FOREARM_COM_M * rng.uniform(0.8, 1.2, n)
    strength = rng.uniform(0.5, 1.5, n)
    ratio = float(base.body.inertia) / (me.ARM26_FOREARM_MASS_KG * me.ARM26_FOREARM_COM_M ** 2)

    def one(m, c, s):
        body = ElbowParams(inertia=ratio * m * c ** 2, damping=0.2, mass=m, length=c, gravity=9.81)
        return me.scale_to_segment(base, body, m, c, strength=s)

    return jax.vmap(one)(*(jnp.asarray(v, jnp.float32) for v in (mass, com, strength)))


def speed(args, lines, names):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from elbow_jax.muscles import elbow as me
    from elbow_jax.muscles import opensim_model as om

    n_steps = int(round(args.seconds / args.dt))
    base = me.cast(me.arm26(), jnp.float32)
    params = _patients(args.patients, base)
    u = jax.vmap(om.excitation_fn(om.PATTERNS["sine"]))(jnp.arange(n_steps, dtype=jnp.float32) * args.dt)
    x0 = me.initial_state(1.0, 0.0, 0.05, dtype=jnp.float32)

    def run(p):
        def body(x, ut):
            return me.step(x, 0.0, ut, p, args.dt), None
        return jax.lax.scan(body, x0, u)[0]

    fn = jax.jit(jax.vmap(run))
    t0 = time.perf_counter()
    compiled = fn.lower(params).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(params))
    t0 = time.perf_counter()
    final = jax.block_until_ready(compiled(params))
    jax_s = time.perf_counter() - t0
    assert np.all(np.isfinite(np.asarray(final)))
    sim = args.patients * args.seconds
    rows = [("JAX, vmapped, float32 RK4", args.patients, f"dt {args.dt:g} s", jax_s, sim / jax_s)]
    print(f"jax: compile {compile_s:.1f} s, run {jax_s:.2f} s", flush=True)

    if not args.skip_opensim:
        x0n = [1.0, 0.0] + [0.05] * len(names)
        ref = om.simulate(me.arm26(), om.PATTERNS["sine"], x0n, args.seconds, 0.01, accuracy=1e-5)
        rows.append(("OpenSim 4.6, one patient, serial", 1, "RK-Merson, accuracy 1e-5", ref["wall_s"],
                     args.seconds / ref["wall_s"]))
        print(f"opensim: {ref['wall_s']:.2f} s", flush=True)
    if not args.skip_mujoco:
        import mujoco
        from mujoco import rollout

        from elbow_jax.muscles import mujoco_model as mm

        model = mm.load(integrator=None, contacts=True, limits=True)  # as MyoSuite ships it
        data = mujoco.MjData(model)
        steps = int(round(args.seconds / model.opt.timestep))
        ids = np.array([model.actuator(n).id for n in names])
        ctrl = np.zeros((1, steps, model.nu))
        uu = np.asarray(jax.vmap(om.excitation_fn(om.PATTERNS["sine"]))(jnp.arange(steps) * model.opt.timestep))
        ctrl[0][:, ids] = uu
        data.qpos[0] = 1.0
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        state0 = np.zeros((1, mujoco.mj_stateSize(model, spec)))
        mujoco.mj_getState(model, data, state0[0], spec)
        states = np.repeat(state0, args.patients, axis=0)
        t0 = time.perf_counter()
        rollout.rollout(model, data, states, ctrl)
        mj_s = time.perf_counter() - t0
        rows.append(("MuJoCo 3 rollout (C loop of mj_step), 1 thread", args.patients,
                     f"Euler, dt {model.opt.timestep:g} s", mj_s, sim / mj_s))
        t0 = time.perf_counter()
        for _ in range(args.loop_patients):
            mujoco.mj_setState(model, data, state0[0], spec)
            for k in range(steps):
                data.ctrl[:] = ctrl[0, k]
                mujoco.mj_step(model, data)
        loop_s = (time.perf_counter() - t0) / args.loop_patients * args.patients
        rows.append((f"MuJoCo Python loop of mj_step ({args.loop_patients} patients, scaled)", args.patients,
                     f"Euler, dt {model.opt.timestep:g} s", loop_s, sim / loop_s))
        print(f"mujoco: rollout {mj_s:.2f} s, loop {loop_s:.1f} s (scaled)", flush=True)

    lines += [f"## Speed: {args.patients} patients x {args.seconds:g} s", "",
              f"Patient-seconds simulated per wall-second; JAX compile {compile_s:.1f} s measured apart "
              f"(devices: {', '.join(str(d) for d in jax.devices())}; CPU cores: {os.cpu_count()}). "
              "Preliminary: measured on a shared machine.", "",
              "| simulator | patients | integrator | wall (s) | patient-s / s | JAX / this |", "|---|---|---|---|---|---|"]
    for name, n, integ, wall, rate in rows:
        lines.append(f"| {name} | {n} | {integ} | {wall:.3g} | {rate:.3g} | {rows[0][4] / rate:.3g} |")
    lines.append("")


def main(argv=None):
    args = parse_args(argv)
    import jax

    from elbow_jax.muscles import elbow as me

    names = me.MUSCLE_NAMES
    lines = ["# Muscle-driven elbow: validation and speed", "",
             f"`python benchmarks/muscles_validation.py` (jax {jax.__version__}).", ""]
    if not args.skip_opensim:
        validate_opensim(args, lines, names)
    if not args.skip_mujoco:
        validate_mujoco(args, lines, names)
    speed(args, lines, names)
    text = "\n".join(lines) + "\n"
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=args.out.parent, prefix=".muscles_validation.", suffix=".md")
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(tmp, 0o644)
    os.replace(tmp, args.out)


if __name__ == "__main__":
    main()
