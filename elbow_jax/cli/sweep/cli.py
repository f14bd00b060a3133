"""The command line of a sweep: ``python sweep.py`` / ``python -m elbow_jax.cli.sweep``.

    python sweep.py --alpha 1,10 --n-actions 11,21 --seeds 4
    python sweep.py --agent dqn --lr 3e-4,1e-3 --double-dqn 0,1 --episodes 100 --out runs/lr-ddqn
    python sweep.py --agent sac --alpha 1,10 --lr 3e-4,1e-3
    python sweep.py --resume runs/lr-ddqn          # complete an interrupted sweep
    python sweep.py --agent NAME --help            # NAME's flags

``--agent NAME`` (default ``dqn``) picks one learner from the registry
(:func:`elbow_jax.agents.get`). Its traced settings are comma lists: every
scalar field of its ``HParams`` (``--lr``, ``--gamma``, ``--double-dqn``,
...) and of its env params (``--alpha``, ``--beta``, ``--n-actions`` for a
discrete learner, ``--torque-max``, ``--dt``, ...), plus ``--theta-desired``.
The Cartesian grid of the lists times ``--seeds`` seeds is a list of runs, all
trained by one compile of the training chunk. Its static ``Config`` fields
(``--hidden``, ``--episodes``, ``--steps``, ``--buffer-size``, ...) take one
value each: they fix the compiled shapes. A discrete learner's network has
``max(n_actions)`` outputs; a run's own ``n_actions`` masks the rest.

The rehabilitation flags of ``train.py`` (``--task``, ``--targets``,
``--patients``, ``--obs``, ``--integral``, ``--residual``, the realism flags;
:mod:`elbow_jax.cli.task_flags`) take one value each and apply to every run:
shape-changing ones go into the learner's ``Config.env_options``, the others
into each run's ``EnvParams``; the folder records them, so ``--resume`` needs
none of them.

Run ``i`` is grid point ``i // seeds`` with seed ``i % seeds``, trained from
``jax.random.PRNGKey(seed)``: it equals ``train(PRNGKey(seed),
agent.make_hparams(config, **settings))`` run on its own. Its final and its
best (in-scan evaluated) greedy policies are evaluated by
:mod:`elbow_jax.env.evaluate` (one episode from the env's reset with
``PRNGKey(0)``, vmapped over runs). On CPU the command line gives XLA one host
device per usable core (``--xla_force_host_platform_device_count``, set before
JAX starts its backend, appended to ``XLA_FLAGS`` unless that flag is already
there), so the runs train in parallel on all cores.

Memory: replay buffers dominate; the estimate is printed, and the runs are
split into equal batches when it exceeds half of the free memory (or
``--max-batch``). Each batch is one compiled call per chunk; all batches have
the same padded size, so the whole sweep compiles the training chunk once.

Progress and resume: each batch trains in chunks of ``--chunk`` episodes with a
progress bar. After every chunk the batch's state is checkpointed
(``checkpoints/batch_NNNN.npz``); a finished batch is written to
``batches/batch_NNNN.npz`` and ``results.csv`` is rewritten with every
finished run. Every file is written to a temporary name and renamed, so Ctrl-C
at any moment leaves a consistent folder, and ``--resume DIR`` completes it
with the same results as an uninterrupted sweep (chunked training equals one
long run).

The run folder: ``config.json`` (format, learner, grid, seeds, the learner's
config, batch plan, status), ``results.csv`` (a row per run), ``summary.csv``
(per setting over seeds: mean, std, 95% CI, interquartile mean),
``histories.npz`` (per-episode training curves, runs x episodes),
``params.npz`` (``final`` and ``best`` policy parameters with a leading run
axis; the DQN's flat vectors also as ``q_params``,
:func:`elbow_jax.agents.dqn.params_tree` gives the flax tree), and the figures
``mste_heatmap.png``, ``tradeoff.png`` and ``learning_curves.png``. A table of
the best settings is printed at the end.

Worker processes: ``--workers N`` trains the batches in N worker processes
(:mod:`elbow_jax.cli.sweep.processes`), each with one host device and one-thread
XLA pools, instead of one process sharded over one host device per core.
Measured on 2 cores (benchmarks/README.md, "Sweep backends"), the README
sweep's training was 1.1x faster that way but its wall time the same (each
worker imports JAX and compiles: 5-10 s), so it is not the default. Each
worker checkpoints its batch after every chunk, so Ctrl-C and ``--resume``
work as above; results are bit-identical either way.

Several machines (Ray): ``--ray`` runs each batch as one Ray task
(:mod:`elbow_jax.cli.sweep.ray_backend`); bare, it starts a local Ray instance;
``--ray auto`` or ``--ray HOST:PORT`` joins a running cluster, started with
Ray's own tools: ``ray start --head --port=6379`` on one node and ``ray start
--address=HEAD:6379`` on the others (by hand, or one ``srun`` per node of a
SLURM allocation: https://docs.ray.io/en/latest/cluster/vms/user-guides/community/slurm.html),
or a KubeRay ``RayCluster`` on Kubernetes
(https://docs.ray.io/en/latest/cluster/kubernetes/index.html). Each task takes
``--ray-cpus-per-task`` CPUs (default 1) and as many XLA host devices; finished
batches land in the run folder as they finish; a task lost with its worker is
retried; ``--resume`` works across backends; results are bit-identical to the
local backend's. Ray is the optional extra ``pip install -e .[cluster]``.

The persistent compilation cache (``JAX_COMPILATION_CACHE_DIR``, default
``~/.cache/elbow_jax/jax``) makes a repeated sweep of the same shapes skip the
compile.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Sequence

import jax

import elbow_jax.agents as agents
from elbow_jax.io import package_versions, write_json_atomic, write_text_atomic
from elbow_jax.cli.sweep.flags import (UsageError, _config_fields, _flag, _FLAG_OF, _learner_from_argv, _Parser,  # noqa: F401
                                   build_parser, spec_from_args)
from elbow_jax.cli.sweep.grid import DEFAULT_LEARNER, SweepSpec
from elbow_jax.cli.sweep.plan import memory_per_run
from elbow_jax.cli.sweep.results import (_csv_text, _label, _log_stderr, best_point, format_table, read_csv, summarize,
                                     write_outputs, write_results_csv)

FORMAT = "elbow_jax.sweep/2"  # /2: any learner ("learner", "learner_config"); /1 folders are DQN sweeps

READABLE_FORMATS = ("elbow_jax.sweep/1", FORMAT)


def enable_compilation_cache() -> None:
    """Use JAX's persistent compilation cache (``JAX_COMPILATION_CACHE_DIR``, default ``~/.cache/elbow_jax/jax``).

    Called by the command line only (it changes a process-wide JAX setting).
    """
    if jax.config.jax_compilation_cache_dir is None:
        path = os.environ.get("JAX_COMPILATION_CACHE_DIR") or str(Path.home() / ".cache" / "elbow_jax" / "jax")
        jax.config.update("jax_compilation_cache_dir", path)


def _select_devices(n: int | None):
    devices = jax.devices()
    if n is None:
        return devices
    if n > len(devices):
        raise UsageError(f"--devices {n}: only {len(devices)} {devices[0].platform} device(s) available "
                         "(on CPU set XLA_FLAGS=--xla_force_host_platform_device_count before starting)")
    return devices[:n]


def _prepare_folder(args, argv) -> tuple[Path, SweepSpec, int | None, bool]:
    """Validate the flags and the folder; returns ``(out, spec, batch_size, resuming)``. Writes nothing."""
    if args.resume is not None:
        given = [_FLAG_OF.get(k[4:], _flag(k[4:])) if k.startswith("set_") else _flag(k[5:]) if k.startswith("task_") else
                 dict((f"cfg_{f}", fl) for f, fl, _ in _config_fields(args.agent)).get(k, _flag(k))
                 for k, v in vars(args).items()
                 if v is not None and (k.startswith(("set_", "cfg_", "task_")) or k in ("seeds", "chunk", "out"))]
        given += ["--agent"] if any(a == "--agent" or a.startswith("--agent=") for a in argv) else []
        if given:
            raise UsageError(f"--resume takes every setting from DIR/config.json; do not pass {' '.join(given)}")
        out = Path(args.resume)
        cfg_path = out / "config.json"
        if not cfg_path.is_file():
            raise UsageError(f"--resume {args.resume}: no sweep there (no config.json)")
        try:
            record = json.loads(cfg_path.read_text())
            if record.get("format") not in READABLE_FORMATS:
                raise ValueError(f"format is {record.get('format')!r}, not {FORMAT!r}")
            spec = SweepSpec.from_json(record["spec"])
            batch_size = int(record["batch_size"])
        except (ValueError, KeyError, TypeError, json.JSONDecodeError) as exc:
            raise UsageError(f"--resume {args.resume}: not a readable sweep folder ({exc})") from None
        return out, spec, batch_size, True
    spec = spec_from_args(args, args.agent)
    out = Path(args.out) if args.out else Path("runs") / time.strftime("sweep-%Y%m%d-%H%M%S")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise UsageError(f"--out {out}: exists and is not an empty folder (use --resume {out} to complete a sweep)")
    return out, spec, None, False


def _resume_learner(argv: Sequence[str]) -> str | None:
    """The learner of the sweep ``--resume DIR`` names (None without ``--resume`` or a readable record)."""
    pre = _Parser(add_help=False, allow_abbrev=False)
    pre.add_argument("--resume", default=None)
    path = pre.parse_known_args(list(argv))[0].resume
    try:
        learner = json.loads((Path(path) / "config.json").read_text())["spec"].get("learner", DEFAULT_LEARNER)
    except (TypeError, OSError, ValueError, KeyError, AttributeError):
        return None
    return learner if learner in agents.names() else None


def _package():
    """The ``elbow_jax.cli.sweep`` package (its ``run_sweep`` may be replaced, as the tests do)."""
    return sys.modules["elbow_jax.cli.sweep"]


def main(argv: Sequence[str] | None = None) -> int:
    """The command line (see the module docstring); returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = build_parser(_resume_learner(argv) or _learner_from_argv(argv)).parse_args(argv)
        if args.devices is not None and args.devices < 1:
            raise UsageError(f"--devices must be a positive integer, got {args.devices}")
        if args.max_batch is not None and args.max_batch < 1:
            raise UsageError(f"--max-batch must be a positive integer, got {args.max_batch}")
        if args.ray is not None:
            import elbow_jax.cli.sweep.ray_backend as ray_backend

            if not ray_backend.available():
                print(f"sweep.py: error: {ray_backend.INSTALL_HINT}", file=sys.stderr)
                return 2
            if args.ray_cpus_per_task < 1:
                raise UsageError(f"--ray-cpus-per-task must be a positive integer, got {args.ray_cpus_per_task}")
            if args.devices is not None or args.workers is not None:
                raise UsageError("--ray takes its devices from the Ray tasks; do not pass --devices or --workers")
        if args.workers is not None and args.workers < 1:
            raise UsageError(f"--workers must be a positive integer, got {args.workers}")
        if args.workers is not None and args.workers > 1 and args.devices is not None:
            raise UsageError("--devices shards one process; do not pass it with --workers N > 1")
        out, spec, batch_size, resuming = _prepare_folder(args, argv)
        devices = _select_devices(args.devices)
    except UsageError as exc:
        print(f"sweep.py: error: {exc}", file=sys.stderr)
        return 2
    backend = None
    if args.ray is not None:
        import elbow_jax.cli.sweep.ray_backend as ray_backend

        backend = ray_backend.RayBackend(None if args.ray == "local" else args.ray, args.ray_cpus_per_task)
    elif args.workers is not None and args.workers > 1:
        from elbow_jax.cli.sweep.processes import ProcessBackend

        backend = ProcessBackend(args.workers)
    else:
        from elbow_jax.cli.sweep.local import LocalBackend

        backend = LocalBackend(devices)
    if resuming:
        old = json.loads((out / "config.json").read_text())
        if old.get("status") == "complete" and (out / "summary.csv").is_file():
            _log_stderr(f"{out} holds a complete sweep; its table:")
            print(format_table(read_csv(out / "summary.csv"), old.get("varied", [])))
            return 0
    if batch_size is None:
        batch_size = backend.plan(len(spec.runs()), memory_per_run(spec.config, spec.learner)["total"],
                                  args.max_batch)[0]
    record = {"format": FORMAT, "status": "running", "learner": spec.learner, "spec": spec.to_json(),
              "batch_size": batch_size, "n_runs": len(spec.runs()), "varied": spec.varied(),
              "memory_per_run_bytes": memory_per_run(spec.config, spec.learner), "command": ["sweep.py", *argv],
              "backend": backend.name,
              "devices": [str(d) for d in devices] if backend.name == "local" else backend.describe(),
              "versions": package_versions(),
              "created": time.strftime("%Y-%m-%d %H:%M:%S")}
    if resuming:
        old = json.loads((out / "config.json").read_text())
        record = {**old, "format": FORMAT, "learner": spec.learner, "spec": spec.to_json(), "status": "running",
                  "resumed": [*old.get("resumed", []), time.strftime("%Y-%m-%d %H:%M:%S")],
                  "resumed_backends": [*old.get("resumed_backends", []), backend.name]}
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "config.json", record)
    try:
        result = _package().run_sweep(spec, out, batch_size=batch_size, progress=not args.no_progress,
                                      backend=backend)
    except KeyboardInterrupt:
        _log_stderr(f"\ninterrupted: finished batches and the last checkpoint are in {out}; "
                    f"complete with: python sweep.py --resume {out}")
        return 130
    except ValueError as exc:
        print(f"sweep.py: error: {exc}", file=sys.stderr)
        return 2
    if args.no_figures:
        summary = summarize(result.rows)
        write_results_csv(out / "results.csv", result.rows)
        write_text_atomic(out / "summary.csv", _csv_text(summary))
    else:
        summary = write_outputs(out, result)["summary"]
    record.update(status="complete", timings=result.timings, chunk_lowerings=result.lowerings,
                  padded_size=result.padded_size, finished=time.strftime("%Y-%m-%d %H:%M:%S"),
                  best=_label(best_point(summary), spec.varied()))
    write_json_atomic(out / "config.json", record)
    for sub in ("checkpoints", "batches"):  # the finished sweep's files hold everything they did
        shutil.rmtree(out / sub, ignore_errors=True)
    print(format_table(summary, spec.varied()))
    _log_stderr(f"wrote {out}/: results.csv, summary.csv, config.json, histories.npz, params.npz"
                + ("" if args.no_figures else ", mste_heatmap.png, tradeoff.png, learning_curves.png"))
    return 0
