"""The same muscle-driven elbow in OpenSim 4.6, and its agreement with the JAX model.

:func:`build` makes, through OpenSim's Python API, the model :mod:`elbow_jax.muscles.elbow`
describes: a humerus welded to ground, a forearm on a ``PinJoint`` about the humerus z axis
(the forearm's mass, COM and inertia about the elbow from ``params.body``), gravity along -y,
viscous joint damping (``SpringGeneralizedForce`` with zero stiffness), the exoskeleton torque
as a ``CoordinateActuator``, and six ``DeGrooteFregly2016Muscle`` through the same via points
(rigid tendons, or compliant with the explicit ``normalized_tendon_force`` state when
``params.muscles.compliant_tendon``; then both sides start in fiber-tendon equilibrium), driven by a ``PrescribedController``. :func:`simulate` integrates it with
OpenSim's ``Manager`` (Runge-Kutta-Merson, error-controlled) and samples joint angle, velocity,
activations and tendon forces; :func:`compare` runs the JAX model (float64, RK4 with the
excitations evaluated at each stage) on the same pattern and reports the differences.

Excitation patterns are per-muscle specs both sides evaluate identically:
``("constant", u)``, ``("linear", times_s, values)`` (piecewise linear, held outside the nodes;
OpenSim ``PiecewiseLinearFunction``), ``("sine", amplitude, frequency_hz, phase_rad, offset)``
(OpenSim ``Sine``). Requires ``opensim`` (the ``opensim`` extra).
"""

from __future__ import annotations

import math
import time

import jax
import jax.numpy as jnp
import numpy as np

import elbow_jax.muscles.elbow as me
import elbow_jax.muscles.tendon as tendon

# Four excitation patterns (BIClong, BICshort, BRA, TRIlong, TRIlat, TRImed); from θ0 = 1 rad
# at activation 0.05 each keeps θ within 0.39-2.19 rad (inside MyoSuite's 0-2.27 rad range).
_RAMP = 0.01  # s, the rise of a "step"
PATTERNS = {
    "constant": [("constant", 0.08)] * 3 + [("constant", 0.05)] * 3,
    "steps": [("linear", (0.2, 0.2 + _RAMP, 0.6, 0.6 + _RAMP), (0.07, 0.2, 0.2, 0.07))] * 3
    + [("linear", (0.4, 0.4 + _RAMP, 0.8, 0.8 + _RAMP), (0.05, 0.2, 0.2, 0.05))] * 3,
    "cocontraction": [("linear", (0.1, 0.3), (0.08, 0.4))] * 3 + [("linear", (0.1, 0.3), (0.05, 0.4))] * 3,
    "sine": [("sine", 0.05, 2.0, 0.0, 0.1)] * 3 + [("sine", 0.05, 2.0, math.pi, 0.08)] * 3,
}


def _check_spec(spec):
    kind = spec[0]
    if kind not in ("constant", "linear", "sine"):
        raise ValueError(f"excitation spec kind must be constant, linear or sine, got {kind!r}")
    return kind


def excitation_fn(pattern):
    """A jittable t (s) -> excitations (n,) that evaluates ``pattern`` (one spec per muscle)."""
    kinds = [_check_spec(s) for s in pattern]

    def fn(t):
        out = []
        for kind, spec in zip(kinds, pattern):
            if kind == "constant":
                out.append(jnp.asarray(spec[1]) + 0.0 * t)
            elif kind == "linear":
                out.append(jnp.interp(t, jnp.asarray(spec[1]), jnp.asarray(spec[2])))
            else:
                amp, freq, phase, offset = spec[1:]
                out.append(amp * jnp.sin(2.0 * math.pi * freq * t + phase) + offset)
        return jnp.stack(out, axis=-1)

    return fn


def _osim_function(osim, spec):
    kind = _check_spec(spec)
    if kind == "constant":
        return osim.Constant(float(spec[1]))
    if kind == "linear":
        f = osim.PiecewiseLinearFunction()  # extrapolates its end segments: add flat ones
        times = [spec[1][0] - 1e3, *spec[1], spec[1][-1] + 1e3]
        values = [spec[2][0], *spec[2], spec[2][-1]]
        for t, v in zip(times, values):
            f.addPoint(float(t), float(v))
        return f
    amp, freq, phase, offset = spec[1:]
    return osim.Sine(float(amp), 2.0 * math.pi * float(freq), float(phase), float(offset))


def build(params: me.MuscleElbowParams, pattern, tau_spec=None, names=me.MUSCLE_NAMES):
    """(model, muscles, coordinate) of OpenSim's copy of ``params`` (DeGroote muscles on a
    :class:`~elbow_jax.muscles.geometry.PathGeometry`, one patient) under ``pattern``."""
    import opensim as osim

    if not isinstance(params.muscles, me.MuscleParams):
        raise TypeError("the OpenSim model needs DeGroote MuscleParams")
    p = jax.tree.map(lambda v: np.asarray(v, dtype=np.float64), params)
    body = p.body
    model = osim.Model()
    model.setName("elbow_jax_muscle_elbow")
    model.setGravity(osim.Vec3(0.0, -float(body.gravity), 0.0))
    humerus = osim.Body("humerus", 1.0, osim.Vec3(0.0), osim.Inertia(0.01, 0.01, 0.01))
    mass, com, phi = float(body.mass), float(body.length), float(p.gravity_offset_rad)
    i_com = float(body.inertia) - mass * com ** 2
    if i_com <= 0:
        raise ValueError(f"inertia about the elbow {float(body.inertia)} is below m l² = {mass * com ** 2}")
    forearm = osim.Body("forearm", mass, osim.Vec3(com * math.sin(phi), -com * math.cos(phi), 0.0),
                        osim.Inertia(i_com, i_com, i_com))
    model.addBody(humerus)
    model.addBody(forearm)
    zero = osim.Vec3(0.0)
    model.addJoint(osim.WeldJoint("shoulder", model.getGround(), zero, zero, humerus, zero, zero))
    elbow = osim.PinJoint("elbow", humerus, osim.Vec3(*map(float, p.geometry.elbow_m)), zero,
                          forearm, zero, zero)
    coord = elbow.updCoordinate()
    coord.setName("elbow_flexion")
    model.addJoint(elbow)

    damper = osim.SpringGeneralizedForce("elbow_flexion")
    damper.setName("elbow_damping")
    damper.setStiffness(0.0)
    damper.setRestLength(0.0)
    damper.setViscosity(float(body.damping))
    model.addForce(damper)

    controller = osim.PrescribedController()
    m, g = p.muscles, p.geometry
    muscles = []
    for i, name in enumerate(names):
        mus = osim.DeGrooteFregly2016Muscle()
        mus.setName(name)
        mus.set_max_isometric_force(float(np.broadcast_to(m.max_isometric_force_n, (len(names),))[i]))
        for setter, value in (("set_optimal_fiber_length", m.optimal_fiber_length_m),
                              ("set_tendon_slack_length", m.tendon_slack_length_m),
                              ("set_pennation_angle_at_optimal", m.pennation_angle_rad),
                              ("set_max_contraction_velocity", m.max_contraction_velocity),
                              ("set_activation_time_constant", m.activation_time_s),
                              ("set_deactivation_time_constant", m.deactivation_time_s),
                              ("set_passive_fiber_strain_at_one_norm_force", m.passive_strain),
                              ("set_fiber_damping", m.fiber_damping),
                              ("set_active_force_width_scale", m.width_scale),
                              ("set_tendon_strain_at_one_norm_force", m.tendon_strain)):
            getattr(mus, setter)(float(np.broadcast_to(value, (len(names),))[i]))
        mus.set_ignore_tendon_compliance(not params.muscles.compliant_tendon)
        mus.set_tendon_compliance_dynamics_mode("explicit")
        mus.set_ignore_activation_dynamics(False)
        n_pts = int(g.segment_mask[i].sum()) + 1
        for k in range(n_pts):
            frame = forearm if g.on_forearm[i, k] > 0.5 else humerus
            mus.addNewPathPoint(f"{name}-P{k + 1}", frame, osim.Vec3(*map(float, g.points_m[i, k])))
        model.addForce(mus)
        controller.addActuator(mus)
        controller.prescribeControlForActuator(name, _osim_function(osim, pattern[i]))
        muscles.append(mus)
    if tau_spec is not None:
        exo = osim.CoordinateActuator("elbow_flexion")
        exo.setName("exo")
        exo.setOptimalForce(1.0)
        exo.setMinControl(-1e6)
        exo.setMaxControl(1e6)
        model.addForce(exo)
        controller.addActuator(exo)
        controller.prescribeControlForActuator("exo", _osim_function(osim, tau_spec))
    model.addController(controller)
    model.finalizeConnections()
    return model, muscles, coord


def simulate(params, pattern, x0, duration_s=1.0, sample_dt=1e-3, accuracy=1e-9, tau_spec=None):
    """OpenSim forward simulation sampled every ``sample_dt``: a dict of numpy arrays
    ``t`` (T,), ``theta``, ``theta_dot`` (T,), ``activation``, ``force`` (T, n) (tendon force, N),
    and ``wall_s``, the integration's wall time."""
    import opensim as osim

    model, muscles, coord = build(params, pattern, tau_spec)
    state = model.initSystem()
    x0 = np.asarray(x0, dtype=np.float64)
    coord.setValue(state, float(x0[0]))
    coord.setSpeedValue(state, float(x0[1]))
    for mus, a in zip(muscles, x0[2:]):
        mus.setActivation(state, float(a))
    if me.is_compliant(params):
        model.equilibrateMuscles(state)
    manager = osim.Manager(model)
    manager.setIntegratorMethod(osim.Manager.IntegratorMethod_RungeKuttaMerson)
    manager.setIntegratorAccuracy(accuracy)
    state.setTime(0.0)
    manager.initialize(state)
    n = int(round(duration_s / sample_dt))
    out = {k: [] for k in ("t", "theta", "theta_dot", "activation", "force")}
    wall = 0.0
    for k in range(n + 1):
        if k:
            start = time.perf_counter()
            state = manager.integrate(k * sample_dt)
            wall += time.perf_counter() - start
        model.realizeDynamics(state)
        out["t"].append(state.getTime())
        out["theta"].append(coord.getValue(state))
        out["theta_dot"].append(coord.getSpeedValue(state))
        out["activation"].append([mus.getActivation(state) for mus in muscles])
        out["force"].append([mus.getTendonForce(state) for mus in muscles])
    result = {k: np.asarray(v) for k, v in out.items()}
    result["wall_s"] = wall
    return result


def jax_simulate(params, pattern, x0, duration_s=1.0, dt=1e-3, tau_spec=None):
    """The JAX model on ``pattern`` in float64 (RK4, excitations at every stage): the same dict
    keys as :func:`simulate` (without ``wall_s``). ``x0`` is [θ, θ̇, a] (2 + n); compliant
    tendons start in equilibrium."""
    with jax.enable_x64(True):
        p = me.cast(params, jnp.float64)
        n = int(round(duration_s / dt))
        tau_fn = None if tau_spec is None else (lambda t: excitation_fn([tau_spec])(t)[..., 0])
        x0 = jnp.asarray(x0, dtype=jnp.float64)
        n_mus = x0.shape[0] - 2

        @jax.jit  # one program: run eagerly, the start and the force readout compiled op by op (~140 programs)
        def run(x0, p):
            if me.is_compliant(p):  # the tendon forces in equilibrium, as OpenSim starts
                x0 = jnp.concatenate([x0, tendon.equilibrium_tendon_force(x0[0], x0[1], x0[2:], p.muscles,
                                                                          p.geometry)])
            xs = me.simulate(x0, excitation_fn(pattern), p, dt, n, tau_fn)
            return xs, jax.vmap(lambda x: me.state_forces(x, p))(xs)[0]

        xs, force = run(x0, p)
        return {"t": np.arange(n + 1) * dt, "theta": np.asarray(xs[:, 0]), "theta_dot": np.asarray(xs[:, 1]),
                "activation": np.asarray(xs[:, 2:2 + n_mus]), "force": np.asarray(force)}


def agreement(ref, ours):
    """RMS and max |Δθ| (rad), and per muscle max |ΔF| as % of that muscle's peak |F| in ``ref``."""
    dtheta = ours["theta"] - ref["theta"]
    peak = np.maximum(np.max(np.abs(ref["force"]), axis=0), 1e-9)
    dforce = np.max(np.abs(ours["force"] - ref["force"]), axis=0) / peak * 100.0
    return {"rms_theta_rad": float(np.sqrt(np.mean(dtheta ** 2))), "max_theta_rad": float(np.max(np.abs(dtheta))),
            "force_err_pct": dforce, "peak_force_n": peak,
            "max_activation_err": float(np.max(np.abs(ours["activation"] - ref["activation"])))}


def compare(params=None, pattern="steps", theta0=1.0, activation0=0.05, duration_s=1.0, dt=1e-3,
            accuracy=1e-9, tau_spec=None):
    """Run OpenSim and JAX on one pattern (a name in :data:`PATTERNS` or a list of specs);
    returns (:func:`agreement` dict, OpenSim result, JAX result)."""
    params = me.arm26() if params is None else params
    pattern = PATTERNS[pattern] if isinstance(pattern, str) else pattern
    n = len(me.MUSCLE_NAMES)
    x0 = np.concatenate([[theta0, 0.0], np.full(n, activation0)])
    ref = simulate(params, pattern, x0, duration_s, dt, accuracy, tau_spec)
    ours = jax_simulate(params, pattern, x0, duration_s, dt, tau_spec)
    return agreement(ref, ours), ref, ours


__all__ = ["PATTERNS", "excitation_fn", "build", "simulate", "jax_simulate", "agreement", "compare"]
