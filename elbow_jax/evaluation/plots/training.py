"""The paper's five training figures: learning curve, angle tracking, torque signal, tracking error, loss.

Each function takes the per-episode ``history`` of any learner's ``make_train``
(:mod:`elbow_jax.agents`) or a greedy ``traj`` of :func:`elbow_jax.env.evaluate.rollout` and writes one PNG
(atomically: temporary name, then rename). :func:`write_all` writes all five.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from elbow_jax.evaluation.plots import save_png

FIGURES = {
    "learning_curve": "learning_curve.png",
    "angle_tracking": "angle_tracking.png",
    "torque_signal": "torque_signal.png",
    "tracking_error": "tracking_error.png",
    "training_loss": "training_loss.png",
}


def _save(fig, path, dpi: int) -> Path:
    return save_png(fig, path, dpi)


def _finish_over_time(fig, ax, path, dpi: int, ylabel: str, title: str, legend_loc: str | None = "lower right") -> Path:
    """The end of the figures over time: x label ``time (s)``, ``ylabel``, ``title``, a grid, the legend at
    ``legend_loc`` (``None``: no legend), a tight layout, then the PNG (:func:`_save`)."""
    ax.set_xlabel("time (s)")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if legend_loc is not None:
        ax.legend(loc=legend_loc)
    fig.tight_layout()
    return _save(fig, path, dpi)


def _moving_average(x, window: int):
    x = np.asarray(x, dtype=np.float64)
    window = max(1, min(window, len(x)))
    c = np.cumsum(np.insert(x, 0, 0.0))
    out = np.full_like(x, np.nan)
    out[window - 1:] = (c[window:] - c[:-window]) / window
    return out


def learning_curve(history: dict, path, window: int = 10, dpi: int = 100, learner: str = "dqn") -> Path:
    """Training episode return (sum of -αe² - βτ² over the episode) and the in-scan greedy evaluations."""
    ret = np.asarray(history["episode_return"], dtype=np.float64)
    ep = np.arange(1, len(ret) + 1)
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(ep, ret, color="tab:blue", alpha=0.45, lw=1, label="episode return")
    if len(ret) >= 2:
        w = max(1, min(window, len(ret)))
        ax.plot(ep, _moving_average(ret, w), color="tab:blue", lw=2, label=f"{w}-episode mean")
    if "eval_return" in history:
        ev = np.asarray(history["eval_return"], dtype=np.float64)
        ok = np.isfinite(ev)
        ax.plot(ep[ok], ev[ok], "o", color="tab:orange", ms=3, label="greedy evaluation")
    handles = ax.get_legend_handles_labels()[0]
    if "epsilon" in history:
        ax2 = ax.twinx()
        handles += ax2.plot(ep, np.asarray(history["epsilon"]), color="tab:gray", ls="--", lw=1,
                            label="exploration rate ε (right axis)")
        ax2.set_ylabel("exploration rate ε (–)")
        ax2.set_ylim(0, 1.05)
    ax.set_xlabel("episode")
    ax.set_ylabel("return Σ(−αe² − βτ²) (–)")
    ax.set_title(f"Learning curve ({learner}): training return and greedy evaluations")
    ax.grid(alpha=0.3)
    ax.legend(handles=handles, loc="lower center")
    fig.tight_layout()
    return _save(fig, path, dpi)


def angle_tracking(traj: dict, path, dpi: int = 100, learner: str = "dqn") -> Path:
    """Joint angle θ(t) of the greedy policy against the desired θ_d(t), in rad."""
    t = np.asarray(traj["time"])
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(t, np.asarray(traj["theta_d"]), color="k", ls="--", lw=1.5, label="desired θ_d")
    ax.plot(t, np.asarray(traj["theta"]), color="tab:blue", lw=2, label=f"actual θ (greedy {learner})")
    return _finish_over_time(fig, ax, path, dpi, "joint angle (rad)", "Angle tracking: greedy policy after training")


def torque_signal(traj: dict, path, torque_max: float | None = None, dpi: int = 100) -> Path:
    """Applied torque τ(t) in N·m, held over each control period (a step plot)."""
    tau = np.asarray(traj["torque"])
    t = np.asarray(traj["time"])[: len(tau)]
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.step(t, tau, where="post", color="tab:red", lw=1.2, label="τ")
    if torque_max is not None:
        for s in (-1, 1):
            ax.axhline(s * torque_max, color="gray", ls=":", lw=1)
    return _finish_over_time(fig, ax, path, dpi, "torque τ (N·m)", "Torque signal: greedy policy after training",
                             legend_loc=None)


def tracking_error(traj: dict, path, dpi: int = 100) -> Path:
    """Tracking error e(t) = θ - θ_d in rad, with the MSTE (mean e² after each step) in the legend."""
    t = np.asarray(traj["time"])
    e = np.asarray(traj["error"])
    mste = float(np.mean(e[1:] ** 2)) if len(e) > 1 else float("nan")
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(t, e, color="tab:purple", lw=2, label=f"e = θ − θ_d (MSTE {mste:.4f} rad²)")
    ax.axhline(0.0, color="k", lw=0.8)
    return _finish_over_time(fig, ax, path, dpi, "tracking error e (rad)",
                             "Tracking error: greedy policy after training")


def training_loss(history: dict, path, window: int = 10, dpi: int = 100) -> Path:
    """Every ``*loss`` of the history per episode (log scale of |loss|); episodes before learning have none."""
    keys = sorted(k for k in history if k.endswith("loss"))
    fig, ax = plt.subplots(figsize=(7, 4))
    n = max((len(np.asarray(history[k])) for k in keys), default=1)
    plotted = False
    for k, color in zip(keys, ("tab:green", "tab:red", "tab:purple", "tab:brown")):
        loss = np.abs(np.asarray(history[k], dtype=np.float64))
        ep = np.arange(1, len(loss) + 1)
        ok = np.isfinite(loss) & (loss > 0)
        if ok.any():
            plotted = True
            ax.plot(ep[ok], loss[ok], color=color, alpha=0.35, lw=1, label=f"{k} per episode")
            if ok.sum() >= 2:
                w = max(1, min(window, int(ok.sum())))
                ax.plot(ep[ok], _moving_average(loss[ok], w), color=color, lw=2, label=f"{k}, {w}-episode mean")
    if plotted:
        ax.set_yscale("log")
        ax.legend(loc="upper right", fontsize=8)
    else:
        ax.text(0.5, 0.5, "no gradient steps yet", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlim(0.5, n + 0.5)
    ax.set_xlabel("episode")
    ax.set_ylabel("|loss|, mean over the episode (–)")
    ax.set_title("Training loss: mean loss per episode")
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    return _save(fig, path, dpi)


def write_all(history: dict, traj: dict, out_dir, torque_max: float | None = None, learner: str = "dqn",
              dpi: int = 100) -> dict:
    """Write the five figures into ``out_dir``; return ``{name: path}``."""
    out_dir = Path(out_dir)
    return {
        "learning_curve": learning_curve(history, out_dir / FIGURES["learning_curve"], dpi=dpi, learner=learner),
        "angle_tracking": angle_tracking(traj, out_dir / FIGURES["angle_tracking"], dpi=dpi, learner=learner),
        "torque_signal": torque_signal(traj, out_dir / FIGURES["torque_signal"], torque_max, dpi=dpi),
        "tracking_error": tracking_error(traj, out_dir / FIGURES["tracking_error"], dpi=dpi),
        "training_loss": training_loss(history, out_dir / FIGURES["training_loss"], dpi=dpi),
    }


__all__ = ["FIGURES", "learning_curve", "angle_tracking", "torque_signal", "tracking_error", "training_loss",
           "write_all"]
