"""The robustness-margin figure: success rate and median RMS of every controller along each margin axis."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from elbow_jax.evaluation.plots import save_png


def write(rows: list[dict], path) -> Path:
    """One column per axis of :func:`elbow_jax.evaluation.margins.margins` rows: success rate (top) and median RMS
    after 2 s relative to the nominal (bottom, log scale) against the grid, one line per controller; the 99 % and
    2x thresholds dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from elbow_jax.evaluation.margins import RMS_FACTOR, SUCCESS_MIN, UNITS

    axes = list(dict.fromkeys(r["axis"] for r in rows))
    fig, grid = plt.subplots(2, len(axes), figsize=(3.2 * len(axes), 5.5), squeeze=False, sharey="row")
    for j, axis in enumerate(axes):
        top, bottom = grid[0, j], grid[1, j]
        for r in (r for r in rows if r["axis"] == axis):
            x = np.asarray(r["grid"], float)
            (line,) = top.plot(x, r["success"], marker=".", label=r["controller"])
            rel = np.asarray(r["median_rms"]) / max(r["median_rms"][0], 1e-12)
            bottom.semilogy(x, rel, marker=".", color=line.get_color())
            top.axvline(r["margin"], color=line.get_color(), lw=0.6, alpha=0.5)
        top.axhline(SUCCESS_MIN, ls="--", color="k", lw=0.8)
        bottom.axhline(RMS_FACTOR, ls="--", color="k", lw=0.8)
        top.set_title(axis)
        bottom.set_xlabel(f"{axis} ({UNITS.get(axis, '')})")
    grid[0, 0].set_ylabel("success rate")
    grid[1, 0].set_ylabel("median RMS / nominal")
    grid[0, 0].legend(fontsize=7)
    fig.tight_layout()
    return save_png(fig, path)
