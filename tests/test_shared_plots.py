"""evaluation/plots/training: the three figures over time end through one ``_finish_over_time``; each PNG is
byte-equal to the one the figure's own written-out calls (the code before the helper) draw."""

import matplotlib.pyplot as plt
import numpy as np

from elbow_jax.evaluation.plots import training as tp

T = np.arange(40) * 0.02
TRAJ = {"time": T, "theta": np.sin(T), "theta_d": np.ones_like(T), "torque": np.cos(T)[:-1], "error": np.sin(T) - 1}


def _old(kind, path):
    fig, ax = plt.subplots(figsize=(7, 4))
    if kind == "angle":
        ax.plot(T, TRAJ["theta_d"], color="k", ls="--", lw=1.5, label="desired θ_d")
        ax.plot(T, TRAJ["theta"], color="tab:blue", lw=2, label="actual θ (greedy dqn)")
        ylabel, title = "joint angle (rad)", "Angle tracking: greedy policy after training"
    elif kind == "torque":
        ax.step(T[:-1], TRAJ["torque"], where="post", color="tab:red", lw=1.2, label="τ")
        for s in (-1, 1):
            ax.axhline(s * 2.0, color="gray", ls=":", lw=1)
        ylabel, title = "torque τ (N·m)", "Torque signal: greedy policy after training"
    else:
        e = TRAJ["error"]
        ax.plot(T, e, color="tab:purple", lw=2, label=f"e = θ − θ_d (MSTE {float(np.mean(e[1:] ** 2)):.4f} rad²)")
        ax.axhline(0.0, color="k", lw=0.8)
        ylabel, title = "tracking error e (rad)", "Tracking error: greedy policy after training"
    ax.set_xlabel("time (s)")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if kind != "torque":
        ax.legend(loc="lower right")
    fig.tight_layout()
    return tp._save(fig, path, 60)


def test_each_figure_over_time_is_byte_equal_to_its_written_out_calls(tmp_path):
    new = {"angle": tp.angle_tracking(TRAJ, tmp_path / "a.png", dpi=60),
           "torque": tp.torque_signal(TRAJ, tmp_path / "t.png", torque_max=2.0, dpi=60),
           "error": tp.tracking_error(TRAJ, tmp_path / "e.png", dpi=60)}
    old = {kind: _old(kind, tmp_path / f"old_{kind}.png") for kind in new}
    for kind in new:
        assert new[kind].read_bytes() == old[kind].read_bytes(), kind
    assert new["angle"].read_bytes() != new["error"].read_bytes()  # the figures differ: the test can fail
