"""The human-exoskeleton env: a device link driving a muscle-driven patient through a cuff (issue 21, item 4).

gymnax 1.x interface as :class:`~elbow_jax.env.elbow.ElbowEnv` (pure ``reset_env``/``step_env``, params
and state flax dataclasses, ``step`` with auto-reset). The patient is the six-muscle arm26 elbow
(:mod:`elbow_jax.muscles`) scaled to a Winter subject and given a nervous system
(:mod:`elbow_jax.muscles.person`: spasticity graded on the Ashworth scale, tone, weakness, volitional intent),
all drawn per episode from :class:`PatientDistribution`; the therapy target θ_d(t) is drawn from a
:class:`~elbow_jax.env.tasks.TaskDistribution` (minimum-jerk reaches by default).

Coupling (``HumanExoEnv(coupling=...)``, static):

- ``"cuff"`` (default, two bodies): the device link (angle φ, inertia ``device_inertia_kgm2``, damping
  ``device_damping_nms``) and the forearm (θ) are joined by a spring-damper, the interaction torque on the
  forearm τ_int = k (φ − θ) + c (φ̇ − θ̇); I_d φ̈ = τ − b_d φ̇ − τ_int; the forearm's joint equation takes
  τ_int where the rigid elbow takes the device torque.
- ``"rigid"``: φ = θ; one body of inertia I + I_d; τ_int = τ − b_d θ̇ − I_d θ̈.

The device sees what it can measure: ``[φ, φ̇, φ − θ_d, φ̇ − θ̇_d, θ̈_d, τ_int]`` (rad, rad/s, rad/s², N·m)
with Gaussian sensor noise of ``noise_*`` (per step, from the step's key; 0: ideal). The reward charges the
true forearm error e = θ − θ_d:
``−α e² − β τ² − γ τ_int² − α_band max(0, |e| − band)² − β_power max(0, τ φ̇) − γ_peak max(0, |τ_int| − τ_peak)²``
(the last a hinge on the cuff's torque above ``peak_threshold_nm``: a charge on its peaks, not its RMS; off by
default; presets in
:func:`reward_weights`: ``tracking``, ``interaction``, ``assist``; assist-as-needed keeps |e| inside the band
while doing as little positive work as possible). Every weight is traced: the options share one compile.

Time step: the muscles' activation dynamics need RK4 steps ≲ 5 ms (:mod:`elbow_jax.muscles.elbow`), so a
control period ``dt`` of 10 ms is integrated in ``n_substeps`` = 2 (static) with excitations and τ held.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

import elbow_jax.env.autoreset as autoreset
import elbow_jax.dynamics.anthropometry as anthropometry
import elbow_jax.dynamics.elbow as elbow_dynamics
import elbow_jax.env.tasks as tasks
import elbow_jax.muscles.elbow as me
import elbow_jax.muscles.person as pe
from elbow_jax.env.hashing import hash_uniforms
from elbow_jax.env.observations import reference_terms
import elbow_jax.env.spaces as own_spaces

COUPLINGS = ("cuff", "rigid")
REWARDS = ("tracking", "interaction", "assist")
OBS_DIM = 6
MAX_DELAY_STEPS = 16  # the person's buffer: delays up to 0.16 s at dt = 10 ms
N_UNIFORMS = 7


def reward_weights(name: str, band_rad: float = 0.05) -> dict:
    """The reward preset ``name`` (one of :data:`REWARDS`) as :class:`HumanExoParams` fields."""
    presets = {"tracking": dict(alpha=1.0, beta=1e-3, gamma_interaction=0.0, alpha_band=0.0, beta_power=0.0),
               "interaction": dict(alpha=1.0, beta=1e-3, gamma_interaction=0.05, alpha_band=0.0, beta_power=0.0),
               "assist": dict(alpha=0.0, beta=1e-3, gamma_interaction=0.0, alpha_band=100.0, beta_power=0.01)}
    if name not in presets:
        raise ValueError(f"reward must be one of {REWARDS}, got {name!r}")
    return {**presets[name], "band_rad": band_rad}


@struct.dataclass
class PatientDistribution:
    """Per-episode patients, each field uniform over its (low, high) range (traced): the Ashworth grade
    (0-3), strength (maximal force factor), intent gain (0 passive) and offset (rad, a conflicting goal),
    body mass (kg) and height (m) for Winter's forearm-hand."""

    mas_low: float = 0.0
    mas_high: float = 3.0
    strength_low: float = 0.5
    strength_high: float = 1.0
    intent_low: float = 0.0
    intent_high: float = 0.0
    intent_offset_low_rad: float = 0.0
    intent_offset_high_rad: float = 0.0
    body_mass_low_kg: float = anthropometry.BODY_MASS_RANGE_KG[0]
    body_mass_high_kg: float = anthropometry.BODY_MASS_RANGE_KG[1]
    height_low_m: float = anthropometry.HEIGHT_RANGE_M[0]
    height_high_m: float = anthropometry.HEIGHT_RANGE_M[1]

    def validate(self) -> "PatientDistribution":
        """Raise ``ValueError`` naming the first bad range; return self."""
        for name, lo_ok in (("mas", 0.0), ("strength", 0.0), ("intent", 0.0), ("intent_offset", None),
                            ("body_mass", 1e-9), ("height", 1e-9)):
            suffix = {"intent_offset": "_rad", "body_mass": "_kg", "height": "_m"}.get(name, "")
            lo, hi = (np.asarray(getattr(self, f"{name}_{end}{suffix}"), float) for end in ("low", "high"))
            if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) or np.any(lo > hi) or (
                    lo_ok is not None and np.any(lo < lo_ok)) or (name == "mas" and np.any(hi > 3)):
                raise ValueError(f"PatientDistribution.{name}_low{suffix}/_high{suffix} must be a finite range "
                                 f"low <= high{'' if lo_ok is None else f' from {lo_ok:g}'}"
                                 f"{' up to 3' if name == 'mas' else ''}, got ({lo}, {hi})")
        return self


def _reference_muscles():
    return me.prepare(me.arm26())


@struct.dataclass
class HumanExoParams:
    """Everything that defines one human-exoskeleton MDP; traced unless marked static.

    Attributes: dt (s); torque_max (N·m); n_actions (levels in use); alpha (1/rad²), beta (1/(N·m)²),
    gamma_interaction (1/(N·m)²), alpha_band (1/rad²), band_rad (rad), beta_power (1/W), gamma_peak (1/(N·m)²),
    peak_threshold_nm (N·m): reward weights;
    max_steps_in_episode; device_inertia_kgm2, device_damping_nms; cuff_stiffness_nm_rad,
    cuff_damping_nms_rad; noise_theta_rad, noise_theta_dot_rad_s, noise_torque_nm (sensor noise stds);
    task (:class:`~elbow_jax.env.tasks.TaskDistribution`); population (:class:`PatientDistribution`);
    muscles (the reference patient, arm26 on hinge paths); max_actions, n_substeps (static).
    """

    dt: float = 0.01
    torque_max: float = 10.0
    n_actions: int = 11
    alpha: float = 1.0
    beta: float = 1e-3
    gamma_interaction: float = 0.0
    alpha_band: float = 0.0
    band_rad: float = 0.05
    beta_power: float = 0.0
    gamma_peak: float = 0.0
    peak_threshold_nm: float = 0.0
    max_steps_in_episode: int = 200
    device_inertia_kgm2: float = 0.02
    device_damping_nms: float = 0.05
    cuff_stiffness_nm_rad: float = 150.0
    cuff_damping_nms_rad: float = 1.5
    noise_theta_rad: float = 0.0
    noise_theta_dot_rad_s: float = 0.0
    noise_torque_nm: float = 0.0
    task: Any = struct.field(default_factory=lambda: tasks.family(
        "reaches", range_low_rad=0.3, range_high_rad=1.8, accel_max_rad_s2=4.0, max_segments=4))
    population: Any = PatientDistribution()
    muscles: Any = struct.field(default_factory=_reference_muscles)
    max_actions: int = struct.field(pytree_node=False, default=11)
    n_substeps: int = struct.field(pytree_node=False, default=2)

    def validate(self) -> "HumanExoParams":
        """Raise ``ValueError`` naming the first invalid field; return self."""
        for name in ("dt", "torque_max", "max_steps_in_episode", "device_inertia_kgm2", "band_rad"):
            v = np.asarray(getattr(self, name), float)
            if not np.all(np.isfinite(v)) or np.any(v <= 0):
                raise ValueError(f"HumanExoParams.{name} must be positive, got {getattr(self, name)!r}")
        for name in ("alpha", "beta", "gamma_interaction", "alpha_band", "beta_power", "gamma_peak",
                     "peak_threshold_nm", "device_damping_nms",
                     "cuff_stiffness_nm_rad", "cuff_damping_nms_rad", "noise_theta_rad", "noise_theta_dot_rad_s",
                     "noise_torque_nm"):
            v = np.asarray(getattr(self, name), float)
            if not np.all(np.isfinite(v)) or np.any(v < 0):
                raise ValueError(f"HumanExoParams.{name} must be >= 0, got {getattr(self, name)!r}")
        n = np.asarray(self.n_actions)
        if np.any(n != np.round(n)) or np.any(n < 2) or np.any(n > self.max_actions):
            raise ValueError(f"HumanExoParams.n_actions must be an integer in [2, {self.max_actions}], got {n}")
        if not isinstance(self.n_substeps, int) or self.n_substeps < 1:
            raise ValueError(f"HumanExoParams.n_substeps must be an int >= 1, got {self.n_substeps!r}")
        self.task.validate()
        self.population.validate()
        return self


@struct.dataclass
class HumanExoState:
    """``limb`` ``[θ, θ̇, a_1..a_6]``; ``device`` ``[φ, φ̇]`` (rigid: the limb's); ``person_state`` (the
    reflex and intent buffer); the episode's ``body`` (scaled, weakened muscles), ``person`` and ``task``;
    ``interaction_nm`` (the last τ_int); ``time`` (steps)."""

    limb: jax.Array
    device: jax.Array
    person_state: pe.PersonState
    body: me.MuscleElbowParams
    person: pe.Person
    task: tasks.Task
    interaction_nm: jax.Array
    time: jax.Array


def draw_patient(u, dist: PatientDistribution, reference: me.MuscleElbowParams):
    """``(body, person)`` from :data:`N_UNIFORMS` uniforms: a Winter subject's segment with the arm26
    muscles scaled to it (:func:`elbow_jax.muscles.elbow.scale_to_segment`), weakened, and its nervous system."""
    lerp = lambda i, lo, hi: lo + u[i] * (hi - lo)  # noqa: E731
    mass_kg = lerp(0, dist.body_mass_low_kg, dist.body_mass_high_kg)
    height_m = lerp(1, dist.height_low_m, dist.height_high_m)
    segment = anthropometry.forearm_hand(mass_kg, height_m)
    rigid = anthropometry.elbow_patient(mass_kg, height_m)
    person = pe.from_mas(lerp(2, dist.mas_low, dist.mas_high), strength=lerp(3, dist.strength_low, dist.strength_high),
                         intent_gain=lerp(4, dist.intent_low, dist.intent_high),
                         intent_offset_rad=lerp(5, dist.intent_offset_low_rad, dist.intent_offset_high_rad))
    body = me.scale_to_segment(reference, rigid, segment.mass_kg, segment.com_m)
    return pe.body_of(body, person), person


def interaction_torque(limb, device, params: HumanExoParams):
    """τ_int (N·m) of the cuff on the forearm: k (φ − θ) + c (φ̇ − θ̇)."""
    return (params.cuff_stiffness_nm_rad * (device[..., 0] - limb[..., 0])
            + params.cuff_damping_nms_rad * (device[..., 1] - limb[..., 1]))


def _cuff_derivative(z, tau, u, body, params: HumanExoParams):
    limb, device = z[:-2], z[-2:]
    tau_int = interaction_torque(limb, device, params)
    d_limb = me.derivative(limb, tau_int, u, body)
    phi_ddot = (tau - params.device_damping_nms * device[1] - tau_int) / params.device_inertia_kgm2
    return jnp.concatenate([d_limb, jnp.stack([device[1], phi_ddot])])


def _rigid_body(body, params: HumanExoParams):
    return body.replace(body=body.body.replace(inertia=body.body.inertia + params.device_inertia_kgm2))


def _rigid_derivative(limb, tau, u, body, params: HumanExoParams):
    return me.derivative(limb, tau - params.device_damping_nms * limb[1], u, _rigid_body(body, params))


def physics_step(limb, device, tau, u, body, params: HumanExoParams, coupling: str):
    """``(limb, device, τ_int)`` after one control period under device torque ``tau`` (N·m) and excitations
    ``u`` (n,), both held (RK4 in ``params.n_substeps``)."""
    h = params.dt / params.n_substeps
    if coupling == "cuff":
        z = jnp.concatenate([limb, device])
        f = lambda y: _cuff_derivative(y, tau, u, body, params)  # noqa: E731
    else:
        z = limb
        f = lambda y: _rigid_derivative(y, tau, u, body, params)  # noqa: E731
    z = elbow_dynamics.rk4_substeps(f, z, h, params.n_substeps)
    if coupling == "cuff":
        limb, device = z[:-2], z[-2:]
        return limb, device, interaction_torque(limb, device, params)
    theta_ddot = f(z)[1]
    tau_int = tau - params.device_damping_nms * z[1] - params.device_inertia_kgm2 * theta_ddot
    return z, z[:2], tau_int


def step_reward(e, tau, tau_int, device_power_w, params: HumanExoParams):
    """The reward of a step (see the module docstring)."""
    outside = jax.nn.relu(jnp.abs(e) - params.band_rad)
    above = jax.nn.relu(jnp.abs(tau_int) - params.peak_threshold_nm)
    return -(params.alpha * e ** 2 + params.beta * tau ** 2 + params.gamma_interaction * tau_int ** 2
             + params.alpha_band * outside ** 2 + params.beta_power * jax.nn.relu(device_power_w)
             + params.gamma_peak * above ** 2)


class HumanExoEnv:
    """gymnax-style env of an exoskeleton assisting a muscle-driven patient (see the module docstring).

    Learners use only: ``continuous``, ``action_dim``, ``obs_shape``, ``num_actions``,
    :meth:`valid_action_mask`, :meth:`action_to_torque`, :meth:`torque_bounds` and the gymnax methods.
    ``info`` of a step: ``torque`` (N·m), ``error`` (θ − θ_d, rad), ``interaction_nm``, ``device_power_w``
    (τ φ̇ at the step's mean velocity), ``muscle_power_w`` (Σ r F θ̇ at the new state), ``activation`` (n,).
    """

    def __init__(self, max_actions: int = 11, continuous: bool = False, coupling: str = "cuff"):
        if coupling not in COUPLINGS:
            raise ValueError(f"HumanExoEnv.coupling must be one of {COUPLINGS}, got {coupling!r}")
        self.max_actions, self.continuous, self.coupling = int(max_actions), bool(continuous), coupling
        self.obs_shape = (OBS_DIM,)
        self.action_dim = 1

    @property
    def name(self) -> str:
        return "HumanExo-v0"

    @property
    def default_params(self) -> HumanExoParams:
        return HumanExoParams(max_actions=self.max_actions, n_actions=self.max_actions)

    @property
    def num_actions(self) -> int:
        return self.max_actions

    def valid_action_mask(self, params: HumanExoParams):
        return jnp.arange(params.max_actions) < params.n_actions

    def action_to_torque(self, action, params: HumanExoParams):
        """Device torque (N·m, scalar): a level index, or the torque itself when continuous (NaN -> 0)."""
        if self.continuous:
            a = jnp.reshape(jnp.asarray(action, jnp.result_type(float)), ())
            return jnp.where(jnp.isnan(a), 0.0, jnp.clip(a, -params.torque_max, params.torque_max))
        n = jnp.asarray(params.n_actions)
        return params.torque_max * (2.0 * jnp.clip(action, 0, n - 1) / (n - 1) - 1.0)

    def torque_bounds(self, params: HumanExoParams):
        high = jnp.reshape(jnp.asarray(params.torque_max, jnp.result_type(float)), (1,))
        return -high, high

    def reference(self, state: HumanExoState, params: HumanExoParams, time=None):
        """``(θ_d, θ̇_d, θ̈_d)`` of the episode's task at step ``time`` (default: the state's)."""
        t = (state.time if time is None else time) * params.dt
        return reference_terms(state.task, t)

    def observe(self, key, state: HumanExoState, params: HumanExoParams):
        """``[φ, φ̇, φ − θ_d, φ̇ − θ̇_d, θ̈_d, τ_int]`` with the sensor's noise (``key`` None: none)."""
        theta_d, theta_d_dot, theta_d_ddot = self.reference(state, params)
        phi, phi_dot, tau_int = state.device[0], state.device[1], state.interaction_nm
        if key is not None:
            z = jax.random.normal(key, (3,), phi.dtype)
            phi = phi + params.noise_theta_rad * z[0]
            phi_dot = phi_dot + params.noise_theta_dot_rad_s * z[1]
            tau_int = tau_int + params.noise_torque_nm * z[2]
        return jnp.stack([phi, phi_dot, phi - theta_d, phi_dot - theta_d_dot, theta_d_ddot * jnp.ones_like(phi),
                          tau_int])

    def reset_env(self, key, params: HumanExoParams):
        """A patient, a task and the start on the task's first target, at rest, activations at the tone."""
        dtype = jnp.result_type(float)
        u_task = hash_uniforms(key, tasks.n_uniforms(params.task), salt=1).astype(dtype)
        task, _, _ = tasks.draw(u_task, params.task)
        body, person = draw_patient(hash_uniforms(key, N_UNIFORMS, salt=2).astype(dtype), params.population,
                                    params.muscles)
        theta0 = reference_terms(task, jnp.zeros((), dtype))[0]
        n = jnp.shape(body.muscles.max_isometric_force_n)[-1]
        limb = jnp.concatenate([jnp.stack([theta0, jnp.zeros((), dtype)]), jnp.broadcast_to(person.tone, (n,))])
        state = HumanExoState(limb=limb.astype(dtype), device=limb[:2].astype(dtype),
                              person_state=pe.init(limb[0], limb[1], body, MAX_DELAY_STEPS), body=body,
                              person=person, task=task, interaction_nm=jnp.zeros((), dtype),
                              time=jnp.zeros((), jnp.int32))
        return self.observe(None, state, params), state

    def step_torque(self, key, state: HumanExoState, tau, params: HumanExoParams):
        """One control period under device torque ``tau`` (N·m, clipped): ``(obs, state, reward, terminated,
        info)`` without auto-reset."""
        tau = jnp.clip(tau, -params.torque_max, params.torque_max)
        theta_d = self.reference(state, params)[0]
        u, person_state, _ = pe.excitation(state.person_state, state.limb[0], state.limb[1], theta_d,
                                           state.body, state.person, params.dt)
        limb, device, tau_int = physics_step(state.limb, state.device, tau, u, state.body, params, self.coupling)
        new = state.replace(limb=limb, device=device, person_state=person_state, interaction_nm=tau_int,
                            time=state.time + 1)
        e = limb[0] - self.reference(new, params)[0]
        device_power_w = tau * 0.5 * (state.device[1] + device[1])
        muscle_power_w = me.muscle_torque(limb[0], limb[1], limb[2:], state.body) * limb[1]
        reward = step_reward(e, tau, tau_int, device_power_w, params)
        info = {"torque": tau, "error": e, "interaction_nm": tau_int, "device_power_w": device_power_w,
                "muscle_power_w": muscle_power_w, "activation": limb[2:]}
        return self.observe(key, new, params), new, reward, jnp.array(False), info

    def step_env(self, key, state: HumanExoState, action, params: HumanExoParams):
        return self.step_torque(key, state, self.action_to_torque(action, params), params)

    def step(self, key, state: HumanExoState, action, params: HumanExoParams | None = None):
        """gymnax 1.x step with auto-reset: ``(obs, state, reward, terminated, truncated, info)``
        (:func:`~elbow_jax.env.autoreset.auto_reset_step`)."""
        return autoreset.auto_reset_step(self, key, state, action, self.default_params if params is None else params)

    def reset(self, key, params: HumanExoParams | None = None):
        return self.reset_env(key, self.default_params if params is None else params)

    def is_truncated(self, state: HumanExoState, params: HumanExoParams):
        return state.time >= params.max_steps_in_episode

    def action_space(self, params: HumanExoParams | None = None):
        if self.continuous:
            tmax = float(np.max((params or self.default_params).torque_max))
            return own_spaces.Box(-tmax, tmax, (1,), jnp.float32)
        return own_spaces.Discrete(self.max_actions)

    def observation_space(self, params: HumanExoParams | None = None):
        return own_spaces.Box(-jnp.inf, jnp.inf, self.obs_shape, jnp.float32)


__all__ = ["COUPLINGS", "REWARDS", "OBS_DIM", "reward_weights", "PatientDistribution", "HumanExoParams",
           "HumanExoState", "draw_patient", "interaction_torque", "physics_step", "step_reward", "HumanExoEnv"]
