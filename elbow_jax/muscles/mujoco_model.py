"""Cross-check against MuJoCo on MyoSuite's ``myoelbow_1dof6muscles.xml`` (the ``myo-sim`` package).

:func:`jax_params` reads the model MuJoCo compiled: each muscle actuator's gainprm/biasprm
(force, operating range, lmin, lmax, vmax, fpmax, fvmax), dynprm (time constants, tausmooth)
and lengthrange; the elbow's inertia (``mj_fullM``, armature included), damping, and gravity
torque (``qfrc_bias`` at rest, fitted as m g l sin(θ + φ), exact for a hinge); and fits
l_MT(θ) polynomials to MuJoCo's own ``actuator_length`` (its wrapped spatial tendons) over the
joint range. :func:`compare` runs MuJoCo (RK4, contacts and joint limits off, the same ZOH
excitations) and the JAX model with MuJoCo's curves and activation side by side.

MuJoCo's muscle tension is force (a FL(L) FV(V) + FP(L)) with
L = range₀ + (l - lengthrange₀)/L₀, V = l̇ / (L₀ vmax), L₀ = Δlengthrange/Δrange: no tendon,
no pennation, so it is not the DeGroote model; the two agree only where they are built alike.
Requires ``mujoco`` and ``myo-sim``.
"""

from __future__ import annotations

import glob
import math
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from elbow_jax.dynamics import ElbowParams
import elbow_jax.muscles.elbow as me
import elbow_jax.muscles.geometry as geo
from elbow_jax.muscles.opensim_model import PATTERNS, excitation_fn

MODEL_FILE = "myoelbow_1dof6muscles.xml"


def model_path() -> str:
    """Absolute path of MyoSuite's 1-DOF six-muscle elbow inside the installed ``myo_sim``."""
    import myo_sim

    root = os.path.dirname(os.path.abspath(myo_sim.__file__))
    hits = sorted(glob.glob(os.path.join(root, "**", MODEL_FILE), recursive=True))
    if not hits:
        raise FileNotFoundError(f"{MODEL_FILE} not found under {root}")
    return hits[0]


def load(path=None, integrator="RK4", timestep=None, contacts=False, limits=False):
    """The compiled ``mujoco.MjModel``; by default RK4, no contacts and no joint limits."""
    import mujoco

    model = mujoco.MjModel.from_xml_path(path or model_path())
    if integrator is not None:
        model.opt.integrator = getattr(mujoco.mjtIntegrator, f"mjINT_{integrator}")
    if timestep is not None:
        model.opt.timestep = timestep
    if not contacts:
        model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    if not limits:
        model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_LIMIT
    return model


def _order(model, names=me.MUSCLE_NAMES):
    """Actuator ids in ``names`` order (MyoSuite lists the triceps first)."""
    ids = [model.actuator(n).id for n in names]
    return np.asarray(ids)


def muscle_params(model, names=me.MUSCLE_NAMES) -> me.MujocoMuscleParams:
    """:class:`MujocoMuscleParams` of the model's muscle actuators, in ``names`` order."""
    ids = _order(model, names)
    g = model.actuator_gainprm[ids]
    force = g[:, 2].copy()
    neg = force < 0  # MuJoCo: force = scale / acc0 when force < 0
    force[neg] = g[neg, 3] / np.maximum(1e-15, model.actuator_acc0[ids][neg])
    d = model.actuator_dynprm[ids]
    lr = model.actuator_lengthrange[ids]
    smooth = float(d[0, 2])
    if not np.allclose(d[:, 2], smooth):
        raise ValueError("muscles with different tausmooth are not supported")
    return me.MujocoMuscleParams(
        force_n=force, lengthrange_lo_m=lr[:, 0], lengthrange_hi_m=lr[:, 1], range_lo=g[:, 0],
        range_hi=g[:, 1], lmin=g[:, 4], lmax=g[:, 5], vmax=g[:, 6], fpmax=g[:, 7], fvmax=g[:, 8],
        activation_time_s=d[:, 0], deactivation_time_s=d[:, 1], smoothing_width=smooth)


def sample_lengths(model, theta_rad, names=me.MUSCLE_NAMES):
    """MuJoCo's ``actuator_length`` (m), shape (J, n), and ``actuator_moment`` (J, n) at each θ."""
    import mujoco

    data = mujoco.MjData(model)
    ids = _order(model, names)
    lengths, moments = [], []
    for th in np.asarray(theta_rad, dtype=np.float64):
        data.qpos[0], data.qvel[0] = th, 0.0
        mujoco.mj_forward(model, data)
        lengths.append(data.actuator_length[ids].copy())
        moments.append(data.actuator_moment[ids, 0].copy() if data.actuator_moment.ndim == 2
                       else _dense_moment(model, data)[ids, 0])
    return np.asarray(lengths), np.asarray(moments)


def _dense_moment(model, data):
    import mujoco

    dense = np.zeros((model.nu, model.nv))
    mujoco.mju_sparse2dense(dense, data.actuator_moment, data.moment_rownnz, data.moment_rowadr,
                            data.moment_colind)
    return dense


def body_params(model):
    """(ElbowParams, φ): inertia (kg·m², armature included), damping, and the gravity torque
    qfrc_bias(θ) = A sin θ + B cos θ written as m g l sin(θ + φ), m the forearm's mass."""
    import mujoco

    data = mujoco.MjData(model)
    theta = np.linspace(0.0, 2.0 * math.pi, 13)[:-1]
    bias = []
    for th in theta:
        data.qpos[0], data.qvel[0] = th, 0.0
        mujoco.mj_forward(model, data)
        bias.append(data.qfrc_bias[0])
    a, b = np.linalg.lstsq(np.stack([np.sin(theta), np.cos(theta)], 1), np.asarray(bias), rcond=None)[0]
    full = np.zeros((model.nv, model.nv))
    try:  # MuJoCo >= 3.5: mj_fullM(m, d, dst); before: mj_fullM(m, dst, d.qM)
        mujoco.mj_fullM(model, data, full)
    except TypeError:
        mujoco.mj_fullM(model, full, data.qM)
    g = float(np.linalg.norm(model.opt.gravity))
    mass = float(model.body_mass[model.jnt_bodyid[0]])
    body = ElbowParams(inertia=float(full[0, 0]), damping=float(model.dof_damping[0]), mass=mass,
                       length=float(math.hypot(a, b) / (mass * g)), gravity=g)
    return body, float(math.atan2(b, a))


def jax_params(model, fit="table", degree=8, dtheta_rad=0.01, names=me.MUSCLE_NAMES):
    """(MuscleElbowParams with MuJoCo's curves and paths, fit report). ``fit``: ``"table"`` (a
    cubic Hermite table of MuJoCo's lengths and moments every ``dtheta_rad``) or
    ``"polynomial"`` (least squares of ``degree`` through the lengths). The report has the max
    |l_fit - l| (m) and |r_fit - r| (m) on a 4x finer grid than the table, over the joint
    range ± 0.1 rad, r from MuJoCo's ``actuator_moment``."""
    lo, hi = model.jnt_range[0]
    n_knots = int(math.ceil((hi - lo + 0.2) / dtheta_rad)) + 1
    theta = lo - 0.1 + dtheta_rad * np.arange(n_knots)
    lengths, moments = sample_lengths(model, theta, names)
    if fit == "table":
        geom = geo.tabulate(theta[0], dtheta_rad, lengths, moments)
    elif fit == "polynomial":
        geom = geo.fit_polynomial(theta, lengths, degree)
    else:
        raise ValueError(f"fit must be 'table' or 'polynomial', got {fit!r}")
    theta = np.linspace(theta[0], theta[-1], 4 * n_knots)
    lengths, moments = sample_lengths(model, theta, names)
    body, phi = body_params(model)
    params = me.MuscleElbowParams(body=body, muscles=muscle_params(model, names), geometry=geom,
                                  gravity_offset_rad=phi)
    with jax.enable_x64(True):
        p64 = me.cast(params, jnp.float64)
        fit_l, fit_r = geo.length_and_moment_arm(jnp.asarray(theta), p64.geometry)
        # MuJoCo's moment is d l/dq; ours is r = -d l/dθ
        report = {"length_err_m": float(np.max(np.abs(np.asarray(fit_l) - lengths))),
                  "moment_arm_err_m": float(np.max(np.abs(np.asarray(fit_r) + moments))),
                  "theta_range_rad": (float(theta[0]), float(theta[-1]))}
    return params, report


def simulate(model, pattern, x0, duration_s=1.0, names=me.MUSCLE_NAMES):
    """MuJoCo with the excitations held over each of its steps (sampled at the step's start):
    a dict ``t``, ``theta``, ``theta_dot``, ``activation``, ``force`` (tension, N), ``wall_s``."""
    import mujoco

    data = mujoco.MjData(model)
    ids = _order(model, names)
    dt = model.opt.timestep
    n = int(round(duration_s / dt))
    fn = jax.jit(excitation_fn(pattern))
    u = np.asarray(jax.vmap(fn)(jnp.arange(n) * dt), dtype=np.float64)
    x0 = np.asarray(x0, dtype=np.float64)
    data.qpos[0], data.qvel[0] = x0[0], x0[1]
    data.act[ids] = x0[2:]
    out = {k: [] for k in ("theta", "theta_dot", "activation", "force")}

    def record():
        mujoco.mj_forward(model, data)
        out["theta"].append(data.qpos[0])
        out["theta_dot"].append(data.qvel[0])
        out["activation"].append(data.act[ids].copy())
        out["force"].append(-data.actuator_force[ids].copy())

    record()
    wall = 0.0
    for k in range(n):
        data.ctrl[ids] = u[k]
        start = time.perf_counter()
        mujoco.mj_step(model, data)
        wall += time.perf_counter() - start
        record()
    res = {k: np.asarray(v) for k, v in out.items()}
    res["t"] = np.arange(n + 1) * dt
    res["wall_s"] = wall
    return res


def jax_simulate(params, pattern, x0, duration_s=1.0, dt=0.001):
    """The JAX model in float64, RK4 with the same zero-order-hold excitations as :func:`simulate`."""
    with jax.enable_x64(True):
        p = me.cast(params, jnp.float64)
        n = int(round(duration_s / dt))
        u = jax.vmap(excitation_fn(pattern))(jnp.arange(n) * dt)
        xs = me.rollout(jnp.asarray(x0, dtype=jnp.float64), jnp.zeros(n), u, p, dt)
        force, _ = jax.vmap(lambda x: me.muscle_forces(x[0], x[1], x[2:], p))(xs)
        return {"t": np.arange(n + 1) * dt, "theta": np.asarray(xs[:, 0]), "theta_dot": np.asarray(xs[:, 1]),
                "activation": np.asarray(xs[:, 2:]), "force": np.asarray(force)}


def compare(pattern="steps", theta0=1.0, activation0=0.05, duration_s=1.0, dt=0.001, fit="table",
            degree=8, integrator="RK4"):
    """(agreement dict, MuJoCo result, JAX result, fit report) on one pattern (name or specs)."""
    from elbow_jax.muscles.opensim_model import agreement

    model = load(integrator=integrator, timestep=dt)
    params, report = jax_params(model, fit, degree)
    pattern = PATTERNS[pattern] if isinstance(pattern, str) else pattern
    x0 = np.concatenate([[theta0, 0.0], np.full(len(me.MUSCLE_NAMES), activation0)])
    ref = simulate(model, pattern, x0, duration_s)
    ours = jax_simulate(params, pattern, x0, duration_s, dt)
    return agreement(ref, ours), ref, ours, report


__all__ = ["MODEL_FILE", "model_path", "load", "muscle_params", "sample_lengths", "body_params",
           "jax_params", "simulate", "jax_simulate", "compare"]
