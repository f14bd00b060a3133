"""``elbow-jax suite``: the held-out rehabilitation suite (:mod:`elbow_jax.evaluation.rehab`) on a run folder's policy
beside the tuned and paper-tuned classical controllers; the run's env (observation options) comes with it. With
``--exo`` the suite runs under the exoskeleton preset on held-out devices and patients
(:mod:`elbow_jax.evaluation.exo_suite`, seed 911_2031), every row through the same sensor and actuator.

Command line::

    elbow-jax suite [--run DIR] [--patients N] [--population 0.3|anthro|...] [--which best|final] [--out DIR]
                    [--exo [on|off]] [--exo-spread S] [--tuned DIR,DIR | --tuned-iters N | --no-tuned]
                    [--margins] [--margin-episodes N] [--families steps,paper]

Tuned rows (``pid_tuned``, ``ct_integral_tuned``, ``impedance_tuned``, :mod:`elbow_jax.cli.tuned_rows`): tuned
here for ``--tuned-iters`` iterations (default 200) on the run's training distribution (without ``--run``: the
``mixed`` task on ``--population``, under the device with ``--exo``), or loaded from ``--tuned`` run folders.
``--exo-spread`` default: the run's own device spread when it trained with ``--exo``, else 0.2.

Bad input: one line on stderr, exit status 2.
"""

from __future__ import annotations

import argparse
import sys

import elbow_jax.agents.runs as runs
from elbow_jax.agents.common import rollout_env
import elbow_jax.cli.task_flags as task_flags
import elbow_jax.cli.tuned_rows as tuned_rows
from elbow_jax.env import ElbowEnv, EnvParams
import elbow_jax.evaluation.exo_suite as exo_suite
from elbow_jax.evaluation.rehab import (SUITE_FAMILIES, SUITE_SEED, fixed, suite, suite_base,
                                        write_outputs)


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise ValueError(message)


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="elbow-jax suite", description=__doc__.splitlines()[0])
    ap.add_argument("--run", default=None, help="a trained run folder (its best policy is the 'learned' row)")
    ap.add_argument("--patients", default="1000", help="episodes per family [1000]")
    ap.add_argument("--population", default="0.3", help="patients: SPREAD, lognormal:SIGMA, anthro[...] [0.3]")
    ap.add_argument("--oracle", default="32", help="episodes per family for the trajopt oracle (0: none) [32]")
    ap.add_argument("--quantize", action="store_true", help="classical controllers on the run's torque levels")
    ap.add_argument("--which", choices=("best", "final"), default="best", help="the run's parameters [best]")
    ap.add_argument("--out", default=None, help="output folder [runs/rehab, runs/exo_suite with --exo]")
    ap.add_argument("--exo", nargs="?", const="on", default="off", help="the exoskeleton preset (on/off) [off]")
    ap.add_argument("--exo-spread", default=None, help="with --exo: device values drawn within ±S, 0 <= S < 1")
    ap.add_argument("--tuned", default=None, help="comma-separated tuned-law run folders (instead of tuning here)")
    ap.add_argument("--tuned-iters", default=str(tuned_rows.DEFAULT_ITERATIONS),
                    help=f"iterations of each tuned law tuned here [{tuned_rows.DEFAULT_ITERATIONS}]")
    ap.add_argument("--no-tuned", action="store_true", help="no tuned classical rows")
    ap.add_argument("--margins", action="store_true", help="with --exo: the robustness margins table too")
    ap.add_argument("--margin-episodes", default="16", help="held-out episodes per family of --margins [16]")
    ap.add_argument("--families", default=",".join(SUITE_FAMILIES), help="comma-separated task families [all]")
    return ap


def _int(flag: str, text: str, low: int) -> int:
    try:
        v = int(text)
    except ValueError:
        v = low - 1
    if v < low:
        raise ValueError(f"{flag} must be an integer >= {low}, got {text!r}")
    return v


def main(argv=None) -> int:
    """``elbow-jax suite``: one line on stderr and exit 2 on bad input."""
    try:
        args = build_parser().parse_args(argv)
        n, n_oracle = _int("--patients", args.patients, 1), _int("--oracle", args.oracle, 0)
        iters, n_margin = _int("--tuned-iters", args.tuned_iters, 1), _int("--margin-episodes", args.margin_episodes, 1)
        families = tuple(f for f in args.families.split(",") if f)
        if not families or set(families) - set(SUITE_FAMILIES):
            raise ValueError(f"--families must be among {','.join(SUITE_FAMILIES)}, got {args.families!r}")
        exo_on = task_flags._switch("--exo", args.exo)
        if args.exo_spread is not None and not exo_on:
            raise ValueError("--exo-spread needs --exo")
        if args.margins and not exo_on:
            raise ValueError("--margins needs --exo here (elbow-jax compare --margins for the ideal loop)")
        if args.tuned is not None and args.no_tuned:
            raise ValueError("--tuned and --no-tuned contradict each other")
        population = task_flags.env_options_from_flags(patients=args.population)[1].get("population")
        if population is None:
            raise ValueError("--population must describe a population (0 is the nominal patient only)")
        policies, envs, base, env = {}, {}, EnvParams(), ElbowEnv()
        train_params, delay = None, 0
        if args.run is not None:
            policies, base, env = _load_run(args.run, args.which)
            envs = {k: env for k in policies}
            train_params, delay = tuned_rows.run_training(args.run, args.which)
        spread = _spread(args.exo_spread, base) if exo_on else 0.0
        if train_params is None:  # no run: the suites' own movements and patients (under the device with --exo)
            _, changes = task_flags.env_options_from_flags(task="mixed", patients=args.population,
                                                           exo="on" if exo_on else "off", exo_spread=spread)
            train_params, delay = EnvParams().replace(**changes), (1 if exo_on else 0)
        if args.tuned is not None:
            extra, extra_envs = tuned_rows.loaded_rows([d for d in args.tuned.split(",") if d], args.which)
        elif not args.no_tuned:
            extra, extra_envs, _ = tuned_rows.trained_rows(train_params, delay, iters, log=print)
        else:
            extra, extra_envs = {}, {}
    except (ValueError, OSError, KeyError) as err:
        print(f"rehab: {err}", file=sys.stderr)
        return 2
    policies.update(extra)
    envs.update(extra_envs)
    details: dict = {}
    if exo_on:
        rows, margin_rows = exo_suite.run(policies, envs, n, spread, base=base, env=env, population=population,
                                          families=families, n_oracle=n_oracle,
                                          margin_episodes=n_margin if args.margins else 0, log=print,
                                          details=details)
        meta = (f"Held-out rehabilitation suite under the exo preset (device spread ±{spread:g}): {n} episodes per "
                f"family, devices, patients and movements from seed {exo_suite.EXO_SUITE_SEED}; population "
                f"{args.population!r}; oracle on {min(n_oracle, n)} episodes per family.")
    else:
        rows, margin_rows = suite(policies, n, population=population, base=base, env=env, n_oracle=n_oracle,
                                  quantize=args.quantize, log=print, details=details, envs=envs,
                                  families=families), []
        meta = (f"Held-out rehabilitation suite: {n} episodes per family (seed {SUITE_SEED}), population "
                f"{args.population!r}; oracle on {min(n_oracle, n)} episodes per family.")
    out = args.out or ("runs/exo_suite" if exo_on else "runs/rehab")
    paths = write_outputs(out, rows, details, meta)
    report = exo_suite.format_report(rows, margin_rows)
    if margin_rows:
        import elbow_jax.io as io

        paths["margins"] = io.write_text_atomic(f"{out}/margins.md", _margins_md(margin_rows))
    print(report)
    print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0


def _margins_md(margin_rows) -> str:
    import elbow_jax.evaluation.margins as margins

    return margins.format_table(margin_rows)


def _spread(text, base: EnvParams) -> float:
    """``--exo-spread`` (default: the run's own device spread, else :data:`exo_suite.DEFAULT_SPREAD`)."""
    if text is None:
        exo = getattr(base.realism, "exo", None) if base.realism is not None else None
        return float(exo.spread) if exo is not None else exo_suite.DEFAULT_SPREAD
    try:
        v = float(text)
    except ValueError:
        v = -1.0
    if not 0 <= v < 1:
        raise ValueError(f"--exo-spread must be in [0, 1), got {text!r}")
    return v


def _load_run(run_dir, which: str = "best"):
    """``({name: factory}, base EnvParams, env)`` of a run folder (``ValueError`` if unusable).

    The env carries the run's observation options (``Config.env_options``), so a policy trained
    on ``--obs rates`` or with a delay sees what it was trained on.
    """
    run = runs.load_run(run_dir, which)
    if run.config.env != "elbow":
        raise ValueError(f"the rehabilitation suite is for the elbow; {run_dir} was trained on {run.config.env!r}")
    policy = run.agent.policy_from_saved(run.params, run.config)
    return {run.agent.name: fixed(policy)}, suite_base(run.hparams.env), rollout_env(run.config)


if __name__ == "__main__":
    sys.exit(main())
