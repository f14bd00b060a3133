"""The tables, targets and outputs of ``benchmarks/time_to_quality.py``: the summary per learner, the markdown
report (and its targets), the JSON and the figure, and the README sweep's report. Imported by that script."""

from __future__ import annotations

import json
import math
from pathlib import Path

from _common import log, machine_info, reach_and_keep  # noqa: E402
from _common import median as _median  # noqa: E402

FIGURE = Path(__file__).resolve().parents[1] / "docs" / "time_to_quality.png"


def _finite(x):
    return None if x is None or math.isinf(x) or math.isnan(x) else x


def yardstick_of(res, fam) -> float:
    return res["yardsticks"]["vi"]["1,11"] if fam == "discrete" else res["yardsticks"]["trajopt"]


def summarize(res) -> list[dict]:
    out = []
    tol = res["tolerance"]
    for r in res["ours"]:
        ys = yardstick_of(res, r["family"])
        target = ys * (1 + tol)
        steps, secs, cpus = [], [], []
        for mstes, walls, cs in zip(r["eval_mste"], r["eval_wall_s"], r["eval_cpu_s"]):
            j = reach_and_keep(r["eval_rows"], mstes, target)
            steps.append(None if j is None else (r["eval_rows"][j] + 1) * r["env_steps_per_row"] + r["warmup_env_steps"])
            secs.append(None if j is None else walls[j])
            cpus.append(None if j is None else cs[j])
        out.append({"label": r["label"], "family": r["family"], "yardstick": ys, "target": target,
                    "wall": _median(r["wall_s"]), "cpu": _median(r["cpu_s"]), "compile": r["compile_s"],
                    "env_steps": r["env_steps"], "reached": sum(s is not None for s in steps), "seeds": len(steps),
                    # medians over all seeds, a seed that never gets there counting as infinitely late
                    "steps_to": _finite(_median([math.inf if s is None else s for s in steps])),
                    "secs_to": _finite(_median([math.inf if s is None else s for s in secs])),
                    "cpu_to": _finite(_median([math.inf if s is None else s for s in cpus])),
                    "steps_all": steps, "secs_all": secs, "cpus_all": cpus,
                    "final": _median(r["final_mste"]), "best": _median(r["best_mste"]),
                    "finals": r["final_mste"], "load": r.get("load_after")})
    return out


def render(res) -> str:
    m, v = res["machine"], res["versions"]
    tol = res["tolerance"]
    ys = res["yardsticks"]
    lines = [f"# Time to quality ({'quick' if res['quick'] else 'default'} budgets, {res['seeds']} seeds)", "",
             f"Machine: {m['cpu']}, {m['usable_cores']} usable cores, load average at start {m['load_avg_1_5_15']}, "
             f"at end {res['load_at_end']}; {m['os']}; Python {m['python']}; "
             + ", ".join(f"{k} {val}" for k, val in v.items() if val) + f". Run {res['started']} - {res['finished']}.",
             "", f"Yardsticks (greedy MSTE from rest, rad²): value iteration on 11 levels {ys['vi']['1,11']:.5f} "
             f"(discrete learners), trajectory optimisation {ys['trajopt']:.5f} (continuous learners). 'Reach and keep': "
             f"the first in-scan greedy evaluation from which every later one is within {tol:.0%} of the yardstick. "
             "Wall = training only (compile apart), median over seeds; each learner ran in its own process "
             "(`configure_cpu(single_run=True)`), seeds one after another. Env steps count every env's transitions "
             "(PPO/PQN: plus the stagger warm-up)."
             + (f" Seeds {res['first_seed']}-{res['first_seed'] + res['seeds'] - 1}." if res.get("first_seed") else "")
             + (f" Overrides (`--set`): {', '.join(res['overrides'])}." if res.get("overrides") else ""), "",
             "| learner | env steps (total) | train wall (s) | train CPU (s) | compile (s) | seeds reaching and keeping | "
             "env steps to reach and keep (median) | wall s to reach and keep (median) | CPU s to reach and keep (median) | "
             "final greedy MSTE (median) | load after |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    summ = summarize(res)
    for s in summ:
        to = "-" if s["steps_to"] is None else f"{s['steps_to']:,.0f}"
        sec = "-" if s["secs_to"] is None else f"{s['secs_to']:.2f}"
        cpu = "-" if s["cpu_to"] is None else f"{s['cpu_to']:.2f}"
        lines.append(f"| {s['label']} | {s['env_steps']:,} | {s['wall']:.2f} | {s['cpu']:.2f} | {s['compile']:.1f} | "
                     f"{s['reached']}/{s['seeds']} | {to} | {sec} | {cpu} | {s['final']:.4f} | {s['load']:.1f} |")
    lines.append("")
    lines.append("Per seed (seconds to reach and keep; '-' never): " + "; ".join(
        f"{s['label']}: " + ", ".join("-" if x is None else f"{x:.2f}" for x in s["secs_all"]) for s in summ))
    lines.append("")
    peers = res.get("peers") or {}
    if peers:
        lines += ["## Peers at the same env steps", "",
                  "| implementation | env steps | train wall (s, median) | train CPU (s) | compile (s) | final greedy MSTE "
                  "(median) | ours (wall, MSTE) | speed-up |", "|---|---|---|---|---|---|---|---|"]
        ours = {s["label"]: s for s in summ}
        for name, p in peers.items():
            mine = ours.get("PQN") if "pqn" in name else ours.get("PPO discrete")
            if isinstance(p, dict) and "error" in p:
                lines.append(f"| {name} | - | failed: {p['error'][:120]} | | | | | |")
                continue
            if isinstance(p, list):
                if not p:
                    continue
                wall, cpu, comp = _median([x["wall_s"] for x in p]), _median([x["cpu_s"] for x in p]), "-"
                final, steps = _median([x["mste"] for x in p]), p[0]["env_steps"]
                n = len(p)
            else:
                wall, cpu, comp = _median(p["wall_s"]), _median(p["cpu_s"]), f"{p['compile_s']:.1f}"
                final, steps, n = _median([c[-1] for c in p["eval_mste"]]), p["env_steps"], len(p["wall_s"])
            ratio = "-" if mine is None else f"{wall / mine['wall']:.1f}x"
            ours_cell = "-" if mine is None else f"{mine['wall']:.2f} s, {mine['final']:.4f}"
            lines.append(f"| {name} ({n} seeds) | {steps:,} | {wall:.2f} | {cpu:.2f} | {comp} | {final:.4f} | "
                         f"{ours_cell} | {ratio} |")
        lines.append("")
    lines += ["## Targets", ""] + [f"- {t}" for t in targets(res, summ)] + [""]
    return "\n".join(lines)


def targets(res, summ) -> list[str]:
    out = []
    by = {s["label"]: s for s in summ}
    for label in ("PPO discrete", "PPO continuous", "PQN"):
        s = by.get(label)
        if s is None:
            continue
        ok = s["secs_to"] is not None and s["secs_to"] <= 2.0
        secs = "-" if s["secs_to"] is None else f"{s['secs_to']:.2f} s wall"
        cpu = "" if s["cpu_to"] is None else f" ({s['cpu_to']:.2f} s CPU)"
        out.append(f"{label}: reach and keep within {res['tolerance']:.0%} of {s['yardstick']:.4f} in <= 2 s of training "
                   f"(median of {s['seeds']}): {s['reached']}/{s['seeds']} seeds, median {secs}{cpu}: "
                   f"{'met' if ok else 'NOT met'} on wall time"
                   + ("" if s["cpu_to"] is None else f", {'met' if s['cpu_to'] <= 2.0 else 'NOT met'} on CPU time"))
    peers = res.get("peers") or {}
    for name, mine_label, factor in (("sb3 ppo", "PPO discrete", 10.0), ("rejax ppo", "PPO discrete", 2.0),
                                     ("rejax pqn", "PQN", 2.0)):
        p, mine = peers.get(name), by.get(mine_label)
        if not p or mine is None or (isinstance(p, dict) and "error" in p):
            continue
        if isinstance(p, list):
            wall, final = _median([x["wall_s"] for x in p]), _median([x["mste"] for x in p])
        else:
            wall, final = _median(p["wall_s"]), _median([c[-1] for c in p["eval_mste"]])
        speed = wall / mine["wall"]
        ok = speed >= factor and mine["final"] <= final
        out.append(f"{mine_label} vs {name} at equal env steps: {speed:.1f}x faster (target >= {factor:g}x), median "
                   f"MSTE {mine['final']:.4f} vs {final:.4f} (target: equal or better): {'met' if ok else 'NOT met'}")
    return out


def write_outputs(res, out: Path, figure: Path = FIGURE) -> None:
    from elbow_jax.io import write_text_atomic

    report = render(res)
    print(report)
    write_text_atomic(out, report + "\n")
    write_text_atomic(out.with_suffix(".json"), json.dumps(res, indent=1) + "\n")
    try:
        from elbow_jax.evaluation.plots.time_to_quality import plot_time_to_quality

        plot_time_to_quality(res, figure)
        log(f"wrote {figure}")
    except Exception as err:  # the table is the result; a figure failure is reported, not fatal
        log(f"figure not written: {err}")
    log(f"wrote {out} and {out.with_suffix('.json')}")


def sweep_render(r: dict, ys: dict, tol: float) -> str:
    m = machine_info()
    lines = ["# README sweep with PQN: alpha 1,10 x n_actions 11,21 x 4 seeds (16 runs, one vmapped call)", "",
             f"Machine: {m['cpu']}, {m['usable_cores']} usable cores, load average {m['load_avg_1_5_15']}. "
             "One unsharded program, `jax.jit(jax.vmap(pqn.make_train(cfg)[0]))` over the 16 "
             "(key, hparams) pairs (`sweep.py --agent pqn` shards the same grid over the cores), "
             f"{r['config']}; {r['env_steps_per_run']:,} env steps per run.", "",
             f"Compile {r['compile_s']:.1f} s; training {r['wall_s']:.2f} s wall, {r['cpu_s']:.2f} s CPU "
             "(target <= 20 s).", "",
             "| alpha | n_actions | value-iteration optimum (rad²) | median greedy MSTE, best params (rad²) | gap | "
             f"within {tol:.0%} | median final-iteration greedy MSTE |", "|---|---|---|---|---|---|---|"]
    all_ok = True
    for i, ((a, n), row) in enumerate(zip(r["settings"], r["mste"])):
        opt = ys["vi"][f"{a:g},{n}"]
        med = _median(row)
        ok = med <= opt * (1 + tol)
        all_ok &= ok
        fin = _median(r["final_mste"][i]) if "final_mste" in r else float("nan")
        lines.append(f"| {a:g} | {n} | {opt:.5f} | {med:.5f} ({', '.join(f'{x:.4f}' for x in row)}) | "
                     f"{med / opt - 1:+.1%} | {'yes' if ok else 'no'} | {fin:.5f} |")
    lines += ["", f"Target: <= 20 s of training with every setting's median within {tol:.0%}: "
              f"{'met' if (all_ok and r['wall_s'] <= 20) else 'NOT met'}.", ""]
    return "\n".join(lines)
