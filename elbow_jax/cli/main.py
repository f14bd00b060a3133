"""``elbow-jax COMMAND [flags]``: one console command for every job, with the flags and ``--help`` of each front.

=========  ======================================================================  =========================
command    what it does                                                            the same as
=========  ======================================================================  =========================
train      train one learner on the elbow or the arm, into a run folder            ``python train.py``
sweep      a grid of runs in one vmapped, sharded call (locally or on Ray)          ``python sweep.py``
compare    a run (or the paper DQN) against classical control and the optimum      :mod:`elbow_jax.cli.compare`
suite      the held-out rehabilitation suite on a run                              :mod:`elbow_jax.cli.suite`
export     a run's policy to NumPy, ONNX or C, verified                            :mod:`elbow_jax.cli.export`
=========  ======================================================================  =========================

Nothing heavy is imported before the command is known, so each job sets up the CPU (thread pools, host devices)
before JAX starts its backend, as its front does.
"""

from __future__ import annotations

import sys

COMMANDS = {
    "train": "train one learner into a run folder (python train.py)",
    "sweep": "a hyperparameter grid in one vmapped call (python sweep.py)",
    "compare": "a run against classical control and the exact optimum",
    "suite": "the held-out rehabilitation suite on a run",
    "export": "a run's policy to numpy, onnx or C, verified",
}


def _usage() -> str:
    rows = "\n".join(f"  {name:<8} {text}" for name, text in COMMANDS.items())
    return f"usage: elbow-jax COMMAND [flags]   (elbow-jax COMMAND --help for its flags)\n\ncommands:\n{rows}\n"


def _sweep(argv: list[str]) -> int:
    import elbow_jax.cli.sweep.hostdev as hostdev

    hostdev.configure_host_devices(hostdev.devices_from_argv(argv))
    import elbow_jax.cli.sweep.cli as cli

    cli.enable_compilation_cache()
    return cli.main(argv)


def run(argv: list[str]) -> int:
    """Dispatch ``argv`` (without the program name); returns the exit status (2: bad command)."""
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage(), end="")
        return 0 if argv else 2
    command, rest = argv[0], list(argv[1:])
    if command == "train":
        from elbow_jax.cli.train import main
    elif command == "sweep":
        return _sweep(rest)
    elif command == "compare":
        from elbow_jax.cli.compare import main
    elif command == "suite":
        from elbow_jax.cli.suite import main
    elif command == "export":
        from elbow_jax.cli.export import main
    else:
        print(f"elbow-jax: error: unknown command {command!r}; choose one of {', '.join(COMMANDS)}", file=sys.stderr)
        return 2
    return main(rest)


def main() -> int:
    """The ``elbow-jax`` console script."""
    return run(sys.argv[1:])


if __name__ == "__main__":
    sys.exit(main())
