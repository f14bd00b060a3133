"""Where a learner's optimized ``run`` program comes from: its HLO instructions by source file, function and line.

Builds one row of :mod:`compile_time` (``train.py --agent NAME --episodes 2 [options]``, the cache off), compiles
``run`` and reads each instruction's ``stack_frame_id`` against the module's own tables (``FileNames``,
``FunctionNames``, ``FileLocations``, ``StackFrames`` at the head of ``compiled.as_text()``): the innermost frame,
the line that emitted the op. ``in N computations``: how many fused computations (kernels) hold that line's ops;
a cheap elementwise chain read by many fusions is copied into each of them, which is where a line's count exceeds
its ops. Nothing is run. Prints the tables (and, with ``--out``, writes the HLO text there, atomically).

    python benchmarks/hlo_sources.py --agent apg --variant exo
    python benchmarks/hlo_sources.py --agent pid_mlp --variant rehab --top 30
"""

from __future__ import annotations

import collections
import os
import re
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from _common import OneLineParser  # noqa: E402
from compile_time import EXO_COST, RATE_COST_LEARNERS, TINY, VARIANTS  # noqa: E402

_SECTIONS = ("FileNames", "FunctionNames", "FileLocations", "StackFrames")


def source_table(text: str):
    """``{stack_frame_id: (file, function, line)}`` of the innermost frame, from an HLO module's text."""
    files, funcs, locs, frames, section = {}, {}, {}, {}, None
    for line in text.splitlines():
        if line in _SECTIONS:
            section = line
            continue
        m = re.match(r"(\d+) (.*)", line)
        if not line.strip() or not m or section is None:
            section = None if not line.strip() and section == "StackFrames" else section
            continue
        i, rest = int(m.group(1)), m.group(2)
        if section in ("FileNames", "FunctionNames"):
            (files if section == "FileNames" else funcs)[i] = rest.strip('"')
        else:
            d = {k: int(v) for k, v in re.findall(r"(\w+)=(\d+)", rest)}
            if section == "FileLocations":
                locs[i] = (d["file_name_id"], d["function_name_id"], d["line"])
            else:
                frames[i] = d["file_location_id"]
    short = lambda p: p.split("site-packages/")[-1].split("elbow_jax/")[-1]  # noqa: E731
    return {i: (short(files[locs[loc][0]]), funcs[locs[loc][1]], locs[loc][2]) for i, loc in frames.items()}


def attribute(text: str):
    """``(total, by file, by function, by line, kernels per line)`` counters of the module's instructions."""
    table = source_table(text)
    by_file, by_func, by_line = collections.Counter(), collections.Counter(), collections.Counter()
    kernels, comp = collections.defaultdict(set), None
    total = 0
    for line in text.splitlines():
        head = re.match(r"^(?:ENTRY )?%(\S+) ", line)
        if head and line.rstrip().endswith("{"):
            comp = head.group(1)
            continue
        if " = " not in line or comp is None:
            continue
        total += 1
        m = re.search(r"stack_frame_id=(\d+)", line)
        f, fn, ln = table.get(int(m.group(1)), ("(no source)", "", 0)) if m else ("(no source)", "", 0)
        by_file[f] += 1
        by_func[f"{f} {fn}"] += 1
        by_line[f"{f}:{ln} {fn.split('.')[-1]}"] += 1
        kernels[f"{f}:{ln} {fn.split('.')[-1]}"].add(comp)
    return total, by_file, by_func, by_line, kernels


def build_run_text(agent: str, variant: str):
    from elbow_jax.cli import train as train_cli
    from elbow_jax.cli import training

    training.configure_runtime_before_jax()
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_compilation_cache", False)
    cost = EXO_COST if variant == "exo" and agent in RATE_COST_LEARNERS else ()
    argv = ["--agent", agent, *TINY, *VARIANTS[variant], *cost, "--no-plots", "--no-compare"]
    spec = train_cli.resolve(train_cli.parse_args(argv))
    learner, config, hp = spec["learner"], spec["config"], spec["hparams"]
    sizes = training.chunk_sizes(0, config.n_episodes, spec["chunk_episodes"])
    _, init, run = learner.make_train(config)
    state = jax.eval_shape(init, jax.random.PRNGKey(0), hp)
    t0 = time.process_time()
    lowered = jax.jit(run, static_argnums=3).lower(state, hp, jnp.int32(0), max(sizes))
    t1 = time.process_time()
    text = lowered.compile().as_text()
    return text, t1 - t0, time.process_time() - t1


def main(argv=None) -> int:
    import elbow_jax.agents as agents

    p = OneLineParser(description=__doc__.splitlines()[0])
    p.add_argument("--agent", required=True, choices=agents.names())
    p.add_argument("--variant", default="exo", choices=list(VARIANTS))
    p.add_argument("--top", type=int, default=25, help="rows per table")
    p.add_argument("--out", type=Path, default=None, help="also write the optimized HLO text here")
    args = p.parse_args(argv)
    if args.top < 1:
        p.error("--top must be >= 1")
    text, lower_cpu_s, compile_cpu_s = build_run_text(args.agent, args.variant)
    if args.out is not None:
        fd, tmp = tempfile.mkstemp(dir=args.out.parent or ".", prefix=".hlo_")
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, args.out)
    total, by_file, by_func, by_line, kernels = attribute(text)
    print(f"{args.agent} / {args.variant}: run lowered in {lower_cpu_s:.2f} CPU s, compiled in {compile_cpu_s:.2f} "
          f"CPU s; {total:,} optimized HLO instructions")
    for title, counter in (("file", by_file), ("function", by_func)):
        print(f"\nby {title}:")
        for k, n in counter.most_common(args.top):
            print(f"{n:7,d}  {k}")
    print("\nby line (in N computations: the kernels holding its ops):")
    for k, n in by_line.most_common(args.top):
        print(f"{n:7,d}  in {len(kernels[k]):4d}  {k}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
