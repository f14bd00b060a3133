"""``elbow-jax compare``: a run's policy (or the paper-config DQN, trained here) against classical control and the
exact optimum of its MDP; the tables and figures of :mod:`elbow_jax.evaluation.compare`.

Command line::

    elbow-jax compare [--run DIR] [--out DIR]      # table, tracking plot, robustness
    elbow-jax compare --grid-study                  # value-iteration grid refinement
    elbow-jax compare --paper-context               # the paper's 0.0021 rad² in context
    elbow-jax compare --run DIR --suite rehab       # the held-out rehabilitation suite (elbow-jax suite)
    elbow-jax compare --run DIR --suite exo [--margins]   # the same under the exo preset (elbow-jax suite --exo)
    elbow-jax compare [--run DIR] --suite patient     # muscle-driven patients (elbow_jax.cli.patient_suite)
    elbow-jax compare [--run DIR] --margins         # robustness margins (evaluation.margins): table + figure

Without ``--run`` the paper-config DQN (``DQNConfig()``, ``make_hparams``) is trained first. With ``--run DIR``
the policy (best parameters unless ``--which final``) and MDP of a run folder of any learner are loaded with
:func:`elbow_jax.agents.runs.load_run`. Bad input: one line on stderr, exit status 2.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from typing import Sequence

import jax

import elbow_jax.controllers as ctl
from elbow_jax.env import EnvParams
from elbow_jax.env.references import Constant
from elbow_jax.evaluation.compare import (ROBUST_COLUMNS, TABLE_COLUMNS, evaluate_policies, format_table, learner_gap,
                                          reference_policies, write_csv, write_text)






def train_dqn(episodes: int = 300, seed: int = 0, gamma: float = 0.99, log=print):
    """Train the paper-config DQN (``DQNConfig(n_episodes=episodes)``, ``make_hparams``); ``(Policy, EnvParams)``."""
    import elbow_jax.agents.dqn as dqn

    config = dqn.DQNConfig(n_episodes=episodes)
    hp = dqn.make_hparams(config, gamma=gamma)
    _, init, run = dqn.make_train(config)
    run = jax.jit(run, static_argnums=3)
    state = jax.jit(init)(jax.random.PRNGKey(seed), hp)
    done, chunk = 0, max(1, min(50, episodes))
    t0 = time.perf_counter()
    while done < episodes:
        k = min(chunk, episodes - done)
        state, hist = run(state, hp, done, k)
        done += k
        log(f"dqn: episode {done}/{episodes}  return {float(hist['episode_return'][-1]):.3f}  "
            f"mste {float(hist['mste'][-1]):.4f}  ({time.perf_counter() - t0:.0f} s)")
    return dqn.greedy_policy(state.q_params, config), hp.env


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise _Usage(message)


class _Usage(Exception):
    pass


def _positive_int(s):
    v = int(s)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {s}")
    return v


def _sizes(s):
    try:
        out = tuple(int(x) for x in s.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {s!r}") from None
    if not out or min(out) < 3:
        raise argparse.ArgumentTypeError(f"grid sizes must be >= 3, got {s!r}")
    return out


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="elbow-jax compare", description=__doc__.split("\n")[0])
    p.add_argument("--run", help="train.py run folder of any learner: its policy is the row named for the "
                   "learner (default: train the paper DQN)")
    p.add_argument("--which", choices=("best", "final"), default="best",
                   help="the run's best-evaluated or final parameters (default best)")
    p.add_argument("--suite", choices=("rehab", "exo", "patient"), help="run the held-out rehabilitation suite on "
                   "--run instead (elbow-jax suite; exo: under the exoskeleton preset, elbow-jax suite --exo, with "
                   "--margins the margins too; patient: muscle-driven patients, elbow_jax.cli.patient_suite)")
    p.add_argument("--out", default="runs/compare", help="output folder (default runs/compare)")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of DQN training and the patient draw")
    p.add_argument("--episodes", type=_positive_int, default=300, help="DQN training episodes without --run")
    p.add_argument("--gamma", type=float, default=None,
                   help="discount of the MDP (default: the run's γ with --run, else 0.99)")
    p.add_argument("--grid", type=_positive_int, default=201, help="value-iteration points per axis")
    p.add_argument("--patients", type=_positive_int, default=1000, help="patients in the robustness study")
    p.add_argument("--spread", type=float, default=0.3, help="relative half-width of I, b, m, l (0.3 = ±30%%)")
    p.add_argument("--disturbance", type=float, default=1.0, help="disturbance amplitude, N·m")
    p.add_argument("--disturbance-time", type=float, default=3.0, help="disturbance onset, s")
    p.add_argument("--disturbance-kind", choices=("step", "sine"), default="step")
    p.add_argument("--continuous", action="store_true", help="classical controllers not quantized to the levels")
    p.add_argument("--no-dqn", action="store_true", help="reference controllers only (no dqn row)")
    p.add_argument("--quick", action="store_true", help="tiny sizes for a smoke test")
    p.add_argument("--grid-study", nargs="?", const=(51, 101, 201, 401), type=_sizes, metavar="SIZES",
                   help="run the value-iteration grid refinement study instead")
    p.add_argument("--paper-context", action="store_true", help="run the paper-context analysis instead")
    p.add_argument("--margins", action="store_true", help="robustness margins instead (extra delay and lag, "
                   "±inertia and ±mass error) of --run and the classical rows, on --margin-episodes per family")
    p.add_argument("--margin-episodes", type=_positive_int, default=64,
                   help="held-out episodes per task family of --margins (default 64)")
    return p


def _check(args):
    if args.gamma is not None and not 0 < args.gamma < 1:
        raise _Usage(f"--gamma must be in (0, 1), got {args.gamma}")
    if args.grid < 3:
        raise _Usage(f"--grid must be >= 3, got {args.grid}")
    if not 0 <= args.spread < 1:
        raise _Usage(f"--spread must be in [0, 1), got {args.spread}")
    if not (math.isfinite(args.disturbance) and math.isfinite(args.disturbance_time)):
        raise _Usage("--disturbance and --disturbance-time must be finite")
    if args.run is not None and not os.path.isdir(args.run):
        raise _Usage(f"--run {args.run!r} is not a directory")
    if args.run is not None and args.no_dqn:
        raise _Usage("--run and --no-dqn contradict each other")
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        raise _Usage(f"--out {args.out!r} exists and is not a directory")


def _load_learner(args, log):
    """``(row name, policy, env params, discrete)``: the run folder's learner, or a freshly trained DQN."""
    if args.no_dqn:
        return None, None, EnvParams(), True
    if args.run is not None:
        import elbow_jax.agents.runs as runs

        try:
            run = runs.load_run(args.run, args.which)
            policy = run.agent.policy_from_saved(run.params, run.config)
        except (OSError, ValueError, KeyError) as err:
            raise _Usage(f"cannot load a policy from {args.run!r}: {err}") from None
        if args.gamma is None:
            args.gamma = float(run.hparams.gamma)
        discrete = getattr(run.agent.module, "is_discrete", lambda c: run.agent.DISCRETE)(run.config)
        log(f"{run.agent.name}: {run.which} parameters of {args.run}")
        from elbow_jax.agents.common import rollout_env

        args.learner_env = rollout_env(run.config)
        return run.agent.name, policy, run.hparams.env, bool(discrete)
    policy, params = train_dqn(2 if args.quick and args.episodes == 300 else args.episodes, args.seed, args.gamma, log)
    return "dqn", policy, params, True


def main(argv: Sequence[str] | None = None) -> int:
    log = lambda s: print(s, flush=True)
    try:
        args = build_parser().parse_args(argv)
        _check(args)
        if args.run is None and args.gamma is None:
            args.gamma = 0.99
        grid = ctl.Grid(n_theta=31 if args.quick else args.grid, n_theta_dot=31 if args.quick else args.grid)
        if args.suite == "patient":
            import elbow_jax.cli.patient_suite as patient_cli

            return patient_cli.main((["--run", args.run, "--which", args.which] if args.run else [])
                                    + ["--out", args.out, "--patients", str(args.patients)]
                                    + (["--quick"] if args.quick else []))
        if args.suite is not None:
            if args.run is None:
                raise _Usage("--suite needs --run DIR (the learned policy to test)")
            import elbow_jax.cli.suite as suite_cli

            rehab_argv = ["--run", args.run, "--out", args.out, "--patients", str(args.patients)]
            if args.suite == "exo":
                rehab_argv += ["--exo"] + (["--margins", "--margin-episodes", str(args.margin_episodes)]
                                           if args.margins else [])
            return suite_cli.main(rehab_argv + (["--which", args.which] if args.which != "best" else []))
        if args.margins:
            return _margins(args, log)
        if args.grid_study is not None or args.paper_context:
            from elbow_jax.evaluation.studies import grid_study, paper_context

            os.makedirs(args.out, exist_ok=True)
            params = EnvParams()
            if args.grid_study is not None:
                sizes = (21, 41) if args.quick else args.grid_study
                rows = grid_study(params, sizes, args.gamma)
                _emit(rows, args.out, "grid_study", None, "points_per_axis", log)
            if args.paper_context:
                try:
                    import scipy.optimize  # noqa: F401  (mste_floor's L-BFGS-B)
                except ImportError:
                    raise _Usage("--paper-context needs scipy (pip install scipy)") from None
                rows = paper_context(params, args.gamma, grid, args.quick, log)
                _emit(rows, args.out, "paper_context", (("setting", "setting"), ("value_rad2", "MSTE (rad²)"),
                                                       ("note", "note")), "condition", log)
            return 0
        name, learned, params, discrete = _load_learner(args, log)
        if not isinstance(params.reference, Constant):
            log("note: the reference is not constant, so the exact optimum (value iteration) is left out")
        os.makedirs(args.out, exist_ok=True)
        policies = ({} if learned is None else {name: learned})
        policies.update(reference_policies(params, args.gamma, grid, quantize=discrete and not args.continuous,
                                           trajopt=not discrete))
        if not discrete and learned is not None:  # the DQN beside a continuous learner, on its own levels
            policies = {name: learned, **{k: v for k, v in policies.items() if k != name}}
        results = evaluate_policies(policies, params, jax.random.PRNGKey(args.seed), args.gamma,
                                    envs={name: getattr(args, "learner_env", None)})
        rows = [{"controller": k, **m} for k, (_, m) in results.items()]
        gap = learner_gap(results, name, None if discrete else "trajopt")
        _emit(rows, args.out, "comparison", TABLE_COLUMNS, "controller", log, footer=gap)
        import elbow_jax.evaluation.plots.comparison as plots

        plots.tracking({k: t for k, (t, _) in results.items()}, os.path.join(args.out, "tracking.png"))
        from elbow_jax.evaluation.studies import Disturbance, robustness

        dist = Disturbance(args.disturbance, args.disturbance_time, args.disturbance_kind)
        n_pat = min(args.patients, 32) if args.quick else args.patients
        rrows, samples = robustness(policies, params, jax.random.PRNGKey(args.seed + 1), n_pat, args.spread,
                                    dist, args.gamma)
        _emit(rrows, args.out, "robustness", ROBUST_COLUMNS, "controller", log)
        plots.robustness_box({k: v for k, v in samples.items() if k != "nominal + disturbance"},
                             os.path.join(args.out, "robustness.png"),
                             f"{n_pat} patients (I, b, m, l ±{100 * args.spread:.0f}%); "
                             f"disturbance {args.disturbance:g} N·m {args.disturbance_kind} at {args.disturbance_time:g} s")
        log(f"wrote {args.out}/comparison.csv, robustness.csv, tracking.png, robustness.png")
        return 0
    except (_Usage, ValueError) as err:  # ValueError: an invalid MDP, e.g. from a run folder
        print(f"compare: error: {err}", file=sys.stderr)
        return 2


def _margins(args, log) -> int:
    """``--margins``: :func:`elbow_jax.evaluation.margins.margins` of the run's policy (if any) and the suite's
    classical rows on the run's MDP; ``margins.csv``, ``margins.md``, ``margins.png`` in ``--out``."""
    from elbow_jax.env import ElbowEnv
    import elbow_jax.evaluation.margins as margins
    import elbow_jax.evaluation.rehab as rehab
    import elbow_jax.evaluation.plots.margins as margin_plots

    policies, base, env = {}, EnvParams(), None
    if args.run is not None:
        name, learned, params, _ = _load_learner(args, log)
        base, env = rehab.suite_base(params), args.learner_env
        policies[name] = rehab.fixed(learned)
    classical = rehab.builtin_factories(base.physics)
    policies.update({k: classical[k] for k in ("pid", "computed_torque", "lqr_ff")})
    n = min(args.margin_episodes, 4) if args.quick else args.margin_episodes
    grids = {"delay_steps": (0, 2, 5), "lag_s": (0.0, 0.05), "inertia_pct+": (0.0, 50.0), "inertia_pct-": (0.0, 50.0),
             "mass_pct+": (0.0, 50.0), "mass_pct-": (0.0, 50.0)} if args.quick else None
    os.makedirs(args.out, exist_ok=True)
    rows = margins.margins(policies, base=base, env=env if env is not None else ElbowEnv(base.max_actions),
                           n_per_family=n, grids=grids, log=log)
    table = margins.format_table(rows)
    flat = [{k: (";".join(map(str, v)) if isinstance(v, list) else v) for k, v in r.items()} for r in rows]
    write_csv(flat, os.path.join(args.out, "margins.csv"))
    write_text(table, os.path.join(args.out, "margins.md"))
    margin_plots.write(rows, os.path.join(args.out, "margins.png"))
    log(table)
    log(f"wrote {args.out}/margins.csv, margins.md, margins.png")
    return 0


def _emit(rows, out, stem, columns, first, log, footer=""):
    columns = columns or tuple((k, k) for k in rows[0] if k != first)
    table = format_table(rows, columns, first) + (f"\n\n{footer}" if footer else "")
    write_csv(rows, os.path.join(out, f"{stem}.csv"))
    write_text(table, os.path.join(out, f"{stem}.md"))
    log(table)


if __name__ == "__main__":
    sys.exit(main())
