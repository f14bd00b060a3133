"""The tracking error and the observation of an elbow env state: what a policy sees.

``paper``: ``[θ, θ̇, e]``; ``rates`` adds ``[ė, θ̇_d, θ̈_d]``; ``preview`` adds ``θ - θ_d(t + j·preview_dt_s)``
for j = 1..preview_steps; then the pending torques of a control delay; then ``∫e dt / integral_max_rad_s``
when that option is on (:mod:`elbow_jax.env.augment`). With realism the observed θ and θ̇ are the sensor's,
``EnvState.measured`` (noise, :mod:`elbow_jax.env.realism`; encoder and velocity estimate, :mod:`elbow_jax.env.exo`),
the very values the classical controllers read; the reward charges the true error. ``params`` is an
:class:`~elbow_jax.env.elbow.EnvParams` and ``state`` an :class:`~elbow_jax.env.elbow.EnvState` (not imported:
:mod:`elbow_jax.env.elbow` imports this module).
"""

from __future__ import annotations

import jax.numpy as jnp

import elbow_jax.env.augment as augment
import elbow_jax.env.realism as realism
import elbow_jax.env.tasks as tasks
from elbow_jax.env.hashing import hash_uniforms


def tracking_error(x, time, params):
    """``e = θ - θ_d(time·dt)`` in rad."""
    theta_d, _ = params.reference(time * params.dt)
    return x[..., 0] - theta_d


def reference_of(state, params):
    """The reference the episode of ``state`` tracks: its drawn task, else ``params.reference``."""
    if state.task is None:
        return params.reference
    if params.task is not None and params.task.recorded is not None:
        return state.task.replace(recorded=params.task.recorded)
    return state.task


def state_error(state, params):
    """True tracking error ``θ - θ_d`` (rad) of ``state`` against its episode's reference."""
    if state.task is None:
        return tracking_error(state.x, state.time, params)
    return state.x[0] - reference_terms(reference_of(state, params), state.time * params.dt)[0]


def measured_error(state, params):
    """Tracking error of the measured angle, ``θ_measured - θ_d`` (rad); the true error without a sensor."""
    if state.measured is None:
        return state_error(state, params)
    theta_d = reference_terms(reference_of(state, params), state.time * params.dt)[0]
    return state.measured.theta_rad - theta_d


def reference_terms(reference, t):
    """``(θ_d, θ̇_d, θ̈_d)`` of any reference at time ``t`` (s)."""
    if isinstance(reference, tasks.Task):
        return reference.evaluate(t)
    theta_d, theta_d_dot = reference(t)
    return theta_d, theta_d_dot, reference.acceleration(t)


def observation(x, time, params):
    """``[θ, θ̇, e]`` as a float array of shape ``(3,)``."""
    return jnp.stack([x[0], x[1], tracking_error(x, time, params)])


def observe(env, key, state, params, error=None):
    """The observation of ``state`` for ``env``'s options (shape ``env.obs_shape``); ``error`` (rad) if already
    known. θ and θ̇ are ``state.measured`` when it is set; otherwise ``key`` (may be None: no sensor noise) draws
    the noise. See the module docstring."""
    x = state.x
    noise = params.realism is not None and key is not None and state.measured is None
    if env.obs == "paper" and not noise and state.measured is None and state.actuator is None and state.aux is None:
        e = state_error(state, params) if error is None else error
        return jnp.stack([x[0], x[1], e])
    t = state.time * params.dt
    ref = reference_of(state, params)
    theta_d, theta_d_dot, theta_d_ddot = reference_terms(ref, t)
    if state.measured is not None:
        theta, theta_dot = state.measured.theta_rad, state.measured.theta_dot_rad_s
    else:
        theta, theta_dot = realism.noisy(x[0], x[1], hash_uniforms(key, 2, salt=4) if noise else None, params.realism)
    parts = [theta, theta_dot, theta - theta_d]
    if env.obs == "rates":
        parts += [theta_dot - theta_d_dot, theta_d_dot, theta_d_ddot]
    elif env.obs == "preview":
        for j in range(1, env.preview_steps + 1):
            parts.append(theta - reference_terms(ref, t + j * env.preview_dt_s)[0])
    if state.actuator is not None and state.actuator.pending is not None:
        parts += [state.actuator.pending[i] for i in range(env.delay_steps)]
    parts += augment.observation(env, state.aux)
    return jnp.stack([jnp.asarray(v, x.dtype) for v in parts])
