"""A learned policy against classical control and the exact optimum of its MDP: tables, plots, robustness.

Library (``train.py`` calls :func:`compare` and :func:`format_table`)::

    from elbow_jax.evaluation import compare
    rows = compare.compare({"dqn": policy, **compare.reference_policies(params)}, params)
    print(compare.format_table(rows))

Command line::

    elbow-jax compare [--run DIR] [--out DIR]      # table, tracking plot, robustness
    elbow-jax compare --grid-study                  # value-iteration grid refinement
    elbow-jax compare --paper-context               # the paper's 0.0021 rad² in context

Without ``--run`` the paper-config DQN (``DQNConfig()``, ``make_hparams``) is
trained first. With ``--run DIR`` the policy (best parameters unless
``--which final``) and MDP of a ``train.py`` run folder of any learner are
loaded with :func:`elbow_jax.agents.runs.load_run`; a continuous learner meets the
classical controllers unquantized and the ``trajopt`` row, the
continuous-torque optimum. ``--suite rehab`` runs the held-out rehabilitation
suite (:mod:`elbow_jax.evaluation.rehab`) on the run instead. Files written to
``--out`` (default ``runs/compare``): ``comparison.csv``/``.md``,
``tracking.png``, ``robustness.csv``/``.md``, ``robustness.png`` (or
``grid_study.*``, ``paper_context.*``).

Fairness: every controller acts on the same MDP (dt, ``±torque_max``, reward,
γ) and, unless ``--continuous``, on the DQN's discrete levels (classical
controllers through :func:`elbow_jax.controllers.quantized`). Model-based
controllers (optimum, LQR, computed torque, PID's feed-forward) use the
nominal arm; in the robustness study the patient differs from it.
"""

from __future__ import annotations

import csv
import math
import os
from typing import Mapping, Sequence

import jax
import numpy as np

import elbow_jax.controllers as ctl
import elbow_jax.env.evaluate as evaluate
from elbow_jax.dynamics import ElbowParams
from elbow_jax.env import EnvParams
from elbow_jax.env.evaluate import DEFAULT_BAND_RAD, Policy
from elbow_jax.env.references import Constant

CONTROLLERS = ("dqn", "optimum", "lqr", "pid", "computed_torque")
PAPER_MSTE = 0.0021  # rad², the paper's reported figure
TRAJOPT_TAIL_STEPS = 100  # planned past the horizon: no end-of-episode relaxation

TABLE_COLUMNS = (
    ("mste", "MSTE (rad²)"),
    ("steady_state_mse", "steady-state MSE (rad²)"),
    ("settling_time", "settling time (s)"),
    ("overshoot", "overshoot (rad)"),
    ("steady_state_rms", "steady-state RMS (rad)"),
    ("sum_abs_tau", "Σ\\|τ\\| (N·m)"),
    ("total_variation", "Σ\\|Δτ\\| (N·m)"),
    ("n_switches", "switches > 0.1 N·m"),
    ("discounted_return", "discounted return"),
)
ROBUST_COLUMNS = (
    ("scenario", "scenario"),
    ("mste_median", "MSTE median (rad²)"),
    ("mste_p95", "MSTE p95 (rad²)"),
    ("tail_mse_median", "MSE after t_d, median (rad²)"),
    ("tail_mse_p95", "MSE after t_d, p95 (rad²)"),
)


# --------------------------------------------------------------------------- the policies

def target_angle(params: EnvParams) -> float:
    """θ_d (rad) at the end of the episode: the target of a constant or reaching reference."""
    return float(params.reference(params.max_steps_in_episode * params.dt)[0])


def reference_policies(params: EnvParams, gamma: float = 0.99, grid: ctl.Grid = ctl.Grid(),
                       model: ElbowParams | None = None, quantize: bool = True,
                       trajopt: bool = False) -> dict[str, Policy]:
    """``optimum``, ``lqr``, ``pid``, ``computed_torque`` (and ``trajopt``) for the MDP ``params``.

    Each uses ``model`` (default ``params.physics``) as its arm. The optimum is
    the greedy policy of :func:`~elbow_jax.controllers.value_iteration` on
    ``grid`` with discount ``gamma`` (already on the DQN's levels); it needs a
    :class:`~elbow_jax.env.references.Constant` reference and is left out
    otherwise. With ``quantize`` the other three are rounded to the nearest of
    the ``n_actions`` levels; they are always limited to ``±torque_max``.
    ``trajopt`` adds the open-loop continuous-torque optimum of the same
    discounted cost (:func:`elbow_jax.controllers.trajopt.optimize`, with a tail so the hold
    is that of the infinite-horizon MDP): the yardstick of continuous learners.
    """
    model = params.physics if model is None else model
    wrap = ctl.quantized if quantize else ctl.saturated
    out: dict[str, Policy] = {}
    if isinstance(params.reference, Constant):
        out["optimum"] = ctl.optimum_policy(ctl.value_iteration(params, grid, gamma, model=model))
    out["lqr"] = wrap(ctl.lqr(params, gamma, model))
    out["pid"] = wrap(ctl.pid(ctl.pid_gains(ctl.PID_POLE, target_angle(params), model), model))
    out["computed_torque"] = wrap(ctl.computed_torque(model=model))
    if trajopt:
        import elbow_jax.controllers.trajopt as trajopt_mod

        plan = trajopt_mod.optimize(params.replace(physics=model), gamma, tail_steps=TRAJOPT_TAIL_STEPS)
        out["trajopt"] = trajopt_mod.open_loop(plan.torque)
    return out


# --------------------------------------------------------------------------- the comparison table

def evaluate_policies(policies: Mapping[str, Policy], params: EnvParams, key=None, gamma: float = 0.99,
                      band: float = DEFAULT_BAND_RAD, envs: Mapping | None = None) -> dict[str, tuple[dict, dict]]:
    """``{name: (trajectory, metrics)}`` of one jitted rollout per policy (numpy arrays and floats).

    ``envs`` optionally gives a policy its own env (a learner trained with another observation mode).
    """
    key = jax.random.PRNGKey(0) if key is None else key
    out = {}
    for name, policy in policies.items():
        env = (envs or {}).get(name)
        traj, m = jax.jit(lambda k, p=policy, e=env: evaluate.evaluate(p, params, k, gamma, band, env=e))(key)
        out[name] = ({k: np.asarray(v) for k, v in traj.items()}, {k: float(v) for k, v in m.items()})
    return out


def compare(policies: Mapping[str, Policy], params: EnvParams, key=None, gamma: float = 0.99,
            band: float = DEFAULT_BAND_RAD, envs: Mapping | None = None) -> list[dict]:
    """One row per policy on the MDP ``params``: the :func:`elbow_jax.env.evaluate.metrics` of a greedy episode.

    Args:
      policies: ``{name: Policy}`` in table order, e.g. ``{"dqn": ..., **reference_policies(params)}``.
      params: the scenario (the paper's: ``EnvParams()``); every policy runs on it unchanged.
      key: PRNG key of the reset (matters only with random initial-state ranges).
      gamma: discount of ``discounted_return`` (the DQN's γ).
      band: settling band in rad.

    Returns:
      ``[{"controller": name, "mste": ..., "steady_state_mse": ..., "settling_time": ...,
      "overshoot": ..., "sum_abs_tau": ..., "discounted_return": ..., ...}, ...]``, plain floats
      (NaN where an episode never settles); print with :func:`format_table`.
    """
    results = evaluate_policies(policies, params, key, gamma, band, envs)
    return [{"controller": name, **m} for name, (_, m) in results.items()]


def _fmt(value) -> str:
    if isinstance(value, str):
        return value
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    if isinstance(value, (int, np.integer)):
        return str(value)
    a = abs(value)
    if a != 0 and (a < 1e-3 or a >= 1e5):
        return f"{value:.3e}"
    return f"{value:.5g}" if a < 1 else f"{value:.6g}"


def format_table(rows: Sequence[Mapping], columns=TABLE_COLUMNS, first: str = "controller") -> str:
    """A markdown table of ``rows`` with ``first`` then ``columns`` (``(key, header)`` pairs)."""
    cols = [(first, first)] + [c for c in columns if c[0] != first]
    lines = ["| " + " | ".join(h for _, h in cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    lines += ["| " + " | ".join(_fmt(r.get(k)) for k, _ in cols) + " |" for r in rows]
    return "\n".join(lines)


def write_csv(rows: Sequence[Mapping], path: str) -> str:
    """Write ``rows`` (dicts) as CSV atomically (temporary name, then rename)."""
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    tmp = f"{path}.tmp"
    with open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)
    return path


def write_text(text: str, path: str) -> str:
    tmp = f"{path}.tmp"
    with open(tmp, "w") as fh:
        fh.write(text if text.endswith("\n") else text + "\n")
    os.replace(tmp, path)
    return path


# --------------------------------------------------------------------------- DQN


# --------------------------------------------------------------------------- CLI


def learner_gap(results: Mapping[str, tuple[dict, dict]], name: str = "dqn", ref: str | None = None) -> str:
    """One line: the learner's MSTE and discounted return against its yardstick ("" if absent).

    The yardstick ``ref`` is ``optimum`` (value iteration on the levels) for discrete learners and
    ``trajopt`` (the continuous optimum) for continuous ones; by default ``optimum`` when present.
    """
    ref = ref or ("optimum" if "optimum" in results else "trajopt")
    if name not in results or ref not in results:
        return ""
    d, o = results[name][1], results[ref][1]
    what = "the exact optimum" if ref == "optimum" else "trajopt (the continuous-torque optimum)"
    label = "DQN" if name == "dqn" else name
    return (f"{label} gap to {what}: MSTE {d['mste'] - o['mste']:+.3e} rad² "
            f"({100 * (d['mste'] / o['mste'] - 1):+.1f}%), discounted return "
            f"{d['discounted_return'] - o['discounted_return']:+.4f}")


