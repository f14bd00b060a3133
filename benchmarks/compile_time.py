"""Compile time of every learner, cold and warm, with and without the rehabilitation and realism options.

Each row is one learner (``elbow_jax.agents.names()``) under one option set, built exactly as ``train.py`` builds
it (``elbow_jax.cli.train.resolve``) with ``--episodes 2`` (loop lengths do not change the program, so the
default network sizes and env counts are kept and the figure is the one a user's run pays). Nothing is run.

Per row, three fresh processes (``train.py``'s CPU settings: ``configure_cpu(single_run=True)``):

- **cold**: the persistent compilation cache off, compiled as ``train.py`` compiles with the cache off:
  ``jax.jit(init)`` and ``jax.jit(run, static_argnums=3)`` for one chunk, ``.lower()`` (tracing and lowering to
  StableHLO) timed apart from ``.compile()`` (XLA); also the optimized ``run``'s HLO instructions, and how many
  of them are the in-scan greedy evaluation's (op_name under ``elbow_jax.agents.evaluation.SCOPE``);
- **first**: ``train.py``'s start with an empty cache folder (a temporary one), through
  :mod:`elbow_jax.cli.program_store` as ``train.py`` starts: the programs traced, exported into the store and
  compiled, filling the store and the persistent cache; what a first ``train.py`` run pays;
- **warm**: ``train.py``'s start reading that folder (the store's programs deserialized, their compile a
  persistent-cache hit, the learner never traced): what a second ``train.py`` run with the same flags pays.

Option sets (the README's rehabilitation and realism flags):

- ``base``: the learner's defaults (the paper's task);
- ``rehab``: ``--task mixed --patients 0.3 --obs rates --integral 0.02:0.05``;
- ``realism``: ``--noise-theta 0.002 --noise-theta-dot 0.05 --lag 0.043``;
- ``rehab+realism``: both;
- ``exo``: ``benchmarks/exo.py``'s recipe (``--task mixed --patients 0.3 --obs rates --integral 0.05:0.1 --exo
  --exo-spread 0.2 --alpha 1 --alpha-abs 1``, and ``--beta-rate 4e-5`` for the learners that take it), as it
  trains ``pid_mlp`` and ``apg``.

A learner that refuses an option set (say, a flag it cannot take) gets ``n/a`` and the reason.

    python benchmarks/compile_time.py                       # every learner x 4 option sets (3 processes a row)
    python benchmarks/compile_time.py --learners apg --variants rehab rehab+realism
    python benchmarks/compile_time.py --quick               # dqn and apg, base and rehab: checks the script
    python benchmarks/compile_time.py --no-fill ...         # two processes a row: first and warm (no cold)

Writes ``benchmarks/results/compile_time.md`` (and ``.json``) atomically and prints the table.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from _common import RESULTS_DIR, OneLineParser, emit_json, finish, log, machine_info, package_versions  # noqa: E402

REHAB = ("--task", "mixed", "--patients", "0.3", "--obs", "rates", "--integral", "0.02:0.05")
REALISM = ("--noise-theta", "0.002", "--noise-theta-dot", "0.05", "--lag", "0.043")
# benchmarks/exo.py's recipe (RECIPE, REWARD, BETA_RATE; --spread's default), as it trains pid_mlp and apg
EXO = ("--task", "mixed", "--patients", "0.3", "--obs", "rates", "--integral", "0.05:0.1", "--exo",
       "--exo-spread", "0.2", "--alpha", "1", "--alpha-abs", "1")
EXO_COST = ("--beta-rate", "4e-5")  # exo.py's training price on the torque rate: a flag of these learners only
RATE_COST_LEARNERS = ("apg", "pid_mlp", "pid", "ct_integral", "impedance")
VARIANTS = {"base": (), "rehab": REHAB, "realism": REALISM, "rehab+realism": REHAB + REALISM, "exo": EXO}
TINY = ("--episodes", "2")
QUICK = {"learners": ("dqn", "apg"), "variants": ("base", "rehab")}


def _learner_names() -> tuple[str, ...]:
    import elbow_jax.agents as agents

    return agents.names()


# --------------------------------------------------------------------------- worker (one fresh process)

def worker(agent: str, variant: str, cache_dir: str | None) -> dict:
    """Build ``agent`` under ``variant`` as train.py does; time lower and compile of ``init`` and one ``run`` chunk."""
    from elbow_jax.cli import train as train_cli
    from elbow_jax.cli import training

    training.configure_runtime_before_jax()
    import jax
    import jax.numpy as jnp

    if cache_dir:
        jax.config.update("jax_compilation_cache_dir", cache_dir)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    else:
        jax.config.update("jax_enable_compilation_cache", False)
    cost = EXO_COST if variant == "exo" and agent in RATE_COST_LEARNERS else ()
    argv = ["--agent", agent, *TINY, *VARIANTS[variant], *cost, "--no-plots", "--no-compare"]
    try:
        spec = train_cli.resolve(train_cli.parse_args(argv))
    except (SystemExit, Exception) as exc:  # a refused combination: the reason, not a crash
        return {"agent": agent, "variant": variant, "error": f"{type(exc).__name__}: {exc}".splitlines()[0]}
    learner, config, hp = spec["learner"], spec["config"], spec["hparams"]
    sizes = training.chunk_sizes(0, config.n_episodes, spec["chunk_episodes"])
    _, init, run = learner.make_train(config)
    key = jax.random.PRNGKey(0)

    clock = lambda: (time.perf_counter(), time.process_time())  # noqa: E731
    t0 = clock()
    lowered_init = jax.jit(init).lower(key, hp)
    t1 = clock()
    init_c = lowered_init.compile()
    t2 = clock()
    state = jax.eval_shape(init, key, hp)
    t3 = clock()
    lowered_run = jax.jit(run, static_argnums=3).lower(state, hp, jnp.int32(0), max(sizes))
    t4 = clock()
    run_c = lowered_run.compile()
    t5 = clock()
    span = lambda a, b, i=0: b[i] - a[i]  # noqa: E731
    del init_c
    from elbow_jax.agents.evaluation import SCOPE

    instructions = [line for line in run_c.as_text().splitlines() if " = " in line]
    hlo_ops = len(instructions)
    eval_ops = sum(1 for line in instructions if SCOPE in line)  # the in-scan evaluation's (by op_name)
    return {"agent": agent, "variant": variant, "lower_s": span(t0, t1) + span(t3, t4),
            "lower_cpu_s": span(t0, t1, 1) + span(t3, t4, 1),
            "compile_s": span(t1, t2) + span(t4, t5), "compile_cpu_s": span(t1, t2, 1) + span(t4, t5, 1),
            "run_lower_s": span(t3, t4), "run_compile_s": span(t4, t5), "init_compile_cpu_s": span(t1, t2, 1),
            "init_lower_cpu_s": span(t0, t1, 1), "run_lower_cpu_s": span(t3, t4, 1),
            "run_compile_cpu_s": span(t4, t5, 1), "stablehlo_chars": len(lowered_run.as_text()),
            "optimized_hlo_instructions": hlo_ops, "eval_hlo_instructions": eval_ops}


def store_worker(agent: str, variant: str, cache_dir: str) -> dict:
    """``train.py``'s start for ``agent`` under ``variant`` with the cache folder ``cache_dir``, as
    ``elbow_jax.cli.training`` starts: the compilation cache on, then the programs through the store
    (``program_store.open_programs(...).compile_all(chunk lengths)``). ``hash_s``: the package's source hash,
    part of the start."""
    from elbow_jax.cli import program_store
    from elbow_jax.cli import train as train_cli
    from elbow_jax.cli import training

    training.configure_runtime_before_jax()
    os.environ["ELBOW_JAX_CACHE_DIR"] = cache_dir
    import jax

    cost = EXO_COST if variant == "exo" and agent in RATE_COST_LEARNERS else ()
    try:
        spec = train_cli.resolve(train_cli.parse_args(["--agent", agent, *TINY, *VARIANTS[variant], *cost,
                                                       "--no-plots", "--no-compare"]))
    except (SystemExit, Exception) as exc:  # a refused combination: the reason, not a crash
        return {"agent": agent, "variant": variant, "error": f"{type(exc).__name__}: {exc}".splitlines()[0]}
    learner, config, hp = spec["learner"], spec["config"], spec["hparams"]
    sizes = training.chunk_sizes(0, config.n_episodes, spec["chunk_episodes"])
    key = jax.random.PRNGKey(0)
    clock = lambda: (time.perf_counter(), time.process_time())  # noqa: E731
    t0 = clock()
    cache = training.enable_compilation_cache()
    program_store.source_hash()
    t1 = clock()
    programs = program_store.open_programs(learner, config, hp, key, cache)
    programs.compile_all(sizes)
    t2 = clock()
    return {"agent": agent, "variant": variant, "start_s": t2[0] - t0[0], "start_cpu_s": t2[1] - t0[1],
            "hash_s": t1[0] - t0[0], "loaded": programs.hits, "exported": programs.misses,
            "notes": programs.notes}


# --------------------------------------------------------------------------- orchestration

def _spawn(agent: str, variant: str, cache_dir: str | None, mode: str = "jit") -> dict:
    cmd = [sys.executable, __file__, "--worker", "--agent", agent, "--variant", variant, "--mode", mode]
    if cache_dir:
        cmd += ["--cache-dir", cache_dir]
    env = {**os.environ, "ELBOW_JAX_CACHE_DIR": ""}
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode or not lines:
        tail = (proc.stderr.strip().splitlines() or ["no output"])[-1]
        raise RuntimeError(f"worker {agent}/{variant} failed (exit {proc.returncode}): {tail}")
    return {**json.loads(lines[-1][len("RESULT "):]), "process_wall_s": wall}


def orchestrate(args) -> dict:
    """Per row: cold (cache off, the jit path) unless ``--no-fill``, then first and warm (``train.py``'s start
    through the store, an empty temporary cache folder, then the same folder again)."""
    machine, rows = machine_info(), []
    for agent in args.learners:
        for variant in args.variants:
            row = {"agent": agent, "variant": variant}
            if not args.no_fill:
                log(f"{agent} / {variant}: cold")
                row["cold"] = _spawn(agent, variant, None)
            if "error" not in row.get("cold", {}):
                with tempfile.TemporaryDirectory(prefix="compile_cache_") as cache:
                    log(f"{agent} / {variant}: first (empty cache folder)")
                    row["first"] = _spawn(agent, variant, cache, "store")
                    if "error" not in row["first"]:
                        log(f"{agent} / {variant}: warm")
                        row["warm"] = _spawn(agent, variant, cache, "store")
            rows.append(row)
    return _result(args, machine, rows)


def _result(args, machine: dict, rows: list) -> dict:
    return {"machine": machine, "versions": package_versions(("jax", "jaxlib", "flax", "optax")),
            "argv": sys.argv[1:], "rows": rows, "load_at_end": machine_info()["load_avg_1_5_15"]}


COLD_TARGET_S, WARM_TARGET_S = 15.0, 1.0  # issue 22's targets (a quiet machine)


def render(res: dict) -> str:
    m = res["machine"]
    lines = ["# Compile time of every learner: cold (cache off), train.py's first and second (warm) start",
             "",
             f"Machine: {m['cpu']}, {m['usable_cores']} usable cores; load average at start {m['load_avg_1_5_15']}, "
             f"at the end {res['load_at_end']}. Versions: "
             + ", ".join(f"{k} {v}" for k, v in res["versions"].items()) + ".",
             "",
             "Each row: `train.py --agent NAME --episodes 2 [options]` built by `elbow_jax.cli.train.resolve`, "
             "nothing run. Wall seconds, process CPU seconds in brackets (steadier on a loaded machine). **cold**: "
             "the cache off, `init` and one `run` chunk lowered (`lower`: tracing + StableHLO) and compiled "
             "(`compile`: XLA; CPU split into init + run). **first**: train.py's start with an empty cache folder "
             "(`cli/program_store`: traced, exported into the store, compiled). **warm**: the start reading what "
             "`first` wrote (programs loaded from the store, XLA's compile a persistent-cache hit, no trace). "
             f"Targets (issue 22, wall): cold <= {COLD_TARGET_S:g} s (judged on `first`, a first train.py run), "
             f"warm <= {WARM_TARGET_S:g} s. `HLO`: instructions in the optimized `run` module (of which the in-scan "
             "evaluation's, by its op_name scope `agents.evaluation.SCOPE`).",
             "",
             "| learner | options | cold lower | cold compile (CPU: init + run) | cold total | first start | "
             "warm start | first <= 15 s | warm <= 1 s | store (warm) | HLO |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for row in res["rows"]:
        c, f, w = row.get("cold"), row.get("first"), row.get("warm")
        refused = next((r["error"] for r in (c, f, w) if r is not None and "error" in r), None)
        if refused is not None or f is None or w is None:
            reason = refused if refused is not None else "no first or warm start measured"
            lines.append(f"| {row['agent']} | {row['variant']} | n/a: {reason[:90]} | | | | | | | | |")
            continue
        cold = (f"{_pair(c, 'lower')} | {c['compile_s']:.2f} ({c['compile_cpu_s']:.2f}: {_parts(c)}) | {_total(c)}"
                if c is not None else "- | - | -")
        store = f"{w['loaded']} loaded, {w['exported']} exported" + (f"; {'; '.join(w['notes'])}" if w["notes"]
                                                                      else "")
        lines.append(f"| {row['agent']} | {row['variant']} | {cold} | {_start(f)} | {_start(w)} | "
                     f"{_met(f['start_s'], COLD_TARGET_S)} | {_met(w['start_s'], WARM_TARGET_S)} | {store} | "
                     f"{_hlo(c)} |")
    lines += ["", "Options: " + "; ".join(f"`{k}`: `{' '.join(v) or '(defaults)'}`" for k, v in VARIANTS.items())
              + f" (`exo` adds `{' '.join(EXO_COST)}` for {', '.join(RATE_COST_LEARNERS)}).", "",
              f"Command: `python benchmarks/compile_time.py {' '.join(res['argv'])}`"]
    return "\n".join(lines)


def _hlo(c: dict | None) -> str:
    """The run's optimized HLO instructions ``total (evaluation's)``; ``-`` without a cold row."""
    if c is None:
        return "-"
    return f"{c['optimized_hlo_instructions']:,}" + (f" ({c['eval_hlo_instructions']:,})"
                                                     if "eval_hlo_instructions" in c else "")


def _pair(r: dict, part: str) -> str:
    """``wall (CPU)`` of ``part`` (lower or compile)."""
    return f"{r[part + '_s']:.2f} ({r[part + '_cpu_s']:.2f})"


def _total(r: dict) -> str:
    return f"{r['lower_s'] + r['compile_s']:.2f} ({r['lower_cpu_s'] + r['compile_cpu_s']:.2f})"


def _start(r: dict) -> str:
    return f"{r['start_s']:.2f} ({r['start_cpu_s']:.2f})"


def _met(seconds: float, target_s: float) -> str:
    return "yes" if seconds <= target_s else f"no (+{seconds - target_s:.1f} s)"


def _parts(r: dict) -> str:
    """``init + run`` compile CPU seconds of a worker result."""
    return f"{r['init_compile_cpu_s']:.1f} + {r['run_compile_cpu_s']:.1f}"


def parse(argv=None):
    p = OneLineParser(description=__doc__.splitlines()[0])
    p.add_argument("--learners", nargs="+", default=None, help="registry names (default: all)")
    p.add_argument("--variants", nargs="+", default=None, choices=list(VARIANTS), help="option sets (default: all)")
    p.add_argument("--quick", action="store_true", help="dqn and apg, base and rehab only (checks the script)")
    p.add_argument("--no-fill", action="store_true",
                   help="two processes a row: first and warm (train.py's starts), no cold (cache off) process")
    p.add_argument("--out", type=Path, default=RESULTS_DIR / "compile_time.md")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--agent", default=None, help=argparse.SUPPRESS)
    p.add_argument("--variant", default="base", choices=list(VARIANTS), help=argparse.SUPPRESS)
    p.add_argument("--cache-dir", default=None, help=argparse.SUPPRESS)
    p.add_argument("--mode", default="jit", choices=("jit", "store"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        return args
    known = _learner_names()
    args.learners = tuple(args.learners or (QUICK["learners"] if args.quick else known))
    args.variants = tuple(args.variants or (QUICK["variants"] if args.quick else VARIANTS))
    unknown = [n for n in args.learners if n not in known]
    if unknown:
        p.error(f"unknown learner {unknown[0]!r}; choose from {', '.join(known)}")
    return args


def main(argv=None) -> int:
    args = parse(argv)
    if args.worker:
        emit_json(store_worker(args.agent, args.variant, args.cache_dir) if args.mode == "store"
                  else worker(args.agent, args.variant, args.cache_dir))
        return 0
    return finish(orchestrate, render, args)


if __name__ == "__main__":
    sys.exit(main())
