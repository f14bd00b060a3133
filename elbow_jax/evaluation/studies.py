"""Studies beyond one comparison table: robustness over patients and disturbances, the value-iteration
grid refinement, and the paper's 0.0021 rad² in context (``elbow-jax compare`` runs them)."""

from __future__ import annotations

import dataclasses
import time
from typing import Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

import elbow_jax.controllers as ctl
import elbow_jax.env.evaluate as evaluate
from elbow_jax.evaluation.compare import PAPER_MSTE, evaluate_policies
from elbow_jax.dynamics import ElbowParams
from elbow_jax.env import EnvParams
from elbow_jax.env.evaluate import DEFAULT_BAND_RAD, Policy
from elbow_jax.env.references import MinimumJerk


# --------------------------------------------------------------------------- robustness

@dataclasses.dataclass(frozen=True)
class Disturbance:
    """External torque the controller does not see: ``kind`` "step" (``amplitude`` N·m from
    ``t_on`` s on) or "sine" (``amplitude·sin(2π (t - t_on)/period)`` from ``t_on`` on)."""

    amplitude: float = 1.0
    t_on: float = 3.0
    kind: str = "step"
    period: float = 1.0

    def __call__(self, t, amplitude=None):
        amp = self.amplitude if amplitude is None else amplitude
        on = (t >= self.t_on).astype(jnp.result_type(float))
        if self.kind == "sine":
            return amp * on * jnp.sin(2.0 * jnp.pi * (t - self.t_on) / self.period)
        return amp * on


def sample_patients(key, nominal: ElbowParams = ElbowParams(), n: int = 1000, spread: float = 0.3) -> ElbowParams:
    """``n`` patients: inertia, damping, mass and length each ``nominal·U(1 - spread, 1 + spread)``, same g."""
    u = jax.random.uniform(key, (4, n), minval=1.0 - spread, maxval=1.0 + spread)
    return ElbowParams(inertia=nominal.inertia * u[0], damping=nominal.damping * u[1], mass=nominal.mass * u[2],
                       length=nominal.length * u[3], gravity=jnp.full((n,), nominal.gravity))


def _population_metrics(policy: Policy, params: EnvParams, physics: ElbowParams, amplitudes, disturbance,
                        key, gamma, band):
    """Per-patient MSTE and mean e² over t >= t_on, vmapped over (patient, disturbance amplitude)."""

    def one(phys, amp):
        p = params.replace(physics=phys)
        traj = evaluate.rollout(policy, p, key, disturbance=lambda t: disturbance(t, amp))
        m = evaluate.metrics(traj, gamma, band)
        late = (traj["time"] >= disturbance.t_on) & (jnp.arange(traj["time"].shape[0]) > 0)
        tail = jnp.sum(jnp.where(late, traj["error"] ** 2, 0.0)) / jnp.maximum(jnp.sum(late), 1)
        return m["mste"], tail

    return jax.jit(jax.vmap(one))(physics, amplitudes)


def robustness(policies: Mapping[str, Policy], params: EnvParams, key=None, n_patients: int = 1000,
               spread: float = 0.3, disturbance: Disturbance = Disturbance(), gamma: float = 0.99,
               band: float = DEFAULT_BAND_RAD) -> tuple[list[dict], dict]:
    """Median and 95th percentile of MSTE over patients and under an unseen torque disturbance.

    Scenarios: ``nominal + disturbance`` (the nominal arm, ``disturbance``),
    ``patients`` (``n_patients`` from :func:`sample_patients` around
    ``params.physics``), ``patients + disturbance``. Each policy keeps its own
    (nominal) model. ``tail_mse`` is the mean e² over the states at
    ``t >= disturbance.t_on``. Returns ``(rows, samples)`` with
    ``samples[scenario][controller]`` a dict of per-patient ``mste`` and ``tail_mse`` arrays.
    """
    key = jax.random.PRNGKey(0) if key is None else key
    k_pat, k_reset = jax.random.split(key)
    patients = sample_patients(k_pat, params.physics, n_patients, spread)
    nominal = jax.tree.map(lambda a: jnp.asarray(a)[None], params.physics)
    physics = jax.tree.map(lambda a, b: jnp.concatenate([a, b, b]), nominal, patients)
    amp = float(disturbance.amplitude)
    amplitudes = jnp.concatenate([jnp.full((1,), amp), jnp.zeros(n_patients), jnp.full((n_patients,), amp)])
    slices = {"nominal + disturbance": slice(0, 1), "patients": slice(1, 1 + n_patients),
              "patients + disturbance": slice(1 + n_patients, 1 + 2 * n_patients)}
    rows, samples = [], {s: {} for s in slices}
    for name, policy in policies.items():
        mste, tail = (np.asarray(a) for a in _population_metrics(policy, params, physics, amplitudes,
                                                               disturbance, k_reset, gamma, band))
        for scen, sl in slices.items():
            samples[scen][name] = {"mste": mste[sl], "tail_mse": tail[sl]}
            rows.append({"controller": name, "scenario": scen,
                         "mste_median": float(np.median(mste[sl])), "mste_p95": float(np.percentile(mste[sl], 95)),
                         "tail_mse_median": float(np.median(tail[sl])),
                         "tail_mse_p95": float(np.percentile(tail[sl], 95))})
    return rows, samples


# --------------------------------------------------------------------------- grid study and paper context

def grid_study(params: EnvParams = EnvParams(), sizes: Sequence[int] = (51, 101, 201, 401), gamma: float = 0.99,
               grid: ctl.Grid = ctl.Grid(), key=None) -> list[dict]:
    """Value iteration at ``sizes`` points per axis: its iterations, residual, V(x0) and the greedy episode.

    ``v_x0`` is the interpolated V at the initial state (infinite-horizon
    discounted value); the rollout columns are of the 300-step episode.
    """
    rows = []
    x0 = jnp.asarray([params.theta0_low, params.theta_dot0_low])
    for n in sizes:
        t0 = time.perf_counter()
        sol = ctl.value_iteration(params, dataclasses.replace(grid, n_theta=n, n_theta_dot=n), gamma)
        sol.v.block_until_ready()
        seconds = time.perf_counter() - t0
        v0 = float(ctl.value_at(sol, x0))
        (_, m), = evaluate_policies({"optimum": ctl.optimum_policy(sol)}, params, key, gamma).values()
        rows.append({"points_per_axis": n, "sweeps": int(sol.n_iter), "residual": float(sol.residual),
                     "v_x0": v0, "mste": m["mste"], "steady_state_mse": m["steady_state_mse"],
                     "settling_time": m["settling_time"], "discounted_return": m["discounted_return"],
                     "solve_s": seconds})
    return rows


def _crossing(xs, ys, level=PAPER_MSTE) -> float:
    """First ``x`` where the (log-log interpolated) decreasing ``ys`` reaches ``level``; NaN if never."""
    for i in range(1, len(xs)):
        if ys[i - 1] > level >= ys[i]:
            lx0, lx1, ly0, ly1 = np.log([xs[i - 1], xs[i], ys[i - 1], ys[i]])
            return float(np.exp(lx0 + (np.log(level) - ly0) * (lx1 - lx0) / (ly1 - ly0)))
    return float("nan")


def paper_context(params: EnvParams = EnvParams(), gamma: float = 0.99, grid: ctl.Grid = ctl.Grid(),
                  quick: bool = False, log: Callable[[str], None] = lambda s: None) -> list[dict]:
    """Where the paper's MSTE of 0.0021 rad² is reachable: rows ``condition, setting, value_rad2, note``.

    ``floor`` values are :func:`~elbow_jax.controllers.mste_floor` (any
    controller, continuous torque, open loop from the initial state);
    ``optimum`` values are the value-iteration policy on the DQN's levels.
    Thresholds are log-log interpolations between the swept settings.
    """
    rows: list[dict] = []

    def add(condition, setting, value, note=""):
        rows.append({"condition": condition, "setting": setting, "value_rad2": float(value), "note": note})
        log(f"{condition:<38} {setting:<32} {value:.6g}  {note}")

    n = int(params.max_steps_in_episode)
    floor, _ = ctl.mste_floor(params)
    add("defaults, from rest", f"dt={params.dt}, ±{params.torque_max} N·m, T={n}", floor,
        "floor: no controller can go lower")
    sol = ctl.value_iteration(params, grid, gamma)
    res = evaluate_policies({"optimum": ctl.optimum_policy(sol)}, params, None, gamma)
    traj, m = res["optimum"]
    add("defaults, from rest", "exact optimum (VI), 11 levels", m["mste"], "what the optimum reaches")
    add("defaults, from rest", "exact optimum, mean incl. e_0", m["mste_with_initial"], "k = 0..T")
    add("excluding the transient", "optimum, after settling (±0.02 rad)", m["steady_state_mse"],
        f"settles at {m['settling_time']:.2f} s")
    late = traj["time"] >= 2.0
    add("excluding the transient", "optimum, t >= 2 s", float(np.mean(traj["error"][late] ** 2)), "")

    total = floor * n  # Σ e² of the optimal transient; continuous torque then holds θ_d exactly
    add("horizon (dt fixed)", f"T* = {total / PAPER_MSTE:.0f} steps = {total / PAPER_MSTE * params.dt:.0f} s",
        PAPER_MSTE, f"floor(T) = {total:.4g}/T for T >= {n}")
    if not quick:
        add("horizon (dt fixed)", "T = 1000 steps (solved)", ctl.mste_floor(params, n_steps=1000)[0],
            f"formula: {total / 1000:.4g}")

    torques = (5.0, 50.0) if quick else (5.0, 10.0, 20.0, 50.0, 100.0, 200.0, 500.0, 1000.0)
    floors = [floor] + [ctl.mste_floor(params.replace(torque_max=t))[0] for t in torques[1:]]
    for t, f in zip(torques[1:], floors[1:]):
        add("torque range", f"±{t:g} N·m", f, "floor")
    add("torque range", f"threshold ±{_crossing(torques, floors):.0f} N·m", PAPER_MSTE, "interpolated")

    dts = (0.02, 0.3) if quick else (0.02, 0.05, 0.1, 0.2, 0.3, 0.5)
    floors = [floor] + [ctl.mste_floor(params.replace(dt=d))[0] for d in dts[1:]]
    for d, f in zip(dts[1:], floors[1:]):
        add(f"time step ({n} steps)", f"dt = {d:g} s", f, f"floor, {n * d:g} s horizon")
    add(f"time step ({n} steps)", f"threshold dt = {_crossing(dts, floors):.3g} s", PAPER_MSTE, "interpolated")

    at_target = params.replace(theta0_low=params.reference.theta, theta0_high=params.reference.theta)
    res = evaluate_policies({"optimum": ctl.optimum_policy(sol)}, at_target, None, gamma)
    add("initial state at the target", "exact optimum, 11 levels", res["optimum"][1]["mste"],
        "continuous-torque floor is 0")

    mj = params.replace(reference=MinimumJerk(params.theta0_low, params.reference.theta, 2.0))
    add("smooth reference", "minimum-jerk 0 → θ_d in 2 s, floor", ctl.mste_floor(mj)[0], "")
    res = evaluate_policies({"ct": ctl.quantized(ctl.computed_torque())}, mj, None, gamma)
    add("smooth reference", "computed torque, 11 levels", res["ct"][1]["mste"], "")

    e0 = params.reference.theta - params.theta0_low
    add("averaging convention", f"e_0²/{n} = (π/4)²/{n}", e0**2 / n,
        "a 300-sample mean in which only the initial error is nonzero")
    add("averaging convention", f"e_0²/{n + 1}", e0**2 / (n + 1), "the same over 301 samples")
    return rows


