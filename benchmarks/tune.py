"""Tune a learner: a grid of settings x seeds through the sweep machinery, each setting scored by seeds to quality.

``--agent NAME`` and the flags of ``sweep.py --agent NAME`` (:mod:`elbow_jax.cli.sweep.flags`): traced settings
as comma lists (``--lr-actor 1e-3,3e-4``), all of one static config trained by one vmapped compile over settings
and seeds (run = point · seeds + seed, trained from ``PRNGKey(seed)``, bit-equal to ``train.py``'s run of that
seed). Static ``Config`` fields may list alternatives too (``--critic-layernorm 0,1``, tuples separated by ``/``:
``--hidden 64,64/128,128``): each combination is one more sweep, one more compile.

Each setting is scored as ``benchmarks/time_to_quality.py`` scores a learner (its helpers, in ``_common``):
the number of seeds whose in-scan greedy evaluation reaches **and keeps** (to the end of training) an MSTE
within ``--tolerance`` (2 %) of the family's yardstick on that setting's env (value iteration on the torque
levels for discrete learners, trajectory optimisation for continuous ones), and the median over seeds of the
last evaluation's MSTE. Prints a table (best first: most seeds, then the lowest median) and writes
``benchmarks/results/tune_<agent>.json`` atomically (``--results`` elsewhere).

    python benchmarks/tune.py --agent td3 --lr-actor 1e-3,3e-4 --critic-layernorm 0,1
    python benchmarks/tune.py --agent sac --lr 3e-4,1e-3 --seeds 5
    python benchmarks/tune.py --agent td3 --quick        # tiny budget, 2 seeds: checks the script

Defaults: 5 seeds (sweep.py's are 4). ``--quick``: 2 seeds unless ``--seeds``, 20 episodes (replay learners)
or 40 iterations unless ``--episodes``, a coarse value-iteration grid and 50 trajopt iterations. Bad flags:
one line on stderr, exit status 2.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

from _common import (RESULTS_DIR, OneLineParser, family, log, machine_info, median, package_versions,  # noqa: E402
                     reach_and_keep, write_atomic, yardstick_mste)

#: sweep.py's execution flags that have no meaning here (tune.py trains in this process and keeps no folder).
_REFUSED = ("--out", "--resume", "--ray", "--ray-cpus-per-task", "--workers")


class UsageError(Exception):
    """Bad command-line input: one line on stderr, exit status 2."""


def _split_flags(argv: list[str]) -> list[tuple[str, str | None]]:
    """``[(flag, value)]`` of ``argv`` (``--flag=value`` and ``--flag value``); a bare flag has value None."""
    out, i = [], 0
    while i < len(argv):
        tok = argv[i]
        if not tok.startswith("--"):
            raise UsageError(f"unexpected argument {tok!r}")
        if "=" in tok:
            out.append(tuple(tok.split("=", 1)))
        elif i + 1 < len(argv) and not argv[i + 1].startswith("--"):
            out.append((tok, argv[i + 1]))
            i += 1
        else:
            out.append((tok, None))
        i += 1
    return out


def static_variants(agent: str, argv: list[str]) -> list[list[str]]:
    """One sweep.py argv per combination of the static alternatives in ``argv`` (``,`` or, for tuples, ``/``)."""
    from elbow_jax.cli.sweep.flags import _config_fields

    static = {flag: default for _, flag, default in _config_fields(agent)}
    choices = []
    for flag, value in _split_flags(argv):
        if flag in _REFUSED:
            raise UsageError(f"{flag} is sweep.py's: tune.py trains in this process and keeps no run folder")
        if flag in static and value is not None:
            alts = value.split("/") if isinstance(static[flag], tuple) else value.split(",")
            choices.append([(flag, a) for a in alts])
        else:
            choices.append([(flag, value)])
    # flag=value keeps a negative value (--target-entropy=-3,-6) a value for argparse
    return [[f if v is None else f"{f}={v}" for f, v in combo] for combo in itertools.product(*choices)]


def _spec(agent: str, argv: list[str], quick: bool):
    """The resolved :class:`~elbow_jax.cli.sweep.grid.SweepSpec` of one sweep.py argv (5 seeds by default)."""
    import elbow_jax.agents as agents
    from elbow_jax.cli.sweep import flags

    given = {f for f, _ in _split_flags(argv)}
    extra = [] if "--seeds" in given else ["--seeds", "2" if quick else "5"]
    if quick and "--episodes" not in given:
        replay = "buffer_size" in {f.name for f in dataclasses.fields(agents.get(agent).Config)}
        extra += ["--episodes", "20" if replay else "40"]
    try:
        args = flags.build_parser(agent).parse_args(["--agent", agent, *argv, *extra])
        return flags.spec_from_args(args, agent), args
    except flags.UsageError as exc:
        raise UsageError(str(exc)) from None


def _static_label(spec, agent: str) -> dict:
    """The spec's static fields that differ from the learner's defaults (what a variant changed)."""
    import elbow_jax.agents as agents

    base = agents.get(agent).config()
    return {f.name: getattr(spec.config, f.name) for f in dataclasses.fields(spec.config)
            if getattr(spec.config, f.name) != getattr(base, f.name) and f.name != "max_actions"}


def env_of(spec, point: dict):
    """The ``EnvParams`` a grid point's runs train on."""
    from elbow_jax.cli.sweep.grid import point_hparams

    return point_hparams(spec.config, point, spec.learner, spec.task).env


def _yardstick(spec, point: dict, cache: dict, quick: bool) -> float:
    """The family's yardstick MSTE on ``point``'s env (memoized on the env's fields)."""
    import elbow_jax.agents as agents

    env = env_of(spec, point)
    fam = family(agents.get(spec.learner), spec.config)
    key = (fam, repr(env))
    if key not in cache:
        cache[key] = yardstick_mste(env, fam, quick)
        log(f"yardstick ({fam}) of {dict((k, point[k]) for k in spec.varied())}: MSTE {cache[key]:.5f}")
    return cache[key]


def score_sweep(spec, result, tolerance: float, cache: dict, quick: bool) -> list[dict]:
    """One row per grid point: seeds reaching and keeping, per-seed final and best MSTE, the yardstick."""
    import numpy as np

    from elbow_jax.cli.sweep.grid import grid_points

    ev = np.asarray(result.histories["eval_mste"])
    rows_of_eval = np.where(~np.isnan(ev[0]))[0]
    static = _static_label(spec, spec.learner)
    varied = spec.varied()
    out = []
    for p, point in enumerate(grid_points(spec.grid, spec.learner, spec.config)):
        runs = [r for r in result.rows if r["point"] == p]
        ys = _yardstick(spec, point, cache, quick)
        target = ys * (1 + tolerance)
        kept, curves = [], []
        for r in runs:
            curve = ev[r["run"], rows_of_eval].tolist()
            curves.append(curve)
            j = reach_and_keep(rows_of_eval.tolist(), curve, target)
            kept.append(None if j is None else int(rows_of_eval[j]))
        finals = [float(ev[r["run"], rows_of_eval[-1]]) for r in runs]
        out.append({"setting": {**{k: point[k] for k in varied}, **static}, "point": point, "static": static,
                    "yardstick": ys, "target": target, "seeds": len(runs),
                    "reached": sum(k is not None for k in kept), "reach_episode": kept,
                    "final_mste": finals, "median_final_mste": median(finals),
                    "best_mste": [r.get("best_mste") for r in runs],
                    "median_best_mste": median([r.get("best_mste") for r in runs]),
                    # per-seed in-scan greedy MSTE at each evaluation: reach-then-lose vs never-reach
                    "eval_rows": rows_of_eval.tolist(), "eval_mste": curves})
    return out


def render(rows: list[dict], tolerance: float) -> str:
    """The table, best setting first (most seeds reaching and keeping, then the lowest median final MSTE)."""
    lines = [f"| setting | reach and keep {tolerance:.0%} | median final MSTE (rad²) | gap | per-seed final | "
             "median best-params MSTE |", "|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: (-r["reached"], r["median_final_mste"])):
        label = ", ".join(f"{k}={v}" for k, v in r["setting"].items()) or "defaults"
        lines.append(f"| {label} | {r['reached']}/{r['seeds']} | {r['median_final_mste']:.5f} | "
                     f"{r['median_final_mste'] / r['yardstick'] - 1:+.1%} | "
                     f"{' '.join(f'{x:.4f}' for x in r['final_mste'])} | {r['median_best_mste']:.5f} |")
    return "\n".join(lines)


def _parse(argv: list[str]):
    parser = OneLineParser(prog="tune.py", description=__doc__.split("\n")[0], allow_abbrev=False)
    parser.add_argument("--agent", required=True, help="the learner (registry name)")
    parser.add_argument("--quick", action="store_true", help="tiny budget and 2 seeds (numbers meaningless)")
    parser.add_argument("--tolerance", type=float, default=0.02, help="reach within this fraction (default 0.02)")
    parser.add_argument("--results", type=Path, default=None, help="JSON path [results/tune_<agent>.json]")
    args, rest = parser.parse_known_args(argv)
    if not 0 <= args.tolerance < 1:
        parser.error(f"--tolerance must be in [0, 1), got {args.tolerance}")
    return args, rest


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args, rest = _parse(argv)
    from elbow_jax.cli.sweep.hostdev import configure_host_devices, devices_from_argv

    configure_host_devices(devices_from_argv(rest))
    import elbow_jax.agents as agents

    if args.agent not in agents.names():
        print(f"tune.py: error: --agent {args.agent!r}: choose one of {', '.join(agents.names())}", file=sys.stderr)
        return 2
    try:
        specs = [_spec(args.agent, v, args.quick) for v in static_variants(args.agent, rest)]
    except UsageError as exc:
        print(f"tune.py: error: {exc}", file=sys.stderr)
        return 2
    import jax

    from elbow_jax.cli.sweep import run_sweep
    from elbow_jax.cli.sweep.cli import enable_compilation_cache

    enable_compilation_cache()
    res = {"agent": args.agent, "command": ["benchmarks/tune.py", *argv], "quick": args.quick,
           "tolerance": args.tolerance, "machine": machine_info(), "versions": package_versions(("jax", "jaxlib")),
           "started": time.strftime("%Y-%m-%d %H:%M:%S"), "sweeps": [], "settings": []}
    cache: dict = {}
    for spec, sweep_args in specs:
        n = len(jax.devices()) if sweep_args.devices is None else sweep_args.devices
        result = run_sweep(spec, None, devices=jax.devices()[:n], max_batch=sweep_args.max_batch, progress=False)
        res["sweeps"].append({"static": {k: repr(v) for k, v in _static_label(spec, args.agent).items()},
                              "runs": len(result.rows), "timings": result.timings, "config": repr(spec.config)})
        log(f"sweep of {len(result.rows)} runs: {result.timings.get('compile_s', 0):.1f} s compile, "
            f"{sum(result.timings['train_s']):.1f} s training (preliminary on a loaded machine)")
        res["settings"] += score_sweep(spec, result, args.tolerance, cache, args.quick)
    res["finished"] = time.strftime("%Y-%m-%d %H:%M:%S")
    res["load_at_end"] = machine_info()["load_avg_1_5_15"]
    print(render(res["settings"], args.tolerance))
    out = args.results or RESULTS_DIR / f"tune_{args.agent}.json"
    write_atomic(out, json.dumps(res, indent=1, default=repr) + "\n")
    log(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
