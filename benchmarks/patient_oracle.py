"""How far the assist target's band can be met at all: an oracle that knows each held-out patient.

For each held-out episode of ``benchmarks/patient.py``'s ``assist`` cell (MAS 0-3, half strength, cooperative;
the same keys), the oracle optimizes that episode's own torque sequence through the differentiable patient,
``τ_t = clip(u_t − K e_t − B ė_t, ±τ_max)`` (a moderate impedance about the reference keeps the gradients tame; the
per-step ``u_t`` are the free variables, started at the average patient's gravity compensation), by Adam on
``Σ_t 1e4 max(0, |e_t| − margin)² + 1e-4 τ_t²``. The oracle sees the patient, the reflex and the whole future, which
no controller on the device's sensors does; the fraction it keeps within 0.05 rad estimates from above the in-band
fraction a controller can reach on these episodes with a ±``τ_max`` device (an estimate, not a proof: Adam finds a
local optimum of each episode's torques; the figure is the best max |e| over its iterates).

    python benchmarks/patient_oracle.py                 # 50 episodes per MAS grade, 400 Adam steps
    python benchmarks/patient_oracle.py --mas 3 --episodes 20

Prints the in-band fraction per grade and how often the oracle's torque saturates; writes
``benchmarks/results/patient_oracle.json`` atomically. Bad flags: one line, exit status 2.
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


def parse_args(argv):
    p = OneLineParser(prog="patient_oracle.py", description=__doc__.splitlines()[0])
    p.add_argument("--mas", default="0,1,2,3", help="comma-separated Ashworth grades of the held-out rows [0,1,2,3]")
    p.add_argument("--episodes", type=int, default=50, help="episodes per grade (the first of patient.py's) [50]")
    p.add_argument("--steps", type=int, default=400, help="Adam steps per episode [400]")
    p.add_argument("--lr", type=float, default=0.05, help="Adam rate on u (N·m) [0.05]")
    p.add_argument("--margin", type=float, default=0.03, help="the hinge's threshold on |e| (rad) [0.03]")
    p.add_argument("--stiffness", type=float, default=60.0,
                   help="the oracle's feedback K (N·m/rad); B dt / I_device must stay below 2 [60]")
    p.add_argument("--damping", type=float, default=1.5, help="the oracle's feedback B (N·m·s/rad) [1.5]")
    p.add_argument("--torque-max", type=float, default=10.0, help="the device's limit (N·m) [10]")
    p.add_argument("--horizon", type=int, default=200, help="steps per episode [200]")
    p.add_argument("--held-out", type=int, default=200, help="patient.py's --episodes (fixes the keys) [200]")
    p.add_argument("--out", default=str(RESULTS_DIR / "patient_oracle.json"))
    a = p.parse_args(argv)
    try:
        a.mas = tuple(float(m) for m in a.mas.split(",") if m)
    except ValueError:
        p.error(f"--mas takes comma-separated grades, got {a.mas!r}")
    if not a.mas or any(m not in (0.0, 1.0, 2.0, 3.0) for m in a.mas):
        p.error("--mas takes some of 0,1,2,3")
    if min(a.episodes, a.steps, a.horizon, a.held_out) < 1 or not (a.lr > 0 and a.margin >= 0 and a.torque_max > 0
                                                                       and a.stiffness >= 0 and a.damping >= 0):
        p.error("--episodes, --steps, --horizon, --held-out >= 1; --lr, --torque-max > 0; --margin, --stiffness, "
                "--damping >= 0")
    return a


def oracle(args, params, keys):
    """Per episode of ``keys``: ``(max |e| (rad), saturated fraction of steps)`` after the oracle's Adam."""
    import jax
    import jax.numpy as jnp
    import optax

    import patient as pb
    from elbow_jax.controllers import assist
    import elbow_jax.env.evaluate as evaluate
    from elbow_jax.env.human_exo import HumanExoEnv

    env = HumanExoEnv(continuous=True)
    gravity = pb.holding_torque_fit(params)
    stiff, damp = args.stiffness, args.damping

    def policy(u):
        def act(t, obs, state, p):
            tau = u[t] - stiff * obs[2] - damp * obs[3]
            return jnp.clip(tau, -args.torque_max, args.torque_max), t + 1
        return evaluate.Policy(init=lambda p: jnp.zeros((), jnp.int32), act=act)

    def cost(u, key):
        _, infos = assist.episode(env, policy(u), params, key, args.horizon)
        e = infos["error"]
        return jnp.sum(1e4 * jax.nn.relu(jnp.abs(e) - args.margin) ** 2 + 1e-4 * infos["torque"] ** 2), infos

    opt = optax.adam(args.lr)

    def solve(key):
        _, state = env.reset(jax.random.split(key)[0], params)
        phi = jax.vmap(lambda t: env.reference(state, params, t)[0])(jnp.arange(args.horizon))
        u0 = gravity[0] * jnp.sin(phi) + gravity[1] * jnp.cos(phi) + gravity[2]

        def step(carry, _):
            u, s, best = carry
            (c, infos), g = jax.value_and_grad(cost, has_aux=True)(u, key)
            max_e = jnp.max(jnp.abs(infos["error"]))
            best = jnp.minimum(best, max_e)
            g = jnp.where(jnp.isfinite(g), g, 0.0)
            upd, s = opt.update(g, s)
            return (optax.apply_updates(u, upd), s, best), None

        (u, _, best), _ = jax.lax.scan(step, (u0, opt.init(u0), jnp.inf), None, args.steps)
        _, infos = cost(u, key)
        max_e = jnp.minimum(best, jnp.max(jnp.abs(infos["error"])))
        return max_e, jnp.mean(jnp.abs(infos["torque"]) >= args.torque_max - 1e-6)

    return jax.jit(jax.vmap(solve))(keys)


def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    import jax
    import numpy as np

    import patient as pb
    from elbow_jax.env.human_exo import HumanExoParams
    import elbow_jax.evaluation.patient_suite as ps

    base = HumanExoParams(max_steps_in_episode=args.horizon, torque_max=args.torque_max).validate()
    held = pb.CELLS["assist"]["held_out"]
    n = max(1, -(-args.held_out // len(held)))
    keys = jax.random.split(jax.random.PRNGKey(ps.PATIENT_SUITE_SEED), (len(held), n))
    t0, rows = time.perf_counter(), {}
    for i, cell in enumerate(held):
        if cell[0] not in args.mas:
            continue
        t1 = time.perf_counter()
        max_e, sat = (np.asarray(x) for x in oracle(args, ps.cell_params(base, *cell), keys[i, :args.episodes]))
        rows[f"MAS {cell[0]:g}"] = {"in_band": float(np.mean(max_e <= ps.IN_BAND_RAD)),
                                    "max_error_rad_median": float(np.median(max_e)),
                                    "max_error_rad_worst": float(np.max(max_e)),
                                    "saturated_step_fraction": float(np.mean(sat)), "episodes": int(max_e.size),
                                    "wall_s": time.perf_counter() - t1}
        r = rows[f"MAS {cell[0]:g}"]
        print(f"MAS {cell[0]:g}: oracle in band {100 * r['in_band']:.1f} % of {r['episodes']} episodes; max |e| "
              f"median {r['max_error_rad_median']:.4f}, worst {r['max_error_rad_worst']:.4f} rad; saturated on "
              f"{100 * r['saturated_step_fraction']:.1f} % of steps ({r['wall_s']:.0f} s)", flush=True)
    record = {"args": vars(args), "rows": rows, "wall_s": time.perf_counter() - t0,
              "load_average": os.getloadavg()[0], "machine": machine_info()}
    write_atomic(Path(args.out), json.dumps(record, indent=2) + "\n")
    print(f"wrote {args.out} (wall {record['wall_s']:.0f} s, load average {record['load_average']:.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
