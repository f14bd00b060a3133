"""Figures of the two-link arm: a strobe (stick figures at several times) of a reach."""

from __future__ import annotations

from typing import Mapping

import numpy as np

from elbow_jax.evaluation.plots import save_png


def strobe(trajs: Mapping[str, dict], path, n_frames: int = 8, title: str | None = None):
    """One panel per controller: the arm (shoulder-elbow-hand) at ``n_frames`` evenly spaced
    times, darker as time goes on, the hand path, and the hand at the target angles.

    ``trajs`` maps a name to an :func:`elbow_jax.arm.baselines.arm_rollout` dict (needs
    ``time``, ``elbow``, ``hand`` (T+1, 2) m, and ``q_d``, ``target``). Writes a PNG.
    """
    import matplotlib.pyplot as plt

    n = len(trajs)
    fig, axes = plt.subplots(1, n, figsize=(3.6 * n, 4.0), squeeze=False, constrained_layout=True)
    cmap = plt.get_cmap("viridis")
    for ax, (name, tr) in zip(axes[0], trajs.items()):
        elbow, hand, time = (np.asarray(tr[k]) for k in ("elbow", "hand", "time"))
        frames = np.linspace(0, len(time) - 1, n_frames).round().astype(int)
        for i, k in enumerate(frames):
            xs = [0.0, elbow[k, 0], hand[k, 0]]
            ys = [0.0, elbow[k, 1], hand[k, 1]]
            ax.plot(xs, ys, "-o", color=cmap(i / max(n_frames - 1, 1)), lw=2, ms=3,
                    label=f"t = {time[k]:.2f} s" if i in (0, n_frames - 1) else None)
        ax.plot(hand[:, 0], hand[:, 1], ":", color="grey", lw=1, label="hand path")
        if "target_hand" in tr:
            goal = np.asarray(tr["target_hand"])
            ax.plot(goal[0], goal[1], "x", color="red", ms=10, mew=2, label="target")
        reach = float(np.max(np.hypot(hand[:, 0], hand[:, 1]))) * 1.1
        ax.set(xlim=(-reach, reach), ylim=(-reach, reach), aspect="equal", title=name,
               xlabel="forward x (m)", ylabel="up y (m)")
        ax.plot(0.0, 0.0, "ks", ms=6)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper left")
    fig.suptitle(title or "Two-link arm reaching: stick figure every "
                 f"{float(np.asarray(next(iter(trajs.values()))['time'])[-1]) / (n_frames - 1):.2f} s")
    return save_png(fig, path)
