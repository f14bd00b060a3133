"""The time-to-quality figure: greedy MSTE against training wall-clock seconds, one line per learner.

Reads the result dict of ``benchmarks/time_to_quality.py`` (its ``.json``):
each of our learners is the median over seeds of the in-scan greedy MSTE at
each evaluation, against the median cumulative training time there, with a
min-max band over seeds; rejax's peers are their in-scan curves (time spread
evenly over their run); SB3's PPO, evaluated once at the end, is a marker per
seed. Dashed lines: the yardsticks (value iteration for discrete learners,
trajectory optimisation for continuous ones) and the 2 % bands above them.

    python -m elbow_jax.plots.time_to_quality benchmarks/results/time_to_quality.json docs/time_to_quality.png
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from elbow_jax.plots import save_png


def plot_time_to_quality(res: dict, path, y_max: float = 1.0):
    """Draw the figure of ``res`` and write it to ``path`` (PNG, atomically); returns the path."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 5.5))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, r in enumerate(res["ours"]):
        t = np.median(np.asarray(r["eval_wall_s"]), 0)
        m = np.asarray(r["eval_mste"])
        c = colors[i % len(colors)]
        ax.plot(t, np.median(m, 0), color=c, lw=1.8, label=f"{r['label']} ({len(m)} seeds)")
        ax.fill_between(t, m.min(0), m.max(0), color=c, alpha=0.15, lw=0)
    k = len(res["ours"])
    for j, (name, p) in enumerate((res.get("peers") or {}).items()):
        c = colors[(k + j) % len(colors)]
        if isinstance(p, dict) and "eval_mste" in p:
            m = np.asarray(p["eval_mste"])
            steps = np.asarray(p["eval_env_steps"], float)
            t = np.median(p["wall_s"]) * steps / steps[-1]
            ax.plot(t, np.median(m, 0), color=c, lw=1.4, ls="-.", label=f"{name} ({len(m)} seeds)")
            ax.fill_between(t, m.min(0), m.max(0), color=c, alpha=0.10, lw=0)
        elif isinstance(p, list) and p:
            ax.scatter([x["wall_s"] for x in p], [x["mste"] for x in p], color=c, marker="x", s=50, zorder=5,
                       label=f"{name} (final, {len(p)} seeds)")
    ys, tol = res["yardsticks"], res.get("tolerance", 0.02)
    for value, text in ((ys["vi"]["1,11"], "value iteration (11 levels)"), (ys["trajopt"], "trajopt (continuous)")):
        ax.axhline(value, color="k", lw=0.8, ls="--")
        ax.axhline(value * (1 + tol), color="k", lw=0.6, ls=":")
        ax.text(0.01, value * 0.985, text, fontsize=7, va="top", transform=ax.get_yaxis_transform())
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlim(left=1e-2)
    ax.set_ylim(ys["trajopt"] * 0.9, y_max)
    ax.set_xlabel("training wall-clock time (s, compile apart)")
    ax.set_ylabel("greedy MSTE from rest (rad²)")
    m = res["machine"]
    ax.set_title(f"Time to quality: median over seeds, band min-max ({m['usable_cores']} cores, "
                 f"load {m['load_avg_1_5_15'][0] if m['load_avg_1_5_15'] else '?'} at start)", fontsize=10)
    ax.grid(True, which="both", alpha=0.25)
    ax.legend(fontsize=7, loc="upper right", ncol=2)
    fig.tight_layout()
    return save_png(fig, path)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2:
        print("usage: python -m elbow_jax.plots.time_to_quality RESULT.json OUT.png", file=sys.stderr)
        return 2
    plot_time_to_quality(json.loads(Path(argv[0]).read_text()), argv[1])
    return 0


if __name__ == "__main__":
    sys.exit(main())
