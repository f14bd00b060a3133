"""``elbow-jax suite``: the held-out rehabilitation suite (:mod:`elbow_jax.evaluation.rehab`) on a run folder's policy
beside the classical controllers; the run's env (observation options) comes with it.

Command line::

    elbow-jax suite [--run DIR] [--patients N] [--population 0.3|anthro|...] [--which best|final] [--out DIR]

Bad input: one line on stderr, exit status 2.
"""

from __future__ import annotations

import argparse
import sys

from elbow_jax.agents import runs
from elbow_jax.agents.common import rollout_env
from elbow_jax.cli import task_flags
from elbow_jax.env import ElbowEnv, EnvParams
from elbow_jax.evaluation.rehab import SUITE_SEED, fixed, format_table, suite, suite_base, write_outputs


def main(argv=None) -> int:
    """``elbow-jax suite``: one line on stderr and exit 2 on bad input."""
    ap = argparse.ArgumentParser(prog="elbow-jax suite", description=__doc__.splitlines()[0])
    ap.add_argument("--run", default=None, help="a trained run folder (its best policy is the 'learned' row)")
    ap.add_argument("--patients", default="1000", help="episodes per family [1000]")
    ap.add_argument("--population", default="0.3", help="patients: SPREAD, lognormal:SIGMA, anthro[...] [0.3]")
    ap.add_argument("--oracle", default="32", help="episodes per family for the trajopt oracle (0: none) [32]")
    ap.add_argument("--quantize", action="store_true", help="classical controllers on the run's torque levels")
    ap.add_argument("--which", choices=("best", "final"), default="best", help="the run's parameters [best]")
    ap.add_argument("--out", default="runs/rehab", help="output folder [runs/rehab]")
    args = ap.parse_args(argv)
    try:
        n = int(args.patients)
        n_oracle = int(args.oracle)
        if n < 1 or n_oracle < 0:
            raise ValueError
    except ValueError:
        print(f"rehab: --patients must be an integer >= 1 and --oracle >= 0, got {args.patients!r}, "
              f"{args.oracle!r}", file=sys.stderr)
        return 2
    try:
        population = task_flags.env_options_from_flags(patients=args.population)[1].get("population")
        if population is None:
            raise ValueError("--population must describe a population (0 is the nominal patient only)")
        policies, base, env = {}, EnvParams(), ElbowEnv()
        if args.run is not None:
            policies, base, env = _load_run(args.run, args.which)
    except ValueError as err:
        print(f"rehab: {err}", file=sys.stderr)
        return 2
    details: dict = {}
    rows = suite(policies, n, population=population, base=base, env=env, n_oracle=n_oracle,
                 quantize=args.quantize, log=print, details=details)
    meta = (f"Held-out rehabilitation suite: {n} episodes per family (seed {SUITE_SEED}), population "
            f"{args.population!r}; oracle on {min(n_oracle, n)} episodes per family.")
    paths = write_outputs(args.out, rows, details, meta)
    print(format_table(rows))
    print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0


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
