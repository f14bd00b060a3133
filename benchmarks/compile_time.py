"""Compile time of every learner, cold and warm, with and without the rehabilitation and realism options.

Each row is one learner (``elbow_jax.agents.names()``) under one option set, built exactly as ``train.py`` builds
it (``elbow_jax.cli.train.resolve``) with ``--episodes 2`` (loop lengths do not change the program, so the
default network sizes and env counts are kept and the figure is the one a user's run pays), then compiled the
way ``train.py`` compiles it: ``jax.jit(init)`` and ``jax.jit(run, static_argnums=3)`` for one chunk,
``.lower()`` (tracing and lowering to StableHLO) timed apart from ``.compile()`` (XLA). Nothing is run.

Per row, three fresh processes (``train.py``'s CPU settings: ``configure_cpu(single_run=True)``):

- **cold**: the persistent compilation cache off;
- a process that fills an empty persistent cache (a temporary folder; not reported);
- **warm**: a process that reads that cache: what a second ``train.py`` run with the same flags pays.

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
    hlo_ops = sum(1 for line in run_c.as_text().splitlines() if " = " in line)
    return {"agent": agent, "variant": variant, "lower_s": span(t0, t1) + span(t3, t4),
            "lower_cpu_s": span(t0, t1, 1) + span(t3, t4, 1),
            "compile_s": span(t1, t2) + span(t4, t5), "compile_cpu_s": span(t1, t2, 1) + span(t4, t5, 1),
            "run_lower_s": span(t3, t4), "run_compile_s": span(t4, t5), "init_compile_cpu_s": span(t1, t2, 1),
            "init_lower_cpu_s": span(t0, t1, 1), "run_lower_cpu_s": span(t3, t4, 1),
            "run_compile_cpu_s": span(t4, t5, 1), "stablehlo_chars": len(lowered_run.as_text()),
            "optimized_hlo_instructions": hlo_ops}


# --------------------------------------------------------------------------- orchestration

def _spawn(agent: str, variant: str, cache_dir: str | None) -> dict:
    cmd = [sys.executable, __file__, "--worker", "--agent", agent, "--variant", variant]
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
    machine, rows = machine_info(), []
    for agent in args.learners:
        for variant in args.variants:
            log(f"{agent} / {variant}: cold")
            cold = _spawn(agent, variant, None)
            row = {"agent": agent, "variant": variant, "cold": cold}
            if "error" not in cold:
                with tempfile.TemporaryDirectory(prefix="compile_cache_") as cache:
                    _spawn(agent, variant, cache)
                    log(f"{agent} / {variant}: warm")
                    row["warm"] = _spawn(agent, variant, cache)
            rows.append(row)
    return _result(args, machine, rows)


def orchestrate_no_fill(args) -> dict:
    """Two processes a row: cold with an empty persistent cache that it fills (a user's first ``train.py`` run,
    which writes the cache by default), then warm from it."""
    machine, rows = machine_info(), []
    for agent in args.learners:
        for variant in args.variants:
            with tempfile.TemporaryDirectory(prefix="compile_cache_") as cache:
                log(f"{agent} / {variant}: cold (filling an empty cache)")
                row = {"agent": agent, "variant": variant, "cold": _spawn(agent, variant, cache)}
                if "error" not in row["cold"]:
                    log(f"{agent} / {variant}: warm")
                    row["warm"] = _spawn(agent, variant, cache)
            rows.append(row)
    return _result(args, machine, rows)


def _result(args, machine: dict, rows: list) -> dict:
    return {"machine": machine, "versions": package_versions(("jax", "jaxlib", "flax", "optax")),
            "argv": sys.argv[1:], "rows": rows, "load_at_end": machine_info()["load_avg_1_5_15"],
            "cold": "an empty persistent cache, filled by that process" if args.no_fill else "persistent cache off"}


COLD_TARGET_S, WARM_TARGET_S = 15.0, 1.0  # issue 22's targets (a quiet machine)


def render(res: dict) -> str:
    m = res["machine"]
    lines = ["# Compile time of every learner (cold: " + res.get("cold", "persistent cache off")
             + "; warm: cache filled by a previous process)",
             "",
             f"Machine: {m['cpu']}, {m['usable_cores']} usable cores; load average at start {m['load_avg_1_5_15']}, "
             f"at the end {res['load_at_end']}. Versions: "
             + ", ".join(f"{k} {v}" for k, v in res["versions"].items()) + ".",
             "",
             "Each row: `train.py --agent NAME --episodes 2 [options]` built by `elbow_jax.cli.train.resolve`, "
             "`init` and one `run` chunk lowered (`lower`: tracing + StableHLO) and compiled (`compile`: XLA), "
             "nothing run. Wall seconds, process CPU seconds in brackets (steadier on a loaded machine; the "
             "compile's split into its `init` + `run` executables). Targets (issue 22): cold total <= "
             f"{COLD_TARGET_S:g} s, warm total <= {WARM_TARGET_S:g} s, judged here on the CPU seconds. "
             "`HLO`: instructions in the optimized `run` module.",
             "",
             "`overlapped`: train.py's start (`elbow_jax.cli.training.compile_programs`: init's XLA compile in a "
             "thread while run is traced and compiled), estimated as the CPU seconds of its longer path, init's "
             "lowering + max(init's compile, run's lowering + compile): its wall on two free cores.",
             "",
             "| learner | options | cold lower | cold compile (CPU: init + run) | cold total | cold overlapped | "
             "warm lower | warm compile | warm total | warm overlapped | cold <= 15 s (overlapped) | "
             "warm <= 1 s (overlapped) | HLO |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for row in res["rows"]:
        c, w = row["cold"], row.get("warm")
        if "error" in c:
            lines.append(f"| {row['agent']} | {row['variant']} | n/a: {c['error'][:90]} | | | | | | | | | | |")
            continue
        lines.append(f"| {row['agent']} | {row['variant']} | {_pair(c, 'lower')} | {c['compile_s']:.2f} "
                     f"({c['compile_cpu_s']:.2f}: {_parts(c)}) | {_total(c)} | {_fmt(overlapped_s(c))} | "
                     f"{_pair(w, 'lower')} | {_pair(w, 'compile')} | {_total(w)} | {_fmt(overlapped_s(w))} | "
                     f"{_met(c, COLD_TARGET_S)} | {_met(w, WARM_TARGET_S)} | {c['optimized_hlo_instructions']} |")
    lines += ["", "Options: " + "; ".join(f"`{k}`: `{' '.join(v) or '(defaults)'}`" for k, v in VARIANTS.items())
              + f" (`exo` adds `{' '.join(EXO_COST)}` for {', '.join(RATE_COST_LEARNERS)}).", "",
              f"Command: `python benchmarks/compile_time.py {' '.join(res['argv'])}`"]
    return "\n".join(lines)


def _cpu(r: dict, part: str):
    return r.get(f"{part}_cpu_s")


def _pair(r: dict, part: str) -> str:
    """``wall (CPU)`` of ``part`` (lower or compile); the CPU left out where a result did not keep it."""
    cpu = _cpu(r, part)
    return f"{r[part + '_s']:.2f}" + ("" if cpu is None else f" ({cpu:.2f})")


def _total(r: dict) -> str:
    wall = r["lower_s"] + r["compile_s"]
    cpu = None if None in (_cpu(r, "lower"), _cpu(r, "compile")) else _cpu(r, "lower") + _cpu(r, "compile")
    return f"{wall:.2f}" + ("" if cpu is None else f" ({cpu:.2f})")


def overlapped_s(r: dict):
    """CPU seconds of train.py's longer path: init's lowering, then the longer of init's XLA compile and run's
    lowering + compile (``None`` for a result written before the parts were kept)."""
    keys = ("init_lower_cpu_s", "init_compile_cpu_s", "run_lower_cpu_s", "run_compile_cpu_s")
    if any(k not in r for k in keys):
        return None
    return r["init_lower_cpu_s"] + max(r["init_compile_cpu_s"], r["run_lower_cpu_s"] + r["run_compile_cpu_s"])


def _fmt(x) -> str:
    return "?" if x is None else f"{x:.2f}"


def _met(r: dict, target_s: float) -> str:
    """``yes`` / ``no (+x s)`` on the CPU seconds, then the overlapped estimate in brackets (the wall where
    the CPU seconds were not kept)."""
    cpu = None if None in (_cpu(r, "lower"), _cpu(r, "compile")) else _cpu(r, "lower") + _cpu(r, "compile")
    total = r["lower_s"] + r["compile_s"] if cpu is None else cpu
    verdict = lambda t: "yes" if t <= target_s else f"no (+{t - target_s:.1f} s)"  # noqa: E731
    over = overlapped_s(r)
    return verdict(total) + ("" if over is None else f" ({verdict(over)})")


def _parts(r: dict) -> str:
    """``init + run`` compile CPU seconds of a worker result (``?`` in a result written before they were kept)."""
    if "init_compile_cpu_s" not in r:
        return "?"
    return f"{r['init_compile_cpu_s']:.1f} + {r['run_compile_cpu_s']:.1f}"


def parse(argv=None):
    p = OneLineParser(description=__doc__.splitlines()[0])
    p.add_argument("--learners", nargs="+", default=None, help="registry names (default: all)")
    p.add_argument("--variants", nargs="+", default=None, choices=list(VARIANTS), help="option sets (default: all)")
    p.add_argument("--quick", action="store_true", help="dqn and apg, base and rehab only (checks the script)")
    p.add_argument("--no-fill", action="store_true",
                   help="two processes a row: the cold one fills an empty cache (as a first train.py run does)")
    p.add_argument("--out", type=Path, default=RESULTS_DIR / "compile_time.md")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--agent", default=None, help=argparse.SUPPRESS)
    p.add_argument("--variant", default="base", choices=list(VARIANTS), help=argparse.SUPPRESS)
    p.add_argument("--cache-dir", default=None, help=argparse.SUPPRESS)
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
        emit_json(worker(args.agent, args.variant, args.cache_dir))
        return 0
    return finish(orchestrate_no_fill if args.no_fill else orchestrate, render, args)


if __name__ == "__main__":
    sys.exit(main())
