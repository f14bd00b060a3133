"""The muscle-driven elbow (issue 21) against OpenSim 4.6 and MuJoCo (MyoSuite), and its speed.

Agreement: for each excitation pattern (constant, steps, co-contraction, sine; 1 s from
θ0 = 1 rad) the RMS and max joint-angle difference (rad) and each muscle's max force
difference as % of its peak, JAX (float64 RK4) against OpenSim (DeGrooteFregly2016Muscle,
rigid tendon, Runge-Kutta-Merson at accuracy 1e-9) and against MuJoCo on MyoSuite's
``myoelbow_1dof6muscles.xml`` (RK4, the JAX model with MuJoCo's curves and paths); the same
four patterns with compliant tendons (OpenSim's explicit ``normalized_tendon_force`` state, both
sides from fiber-tendon equilibrium) and a table of the JAX step there.
Speed: N patients (strength 0.5-1.5, forearm mass and COM ±20 %) for T s in JAX (float32,
RK4, ``rollout_patients`` on hinge paths on one device and ``rollout_patients_sharded`` over two
host devices, one per core, at ``--dt`` and at ``--coarse-dt``, each dt's agreement with OpenSim
printed beside it, and the first formulation, a vmap of a scan over via-point paths, at ``--dt``)
against one OpenSim patient simulated serially
and against MuJoCo's own elbow (as shipped: its integrator and time step) for N patients with
``mujoco.rollout`` (1 and 2 threads) and a Python loop of ``mj_step`` (a few patients,
scaled), in patient-seconds simulated per wall-second; medians of ``--repeats``, compile time
apart, the load average printed.

    python benchmarks/muscles_validation.py [--patients 1000] [--seconds 6] [--dt 0.005] [--repeats 5]
        [--skip-compliant] [--only-validation]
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
    p.add_argument("--dt", type=_positive(float), default=0.005,
                   help="JAX RK4 step of the headline speed row, s (0.005: 3e-6 rad RMS against OpenSim)")
    p.add_argument("--coarse-dt", type=_positive(float), default=0.01,
                   help="JAX RK4 step of the second pair of speed rows, s (0.01: 6e-5 rad RMS against OpenSim)")
    p.add_argument("--repeats", type=_positive(int), default=5, help="timed repeats per row, median (5)")
    p.add_argument("--skip-baseline", action="store_true", help="leave out the first (slow) JAX formulation")
    p.add_argument("--validate-seconds", type=_positive(float), default=1.0, help="agreement runs, s (1)")
    p.add_argument("--loop-patients", type=_positive(int), default=5, help="Python mj_step loop patients")
    p.add_argument("--skip-opensim", action="store_true")
    p.add_argument("--skip-mujoco", action="store_true")
    p.add_argument("--skip-compliant", action="store_true", help="leave out the compliant-tendon agreement")
    p.add_argument("--only-validation", action="store_true", help="agreement tables only, no speed rows")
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


def _subsampled(ref, ours, dt, sample_dt=1e-3):
    """``ref`` (every ``sample_dt``) and ``ours`` (every ``dt``) on their common sample times."""
    if dt <= sample_dt:
        stride = int(round(sample_dt / dt))
        return ref, {k: v[::stride] for k, v in ours.items()}
    stride = int(round(dt / sample_dt))
    return {k: v[::stride] for k, v in ref.items() if k != "wall_s"}, ours


def validate_compliant(args, lines, names):
    import numpy as np

    from elbow_jax.muscles import elbow as me
    from elbow_jax.muscles import opensim_model as om

    base = me.arm26()
    params = base.replace(muscles=base.muscles.replace(compliant_tendon=True))
    x0 = np.asarray([1.0, 0.0] + [0.05] * len(names))
    lines += ["## JAX vs OpenSim 4.6 with compliant tendons (explicit tendon-force state)", "",
              f"{args.validate_seconds:g} s from θ0 = 1 rad, activations 0.05, tendon forces in fiber-tendon "
              "equilibrium on both sides (OpenSim `equilibrateMuscles`, JAX bisection); tendon strain 0.049 at one "
              "norm force; OpenSim RK-Merson accuracy 1e-9, sampled every 1 ms; JAX float64 RK4 at dt = 0.5 ms. "
              "Targets: 1e-3 rad RMS, 2 % of peak force.", "",
              "| pattern | RMS Δθ (rad) | max Δθ (rad) | " + " | ".join(f"ΔF {n} (%)" for n in names) + " |",
              "|---" * (3 + len(names)) + "|"]
    refs = {}
    for name in om.PATTERNS:
        refs[name] = ref = om.simulate(params, om.PATTERNS[name], x0, args.validate_seconds, 1e-3, 1e-9)
        ours = om.jax_simulate(params, om.PATTERNS[name], x0, args.validate_seconds, 5e-4)
        lines.append(_row(name, om.agreement(*_subsampled(ref, ours, 5e-4)), names))
        print(lines[-1], flush=True)
    lines += ["", "JAX time step, compliant tendons, pattern `steps` (RK4 is unstable from dt = 2 ms: the brachialis' "
              "short tendon at low activation):", "", "| dt (s) | RMS Δθ (rad) | max ΔF (% of peak) |", "|---|---|---|"]
    for dt in (0.00025, 0.0005, 0.001, 0.002):
        ours = om.jax_simulate(params, om.PATTERNS["steps"], x0, args.validate_seconds, dt)
        a = om.agreement(*_subsampled(refs["steps"], ours, dt))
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


def _median_time(fn, repeats):
    """Median wall time (s) of ``repeats`` calls of ``fn`` (each call's result discarded)."""
    import statistics

    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _dt_agreement(dts, seconds, names):
    """{dt: (RMS Δθ (rad), max ΔF (% of peak))} of the float64 JAX model against OpenSim (accuracy 1e-9),
    pattern ``steps``, sampled every 1 ms: the agreement of each speed row's step."""
    from elbow_jax.muscles import elbow as me
    from elbow_jax.muscles import opensim_model as om

    x0 = [1.0, 0.0] + [0.05] * len(names)
    ref = om.simulate(me.arm26(), om.PATTERNS["steps"], x0, seconds, 1e-3, 1e-9)
    out = {}
    for dt in dts:
        stride = int(round(dt / 1e-3))
        a = om.agreement({k: v[::stride] for k, v in ref.items() if k != "wall_s"},
                         om.jax_simulate(me.arm26(), om.PATTERNS["steps"], x0, seconds, dt))
        out[dt] = (a["rms_theta_rad"], max(a["force_err_pct"]))
    return out


def speed(args, lines, names):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from elbow_jax.muscles import batch as muscles_batch
    from elbow_jax.muscles import elbow as me
    from elbow_jax.muscles import opensim_model as om

    load_before = os.getloadavg()
    base = me.cast(me.arm26(), jnp.float32)
    params = _patients(args.patients, base)
    fast_params = me.prepare(params)  # the via-point paths as exact hinge coefficients
    x0 = me.initial_state(1.0, 0.0, 0.05, dtype=jnp.float32)
    sim = args.patients * args.seconds
    rows, compile_s, finals = [], {}, {}
    n_dev = len(jax.devices())

    def inputs(dt):
        n_steps = int(round(args.seconds / dt))
        return n_steps, jax.vmap(om.excitation_fn(om.PATTERNS["sine"]))(jnp.arange(n_steps, dtype=jnp.float32) * dt)

    def time_jax(label, fn, p, dt, note):
        t0 = time.perf_counter()
        compiled = jax.jit(fn).lower(p).compile()
        compile_s[label] = time.perf_counter() - t0
        finals[label] = np.asarray(jax.block_until_ready(compiled(p)))
        assert np.all(np.isfinite(finals[label]))
        wall = _median_time(lambda: jax.block_until_ready(compiled(p)), args.repeats)
        rows.append((label, args.patients, f"RK4, dt {dt:g} s{note}", wall, sim / wall))
        print(f"{label}: compile {compile_s[label]:.1f} s, run {wall:.3f} s (median of {args.repeats})", flush=True)

    for dt in (args.dt, args.coarse_dt):
        n_steps, u = inputs(dt)
        one = lambda p, u=u, dt=dt, n=n_steps: muscles_batch.rollout_patients(  # noqa: E731
            x0, jnp.zeros(n), u, p, dt, final_only=True)
        split = lambda p, u=u, dt=dt, n=n_steps: muscles_batch.rollout_patients_sharded(  # noqa: E731
            x0, jnp.zeros(n), u, p, dt, final_only=True)
        time_jax(f"JAX rollout_patients, float32, 1 device (dt {dt:g})", one, fast_params, dt,
                 ", hinge paths, patients innermost")
        time_jax(f"JAX rollout_patients_sharded, float32, {n_dev} devices (dt {dt:g})", split, fast_params, dt,
                 f", {args.patients // n_dev} patients per device")
        same = np.abs(finals[rows[-1][0]] - finals[rows[-2][0]]).max()
        print(f"dt {dt:g}: {n_dev} devices vs 1, final state max |Δ| {same:.1e}", flush=True)
    if not args.skip_baseline:  # the first formulation: vmap over patients of a scan, via-point paths
        n_steps, u = inputs(args.dt)

        def old(p, u=u):
            def run(q):
                return jax.lax.scan(lambda x, ut: (me.step(x, 0.0, ut, q, args.dt), None), x0, u)[0]
            return jax.vmap(run)(p)

        time_jax(f"JAX before (vmap of scan, via-point paths, dt {args.dt:g})", old, params, args.dt, "")
        new = finals[rows[0][0]]
        print(f"before vs after at dt {args.dt:g}, final state: max |Δθ| "
              f"{np.abs(new[:, 0] - finals[rows[-1][0]][:, 0]).max():.1e} rad", flush=True)

    agree = {}
    if not args.skip_opensim:
        agree = _dt_agreement((args.dt, args.coarse_dt), args.validate_seconds, names)
        x0n = [1.0, 0.0] + [0.05] * len(names)
        walls = [om.simulate(me.arm26(), om.PATTERNS["sine"], x0n, args.seconds, 0.01, accuracy=1e-5)["wall_s"]
                 for _ in range(args.repeats)]
        wall = sorted(walls)[len(walls) // 2]
        rows.append(("OpenSim 4.6, one patient, serial", 1, "RK-Merson, accuracy 1e-5", wall, args.seconds / wall))
        print(f"opensim: {wall:.2f} s", flush=True)
    if not args.skip_mujoco:
        rows += _mujoco_rows(args, names, sim)

    load_after = os.getloadavg()
    fmt = lambda la: ", ".join(f"{v:.1f}" for v in la)  # noqa: E731
    rate = {name: r for name, _, _, _, r in rows}
    opensim = next((r for name, r in rate.items() if name.startswith("OpenSim")), None)
    mujoco2 = next((r for name, r in rate.items() if name.startswith("MuJoCo") and "2 threads" in name), None)
    ratio = lambda r, ref: f"{r / ref:.3g}" if ref else "-"  # noqa: E731
    lines += [f"## Speed: {args.patients} patients x {args.seconds:g} s", "",
              f"Patient-seconds simulated per wall-second, wall = median of {args.repeats} repeats, compile apart "
              f"({'; '.join(f'{k}: {v:.1f} s' for k, v in compile_s.items())}). JAX devices: "
              f"{', '.join(str(d) for d in jax.devices())}; CPU cores: {os.cpu_count()}; XLA_FLAGS "
              f"`{os.environ.get('XLA_FLAGS', '')}`; load average (1, 5, 15 min) "
              f"{fmt(load_before)} before, {fmt(load_after)} after. JAX returns the final states, MuJoCo's rollout "
              "writes every state. The first JAX row is the headline. Preliminary: a shared machine; only ratios "
              "within one run count.", ""]
    if agree:
        lines += ["Agreement of each JAX row's step with OpenSim (float64 RK4 against RK-Merson at accuracy 1e-9, "
                  f"pattern `steps`, {args.validate_seconds:g} s; targets 1e-3 rad RMS, 2 % of peak force): "
                  + "; ".join(f"dt {dt:g} s: {rms:.1e} rad RMS, {force:.2g} % of peak force"
                              for dt, (rms, force) in agree.items()) + ".", ""]
    lines += ["| simulator | patients | integrator | wall (s) | patient-s / s | x OpenSim | x MuJoCo 2 threads |",
              "|---|---|---|---|---|---|---|"]
    for name, n, integ, wall, r in rows:
        lines.append(f"| {name} | {n} | {integ} | {wall:.3g} | {r:.3g} | {ratio(r, opensim)} | {ratio(r, mujoco2)} |")
    lines.append("")


def _mujoco_rows(args, names, sim):
    """MuJoCo's own elbow (as MyoSuite ships it) for ``args.patients``: ``mujoco.rollout`` with 1 and 2 threads
    and a Python loop of ``mj_step`` (``args.loop_patients``, scaled); rows as in :func:`speed`."""
    import jax
    import jax.numpy as jnp
    import mujoco
    import numpy as np
    from mujoco import rollout

    from elbow_jax.muscles import mujoco_model as mm
    from elbow_jax.muscles import opensim_model as om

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
    out = np.zeros((args.patients, steps, state0.shape[1]))  # preallocated, as a fair caller would
    integ = f"{mujoco.mjtIntegrator(model.opt.integrator).name[6:]}, dt {model.opt.timestep:g} s (its own)"
    rows = []
    for threads in (1, 2):
        datas = [mujoco.MjData(model) for _ in range(threads)]
        rollout.rollout(model, datas, states, ctrl, state=out)  # warm-up (thread pool, pages)
        wall = _median_time(lambda d=datas: rollout.rollout(model, d, states, ctrl, state=out), args.repeats)
        rows.append((f"MuJoCo {mujoco.__version__} rollout, {threads} thread{'s' * (threads > 1)}", args.patients,
                     integ, wall, sim / wall))
        print(f"mujoco rollout {threads} thread(s): {wall:.2f} s", flush=True)
    t0 = time.perf_counter()
    for _ in range(args.loop_patients):
        mujoco.mj_setState(model, data, state0[0], spec)
        for k in range(steps):
            data.ctrl[:] = ctrl[0, k]
            mujoco.mj_step(model, data)
    loop_s = (time.perf_counter() - t0) / args.loop_patients * args.patients
    rows.append((f"MuJoCo Python loop of mj_step ({args.loop_patients} patients, scaled)", args.patients,
                 integ, loop_s, sim / loop_s))
    print(f"mujoco: loop {loop_s:.1f} s (scaled)", flush=True)
    return rows


def main(argv=None):
    args = parse_args(argv)
    if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):  # before JAX starts
        flags = os.environ.get("XLA_FLAGS", "")
        os.environ["XLA_FLAGS"] = (flags + " --xla_force_host_platform_device_count=2").strip()
    import jax

    from elbow_jax.muscles import elbow as me

    names = me.MUSCLE_NAMES
    lines = ["# Muscle-driven elbow: validation and speed", "",
             f"`python benchmarks/muscles_validation.py` (jax {jax.__version__}).", ""]
    if not args.skip_opensim:
        validate_opensim(args, lines, names)
        if not args.skip_compliant:
            validate_compliant(args, lines, names)
    if not args.skip_mujoco:
        validate_mujoco(args, lines, names)
    if not args.only_validation:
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
