"""``elbow-jax compare --suite patient``: the held-out patient suite (:mod:`elbow_jax.evaluation.patient_suite`).

Rows: the impedance, PID and assist-as-needed baselines (:mod:`elbow_jax.controllers.assist`) at their default
gains, the same tuned by gradient through the patients on the training distribution (``--tune-iters`` > 0:
``*_tuned``, on the ``--tune-reward`` option), a run folder's learned policy (``--run DIR``, trained with ``--env patient``), or, without
``--run``, APG trained here for ``--train-iters`` iterations (0: none).

Command line::

    elbow-jax compare --suite patient [--run DIR] [--patients N] [--out DIR] [--quick]
    python -m elbow_jax.cli.patient_suite [--run DIR] [--patients N] [--horizon T] [--tune-iters N]
                                          [--tune-reward tracking|interaction|assist] [--train-iters N]
                                          [--out DIR] [--quick]

``--patients``: held-out episodes in all (spread evenly over the 24 cells, at least one each). ``--quick``: tiny
sizes. Bad input: one line on stderr, exit status 2.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import jax


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise ValueError(message)


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="elbow-jax compare --suite patient", description=__doc__.splitlines()[0])
    ap.add_argument("--run", default=None, help="a run folder trained on the patient env (its learned row)")
    ap.add_argument("--which", choices=("best", "final"), default="best")
    ap.add_argument("--patients", type=int, default=480, help="held-out episodes in all [480]")
    ap.add_argument("--horizon", type=int, default=200, help="steps per episode (10 ms each) [200]")
    ap.add_argument("--tune-iters", type=int, default=30, help="gradient iterations per tuned baseline (0: none)")
    ap.add_argument("--tune-reward", default="tracking", help="the reward the tuned rows and APG optimize: "
                    "tracking, interaction or assist (assist-as-needed) [tracking]")
    ap.add_argument("--train-iters", type=int, default=150, help="APG iterations without --run (0: none)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the tuning and the training (never the suite's)")
    ap.add_argument("--out", default="runs/patient_suite")
    ap.add_argument("--quick", action="store_true", help="tiny sizes for a smoke test")
    return ap


def _check(args):
    for name in ("patients", "horizon"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name} must be a positive integer, got {getattr(args, name)}")
    for name in ("tune_iters", "train_iters"):
        if getattr(args, name) < 0:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    from elbow_jax.env.human_exo import REWARDS

    if args.tune_reward not in REWARDS:
        raise ValueError(f"--tune-reward must be one of {', '.join(REWARDS)}, got {args.tune_reward!r}")
    if args.run is not None and not os.path.isdir(args.run):
        raise ValueError(f"--run {args.run!r} is not a directory")
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        raise ValueError(f"--out {args.out!r} exists and is not a directory")
    if args.quick:
        args.patients, args.horizon = min(args.patients, 24), min(args.horizon, 60)
        args.tune_iters, args.train_iters = min(args.tune_iters, 2), min(args.train_iters, 4)


def _learned(args, base, log):
    """``{name: policy}`` of ``--run`` or of APG trained here."""
    from elbow_jax import agents
    from elbow_jax.env.human_exo import reward_weights

    if args.run is not None:
        import elbow_jax.agents.runs as runs

        try:
            run = runs.load_run(args.run, args.which)
        except (OSError, ValueError, KeyError) as err:
            raise ValueError(f"cannot load a policy from {args.run!r}: {err}") from None
        if getattr(run.config, "env", None) != "patient":
            raise ValueError(f"--run {args.run!r} was trained on env {getattr(run.config, 'env', '?')!r}, "
                             "not 'patient' (a learner's Config with env='patient')")
        return {run.agent.name: run.agent.policy_from_saved(run.params, run.config)}
    if args.train_iters == 0:
        return {}
    learner = agents.get("apg")
    config = learner.config(env="patient", hidden=(32, 32), n_envs=8, unroll_steps=20, n_episodes=args.train_iters,
                            steps_per_episode=args.horizon, eval_every=max(1, args.train_iters // 5), eval_episodes=8)
    hp = learner.make_hparams(config, lr=3e-3, torque_max=float(base.torque_max), **reward_weights(args.tune_reward))
    t0 = time.perf_counter()
    state, hist = jax.jit(learner.make_train(config)[0])(jax.random.PRNGKey(args.seed), hp)
    log(f"apg: {args.train_iters} iterations in {time.perf_counter() - t0:.1f} s (compile included), "
        f"last train MSTE {float(hist['mste'][-1]):.4g} rad²")
    return {"apg": learner.policy(state, config)}


def env_fields(resolved: dict) -> dict:
    """``train --env patient``'s flags (``patient_mas``, ``patient_strength``, ``patient_intent``, ``reward``,
    ``reward_band``) as :class:`~elbow_jax.env.human_exo.HumanExoParams` fields: the reward preset's weights
    and the training population."""
    from elbow_jax.env.human_exo import PatientDistribution, reward_weights
    import elbow_jax.evaluation.patient_suite as ps

    mas = resolved.get("patient_mas", (0.0, 3.0))
    strength = resolved.get("patient_strength", (0.5, 1.0))
    gain, offset = ps.INTENTS[resolved.get("patient_intent", "passive")]
    population = PatientDistribution(mas_low=float(mas[0]), mas_high=float(mas[1]), strength_low=float(strength[0]),
                                     strength_high=float(strength[1]), intent_low=gain, intent_high=gain,
                                     intent_offset_low_rad=offset, intent_offset_high_rad=offset)
    return {**reward_weights(resolved.get("reward", "tracking"), float(resolved.get("reward_band", 0.05))),
            "population": population}


TRAIN_EVAL_EPISODES = 32  # held-out episodes of the run's own distribution scored at the end of train --env patient


def evaluate_run(policies: dict, env_params, seed: int = 0) -> dict:
    """``{which: metrics}`` of each policy over :data:`TRAIN_EVAL_EPISODES` episodes of the training distribution
    ``env_params`` (keys from the patient suite's seed + ``seed``, never training's): the means of
    :func:`~elbow_jax.evaluation.patient_suite.episode_metrics`, and ``mste`` (mean e², rad²) and
    ``episode_return``."""
    import jax.numpy as jnp

    from elbow_jax.controllers import assist
    from elbow_jax.env.human_exo import HumanExoEnv
    import elbow_jax.evaluation.patient_suite as ps

    env = HumanExoEnv(continuous=True)
    keys = jax.random.split(jax.random.PRNGKey(ps.PATIENT_SUITE_SEED + 7 + seed), TRAIN_EVAL_EPISODES)
    n_steps = int(env_params.max_steps_in_episode)

    def one(policy, key):
        rewards, infos = assist.episode(env, policy, env_params, key, n_steps)
        return {**ps.episode_metrics(infos, env_params.dt), "mste": jnp.mean(infos["error"] ** 2),
                "episode_return": jnp.sum(rewards)}

    out = {}
    for which, policy in policies.items():
        m = jax.jit(jax.vmap(lambda k, p=policy: one(p, k)))(keys)
        out[which] = {k: float(jnp.mean(v)) for k, v in m.items()}
    return out


def run_summary(out, m: dict, learner: str) -> str:
    """The lines ``train --env patient`` prints: where the run is, the best policy's metrics, the timings."""
    return "\n".join([
        f"run folder: {out}",
        f"{learner} greedy policy on {TRAIN_EVAL_EPISODES} patients of the training distribution (best evaluated, "
        f"episode {m.get('best_episode')}): tracking RMS {m['tracking_rms_rad']:.4f} rad, peak |τ_int| "
        f"{m['peak_interaction_nm']:.3g} N·m, device work {m['device_work_j']:.3g} J, patient's share "
        f"{m['patient_share']:.2f}, in band (<= 0.05 rad) {100 * m['in_band']:.0f} %",
        f"time: compile {m['compile_time_s']:.1f} s, train {m['train_time_s']:.1f} s",
    ])


def print_suite(out, name: str, policy, env_params, n_per_cell: int = 2) -> None:
    """The held-out patient suite (``n_per_cell`` episodes per cell) of the run's policy beside the baselines at
    their default gains, into ``out/comparison.md``; tuned rows: ``elbow-jax compare --suite patient --run``."""
    from elbow_jax.controllers import assist
    import elbow_jax.evaluation.patient_suite as ps
    import elbow_jax.io as io

    t0 = time.perf_counter()
    policies = {name: policy, **{law: assist.make(law) for law in assist.LAWS}}
    rows, _ = ps.run(policies, env_params, n_per_cell)
    table = ps.format_table(ps.summary(rows))
    io.write_text_atomic(os.path.join(out, "comparison.md"), table + "\n")
    print(f"\nheld-out patient suite, {n_per_cell} episodes per cell ({time.perf_counter() - t0:.1f} s; also in "
          f"{os.path.join(out, 'comparison.md')}; tuned baselines: elbow-jax compare --suite patient --run {out}):")
    print(table)


def main(argv=None) -> int:
    log = lambda s: print(s, flush=True)  # noqa: E731
    try:
        args = build_parser().parse_args(argv)
        _check(args)
    except ValueError as err:
        print(f"elbow-jax compare --suite patient: {err}", file=sys.stderr)
        return 2
    from elbow_jax.controllers import assist
    from elbow_jax.env.human_exo import HumanExoParams, reward_weights
    import elbow_jax.evaluation.patient_suite as ps

    base = HumanExoParams(max_steps_in_episode=args.horizon).validate()
    objective = base.replace(**reward_weights(args.tune_reward))
    try:  # a run folder first: a bad one fails before any tuning
        learned = _learned(args, base, log) if args.run is not None else {}
    except ValueError as err:
        print(f"elbow-jax compare --suite patient: {err}", file=sys.stderr)
        return 2
    policies = {law: assist.make(law) for law in assist.LAWS}
    for law in assist.LAWS if args.tune_iters else ():
        t0 = time.perf_counter()
        gains, costs = jax.jit(lambda k, law=law: assist.tune(law, objective, k, args.tune_iters, n_episodes=8))(
            jax.random.PRNGKey(args.seed + 1))
        log(f"{law}_tuned: cost {float(costs[0]):.4g} -> {float(costs[-1]):.4g} in {time.perf_counter() - t0:.1f} s; "
            + ", ".join(f"{k} {float(v):.4g}" for k, v in vars(gains).items()))
        policies[f"{law}_tuned"] = assist.make(law, gains)
    policies.update(learned if args.run is not None else _learned(args, base, log))
    n_per_cell = max(1, args.patients // len(ps.cells()))
    t0 = time.perf_counter()
    rows, episodes = ps.run(policies, base, n_per_cell)
    traces = ps.example({k: v for k, v in policies.items() if not k.endswith("_tuned")}, base)
    meta = (f"{n_per_cell} held-out episodes per cell x {len(ps.cells())} cells, {args.horizon} steps of "
            f"{float(base.dt) * 1e3:g} ms; seed {ps.PATIENT_SUITE_SEED}; suite wall {time.perf_counter() - t0:.0f} s "
            f"(load average {os.getloadavg()[0]:.1f}); in_band: the fraction of episodes with max |θ − θ_d| <= "
            f"{ps.IN_BAND_RAD:g} rad over the whole episode")
    paths = ps.write_outputs(args.out, rows, episodes, traces, float(base.dt), meta)
    log(ps.format_table(ps.summary(rows)))
    log(f"in_band: the fraction of episodes with max |θ − θ_d| <= {ps.IN_BAND_RAD:g} rad over the whole episode")
    log("wrote " + ", ".join(paths.values()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
