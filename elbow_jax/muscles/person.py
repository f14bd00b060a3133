"""The patient as a person: spasticity, tone, weakness and volitional intent driving the six muscles.

A :class:`Person` (every field traced: drawn per episode, a vmap axis) turns the muscle-driven elbow
(:mod:`elbow_jax.muscles.elbow`) into a patient with a nervous system. Each control step the excitation of
muscle i is ::

    u_i = clip( tone + reflex_i + intent_i , 0, 1 )
    reflex_i = min(reflex_max, reflex_gain · max(0, v_i(t - d_r) - reflex_threshold))   (stretch reflex)
    intent_i = intent_gain · max(0, ±(kp (θ_goal - θ(t - d_v)) - kd θ̇(t - d_v)))  (+ flexors, - extensors)

with v_i the fiber *lengthening* velocity in optimal fiber lengths per second (the fiber shortening
velocity's negative; rigid tendon, constant-height pennation), θ_goal = θ_d(t) + ``intent_offset_rad``
(0: the patient follows the therapy target; otherwise a conflicting goal), and the delays d_r, d_v read
from a short buffer of past sensed states (:class:`PersonState`) held in the env's state. Weakness is
``strength`` (the maximal isometric forces scaled, :func:`elbow_jax.muscles.elbow.weaken`).

**Spasticity**, the velocity-dependent increase in tonic stretch reflexes (Lance 1980), is modelled as
velocity feedback with a threshold, the form compared with length and force feedback by van der Krogt et
al. (2016) and Falisse et al. (2018, PLoS One 13:e0208811) in simulated passive stretches. **Its grading**
follows the Modified Ashworth Scale (Bohannon & Smith 1987, Phys. Ther. 67:206): 0 no increase in tone,
1 a catch at the end of the range, 1+ a catch and minimal resistance through less than half the range,
2 a marked increase through most of the range, 3 a considerable increase (passive movement difficult).
Higher grades go with a lower stretch-reflex velocity threshold (Jobin & Levin 2000, the
elbow flexors' dynamic stretch reflex threshold; Calota et al. 2008, the tonic one, in stroke) and a larger reflexive velocity gain
(de Vlugt et al. 2010, J. NeuroEng. Rehabil. 7:35, who relate the Ashworth score to reflex gains). No
source gives numbers for this model's gain and threshold: :data:`MAS_TABLE` is **our choice, calibrated
so that** a passive extension at a constant 1 rad/s from 2.2 to 0.2 rad (the grade's test movement) of the
arm26 patient (:func:`passive_stretch`) draws a mean reflex excitation of the long biceps of 0 at MAS 0,
0.008 at MAS 1 (a catch where the stretch is fastest, near mid-range), 0.035 at 1+, 0.08 at MAS 2 (biceps
and brachialis through most of the range) and 0.25 at MAS 3 (all three flexors, strongly; near the ceiling ``reflex_max``); a
grade between two rows (MAS 1+ as 1.5) is linearly interpolated. Reflex delay 30 ms (our choice: the
short-latency biceps stretch reflex arrives after about 20-40 ms); the volitional delay 120 ms
(our choice: a visuomotor reaction within the 100-200 ms of the literature).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

import elbow_jax.muscles.elbow as me
import elbow_jax.muscles.geometry as geo

# The flexors of arm26's six muscles (BIClong, BICshort, BRA); the rest (TRI heads) extend.
FLEXOR_MASK = (1.0, 1.0, 1.0, 0.0, 0.0, 0.0)
# MAS grade -> (reflex gain (excitation per optimal fiber length/s above threshold), velocity threshold
# (optimal fiber lengths/s), tone (baseline excitation)): our choice, see the module docstring.
MAS_TABLE = {0: (0.0, 0.40, 0.0), 1: (0.3, 0.35, 0.01), 2: (0.6, 0.20, 0.02), 3: (1.2, 0.10, 0.04)}
REFLEX_DELAY_S = 0.03
INTENT_DELAY_S = 0.12


@struct.dataclass
class Person:
    """One patient's nervous system and strength; every field traced (scalars, or (n,) where per muscle).

    Attributes:
      strength: maximal isometric force factor (1: healthy; < 1: weakness).
      tone: baseline excitation (0-1) of every muscle.
      reflex_gain: excitation per optimal fiber length/s of lengthening velocity above the threshold.
      reflex_threshold: lengthening velocity (optimal fiber lengths/s) at which the reflex starts.
      reflex_delay_s: the reflex's delay (s), rounded to control steps, at most the buffer's length.
      reflex_max: the largest reflex excitation (our choice, 0.3: a stretch reflex recruits part of the
        pool, and without a ceiling a delayed reflex in agonist and antagonist locks into co-contraction).
      intent_gain: 0 a passive patient; 1 the patient's own controller at full gain.
      intent_kp_per_rad, intent_kd_s_per_rad: its PD gains in excitation per rad and per rad/s.
      intent_offset_rad: its goal minus the therapy target (0: cooperative; else conflicting).
      intent_delay_s: its feedback delay (s).
    """

    strength: Any = 1.0
    tone: Any = 0.0
    reflex_gain: Any = 0.0
    reflex_threshold: Any = 0.4
    reflex_delay_s: Any = REFLEX_DELAY_S
    reflex_max: Any = 0.3
    intent_gain: Any = 0.0
    intent_kp_per_rad: Any = 0.3
    intent_kd_s_per_rad: Any = 0.03
    intent_offset_rad: Any = 0.0
    intent_delay_s: Any = INTENT_DELAY_S


@struct.dataclass
class PersonState:
    """``history`` (D + 1, 2 + n): the sensed ``[θ, θ̇, v_1..v_n]`` of the last D + 1 control steps, newest
    first (row k is k steps old); D (static, the shape) bounds both delays."""

    history: jax.Array


def mas_parameters(level):
    """``(reflex_gain, reflex_threshold, tone)`` of a Modified Ashworth grade ``level`` in [0, 3] (traced;
    fractional grades interpolate: 1.5 is MAS 1+), from :data:`MAS_TABLE`."""
    grades = jnp.asarray(sorted(MAS_TABLE), jnp.result_type(float))
    cols = np.asarray([MAS_TABLE[k] for k in sorted(MAS_TABLE)]).T
    level = jnp.clip(level, 0.0, 3.0)
    return tuple(jnp.interp(level, grades, jnp.asarray(c, grades.dtype)) for c in cols)


def from_mas(level, strength=1.0, intent_gain=0.0, intent_offset_rad=0.0, **overrides) -> Person:
    """A :class:`Person` of Ashworth grade ``level``, ``strength`` and intent (all traced)."""
    gain, threshold, tone = mas_parameters(level)
    return Person(strength=strength, tone=tone, reflex_gain=gain, reflex_threshold=threshold,
                  intent_gain=intent_gain, intent_offset_rad=intent_offset_rad, **overrides)


def body_of(params: me.MuscleElbowParams, person: Person) -> me.MuscleElbowParams:
    """The muscle elbow of ``person``: its forces scaled by ``strength``."""
    return me.weaken(params, person.strength)


def optimal_length_m(muscles) -> jax.Array:
    """Each muscle's optimal fiber length (m); MuJoCo's L0 = lengthrange / (range_hi - range_lo)."""
    if isinstance(muscles, me.MuscleParams):
        return muscles.optimal_fiber_length_m
    return (muscles.lengthrange_hi_m - muscles.lengthrange_lo_m) / (muscles.range_hi - muscles.range_lo)


def lengthening_velocity(theta, theta_dot, params: me.MuscleElbowParams):
    """Fiber lengthening velocity of each muscle (..., n), optimal fiber lengths/s (rigid tendon)."""
    length_m, arm_m = geo.length_and_moment_arm(theta, params.geometry)
    velocity_mps = -arm_m * jnp.asarray(theta_dot)[..., None]
    m = params.muscles
    if isinstance(m, me.MuscleParams):
        height = m.optimal_fiber_length_m * jnp.sin(m.pennation_angle_rad)
        along = length_m - m.tendon_slack_length_m
        velocity_mps = velocity_mps * along / jnp.sqrt(along ** 2 + height ** 2)
    return velocity_mps / optimal_length_m(m)


def sensed(theta, theta_dot, params: me.MuscleElbowParams):
    """``[θ, θ̇, v_1..v_n]``: what the patient's spinal cord and brain sense this step."""
    v = lengthening_velocity(theta, theta_dot, params)
    return jnp.concatenate([jnp.stack([theta, theta_dot]).astype(v.dtype), v])


def init(theta, theta_dot, params: me.MuscleElbowParams, max_delay_steps: int) -> PersonState:
    """A buffer as if the patient had been in this state for the last ``max_delay_steps`` (static) steps."""
    now = sensed(theta, theta_dot, params)
    return PersonState(history=jnp.broadcast_to(now, (max_delay_steps + 1,) + now.shape))


def push(state: PersonState, now) -> PersonState:
    """The buffer with ``now`` as its newest row (the oldest dropped)."""
    return PersonState(history=jnp.concatenate([now[None], state.history[:-1]], axis=0))


def delayed(state: PersonState, delay_s, dt):
    """The row ``round(delay_s / dt)`` steps old (clipped to the buffer): the state sensed then."""
    d = jnp.clip(jnp.round(delay_s / dt).astype(jnp.int32), 0, state.history.shape[0] - 1)
    return jax.lax.dynamic_index_in_dim(state.history, d, axis=0, keepdims=False)


def reflex_excitation(velocity, person: Person):
    """``min(reflex_max, reflex_gain · max(0, v - reflex_threshold))`` (..., n) of lengthening velocities ``velocity``."""
    return jnp.minimum(person.reflex_max, person.reflex_gain * jax.nn.relu(velocity - person.reflex_threshold))


def intent_excitation(theta, theta_dot, theta_goal_rad, person: Person, n_muscles: int):
    """The patient's PD command split onto flexors (positive) and extensors (negative), (n,)."""
    command = person.intent_kp_per_rad * (theta_goal_rad - theta) - person.intent_kd_s_per_rad * theta_dot
    flexor = jnp.asarray(FLEXOR_MASK[:n_muscles], jnp.result_type(command))
    return person.intent_gain * (flexor * jax.nn.relu(command) + (1.0 - flexor) * jax.nn.relu(-command))


def excitation(state: PersonState, theta, theta_dot, theta_target_rad, params: me.MuscleElbowParams,
               person: Person, dt):
    """``(u (n,), new_state, parts)``: this step's excitations from the state now (θ rad, θ̇ rad/s) and the
    therapy target (rad); ``parts`` holds the ``reflex`` and ``intent`` terms (n,) before the clip.
    ``params`` are the patient's muscles (those of :func:`body_of`: the geometry is what matters here)."""
    state = push(state, sensed(theta, theta_dot, params))
    n = state.history.shape[-1] - 2
    reflex = reflex_excitation(delayed(state, person.reflex_delay_s, dt)[2:], person)
    seen = delayed(state, person.intent_delay_s, dt)
    intent = intent_excitation(seen[0], seen[1], theta_target_rad + person.intent_offset_rad, person, n)
    u = jnp.clip(person.tone + reflex + intent, 0.0, 1.0)
    return u, state, {"reflex": reflex, "intent": intent}


def passive_stretch(params: me.MuscleElbowParams, person: Person, speed_rad_s=1.0, start_rad=2.2,
                    end_rad=0.2, dt=0.01, max_delay_steps: int = 16):
    """Mean reflex excitation (n,) of a prescribed extension at ``speed_rad_s`` from ``start_rad`` to
    ``end_rad``: the Ashworth test movement (kinematics imposed, the limb not integrated)."""
    n_steps = int(round(abs(start_rad - end_rad) / (speed_rad_s * dt)))
    sign = np.sign(end_rad - start_rad)
    thetas = start_rad + sign * speed_rad_s * dt * jnp.arange(n_steps)
    body = body_of(params, person)
    state = init(thetas[0], 0.0, body, max_delay_steps)

    def step(state, theta):
        _, state, parts = excitation(state, theta, sign * speed_rad_s, theta, body, person, dt)
        return state, parts["reflex"]

    _, reflex = jax.lax.scan(step, state, thetas)
    return jnp.mean(reflex, axis=0)


__all__ = ["FLEXOR_MASK", "MAS_TABLE", "REFLEX_DELAY_S", "INTENT_DELAY_S", "Person", "PersonState",
           "mas_parameters", "from_mas", "body_of", "optimal_length_m", "lengthening_velocity", "sensed", "init",
           "push", "delayed", "reflex_excitation", "intent_excitation", "excitation", "passive_stretch"]
