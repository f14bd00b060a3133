"""The command line of a sweep: ``python sweep.py`` / ``python -m elbow_jax.sweep``.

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

Run ``i`` is grid point ``i // seeds`` with seed ``i % seeds``, trained from
``jax.random.PRNGKey(seed)``: it equals ``train(PRNGKey(seed),
agent.make_hparams(config, **settings))`` run on its own. Its final and its
best (in-scan evaluated) greedy policies are evaluated by
:mod:`elbow_jax.evaluate` (one episode from the env's reset with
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
(:mod:`elbow_jax.sweep.processes`), each with one host device and one-thread
XLA pools, instead of one process sharded over one host device per core.
Measured on 2 cores (benchmarks/README.md, "Sweep backends"), the README
sweep's training was 1.1x faster that way but its wall time the same (each
worker imports JAX and compiles: 5-10 s), so it is not the default. Each
worker checkpoints its batch after every chunk, so Ctrl-C and ``--resume``
work as above; results are bit-identical either way.

Several machines (Ray): ``--ray`` runs each batch as one Ray task
(:mod:`elbow_jax.sweep.ray_backend`); bare, it starts a local Ray instance;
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

import argparse
import dataclasses
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import jax

from elbow_jax import agents
from elbow_jax.io import package_versions, write_json_atomic, write_text_atomic
from elbow_jax.sweep.grid import DEFAULT_LEARNER, SETTINGS, SweepSpec, default_settings, settings
from elbow_jax.sweep.plan import memory_per_run
from elbow_jax.sweep.results import (_csv_text, _label, _log_stderr, best_point, format_table, read_csv, summarize,
                                     write_outputs, write_results_csv)

FORMAT = "elbow_jax.sweep/2"  # /2: any learner ("learner", "learner_config"); /1 folders are DQN sweeps

READABLE_FORMATS = ("elbow_jax.sweep/1", FORMAT)


class UsageError(Exception):
    """Bad command-line input: one line on stderr, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump
        raise UsageError(message)


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")

_FLAG_OF = {name: _flag(name) for name in SETTINGS}

#: Short flags of the DQN's static settings (kept from the first command line); other fields are --field-name.
_CONFIG_ALIASES = {"n_episodes": "--episodes", "steps_per_episode": "--steps", "target_update_period": "--target-update"}

_HELPS = {"alpha": "weight of e² in the reward (1/rad²)", "beta": "weight of τ² in the reward (1/(N·m)²)",
          "n_actions": "number of torque levels (integers >= 2)", "lr": "learning rate",
          "gamma": "discount factor", "torque_max": "torque bound (N·m)", "dt": "control period (s)",
          "theta_desired": "constant reference angle (rad)", "eps_decay": "ε factor per episode",
          "double_dqn": "0 (DQN target) or 1 (Double DQN)", "n_episodes": "training episodes",
          "steps_per_episode": "steps per episode", "n_envs": "envs per run stepped together",
          "buffer_size": "replay capacity", "batch_size": "minibatch size",
          "learning_starts": "transitions before learning", "target_update_period": "steps between target copies",
          "hidden": "hidden widths"}


def _parse_list(flag: str, text: str, kind: type, unique: bool = True) -> tuple:
    items = [t.strip() for t in text.split(",")]
    if any(t == "" for t in items):
        raise UsageError(f"{flag}: empty value in list {text!r}")
    values = []
    for t in items:
        if kind is bool:
            if t.lower() not in ("0", "1", "true", "false"):
                raise UsageError(f"{flag}: {t!r} is not 0 or 1")
            values.append(t.lower() in ("1", "true"))
        elif kind is int:
            try:
                f = float(t)
            except ValueError:
                raise UsageError(f"{flag}: {t!r} is not an integer") from None
            if not f.is_integer():
                raise UsageError(f"{flag}: {t!r} is not an integer")
            values.append(int(f))
        else:
            try:
                f = float(t)
            except ValueError:
                raise UsageError(f"{flag}: {t!r} is not a number") from None
            if not math.isfinite(f):
                raise UsageError(f"{flag}: {t!r} is not a finite number")
            values.append(f)
    if unique and len(set(values)) != len(values):
        raise UsageError(f"{flag}: repeated value in {text!r}")
    return tuple(values)


def _config_fields(learner: str) -> list[tuple[str, str, Any]]:
    """``(field, flag, default)`` of the learner's static ``Config`` fields a sweep sets (one value each)."""
    agent = agents.get(learner)
    base = agent.config()
    names = settings(learner, base)
    out = []
    for f in dataclasses.fields(base):
        default = getattr(base, f.name)
        if f.name in ("env", "max_actions") or f.name in names or not isinstance(default, (bool, int, float, str, tuple)):
            continue
        out.append((f.name, _CONFIG_ALIASES.get(f.name, _flag(f.name)), default))
    return out


def _parse_config_value(flag: str, text: str, default):
    if isinstance(default, tuple):
        return _parse_list(flag, text, int, unique=False)
    kind = type(default)
    if kind is str:
        return text
    return _parse_list(flag, text, kind)[0] if "," not in text else _one_value(flag, text)


def _one_value(flag: str, text: str):
    raise UsageError(f"{flag} takes one value (a static setting: it fixes the compiled shapes), got {text!r}")


def _fmt_default(d) -> str:
    if isinstance(d, bool):
        return str(int(d))
    if isinstance(d, tuple):
        return ",".join(map(str, d))
    return format(d, "g") if isinstance(d, (int, float)) else str(d)


def build_parser(learner: str = DEFAULT_LEARNER) -> argparse.ArgumentParser:
    """The command line of a sweep of ``learner``: its traced settings as comma lists, its static ``Config``
    fields as single values."""
    agent = agents.get(learner)
    p = _Parser(prog="sweep.py", allow_abbrev=False,
                description=f"Train a grid of {learner} runs (settings x seeds) as one vmapped, sharded call.")
    p.add_argument("--agent", default=DEFAULT_LEARNER, choices=list(agents.names()),
                   help=f"the learner (default {DEFAULT_LEARNER}); its flags are listed by --agent NAME --help")
    g = p.add_argument_group(f"grid of {learner}'s traced settings (comma lists; the Cartesian product is swept)")
    defaults = default_settings(learner)
    kinds = settings(learner)
    for name in kinds:
        where = "env" if name in {f.name for f in dataclasses.fields(agent.make_hparams(agent.config()).env)} \
            else "agent"
        g.add_argument(_flag(name), dest=f"set_{name}", metavar="LIST",
                       help=f"{_HELPS.get(name, f'{where} field {name}')} (default {_fmt_default(defaults[name])})")
    g.add_argument("--seeds", type=int, default=None, help="seeds per setting (default 4)")
    e = p.add_argument_group(f"{learner}'s static settings (one value each; they fix the compiled shapes)")
    for field, flag, default in _config_fields(learner):
        e.add_argument(flag, dest=f"cfg_{field}", metavar="LIST" if isinstance(default, tuple) else "VALUE",
                       help=f"{_HELPS.get(field, field)} (default {_fmt_default(default)})")
    r = p.add_argument_group("execution")
    r.add_argument("--chunk", type=int, default=None, help="episodes per compiled call (divides --episodes; "
                   "default: the largest divisor <= episodes/10)")
    r.add_argument("--out", default=None, help="run folder (default runs/sweep-<time>); must be new or empty")
    r.add_argument("--resume", default=None, metavar="DIR", help="complete the interrupted sweep in DIR")
    r.add_argument("--max-batch", type=int, default=None, help="at most this many runs per compiled call")
    r.add_argument("--devices", type=int, default=None,
                   help="devices to shard over (default all; on CPU, one host device per usable core)")
    r.add_argument("--workers", type=int, default=None, metavar="N",
                   help="train the batches in N worker processes, one core and one-thread XLA pools each "
                        "(default 1: this process, sharded over --devices)")
    r.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help="run each batch as a Ray task: bare, a local Ray instance; 'auto' or HOST:PORT, a running "
                        "cluster (needs: pip install -e .[cluster])")
    r.add_argument("--ray-cpus-per-task", type=int, default=1, metavar="N",
                   help="CPUs (and XLA host devices) per Ray task (default 1)")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    return p


def _learner_from_argv(argv: Sequence[str]) -> str:
    """The ``--agent`` of ``argv`` (default dqn); ``UsageError`` naming the learners if unknown."""
    pre = _Parser(add_help=False, allow_abbrev=False)
    pre.add_argument("--agent", default=DEFAULT_LEARNER)
    name = pre.parse_known_args(list(argv))[0].agent
    if name not in agents.names():
        raise UsageError(f"--agent {name!r}: choose one of {', '.join(agents.names())}")
    return name


def spec_from_args(args, learner: str = DEFAULT_LEARNER) -> SweepSpec:
    """The resolved :class:`SweepSpec` of parsed flags (``UsageError`` with one clear line)."""
    agent = agents.get(learner)
    grid = {}
    for name, kind in settings(learner).items():
        text = getattr(args, f"set_{name}")
        if text is not None:
            grid[name] = _parse_list(_flag(name), text, kind)
    if "n_actions" in grid and min(grid["n_actions"]) < 2:
        raise UsageError(f"--n-actions: every value must be an integer >= 2, got {min(grid['n_actions'])}")
    seeds = 4 if args.seeds is None else args.seeds
    if seeds < 1:
        raise UsageError(f"--seeds must be a positive integer, got {seeds}")
    overrides = {}
    for field, flag, default in _config_fields(learner):
        text = getattr(args, f"cfg_{field}")
        if text is None:
            continue
        value = _parse_config_value(flag, text, default)
        if isinstance(value, int) and not isinstance(value, bool) and value < (0 if field == "learning_starts" else 1):
            raise UsageError(f"{flag} must be a positive integer, got {value}")
        if isinstance(value, tuple) and min(value) < 1:
            raise UsageError(f"{flag}: widths must be positive, got {text!r}")
        overrides[field] = value
    base = agent.config()
    if "learning_starts" not in overrides and "batch_size" in overrides and hasattr(base, "learning_starts"):
        overrides["learning_starts"] = max(base.learning_starts, overrides["batch_size"])
    if args.chunk is not None and args.chunk < 1:
        raise UsageError(f"--chunk must be a positive integer, got {args.chunk}")
    try:
        config = agent.config(**overrides)
        return SweepSpec(grid, seeds, config, args.chunk, learner).resolved()
    except ValueError as exc:
        raise UsageError(str(exc)) from None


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
        given = [_FLAG_OF.get(k[4:], _flag(k[4:])) if k.startswith("set_") else
                 dict((f"cfg_{f}", fl) for f, fl, _ in _config_fields(args.agent)).get(k, _flag(k))
                 for k, v in vars(args).items()
                 if v is not None and (k.startswith(("set_", "cfg_")) or k in ("seeds", "chunk", "out"))]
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
    """The ``elbow_jax.sweep`` package (its ``run_sweep`` may be replaced, as the tests do)."""
    return sys.modules["elbow_jax.sweep"]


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
            from elbow_jax.sweep import ray_backend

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
        from elbow_jax.sweep import ray_backend

        backend = ray_backend.RayBackend(None if args.ray == "local" else args.ray, args.ray_cpus_per_task)
    elif args.workers is not None and args.workers > 1:
        from elbow_jax.sweep.processes import ProcessBackend

        backend = ProcessBackend(args.workers)
    else:
        from elbow_jax.sweep.local import LocalBackend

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
