"""Baselines for the human-exoskeleton env (:mod:`elbow_jax.env.human_exo`): impedance control about the
reference, error-based assist-as-needed with a forgetting factor, and PID, and their tuning by gradient
through the differentiable patient on the training distribution.

Each reads only what the device measures, the observation ``[φ, φ̇, e, ė, θ̈_d, τ_int]`` (e = φ − θ_d), and
is an :class:`~elbow_jax.env.evaluate.Policy` (``act(carry, obs, state, params) -> (τ N·m, carry)``):

- :func:`impedance`: τ = −K e − B ė, the rehabilitation standard (a virtual spring-damper to the reference).
- :func:`impedance_cuff`: the same law about the forearm's angle as the device infers it through its own cuff,
  θ̂ = φ − τ_int / k_cuff (the cuff's stiffness is the device's hardware; τ_int its sensor): τ = −K ê − B ė with
  ê = e − τ_int / k_cuff. Not in :data:`LAWS` (the defaults' rows); :data:`SENSED_LAWS`.
- :func:`pid`: τ = −K_p e − K_i ∫e dt − K_d ė.
- :func:`assist_as_needed`: the error-based update law of Emken, Benitez and Reinkensmeyer (2007, J.
  NeuroEng. Rehabil. 4:8; the controller of Emken, Bobrow and Reinkensmeyer, ICORR 2005, "designing a
  controller that assists only as needed"),
  F_{i+1} = f F_i − g e_i with forgetting factor f < 1 and gain g (their i counts steps of a repeated
  movement); here i counts control steps within a movement, so the learned feedforward F decays by f each step
  whenever the patient keeps the error small and grows with the error otherwise; a weak impedance K_w, B_w
  keeps it stable: τ = F − K_w e − B_w ė. With f = 1 and K_w = 0 it is an integral controller; f < 1 is
  what makes it assist only as needed.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import optax
from flax import struct

import elbow_jax.env.evaluate as evaluate
import elbow_jax.muscles.elbow as me
from elbow_jax.env.human_exo import HumanExoEnv, HumanExoParams

LAWS = ("impedance", "pid", "aan")
SENSED_LAWS = ("impedance_cuff",)
CALIBRATED_LAWS = ("impedance_support",)  # read the patient's calibration (its body and tone) from the env state


@struct.dataclass
class ImpedanceGains:
    """K (N·m/rad), B (N·m·s/rad)."""

    stiffness_nm_rad: jax.Array = 30.0
    damping_nms_rad: jax.Array = 2.0


@struct.dataclass
class SupportGains:
    """K (N·m/rad), B (N·m·s/rad), and the fraction of the patient's own holding torque given as support."""

    stiffness_nm_rad: jax.Array = 30.0
    damping_nms_rad: jax.Array = 2.0
    support: jax.Array = 0.9


@struct.dataclass
class PIDGains:
    """K_p (N·m/rad), K_i (N·m/(rad·s)), K_d (N·m·s/rad)."""

    kp_nm_rad: jax.Array = 30.0
    ki_nm_rad_s: jax.Array = 20.0
    kd_nms_rad: jax.Array = 2.0


@struct.dataclass
class AANGains:
    """forgetting f (per control step, in (0, 1]), gain g (N·m/rad per step), weak K_w (N·m/rad), B_w (N·m·s/rad)."""

    forgetting: jax.Array = 0.98
    gain_nm_rad: jax.Array = 2.0
    stiffness_nm_rad: jax.Array = 10.0
    damping_nms_rad: jax.Array = 1.0


def impedance(gains: ImpedanceGains = ImpedanceGains()) -> evaluate.Policy:
    """Impedance control about the reference: τ = −K e − B ė."""
    return evaluate.stateless(lambda obs, state, params: -gains.stiffness_nm_rad * obs[2] - gains.damping_nms_rad * obs[3])


def impedance_cuff(gains: ImpedanceGains = ImpedanceGains()) -> evaluate.Policy:
    """Impedance about the reference on the cuff-inferred forearm angle: τ = −K (e − τ_int / k_cuff) − B ė."""
    return evaluate.stateless(lambda obs, state, params: -gains.stiffness_nm_rad * (
        obs[2] - obs[5] / params.cuff_stiffness_nm_rad) - gains.damping_nms_rad * obs[3])


def holding_torque(theta, body, person):
    """The patient's own static holding torque (N·m) at θ (rad): gravity less its muscles' torque at rest at its
    tone, for the one patient ``(body, person)`` of an episode (what a clinic calibrates: weight and height give
    m g l, a relaxed static hold the tone)."""
    b = body.body
    n = jnp.shape(body.muscles.max_isometric_force_n)[-1]
    return (b.mass * b.gravity * b.length * jnp.sin(theta + body.gravity_offset_rad)
            - me.muscle_torque(theta, 0.0, jnp.full((n,), person.tone), body))


def impedance_support(gains: SupportGains = SupportGains()) -> evaluate.Policy:
    """Impedance plus a fraction of the patient's own holding torque at the device's angle:
    τ = −K e − B ė + s h(φ). It reads the episode's patient from the env state (a per-patient calibration, the
    same information as the learner's ``patient.py --patient-ff 1``), so it is not in :data:`LAWS`."""
    return evaluate.stateless(lambda obs, state, params: -gains.stiffness_nm_rad * obs[2] - gains.damping_nms_rad
                              * obs[3] + gains.support * holding_torque(state.device[0], state.body, state.person))


def pid(gains: PIDGains = PIDGains()) -> evaluate.Policy:
    """PID on the device's error; the carry is ∫e dt (rad·s), integrated before the command."""

    def act(integral, obs, state, params):
        integral = integral + obs[2] * params.dt
        tau = -gains.kp_nm_rad * obs[2] - gains.ki_nm_rad_s * integral - gains.kd_nms_rad * obs[3]
        return tau, integral

    return evaluate.Policy(init=lambda params: jnp.zeros(()), act=act)


def assist_as_needed(gains: AANGains = AANGains()) -> evaluate.Policy:
    """Emken et al. (2007)'s error-based assist-as-needed with forgetting (module docstring); the carry is F
    (N·m), clipped to ±torque_max so that it cannot wind up."""

    def act(feedforward, obs, state, params):
        feedforward = jnp.clip(gains.forgetting * feedforward - gains.gain_nm_rad * obs[2],
                               -params.torque_max, params.torque_max)
        tau = feedforward - gains.stiffness_nm_rad * obs[2] - gains.damping_nms_rad * obs[3]
        return tau, feedforward

    return evaluate.Policy(init=lambda params: jnp.zeros(()), act=act)


BUILDERS = {"impedance": (impedance, ImpedanceGains), "pid": (pid, PIDGains), "aan": (assist_as_needed, AANGains),
            "impedance_cuff": (impedance_cuff, ImpedanceGains), "impedance_support": (impedance_support, SupportGains)}


def make(law: str, gains=None) -> evaluate.Policy:
    """The policy of ``law`` (one of :data:`LAWS`, :data:`SENSED_LAWS`, :data:`CALIBRATED_LAWS`) with ``gains`` (default: the law's defaults)."""
    if law not in BUILDERS:
        raise ValueError(f"law must be one of {LAWS + SENSED_LAWS + CALIBRATED_LAWS}, got {law!r}")
    build, cls = BUILDERS[law]
    return build(cls() if gains is None else gains)


def episode(env: HumanExoEnv, policy: evaluate.Policy, params: HumanExoParams, key, n_steps: int | None = None):
    """One episode from ``env.reset(key)`` without auto-reset: ``(rewards (T,), infos)``, each info (T, ...)."""
    n_steps = params.max_steps_in_episode if n_steps is None else n_steps
    k_reset, k_steps = jax.random.split(key)
    obs, state = env.reset(k_reset, params)

    def body(carry, k):
        obs, state, c = carry
        tau, c = policy.act(c, obs, state, params)
        obs, state, reward, _, info = env.step_torque(k, state, tau, params)
        return (obs, state, c), (reward, info)

    _, (rewards, infos) = jax.lax.scan(body, (obs, state, policy.init(params)), jax.random.split(k_steps, n_steps))
    return rewards, infos


def mean_cost(env: HumanExoEnv, make_policy: Callable, gains, params: HumanExoParams, keys, n_steps: int):
    """The mean over ``keys`` of −Σ reward of ``make_policy(gains)``: what :func:`tune` minimizes."""
    rewards, _ = jax.vmap(lambda k: episode(env, make_policy(gains), params, k, n_steps))(keys)
    return -jnp.mean(jnp.sum(rewards, axis=1))


def tune(law: str, params: HumanExoParams, key, iterations: int = 50, n_episodes: int = 16, lr: float = 0.05,
         env: HumanExoEnv | None = None, n_steps: int | None = None):
    """``(gains, costs)``: the gains of ``law`` tuned by Adam on log-gains through the differentiable patient,
    each iteration on ``n_episodes`` fresh episodes of the training distribution ``params`` (the reward
    option of ``params`` is the objective); ``costs`` (iterations,) the batch costs."""
    env = HumanExoEnv(continuous=True) if env is None else env
    build, cls = BUILDERS[law] if law in BUILDERS else (None, None)
    if build is None:
        raise ValueError(f"law must be one of {LAWS + SENSED_LAWS + CALIBRATED_LAWS}, got {law!r}")
    n_steps = params.max_steps_in_episode if n_steps is None else n_steps
    log0 = jax.tree.map(lambda v: jnp.log(jnp.asarray(v, jnp.float32)), cls())
    opt = optax.adam(lr)

    def cost(log_gains, keys):
        gains = jax.tree.map(jnp.exp, log_gains)
        if law == "aan":
            gains = gains.replace(forgetting=jnp.minimum(gains.forgetting, 1.0))
        return mean_cost(env, build, gains, params, keys, n_steps)

    def step(carry, k):
        log_gains, opt_state = carry
        value, grad = jax.value_and_grad(cost)(log_gains, jax.random.split(k, n_episodes))
        grad = jax.tree.map(lambda g: jnp.where(jnp.isfinite(g), g, 0.0), grad)
        updates, opt_state = opt.update(grad, opt_state)
        return (optax.apply_updates(log_gains, updates), opt_state), value

    (log_gains, _), costs = jax.lax.scan(step, (log0, opt.init(log0)), jax.random.split(key, iterations))
    gains = jax.tree.map(jnp.exp, log_gains)
    if law == "aan":
        gains = gains.replace(forgetting=jnp.minimum(gains.forgetting, 1.0))
    return gains, costs


__all__ = ["LAWS", "SENSED_LAWS", "CALIBRATED_LAWS", "ImpedanceGains", "SupportGains", "PIDGains", "AANGains",
           "holding_torque", "impedance", "impedance_cuff", "impedance_support", "pid",
           "assist_as_needed", "make", "episode", "mean_cost", "tune"]
