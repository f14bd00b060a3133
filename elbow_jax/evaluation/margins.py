"""Robustness margins of any controller, measured in closed loop: how much extra delay, actuator lag and model error
it takes before the controller stops working.

Classical control reports gain and phase (delay) margins of a linear loop; these are their closed-loop,
nonlinear counterparts on the rehabilitation suite's held-out episodes. For each axis the controller runs on a
fixed subset (``n_per_family`` episodes of each of :data:`FAMILIES`, drawn with :data:`~.rehab.SUITE_SEED` as the
suite draws them, patients and all) at every grid value, and the **margin** is the largest grid value ``v`` such
that at every grid value up to ``v`` both

- the success rate (max error after 2 s <= 0.175 rad, :func:`.rehab.episode_metrics`) is >= ``success_min`` (0.99),
- the median RMS error after 2 s is <= ``rms_factor`` (2) x the nominal median (extra 0),

hold (0 when the nominal itself fails; the grid's largest value when none fails, marked ``censored``). Axes:

- ``delay_steps``: the commanded torque acts ``k`` steps later (zero before), what ``ElbowEnv(delay_steps=k)`` does,
  but added outside the policy, so its observation is unchanged (a learned policy sees what it was trained on);
- ``lag_s``: an extra first-order actuator lag ``T τ̇ = u - τ`` (s) after that delay, with the exact zero-order-hold
  update of :mod:`elbow_jax.env.realism` (the plant gets the step's mean torque), in series with any lag of the
  MDP's own realism;
- ``inertia_pct`` / ``mass_pct``, ``+`` and ``-``: each patient's true inertia (mass) scaled by ``1 ± p/100`` while
  the controller keeps its own model.

Every grid value of every axis is one vmapped batch, and a family's params are a traced argument: one compile per
controller and env (:func:`program`, cached) serves all axes and families. Library::

    from elbow_jax.evaluation import margins
    table = margins.margins({"pid": rehab.fixed(pid)}, base=EnvParams())
    print(margins.format_table(table))
"""

from __future__ import annotations

import functools
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from elbow_jax.env import ElbowEnv, EnvParams
from elbow_jax.env.evaluate import Policy
import elbow_jax.evaluation.rehab as rehab

FAMILIES = ("steps", "reaches", "sinusoids", "recorded_style")
SUCCESS_MIN, RMS_FACTOR = 0.99, 2.0
GRIDS = {
    "delay_steps": tuple(range(0, 16)),
    "lag_s": (0.0, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.5),
    "inertia_pct+": (0.0, 10.0, 25.0, 50.0, 75.0, 100.0, 150.0, 200.0, 300.0),
    "inertia_pct-": (0.0, 10.0, 25.0, 40.0, 50.0, 60.0, 75.0, 90.0),
    "mass_pct+": (0.0, 10.0, 25.0, 50.0, 75.0, 100.0, 150.0, 200.0, 300.0),
    "mass_pct-": (0.0, 10.0, 25.0, 50.0, 75.0, 90.0, 100.0),
}
AXES = tuple(GRIDS)


def perturbed(policy: Policy, delay_steps, lag_s, max_delay: int) -> Policy:
    """``policy`` with its (clipped) command delayed by ``delay_steps`` (int, may be traced, <= ``max_delay``
    static) and then passed through a first-order lag of ``lag_s`` (s; 0: none). The returned torque is the step's
    mean lag output, so ``ElbowEnv.step_torque`` applies exactly what the delayed, lagged actuator would."""

    def init(params):
        return policy.init(params), jnp.zeros(max_delay + 1, jnp.result_type(float)), jnp.zeros((), jnp.result_type(float))

    def act(carry, obs, state, params):
        pc, buf, torque = carry
        tau, pc = policy.act(pc, obs, state, params)
        tau = jnp.clip(jnp.reshape(tau, ()), -params.torque_max, params.torque_max)
        buf = jnp.concatenate([tau[None].astype(buf.dtype), buf[:-1]])
        u = buf[delay_steps]
        has_lag = lag_s > 0
        safe = jnp.where(has_lag, lag_s, 1.0)
        decay = jnp.where(has_lag, jnp.exp(-params.dt / safe), 0.0)
        mean = jnp.where(has_lag, u + (torque - u) * (safe / params.dt) * (1.0 - decay), u)
        return mean, (pc, buf, u + (torque - u) * decay)

    return Policy(init=init, act=act, env=policy.env)


def _scaled(state0, params: EnvParams, inertia, mass):
    """``(state0, params)`` with the true patient's inertia and mass multiplied by ``inertia``, ``mass``."""
    scale = lambda phys: phys.replace(inertia=phys.inertia * inertia, mass=phys.mass * mass)
    if state0.patient is not None:
        return state0.replace(patient=state0.patient.replace(physics=scale(state0.patient.physics))), params
    return state0, params.replace(physics=scale(params.physics))


def axis_values(axis: str, grid) -> dict:
    """``{delay, lag, inertia, mass}`` arrays (one entry per grid value) of one axis."""
    g = np.asarray(grid, np.float64)
    one, zero = np.ones_like(g), np.zeros_like(g)
    sign = -1.0 if axis.endswith("-") else 1.0
    return {"delay": (g if axis == "delay_steps" else zero).astype(np.int32),
            "lag": g if axis == "lag_s" else zero,
            "inertia": 1.0 + sign * g / 100.0 if axis.startswith("inertia") else one,
            "mass": 1.0 + sign * g / 100.0 if axis.startswith("mass") else one}


@functools.lru_cache(maxsize=64)
def program(env, factory, max_delay: int, n_steps: int):
    """The one jitted program of ``factory`` on ``env``: ``(delay, lag, inertia, mass) (n_values,), params, states
    (n,), keys (n,) -> (rms, success) (n_values, n)``, every axis's grid values in one batch and a family's
    :class:`EnvParams` a traced argument, so every family and axis of the same shapes reuses one compile.
    Cached per ``(env, factory, max_delay, n_steps)`` (a factory made anew each call, such as :func:`.rehab.fixed`'s,
    compiles anew)."""

    def one(delay, lag, inertia, mass, params, state0, key):
        params = params.replace(max_steps_in_episode=n_steps)  # the scan's length stays static
        s0, p = _scaled(state0, params, inertia, mass)
        pol = perturbed(factory(params, state0), delay, lag, max_delay)
        traj = rehab.rollout_from(env, pol, p, s0, key, key if p.realism is not None else None)
        m = rehab.episode_metrics(traj["error"], traj["torque"], p.dt)
        return m["rms_after_2s"], m["success"]

    over_episodes = jax.vmap(one, (None, None, None, None, None, 0, 0))
    return jax.jit(jax.vmap(over_episodes, (0, 0, 0, 0, None, None, None)))


def sweep(factory, env, params: EnvParams, states, grids: Mapping, seed: int = rehab.SUITE_SEED) -> dict:
    """``{axis: {"rms": (n_grid, n), "succ": (n_grid, n)}}``: the per-episode RMS after 2 s (rad) and success of
    ``factory`` on the episodes ``states`` (one family's ``params``) at every value of every axis of ``grids``
    (``{axis: grid}``), all in one call of :func:`program`."""
    axes = list(grids)
    parts = [axis_values(axis, grids[axis]) for axis in axes]
    vals = {k: jnp.asarray(np.concatenate([part[k] for part in parts])) for k in ("delay", "lag", "inertia", "mass")}
    max_delay = max((max(grids[a]) for a in axes if a == "delay_steps"), default=0)
    keys = jax.random.split(jax.random.key(seed + 1), states.x.shape[0])
    run = program(env, factory, int(max_delay), int(params.max_steps_in_episode))
    rms, succ = (np.asarray(v) for v in run(vals["delay"], vals["lag"], vals["inertia"], vals["mass"], params, states,
                                           keys))
    ends = np.cumsum([len(grids[a]) for a in axes])
    return {a: {"rms": rms[e - len(grids[a]):e], "succ": succ[e - len(grids[a]):e]} for a, e in zip(axes, ends)}


def sweep_axis(factory, env, params: EnvParams, states, axis: str, grid, seed: int = rehab.SUITE_SEED) -> dict:
    """``{"rms": (n_grid, n), "succ": (n_grid, n)}`` of one axis (:func:`sweep` with that axis alone)."""
    return sweep(factory, env, params, states, {axis: tuple(grid)}, seed)[axis]


def margin_of(grid, success, median_rms, success_min: float = SUCCESS_MIN, rms_factor: float = RMS_FACTOR):
    """``(margin, censored)``: the largest ``grid`` value up to which every value passes (grid[0] the nominal)."""
    ok = (np.asarray(success) >= success_min) & (np.asarray(median_rms) <= rms_factor * median_rms[0])
    if not ok[0]:
        return 0.0, False
    fails = np.flatnonzero(~ok)
    if fails.size == 0:
        return float(grid[-1]), True
    return float(grid[fails[0] - 1]), False


def margins(policies: Mapping[str, rehab.Factory], base: EnvParams | None = None, env: ElbowEnv | None = None,
            n_per_family: int = 64, families=FAMILIES, population=None, seed: int = rehab.SUITE_SEED,
            axes=AXES, grids: Mapping | None = None, success_min: float = SUCCESS_MIN,
            rms_factor: float = RMS_FACTOR, log=None) -> list[dict]:
    """One row per (controller, axis): ``margin``, ``censored``, the grid and the pooled ``success`` and
    ``median_rms`` (rad) at every value; see the module docstring. ``policies``: ``{name: factory}``
    (:func:`.rehab.fixed` for a plain policy); ``base``/``env``/``population`` as in :func:`.rehab.suite`."""
    import elbow_jax.env.patients as patients

    base = (EnvParams() if base is None else base).replace(task=None, population=None)
    env = ElbowEnv(base.max_actions) if env is None else env
    population = patients.uniform(0.3) if population is None else population
    grids = {**GRIDS, **dict(grids or {})}
    drawn = [rehab.draw_episodes(fam, n_per_family, base, population, seed, env) for fam in families]
    grids = {axis: tuple(grids[axis]) for axis in axes}
    rows = []
    for name, factory in policies.items():
        swept = [sweep(factory, env, params, states, grids, seed) for params, states in drawn]
        for axis, grid in grids.items():
            parts = [by_axis[axis] for by_axis in swept]
            rms = np.concatenate([p["rms"] for p in parts], axis=1)
            succ = np.concatenate([p["succ"] for p in parts], axis=1)
            success, median = succ.mean(1), np.median(rms, 1)
            margin, censored = margin_of(grid, success, median, success_min, rms_factor)
            rows.append({"controller": name, "axis": axis, "margin": margin, "censored": censored,
                         "grid": list(grid), "success": success.tolist(), "median_rms": median.tolist(),
                         "nominal_success": float(success[0]), "nominal_median_rms": float(median[0]),
                         "n": int(rms.shape[1])})
            if log:
                log(f"{name:22s} {axis:14s} margin {margin:g}{'+' if censored else ''}")
    return rows


UNITS = {"delay_steps": "steps", "lag_s": "s", "inertia_pct+": "%", "inertia_pct-": "%", "mass_pct+": "%",
         "mass_pct-": "%"}


def format_table(rows: list[dict]) -> str:
    """The margins as a markdown table: one row per controller, one column per axis (``≥ v``: no failure on the
    grid up to ``v``), then the nominal success rate and median RMS."""
    axes = list(dict.fromkeys(r["axis"] for r in rows))
    by = {}
    for r in rows:
        by.setdefault(r["controller"], {})[r["axis"]] = r
    head = ["controller", *[f"{a} ({UNITS.get(a, '')})" for a in axes], "nominal success", "nominal median RMS (rad)"]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    for name, cells in by.items():
        shown = [("≥ " if cells[a]["censored"] else "") + f"{cells[a]['margin']:g}" if a in cells else "" for a in axes]
        first = next(iter(cells.values()))
        lines.append("| " + " | ".join([name, *shown, f"{first['nominal_success']:.3f}",
                                        f"{first['nominal_median_rms']:.3g}"]) + " |")
    return "\n".join(lines) + "\n"
