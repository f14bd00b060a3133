"""Results: a row per run, the summary per setting over seeds, the run folder's files and figures.

Each run's row holds its settings, the metrics of its final greedy policy
(``evaluate.metrics`` of ``agent.policy(state, config, "final")``, one episode
from the env's reset with ``PRNGKey(0)``) and of its best parameters by the
in-scan greedy evaluation (``agent.select_params(state, "best")``). The summary
ranks the settings by the best parameters' mean MSTE.
"""

from __future__ import annotations

import collections
import csv
import dataclasses
import io as _stdio
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import jax
import numpy as np

import elbow_jax.evaluation.stats as stats
from elbow_jax.io import write_bytes_atomic, write_text_atomic

if TYPE_CHECKING:
    from elbow_jax.cli.sweep.grid import SweepSpec

#: Per-run result columns (besides settings, run, point, seed, batch): units in the names.
#: Final greedy policy (``evaluate.metrics`` of ``policy(state, config, "final")``) ...
FINAL_METRICS = ("mste", "steady_state_mse", "settling_time_s", "sum_abs_tau", "overshoot_rad",
                 "total_variation", "n_switches", "greedy_return", "final_return")

#: ... and the best parameters of the in-scan greedy evaluation (``policy(state, config, "best")``).
BEST_METRICS = ("best_mste", "best_sum_abs_tau", "best_greedy_return", "best_eval_return", "best_episode")

METRICS = FINAL_METRICS + BEST_METRICS

HISTORY_KEYS = ("episode_return", "loss", "epsilon", "mste")  # the DQN's; a learner's own keys are all kept

_EVAL_NAMES = {"mste": "mste", "steady_state_mse": "steady_state_mse", "settling_time_s": "settling_time",
               "sum_abs_tau": "sum_abs_tau", "overshoot_rad": "overshoot", "total_variation": "total_variation",
               "n_switches": "n_switches", "greedy_return": "episode_return"}

_BEST_EVAL_NAMES = {"best_mste": "mste", "best_sum_abs_tau": "sum_abs_tau", "best_greedy_return": "episode_return"}


@dataclasses.dataclass
class SweepResult:
    """What :func:`run_sweep` returns (every array over runs in run order).

    Attributes:
      spec: the resolved :class:`SweepSpec`.
      rows: one dict per run: run, point, seed, batch, settings, :data:`METRICS`, train_time_s.
      histories: ``{key: (n_runs, n_episodes)}`` training curves (every key of the learner's history).
      params: the trained (``"final"``) policy parameters, ``agent.select_params(state, "final")``
        with a leading run axis (the DQN's: ``(n_runs, n_params)`` flat vectors,
        :func:`elbow_jax.agents.dqn.params_tree` gives the flax tree).
      best_params: the same for the best parameters of the in-scan greedy evaluation.
      timings: ``compile_s`` (chunk compile, this process), ``train_s`` per batch, ``eval_s``, ``wall_s``.
      lowerings: lowerings of the training chunk in this call (1 for a whole sweep; 0 if memoized).
      batch_size, padded_size, n_devices: the batch plan used.
    """

    spec: SweepSpec
    rows: list
    histories: dict
    params: Any
    timings: dict
    lowerings: int
    batch_size: int
    padded_size: int
    n_devices: int
    best_params: Any = None

    @property
    def q_params(self):
        """The DQN's name for :attr:`params`."""
        return self.params


def _log_stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _batch_path(out: Path, kind: str, b: int) -> Path:
    return out / kind / f"batch_{b:04d}.npz"


def _save_npz(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = _stdio.BytesIO()
    np.savez(buf, **arrays)
    write_bytes_atomic(path, buf.getvalue())


def _load_npz(path: Path) -> dict:
    with np.load(path, allow_pickle=False) as f:
        return {k: f[k] for k in f.files}


def _rows(spec: SweepSpec, runs: list, parts: list) -> list[dict]:
    names = spec.settings
    rows = []
    for b, part in parts:
        for j, r in enumerate(part["run"]):
            run = runs[int(r)]
            row = {"run": run["run"], "point": run["point"], "seed": run["seed"], "batch": b}
            row.update({k: run[k] for k in names})
            row.update({m: float(part[f"metric_{m}"][j]) for m in METRICS if f"metric_{m}" in part})
            row["train_time_s"] = float(part["train_time_s"])
            rows.append(row)
    return sorted(rows, key=lambda row: row["run"])


def _csv_text(rows: list[dict]) -> str:
    buf = _stdio.StringIO()
    if rows:
        writer = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (repr(v) if isinstance(v, float) else int(v) if isinstance(v, bool) else v)
                             for k, v in row.items()})
    return buf.getvalue()


def write_results_csv(path: Path, rows: list[dict]) -> None:
    """``results.csv``: a row per run (booleans as 0/1, floats at full precision, NaN as ``nan``)."""
    write_text_atomic(path, _csv_text(rows))


def read_csv(path) -> list[dict]:
    """Rows of a CSV written here, numbers parsed (ints stay ints)."""
    def parse(v: str):
        try:
            return int(v)
        except ValueError:
            return float(v)

    with open(path, newline="") as f:
        return [{k: parse(v) for k, v in row.items()} for row in csv.DictReader(f)]

_NOT_SETTINGS = frozenset({"run", "point", "seed", "batch", "train_time_s", *METRICS})


def _setting_names(row: Mapping) -> list[str]:
    return [k for k in row if k not in _NOT_SETTINGS]


def summarize(rows: list[dict]) -> list[dict]:
    """Per grid point over its seeds: settings, ``n_seeds``, ``settled`` and for each metric
    ``<metric>_mean``, ``_std``, ``_ci95`` (half-width), ``_iqm`` (NaN entries left out)."""
    by_point: dict[int, list[dict]] = collections.defaultdict(list)
    for row in rows:
        by_point[row["point"]].append(row)
    out = []
    for p in sorted(by_point):
        group = by_point[p]
        s = {"point": p, **{k: group[0][k] for k in _setting_names(group[0])}, "n_seeds": len(group),
             "settled": int(sum(not math.isnan(r["settling_time_s"]) for r in group))}
        for m in METRICS:
            if m in group[0]:
                st = stats.summarize([r[m] for r in group])
                s.update({f"{m}_{k}": st[k] for k in ("mean", "std", "ci95", "iqm")})
        out.append(s)
    return out


def _rank_metric(summary: list[dict]) -> str:
    """``best_mste`` (the best in-scan-evaluated parameters) where the rows have it, else ``mste``."""
    return "best_mste" if summary and "best_mste_mean" in summary[0] else "mste"


def _rank_key(s: Mapping, metric: str):
    tau = s.get(f"{'best_' if metric == 'best_mste' else ''}sum_abs_tau_mean", s["sum_abs_tau_mean"])
    v = s[f"{metric}_mean"]
    return (math.inf if math.isnan(v) else v, tau)


def best_point(summary: list[dict]) -> dict:
    """The grid point with the lowest mean MSTE of its best parameters (``mste`` for rows without them;
    ties: lower mean Σ|τ|)."""
    metric = _rank_metric(summary)
    return min(summary, key=lambda s: _rank_key(s, metric))


def _fmt(v: float, spec: str = ".4g") -> str:
    return "nan" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def _label(point: Mapping, names: Sequence[str]) -> str:
    def value(k):
        v = point[k]
        return str(int(v)) if isinstance(v, bool) else format(v, "g")

    return ", ".join(f"{k}={value(k)}" for k in names) or "(single setting)"


def format_table(summary: list[dict], varied: Sequence[str], top: int = 10) -> str:
    """The terminal table: the ``top`` settings by mean MSTE of their best parameters, then a line naming the best.

    Columns: the best parameters' greedy MSTE (mean ± 95% CI, IQM) and the final
    parameters' MSTE, steady-state MSE, settling time and Σ|τ|.
    """
    metric = _rank_metric(summary)
    ranked = sorted(summary, key=lambda s: _rank_key(s, metric))
    names = list(varied)
    first = "best-params MSTE (rad²) mean ± 95% CI" if metric == "best_mste" else "MSTE (rad²) mean ± 95% CI"
    header = ["rank", *names, first, "IQM", *(["final MSTE"] if metric == "best_mste" else []), "steady MSE",
              "settle (s)", "Σ|τ| (N·m)", "seeds"]
    body = []
    for i, s in enumerate(ranked[:top]):
        cells = [str(i + 1)] + [_label(s, [k]).split("=", 1)[1] for k in names]
        ci = "" if math.isnan(s[f"{metric}_ci95"]) else f" ± {_fmt(s[f'{metric}_ci95'], '.2g')}"
        cells += [f"{_fmt(s[f'{metric}_mean'])}{ci}", _fmt(s[f"{metric}_iqm"])]
        cells += [_fmt(s["mste_mean"])] if metric == "best_mste" else []
        cells += [_fmt(s["steady_state_mse_mean"], ".3g"),
                  _fmt(s["settling_time_s_mean"], ".3g"), _fmt(s["sum_abs_tau_mean"], ".4g"),
                  f"{s['n_seeds']}" + (f" ({s['settled']} settled)" if s["settled"] < s["n_seeds"] else "")]
        body.append(cells)
    widths = [max(len(r[j]) for r in [header, *body]) for j in range(len(header))]
    line = lambda r: "| " + " | ".join(c.ljust(w) for c, w in zip(r, widths)) + " |"  # noqa: E731
    lines = [line(header), "|" + "|".join("-" * (w + 2) for w in widths) + "|", *map(line, body)]
    if len(ranked) > top:
        lines.append(f"... {len(ranked) - top} more in summary.csv")
    b = ranked[0]
    ci = "" if math.isnan(b[f"{metric}_ci95"]) else f" ± {_fmt(b[f'{metric}_ci95'], '.2g')} (95% CI)"
    what = "MSTE of the best parameters" if metric == "best_mste" else "MSTE"
    lines.append(f"best: {_label(b, names)}: {what} {_fmt(b[f'{metric}_mean'])}{ci} rad² over {b['n_seeds']} "
                 f"seed(s), Σ|τ| {_fmt(b['sum_abs_tau_mean'], '.4g')} N·m")
    return "\n".join(lines)


def param_arrays(params, prefix: str) -> dict[str, np.ndarray]:
    """A params pytree with a leading run axis as named arrays: ``prefix`` for one array, else ``prefix/<path>``."""
    leaves = jax.tree_util.tree_leaves_with_path(params)
    if len(leaves) == 1 and not leaves[0][0]:
        return {prefix: np.asarray(leaves[0][1])}
    return {f"{prefix}/{jax.tree_util.keystr(path)}": np.asarray(leaf) for path, leaf in leaves}


def write_outputs(out: Path, result: SweepResult) -> dict:
    """``results.csv``, ``summary.csv``, ``histories.npz``, ``params.npz`` and the figures; returns the summary.

    ``params.npz`` holds ``final`` and ``best`` (``final/<path>`` for a pytree; the DQN's
    ``final`` is also saved as ``q_params``), each with a leading run axis.
    """
    out = Path(out)
    summary = summarize(result.rows)
    write_results_csv(out / "results.csv", result.rows)
    write_text_atomic(out / "summary.csv", _csv_text(summary))
    _save_npz(out / "histories.npz", {**result.histories, "run": np.array([r["run"] for r in result.rows])})
    arrays = {**param_arrays(result.params, "final"), **param_arrays(result.best_params, "best")}
    if result.spec.learner == "dqn":
        arrays["q_params"] = np.asarray(result.params)
    _save_npz(out / "params.npz", arrays)
    varied = result.spec.varied()
    figures = {}
    try:
        import elbow_jax.evaluation.plots.sweep as sweep_plots

        figures = sweep_plots.all_figures(out, result.rows, summary, result.histories, varied)
    except Exception as exc:  # a figure must never cost the results
        _log_stderr(f"warning: figures not written: {type(exc).__name__}: {exc}")
    return {"summary": summary, "figures": figures}
