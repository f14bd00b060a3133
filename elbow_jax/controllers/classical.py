"""Classical reference controllers: PID, computed torque, discounted LQR, and torque wrappers.

Every controller is an :class:`elbow_jax.env.evaluate.Policy` and carries its own
model of the patient (``model``, an :class:`~elbow_jax.dynamics.ElbowParams`,
the nominal one by default), so a controller tuned on one arm can be run on
another. The reference ``θ_d(t)`` comes from the task (``params.reference``),
evaluated at ``t = state.time · params.dt``. Torques are in N·m; the rollout
clips them to ``±params.torque_max``; :func:`saturated` and :func:`quantized`
make the limit and the DQN's discrete levels explicit.

Every controller acts on the measured state, :func:`measured_x` (the sensor's θ and θ̇ that the
policy observes, and the error of the measured θ); without realism that is the true state, bit for bit.
Only the model a controller carries may be the truth (``computed_torque_true`` in the suites).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

import elbow_jax.dynamics as dynamics
from elbow_jax.dynamics import ElbowParams
from elbow_jax.env import EnvParams, action_to_torque
from elbow_jax.env.evaluate import Policy

ANTI_WINDUP = ("clamp", "back_calculation", "none")


# --------------------------------------------------------------------------- wrappers

def torque_to_action(tau, params: EnvParams):
    """Index of the valid torque level nearest to ``tau`` (N·m), an int in ``[0, n_actions - 1]``."""
    n = jnp.asarray(params.n_actions)
    a = jnp.round((tau / params.torque_max + 1.0) * 0.5 * (n - 1))
    return jnp.clip(a, 0, n - 1).astype(jnp.int32)


def quantize_torque(tau, params: EnvParams):
    """``tau`` (N·m) rounded to the nearest of the ``n_actions`` levels of ``params``."""
    return action_to_torque(torque_to_action(tau, params), params)


def saturated(policy: Policy, torque_max: float | None = None) -> Policy:
    """``policy`` with its torque clipped to ``±torque_max`` (N·m; default ``params.torque_max``)."""

    def act(carry, obs, state, params):
        tau, carry = policy.act(carry, obs, state, params)
        limit = params.torque_max if torque_max is None else torque_max
        return jnp.clip(tau, -limit, limit), carry

    return Policy(init=policy.init, act=act)


def quantized(policy: Policy) -> Policy:
    """``policy`` restricted to the DQN's action set: the nearest valid level of ``params``.

    Levels are ``env.torque_levels(params)[:n_actions]``, evenly spaced over
    ``±torque_max``; torques beyond the range map to the end levels.
    """

    def act(carry, obs, state, params):
        tau, carry = policy.act(carry, obs, state, params)
        return quantize_torque(tau, params), carry

    return Policy(init=policy.init, act=act)


def measured_x(state):
    """``[θ, θ̇]`` (rad, rad/s) as the sensor reports them, ``state.measured``; ``state.x`` when there is none."""
    m = getattr(state, "measured", None)
    if m is None:
        return state.x
    return jnp.stack([m.theta_rad, m.theta_dot_rad_s]).astype(state.x.dtype)


def _reference(state, params: EnvParams):
    """``(θ_d, θ̇_d, θ̈_d)`` of the episode's task at the state's time (rad, rad/s, rad/s²).

    The task drawn into the state (``EnvParams.task``) if any, else ``params.reference``.
    """
    from elbow_jax.env import reference_of, reference_terms

    return reference_terms(reference_of(state, params), state.time * params.dt)


# --------------------------------------------------------------------------- PID

class PIDGains(NamedTuple):
    """Gains of ``τ = τ_ff - kp·e - ki·∫e dt - kd·ė``: N·m/rad, N·m/(rad·s), N·m·s/rad."""

    kp: float
    ki: float
    kd: float


def pid_gains(pole: float = 5.0, theta_d: float = math.pi / 4, model: ElbowParams = ElbowParams()) -> PIDGains:
    """Pole placement: all three closed-loop poles at ``-pole`` rad/s.

    With gravity feed-forward at ``θ_d`` the error obeys, to first order,
    ``I ë + b ė + k e = -(kp e + ki ∫e + kd ė)`` with the gravity stiffness
    ``k = m g l cos θ_d``; matching ``I (s + p)³`` gives ``kd = 3 p I - b``,
    ``kp = 3 p² I - k`` and ``ki = p³ I``. The default tuning :data:`PID_POLE` = 5 rad/s
    gives kp ≈ 73.6, ki = 125, kd = 13 on the nominal arm at π/4. Python floats for a concrete
    ``model``; jax scalars when any of its leaves (or ``theta_d``) is traced.
    """
    leaves = (model.inertia, model.damping, model.mass, model.gravity, model.length, theta_d)
    if any(isinstance(v, jax.core.Tracer) for v in leaves):  # a traced model (a residual env in training)
        inertia, damping, mass, gravity, length, theta_d = leaves
        cos = jnp.cos(theta_d)
    else:
        inertia, damping, mass, gravity, length = (float(v) for v in leaves[:5])
        cos = math.cos(float(theta_d))
    stiffness = mass * gravity * length * cos
    return PIDGains(kp=3 * pole**2 * inertia - stiffness, ki=pole**3 * inertia, kd=3 * pole * inertia - damping)


PID_POLE = 5.0  # rad/s: default triple pole (best discounted return of 2..14 rad/s on the paper task, 11 levels)


def pid(gains: PIDGains | None = None, model: ElbowParams = ElbowParams(), gravity_ff: bool = True,
        anti_windup: str = "clamp", tracking_time: float | None = None) -> Policy:
    """PID on ``e = θ - θ_d`` with optional gravity feed-forward and anti-windup.

    ``τ = τ_ff - kp·e - ki·z - kd·(θ̇ - θ̇_d)`` with ``z = ∫e dt`` (rad·s, the
    carry) and ``τ_ff = m g l sin θ_d`` from ``model`` when ``gravity_ff``.
    Anti-windup against the limit ``±params.torque_max``:

    - ``"clamp"`` (conditional integration): ``z`` is frozen while the output is
      saturated and integrating would push it further into saturation;
    - ``"back_calculation"``: ``ż = e - (τ_sat - τ)/(ki·T_t)`` with tracking time
      ``T_t`` (s; default ``sqrt(kd/ki)``, the geometric mean of T_i and T_d);
    - ``"none"``: plain integration.

    ``gains`` default to :func:`pid_gains` (triple pole at :data:`PID_POLE`) at
    the default target π/4 for ``model``.
    """
    if anti_windup not in ANTI_WINDUP:
        raise ValueError(f"anti_windup must be one of {ANTI_WINDUP}, got {anti_windup!r}")
    gains = pid_gains(PID_POLE, math.pi / 4, model) if gains is None else gains  # traced gains: not back_calculation
    kp, ki, kd = gains
    t_track = None
    if anti_windup == "back_calculation":  # the only mode that needs it (and concrete gains)
        t_track = (kd / ki) ** 0.5 if tracking_time is None and ki > 0 and kd > 0 else (tracking_time or 1.0)

    def init(params):
        return jnp.zeros((), jnp.result_type(float))

    def act(z, obs, state, params):
        x = measured_x(state)
        theta, theta_dot = x[0], x[1]
        theta_d, theta_d_dot, _ = _reference(state, params)
        e, e_dot = theta - theta_d, theta_dot - theta_d_dot
        ff = dynamics.gravity_torque(theta_d, model) if gravity_ff else 0.0
        tau = ff - kp * e - ki * z - kd * e_dot
        limit = params.torque_max
        tau_sat = jnp.clip(tau, -limit, limit)
        dt = params.dt
        if anti_windup == "clamp":
            pushes = ((tau > limit) & (e < 0)) | ((tau < -limit) & (e > 0))  # -ki·e raises |τ|
            z_next = jnp.where(pushes, z, z + e * dt)
        elif anti_windup == "back_calculation" and ki > 0:
            z_next = z + dt * (e - (tau_sat - tau) / (ki * t_track))
        else:
            z_next = z + e * dt
        return tau_sat, z_next

    return Policy(init=init, act=act)


# --------------------------------------------------------------------------- computed torque

CT_OMEGA = 8.0  # rad/s: default bandwidth (best discounted return of 3..30 rad/s on the paper task, 11 levels)


def computed_torque(omega: float = CT_OMEGA, zeta: float = 1.0, model: ElbowParams = ElbowParams()) -> Policy:
    """Feedback linearization: ``τ = ID_model(θ, θ̇, θ̈_d - kd ė - kp e)``.

    ``ID_model`` is :func:`elbow_jax.dynamics.inverse_dynamics` with ``model``;
    ``kp = ω²`` and ``kd = 2 ζ ω`` (ω in rad/s) place the error dynamics
    ``ë + kd ė + kp e = 0`` when the model is exact and the torque does not
    saturate. Uses the reference's θ_d, θ̇_d and θ̈_d.
    """
    kp, kd = omega**2, 2.0 * zeta * omega

    def act(obs, state, params):
        x = measured_x(state)
        theta, theta_dot = x[0], x[1]
        theta_d, theta_d_dot, theta_d_ddot = _reference(state, params)
        accel = theta_d_ddot - kd * (theta_dot - theta_d_dot) - kp * (theta - theta_d)
        return dynamics.inverse_dynamics(theta, theta_dot, accel, model)

    return Policy(init=lambda params: (), act=lambda carry, obs, state, params: (act(obs, state, params), carry))


# --------------------------------------------------------------------------- LQR

def dare(a, b, q, r, s=None, n_iter: int = 40):
    """Stabilizing solution ``P`` of the discrete algebraic Riccati equation, in JAX.

    ``P = AᵀPA - (AᵀPB + S)(R + BᵀPB)⁻¹(BᵀPA + Sᵀ) + Q`` (scipy's
    ``solve_discrete_are`` convention, ``S`` the state-input cross weight). The
    cross term is removed (``A ← A - B R⁻¹ Sᵀ``, ``Q ← Q - S R⁻¹ Sᵀ``) and the
    structure-preserving doubling algorithm runs ``n_iter`` (static) doublings;
    it converges quadratically, so 40 covers any stabilizable, detectable case
    whose closed-loop spectral radius is below 1 - 1e-9.
    """
    a, b, q, r = (jnp.asarray(m) for m in (a, b, q, r))
    r_inv = jnp.linalg.inv(r)
    if s is not None:
        s = jnp.asarray(s)
        a = a - b @ r_inv @ s.T
        q = q - s @ r_inv @ s.T
    eye = jnp.eye(a.shape[0], dtype=a.dtype)

    def body(_, carry):
        a_k, g_k, h_k = carry
        w = eye + g_k @ h_k
        w_inv_a = jnp.linalg.solve(w, a_k)
        w_inv_g = jnp.linalg.solve(w, g_k)
        a_n = a_k @ w_inv_a
        g_n = g_k + a_k @ w_inv_g @ a_k.T
        h_n = h_k + a_k.T @ h_k @ w_inv_a
        return a_n, 0.5 * (g_n + g_n.T), 0.5 * (h_n + h_n.T)

    _, _, p = jax.lax.fori_loop(0, n_iter, body, (a, b @ r_inv @ b.T, q))
    return p


class LQRDesign(NamedTuple):
    """The discounted LQR problem about the target and its solution.

    ``x_target = [θ*, 0]`` (rad, rad/s), ``tau_target = m g l sin θ*`` (N·m);
    ``a, b`` the Jacobians of ``dynamics.step`` there; the MDP cost
    ``α e'² + β τ²`` of the deviations ``δx, δτ`` is ``δxᵀQδx + 2δxᵀNδτ + R δτ²``
    (``e' = C(A δx + B δτ)`` is the error after the step, ``C = [1, 0]``; the
    torque penalty is taken on ``δτ``); ``p`` the discounted Riccati solution and
    ``k`` the gain of ``δτ = -K δx``.
    """

    x_target: jax.Array
    tau_target: jax.Array
    a: jax.Array
    b: jax.Array
    q: jax.Array
    r: jax.Array
    n: jax.Array
    p: jax.Array
    k: jax.Array


def lqr_design(params: EnvParams, gamma: float = 0.99, model: ElbowParams | None = None,
               theta_target: float | None = None) -> LQRDesign:
    """Linearize ``dynamics.step`` with :func:`jax.jacobian` at the target and solve the discounted LQR.

    ``model`` (default ``params.physics``) is the controller's arm;
    ``theta_target`` (rad) defaults to the reference at the end of the episode.
    Discounting enters as ``√γ A, √γ B`` in the Riccati equation; the gain is
    ``K = (R + γ BᵀPB)⁻¹(γ BᵀPA + Nᵀ)``.
    """
    model = params.physics if model is None else model
    if theta_target is None:
        theta_target = params.reference(params.max_steps_in_episode * params.dt)[0]
    theta_target = jnp.asarray(theta_target, jnp.result_type(float))
    x_t = jnp.stack([theta_target, jnp.zeros_like(theta_target)])
    tau_t = dynamics.gravity_torque(theta_target, model)

    def f(x, tau):
        return dynamics.step(x, tau, model, params.dt, params.integrator)

    a = jax.jacobian(f, argnums=0)(x_t, tau_t)
    b = jax.jacobian(f, argnums=1)(x_t, tau_t)[:, None]
    c = jnp.array([[1.0, 0.0]], a.dtype)
    ca, cb = c @ a, c @ b
    q = params.alpha * ca.T @ ca
    n = params.alpha * ca.T @ cb
    r = params.alpha * cb.T @ cb + params.beta
    sg = jnp.sqrt(gamma)
    p = dare(sg * a, sg * b, q, r, n)
    k = jnp.linalg.solve(r + gamma * b.T @ p @ b, gamma * b.T @ p @ a + n.T)
    return LQRDesign(x_t, tau_t, a, b, q, r, n, p, k)


def lqr(params: EnvParams, gamma: float = 0.99, model: ElbowParams | None = None,
        theta_target: float | None = None) -> Policy:
    """Discounted LQR about the target plus gravity compensation (see :func:`lqr_design`).

    ``τ = τ_ff - K [θ - θ_d, θ̇ - θ̇_d]`` with the feed-forward
    ``τ_ff = ID_model(θ_d, θ̇_d, θ̈_d)``, which is the gravity-compensating
    ``m g l sin θ*`` for a constant target; a time-varying reference keeps the
    gain of the target's linearization.
    """
    design = lqr_design(params, gamma, model, theta_target)
    model = params.physics if model is None else model
    k = design.k[0]

    def act(obs, state, p):
        theta_d, theta_d_dot, theta_d_ddot = _reference(state, p)
        ff = dynamics.inverse_dynamics(theta_d, theta_d_dot, theta_d_ddot, model)
        dx = measured_x(state) - jnp.stack([theta_d, theta_d_dot])
        return ff - k @ dx

    return Policy(init=lambda p: (), act=lambda carry, obs, state, p: (act(obs, state, p), carry))
