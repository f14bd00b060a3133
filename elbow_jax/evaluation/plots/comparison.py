"""Figures of the controller comparison: tracking overlay and robustness box plot."""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from elbow_jax.evaluation.plots import save_png


def _save(fig, path: str) -> str:
    return str(save_png(fig, path, 110, bbox_inches="tight"))


def tracking(trajectories: Mapping[str, dict], path: str, title: str = "Tracking on the paper scenario",
             zoom_s: float = 2.0) -> str:
    """Overlay θ(t), the error e(t) (symlog) and τ(t) of each controller; write a PNG to ``path``.

    ``trajectories`` maps a controller name to an :func:`elbow_jax.env.evaluate.rollout` dict.
    The torque panel shows the first ``zoom_s`` seconds.
    """
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(8, 8.5), constrained_layout=True)
    ref = next(iter(trajectories.values()))
    axes[0].plot(ref["time"], ref["theta_d"], "k--", lw=1.2, label="θ_d")
    for name, tr in trajectories.items():
        t = np.asarray(tr["time"])
        axes[0].plot(t, tr["theta"], lw=1.2, label=name)
        axes[1].plot(t, np.asarray(tr["error"]), lw=1.0, label=name)
        axes[2].step(t[:-1], tr["torque"], where="post", lw=1.0, label=name)
    axes[0].set(ylabel="θ (rad)", title=title)
    axes[0].legend(ncol=3, fontsize=8)
    axes[1].set_yscale("symlog", linthresh=1e-3)
    axes[1].axhline(0.0, color="k", lw=0.5)
    axes[1].set(ylabel="e = θ - θ_d (rad, symlog)")
    axes[2].set(xlim=(0, zoom_s), xlabel="t (s)", ylabel="τ (N·m)")
    for ax in axes:
        ax.grid(alpha=0.3)
    return _save(fig, path)


METRIC_LABELS = {"mste": "MSTE (rad²)", "tail_mse": "MSE after the disturbance onset (rad²)"}


def robustness_box(samples: Mapping[str, Mapping[str, Mapping[str, np.ndarray]]], path: str,
                   title: str = "Robustness over the patient population",
                   metrics: Sequence[str] = ("mste", "tail_mse")) -> str:
    """Box plots (log scale, whiskers 5-95%): one row per metric, one column per scenario, a box per controller.

    ``samples[scenario][controller][metric]`` is a 1-D array over patients.
    """
    import matplotlib.pyplot as plt

    scenarios = list(samples)
    fig, axes = plt.subplots(len(metrics), len(scenarios), figsize=(4.6 * len(scenarios), 3.6 * len(metrics)),
                             sharey="row", constrained_layout=True, squeeze=False)
    for r, metric in enumerate(metrics):
        for c, scen in enumerate(scenarios):
            ax = axes[r][c]
            names = list(samples[scen])
            data = [np.maximum(np.asarray(samples[scen][n][metric]), 1e-12) for n in names]
            ax.boxplot(data, whis=(5, 95), showfliers=True, flierprops={"markersize": 2, "alpha": 0.4})
            ax.set_xticks(range(1, len(names) + 1), names if r == len(metrics) - 1 else [""] * len(names),
                          rotation=30, ha="right")
            ax.set_yscale("log")
            ax.grid(alpha=0.3, which="both", axis="y")
            if r == 0:
                ax.set_title(scen, fontsize=10)
            if c == 0:
                ax.set_ylabel(METRIC_LABELS.get(metric, metric), fontsize=9)
    fig.suptitle(title)
    return _save(fig, path)
