"""The time-to-quality figure: greedy MSTE against training wall-clock seconds, one line per learner.

Reads the result dict of ``benchmarks/time_to_quality.py`` (its ``.json``):
each of our learners is the median over seeds of the in-scan greedy MSTE at
each evaluation, against the median cumulative training time there, with an
interquartile band over seeds; rejax's peers are their in-scan curves (time spread
evenly over their run); SB3's PPO, evaluated once at the end, is a marker per
seed. Dashed lines: the yardsticks (value iteration for discrete learners,
trajectory optimisation for continuous ones) and the 2 % bands above them.

    python -m elbow_jax.evaluation.plots.time_to_quality benchmarks/results/time_to_quality.json docs/time_to_quality.png
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from elbow_jax.evaluation.plots import save_png


def plot_time_to_quality(res: dict, path, y_range=(None, 0.2)):
    """Draw the figure of ``res`` and write it to ``path`` (PNG, atomically); returns the path.

    Two panels: greedy MSTE against training wall-clock seconds, and against
    process CPU seconds (the steadier measure on a shared machine).
    """
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(13, 5.5), sharey=True)
    colors = list(plt.get_cmap("tab10").colors) + ["#222222", "#8c564b80"]
    ys, tol = res["yardsticks"], res.get("tolerance", 0.02)
    for ax, clock in zip(axes, ("wall", "cpu")):
        for i, r in enumerate(res["ours"]):
            key = "eval_wall_s" if clock == "wall" else "eval_cpu_s"
            if key not in r:
                continue
            t = np.median(np.asarray(r[key]), 0)
            m = np.asarray(r["eval_mste"])
            c = colors[i % len(colors)]
            ax.plot(t, np.median(m, 0), color=c, lw=1.8, label=f"{r['label']} ({len(m)} seeds)")
            ax.fill_between(t, np.percentile(m, 25, 0), np.percentile(m, 75, 0), color=c, alpha=0.12, lw=0)
        k = len(res["ours"])
        for j, (name, p) in enumerate((res.get("peers") or {}).items()):
            c = colors[(k + j) % len(colors)]
            if isinstance(p, dict) and "eval_mste" in p:
                m = np.asarray(p["eval_mste"])
                steps = np.asarray(p["eval_env_steps"], float)
                total = np.median(p["wall_s"] if clock == "wall" else p["cpu_s"])
                t = total * steps / steps[-1]
                ax.plot(t, np.median(m, 0), color=c, lw=1.4, ls="-.", label=f"{name} ({len(m)} seeds, time spread evenly)")
                ax.fill_between(t, np.percentile(m, 25, 0), np.percentile(m, 75, 0), color=c, alpha=0.08, lw=0)
            elif isinstance(p, list) and p:
                ax.scatter([x["wall_s" if clock == "wall" else "cpu_s"] for x in p], [x["mste"] for x in p], color=c,
                           marker="x", s=60, zorder=5, label=f"{name} (at the end, {len(p)} seed(s))")
        for value, text, va in ((ys["vi"]["1,11"], "value iteration, 11 levels", "bottom"),
                                (ys["trajopt"], "trajopt, continuous", "top")):
            ax.axhline(value, color="k", lw=0.8, ls="--")
            ax.axhline(value * (1 + tol), color="k", lw=0.5, ls=":")
            ax.text(0.99, value, text, fontsize=7, ha="right", va=va, transform=ax.get_yaxis_transform())
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_ylim(y_range[0] or min(ys["trajopt"], ys["vi"]["1,11"]) * 0.93, y_range[1])
        ax.set_xlabel("training wall-clock time (s, compile apart)" if clock == "wall"
                      else "training process CPU time (s, compile apart)")
        ax.grid(True, which="both", alpha=0.25)
    axes[0].set_ylabel("greedy MSTE from rest (rad²)")
    axes[1].legend(fontsize=7, loc="upper right")
    m = res["machine"]
    load = m["load_avg_1_5_15"][0] if m["load_avg_1_5_15"] else "?"
    fig.suptitle(f"Time to quality: in-scan greedy MSTE, median over seeds, band 25-75 %; dotted: +{tol:.0%} "
                 f"({m['usable_cores']} cores, load average {load} at start)", fontsize=10)
    fig.tight_layout()
    return save_png(fig, path)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2:
        print("usage: python -m elbow_jax.evaluation.plots.time_to_quality RESULT.json OUT.png", file=sys.stderr)
        return 2
    plot_time_to_quality(json.loads(Path(argv[0]).read_text()), argv[1])
    return 0


if __name__ == "__main__":
    sys.exit(main())
