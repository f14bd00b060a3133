"""System identification: a patient's I, b, m·l (and a torque bias) from a recording.

The model is the one of :mod:`elbow_jax.dynamics`, ``I θ̈ + b θ̇ + m g l sin θ = τ + τ_bias``;
``m`` and ``l`` enter only as the product ``m·l`` (``g`` is known), so the fit
returns ``m·l`` and reports it as ``mass = m·l / l_init`` with ``init.length`` kept.

Method (multiple shooting): the recording is cut into windows of ``window``
samples; each window is simulated with :func:`dynamics.rollout` from its own
free initial state (a shooting node, started at the measured angle and a
smoothed finite-difference velocity) and compared with the measured angles.
Parameters are optimised in log space (so they stay positive) jointly with the
nodes by optax L-BFGS (one jitted call per stage), minimising the squared angle
residuals plus ``continuity[i]`` times the squared gaps between each window's
end and the next node. Stage 1 (weight 0) fits short windows independently: a
nearly quadratic loss, so it converges from guesses 50 % off. The later stages
(1e2, 1e4) join the windows into one trajectory, which carries the information
of the whole record (free 20-sample windows alone leave ~20x larger standard
errors). Standard errors come from the Gauss-Newton approximation of the
Hessian of the joined problem, i.e. one rollout over the record from the first node:
``cov = σ̂² (JᵀJ)⁻¹`` over (I, b, m·l, [bias], θ0, θ̇0), ``σ̂² = RSS / (N - P)``.

Sample convention: ``theta[k]`` is measured at ``t_k = k·dt`` (shape ``(T + 1,)``);
``tau[k]`` (N·m) is held over ``[t_k, t_{k+1})`` (shape ``(T,)``), as in the env.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

import elbow_jax.dynamics as dynamics
from elbow_jax.dynamics import ElbowParams
from elbow_jax.controllers.optim import lbfgs_minimize

NAMES = ("inertia", "damping", "mass_length", "bias")


class Recording(NamedTuple):
    """A synthetic recording: measured ``theta`` (rad, ``(T+1,)``), applied ``tau`` (N·m, ``(T,)``),
    sample period ``dt`` (s) and the noise-free states ``x_true`` (``(T+1, 2)``)."""

    theta: jax.Array
    tau: jax.Array
    dt: float
    x_true: jax.Array


@struct.dataclass
class FitResult:
    """The identified patient.

    Attributes:
      params: :class:`ElbowParams` with the fitted I and b, ``mass = m·l / init.length``
        and ``init``'s length and gravity.
      estimate: dict of ``inertia`` (kg·m²), ``damping`` (N·m·s/rad), ``mass_length`` (kg·m)
        and ``bias`` (N·m; 0 when not fitted).
      stderr: the same keys, one standard error each (Gauss-Newton; 0 for an unfitted bias).
      covariance: ``(4, 4)`` covariance of ``(I, b, m·l, bias)``.
      sigma: residual standard deviation of the angle, rad.
      nodes: ``(n_windows, 2)`` fitted initial state of each window.
      loss_history: the loss before each L-BFGS step, all stages in order: mean squared angle
        residual plus the weighted continuity gaps, rad².
    """

    params: ElbowParams
    estimate: dict
    stderr: dict
    covariance: jax.Array
    sigma: jax.Array
    nodes: jax.Array
    loss_history: jax.Array


def random_steps(key, n_steps: int, hold_steps: int = 25, torque_max: float = 5.0):
    """Piecewise-constant torque (N·m): a uniform level in ±torque_max every ``hold_steps`` samples."""
    n_levels = -(-n_steps // hold_steps)
    levels = jax.random.uniform(key, (n_levels,), minval=-torque_max, maxval=torque_max)
    return jnp.repeat(levels, hold_steps)[:n_steps]


def multisine(key, n_steps: int, dt: float, torque_max: float = 5.0, f_min_hz: float = 0.1,
              f_max_hz: float = 3.0, n_freqs: int = 12):
    """Sum of ``n_freqs`` log-spaced sines with random phases, scaled to a peak of ``torque_max`` N·m."""
    t = jnp.arange(n_steps) * dt
    freqs = jnp.geomspace(f_min_hz, f_max_hz, n_freqs)
    phases = jax.random.uniform(key, (n_freqs,), maxval=2 * jnp.pi)
    u = jnp.sum(jnp.sin(2 * jnp.pi * freqs[:, None] * t[None] + phases[:, None]), axis=0)
    return torque_max * u / jnp.max(jnp.abs(u))


def simulate_recording(key, params: ElbowParams, taus, dt: float, noise_deg: float = 0.5,
                       x0=(0.0, 0.0), bias: float = 0.0, substeps: int = 4,
                       integrator: str = "rk4") -> Recording:
    """Simulate ``taus`` (N·m, ``(T,)``) on ``params`` and add Gaussian angle noise of ``noise_deg`` degrees.

    The true trajectory is integrated with ``substeps`` RK4 steps per sample (so
    the fit, which uses one step per sample, is not the simulator); ``bias``
    (N·m) is an unmeasured torque added to every sample.
    """
    taus = jnp.asarray(taus)
    fine = jnp.repeat(taus + bias, substeps)
    x_fine = dynamics.rollout(jnp.asarray(x0, taus.dtype), fine, params, dt / substeps, integrator)
    x_true = x_fine[::substeps]
    noise = jnp.deg2rad(noise_deg) * jax.random.normal(key, x_true.shape[:1], x_true.dtype)
    return Recording(theta=x_true[:, 0] + noise, tau=taus, dt=dt, x_true=x_true)


def smoothed_velocity(theta, dt: float, half_width: int = 5):
    """θ̇ (rad/s) by a centred local linear fit over ``2·half_width + 1`` samples (odd reflection at the ends)."""
    theta = jnp.asarray(theta)
    i = jnp.arange(-half_width, half_width + 1, dtype=theta.dtype)
    kernel = i / (dt * jnp.sum(i**2))
    padded = jnp.pad(theta, half_width, mode="reflect", reflect_type="odd")
    return jnp.convolve(padded, kernel[::-1], mode="valid")


def _physical(z) -> jax.Array:
    """``(I, b, m·l, bias)`` from the free variables."""
    return jnp.concatenate([jnp.exp(z["log_params"]), z["bias"][None]])


def _model(vec, g) -> ElbowParams:
    """Model with ``m·l`` in ``mass`` and unit ``length``; ``vec = (I, b, m·l, ...)``."""
    return ElbowParams(inertia=vec[0], damping=vec[1], mass=vec[2], length=1.0, gravity=g)


def _shooting_residuals(z, theta_w, tau_w, dt, g, integrator):
    """Angle residuals (rad) of every window ``(n_w, W)`` and continuity gaps ``(n_w - 1, 2)``.

    The gap of window j is its simulated state one sample past its end minus
    node j + 1, with the velocity gap scaled by the window duration to rad.
    """
    vec = _physical(z)
    p = _model(vec, g)
    sim = jax.vmap(lambda x0, taus: dynamics.rollout(x0, taus + vec[3], p, dt, integrator))
    xs = sim(z["nodes"], tau_w)
    gaps = xs[:-1, -1] - z["nodes"][1:]
    gaps = gaps * jnp.stack([1.0, dt * theta_w.shape[1]])
    return xs[:, :-1, 0] - theta_w, gaps


@partial(jax.jit, static_argnames=("n_iter", "integrator", "fit_bias"))
def _minimize(z, continuity, theta_w, tau_w, dt, g, n_iter: int, integrator: str, fit_bias: bool):
    """L-BFGS on the mean squared residual plus ``continuity`` x the squared gaps (normalised)."""
    bias = z.pop("bias")
    scale = jnp.mean(theta_w**2) + 1e-12

    def loss(v):
        full = {**v, "bias": v["bias"] if fit_bias else bias}
        r, gaps = _shooting_residuals(full, theta_w, tau_w, dt, g, integrator)
        return (jnp.sum(r**2) + continuity * jnp.sum(gaps**2)) / (r.size * scale)

    v0 = {**z, "bias": bias} if fit_bias else z
    v, history = lbfgs_minimize(loss, v0, n_iter)
    return {**v, "bias": v["bias"] if fit_bias else bias}, history * scale


@partial(jax.jit, static_argnames=("integrator", "fit_bias"))
def _single_shooting_covariance(vec, x0, theta, tau, dt, g, integrator: str, fit_bias: bool):
    """Gauss-Newton covariance of ``(I, b, m·l, bias)`` and σ̂ (rad) for one rollout over the whole record."""
    n_free = 4 if fit_bias else 3

    def resid(w):
        full = jnp.concatenate([w[:n_free], vec[n_free:4]])
        xs = dynamics.rollout(w[n_free:], tau + full[3], _model(full, g), dt, integrator)
        return xs[:, 0] - theta

    w = jnp.concatenate([vec[:n_free], x0])
    r = resid(w)
    jac = jax.jacfwd(resid)(w)
    sigma2 = jnp.sum(r**2) / (r.size - w.size)
    cov_w = sigma2 * jnp.linalg.inv(jac.T @ jac)
    cov = jnp.zeros((4, 4), vec.dtype).at[:n_free, :n_free].set(cov_w[:n_free, :n_free])
    return cov, jnp.sqrt(sigma2)


def fit(dt: float, theta_measured, tau, init: ElbowParams = ElbowParams(), *, init_bias: float = 0.0,
        fit_bias: bool = False, window: int = 20, n_iter: int = 100,
        continuity: tuple[float, ...] = (0.0, 1e2, 1e4), integrator: str = "rk4") -> FitResult:
    """Fit I, b, m·l (and a torque bias if ``fit_bias``) to a recording; see the module docstring.

    Args:
      dt: sample period, s.
      theta_measured: measured angles, rad, shape ``(T + 1,)``.
      tau: applied torques, N·m, shape ``(T,)``.
      init: the initial guess (``m·l = init.mass · init.length``); ``init.gravity`` is taken as known.
      init_bias: initial (or, without ``fit_bias``, fixed) torque bias, N·m.
      window: samples per shooting window (static); 10-25 keeps the loss nearly quadratic.
      n_iter: L-BFGS iterations per stage (static).
      continuity: weights of the continuity gaps, one L-BFGS stage each: 0 lets every
        window start freely (robust from a poor guess), large values join the windows
        into one trajectory (the full information of the record).
    """
    theta = jnp.asarray(theta_measured)
    tau = jnp.asarray(tau, theta.dtype)
    if theta.ndim != 1 or tau.shape != (theta.shape[0] - 1,):
        raise ValueError(f"need theta of shape (T+1,) and tau of shape (T,), got {theta.shape} and {tau.shape}")
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be positive, got {dt!r}")
    n_w = (theta.shape[0] - 1) // window
    if window < 2 or n_w < 2:
        raise ValueError(f"window must be >= 2 and fit at least twice in T={theta.shape[0] - 1}, got {window}")
    init.validate()
    dtype = theta.dtype
    dt_arr, g = jnp.asarray(dt, dtype), jnp.asarray(init.gravity, dtype)
    used = n_w * window
    theta_w = theta[:used].reshape(n_w, window)
    tau_w = tau[:used].reshape(n_w, window)
    omega = smoothed_velocity(theta, dt)[:used].reshape(n_w, window)
    z = {
        "log_params": jnp.log(jnp.asarray([init.inertia, init.damping, init.mass * init.length], dtype)),
        "bias": jnp.asarray(init_bias, dtype),
        "nodes": jnp.stack([theta_w[:, 0], omega[:, 0]], axis=-1),
    }
    histories = []
    for weight in continuity:
        z, history = _minimize(z, jnp.asarray(weight, dtype), theta_w, tau_w, dt_arr, g, n_iter,
                               integrator, fit_bias)
        histories.append(history)
    est = _physical(z)
    cov, sigma = _single_shooting_covariance(est, z["nodes"][0], theta[:used], tau[:used - 1], dt_arr, g,
                                             integrator, fit_bias)
    se = jnp.sqrt(jnp.clip(jnp.diag(cov), 0.0))
    params = ElbowParams(inertia=est[0], damping=est[1], mass=est[2] / init.length,
                         length=init.length, gravity=init.gravity)
    return FitResult(params=params, estimate=dict(zip(NAMES, est)), stderr=dict(zip(NAMES, se)),
                     covariance=cov, sigma=sigma, nodes=z["nodes"], loss_history=jnp.concatenate(histories))
