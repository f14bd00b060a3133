"""The package's one RK4 (``dynamics.rk4_substeps``) and one scanned rollout (``dynamics.scan_rollout``): each caller
that used to write its own copy gives, array-equal under ``jax.jit``, what the textbook loop written out here gives
(the copies' operation order: stages ``x + (h/2) k``, then ``x + (h/6)(k1 + 2 k2 + 2 k3 + k4)``)."""

import jax
import jax.numpy as jnp
import numpy as np

from elbow_jax import dynamics
from elbow_jax.arm import model as arm
from elbow_jax.env import patients
from elbow_jax.muscles import batch as mbatch
from elbow_jax.muscles import elbow as me


def _textbook(f, x, h, n_substeps, timed=False):
    """The RK4 the copies wrote (leaf by leaf for a tuple state), ``f(x, s)`` with the stage time when ``timed``."""
    g = f if timed else (lambda y, _: f(y))
    add = lambda a, k, c: jax.tree.map(lambda ai, ki: ai + c * ki, a, k)  # noqa: E731
    for _ in range(n_substeps):
        k1 = g(x, 0.0)
        k2 = g(add(x, k1, 0.5 * h), 0.5 * h)
        k3 = g(add(x, k2, 0.5 * h), 0.5 * h)
        k4 = g(add(x, k3, h), h)
        x = jax.tree.map(lambda a, b, c, d, e: a + (h / 6.0) * (b + 2.0 * c + 2.0 * d + e), x, k1, k2, k3, k4)
    return x


def _scan(step, x0, inputs):
    def body(x, inp):
        x = step(x, inp)
        return x, x

    _, xs = jax.lax.scan(body, x0, inputs)
    return jnp.concatenate([x0[None], xs], axis=0)


X = jnp.asarray([[0.3, -0.2], [1.1, 0.7]], jnp.float32)
TAU = jnp.asarray([0.4, -1.3], jnp.float32)


def _equal(a, b):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_the_elbow_step_and_rollout_are_the_textbook_rk4_in_a_scan():
    p = dynamics.ElbowParams()
    got = jax.jit(lambda x, t: dynamics.step(x, t, p, 0.02))(X, TAU)
    _equal(got, jax.jit(lambda x, t: _textbook(lambda y: dynamics.derivative(y, t, p), x, 0.02, 1))(X, TAU))
    assert float(jnp.abs(got - X).max()) > 1e-3  # the state moved: the comparison can fail
    taus = jnp.linspace(-1.0, 1.0, 30)[:, None] * jnp.ones(2)
    _equal(jax.jit(lambda x: dynamics.rollout(x, taus, p))(X),
           jax.jit(lambda x: _scan(lambda y, t: dynamics.step(y, t, p, 0.02), x, taus))(X))


def test_substeps_equal_the_textbook_loop():
    f = lambda y: jnp.stack([y[1], -jnp.sin(y[0]) - 0.3 * y[1] + 0.2 * y[2], -y[2] * y[0]])  # noqa: E731
    x = jnp.asarray([0.4, 0.2, 1.0], jnp.float32)
    _equal(jax.jit(lambda y: dynamics.rk4_substeps(f, y, 0.01, 3))(x), jax.jit(lambda y: _textbook(f, y, 0.01, 3))(x))


def test_the_patient_spring_inside_the_rk4():
    pat = patients.Patient(physics=dynamics.ElbowParams(), stiffness=jnp.float32(2.0), rest_angle_rad=jnp.float32(0.4))
    f = lambda t: (lambda y: dynamics.derivative(y, t - pat.stiffness * (y[..., 0] - pat.rest_angle_rad),  # noqa: E731
                                                 pat.physics))
    _equal(jax.jit(lambda x, t: patients.physics_step(x, t, pat, 0.02))(X, TAU),
           jax.jit(lambda x, t: _textbook(f(t), x, 0.02, 1))(X, TAU))


def test_the_arm_on_arrays_and_on_tuples_of_components():
    xa = jnp.asarray([[0.3, 0.5, -0.2, 0.1], [1.0, -0.4, 0.6, 0.2]], jnp.float32)
    ta = jnp.asarray([[0.4, -0.2], [1.0, 0.3]], jnp.float32)
    p = arm.ArmParams()
    _equal(jax.jit(lambda x, t: arm.step(x, t, p))(xa, ta),
           jax.jit(lambda x, t: _textbook(lambda y: arm.derivative(y, t, p), x, 0.01, 1))(xa, ta))
    got = jax.jit(lambda x, t: arm.step_split(tuple(x.T), tuple(t.T), p))(xa, ta)
    want = jax.jit(lambda x, t: _textbook(lambda s: arm.derivative_split(s, tuple(t.T), p), tuple(x.T), 0.01, 1))(
        xa, ta)
    assert isinstance(got, tuple) and len(got) == 4
    _equal(jnp.stack(got), jnp.stack(want))
    taus = jnp.linspace(-1.0, 1.0, 12)[:, None, None] * jnp.ones((2, 2))
    _equal(jax.jit(lambda x: arm.rollout(x, taus, p))(xa),
           jax.jit(lambda x: _scan(lambda y, t: arm.step(y, t, p), x, taus))(xa))


def test_the_muscle_elbow_step_and_its_time_varying_simulate():
    p = me.prepare(me.arm26())
    x0 = me.initial_state(1.0, 0.2, 0.05)
    u = 0.1 + 0.05 * jnp.sin(jnp.arange(6.0))
    _equal(jax.jit(lambda x: me.step(x, 0.3, u, p, 0.005, 3))(x0),
           jax.jit(lambda x: _textbook(lambda y: me.derivative(y, 0.3, u, p), x, 0.005 / 3, 3))(x0))
    exc = lambda t: 0.1 + 0.05 * jnp.sin(t * 9.0 + jnp.arange(6.0))  # noqa: E731
    tau = lambda t: 0.2 * jnp.cos(3.0 * t)  # noqa: E731

    def one(x, k):
        f = lambda y, s: me.derivative(y, tau(k * 0.005 + s), exc(k * 0.005 + s), p)  # noqa: E731
        return _textbook(f, x, 0.005, 1, timed=True)

    got = jax.jit(lambda x: me.simulate(x, exc, p, 0.005, 6, tau_fn=tau))(x0)
    _equal(got, jax.jit(lambda x: _scan(one, x, jnp.arange(6)))(x0))
    assert float(jnp.abs(got[-1] - got[0]).max()) > 1e-4


def test_the_patients_innermost_batch(monkeypatch):
    base = me.arm26()
    scale = lambda s, c: me.scale_to_segment(base, base.body, me.ARM26_FOREARM_MASS_KG, c, strength=s)  # noqa: E731
    pb = me.prepare(jax.vmap(scale)(jnp.asarray([0.6, 1.4]), jnp.asarray([0.15, 0.19])))
    x0, taus = me.initial_state(1.0, 0.2, 0.05), 0.5 * jnp.cos(jnp.arange(5) * 0.7)
    u = 0.1 + 0.05 * jnp.sin(jnp.arange(5)[:, None] * 1.2 + jnp.arange(6.0))
    run = lambda q: mbatch.rollout_patients(x0, taus, u, q, 0.005, 2)  # noqa: E731
    got = jax.jit(run)(pb)
    monkeypatch.setattr(mbatch, "rk4_substeps", _textbook)
    _equal(got, jax.jit(run)(pb))
