"""Where the device's positive work goes (issue 21's assist target, ``benchmarks/patient.py --work-split``).

Per held-out episode: the device's positive work Σ max(0, τ φ̇) dt split by the therapy target's phase (``rise``:
θ̇_d > :data:`MOVING_RAD_S`, the forearm lifted against gravity as θ grows; ``lower``: θ̇_d < −that; ``hold``: the
rest), the patient's positive muscle work and the device's negative work (its braking, free) in the same phases,
and the patient's static holding torque amplitude m g l (N·m, the forearm-hand's weight times its lever; the heavier
patient needs more support). :func:`by_mass`
groups the episodes into terciles of m g l. Holding still costs no positive work (φ̇ = 0), so a support's price is
paid in the rises; the lowering is free unless the device pushes down."""

from __future__ import annotations

MOVING_RAD_S = 0.05
PHASES = ("rise", "hold", "lower")
N_MASS_GROUPS = 3


def episode_split(env, infos, key, params) -> dict:
    """``{work_<phase>_j, muscle_<phase>_j, mgl_nm}`` of one episode run by
    :func:`elbow_jax.controllers.assist.episode` from ``key`` (its reset redone here for the patient and task)."""
    import jax
    import jax.numpy as jnp

    k_reset, _ = jax.random.split(key)
    _, state = env.reset(k_reset, params)
    n_steps = infos["device_power_w"].shape[0]
    # the step's mean reference velocity, as device_power_w takes the step's mean φ̇
    t = jnp.arange(n_steps + 1)
    theta_d_dot = jax.vmap(lambda s: env.reference(state, params, s)[1])(t)
    v = 0.5 * (theta_d_dot[:-1] + theta_d_dot[1:])
    masks = {"rise": v > MOVING_RAD_S, "lower": v < -MOVING_RAD_S}
    masks["hold"] = ~(masks["rise"] | masks["lower"])
    device = jax.nn.relu(infos["device_power_w"]) * params.dt
    brake = jax.nn.relu(-infos["device_power_w"]) * params.dt
    muscle = jax.nn.relu(infos["muscle_power_w"]) * params.dt
    b = state.body.body
    out = {"mgl_nm": b.mass * b.gravity * b.length}
    for phase, m in masks.items():
        out[f"work_{phase}_j"] = jnp.sum(jnp.where(m, device, 0.0))
        out[f"muscle_{phase}_j"] = jnp.sum(jnp.where(m, muscle, 0.0))
        out[f"brake_{phase}_j"] = jnp.sum(jnp.where(m, brake, 0.0))
    return out


SPLIT_METRICS = tuple(f"{k}_{p}_j" for k in ("work", "muscle", "brake") for p in PHASES)


def by_mass(per_episode: dict, in_band, device_work_j) -> dict:
    """``{metric: (S, G)}``: per seed the means of ``device_work_j``, ``in_band`` and each phase's work over the
    episodes of each m g l tercile (``per_episode`` and the two arrays (S, N) per episode; the terciles' edges
    from the episodes', the same for every seed: the episodes are the same patients)."""
    import numpy as np

    mgl = np.asarray(per_episode["mgl_nm"])[0]
    edges = np.quantile(mgl, np.linspace(0, 1, N_MASS_GROUPS + 1)[1:-1])
    group = np.searchsorted(edges, mgl)
    arrays = {"device_work_j": device_work_j, "in_band": in_band, "mgl_nm": per_episode["mgl_nm"],
              **{m: per_episode[m] for m in SPLIT_METRICS if m.startswith("work_")}}
    return {m: np.stack([np.mean(np.asarray(a)[:, group == g], axis=1) for g in range(N_MASS_GROUPS)], axis=1)
            for m, a in arrays.items()}


def format_split(cell: str, rows: dict) -> str:
    """The phase and mass-tercile tables of the rows that carry a split (median over seeds)."""
    import numpy as np

    med = lambda v: f"{np.median(np.asarray(v)):.3g}"  # noqa: E731
    lines = [f"#### {cell}: work by phase (J per episode; the device's positive, the patient's muscles' positive, "
             "the device's negative: its braking)", "",
             "| controller | " + " | ".join(f"{k} {p}" for k in ("device", "muscle", "brake") for p in PHASES) + " |",
             "|" + "---|" * (1 + 3 * len(PHASES))]
    split = {k: r for k, r in rows.items() if "work_rise_j" in r}
    for name, r in split.items():
        lines.append("| " + " | ".join([name] + [med(r[m]) for m in SPLIT_METRICS]) + " |")
    lines += ["", f"#### {cell}: by the patient's m g l tercile (light → heavy): device work J / in band", "",
              "| controller | " + " | ".join(f"tercile {g + 1}" for g in range(N_MASS_GROUPS)) + " |",
              "|" + "---|" * (1 + N_MASS_GROUPS)]
    for name, r in split.items():
        g = r["by_mass"]
        cells = [f"{med(np.asarray(g['device_work_j'])[:, i])} / {med(np.asarray(g['in_band'])[:, i])} "
                 f"(rise {med(np.asarray(g['work_rise_j'])[:, i])}, m g l {med(np.asarray(g['mgl_nm'])[:, i])})"
                 for i in range(N_MASS_GROUPS)]
        lines.append("| " + " | ".join([name] + cells) + " |")
    return "\n".join(lines)
