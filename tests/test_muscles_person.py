"""The patient as a person (issue 21, item 3): reflex delay and threshold semantics, MAS grades, intent,
vmap over patients equal to a loop, gradients through the reflex."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax.muscles import elbow as me
from elbow_jax.muscles import person as pe

DT = 0.01


@pytest.fixture(scope="module")
def arm():
    return me.prepare(me.arm26())


def _buffer_run(velocities, person, max_delay_steps=8):
    """Feed hand-made lengthening velocities (T, n) through the buffer; the reflex excitation of each step."""
    n = velocities.shape[1]
    state = pe.PersonState(history=jnp.zeros((max_delay_steps + 1, 2 + n)))
    out = []
    for v in velocities:
        state = pe.push(state, jnp.concatenate([jnp.zeros(2), v]))
        out.append(pe.reflex_excitation(pe.delayed(state, person.reflex_delay_s, DT)[2:], person))
    return np.asarray(jnp.stack(out))


def test_reflex_fires_after_its_delay_and_only_above_threshold():
    person = pe.Person(reflex_gain=2.0, reflex_threshold=0.3, reflex_delay_s=0.03, reflex_max=1.0)
    v = np.zeros((10, 2))
    v[4:, 0] = 0.5    # above threshold from step 4
    v[4:, 1] = 0.25   # below threshold throughout
    r = _buffer_run(jnp.asarray(v), person)
    np.testing.assert_array_equal(r[:7], 0.0)                    # 3 steps of delay: nothing before step 7
    np.testing.assert_allclose(r[7:, 0], 2.0 * (0.5 - 0.3), rtol=1e-6)
    np.testing.assert_array_equal(r[:, 1], 0.0)
    zero_delay = _buffer_run(jnp.asarray(v), person.replace(reflex_delay_s=0.0))
    np.testing.assert_allclose(zero_delay[4:, 0], 0.4, rtol=1e-6)
    np.testing.assert_array_equal(zero_delay[:4], 0.0)
    capped = _buffer_run(jnp.asarray(v), person.replace(reflex_max=0.25))
    np.testing.assert_allclose(capped[7:, 0], 0.25, rtol=1e-6)  # the ceiling


def test_delay_beyond_the_buffer_is_clipped_to_its_oldest_row():
    state = pe.PersonState(history=jnp.arange(4.0)[:, None] * jnp.ones((4, 3)))
    np.testing.assert_array_equal(pe.delayed(state, 1.0, DT), 3.0)
    np.testing.assert_array_equal(pe.delayed(state, 0.02, DT), 2.0)


def test_shortening_never_triggers_the_reflex():
    person = pe.Person(reflex_gain=5.0, reflex_threshold=0.0, reflex_delay_s=0.0)
    np.testing.assert_array_equal(pe.reflex_excitation(jnp.asarray([-1.0, -0.1, 0.0]), person), 0.0)


def test_mas_grades_order_the_reflex_of_a_passive_stretch(arm):
    reflex = [float(pe.passive_stretch(arm, pe.from_mas(g))[0]) for g in (0, 1, 1.5, 2, 3)]
    assert reflex[0] == 0.0
    assert all(a < b for a, b in zip(reflex, reflex[1:]))
    extensors = pe.passive_stretch(arm, pe.from_mas(3))[3:]
    np.testing.assert_array_equal(extensors, 0.0)  # an extension shortens the triceps


def test_fast_stretch_draws_more_reflex_than_a_slow_one(arm):
    person = pe.from_mas(2)
    slow, fast = (float(pe.passive_stretch(arm, person, speed_rad_s=s)[0]) for s in (0.3, 2.0))
    assert slow < fast


def test_lengthening_velocity_matches_a_finite_difference_of_fiber_length(arm):
    m = arm.muscles

    def fiber_length(theta):
        length, _ = me.geo.length_and_moment_arm(theta, arm.geometry)
        height = m.optimal_fiber_length_m * jnp.sin(m.pennation_angle_rad)
        return jnp.sqrt((length - m.tendon_slack_length_m) ** 2 + height ** 2) / m.optimal_fiber_length_m

    theta, theta_dot, h = 1.2, -0.7, 1e-3
    fd = (fiber_length(theta + h * theta_dot) - fiber_length(theta - h * theta_dot)) / (2 * h)
    np.testing.assert_allclose(pe.lengthening_velocity(theta, theta_dot, arm), fd, rtol=2e-3, atol=1e-5)


def test_intent_flexes_below_its_goal_extends_above_and_conflicts_with_an_offset():
    person = pe.Person(intent_gain=1.0, intent_kp_per_rad=0.5, intent_kd_s_per_rad=0.0)
    below = pe.intent_excitation(0.5, 0.0, 1.0, person, 6)
    np.testing.assert_allclose(below, [0.25, 0.25, 0.25, 0, 0, 0])
    above = pe.intent_excitation(1.5, 0.0, 1.0, person, 6)
    np.testing.assert_allclose(above, [0, 0, 0, 0.25, 0.25, 0.25])
    passive = pe.intent_excitation(0.5, 0.0, 1.0, person.replace(intent_gain=0.0), 6)
    np.testing.assert_array_equal(passive, 0.0)
    u, _, _ = pe.excitation(pe.PersonState(jnp.zeros((3, 8))), 1.0, 0.0, 1.0, me.prepare(me.arm26()),
                            person.replace(intent_offset_rad=-0.5, intent_delay_s=0.0), DT)
    assert float(u[3]) > 0 and float(u[0]) == 0  # the goal is 0.5 rad below the target: it extends


def _episode(person, arm, n_steps=20):
    """θ after a stretch of the patient: the limb pushed into extension by a constant torque."""
    body = pe.body_of(arm, person)
    x = me.initial_state(2.0, 0.0, 0.0, dtype=jax.tree.leaves(arm.muscles)[0].dtype)
    state = pe.init(x[0], x[1], body, 4)

    def step(carry, _):
        x, state = carry
        u, state, _ = pe.excitation(state, x[0], x[1], 2.0, body, person, DT)
        x = me.step(x, -4.0, u, body, DT, n_substeps=2)
        return (x, state), x[0]

    _, thetas = jax.lax.scan(step, (x, state), None, length=n_steps)
    return thetas


@pytest.mark.slow
def test_vmap_over_patients_equals_a_loop(arm):
    levels, strengths = jnp.asarray([0.0, 1.5, 3.0]), jnp.asarray([1.0, 0.5, 0.8])
    people = jax.vmap(lambda g, s: pe.from_mas(g, strength=s, intent_gain=0.5))(levels, strengths)
    batched = jax.jit(jax.vmap(lambda p: _episode(p, arm)))(people)
    episode = jax.jit(lambda p: _episode(p, arm))  # one program for the three patients of the loop
    for i in range(3):
        one = episode(pe.from_mas(levels[i], strength=strengths[i], intent_gain=0.5))
        np.testing.assert_allclose(batched[i], one, rtol=1e-5, atol=1e-6)
    assert float(batched[2, -1]) > float(batched[0, -1])  # the spastic arm resists the stretch


@pytest.mark.slow
def test_gradients_flow_through_the_reflex(x64):
    arm = me.cast(me.prepare(me.arm26()), jnp.float64)
    f = jax.jit(lambda g: _episode(pe.Person(reflex_gain=g, reflex_threshold=0.1, reflex_delay_s=0.02), arm, 12)[-1])
    grad = float(jax.grad(f)(1.0))
    h = 1e-4
    fd = (float(f(1.0 + h)) - float(f(1.0 - h))) / (2 * h)
    assert grad > 0  # a stronger reflex holds the arm more flexed
    np.testing.assert_allclose(grad, fd, rtol=1e-3)
