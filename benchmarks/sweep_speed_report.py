"""The FLOP count of a DQN step and the report of ``benchmarks/sweep_speed.py``: the base table (runs, rates
against the measured product rate), the backends', the scaling and the learners' sections. Imported by that
script (and :func:`step_flops` by ``train_speed.py`` and ``profile_sweep.py``)."""

from __future__ import annotations

import math


def step_flops(hidden, max_actions, batch_size, n_envs=1, updates_per_step=1, double_dqn=False) -> dict:
    """FLOPs of one env step of the DQN, counted from its matrix products (biases, ReLU, Adam included).

    A forward pass of ``b`` samples costs ``2·b·Σ in·out + 2·b·Σ out`` (products and
    bias/ReLU); a gradient update runs the online net forward and backward (about
    3 forward passes) on the minibatch and the target net forward once on s' (one
    more with Double DQN), then Adam (about 12 FLOPs per parameter).
    """
    widths = (3, *hidden, max_actions)
    macs = sum(i * o for i, o in zip(widths[:-1], widths[1:]))
    outs = sum(widths[1:])
    n_par = macs + outs

    def fwd(b):
        return 2 * b * macs + 2 * b * outs

    act = fwd(n_envs)
    update = fwd(batch_size) * (3 + 1 + (1 if double_dqn else 0)) + 12 * n_par
    return {"act": act, "update": update, "per_learning_step": act + updates_per_step * update, "n_params": n_par}


def _render_backends(res) -> list:
    import numpy as np

    b = {k: [dict(x) for x in v] for k, v in res["backends"].items()}
    for x in b["single"]:  # the single worker times its training call; wall = compile + that call
        x.update(train_s=x["wall_s"][0], wall_s=x["compile_s"] + x["wall_s"][0], mste_mean=x["mste"][0],
                 n_batches=1)
    one = np.median([w["train_s"] for w in b["single"]])
    lines = [f"### Backends: the README sweep ({res['backend_episodes']} episodes x 300 steps, 16 runs) and one "
             f"paper-config run, alternated {len(b['single'])} times", "",
             "Median [min-max] over the repeats; train = the training calls only (per batch, summed), wall = the "
             "whole call (worker start, compile, training, evaluation; Ray's start included).", "",
             "| case | batches x runs | compile (s) | train (s) | wall (s) | sweep train / one run's | "
             "greedy MSTE (mean) |", "|---|---|---|---|---|---|---|"]

    def cell(xs):
        return f"{np.median(xs):.1f} [{min(xs):.1f}-{max(xs):.1f}]"

    for name, ws in b.items():
        w = ws[0]
        shape = "-" if name == "single" else f"{w['n_batches']} x {w['batch_size']}"
        trains = [x["train_s"] / (x["n_batches"] if name in ("processes", "ray") else 1) for x in ws]
        ratio = "-" if name == "single" else f"{np.median(trains) / one:.2f}x"
        mste = w["mste_mean"]
        lines.append(f"| {name} | {shape} | {cell([x['compile_s'] for x in ws])} | {cell(trains)} | "
                     f"{cell([x['wall_s'] for x in ws])} | {ratio} | {mste:.6g} |")
    walls = {k: np.median([x["wall_s"] for x in v]) for k, v in b.items()}
    same = len({round(b[k][0]["mste_mean"], 12) for k in ("in-process", "processes", "ray")}) == 1
    lines += ["", "Train of processes and Ray: one batch's (the batches run at the same time). "
              f"Ray wall / in-process wall: {walls['ray'] / walls['in-process']:.2f}, Ray / processes: "
              f"{walls['ray'] / walls['processes']:.2f} (target <= 1.15); processes / in-process: "
              f"{walls['processes'] / walls['in-process']:.2f}; results identical across backends: {same}.", ""]
    return lines


def render_extra(res: dict) -> str:
    """The scaling, Ray and learner tables (whichever were measured)."""
    lines = []
    if "scale" in res:
        ref = res["scale"][0]
        ref_per_run = ref["train_s"] / ref["runs"]
        lines += [f"### Scaling: sweeps of paper-config runs ({res['scale_episodes']} episodes each)", "",
                  "Load average at the start: " + str(res["machine"]["load_avg_1_5_15"]) + ".", "",
                  "| runs | batches x runs | estimate per batch (MB) | train (s) | wall (s) | train per run (s) | "
                  "vs 16 runs | peak RSS (MB) | chunk compiles | plan |", "|---|---|---|---|---|---|---|---|---|---|"]
        for w in res["scale"]:
            per_run = w["train_s"] / w["runs"]
            plan = (w.get("plan") or [""])[0].split("; ", 1)[-1]
            lines.append(f"| {w['runs']} | {w['n_batches']} x {w['batch_size']} | {w['estimate_mb']:.0f} | "
                         f"{w['train_s']:.1f} | {w['wall_s']:.1f} | {per_run:.2f} | {per_run / ref_per_run:.2f}x | "
                         f"{w['peak_rss_mb']:.0f} | {w['lowerings']} | {plan} |")
        lines.append("")
    if "ray" in res:
        r, loc = res["ray"], res["ray_local"]
        same = r["mste_mean"] == loc["mste_mean"] and r["best_mste_median"] == loc["best_mste_median"]
        lines += [f"### Ray: the README sweep ({res['ray_episodes']} episodes) on a local Ray instance against the "
                  "local backend (same run)", "",
                  "| backend | batches x runs | train (s) | wall incl. start (s) | greedy MSTE (mean) |",
                  "|---|---|---|---|---|",
                  f"| local | {loc['n_batches']} x {loc['batch_size']} | {loc['train_s']:.1f} | {loc['wall_s']:.1f} | "
                  f"{loc['mste_mean']:.6g} |",
                  f"| ray | {r['n_batches']} x {r['batch_size']} | {r['train_s']:.1f} | {r['wall_s']:.1f} | "
                  f"{r['mste_mean']:.6g} |", "",
                  f"Ray wall / local wall: {r['wall_s'] / loc['wall_s']:.2f} (target <= 1.15: "
                  f"{'met' if r['wall_s'] <= 1.15 * loc['wall_s'] else 'NOT met'}); results identical: {same}.", ""]
    if res.get("backends"):
        lines += _render_backends(res)
    if res.get("learners"):
        lines += ["### Other learners: 4 seeds at their default config", "",
                  "| learner | episodes | train (s) | train per run (s) | wall (s) | median best-params MSTE (rad²) | "
                  "peak RSS (MB) |", "|---|---|---|---|---|---|---|"]
        for w in res["learners"]:
            if "error" in w:
                lines.append(f"| {w['learner']} | failed: {w['error']} | | | | | |")
                continue
            lines.append(f"| {w['learner']} | {w['episodes']} | {w['train_s']:.1f} | {w['train_s'] / w['runs']:.2f} | "
                         f"{w['wall_s']:.1f} | {w['best_mste_median']:.4g} | {w['peak_rss_mb']:.0f} |")
        lines.append("")
    return "\n".join(lines)


def _mean(xs):
    xs = [x for x in xs if x is not None and not math.isnan(x)]
    return sum(xs) / len(xs) if xs else float("nan")


def _gflops(res: dict, w: dict, max_actions: int, n_envs: int = 1) -> float:
    """Achieved GFLOP/s of the training steps of sweep worker ``w``."""
    from elbow_jax.agents.dqn import DQNConfig

    cfg = DQNConfig()
    fl = step_flops(cfg.hidden, max_actions, cfg.batch_size, n_envs)
    steps = w["episodes"] * res["steps"]
    learning_starts = 200 if res["quick"] else cfg.learning_starts
    learn_steps = max(0, steps - math.ceil(learning_starts / n_envs))
    total = w["runs"] * (steps * fl["act"] + learn_steps * fl["update"])
    return total / w["train_s"] / 1e9


def render(res: dict) -> str:
    if "single" not in res:
        m = res["machine"]
        return (f"## Sweep speed: scaling, Ray, learners\n\nMachine: {m['cpu']}, {m['usable_cores']} usable cores, "
                f"load average at start {m['load_avg_1_5_15']}. Run {res['started']} - {res['finished']}.\n\n"
                + render_extra(res))
    return _render_base(res) + "\n" + render_extra(res)


def _render_base(res: dict) -> str:
    m, v = res["machine"], res["versions"]
    single, s16, seq = res["single"], res["sweep16"], res["sequential"]
    one_train = _mean(single["wall_s"])
    one_wall = single["compile_s"] + one_train
    seq_per_run = _mean(seq["wall_s"])
    seq16_train = 16 * seq_per_run
    seq_note = f"{seq['runs']} measured, x16/{seq['runs']} extrapolated" if seq["runs"] < 16 else "all 16 measured"
    lines = [f"## Sweep speed ({'quick' if res['quick'] else 'paper'} episode settings: {res['episodes']} episodes x "
             f"{res['steps']} steps)", "",
             f"Machine: {m['cpu']}, {m['usable_cores']} usable cores, load average at start {m['load_avg_1_5_15']}; "
             + ", ".join(f"{k} {val}" for k, val in v.items() if val and k in ("jax", "jaxlib", "flax", "optax"))
             + f". Run {res['started']} - {res['finished']}.", "",
             "Train = the training calls only; wall = the whole sweep call (init, compile, training, greedy "
             "evaluation); peak RSS = the process's maximum resident memory (JAX runtime included). Greedy MSTE in "
             "rad² (mean over the runs).", "",
             "| what | runs | devices | compile (s) | train (s) | wall (s) | runs/min (train) | peak RSS (MB) | "
             "chunk compiles | greedy MSTE |",
             "|---|---|---|---|---|---|---|---|---|---|"]

    def row(label, runs, devices, comp, train, wall, rss, compiles, mste):
        rate = runs / train * 60 if train else float("nan")
        lines.append(f"| {label} | {runs} | {devices} | {comp:.1f} | {train:.1f} | {wall:.1f} | {rate:.1f} | "
                     f"{rss:.0f} | {compiles} | {mste:.4f} |")

    row("one paper-config run (`jit(train)`, configure_cpu single run)", 1, single["devices"], single["compile_s"],
        one_train, one_wall, single["peak_rss_mb"], "-", _mean(single["mste"]))
    row("**README sweep, one call** (`run_sweep`)", s16["runs"], s16["devices"], s16["compile_s"], s16["train_s"],
        s16["wall_s"], s16["peak_rss_mb"], s16["lowerings"], s16["mste_mean"])
    if "sweep16_nproc1" in res:
        w = res["sweep16_nproc1"]
        row("README sweep, one call, PJRT_NPROC=1", w["runs"], w["devices"], w["compile_s"], w["train_s"],
            w["wall_s"], w["peak_rss_mb"], w["lowerings"], w["mste_mean"])
    row(f"the 16 runs one after another ({seq_note})", 16, seq["devices"], seq["compile_s"], seq16_train,
        seq["compile_s"] + seq16_train, seq["peak_rss_mb"], "-", _mean(seq["mste"]))
    for b in res["batches"]:
        row(f"batch of {b['runs']} (paper config{'' if res['batch_episodes'] == res['episodes'] else ', %d episodes' % res['batch_episodes']})",
            b["runs"], b["devices"], b["compile_s"], b["train_s"], b["wall_s"], b["peak_rss_mb"], b["lowerings"],
            b["mste_mean"])
    if "fast" in res:
        f = res["fast"]
        row(f"fast mode: README sweep, {f['n_envs']} envs/run, {f['episodes']} episodes", f["runs"], f["devices"],
            f["compile_s"], f["train_s"], f["wall_s"], f["peak_rss_mb"], f["lowerings"], f["mste_mean"])
    lines.append("")

    mr = res["machine_rates"]
    fl = step_flops((64, 64), 21, 64)
    g16 = _gflops(res, s16, 21)
    g1 = _gflops(res, {"episodes": res["episodes"], "runs": 1, "train_s": one_train}, 11)
    lines += ["Memory: the estimate (replay buffers dominate) was "
              f"{s16['estimate_mb']:.1f} MB for the 16-run sweep; the peak RSS above includes about "
              f"{s16['rss_after_import_mb']:.0f} MB of JAX runtime after imports.", "",
              f"FLOPs: one gradient update (batch 64, hidden 64-64, 21 outputs) is {fl['update'] / 1e6:.2f} MFLOP by "
              f"count, {mr['update_flops_xla'] / 1e6:.2f} MFLOP by XLA's cost analysis; greedy action "
              f"{fl['act'] / 1e3:.1f} kFLOP (XLA {mr['act_flops_xla'] / 1e3:.1f}). Achieved: "
              f"{g1:.2f} GFLOP/s for one run, {g16:.2f} GFLOP/s for the 16-run sweep; jitted float32 matmul on "
              f"this machine: {mr['matmul']['64']:.1f} GFLOP/s (64x64), {mr['matmul']['512']:.1f} GFLOP/s "
              f"(512x512), so the sweep reaches {100 * g16 / mr['matmul']['512']:.1f}% of the 512x512 rate "
              "(small matrices, per-op overhead bound).", ""]

    ratio = s16["train_s"] / one_train
    wall_ratio = s16["wall_s"] / one_wall
    checks = [f"16-run sweep train time {ratio:.1f}x one run (wall {wall_ratio:.1f}x incl. compile; target <= 6x): "
              f"{'met' if ratio <= 6 else 'NOT met'}",
              f"chunk compiles {s16['lowerings']} (target 1): {'met' if s16['lowerings'] == 1 else 'NOT met'}",
              f"vs 16 in a row {seq16_train / s16['train_s']:.1f}x faster (train)"]
    sb3 = res.get("sb3_per_run_s")
    if sb3:
        sp = 16 * sb3 / s16["wall_s"]
        checks.append(f"vs 16 sequential SB3 runs ({sb3:.1f} s each, {res['sb3_source']}): {sp:.0f}x faster "
                      f"(sweep wall incl. compile; target >= 100x): {'met' if sp >= 100 else 'NOT met'}")
        if "fast" in res:
            checks.append(f"fast mode vs 16 SB3 runs: {16 * sb3 / res['fast']['wall_s']:.0f}x")
    else:
        checks.append(f"SB3: {res['sb3_source']}")
    lines += ["Targets: " + "; ".join(checks) + ".", ""]
    total_flop = g16 * 1e9 * s16["train_s"]
    floor_s = total_flop / (mr["matmul"]["512"] * 1e9)
    note = (f"Roofline: the 16-run sweep's training is {total_flop / 1e12:.2f} TFLOP; at this machine's 512x512 "
            f"matmul rate it needs at least {floor_s:.1f} s of training")
    if sb3:
        note += f"; 100x faster than 16 SB3 runs would need the whole sweep in {16 * sb3 / 100:.1f} s"
    lines += [note + ".", ""]
    return "\n".join(lines)
