"""MyoSuite's elbow pose task for ``N`` envs at once, laid out for XLA:CPU (issue 21, item 7's throughput).

:class:`MusclePoseBatch` steps a batch of :class:`~elbow_jax.env.muscle_pose.MusclePoseEnv` envs as one program
in the muscle-major layout of :mod:`elbow_jax.muscles.batch`: the physics state is one (2 + n, N) array, every
muscle quantity an (n, N) array (envs innermost), the muscle sum explicit row adds, the tabulated paths' length
and slope in closed form (no jvp) and the per-muscle constants computed once per step, so an RK4 stage compiles
to a few fused loops over envs instead of dozens of small kernels. The auto-reset draws the new episodes only
on the steps where an episode ended (``lax.cond``; every env of a batch started together ends together), and
selects them as :func:`~elbow_jax.env.autoreset.auto_reset_step` does. The integrator is the params' (RK4 by
default; ``MusclePoseEnv(integrator="euler").default_params``: MuJoCo's Euler in ten 2 ms steps, one derivative
evaluation each against RK4's 16 a step).

The muscle-tendon lengths: by default the params' geometry (MuJoCo's table, whose lookup is a gather XLA:CPU
runs scalar, in a kernel of its own); with ``lengths="piecewise"`` the gather-free piecewise polynomials of
:mod:`elbow_jax.muscles.piecewise_paths`, within 1e-5 rad of MuJoCo's joint angle on its agreement check (see
:class:`MusclePoseBatch`); its physics ran at 1.9x the table's per CPU-second (4,096 envs, a loaded machine:
preliminary).

Its ``step(key, state, action, params)`` equals ``jax.vmap(env.step, in_axes=(0, 0, 0, None))(
jax.random.split(key, N), state, action, params)`` (the same states, observations, rewards, flags and info) to
float rounding with the default table lengths: the state and observation layouts are the vmapped ones
((N, 2 + n), (N, 9)). With ``devices`` (two or more), the envs are split over them by ``jax.shard_map``; on CPU
start JAX with one host device per core (``XLA_FLAGS=--xla_force_host_platform_device_count=2``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec

import elbow_jax.env.muscle_pose as mp
import elbow_jax.muscles.batch as mbatch
import elbow_jax.muscles.elbow as me
import elbow_jax.muscles.geometry as geo
import elbow_jax.muscles.piecewise_paths as pwp

LENGTH_MODELS = ("table", "piecewise")


def _shared_major(tree):
    """Params shared by every env with each muscle a row of one: (n,) -> (n, 1), (n, M) -> (M, n, 1)."""
    return jax.tree.map(lambda v: mbatch._muscle_major(jnp.asarray(v)[None], 1) if jnp.ndim(v) else jnp.asarray(v),
                        tree)


def _permute_rows(v, order):
    """``v[order]`` for a static ``order`` as contiguous slices joined (an index array would be a scalar gather)."""
    runs, start = [], 0
    for k in range(1, len(order) + 1):
        if k == len(order) or order[k] != order[k - 1] + 1:
            runs.append(v[int(order[start]):int(order[k - 1]) + 1])
            start = k
    return jnp.concatenate(runs, axis=0) if len(runs) > 1 else runs[0]


def _observe(state: mp.MusclePoseState, params: mp.MusclePoseParams):
    """``MusclePoseEnv.observe`` of a batch of states ((N, 9), the same values) with the activations reordered
    by static slices instead of an index array."""
    x = state.x
    head = jnp.stack([x[:, 0], x[:, 1] * params.dt, state.target_rad - x[:, 0]], axis=-1)
    return jnp.concatenate([head, _permute_rows(x[:, 2:].T, mp._MODEL_TO_ACTION).T], axis=-1)


def _table_lengths(geom: geo.TabulatedGeometry):
    """``lengths(θ) -> (l_MT, d l_MT/dθ)``, each (n, N), of a shared cubic Hermite table (tables (n, J)) in closed
    form: :func:`~elbow_jax.muscles.geometry.muscle_tendon_length`'s interpolation and its θ-derivative."""
    n_muscles, n_knots = geom.lengths_m.shape
    inv_step = 1.0 / geom.dtheta_rad
    slopes = geom.dlength_m_per_rad * geom.dtheta_rad
    # one row per knot interval: every muscle's (l_j, d_j, l_j+1, d_j+1), so a lookup gathers one row per env
    rows = jnp.concatenate([geom.lengths_m[:, :-1], slopes[:, :-1], geom.lengths_m[:, 1:], slopes[:, 1:]]).T

    def lengths_fn(theta):
        u = (theta - geom.theta0_rad) * inv_step
        k = jnp.clip(jnp.floor(u), 0, n_knots - 2).astype(jnp.int32)
        t = u - k
        coeffs = rows[k].T  # (4 n, N)
        l0, d0, l1, d1 = (coeffs[j * n_muscles:(j + 1) * n_muscles] for j in range(4))
        t2 = t * t
        t3 = t2 * t
        length = (2 * t3 - 3 * t2 + 1) * l0 + (t3 - 2 * t2 + t) * d0 + (3 * t2 - 2 * t3) * l1 + (t3 - t2) * d1
        rate = (6 * t2 - 6 * t) * l0 + (3 * t2 - 4 * t + 1) * d0 + (6 * t - 6 * t2) * l1 + (3 * t2 - 2 * t) * d1
        return length, rate * inv_step

    return lengths_fn


def _mujoco_tension(m: me.MujocoMuscleParams):
    """``tension(l_MT, v_MT, a) -> F`` (N), (n, N): ``muscles.elbow._mujoco_muscle``'s curves (MuJoCo's
    normalization, force-length, force-velocity and passive curves) with each muscle's divisions done once."""
    den = lambda v: jnp.maximum(1e-15, v)  # noqa: E731  (MuJoCo's mjMINVAL guard)
    inv_l0 = 1.0 / den((m.lengthrange_hi_m - m.lengthrange_lo_m) / den(m.range_hi - m.range_lo))
    inv_vel = inv_l0 / den(m.vmax)
    a_mid, b_mid = 0.5 * (m.lmin + 1.0), 0.5 * (1.0 + m.lmax)
    inv1, inv2 = 1.0 / den(a_mid - m.lmin), 1.0 / den(1.0 - a_mid)
    inv3, inv4 = 1.0 / den(b_mid - 1.0), 1.0 / den(m.lmax - b_mid)
    y = m.fvmax - 1.0
    inv_y = 1.0 / den(y)

    def tension(length_m, velocity_mps, a):
        norm_length = m.range_lo + (length_m - m.lengthrange_lo_m) * inv_l0
        norm_vel = velocity_mps * inv_vel
        x1, x2 = (norm_length - m.lmin) * inv1, (1.0 - norm_length) * inv2
        x3, x4 = (norm_length - 1.0) * inv3, (m.lmax - norm_length) * inv4
        fl = jnp.where(norm_length <= a_mid, 0.5 * x1 * x1,
                       jnp.where(norm_length <= 1.0, 1.0 - 0.5 * x2 * x2,
                                 jnp.where(norm_length <= b_mid, 1.0 - 0.5 * x3 * x3, 0.5 * x4 * x4)))
        fl = jnp.where((norm_length < m.lmin) | (norm_length > m.lmax), 0.0, fl)
        lengthen = m.fvmax - (y - norm_vel) ** 2 * inv_y
        fv = jnp.where(norm_vel <= -1.0, 0.0, jnp.where(norm_vel <= 0.0, (norm_vel + 1.0) ** 2,
                                                         jnp.where(norm_vel <= y, lengthen, m.fvmax)))
        fp = jnp.where(norm_length <= 1.0, 0.0, jnp.where(norm_length <= b_mid, m.fpmax * 0.5 * x3 * x3,
                                                          m.fpmax * (0.5 + (norm_length - b_mid) * inv3)))
        return m.force_n * (a * fl * fv + fp)

    return tension


def _model(muscles: me.MuscleElbowParams, paths: pwp.PiecewisePaths | None = None):
    """(muscle-major params, ``lengths``, ``tension``) of the shared elbow for
    :func:`~elbow_jax.muscles.batch._muscle_rates`; ``paths`` replaces the params' geometry (as (n, N) rows)."""
    geom = muscles.geometry
    major = _shared_major(muscles.replace(geometry=None) if isinstance(geom, geo.TabulatedGeometry) else muscles)
    if paths is not None:
        lengths = pwp.lengths_fn(paths)
    elif isinstance(geom, geo.TabulatedGeometry):
        lengths = _table_lengths(geom)
    elif isinstance(geom, geo.HingeGeometry):
        lengths = lambda theta: mbatch._hinge_length_and_slope(jnp.cos(theta), jnp.sin(theta), major.geometry)  # noqa: E731
    else:
        raise ValueError(f"MusclePoseBatch needs a hinge or tabulated geometry, got {type(geom).__name__}")
    if isinstance(major.muscles, me.MujocoMuscleParams):
        tension = _mujoco_tension(major.muscles)
    else:
        if major.muscles.compliant_tendon:
            raise ValueError("MusclePoseBatch models rigid tendons")
        constants = mbatch._degroote_constants(major.muscles)
        tension = lambda length, velocity, a: mbatch._degroote_tension(length, velocity, a, constants)  # noqa: E731
    return major, lengths, tension


def _piecewise_rates(y, u, major, lengths, tensions):
    """(θ̈ (N,), da/dt (n, N)): :func:`~elbow_jax.muscles.batch._muscle_rates`' equations, in its order, with the
    lengths as rows (``lengths(θ)`` -> n (N,) lengths and n slopes, shared terms computed once) and muscle ``i``'s
    tension ``tensions[i]`` on its own row."""
    theta, theta_dot, a = y[0], y[1], y[2:]
    length_m, slope = lengths(theta)
    torque = None
    for i, tension in enumerate(tensions):
        term = tension(length_m[i], slope[i] * theta_dot, a[i]) * slope[i]
        torque = term if torque is None else torque + term
    body = major.body
    gravity = (mbatch._row(body.mass) * mbatch._row(body.gravity) * mbatch._row(body.length)
               * jnp.sin(theta + mbatch._row(major.gravity_offset_rad)))
    net = 0.0 - torque - mbatch._row(body.damping) * theta_dot - gravity
    return net / mbatch._row(body.inertia), me.activation_derivative(u, a, major.muscles)


def _piecewise_model(muscles: me.MuscleElbowParams, paths: pwp.PiecewisePaths):
    """(muscle-major params, rates(y, u) -> (θ̈, da/dt)) with ``paths``' lengths (the params' geometry unread)."""
    major = _shared_major(muscles.replace(geometry=None))
    row = lambda i: jax.tree.map(lambda v: v[i] if jnp.ndim(v) else v, major.muscles)  # noqa: E731  (n, 1) -> (1,)
    tensions = [_mujoco_tension(row(i)) for i in range(len(paths.shape_of))]
    lengths = pwp.shared_lengths_fn(paths)
    return major, lambda y, u: _piecewise_rates(y, u, major, lengths, tensions)


def physics_step(x, u, params: mp.MusclePoseParams, paths: pwp.PiecewisePaths | None = None,
                 shared_paths: bool = False):
    """:func:`~elbow_jax.env.muscle_pose.physics_step` of ``N`` envs in the muscle-major layout: ``x`` (2 + n, N)
    (muscles in the model's order), ``u`` excitations (n, N), held; ``params.integrator`` (RK4 or MuJoCo's Euler,
    :func:`~elbow_jax.env.muscle_pose.integrate`) in ``params.n_substeps``. ``paths``: the
    piecewise lengths in place of the params' geometry (``None``: the params' geometry). ``shared_paths`` (with
    ``paths`` and MuJoCo's muscles): each path shape evaluated once for the muscles on it and the muscles as rows
    (:func:`_piecewise_rates`: 53 kernels a step against 68, 2.4x fewer length operations, the same values to
    float rounding) but measured 10-20 % slower on a loaded machine (XLA then fuses each RK4 stage's combine into
    the muscle kernel); ``False`` (the default): every muscle's polynomial at the highest degree as one (n, N)
    array (stop 29's program)."""
    if paths is None or not shared_paths:
        major, lengths, tension = _model(params.muscles, paths)
        rates = lambda y, u: mbatch._muscle_rates(y, 0.0, u, major, lengths, tension)  # noqa: E731
    else:
        if not isinstance(params.muscles.muscles, me.MujocoMuscleParams):
            raise ValueError("MusclePoseBatch's piecewise lengths need MuJoCo's muscles")
        major, rates = _piecewise_model(params.muscles, paths)

    def f(y):
        theta_ddot, da = rates(y, u)
        theta_ddot = mp.limited_acceleration(y[0], y[1], theta_ddot, params)
        return jnp.concatenate([y[1][None], theta_ddot[None], da], axis=0)

    return mp.integrate(x, f, params)


class MusclePoseBatch:
    """``n_envs`` :class:`~elbow_jax.env.muscle_pose.MusclePoseEnv` envs stepped as one (see the module docstring).

    ``env``: the env (its muscles); ``devices``: split the envs over these (``None``: one program on the default
    device). ``reset(key, params)`` and ``step(key, state, action, params)`` take one key for the batch and return
    what the vmapped env returns under ``jax.random.split(key, n_envs)``.

    ``lengths``: ``"table"`` (the default: the params' geometry, MuJoCo's cubic Hermite table gathered per
    lookup, the vmapped env's model) or ``"piecewise"`` (MyoSuite's paths as
    :func:`~elbow_jax.muscles.piecewise_paths.myoelbow_paths`' piecewise polynomials, split at MuJoCo's wrap
    changes and evaluated without a gather; the params' geometry is then not read). Measured by
    ``benchmarks/muscle_pose_lengths.py``: the piecewise fit is within 2.2e-8 m of MuJoCo's lengths and 1.1e-6 m
    of its moment arms over the joint range ± 0.1 rad (the table: 2.8e-8 m, 1.2e-5 m), 3.6e-8 m and 1.6e-5 m of
    the table's; against MuJoCo on the agreement check's 4 excitation patterns from 5 start angles (1 s, float64),
    the joint angle's worst RMS error is 8.5e-6 rad (the table's 1.3e-5; the target 1e-3). So with it the batch
    step differs from ``vmap(env.step)`` by the table's own error, not float rounding (float32, 1 s of random
    actions: up to 1.7e-4 rad). ``shared_paths`` (piecewise only): the path shapes evaluated once each and the
    muscles as rows (see :func:`physics_step`; off by default: fewer kernels, not faster where measured).
    """

    def __init__(self, env: mp.MusclePoseEnv, n_envs: int, devices=None, lengths: str = "table",
                 shared_paths: bool = False):
        if not isinstance(n_envs, int) or n_envs < 1:
            raise ValueError(f"MusclePoseBatch.n_envs must be an int >= 1, got {n_envs!r}")
        if lengths not in LENGTH_MODELS:
            raise ValueError(f"MusclePoseBatch.lengths must be one of {LENGTH_MODELS}, got {lengths!r}")
        if lengths == "piecewise" and getattr(env, "muscles", None) != "mujoco":
            raise ValueError("MusclePoseBatch(lengths='piecewise') fits MyoSuite's paths: it needs the env's "
                             "MuJoCo muscles (MusclePoseEnv(muscles='mujoco'))")
        self.lengths, self.shared_paths = lengths, bool(shared_paths)
        self.paths = pwp.myoelbow_paths() if lengths == "piecewise" else None
        self.env, self.n_envs = env, n_envs
        self.devices = None if devices is None else list(devices)
        if self.devices is not None and n_envs % len(self.devices):
            raise ValueError(f"MusclePoseBatch.n_envs ({n_envs}) must divide over {len(self.devices)} devices")

    def reset(self, key, params: mp.MusclePoseParams | None = None):
        """``(obs (N, 9), state)``: the vmapped ``reset`` of ``jax.random.split(key, N)``."""
        params = self.env.default_params if params is None else params
        return jax.vmap(self.env.reset_env, in_axes=(0, None))(jax.random.split(key, self.n_envs), params)

    def step(self, key, state: mp.MusclePoseState, action, params: mp.MusclePoseParams | None = None):
        """``(obs, state, reward, terminated, truncated, info)`` of the vmapped auto-reset step (``action``
        (N, 6) in :data:`~elbow_jax.env.muscle_pose.ACTION_ORDER`)."""
        params = self.env.default_params if params is None else params
        if self.devices is None or len(self.devices) == 1:
            return self._step(key, state, action, params, 0)
        split, whole = PartitionSpec("envs"), PartitionSpec()
        specs = lambda tree: jax.tree.map(lambda _: split, tree)  # noqa: E731
        out_shapes = jax.eval_shape(lambda: self._step(key, state, action, params, 0))
        run = jax.shard_map(
            lambda k, s, a, p: self._step(k, s, a, p, jax.lax.axis_index("envs") * (self.n_envs // len(self.devices))),
            mesh=Mesh(np.asarray(self.devices), ("envs",)),
            in_specs=(whole, specs(state), split, jax.tree.map(lambda _: whole, params)), out_specs=specs(out_shapes))
        return run(key, state, action, params)

    def _step(self, key, state, action, params, first_env):
        """The step of the envs ``first_env .. first_env + len(action)`` of the batch (one device's share)."""
        dtype = state.x.dtype
        u = mp.excitation(jnp.asarray(action, dtype))  # (N, n), MyoSuite's order
        x = physics_step(state.x.T, _permute_rows(u.T, mp._ACTION_TO_MODEL), params, self.paths, self.shared_paths).T
        new = state.replace(x=x, time=state.time + 1)
        terms = mp.reward_terms(x, state.target_rad, params)
        obs_st = _observe(new, params)
        terminated, truncated = terms["done"], self.env.is_truncated(new, params)
        done = terminated | truncated

        def fresh(_):
            keys = jax.lax.dynamic_slice_in_dim(jax.random.split(key, self.n_envs), first_env, len(u))
            obs_re, state_re = jax.vmap(self.env.reset_env, in_axes=(0, None))(keys, params)
            pick = lambda r, s: jnp.where(jnp.reshape(done, done.shape + (1,) * (s.ndim - 1)), r, s)  # noqa: E731
            return pick(obs_re, obs_st), jax.tree.map(pick, state_re, new)

        obs, out = jax.lax.cond(jnp.any(done), fresh, lambda _: (obs_st, new), None)
        info = {"error": x[:, 0] - state.target_rad, "solved": terms["solved"], "excitation": u,
                "activation": x[:, 2:], **{k: terms[k] for k in ("pose", "bonus", "penalty", "act_reg")},
                "terminated": terminated, "truncated": truncated, "final_observation": obs_st}
        return obs, out, terms["dense"], terminated, truncated, info


__all__ = ["physics_step", "MusclePoseBatch"]
