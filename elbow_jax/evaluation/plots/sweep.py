"""Figures of a sweep: MSTE heatmap, accuracy-effort trade-off with its Pareto front, learning curves.

Each function takes the rows of ``results.csv`` / ``summary.csv`` (lists of
dicts, see :mod:`elbow_jax.cli.sweep`) and the per-episode histories (arrays of
shape ``(n_runs, n_episodes)``) and writes one PNG atomically (temporary
name, then rename). :func:`all_figures` writes the three.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Mapping, Sequence

import matplotlib.pyplot as plt
from matplotlib.colors import LogNorm
import numpy as np

from elbow_jax.evaluation.plots import save_png

from elbow_jax.evaluation.stats import pareto_front

FIGURES = {"heatmap": "mste_heatmap.png", "tradeoff": "tradeoff.png", "learning_curves": "learning_curves.png"}
_SYMBOL = {"alpha": "α", "beta": "β", "n_actions": "n_actions", "lr": "lr", "gamma": "γ",
           "torque_max": "τ_max (N·m)", "theta_desired": "θ_d (rad)", "eps_decay": "ε decay",
           "double_dqn": "Double DQN", "seed": "seed"}


def _save(fig, path, dpi: int) -> Path:
    return save_png(fig, path, dpi)


def _value(v) -> str:
    return str(int(v)) if isinstance(v, (bool, np.bool_)) else format(v, "g")


def _label(point: Mapping, names: Sequence[str]) -> str:
    return ", ".join(f"{_SYMBOL.get(k, k).split(' ')[0]}={_value(point[k])}" for k in names) or "all runs"


def mste_heatmap(path, rows: Sequence[Mapping], varied: Sequence[str], dpi: int = 110) -> Path:
    """Mean greedy MSTE (rad², log colour scale) over the two most varied settings.

    Cells average over seeds and over every other setting. With fewer than
    two varied settings the missing axis is the seed (each cell one run).
    """
    names = list(varied[:2]) + ["seed", None][: max(0, 2 - len(varied))]
    x_name, y_name = names[0], names[1]  # ``varied`` lists the setting with the most values first
    rows = [{**r, None: ""} for r in rows]
    xs = sorted({r[x_name] for r in rows})
    ys = sorted({r[y_name] for r in rows})
    grid = np.full((len(ys), len(xs)), np.nan)
    per_cell = 0
    for i, yv in enumerate(ys):
        for j, xv in enumerate(xs):
            vals = [r["mste"] for r in rows if r[x_name] == xv and r[y_name] == yv and not math.isnan(r["mste"])]
            per_cell = max(per_cell, len(vals))
            if vals:
                grid[i, j] = np.mean(vals)
    fig, ax = plt.subplots(figsize=(1.4 + 1.25 * len(xs) + 1.5, 1.6 + 0.8 * len(ys)))
    finite = grid[np.isfinite(grid) & (grid > 0)]
    norm = None
    if finite.size and finite.max() > finite.min():
        norm = LogNorm(vmin=finite.min(), vmax=finite.max())
    im = ax.imshow(grid, cmap="viridis_r", norm=norm, aspect="auto", origin="lower")
    best = np.unravel_index(np.nanargmin(grid), grid.shape) if np.isfinite(grid).any() else None
    for i in range(len(ys)):
        for j in range(len(xs)):
            if np.isfinite(grid[i, j]):
                txt = f"{grid[i, j]:.3g}" + ("\nbest" if best == (i, j) else "")
                shade = im.cmap(im.norm(grid[i, j]))
                light = 0.299 * shade[0] + 0.587 * shade[1] + 0.114 * shade[2] > 0.5
                ax.text(j, i, txt, ha="center", va="center", fontsize=9, color="black" if light else "white",
                        fontweight="bold" if best == (i, j) else "normal")
    ax.set_xticks(range(len(xs)), [_value(v) for v in xs])
    ax.set_yticks(range(len(ys)), [_value(v) if y_name else "" for v in ys])
    ax.set_xlabel(_SYMBOL.get(x_name, x_name))
    if y_name:
        ax.set_ylabel(_SYMBOL.get(y_name, y_name))
    if "seed" in (x_name, y_name):
        title = "Greedy MSTE (rad²) per run" if per_cell == 1 else "Greedy MSTE (rad²) per seed, mean over the rest"
    else:
        title = f"Greedy MSTE (rad²), mean over {'seeds and the other settings' if len(varied) > 2 else 'seeds'}"
    ax.set_title(title, fontsize=10)
    fig.colorbar(im, ax=ax, label="MSTE (rad²)")
    fig.tight_layout()
    return _save(fig, path, dpi)


def tradeoff(path, rows: Sequence[Mapping], summary: Sequence[Mapping], varied: Sequence[str],
             dpi: int = 110) -> Path:
    """Accuracy against effort: greedy MSTE (rad²) vs Σ|τ| (N·m), runs and setting means, Pareto front marked.

    The front is over the setting means (both minimized): no other setting has
    lower mean MSTE and lower mean Σ|τ|.
    """
    fig, ax = plt.subplots(figsize=(7.5, 5))
    cmap = plt.get_cmap("tab10" if len(summary) <= 10 else "tab20")
    colour = {s["point"]: cmap(i % cmap.N) for i, s in enumerate(summary)}
    for r in rows:
        ax.scatter(r["sum_abs_tau"], r["mste"], s=14, alpha=0.45, color=colour[r["point"]], linewidths=0)
    mx = np.array([s["sum_abs_tau_mean"] for s in summary])
    my = np.array([s["mste_mean"] for s in summary])
    front = pareto_front(my, mx)
    for s, x, y, on in zip(summary, mx, my, front):
        ax.scatter(x, y, s=70 if on else 45, color=colour[s["point"]], edgecolors="black" if on else "none",
                   linewidths=1.2, zorder=3, label=_label(s, varied))
    order = np.argsort(mx[front])
    ax.plot(mx[front][order], my[front][order], color="black", lw=1.2, ls="--", zorder=2,
            label=f"Pareto front ({int(front.sum())} setting(s))")
    finite = np.concatenate([[r["mste"] for r in rows], my])
    finite = finite[np.isfinite(finite) & (finite > 0)]
    if finite.size and finite.max() / finite.min() > 20:
        ax.set_yscale("log")
    ax.set_xlabel("control effort Σ|τ| over the greedy episode (N·m)")
    ax.set_ylabel("greedy MSTE (rad²)")
    ax.set_title("Accuracy-effort trade-off (small: runs, large: setting means, ringed: Pareto front)",
                 fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best", ncol=1 if len(summary) <= 8 else 2)
    fig.tight_layout()
    return _save(fig, path, dpi)


def _smooth(x: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving mean along the last axis (shorter windows at the start)."""
    c = np.cumsum(np.concatenate([np.zeros(x.shape[:-1] + (1,)), x], axis=-1), axis=-1)
    idx = np.arange(1, x.shape[-1] + 1)
    lo = np.maximum(idx - window, 0)
    return (c[..., idx] - c[..., lo]) / (idx - lo)


def learning_curves(path, rows: Sequence[Mapping], summary: Sequence[Mapping], histories: Mapping[str, np.ndarray],
                    varied: Sequence[str], dpi: int = 110) -> Path:
    """Per setting: training episode return and training MSTE against episode, mean over seeds ± 1 std band.

    Curves are smoothed with a trailing moving mean over about 1/30 of the episodes.
    """
    ret = np.asarray(histories["episode_return"], np.float64)
    err = np.asarray(histories["mste"], np.float64)
    n_ep = ret.shape[1]
    window = max(1, n_ep // 30)
    ep = np.arange(1, n_ep + 1)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.6))
    cmap = plt.get_cmap("tab10" if len(summary) <= 10 else "tab20")
    point_of = np.array([r["point"] for r in rows])
    for i, s in enumerate(summary):
        idx = np.flatnonzero(point_of == s["point"])
        for ax, data, log in ((axes[0], ret, False), (axes[1], err, True)):
            curves = _smooth(data[idx], window)
            mean = np.mean(curves, axis=0)
            std = np.std(curves, axis=0, ddof=1) if len(idx) > 1 else np.zeros_like(mean)
            lo, hi = mean - std, mean + std
            if log:
                lo = np.maximum(lo, np.minimum(mean, np.nanmin(np.where(curves > 0, curves, np.inf))) * 0.5)
            ax.plot(ep, mean, color=cmap(i % cmap.N), lw=1.5, label=_label(s, varied))
            ax.fill_between(ep, lo, hi, color=cmap(i % cmap.N), alpha=0.2, linewidth=0)
    axes[0].set_ylabel("training episode return (–)")
    smoothing = f", {window}-episode moving mean" if window > 1 else ""
    axes[0].set_title(f"Training return per episode (mean ± std over seeds{smoothing})", fontsize=10)
    axes[1].set_yscale("log")
    axes[1].set_ylabel("training MSTE (rad²)")
    axes[1].set_title("Mean e² over each training episode (ε-greedy)", fontsize=10)
    for ax in axes:
        ax.set_xlabel("episode")
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7, loc="best", ncol=1 if len(summary) <= 8 else 2)
    fig.suptitle(f"Learning curves of {len(summary)} setting(s) x {summary[0]['n_seeds']} seed(s)", fontsize=11)
    fig.tight_layout()
    return _save(fig, path, dpi)


def all_figures(out, rows, summary, histories, varied, dpi: int = 110) -> dict:
    """Write the three figures into folder ``out``; returns ``{name: path}``."""
    out = Path(out)
    return {
        "heatmap": mste_heatmap(out / FIGURES["heatmap"], rows, varied, dpi),
        "tradeoff": tradeoff(out / FIGURES["tradeoff"], rows, summary, varied, dpi),
        "learning_curves": learning_curves(out / FIGURES["learning_curves"], rows, summary, histories, varied, dpi),
    }
