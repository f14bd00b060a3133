"""Muscle-tendon path geometry about the elbow: lengths l_MT(θ) (m) and moment arms r(θ) (m).

Two geometries, both pytrees with traced fields (they vmap over patients):

- :class:`PathGeometry`: straight segments through via points fixed in the humerus frame and
  the forearm frame (OpenSim arm26 style, no wrapping surfaces). The forearm frame sits at the
  elbow centre ``elbow_m`` (humerus frame) and turns by θ about the humerus z axis, so
  θ = 0 is the forearm hanging along the humerus and θ > 0 is flexion.
- :class:`PolynomialGeometry`: l_MT(θ) as a polynomial in the normalized angle
  (θ - centre)/scale per muscle, for wrapped paths measured elsewhere (MuJoCo's
  ``actuator_length``): see :func:`fit_polynomial`.
- :class:`HingeGeometry`: the same straight-segment paths precomputed for a hinge
  (:func:`hinge_geometry`): a segment with both ends on one body has a constant length, and
  one from a humerus point h to a forearm point f has |e + R(θ) f - h|² = A + B cos θ + C sin θ
  exactly, so l_MT(θ) = fixed + Σ_k sqrt(A_k + B_k cos θ + C_k sin θ) over the few segments
  that cross the joint (one per muscle in arm26): the fast form for simulation.
- :class:`TabulatedGeometry`: l_MT(θ) as a C¹ cubic Hermite spline through tabulated lengths and
  slopes on a uniform θ grid (wrapping makes the moment arm kink where a path meets or leaves a
  surface, which a global polynomial smears over ~1 mm of moment arm; a table keeps it local).

The moment arm is r(θ) = -d l_MT/dθ by forward-mode autodiff of the length (never written by
hand), positive for a flexor; a muscle of tension F adds r F (N·m) to the flexion torque.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


@struct.dataclass
class PathGeometry:
    """Via-point paths of ``n`` muscles, each padded to ``P`` points.

    Attributes:
      points_m: (..., n, P, 3) point positions, each in its own body's frame, m.
      on_forearm: (..., n, P) 1.0 where the point is fixed in the forearm, 0.0 in the humerus.
      segment_mask: (..., n, P - 1) 1.0 for a real segment (point k to k + 1), 0.0 for padding.
      elbow_m: (..., 3) elbow centre (forearm frame origin) in the humerus frame, m.
    """

    points_m: jax.Array
    on_forearm: jax.Array
    segment_mask: jax.Array
    elbow_m: jax.Array


@struct.dataclass
class HingeGeometry:
    """l_MT(θ) = fixed_m + Σ_k weight_k sqrt(sq_const_k + sq_cos_k cos θ + sq_sin_k sin θ), per muscle.

    Attributes:
      fixed_m: (..., n) summed length of the segments that do not cross the joint, m.
      sq_const_m2, sq_cos_m2, sq_sin_m2: (..., n, M) squared-length coefficients of the M
        segments per muscle that cross the joint (padding: 1, 0, 0), m².
      weight: (..., n, M) 1.0 for a real crossing segment, 0.0 for padding.
    """

    fixed_m: jax.Array
    sq_const_m2: jax.Array
    sq_cos_m2: jax.Array
    sq_sin_m2: jax.Array
    weight: jax.Array


@struct.dataclass
class PolynomialGeometry:
    """l_MT(θ) = Σ_k coeffs[k] x^k with x = (θ - centre_rad)/scale_rad, per muscle.

    Attributes:
      coeffs_m: (..., n, degree + 1) ascending powers, m.
      centre_rad, scale_rad: the normalization of θ (scalars, or batched with the patients).
    """

    coeffs_m: jax.Array
    centre_rad: jax.Array = 0.0
    scale_rad: jax.Array = 1.0


@struct.dataclass
class TabulatedGeometry:
    """Cubic Hermite l_MT(θ) through ``lengths_m`` and slopes ``dlength_m_per_rad`` (= -r) at
    θ_j = theta0_rad + j dtheta_rad, j = 0..J-1; clamped to the end cubics outside the grid.

    Attributes: lengths_m, dlength_m_per_rad: (..., n, J); theta0_rad, dtheta_rad: scalars.
    """

    lengths_m: jax.Array
    dlength_m_per_rad: jax.Array
    theta0_rad: jax.Array = 0.0
    dtheta_rad: jax.Array = 0.01


def path_geometry(paths, elbow_m) -> PathGeometry:
    """A :class:`PathGeometry` from ``paths``: one list per muscle of (body, (x, y, z)) points,
    body ``"humerus"`` or ``"forearm"``, in path order; ``elbow_m`` in the humerus frame."""
    n_points = max(len(p) for p in paths)
    points = np.zeros((len(paths), n_points, 3))
    forearm = np.zeros((len(paths), n_points))
    mask = np.zeros((len(paths), n_points - 1))
    for i, path in enumerate(paths):
        if len(path) < 2:
            raise ValueError(f"path {i} needs at least 2 points, got {len(path)}")
        for k in range(n_points):
            body, xyz = path[min(k, len(path) - 1)]
            if body not in ("humerus", "forearm"):
                raise ValueError(f"path {i} point {k}: body must be 'humerus' or 'forearm', got {body!r}")
            points[i, k] = xyz
            forearm[i, k] = body == "forearm"
        mask[i, : len(path) - 1] = 1.0
    return PathGeometry(points_m=jnp.asarray(points), on_forearm=jnp.asarray(forearm),
                        segment_mask=jnp.asarray(mask), elbow_m=jnp.asarray(elbow_m, dtype=float))


def _path_lengths(theta, geom: PathGeometry):
    """l_MT (m) of every muscle at θ (shape (...)): shape (..., n)."""
    c, s = jnp.cos(theta)[..., None, None], jnp.sin(theta)[..., None, None]
    p = geom.points_m
    rotated = jnp.stack([c * p[..., 0] - s * p[..., 1], s * p[..., 0] + c * p[..., 1], p[..., 2] + 0.0 * c], -1)
    world = jnp.where(geom.on_forearm[..., None] > 0.5, geom.elbow_m + rotated, p)
    d2 = jnp.sum((world[..., 1:, :] - world[..., :-1, :]) ** 2, axis=-1)
    mask = geom.segment_mask
    seg = jnp.sqrt(jnp.where(mask > 0.5, d2, 1.0)) * mask  # padding: no 0-length sqrt (its grad is NaN)
    return jnp.sum(seg, axis=-1)


def hinge_geometry(geom: PathGeometry, dtype=None) -> HingeGeometry:
    """The :class:`HingeGeometry` of a :class:`PathGeometry` with concrete (not traced) arrays,
    batched or not; computed in float64 and cast to ``dtype`` (default: the points' dtype).

    Exact up to rounding: with d = e - h (e the elbow centre, h the humerus point) and f the
    forearm point in its frame, |d + R(θ) f|² = |d|² + |f|² + 2 d_z f_z
    + 2 (d_x f_x + d_y f_y) cos θ + 2 (d_y f_x - d_x f_y) sin θ.
    """
    if isinstance(geom, HingeGeometry):
        return geom
    if not isinstance(geom, PathGeometry):
        raise TypeError(f"hinge_geometry needs a PathGeometry, got {type(geom).__name__}")
    dtype = dtype or jnp.asarray(geom.points_m).dtype
    p = np.asarray(geom.points_m, dtype=np.float64)  # (..., n, P, 3)
    fore = np.asarray(geom.on_forearm) > 0.5  # (..., n, P)
    mask = np.asarray(geom.segment_mask) > 0.5  # (..., n, P - 1)
    elbow = np.asarray(geom.elbow_m, dtype=np.float64)[..., None, None, :]  # (..., 1, 1, 3)
    a, b = p[..., :-1, :], p[..., 1:, :]
    fa, fb = fore[..., :-1], fore[..., 1:]
    crossing = mask & (fa != fb)
    fixed = np.sum(np.where(mask & ~crossing, np.linalg.norm(b - a, axis=-1), 0.0), axis=-1)
    h = np.where(fa[..., None], b, a)  # the humerus end of a crossing segment
    f = np.where(fa[..., None], a, b)  # its forearm end
    d = np.broadcast_to(elbow, h.shape) - h
    const = np.sum(d * d, -1) + np.sum(f * f, -1) + 2.0 * d[..., 2] * f[..., 2]
    cos = 2.0 * (d[..., 0] * f[..., 0] + d[..., 1] * f[..., 1])
    sin = 2.0 * (d[..., 1] * f[..., 0] - d[..., 0] * f[..., 1])
    n_cross = max(int(crossing.sum(-1).max()) if crossing.size else 0, 1)
    # move each muscle's crossing segments to the front (a stable sort keeps their order)
    order = np.argsort(~crossing, axis=-1, kind="stable")[..., :n_cross]
    take = lambda v: np.take_along_axis(v, order, axis=-1)  # noqa: E731
    weight = take(crossing).astype(np.float64)
    pad = weight < 0.5
    arr = lambda v: jnp.asarray(v, dtype=dtype)  # noqa: E731
    return HingeGeometry(fixed_m=arr(fixed), sq_const_m2=arr(np.where(pad, 1.0, take(const))),
                         sq_cos_m2=arr(np.where(pad, 0.0, take(cos))), sq_sin_m2=arr(np.where(pad, 0.0, take(sin))),
                         weight=arr(weight))


def _hinge_lengths(theta, geom: HingeGeometry):
    c, s = jnp.cos(theta)[..., None, None], jnp.sin(theta)[..., None, None]
    seg = jnp.sqrt(geom.sq_const_m2 + geom.sq_cos_m2 * c + geom.sq_sin_m2 * s)
    if seg.shape[-1] == 1:
        return geom.fixed_m + geom.weight[..., 0] * seg[..., 0]
    return geom.fixed_m + jnp.sum(geom.weight * seg, axis=-1)


def _poly_lengths(theta, geom: PolynomialGeometry):
    x = ((theta - geom.centre_rad) / geom.scale_rad)[..., None]
    coeffs = geom.coeffs_m
    out = coeffs[..., -1] + 0.0 * x
    for k in range(coeffs.shape[-1] - 2, -1, -1):  # Horner, highest power first
        out = out * x + coeffs[..., k]
    return out


def _table_lengths(theta, geom: TabulatedGeometry):
    """Hermite interpolation; tables (n, J) (vmap batched geometries), θ (...) -> (..., n)."""
    n_knots = geom.lengths_m.shape[-1]
    u = (theta - geom.theta0_rad) / geom.dtheta_rad
    k = jnp.clip(jnp.floor(u), 0, n_knots - 2).astype(jnp.int32)
    t = (u - k)[..., None]  # in [0, 1] inside the grid; beyond it, the end cubic continues
    pick = lambda table, i: jnp.moveaxis(table[:, i], 0, -1)  # noqa: E731
    l0, l1 = pick(geom.lengths_m, k), pick(geom.lengths_m, k + 1)
    d0 = pick(geom.dlength_m_per_rad, k) * geom.dtheta_rad
    d1 = pick(geom.dlength_m_per_rad, k + 1) * geom.dtheta_rad
    t2, t3 = t * t, t * t * t
    return ((2 * t3 - 3 * t2 + 1) * l0 + (t3 - 2 * t2 + t) * d0 + (-2 * t3 + 3 * t2) * l1
            + (t3 - t2) * d1)


def muscle_tendon_length(theta, geom):
    """l_MT (m) of every muscle at the elbow angle θ (rad, shape (...)): shape (..., n).

    θ's batch shape broadcasts against an unbatched geometry; for batched geometries vmap.
    """
    if isinstance(geom, PathGeometry):
        return _path_lengths(theta, geom)
    if isinstance(geom, HingeGeometry):
        return _hinge_lengths(theta, geom)
    if isinstance(geom, PolynomialGeometry):
        return _poly_lengths(theta, geom)
    if isinstance(geom, TabulatedGeometry):
        return _table_lengths(theta, geom)
    raise TypeError(f"geometry must be a Path, Hinge, Polynomial or Tabulated geometry, got {type(geom).__name__}")


def length_and_moment_arm(theta, geom):
    """(l_MT (m), r = -d l_MT/dθ (m)) of every muscle at θ, the derivative by ``jax.jvp``."""
    theta = jnp.asarray(theta)
    length, dl = jax.jvp(lambda t: muscle_tendon_length(t, geom), (theta,), (jnp.ones_like(theta),))
    return length, -dl


def moment_arm(theta, geom):
    """r(θ) = -d l_MT/dθ (m) of every muscle: positive flexes the elbow."""
    return length_and_moment_arm(theta, geom)[1]


def fit_polynomial(theta_rad, lengths_m, degree: int = 6) -> PolynomialGeometry:
    """Least-squares :class:`PolynomialGeometry` through samples (θ_j, l_MT,i(θ_j)).

    ``theta_rad`` shape (J,), ``lengths_m`` shape (J, n); θ is centred and scaled to [-1, 1].
    """
    theta = np.asarray(theta_rad, dtype=np.float64)
    lengths = np.asarray(lengths_m, dtype=np.float64)
    if theta.ndim != 1 or lengths.shape[0] != theta.shape[0] or theta.shape[0] <= degree:
        raise ValueError(f"need J > degree samples: theta {theta.shape}, lengths {lengths.shape}")
    centre = 0.5 * (theta.max() + theta.min())
    scale = max(0.5 * (theta.max() - theta.min()), 1e-12)
    coeffs = np.polynomial.polynomial.polyfit((theta - centre) / scale, lengths, degree)  # (deg+1, n)
    return PolynomialGeometry(coeffs_m=jnp.asarray(coeffs.T), centre_rad=float(centre),
                              scale_rad=float(scale))


def tabulate(theta0_rad, dtheta_rad, lengths_m, dlength_m_per_rad) -> TabulatedGeometry:
    """A :class:`TabulatedGeometry` from samples on a uniform grid, arrays shaped (J, n)."""
    lengths = np.asarray(lengths_m, dtype=np.float64)
    slopes = np.asarray(dlength_m_per_rad, dtype=np.float64)
    if lengths.ndim != 2 or lengths.shape != slopes.shape or lengths.shape[0] < 2:
        raise ValueError(f"need (J >= 2, n) lengths and slopes, got {lengths.shape}, {slopes.shape}")
    return TabulatedGeometry(lengths_m=jnp.asarray(lengths.T), dlength_m_per_rad=jnp.asarray(slopes.T),
                             theta0_rad=float(theta0_rad), dtheta_rad=float(dtheta_rad))


def scale_geometry(geom, length_scale):
    """The geometry of a limb ``length_scale`` times as long (every point and length scales)."""
    if isinstance(geom, PathGeometry):
        return geom.replace(points_m=geom.points_m * length_scale, elbow_m=geom.elbow_m * length_scale)
    if isinstance(geom, HingeGeometry):
        s2 = length_scale * length_scale
        return geom.replace(fixed_m=geom.fixed_m * length_scale, sq_const_m2=geom.sq_const_m2 * s2,
                            sq_cos_m2=geom.sq_cos_m2 * s2, sq_sin_m2=geom.sq_sin_m2 * s2)
    if isinstance(geom, TabulatedGeometry):
        return geom.replace(lengths_m=geom.lengths_m * length_scale,
                            dlength_m_per_rad=geom.dlength_m_per_rad * length_scale)
    return geom.replace(coeffs_m=geom.coeffs_m * length_scale)


__all__ = ["PathGeometry", "HingeGeometry", "PolynomialGeometry", "TabulatedGeometry", "path_geometry",
           "hinge_geometry", "tabulate", "muscle_tendon_length",
           "length_and_moment_arm", "moment_arm", "fit_polynomial", "scale_geometry"]
