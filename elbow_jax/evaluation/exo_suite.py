"""The held-out rehabilitation suite under the exoskeleton preset: every controller through the same sensor and
actuator, on held-out devices and held-out patients.

What differs from :func:`elbow_jax.evaluation.rehab.suite` (whose families, metrics and rows it reuses):

- **the device**: every episode's MDP carries ``Realism(exo=EXO_PRESET.replace(spread=S))``
  (:mod:`elbow_jax.env.exo`: 14-bit encoder, filtered-difference velocity, 3.7 Hz series-elastic lag,
  100 N·m/s rate limit, unmodelled friction) and every env its one step of computation delay
  (``delay_steps >= 1``); with ``S > 0`` each device value is drawn per episode within ±S;
- **held out**: the devices, patients and movements are drawn with :data:`EXO_SUITE_SEED` (911_2031), a seed that no
  training, sweep or other suite in elbow_jax uses (training draws from the run's ``--seed``, the ideal-loop
  suite from :data:`~elbow_jax.evaluation.rehab.SUITE_SEED`);
- **the same sensor for every row**: learned, tuned and paper-tuned controllers all read ``EnvState.measured``
  (:func:`elbow_jax.controllers.classical.measured_x`) and drive the same delayed, lagged, rate-limited motor;
  only the rows named ``*_true`` (computed torque and the trajopt oracle with each patient's own model) read the
  true model;
- **row names** (:data:`PAPER_LABELS`): the builtin classical rows are the paper-tuned designs on the nominal model,
  never tuned for the task: ``pid_paper``, ``computed_torque_nominal``, ``lqr_ff_nominal``; the true-model rows
  ``computed_torque_true``, ``oracle_true``. Tuned rows (``pid_tuned``, ...) come in as policies;
- **margins** (optional, ``margin_episodes > 0``): :func:`elbow_jax.evaluation.margins.margins` of each given policy
  and of the paper PID and nominal computed torque, on the fixed held-out subset of ``margin_episodes`` episodes per
  family (the first ones of the same draw), under the same device.

Library::

    from elbow_jax.evaluation import exo_suite
    rows, margin_rows = exo_suite.run({"apg": rehab.fixed(policy)}, envs={"apg": env}, n_patients=100)
    print(exo_suite.format_report(rows, margin_rows))
"""

from __future__ import annotations

from typing import Mapping

from elbow_jax.env import ElbowEnv, EnvParams
import elbow_jax.env.realism as realism
from elbow_jax.env.exo import EXO_PRESET
import elbow_jax.evaluation.margins as _margins
import elbow_jax.evaluation.rehab as rehab

EXO_SUITE_SEED = 911_2031  # held out: no training, sweep or other suite in elbow_jax uses it
DEFAULT_SPREAD = 0.2
PAPER_LABELS = {"pid": "pid_paper", "computed_torque": "computed_torque_nominal", "lqr_ff": "lqr_ff_nominal",
                "computed_torque_true": "computed_torque_true", "oracle": "oracle_true"}
MARGIN_BUILTINS = ("pid", "computed_torque")


def exo_params(base: EnvParams | None = None, spread: float = DEFAULT_SPREAD) -> EnvParams:
    """``base`` (the paper's MDP by default) with the exo preset's realism, device values drawn within ±``spread``."""
    if not 0 <= spread < 1:
        raise ValueError(f"the exo spread must be in [0, 1), got {spread!r}")
    base = EnvParams() if base is None else base
    return base.replace(realism=realism.Realism(exo=EXO_PRESET.replace(spread=spread)).validate())


def exo_env(env: ElbowEnv | None = None, max_actions: int = 11) -> ElbowEnv:
    """``env`` (observation options kept) with at least the exoskeleton's one step of computation delay."""
    env = ElbowEnv(max_actions) if env is None else env
    if env.delay_steps >= 1:
        return env
    return ElbowEnv(**{**env.options(), "delay_steps": 1})


def run(policies: Mapping[str, rehab.Factory] | None = None, envs: Mapping[str, ElbowEnv] | None = None,
        n_patients: int = 1000, spread: float = DEFAULT_SPREAD, base: EnvParams | None = None,
        env: ElbowEnv | None = None, population=None, families=rehab.SUITE_FAMILIES, builtins=rehab.BUILTIN,
        n_oracle: int = 32, margin_episodes: int = 0, margin_grids: Mapping | None = None,
        seed: int = EXO_SUITE_SEED, log=None, details: dict | None = None) -> tuple[list[dict], list[dict]]:
    """``(suite rows, margin rows)`` of every controller under the exo device; see the module docstring.

    ``policies``/``envs``: as :func:`~elbow_jax.evaluation.rehab.suite` (each env gets the device's delay);
    ``base``: the MDP whose realism is replaced by the exo device (a run's training MDP, or the paper's);
    ``margin_episodes``: episodes per family of the margins (0: none); ``margin_grids``: the margins' grids
    (default :data:`elbow_jax.evaluation.margins.GRIDS`)."""
    params = exo_params(rehab.suite_base(EnvParams() if base is None else base), spread)
    env = exo_env(env, params.max_actions)
    envs = {k: exo_env(v, params.max_actions) for k, v in (envs or {}).items()}
    policies = dict(policies or {})
    rows = rehab.suite(policies, n_patients, seed=seed, population=population, base=params, env=env,
                       families=families, builtins=builtins, n_oracle=n_oracle, log=log, details=details,
                       envs=envs, labels=PAPER_LABELS)
    margin_rows: list[dict] = []
    if margin_episodes > 0:
        plain = ElbowEnv(**{**env.options(), "residual": "none", "residual_base": None})
        classical = rehab.builtin_factories(params.physics)
        entries = [(k, f, envs.get(k, env)) for k, f in policies.items()]
        entries += [(PAPER_LABELS[k], classical[k], plain) for k in MARGIN_BUILTINS]
        fams = tuple(f for f in _margins.FAMILIES if f in families) or _margins.FAMILIES
        for name, factory, own in entries:
            margin_rows += _margins.margins({name: factory}, base=params.replace(task=None, population=None),
                                            env=own, n_per_family=margin_episodes, families=fams,
                                            population=population, seed=seed, grids=margin_grids, log=log)
    return rows, margin_rows


def format_report(rows: list[dict], margin_rows: list[dict] | None = None, meta: str = "") -> str:
    """Markdown: ``meta``, the suite table (:func:`~elbow_jax.evaluation.rehab.format_table`) and the margins."""
    parts = [meta] if meta else []
    parts.append(rehab.format_table(rows))
    if margin_rows:
        parts += ["Robustness margins (extra over the exo device; held-out subset):", "",
                  _margins.format_table(margin_rows)]
    return "\n\n".join(p.rstrip("\n") for p in parts) + "\n"
