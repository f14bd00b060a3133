"""``elbow-jax export``: a run folder's policy to NumPy, ONNX or C (:mod:`elbow_jax.deploy.export`), verified.

Command line (reads a run folder through :func:`elbow_jax.agents.runs.load_run` and the learner's ``deploy_spec``)::

    elbow-jax export RUN_DIR --format numpy|onnx|c [--which best|final] --out DIR [--verify N]
        [--no-safety | --theta-range LO:HI --theta-dot-max RAD_S --torque-rate-max NM_S --watchdog-repeats N --no-latch]

A 1-DOF spec gets the safety envelope (:mod:`elbow_jax.deploy.safety`): its defaults with the run's dt, joint limits
and I/b (:func:`elbow_jax.deploy.safety.from_metadata`), then the flags; ``--no-safety`` exports the bare policy.
Bad input is one line on stderr and exit status 2; a failed verification is exit status 1.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import elbow_jax.io as io
import elbow_jax.agents.runs as runs
import elbow_jax.deploy.runtime as deploy
import elbow_jax.deploy.safety as safety
from elbow_jax.deploy.c import find_c_compiler
from elbow_jax.deploy.export import FORMATS, export


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message}\n")


def _fail(msg: str) -> int:
    print(f"error: {msg}", file=sys.stderr)
    return 2


def run_spec(run_dir, which: str = "best") -> dict:
    """The validated spec of a run folder (``elbow_jax.agents.runs.load_run`` and the learner's ``deploy_spec``); ``ValueError``."""
    try:
        run = runs.load_run(run_dir, which=which)
    except (OSError, KeyError, TypeError) as exc:
        raise ValueError(f"cannot load the run in {str(run_dir)!r}: {exc}") from None
    if getattr(run, "params", None) is None:
        raise ValueError(f"the run in {str(run_dir)!r} has no {which} params")
    which = getattr(run, "which", which)  # load_run may fall back to the final params of an old run
    make = getattr(run.agent, "deploy_spec", None)
    if make is None:
        raise ValueError(f"learner {getattr(run.agent, '__name__', run.agent)!r} has no deploy_spec")
    spec = dict(make(run.params, run.config, run.hparams))
    meta = dict(spec.get("metadata") or {})
    meta.setdefault("fingerprint", getattr(run, "fingerprint", None))
    meta.setdefault("which", which)
    meta.setdefault("run_dir", str(Path(run_dir).resolve()))
    meta.setdefault("exported_with", io.package_versions())
    spec["metadata"] = meta
    return deploy.validate_spec(spec)


def _theta_range(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LO:HI in rad, got {text!r}") from None
    return lo, hi


def with_safety(spec: dict, args) -> dict:
    """``spec`` with the envelope the flags ask for (none for ``--no-safety``, or for a multi-joint spec without
    envelope flags); ``ValueError`` for a bad combination."""
    flags = {"theta_dot_max_rad_s": args.theta_dot_max, "torque_rate_max_Nm_s": args.torque_rate_max,
             "watchdog_repeats": args.watchdog_repeats, "latch": False if args.no_latch else None}
    if args.theta_range is not None:
        flags["theta_min_rad"], flags["theta_max_rad"] = args.theta_range
    given = {k: v for k, v in flags.items() if v is not None}
    if args.no_safety:
        if given:
            raise ValueError(f"--no-safety with envelope flags ({', '.join(sorted(given))})")
        return dict(spec, safety=None)
    if spec["action_dim"] != 1 and not given:
        return dict(spec, safety=None)  # the envelope is 1-DOF; a multi-joint spec goes out bare
    return deploy.validate_spec(dict(spec, safety=safety.from_metadata(spec["metadata"]) | given))


def main(argv=None) -> int:
    p = _Parser(prog="elbow-jax export", description="Export a trained policy: numpy (.npz), onnx, or C99.")
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run folder (train.py, sweep.py)")
    p.add_argument("--format", required=True, choices=FORMATS, help="numpy: .npz for elbow_jax.deploy.runtime; onnx; c: .c + .h")
    p.add_argument("--which", default="best", choices=("best", "final"), help="which params of the run [best]")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created)")
    p.add_argument("--name", default="elbow_policy", help="file stem and C symbol prefix [elbow_policy]")
    p.add_argument("--verify", type=int, default=100_000, metavar="N",
                   help="compare with the JAX policy on N random observations, 0 to skip [100000]")
    g = p.add_argument_group("safety envelope (elbow_jax.deploy.safety; defaults from the run)")
    g.add_argument("--no-safety", action="store_true", help="export the bare policy, no envelope")
    g.add_argument("--theta-range", type=_theta_range, metavar="LO:HI", help="range of motion, rad [the env's joint limits]")
    g.add_argument("--theta-dot-max", type=float, metavar="RAD_S", help="velocity fault above this, rad/s [2π]")
    g.add_argument("--torque-rate-max", type=float, metavar="NM_S", help="torque-rate limit, N·m/s [100]")
    g.add_argument("--watchdog-repeats", type=int, metavar="N", help="fault on the N-th repeated observation, 0: off [10]")
    g.add_argument("--no-latch", action="store_true", help="faults clear when their condition does (default: latched)")
    args = p.parse_args(argv)
    if args.verify < 0:
        return _fail(f"--verify must be >= 0, got {args.verify}")
    if not args.name.isidentifier():
        return _fail(f"--name must be a C identifier (letters, digits, _), got {args.name!r}")
    if not Path(args.run_dir).is_dir():
        return _fail(f"run folder {args.run_dir!r} does not exist")
    try:
        spec = with_safety(run_spec(args.run_dir, args.which), args)
        files = export(spec, args.format, args.out, args.name)
    except (ValueError, RuntimeError) as exc:
        return _fail(str(exc))
    print("wrote " + ", ".join(map(str, files)))
    if args.verify == 0:
        return 0
    if args.format == "c" and find_c_compiler() is None:
        print("not verified: no C compiler found (set CC)")
        return 0
    from elbow_jax.deploy.verify import describe, verify

    results = verify(spec, files, n=args.verify)
    for r in results:
        print(describe(r))
    return 0 if all(r["ok"] for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
