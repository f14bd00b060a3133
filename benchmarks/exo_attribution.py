"""Where the tuned PID's error under the exo preset comes from: one part of the device (or the patient spread) off
at a time, and a hand-set Coulomb feed-forward ``c·tanh(θ̇_d/ε)`` added to the law (an oracle probe of what a
learned friction term could at best give).

The tuned PID is tuned exactly as ``benchmarks/exo.py``'s ``pid_tuned`` row (its recipe, reward and cost, seed 0,
``--tuned-iters``) and then evaluated, gains fixed, on ``--patients`` episodes per family drawn with ``--seed``
(777 by default: **not** the exo suite's held-out seed, so no lever is chosen on the suite). Each case prints the
median RMS after 2 s per family (rad) and the power above 5 Hz.

    python benchmarks/exo_attribution.py                 # ~3 min on a quiet machine (2 cores)
    python benchmarks/exo_attribution.py --patients 50   # smoke
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import exo as bench  # noqa: E402
from _common import OneLineParser  # noqa: E402

PROBE_SEED = 777  # not exo_suite.EXO_SUITE_SEED
COULOMB_FF = ((0.05, 0.05), (0.1, 0.05), (0.1, 0.2))  # (c N·m, ε rad/s) of the oracle feed-forward


def parse_args(argv):
    p = OneLineParser(prog="exo_attribution.py", description=__doc__.splitlines()[0])
    p.add_argument("--patients", type=int, default=200, help="episodes per family")
    p.add_argument("--seed", type=int, default=PROBE_SEED, help="the episodes' seed (not the exo suite's)")
    p.add_argument("--tuned-iters", type=int, default=200)
    a = p.parse_args(argv)
    if a.patients < 1 or a.tuned_iters < 1:
        print("exo_attribution.py: error: --patients and --tuned-iters must be >= 1", file=sys.stderr)
        raise SystemExit(2)
    from elbow_jax.evaluation import exo_suite

    if a.seed == exo_suite.EXO_SUITE_SEED:
        print("exo_attribution.py: error: --seed must not be the exo suite's held-out seed", file=sys.stderr)
        raise SystemExit(2)
    return a


def cases(preset, population):
    """``{name: (exo device, population)}``: the preset, then one part off at a time."""
    import elbow_jax.env.patients as patients

    nominal = patients.uniform(0.0)
    no_friction = preset.replace(coulomb_nm=0.0, viscous_nm_s_rad=0.0)
    return {"exo preset": (preset, population), "no friction": (no_friction, population),
            "nominal patient": (preset, nominal), "nominal patient, no friction": (no_friction, nominal),
            "no lag": (preset.replace(lag_s=0.0), population), "no encoder rounding": (
                preset.replace(encoder_bits=0.0), population),
            "raw velocity difference": (preset.replace(velocity_cutoff_hz=0.0), population),
            "no rate limit": (preset.replace(rate_limit_nm_s=0.0), population)}


def coulomb_policies(law: dict) -> dict:
    """``{name: factory}``: the tuned law plus ``c·tanh(θ̇_d/ε)`` (:data:`COULOMB_FF`), clipped as the law is."""
    import jax.numpy as jnp

    import elbow_jax.controllers.tuned_laws as laws
    from elbow_jax.agents import tuned
    from elbow_jax.env import evaluate
    from elbow_jax.evaluation import rehab

    config, env = law["config"], law["env"]
    act, gains = tuned.make_act(config, env, clip=False), tuned.select_params(law["state"], "best")
    i = laws.obs_layout(env)["theta_d_dot"]

    def make(c, eps):
        def torque(obs, state, p):
            tau = act(gains, obs, p) + c * jnp.tanh(obs[..., i] / eps)[..., None]
            return env.action_to_torque(jnp.clip(tau, *env.torque_bounds(p)), p)
        return rehab.fixed(evaluate.stateless(torque))

    return {f"+ {c:g}·tanh(θ̇_d/{eps:g})": make(c, eps) for c, eps in COULOMB_FF}


def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    from elbow_jax import agents
    import elbow_jax.env.realism as realism
    from elbow_jax.cli import task_flags, tuned_rows
    from elbow_jax.env.exo import EXO_PRESET
    from elbow_jax.evaluation import exo_suite, rehab

    t0 = time.perf_counter()
    env_kw, changes = task_flags.env_options_from_flags(**bench.RECIPE, exo_spread=0.2)
    agent = agents.get("pid_mlp")
    config = agent.config(env_options=tuple(sorted(env_kw.items())))
    hp = agent.make_hparams(config, beta_rate=bench.BETA_RATE, **bench.REWARD, **changes)
    law = tuned_rows.train_law("pid", hp.env, 1, args.tuned_iters, 0, bench.BETA_RATE)
    print("tuned PID:", ", ".join(f"{k} {v:.3g}" for k, v in law["gains"].items()), flush=True)
    population = task_flags.env_options_from_flags(patients="0.3")[1]["population"]
    env = exo_suite.exo_env(law["env"])
    base = rehab.suite_base(hp.env)

    def table(policies, preset, pop):
        params = base.replace(realism=realism.Realism(exo=preset.replace(spread=0.2)).validate())
        rows = rehab.suite(policies, args.patients, seed=args.seed, population=pop, base=params, env=env,
                           families=bench.FAMILIES, builtins=(), n_oracle=0, envs={k: env for k in policies})
        return {(r["controller"], r["family"]): r for r in rows}

    print("| case | " + " | ".join(bench.FAMILIES) + " |  (median RMS after 2 s, rad / power > 5 Hz)")
    print("|---|" + "---:|" * len(bench.FAMILIES))
    line = lambda name, by, key: print(f"| {name} | " + " | ".join(
        f"{by[(key, f)]['rms_after_2s_median']:.4g} / {by[(key, f)]['power_above_5hz_median']:.3g}"
        for f in bench.FAMILIES) + " |", flush=True)
    for name, (preset, pop) in cases(EXO_PRESET, population).items():
        line(name, table({"pid": rehab.fixed(law["policy"])}, preset, pop), "pid")
    extra = coulomb_policies(law)
    by = table(extra, EXO_PRESET, population)
    for name in extra:
        line(f"exo preset, law {name}", by, name)
    print(f"wall {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
