"""Statistics over seeds: mean, standard deviation, 95% confidence interval, interquartile mean.

Plain NumPy (no SciPy at run time). NaN entries (a run that never settled, say)
are left out; ``n`` says how many values each statistic used.
"""

from __future__ import annotations

import math

import numpy as np

# Student-t 0.975 quantiles for 1..30 degrees of freedom (scipy.stats.t.ppf, 6 decimals).
_T975 = (12.706205, 4.302653, 3.182446, 2.776445, 2.570582, 2.446912, 2.364624, 2.306004, 2.262157,
         2.228139, 2.200985, 2.178813, 2.160369, 2.144787, 2.13145, 2.119905, 2.109816, 2.100922,
         2.093024, 2.085963, 2.079614, 2.073873, 2.068658, 2.063899, 2.059539, 2.055529, 2.051831,
         2.048407, 2.04523, 2.042272)
_Z975 = 1.959963984540054


def t_quantile_975(df: int) -> float:
    """The 0.975 quantile of Student's t with ``df`` >= 1 degrees of freedom.

    Tabulated up to 30; beyond, the Cornish-Fisher expansion in 1/df (error < 1e-7).
    """
    if df < 1:
        raise ValueError(f"df must be >= 1, got {df}")
    if df <= len(_T975):
        return _T975[df - 1]
    z, d = _Z975, float(df)
    return (z + (z**3 + z) / (4 * d) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * d**2)
            + (3 * z**7 + 19 * z**5 + 17 * z**3 - 15 * z) / (384 * d**3)
            + (79 * z**9 + 776 * z**7 + 1482 * z**5 - 1920 * z**3 - 945 * z) / (92160 * d**4))


def iqm(values) -> float:
    """Interquartile mean: the mean after cutting ``floor(n/4)`` values from each end.

    The definition of ``scipy.stats.trim_mean(x, 0.25)`` (and of rliable's IQM).
    NaN for no values.
    """
    x = np.sort(np.asarray(values, dtype=np.float64).ravel())
    x = x[~np.isnan(x)]
    if x.size == 0:
        return math.nan
    cut = int(0.25 * x.size)
    return float(np.mean(x[cut:x.size - cut]))


def summarize(values) -> dict:
    """``n``, ``mean``, ``std`` (ddof 1), ``ci95`` (t half-width, ``mean ± ci95``) and ``iqm`` of the finite entries.

    With one value the spread statistics are NaN; with none, all are NaN and ``n`` is 0.
    """
    x = np.asarray(values, dtype=np.float64).ravel()
    x = x[~np.isnan(x)]
    n = int(x.size)
    if n == 0:
        return {"n": 0, "mean": math.nan, "std": math.nan, "ci95": math.nan, "iqm": math.nan}
    mean = float(np.mean(x))
    if n == 1:
        return {"n": 1, "mean": mean, "std": math.nan, "ci95": math.nan, "iqm": mean}
    std = float(np.std(x, ddof=1))
    return {"n": n, "mean": mean, "std": std, "ci95": t_quantile_975(n - 1) * std / math.sqrt(n),
            "iqm": iqm(x)}


def pareto_front(cost_a, cost_b) -> np.ndarray:
    """Boolean mask of the points no other point beats in both costs (both minimized).

    A point is dominated when another is <= in both costs and < in at least one.
    NaN points are never on the front.
    """
    a, b = np.asarray(cost_a, dtype=np.float64), np.asarray(cost_b, dtype=np.float64)
    ok = ~(np.isnan(a) | np.isnan(b))
    front = np.zeros(a.shape, bool)
    for i in np.flatnonzero(ok):
        others = ok & ((a <= a[i]) & (b <= b[i])) & ((a < a[i]) | (b < b[i]))
        front[i] = not others.any()
    return front
