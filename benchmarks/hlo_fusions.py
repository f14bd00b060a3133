"""XLA:CPU kernels of one learner's training program, loop body by loop body (issue 22, item 1).

Compiles ``jax.jit(train)`` of a registered learner (``--agent``, default ``dqn`` at its paper config, two
episodes: loop lengths do not change the program) and walks the optimized HLO (``compiled.as_text()``) from the
entry through every ``while`` body and ``conditional`` branch. For each computation it counts the kernels XLA:CPU
launches there: fusions by kind (``kLoop``: elementwise and data movement; ``kCustom``: the XNNPACK matmul
fusions; ``kOutput``/``kInput``), unfused ``dot``s and ``copy``s. For the DQN the step loop's body is the
per-env-step work and its learning branch is one gradient update (forward, backward, Adam, the target copy).

    python benchmarks/hlo_fusions.py                    # the paper-config DQN
    python benchmarks/hlo_fusions.py --agent pqn --min 5
    python benchmarks/hlo_fusions.py --list update      # also list the kernels of computations matching 'update'
    python benchmarks/hlo_fusions.py --agent pqn --runs 8 --max-actions 21   # one device's share of the README sweep

``--runs N`` compiles ``jax.vmap(train)`` over N runs (N seeds of the default hparams), the layout a sweep runs
on each device (the README sweep: 16 runs on 2 devices, 8 each, ``max_actions`` 21); its counts can differ from
the single run's, since XLA fuses the batched shapes differently.

Prints the call tree (computations with at least ``--min`` kernels); nothing is written.
"""

from __future__ import annotations

import argparse
import collections
import re
import sys

CALLS = re.compile(r"\s(while|conditional|call)\(")


def parse_computations(hlo_text: str) -> dict[str, list[str]]:
    """``{computation name: its instruction lines}`` of an optimized HLO module's text."""
    comps, current = {}, None
    for line in hlo_text.splitlines():
        m = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$", line)
        if m and not line.startswith(" "):
            current = m.group(1)
            comps[current] = []
        elif current and line.startswith("  "):
            comps[current].append(line.split(", metadata=")[0])
    return comps


def kernels(lines: list[str]) -> collections.Counter:
    """Kernel counts of one computation: ``fusion:<kind>``, ``dot``, ``copy``, ``custom-call``."""
    out = collections.Counter()
    for line in lines:
        m = re.search(r"\s(fusion|dot|copy|custom-call)\(", line)
        if m:
            kind = re.search(r"kind=(\w+)", line) if m.group(1) == "fusion" else None
            out[f"fusion:{kind.group(1)}" if kind else m.group(1)] += 1
    return out


def children(lines: list[str]) -> list[tuple[str, str]]:
    """``(how, computation)`` pairs that a computation runs: ``while`` bodies, ``conditional`` branches, ``call``s."""
    out = []
    for line in lines:
        m = CALLS.search(line)
        if not m:
            continue
        if m.group(1) == "while":
            out.append(("while body", re.search(r"body=%?([\w.\-]+)", line).group(1)))
        elif m.group(1) == "call":
            out.append(("call", re.search(r"to_apply=%?([\w.\-]+)", line).group(1)))
        else:
            branches = re.search(r"branch_computations=\{([^}]*)\}", line)
            names = ([b.strip().lstrip("%") for b in branches.group(1).split(",")] if branches else
                     [re.search(rf"{k}_computation=%?([\w.\-]+)", line).group(1) for k in ("true", "false")])
            out += [(f"branch {i}", n) for i, n in enumerate(names)]
    return out


def tree(comps: dict, name: str, min_kernels: int, depth: int = 0, how: str = "entry") -> list[str]:
    k = kernels(comps.get(name, []))
    total = sum(k.values())
    lines = []
    if total >= min_kernels or depth == 0:
        detail = ", ".join(f"{kind} {n}" for kind, n in sorted(k.items()))
        lines.append(f"{'  ' * depth}{how}: {name}: {total} kernels ({detail})")
    for sub_how, sub in children(comps.get(name, [])):
        lines += tree(comps, sub, min_kernels, depth + 1, sub_how)
    return lines


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--agent", default="dqn", help="a registered learner (default dqn, the paper config)")
    p.add_argument("--min", type=int, default=10, help="show computations with at least this many kernels")
    p.add_argument("--list", default=None, metavar="SUBSTRING", help="list each kernel of matching computations")
    p.add_argument("--runs", type=int, default=0, help="vmap train over this many runs (0: one, unbatched)")
    p.add_argument("--max-actions", type=int, default=0, help="the config's max_actions (discrete learners; 0: default)")
    args = p.parse_args(argv)
    if args.runs < 0 or args.max_actions < 0:
        print("error: --runs and --max-actions must be >= 0", file=sys.stderr)
        return 2
    import jax

    import elbow_jax.agents as agents

    if args.agent not in agents.names():
        print(f"error: unknown learner {args.agent!r}; choose from {', '.join(agents.names())}", file=sys.stderr)
        return 2
    learner = agents.get(args.agent)
    if args.max_actions and not hasattr(learner.config(n_episodes=2), "max_actions"):
        print(f"error: --max-actions: {args.agent} is not a discrete learner", file=sys.stderr)
        return 2
    config = learner.config(n_episodes=2, **({"max_actions": args.max_actions} if args.max_actions else {}))
    train = learner.make_train(config)[0]
    hparams = learner.make_hparams(config)
    if args.runs:
        keys = jax.random.split(jax.random.PRNGKey(0), args.runs)
        hparams = jax.tree.map(lambda x: jax.numpy.stack([jax.numpy.asarray(x)] * args.runs), hparams)
        train = jax.vmap(train)
        lowered = jax.jit(train).lower(keys, hparams)
    else:
        lowered = jax.jit(train).lower(jax.random.PRNGKey(0), hparams)
    text = lowered.compile().as_text()
    comps = parse_computations(text)
    entry = next(c for c in comps if c.startswith("main"))
    print("\n".join(tree(comps, entry, args.min)))
    for name in (c for c in comps if args.list and args.list in c):
        print(f"\n{name}:")
        print("\n".join(f"  {ln.strip()[:160]}" for ln in comps[name] if kernels([ln])))
    return 0


if __name__ == "__main__":
    sys.exit(main())
