"""The held-out patient suite (issue 21, item 6): controllers of the exoskeleton on muscle-driven patients.

Every controller plays the same episodes of :class:`~elbow_jax.env.human_exo.HumanExoEnv`: a grid of held-out
patients, Ashworth grade :data:`MAS_LEVELS` × strength :data:`STRENGTHS` × intent :data:`INTENTS` (passive;
cooperative, following the target; conflicting, aiming :data:`CONFLICT_OFFSET_RAD` below it), each cell with
its own Winter subjects and minimum-jerk reaches drawn from :data:`PATIENT_SUITE_SEED` (no training uses it).

Per episode (T steps of dt; P_dev = τ φ̇ the device's power, P_mus = Σ r F θ̇ the muscles'):

- ``tracking_rms_rad``: √mean (θ − θ_d)² of the forearm;
- ``peak_interaction_nm``, ``rms_interaction_nm``: max |τ_int| and √mean τ_int² of the cuff;
- ``device_work_j``: Σ max(0, P_dev) dt, the device's positive work;
- ``muscle_effort_s``: Σ_t Σ_i a_i² dt, the patient's muscle effort;
- ``patient_share``: W_mus / (W_mus + W_dev) of the positive works (0: the device did all of it);
- ``max_error_rad``: max |θ − θ_d| over the scored window;
- ``in_band``: 1 when ``max_error_rad`` <= :data:`IN_BAND_RAD` (0.05 rad), else 0; its mean over episodes is the
  **in-band fraction** of the assist-as-needed target. The scored window is the whole episode, every control
  step's new state from the first (each episode starts at rest on the reference, so no transient is excused).

Library::

    from elbow_jax.controllers import assist
    from elbow_jax.evaluation import patient_suite
    rows, episodes = patient_suite.run({"impedance": assist.impedance()}, n_per_cell=8)
    print(patient_suite.format_table(patient_suite.summary(rows)))
"""

from __future__ import annotations

import itertools
import os
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

import elbow_jax.io as io
from elbow_jax.controllers import assist
from elbow_jax.env.evaluate import Policy
from elbow_jax.env.human_exo import HumanExoEnv, HumanExoParams

PATIENT_SUITE_SEED = 2_103_021
MAS_LEVELS = (0.0, 1.0, 2.0, 3.0)
STRENGTHS = (1.0, 0.5)
CONFLICT_OFFSET_RAD = -0.3
INTENTS = {"passive": (0.0, 0.0), "cooperative": (1.0, 0.0), "conflicting": (1.0, CONFLICT_OFFSET_RAD)}
IN_BAND_RAD = 0.05
METRICS = ("tracking_rms_rad", "peak_interaction_nm", "rms_interaction_nm", "device_work_j", "muscle_effort_s",
           "patient_share", "max_error_rad", "in_band")


def cells():
    """``[(mas, strength, intent name), ...]``: the suite's grid."""
    return list(itertools.product(MAS_LEVELS, STRENGTHS, INTENTS))


def cell_params(base: HumanExoParams, mas: float, strength: float, intent: str) -> HumanExoParams:
    """``base`` with every patient of the cell's grade, strength and intent (Winter subjects still drawn)."""
    gain, offset = INTENTS[intent]
    pop = base.population.replace(mas_low=mas, mas_high=mas, strength_low=strength, strength_high=strength,
                                  intent_low=gain, intent_high=gain, intent_offset_low_rad=offset,
                                  intent_offset_high_rad=offset)
    return base.replace(population=pop)


def episode_metrics(infos: dict, dt, band_rad: float = IN_BAND_RAD) -> dict:
    """The metrics (module docstring) of one episode's step infos (each (T, ...)); ``band_rad`` the in-band
    tolerance (rad)."""
    max_error_rad = jnp.max(jnp.abs(infos["error"]))
    device_j = jnp.sum(jax.nn.relu(infos["device_power_w"])) * dt
    muscle_j = jnp.sum(jax.nn.relu(infos["muscle_power_w"])) * dt
    return {"tracking_rms_rad": jnp.sqrt(jnp.mean(infos["error"] ** 2)),
            "peak_interaction_nm": jnp.max(jnp.abs(infos["interaction_nm"])),
            "rms_interaction_nm": jnp.sqrt(jnp.mean(infos["interaction_nm"] ** 2)),
            "device_work_j": device_j,
            "muscle_effort_s": jnp.sum(infos["activation"] ** 2) * dt,
            "patient_share": muscle_j / jnp.maximum(muscle_j + device_j, 1e-9),
            "max_error_rad": max_error_rad,
            "in_band": (max_error_rad <= band_rad).astype(max_error_rad.dtype)}


def _cell_runner(env: HumanExoEnv, policy: Policy, n_steps: int):
    def one(params, key):
        _, infos = assist.episode(env, policy, params, key, n_steps)
        return episode_metrics(infos, params.dt)

    return jax.jit(jax.vmap(one, in_axes=(None, 0)))


def run(policies: Mapping[str, Policy], base: HumanExoParams | None = None, n_per_cell: int = 16,
        seed: int = PATIENT_SUITE_SEED, env: HumanExoEnv | None = None):
    """``(rows, episodes)``: one row per controller and cell (the cell's means) and the per-episode metrics
    ``{name: {metric: (n_cells, n_per_cell)}}``; every controller on the same keys."""
    env = HumanExoEnv(continuous=True) if env is None else env
    base = HumanExoParams() if base is None else base
    n_steps = int(base.max_steps_in_episode)
    keys = jax.random.split(jax.random.PRNGKey(seed), (len(cells()), n_per_cell))
    rows, episodes, runners = [], {}, {}
    for name, policy in policies.items():
        if id(policy) not in runners:  # a policy listed under two names: one program
            runners[id(policy)] = _cell_runner(env, policy, n_steps)
        runner = runners[id(policy)]
        per_cell = []
        for i, (mas, strength, intent) in enumerate(cells()):
            m = {k: np.asarray(v) for k, v in runner(cell_params(base, mas, strength, intent), keys[i]).items()}
            per_cell.append(m)
            rows.append({"controller": name, "mas": mas, "strength": strength, "intent": intent,
                         **{k: float(np.mean(v)) for k, v in m.items()}})
        episodes[name] = {k: np.stack([c[k] for c in per_cell]) for k in METRICS}
    return rows, episodes


def summary(rows: list[dict], by: tuple = ()) -> list[dict]:
    """Means of the cell rows per controller (and per the fields in ``by``, e.g. ``("mas",)``)."""
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["controller"],) + tuple(r[b] for b in by), []).append(r)
    return [{"controller": key[0], **dict(zip(by, key[1:])), **{m: float(np.mean([r[m] for r in rs])) for m in METRICS}}
            for key, rs in groups.items()]


def format_table(rows: list[dict]) -> str:
    """A markdown table of summary rows."""
    keys = [k for k in rows[0] if k not in METRICS] + list(METRICS)
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    for r in rows:
        lines.append("| " + " | ".join(f"{r[k]:.4g}" if isinstance(r[k], float) else str(r[k]) for k in keys) + " |")
    return "\n".join(lines)


def example(policies: Mapping[str, Policy], base: HumanExoParams | None = None, mas: float = 2.0,
            strength: float = 0.5, intent: str = "cooperative", seed: int = PATIENT_SUITE_SEED,
            env: HumanExoEnv | None = None) -> dict:
    """One movement of one patient under each controller: ``{name: infos}`` (arrays (T, ...)), and ``"_ref"``."""
    env = HumanExoEnv(continuous=True) if env is None else env
    params = cell_params(HumanExoParams() if base is None else base, mas, strength, intent)
    key = jax.random.PRNGKey(seed + 1)
    out = {}
    for name, policy in policies.items():
        _, infos = jax.jit(lambda k, p=policy: assist.episode(env, p, params, k, int(params.max_steps_in_episode)))(key)
        out[name] = {k: np.asarray(v) for k, v in infos.items()}
    return out


def plot_box(episodes: dict, path) -> str:
    """Box plots per controller of tracking RMS and peak interaction torque, one box per Ashworth grade."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grades = np.asarray([c[0] for c in cells()])
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    names = list(episodes)
    for ax, metric, label in ((axes[0], "tracking_rms_rad", "tracking RMS (rad)"),
                              (axes[1], "peak_interaction_nm", "peak |interaction torque| (N·m)")):
        data, pos, width = [], [], 0.8 / max(len(names), 1)
        for j, name in enumerate(names):
            for g_i, g in enumerate(MAS_LEVELS):
                data.append(episodes[name][metric][grades == g].ravel())
                pos.append(g_i + (j - (len(names) - 1) / 2) * width)
        boxes = ax.boxplot(data, positions=pos, widths=width * 0.9, patch_artist=True, showfliers=False)
        colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
        for k, patch in enumerate(boxes["boxes"]):
            patch.set_facecolor(colors[(k // len(MAS_LEVELS)) % len(colors)])
        ax.set_xticks(range(len(MAS_LEVELS)), [f"MAS {g:g}" for g in MAS_LEVELS])
        ax.set_ylabel(label)
    handles = [plt.Rectangle((0, 0), 1, 1, color=plt.rcParams["axes.prop_cycle"].by_key()["color"][j]) for j in
               range(len(names))]
    axes[1].legend(handles, names, fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def plot_example(traces: dict, dt: float, path, title: str = "") -> str:
    """Per controller: the six activations and the cuff's interaction torque over one movement."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from elbow_jax.muscles.elbow import MUSCLE_NAMES

    names = list(traces)
    fig, axes = plt.subplots(3, len(names), figsize=(4 * len(names), 7.5), sharex=True, squeeze=False)
    for j, name in enumerate(names):
        tr = traces[name]
        t = dt * np.arange(1, len(tr["error"]) + 1)
        axes[0, j].plot(t, tr["error"], "k")
        axes[0, j].set_title(name)
        axes[1, j].plot(t, tr["activation"], lw=1)
        axes[2, j].plot(t, tr["interaction_nm"], "C3")
        axes[2, j].set_xlabel("time (s)")
    axes[0, 0].set_ylabel("θ − θ_d (rad)")
    axes[1, 0].set_ylabel("activation")
    axes[1, -1].legend(MUSCLE_NAMES, fontsize=7)
    axes[2, 0].set_ylabel("interaction torque (N·m)")
    fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def _save(fig, path) -> str:
    import io as _io

    import matplotlib.pyplot as plt

    buf = _io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    io.write_bytes_atomic(path, buf.getvalue())
    return str(path)


def write_outputs(out, rows: list[dict], episodes: dict, traces: dict, dt: float, meta: str = "") -> dict:
    """``patient_suite.json`` (cell rows), ``patient_suite.md`` (summaries), ``patient_box.png``,
    ``patient_example.png`` in ``out``, each written atomically; returns their paths."""
    os.makedirs(out, exist_ok=True)
    md = "\n\n".join([f"# Patient suite\n\n{meta}".rstrip(), "## All patients", format_table(summary(rows)),
                      "## By Ashworth grade", format_table(summary(rows, ("mas",))),
                      "## By intent", format_table(summary(rows, ("intent",)))]) + "\n"
    paths = {"json": str(io.write_json_atomic(os.path.join(out, "patient_suite.json"), {"rows": rows, "meta": meta})),
             "md": str(io.write_text_atomic(os.path.join(out, "patient_suite.md"), md)),
             "box": plot_box(episodes, os.path.join(out, "patient_box.png")),
             "example": plot_example(traces, dt, os.path.join(out, "patient_example.png"),
                                     "MAS 2, half strength, cooperative: one reach")}
    return paths


__all__ = ["PATIENT_SUITE_SEED", "IN_BAND_RAD", "MAS_LEVELS", "STRENGTHS", "INTENTS", "CONFLICT_OFFSET_RAD", "METRICS", "cells",
           "cell_params", "episode_metrics", "run", "summary", "format_table", "example", "plot_box", "plot_example",
           "write_outputs"]
