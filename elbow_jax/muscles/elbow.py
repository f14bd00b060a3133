"""The muscle-driven 1-DOF elbow: I θ̈ + b θ̇ + m g l sin(θ + φ) = τ + Σ_i r_i(θ) F_i.

State ``x = [θ (rad), θ̇ (rad/s), a_1..a_n]`` (n = 6 activations in [0, 1]); inputs: the
exoskeleton torque ``tau`` (N·m) and the neural excitations ``excitation`` (..., n) in [0, 1].
Rigid tendons by default (the muscle-tendon length fixes the fiber length); with
``MuscleParams(compliant_tendon=True)`` each muscle gains a normalized tendon-force state,
``x = [θ, θ̇, a_1..a_n, f̃_T1..f̃_Tn]`` (:mod:`elbow_jax.muscles.tendon`). F_i is the tendon force
(N) and r_i the moment arm (m) from :mod:`elbow_jax.muscles.geometry`. Two muscle models:
:class:`MuscleParams` (DeGroote-Fregly 2016 curves and activation, as OpenSim's
``DeGrooteFregly2016Muscle`` with ``ignore_tendon_compliance``) and :class:`MujocoMuscleParams`
(MuJoCo's ``<muscle>`` actuator). Every function is pure, jittable, differentiable, in
float32 and float64; params are pytrees with traced fields, so patients are a vmap axis.

Time step (RK4, against OpenSim at accuracy 1e-9 on 1 s of stepped excitations, arm26):
dt = 0.002 s gives 7e-8 rad RMS, 0.005 s 3e-6 rad, 0.01 s 6e-5 rad (0.2 % of peak force),
0.02 s 7e-3 rad (7 %): the activation time constant (½ τ_a = 7.5 ms at a = 0) sets the limit,
so a 0.02 s control period should take ``n_substeps`` ≥ 2. Compliant tendons are stiffer
(brachialis' short tendon): against OpenSim with compliant tendons (1 s, ``steps``), RK4 at
dt = 0.5 ms gives 2e-9 rad RMS, 1 ms 3e-8 rad (0.012 % of peak force), 2 ms diverges: take dt ≤ 1 ms.
"""

from __future__ import annotations

from typing import Union

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from elbow_jax.dynamics import ElbowParams, rk4_substeps, scan_rollout
import elbow_jax.muscles.activation as act
import elbow_jax.muscles.curves as curves
import elbow_jax.muscles.geometry as geo
import elbow_jax.muscles.tendon as tendon

MUSCLE_NAMES = ("BIClong", "BICshort", "BRA", "TRIlong", "TRIlat", "TRImed")

# OpenSim arm26.osim (Holzbaur, Murray & Delp 2005, Ann. Biomed. Eng. 33:829, reduced by the
# OpenSim team; the same values as MyoSuite's myoelbow): max isometric force (N), optimal
# fiber length (m), tendon slack length (m), pennation angle at optimal fiber length (rad).
ARM26_MUSCLES = {
    "BIClong": (624.3, 0.1157, 0.2723, 0.0),
    "BICshort": (435.56, 0.1321, 0.1923, 0.0),
    "BRA": (987.26, 0.0858, 0.0535, 0.0),
    "TRIlong": (798.52, 0.134, 0.143, 0.20943951),
    "TRIlat": (624.3, 0.1138, 0.098, 0.15707963),
    "TRImed": (624.3, 0.1138, 0.0908, 0.15707963),
}
# arm26's via points (m), in path order; "ground" points are given in arm26's ground frame
# and moved into the (ground-fixed) humerus frame by subtracting its origin. arm26's wrapping
# surfaces (TRI cylinder, TRIlonghh, BIClonghh, TRIlongglen) are left out.
ARM26_HUMERUS_ORIGIN_M = (-0.017545, 0.993, 0.17)
ARM26_PATHS = {
    "BIClong": [("ground", (-0.039235, 1.00347, 0.14795)), ("ground", (-0.028945, 1.01391, 0.15639)),
                ("humerus", (0.02131, 0.01793, 0.01028)), ("humerus", (0.02378, -0.00511, 0.01201)),
                ("humerus", (0.01345, -0.02827, 0.00136)), ("humerus", (0.01068, -0.07736, -0.00165)),
                ("humerus", (0.01703, -0.12125, 0.00024)), ("humerus", (0.0228, -0.1754, -0.0063)),
                ("forearm", (0.00751, -0.04839, 0.02179))],
    "BICshort": [("ground", (0.004675, 0.98769, 0.13475)), ("ground", (-0.007075, 0.95996, 0.14507)),
                 ("humerus", (0.01117, -0.07576, -0.01101)), ("humerus", (0.01703, -0.12125, -0.01079)),
                 ("humerus", (0.0228, -0.1754, -0.0063)), ("forearm", (0.00751, -0.04839, 0.02179))],
    "BRA": [("humerus", (0.0068, -0.1739, -0.0036)), ("forearm", (-0.0032, -0.0239, 0.0009))],
    "TRIlong": [("ground", (-0.05365, 0.98627, 0.14723)), ("humerus", (-0.02714, -0.11441, -0.00664)),
                ("humerus", (-0.03184, -0.22637, -0.01217)), ("humerus", (-0.01743, -0.26757, -0.01208)),
                ("forearm", (-0.0219, 0.01046, -0.00078))],
    "TRIlat": [("humerus", (-0.00599, -0.12646, 0.00428)), ("humerus", (-0.02344, -0.14528, 0.00928)),
               ("humerus", (-0.03184, -0.22637, -0.01217)), ("humerus", (-0.01743, -0.26757, -0.01208)),
               ("forearm", (-0.0219, 0.01046, -0.00078))],
    "TRImed": [("humerus", (-0.00838, -0.13695, -0.00906)), ("humerus", (-0.02601, -0.15139, -0.0108)),
               ("humerus", (-0.03184, -0.22637, -0.01217)), ("humerus", (-0.01743, -0.26757, -0.01208)),
               ("forearm", (-0.0219, 0.01046, -0.00078))],
}
ARM26_ELBOW_M = (0.0061, -0.2904, -0.0123)  # r_elbow in the humerus frame (axis taken as z, not arm26's tilted one)
# arm26's r_ulna_radius_hand: mass (kg), COM distance from the elbow (m), inertia about the COM (kg·m²).
ARM26_FOREARM_MASS_KG = 1.534315
ARM26_FOREARM_COM_M = 0.181479
ARM26_FOREARM_INERTIA_COM_KGM2 = (0.019281, 0.001571, 0.020062)


@struct.dataclass
class MuscleParams:
    """DeGroote-Fregly 2016 muscles, rigid tendons unless ``compliant_tendon``; each field (..., n).

    Attributes: max_isometric_force_n (N); optimal_fiber_length_m (m); tendon_slack_length_m
    (m); pennation_angle_rad (at optimal fiber length; constant-height fibers);
    max_contraction_velocity (optimal lengths/s); activation_time_s, deactivation_time_s (s);
    passive_strain (fiber strain at one passive force); fiber_damping (β, normalized);
    width_scale (active force-length width); tendon_strain (tendon strain at one norm force,
    used when compliant); compliant_tendon (static bool: the tendon-force states of
    :mod:`elbow_jax.muscles.tendon`).
    """

    max_isometric_force_n: jax.Array
    optimal_fiber_length_m: jax.Array
    tendon_slack_length_m: jax.Array
    pennation_angle_rad: jax.Array
    max_contraction_velocity: jax.Array = 10.0
    activation_time_s: jax.Array = 0.015
    deactivation_time_s: jax.Array = 0.060
    passive_strain: jax.Array = 0.6
    fiber_damping: jax.Array = 0.0
    width_scale: jax.Array = 1.0
    tendon_strain: jax.Array = 0.049
    compliant_tendon: bool = struct.field(pytree_node=False, default=False)


@struct.dataclass
class MujocoMuscleParams:
    """MuJoCo ``<muscle>`` actuators (gainprm/biasprm/dynprm, lengthrange); each field (..., n).

    Attributes: force_n (peak active force, N); lengthrange_lo_m, lengthrange_hi_m (actuator
    length range, m); range_lo, range_hi (operating range of the normalized length);
    lmin, lmax (force-length support); vmax (L0/s); fpmax, fvmax; activation_time_s,
    deactivation_time_s (s); smoothing_width (static: MuJoCo's ``tausmooth``).
    """

    force_n: jax.Array
    lengthrange_lo_m: jax.Array
    lengthrange_hi_m: jax.Array
    range_lo: jax.Array = 0.75
    range_hi: jax.Array = 1.05
    lmin: jax.Array = 0.5
    lmax: jax.Array = 1.6
    vmax: jax.Array = 1.5
    fpmax: jax.Array = 1.3
    fvmax: jax.Array = 1.2
    activation_time_s: jax.Array = 0.01
    deactivation_time_s: jax.Array = 0.04
    smoothing_width: float = struct.field(pytree_node=False, default=0.0)


Muscles = Union[MuscleParams, MujocoMuscleParams]
Geometry = Union[geo.PathGeometry, geo.HingeGeometry, geo.PolynomialGeometry, geo.TabulatedGeometry]


@struct.dataclass
class MuscleElbowParams:
    """One patient's muscle-driven elbow.

    Attributes:
      body: the rigid forearm-hand segment (inertia about the elbow, damping, mass, COM
        distance ``length``, gravity), as in :mod:`elbow_jax.dynamics`.
      muscles: :class:`MuscleParams` or :class:`MujocoMuscleParams`.
      geometry: path, hinge (precomputed paths, the fast form), tabulated or polynomial
        muscle-tendon lengths.
      gravity_offset_rad: φ, the COM's angle from hanging straight down at θ = 0 (rad).
    """

    body: ElbowParams
    muscles: Muscles
    geometry: Geometry
    gravity_offset_rad: jax.Array = 0.0


def arm26(dtype=None, damping=0.2) -> MuscleElbowParams:
    """OpenSim arm26's elbow and six muscles (humerus fixed, hanging; no wrapping surfaces).

    Inertia about the elbow axis by the parallel axis theorem (0.0706 kg·m²); ``damping``
    (N·m·s/rad) is ours (arm26 has none): the middle of measured passive elbow viscosities.
    """
    names = MUSCLE_NAMES
    cols = np.array([ARM26_MUSCLES[n] for n in names]).T
    arr = lambda v: jnp.asarray(v, dtype=dtype)  # noqa: E731
    origin = np.asarray(ARM26_HUMERUS_ORIGIN_M)
    paths = [[("humerus", tuple(np.asarray(p) - origin)) if b == "ground" else (b, p)
              for b, p in ARM26_PATHS[n]] for n in names]
    g = geo.path_geometry(paths, ARM26_ELBOW_M)
    g = jax.tree.map(arr, g)
    inertia = ARM26_FOREARM_INERTIA_COM_KGM2[2] + ARM26_FOREARM_MASS_KG * ARM26_FOREARM_COM_M ** 2
    body = ElbowParams(inertia=inertia, damping=damping, mass=ARM26_FOREARM_MASS_KG,
                       length=ARM26_FOREARM_COM_M, gravity=9.81)
    muscles = MuscleParams(*(arr(c) for c in cols))
    return MuscleElbowParams(body=body, muscles=muscles, geometry=g)


def prepare(params: MuscleElbowParams) -> MuscleElbowParams:
    """``params`` with a :class:`~elbow_jax.muscles.geometry.PathGeometry` replaced by its
    exact :class:`~elbow_jax.muscles.geometry.HingeGeometry` (concrete arrays, batched or not):
    the same lengths and moment arms to rounding at a fraction of the cost per step."""
    if isinstance(params.geometry, geo.PathGeometry):
        return params.replace(geometry=geo.hinge_geometry(params.geometry))
    return params


def _rigid_tendon_degroote(length_m, velocity_mps, a, m: MuscleParams):
    """Tendon force (N) of rigid-tendon DeGroote muscles with constant-height pennation."""
    height = m.optimal_fiber_length_m * jnp.sin(m.pennation_angle_rad)
    along = length_m - m.tendon_slack_length_m
    fiber = jnp.sqrt(along ** 2 + height ** 2)
    cos_penn = along / fiber
    norm_length = fiber / m.optimal_fiber_length_m
    norm_velocity = velocity_mps * cos_penn / (m.max_contraction_velocity * m.optimal_fiber_length_m)
    force = curves.degroote_fiber_force(a, norm_length, norm_velocity, m.width_scale,
                                        m.passive_strain, m.fiber_damping)
    return m.max_isometric_force_n * force * cos_penn


def _mujoco_muscle(length_m, velocity_mps, a, m: MujocoMuscleParams):
    """Tension (N) of MuJoCo muscles: force (a FL(L) FV(V) + FP(L)), MuJoCo's force = -tension."""
    norm_length, norm_vel, _ = curves.mujoco_normalize(
        length_m, velocity_mps, (m.lengthrange_lo_m, m.lengthrange_hi_m), (m.range_lo, m.range_hi))
    norm_vel = norm_vel / jnp.maximum(1e-15, m.vmax)
    fl = curves.mujoco_force_length(norm_length, m.lmin, m.lmax)
    fv = curves.mujoco_force_velocity(norm_vel, m.fvmax)
    fp = curves.mujoco_passive_force(norm_length, m.lmax, m.fpmax)
    return m.force_n * (a * fl * fv + fp)


def muscle_forces(theta, theta_dot, activation, params: MuscleElbowParams):
    """(tendon forces F (N), moment arms r (m)), each (..., n), at a state of the elbow."""
    length, arm = geo.length_and_moment_arm(theta, params.geometry)
    velocity = -arm * jnp.asarray(theta_dot)[..., None]
    if isinstance(params.muscles, MuscleParams):
        force = _rigid_tendon_degroote(length, velocity, activation, params.muscles)
    elif isinstance(params.muscles, MujocoMuscleParams):
        force = _mujoco_muscle(length, velocity, activation, params.muscles)
    else:
        raise TypeError(f"muscles must be MuscleParams or MujocoMuscleParams, got {type(params.muscles).__name__}")
    return force, arm


def is_compliant(params: MuscleElbowParams) -> bool:
    """Whether ``params`` has compliant tendons (a static property: the state's length)."""
    return bool(getattr(params.muscles, "compliant_tendon", False))


def state_forces(x, params: MuscleElbowParams):
    """(tendon forces F (N), moment arms r (m)) at a full state ``x``, rigid or compliant."""
    theta, theta_dot, rest = x[..., 0], x[..., 1], x[..., 2:]
    if not is_compliant(params):
        return muscle_forces(theta, theta_dot, rest, params)
    _, norm_tendon_force = jnp.split(rest, 2, axis=-1)
    return params.muscles.max_isometric_force_n * norm_tendon_force, geo.moment_arm(theta, params.geometry)


def muscle_torque(theta, theta_dot, activation, params: MuscleElbowParams):
    """Σ r_i F_i (N·m): the muscles' flexion torque."""
    force, arm = muscle_forces(theta, theta_dot, activation, params)
    return jnp.sum(force * arm, axis=-1)


def activation_derivative(excitation, activation, muscles: Muscles):
    """da/dt (1/s) in the muscle model's own activation dynamics."""
    if isinstance(muscles, MujocoMuscleParams):
        return act.mujoco_derivative(excitation, activation, muscles.activation_time_s,
                                     muscles.deactivation_time_s, muscles.smoothing_width)
    return act.degroote_derivative(excitation, activation, muscles.activation_time_s,
                                   muscles.deactivation_time_s)


def derivative(x, tau, excitation, params: MuscleElbowParams):
    """dx/dt = [θ̇, θ̈, da/dt] of ``x = [θ, θ̇, a]`` under torque ``tau`` and ``excitation``
    (with compliant tendons ``x = [θ, θ̇, a, f̃_T]`` and dx/dt gains d f̃_T/dt)."""
    theta, theta_dot, a = x[..., 0], x[..., 1], x[..., 2:]
    body = params.body
    gravity = body.mass * body.gravity * body.length * jnp.sin(theta + params.gravity_offset_rad)
    extra = []
    if is_compliant(params):
        a, norm_tendon_force = jnp.split(a, 2, axis=-1)
        length, arm = geo.length_and_moment_arm(theta, params.geometry)
        force, rate = tendon.compliant_forces(length, -arm * theta_dot[..., None], a, norm_tendon_force,
                                              params.muscles)
        muscles, extra = jnp.sum(force * arm, axis=-1), [rate]
    else:
        muscles = muscle_torque(theta, theta_dot, a, params)
    net = tau + muscles - body.damping * theta_dot - gravity
    theta_ddot = net / body.inertia
    da = activation_derivative(excitation, a, params.muscles)
    return jnp.concatenate([theta_dot[..., None], theta_ddot[..., None], da, *extra], axis=-1)


def step(x, tau, excitation, params: MuscleElbowParams, dt=0.002, n_substeps: int = 1):
    """Advance ``x`` by ``dt`` seconds (RK4 in ``n_substeps`` equal parts, a static int),
    holding ``tau`` and ``excitation`` constant (zero-order hold)."""
    return rk4_substeps(lambda y: derivative(y, tau, excitation, params), x, dt / n_substeps, n_substeps)


def rollout(x0, taus, excitations, params: MuscleElbowParams, dt=0.002, n_substeps: int = 1):
    """States after each of ``T`` held inputs (``taus`` (T, ...), ``excitations`` (T, ..., n)),
    ``x0`` first: shape (T + 1, ..., 2 + n)."""
    return scan_rollout(lambda x, inputs: step(x, inputs[0], inputs[1], params, dt, n_substeps), x0,
                        (jnp.asarray(taus), jnp.asarray(excitations)))


def simulate(x0, excitation_fn, params: MuscleElbowParams, dt, n_steps: int, tau_fn=None):
    """RK4 with time-varying inputs evaluated at every stage: ``excitation_fn(t)`` (..., n)
    and ``tau_fn(t)`` (N·m, default 0) are jittable functions of time t (s); returns the
    states at t = 0, dt, ..., n_steps dt, shape (n_steps + 1, ..., 2 + n)."""
    tau_fn = tau_fn or (lambda t: 0.0)

    def one_step(x, k):
        t0 = k * dt
        f = lambda y, s: derivative(y, tau_fn(t0 + s), excitation_fn(t0 + s), params)  # noqa: E731
        return rk4_substeps(f, x, dt, 1, timed=True)

    return scan_rollout(one_step, x0, jnp.arange(n_steps))


def initial_state(theta=0.0, theta_dot=0.0, activation=0.0, n_muscles: int = len(MUSCLE_NAMES), dtype=None,
                  params: MuscleElbowParams | None = None):
    """``[θ, θ̇, a, ..., a]`` (shape (2 + n,)) at rest with every activation ``activation``; given
    compliant-tendon ``params``, followed by the tendon forces in fiber-tendon equilibrium
    (:func:`~elbow_jax.muscles.tendon.equilibrium_tendon_force`, shape (2 + 2n,))."""
    x = jnp.concatenate([jnp.asarray([theta, theta_dot], dtype=dtype),
                         jnp.full((n_muscles,), activation, dtype=dtype)])
    if params is None or not is_compliant(params):
        return x
    f_t = tendon.equilibrium_tendon_force(x[0], x[1], x[2:], params.muscles, params.geometry)
    return jnp.concatenate([x, f_t.astype(x.dtype)])


# ------------------------------------------------------------------ patients

def weaken(params: MuscleElbowParams, strength) -> MuscleElbowParams:
    """Every muscle's peak force times ``strength`` (scalar or per muscle (n,)): weakness < 1."""
    m = params.muscles
    if isinstance(m, MuscleParams):
        m = m.replace(max_isometric_force_n=m.max_isometric_force_n * strength)
    else:
        m = m.replace(force_n=m.force_n * strength)
    return params.replace(muscles=m)


def scale_to_segment(params: MuscleElbowParams, body: ElbowParams, segment_mass_kg, segment_com_m,
                     reference_mass_kg=ARM26_FOREARM_MASS_KG, reference_com_m=ARM26_FOREARM_COM_M,
                     strength=1.0) -> MuscleElbowParams:
    """The reference muscles scaled to a patient whose forearm-hand segment has mass
    ``segment_mass_kg`` and COM distance ``segment_com_m`` (e.g. from Winter's tables), with
    ``body`` as the rigid model and ``strength`` as a weakness factor.

    Geometric similarity: every length (path points, optimal fiber and tendon slack lengths,
    MuJoCo length ranges) scales with s_L = com / reference com; muscle volume with segment
    mass, so the physiological cross-section, volume / fiber length, and with it the peak
    force scale with s_M / s_L (s_M = mass / reference mass). Scalars per patient (vmap).
    """
    s_len = segment_com_m / reference_com_m
    s_force = (segment_mass_kg / reference_mass_kg) / s_len
    m = params.muscles
    if isinstance(m, MuscleParams):
        m = m.replace(max_isometric_force_n=m.max_isometric_force_n * s_force,
                      optimal_fiber_length_m=m.optimal_fiber_length_m * s_len,
                      tendon_slack_length_m=m.tendon_slack_length_m * s_len)
    else:
        m = m.replace(force_n=m.force_n * s_force, lengthrange_lo_m=m.lengthrange_lo_m * s_len,
                      lengthrange_hi_m=m.lengthrange_hi_m * s_len)
    scaled = params.replace(body=body, muscles=m, geometry=geo.scale_geometry(params.geometry, s_len))
    return weaken(scaled, strength)


def cast(params: MuscleElbowParams, dtype) -> MuscleElbowParams:
    """Every traced field as an array of ``dtype`` (float32 or float64)."""
    return jax.tree.map(lambda v: jnp.asarray(v, dtype=dtype), params)


__all__ = ["MUSCLE_NAMES", "ARM26_MUSCLES", "ARM26_PATHS", "ARM26_ELBOW_M", "MuscleParams",
           "MujocoMuscleParams", "MuscleElbowParams", "arm26", "prepare", "muscle_forces", "muscle_torque", "is_compliant", "state_forces",
           "activation_derivative", "derivative", "step", "rollout", "simulate", "initial_state",
           "weaken", "scale_to_segment", "cast"]
