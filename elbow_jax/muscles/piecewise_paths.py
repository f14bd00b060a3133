"""Gather-free muscle-tendon lengths of MyoSuite's elbow: piecewise polynomials split at MuJoCo's wrap changes
(issue 21, item 7's throughput).

MuJoCo's wrapped paths are smooth except where a path starts or stops touching a wrapping surface: there the
length is C¹ and its curvature jumps (in ``myoelbow_1dof6muscles``, BRA at θ ≈ 0.782 rad and the three triceps at
θ ≈ 1.243 rad; the biceps stay smooth). One polynomial over the joint range smears that jump (a degree-8 fit
misses the moment arms by up to 2e-3 m); a polynomial per smooth piece, split exactly where MuJoCo's
``ten_wrapnum`` changes, converges fast. Muscles whose paths differ by a constant (the two biceps, the three
triceps) share one polynomial and add their offset, so the elbow needs three.

:func:`fit_mujoco` fits each piece by least squares on Chebyshev nodes (in the Chebyshev basis, stored as
monomials of the piece's local variable t ∈ [-1, 1] for Horner), the degree raised until the moment arms agree
with MuJoCo's ``actuator_moment`` to ``moment_tol_m`` on a fine grid. :func:`lengths_fn` evaluates it as dense
arithmetic over envs: the piece chosen by comparisons and selects of constants, no gather, so XLA:CPU keeps the
kernel vectorized. Outside the fitted range the end pieces continue (as the table's end cubics do).
"""

from __future__ import annotations

import dataclasses
import functools

import jax.numpy as jnp
import numpy as np

import elbow_jax.muscles.elbow as me

MARGIN_RAD = 0.1  # fitted beyond each joint limit, as mujoco_model.jax_params's table


@dataclasses.dataclass(frozen=True, eq=False)
class Shape:
    """One path shape: ``breaks_rad`` (P - 1,) between its P pieces; per piece the centre and 1 / half-width
    (rad, 1/rad) of its local variable and ``coeffs_m`` (P, deg + 1), monomials of t, constant first."""

    breaks_rad: tuple
    centre_rad: tuple
    inv_half_width: tuple
    coeffs_m: np.ndarray


@dataclasses.dataclass(frozen=True, eq=False)
class PiecewisePaths:
    """l_MT,i(θ) = shape_{s(i)}(θ) + offset_i: ``shapes``, ``shape_of`` (one index per muscle, model order),
    ``offset_m`` (n,), and ``report`` (the fit's max errors against MuJoCo on a fine grid)."""

    shapes: tuple
    shape_of: tuple
    offset_m: np.ndarray
    report: dict


def _wrap_breaks(model, data, tendon, theta_rad):
    """Angles (rad) where ``tendon``'s wrap count changes along ``theta_rad``, each bisected to ~1e-15 rad."""
    import mujoco

    def wraps(t):
        data.qpos[0] = t
        mujoco.mj_forward(model, data)
        return int(data.ten_wrapnum[tendon])

    counts = np.array([wraps(t) for t in theta_rad])
    breaks = []
    for j in np.nonzero(np.diff(counts))[0]:
        a, b, wa = theta_rad[j], theta_rad[j + 1], counts[j]
        for _ in range(60):
            m = 0.5 * (a + b)
            a, b = (m, b) if wraps(m) == wa else (a, m)
        breaks.append(0.5 * (a + b))
    return breaks


def _fit_shape(model, name, breaks, lo, hi, moment_tol_m, max_degree, n_nodes=200):
    """The :class:`Shape` of muscle ``name`` with pieces split at ``breaks``: per piece, the lowest degree whose
    moment arms stay within ``moment_tol_m`` of MuJoCo's on a grid 4x denser than the nodes."""
    import elbow_jax.muscles.mujoco_model as mm

    cheb = np.polynomial.chebyshev
    edges = [lo, *breaks, hi]
    nodes = np.cos(np.pi * (np.arange(n_nodes) + 0.5) / n_nodes)
    check = np.linspace(-1.0, 1.0, 4 * n_nodes)
    centres, inv_halves, pieces = [], [], []
    for a, b in zip(edges[:-1], edges[1:]):
        centre, half = 0.5 * (a + b), 0.5 * (b - a)
        lengths, _ = mm.sample_lengths(model, centre + half * nodes, (name,))
        _, moments = mm.sample_lengths(model, centre + half * check, (name,))
        for degree in range(2, max_degree + 1):
            c = cheb.chebfit(nodes, lengths[:, 0], degree)
            if np.max(np.abs(cheb.chebval(check, cheb.chebder(c)) / half - moments[:, 0])) <= moment_tol_m:
                break
        centres.append(centre)
        inv_halves.append(1.0 / half)
        pieces.append(cheb.cheb2poly(c))
    width = max(len(p) for p in pieces)
    coeffs = np.stack([np.pad(p, (0, width - len(p))) for p in pieces])
    return Shape(tuple(float(b) for b in breaks), tuple(centres), tuple(inv_halves), coeffs)


def _eval_numpy(paths, theta_rad):
    """(l_MT (J, n), d l_MT/dθ (J, n)) in float64 numpy: the reference evaluation for the fit's report."""
    out_l, out_d = [], []
    for shape in paths.shapes:
        piece = np.searchsorted(np.asarray(shape.breaks_rad), theta_rad, side="right")
        t = (theta_rad - np.asarray(shape.centre_rad)[piece]) * np.asarray(shape.inv_half_width)[piece]
        c = shape.coeffs_m[piece]
        powers = t[:, None] ** np.arange(c.shape[1])
        out_l.append(np.sum(c * powers, 1))
        dpow = np.arange(1, c.shape[1]) * t[:, None] ** np.arange(c.shape[1] - 1)
        out_d.append(np.sum(c[:, 1:] * dpow, 1) * np.asarray(shape.inv_half_width)[piece])
    idx = list(paths.shape_of)
    return np.stack(out_l, 1)[:, idx] + paths.offset_m, np.stack(out_d, 1)[:, idx]


def fit_mujoco(model=None, names=me.MUSCLE_NAMES, moment_tol_m: float = 2e-6, max_degree: int = 16):
    """:class:`PiecewisePaths` of MuJoCo's muscle-tendon lengths (``model``: MyoSuite's elbow by default) over the
    joint range ± :data:`MARGIN_RAD`. Muscles whose moment arms agree to 1e-12 m share a shape."""
    import mujoco

    import elbow_jax.muscles.mujoco_model as mm

    model = mm.load() if model is None else model
    data = mujoco.MjData(model)
    lo, hi = (float(v) for v in model.jnt_range[0])
    lo, hi = lo - MARGIN_RAD, hi + MARGIN_RAD
    grid = np.linspace(lo, hi, 1001)
    lengths, moments = mm.sample_lengths(model, grid, names)
    shapes, shape_of, owners = [], [], []
    for i, name in enumerate(names):
        same = [s for s, j in enumerate(owners) if np.max(np.abs(moments[:, i] - moments[:, j])) < 1e-12]
        if same:
            shape_of.append(same[0])
            continue
        tendon = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TENDON, f"{name}_tendon")
        shapes.append(_fit_shape(model, name, _wrap_breaks(model, data, tendon, grid), lo, hi, moment_tol_m,
                                 max_degree))
        shape_of.append(len(owners))
        owners.append(i)
    paths = PiecewisePaths(tuple(shapes), tuple(shape_of), np.zeros(len(names)), {})
    base, _ = _eval_numpy(paths, grid)
    offset = np.mean(lengths - base, axis=0)
    paths = dataclasses.replace(paths, offset_m=offset)
    fine = np.linspace(lo, hi, 8001)
    ref_l, ref_m = mm.sample_lengths(model, fine, names)
    fit_l, fit_d = _eval_numpy(paths, fine)
    report = {"length_err_m": float(np.max(np.abs(fit_l - ref_l))),
              "moment_arm_err_m": float(np.max(np.abs(fit_d - ref_m))),  # MuJoCo's moment is d l/dq
              "theta_range_rad": (lo, hi), "breaks_rad": [list(s.breaks_rad) for s in shapes],
              "degrees": [[int(np.max(np.nonzero(row)[0])) if np.any(row) else 0 for row in s.coeffs_m]
                          for s in shapes]}
    return dataclasses.replace(paths, report=report)


@functools.lru_cache(maxsize=None)
def myoelbow_paths() -> PiecewisePaths:
    """:func:`fit_mujoco` of MyoSuite's ``myoelbow_1dof6muscles`` (cached; needs ``mujoco`` and ``myo-sim``)."""
    return fit_mujoco()


def _row_tables(paths: PiecewisePaths):
    """Per muscle and piece, padded to the most pieces and the highest degree: breaks (n, P - 1) (+inf pads),
    centres and 1 / half-widths (P, n), coefficients (P, deg + 1, n) (offsets folded into the constant)."""
    n_pieces = max(len(s.centre_rad) for s in paths.shapes)
    width = max(s.coeffs_m.shape[1] for s in paths.shapes)
    breaks, centres, inv_halves, coeffs = [], [], [], []
    for i, s in enumerate(paths.shape_of):
        shape = paths.shapes[s]
        pad = n_pieces - len(shape.centre_rad)  # extra pieces never selected: copies of the last
        breaks.append(list(shape.breaks_rad) + [np.inf] * pad)
        centres.append(list(shape.centre_rad) + [shape.centre_rad[-1]] * pad)
        inv_halves.append(list(shape.inv_half_width) + [shape.inv_half_width[-1]] * pad)
        c = np.pad(shape.coeffs_m, ((0, 0), (0, width - shape.coeffs_m.shape[1])))
        c = np.concatenate([c, np.repeat(c[-1:], pad, 0)])
        c[:, 0] += paths.offset_m[i]
        coeffs.append(c)
    return (np.asarray(breaks).reshape(len(breaks), n_pieces - 1), np.asarray(centres).T, np.asarray(inv_halves).T,
            np.transpose(np.asarray(coeffs), (1, 2, 0)))


def lengths_fn(paths: PiecewisePaths, dtype=None):
    """``lengths(θ) -> (l_MT, d l_MT/dθ)``, each (n, N), for θ (N,): Horner's rule with its derivative on every
    muscle's row at once (the same ops on each row, so XLA:CPU fuses and vectorizes them), each row's piece and
    coefficients picked by comparisons and selects of constants (no gather)."""
    breaks, centres, inv_halves, coeffs = _row_tables(paths)

    def lengths(theta):
        dt = theta.dtype if dtype is None else dtype
        col = lambda v: jnp.asarray(v, dt)[:, None]  # noqa: E731  (n,) -> (n, 1)
        gates = [theta[None] >= col(breaks[:, k]) for k in range(breaks.shape[1])]

        def pick(values):  # values (P, n): the piece's value per row, (n, N)
            out = col(values[0])
            for k, gate in enumerate(gates):  # breaks ascend: the last true gate wins
                out = jnp.where(gate, col(values[k + 1]), out)
            return out

        inv_half = pick(inv_halves)
        t = (theta[None] - pick(centres)) * inv_half
        value, slope = pick(coeffs[:, -1]), 0.0
        for k in range(coeffs.shape[1] - 2, -1, -1):
            slope = slope * t + value
            value = value * t + pick(coeffs[:, k])
        return value, slope * inv_half

    return lengths


def _shape_tables(paths: PiecewisePaths, shape: int):
    """One shape's pieces at its own degree: breaks (P - 1,), centres and 1 / half-widths (P,), coefficients
    (P, deg + 1) (no offset)."""
    s = paths.shapes[shape]
    return (np.asarray(s.breaks_rad), np.asarray(s.centre_rad), np.asarray(s.inv_half_width), s.coeffs_m)


def shared_lengths_fn(paths: PiecewisePaths, dtype=None):
    """:func:`lengths_fn` evaluated once per shape instead of once per muscle: each shape's Horner loop at its
    own degree (not the highest over all shapes) with its own pieces, shared by the muscles on it (the two
    biceps, the three triceps); only Horner's last step, the one that adds the muscle's constant (its offset
    folded in), is per muscle. The same operations in the same order as :func:`lengths_fn` on each row, so the
    same values to float rounding (the padded rows' extra terms there are exact zeros); about 2.5x fewer
    operations. Returns the rows as tuples of n (N,) arrays, not stacked: a stack of rows that share their terms
    is a kernel of its own on XLA:CPU (its consumers would each recompute the shared terms), while rows used one
    by one fuse into the muscle kernel."""
    order = list(dict.fromkeys(paths.shape_of))  # the shapes in the order muscles first use them
    tables = {s: _shape_tables(paths, s) for s in order}

    def lengths(theta):
        dt = theta.dtype if dtype is None else dtype
        const = lambda v: jnp.asarray(v, dt)  # noqa: E731
        partial, slopes, ts, gates_of = {}, {}, {}, {}
        for s in order:
            breaks, centres, inv_halves, coeffs = tables[s]
            gates = [theta >= const(b) for b in breaks]
            gates_of[s] = gates

            def pick(values, gates=gates):  # values (P,): the piece's value, (N,)
                out = const(values[0])
                for k, gate in enumerate(gates):
                    out = jnp.where(gate, const(values[k + 1]), out)
                return out

            inv_half = pick(inv_halves)
            t = (theta - pick(centres)) * inv_half
            value, slope = pick(coeffs[:, -1]), 0.0
            for k in range(coeffs.shape[1] - 2, 0, -1):
                slope = slope * t + value
                value = value * t + pick(coeffs[:, k])
            partial[s], ts[s] = value, t
            slopes[s] = (slope * t + value) * inv_half

        rows_l, rows_d = [], []
        for i, s in enumerate(paths.shape_of):
            c0 = tables[s][3][:, 0] + paths.offset_m[i]  # the constant with the offset folded, as lengths_fn's
            out = const(c0[0])
            for k, gate in enumerate(gates_of[s]):
                out = jnp.where(gate, const(c0[k + 1]), out)
            rows_l.append(partial[s] * ts[s] + out)
            rows_d.append(slopes[s])
        return tuple(rows_l), tuple(rows_d)

    return lengths


__all__ = ["PiecewisePaths", "Shape", "fit_mujoco", "myoelbow_paths", "lengths_fn", "shared_lengths_fn"]
