"""Classical control laws with a few positive gains, read off the learner's observation: what :mod:`elbow_jax.agents.tuned`
tunes by gradient through the differentiable simulator.

Each law is a pure function ``torque(law, gains, obs, layout) -> τ`` (N·m, before the torque clip) of a dict of
gains (physical units, all > 0) and the observation the sensor gives (never the true state), decoded with
:func:`obs_layout`:

- ``θ, θ̇, e`` (rad, rad/s, rad) always; ``ė, θ̇_d, θ̈_d`` (rad/s, rad/s, rad/s²) with ``obs="rates"``, else ``ė ≈ θ̇``
  (derivative on the measurement) and no reference feed-forward; ``z = ∫e dt`` (rad·s) from the env's integral
  entry (``integral_max_rad_s > 0``: the entry is ``z / integral_max_rad_s``), else no integral action.

Laws (``s_d = sin(θ - e) = sin θ_d``, ``s = sin θ``; ``gravity`` terms only when the law has them):

- ``pid``: ``τ = mgl·s_d + inertia·θ̈_d + damping·θ̇_d - kp·e - ki·z - kd·ė``: PID with gravity and reference
  feed-forward (the paper-tuned :func:`~elbow_jax.controllers.classical.pid` plus the reference's inverse dynamics).
- ``ct_integral``: ``τ = inertia·(θ̈_d - kd·ė - kp·e - ki·z) + damping·θ̇ + mgl·s``: computed torque with integral
  action on a model (inertia, damping, mgl) that is tuned too.
- ``impedance``: ``τ = inertia·θ̈_d + damping·θ̇_d + mgl·s - stiffness·e - viscosity·ė``: impedance control about
  the reference with gravity compensation at the measured pose.

Without ``gravity`` (``mgl`` dropped) every law is linear in the observation: :func:`linear_weights` gives the
exact ``τ = w·obs + b`` that the export spec's one linear layer carries.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

LAWS = ("pid", "ct_integral", "impedance")

#: Gains of each law and their initial values: the paper-tuned designs on the nominal arm (I 1 kg·m², b 2 N·m·s/rad,
#: mgl 1.962 N·m): PID's triple pole at 5 rad/s at π/4; computed torque's triple pole at 6 rad/s (kd 18 1/s,
#: kp 108 1/s², ki 216 1/s³); impedance at 8 rad/s critically damped (stiffness I·ω², viscosity 2·I·ω - b).
INITIAL = {
    "pid": {"kp": 73.6, "ki": 125.0, "kd": 13.0, "mgl": 1.962, "inertia": 1.0, "damping": 2.0},
    "ct_integral": {"kp": 108.0, "ki": 216.0, "kd": 18.0, "mgl": 1.962, "inertia": 1.0, "damping": 2.0},
    "impedance": {"stiffness": 64.0, "viscosity": 14.0, "mgl": 1.962, "inertia": 1.0, "damping": 2.0},
}
UNITS = {"kp": "N·m/rad", "ki": "N·m/(rad·s)", "kd": "N·m·s/rad", "mgl": "N·m", "inertia": "kg·m²",
         "damping": "N·m·s/rad", "stiffness": "N·m/rad", "viscosity": "N·m·s/rad"}
CT_UNITS = {"kp": "1/s²", "ki": "1/s³", "kd": "1/s"}  # computed torque's gains act on the acceleration


def gain_names(law: str, gravity: bool = True, integral: bool = True) -> tuple[str, ...]:
    """The tuned gains of ``law`` (``mgl`` only with ``gravity``, ``ki`` only with an integral observation)."""
    if law not in LAWS:
        raise ValueError(f"law must be one of {LAWS}, got {law!r}")
    return tuple(k for k in INITIAL[law] if (gravity or k != "mgl") and (integral or k != "ki"))


def units(law: str, name: str) -> str:
    return CT_UNITS.get(name, UNITS[name]) if law == "ct_integral" else UNITS[name]


def obs_layout(env) -> dict:
    """``{name: index}`` of the entries a law reads from ``env``'s observation (``theta``, ``theta_dot``, ``e``;
    ``e_dot``, ``theta_d_dot``, ``theta_d_ddot`` with ``obs="rates"``; ``z`` with the integral entry) and
    ``z_scale`` (rad·s per unit of that entry). ``ValueError`` for a residual env (its action is a correction)."""
    if getattr(env, "residual", "none") != "none":
        raise ValueError("a tuned classical law drives the motor itself: it cannot run on a residual env")
    layout = {"theta": 0, "theta_dot": 1, "e": 2}
    if env.obs == "rates":
        layout.update(e_dot=3, theta_d_dot=4, theta_d_ddot=5)
    if env.integral_max_rad_s > 0:
        layout.update(z=env.obs_shape[0] - 1, z_scale=float(env.integral_max_rad_s))
    return layout


def signals(obs, layout: dict) -> dict:
    """The law's signals (rad, rad/s, rad/s², rad·s) from an observation; absent ones are 0 (``e_dot``: ``θ̇``)."""
    get = lambda name: obs[..., layout[name]] if name in layout else jnp.zeros_like(obs[..., 0])
    out = {k: get(k) for k in ("theta", "theta_dot", "e", "theta_d_dot", "theta_d_ddot")}
    out["e_dot"] = get("e_dot") if "e_dot" in layout else out["theta_dot"]
    out["z"] = get("z") * layout["z_scale"] if "z" in layout else jnp.zeros_like(out["e"])
    return out


def torque(law: str, gains: dict, obs, layout: dict):
    """``τ`` (N·m, unclipped) of ``law`` with ``gains`` (a missing ``mgl``/``ki``: that term is off)."""
    s = signals(obs, layout)
    g = lambda k: gains.get(k, 0.0)
    if law == "pid":
        return (g("mgl") * jnp.sin(s["theta"] - s["e"]) + g("inertia") * s["theta_d_ddot"]
                + g("damping") * s["theta_d_dot"] - g("kp") * s["e"] - g("ki") * s["z"] - g("kd") * s["e_dot"])
    if law == "ct_integral":
        accel = s["theta_d_ddot"] - g("kd") * s["e_dot"] - g("kp") * s["e"] - g("ki") * s["z"]
        return g("inertia") * accel + g("damping") * s["theta_dot"] + g("mgl") * jnp.sin(s["theta"])
    if law == "impedance":
        return (g("inertia") * s["theta_d_ddot"] + g("damping") * s["theta_d_dot"] + g("mgl") * jnp.sin(s["theta"])
                - g("stiffness") * s["e"] - g("viscosity") * s["e_dot"])
    raise ValueError(f"law must be one of {LAWS}, got {law!r}")


def linear_weights(law: str, gains: dict, layout: dict, obs_dim: int):
    """``(w (obs_dim,), b)`` with ``torque(law, gains, obs, layout) == w·obs + b`` exactly (float64 numpy);
    ``ValueError`` when the law has a gravity term (``mgl``: ``sin θ`` is not linear in the observation)."""
    if "mgl" in gains:
        raise ValueError(f"the tuned {law!r} law has gravity compensation (mgl·sin θ), which is not linear in the "
                         "observation: the export spec's layers cannot carry it exactly; train it with "
                         "--no-gravity to export, or read its gains with agents.tuned.gains")
    # The law is affine without gravity: its weights are its values on the unit observations.
    zero = np.zeros(obs_dim)
    b = float(torque(law, gains, jnp.asarray(zero), layout))
    w = np.array([float(torque(law, gains, jnp.asarray(np.eye(obs_dim)[i]), layout)) - b for i in range(obs_dim)])
    return w, b


def initial_log_gains(law: str, names) -> np.ndarray:
    """``log`` of the initial gains (:data:`INITIAL`) in the order of ``names``."""
    return np.array([math.log(INITIAL[law][k]) for k in names], np.float32)
