"""Figures of the rehabilitation suite: box plots per family and example tracking per family."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from elbow_jax.evaluation.plots import save_png

DT_S = 0.02


def box_plots(details: dict, path, metric: str = "rms_after_2s") -> str:
    """One panel per family: ``metric`` per episode of each controller (log scale)."""
    import matplotlib.pyplot as plt

    families = list(dict.fromkeys(f for _, f in details))
    fig, axes = plt.subplots(1, len(families), figsize=(3.4 * len(families), 4.2), constrained_layout=True,
                             squeeze=False)
    for ax, fam in zip(axes[0], families):
        names = [n for n, f in details if f == fam]
        data = [np.maximum(np.asarray(details[(n, fam)][0][metric]), 1e-7) for n in names]
        ax.boxplot(data, whis=(5, 95), showfliers=False)
        ax.set_xticks(range(1, len(names) + 1), names, rotation=55, ha="right", fontsize=8)
        ax.set_yscale("log")
        ax.set_title(fam)
        ax.grid(alpha=0.3, axis="y")
    axes[0][0].set_ylabel(f"{metric} (rad; box 25-75 %, whiskers 5-95 %)")
    return str(save_png(fig, path, 110, bbox_inches="tight"))


def tracking(details: dict, family: str, path, episode: int = 0) -> str:
    """θ_d and θ of every controller on one episode of ``family``, with the error (symlog)."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(8, 6), constrained_layout=True, sharex=True)
    drawn = False
    for (name, fam), (_, traj) in details.items():
        if fam != family or not traj or traj["theta"].shape[0] <= episode:
            continue
        theta, err = traj["theta"][episode], traj["error"][episode]
        t = np.arange(theta.shape[0]) * DT_S
        if not drawn:
            axes[0].plot(t, traj["theta_d"][episode], "k--", lw=1.4, label="θ_d")
            drawn = True
        axes[0].plot(t, theta, lw=1.0, label=name)
        axes[1].plot(t, err, lw=1.0, label=name)
    axes[0].set(ylabel="θ (rad)", title=f"{family}: episode {episode} (its own patient)")
    axes[0].legend(ncol=3, fontsize=8)
    axes[1].set_yscale("symlog", linthresh=1e-3)
    axes[1].axvline(2.0, color="k", lw=0.5, ls=":")
    axes[1].set(xlabel="t (s)", ylabel="e (rad, symlog)")
    for ax in axes:
        ax.grid(alpha=0.3)
    return str(save_png(fig, path, 110, bbox_inches="tight"))


def write_all(out, details: dict) -> dict:
    """``rehab_box.png`` and ``rehab_tracking_<family>.png`` in ``out``; returns the paths."""
    out = Path(out)
    paths = {"box": box_plots(details, out / "rehab_box.png")}
    for fam in dict.fromkeys(f for _, f in details):
        paths[f"tracking_{fam}"] = tracking(details, fam, out / f"rehab_tracking_{fam}.png")
    return paths
