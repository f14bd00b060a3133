"""The env's compile-size rewrites (issue 22 item 6) keep every bit: each against the arithmetic it replaced."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import elbow_jax.env.tasks as tasks


def _family_as_before(u_fam, w):
    """The family pick as tasks.draw computed it before (a chain of compares per family, then ``w[fam] > 0``)."""
    total, acc, fam = jnp.sum(w), jnp.zeros((), u_fam.dtype), jnp.zeros((), jnp.int32)
    for i in range(len(tasks.FAMILIES) - 1):
        acc = acc + w[i]
        fam = fam + (u_fam * total >= acc).astype(jnp.int32)
    return jnp.where(w[fam] > 0, fam, jnp.argmax(w))


def _draw_family(u_fam, w):
    dist = tasks.TaskDistribution(weights=w)
    u = jnp.zeros(tasks.n_uniforms(dist), jnp.float32).at[0].set(u_fam)
    return tasks.draw(u, dist)[1]


def test_family_pick_equals_the_chain_it_replaced():
    # weights with zeros (the boundary rule), uneven floats, and u exactly at every cumulative boundary
    weights = [tasks.family("mixed").weights, tasks.family("reaches").weights,
               jnp.asarray([0.3, 0.0, 1.7, 0.2, 0.0, 0.9]), jnp.asarray([0.1, 0.2, 0.3, 0.0, 0.0, 0.0])]
    for w in weights:
        w = jnp.asarray(w, jnp.float32)
        cum = np.cumsum(np.asarray(w, np.float32)) / np.float32(np.sum(np.asarray(w, np.float32)))
        u = np.concatenate([np.linspace(0, 1, 257, endpoint=False, dtype=np.float32), cum.astype(np.float32),
                            np.nextafter(cum, 0).astype(np.float32)])
        u = jnp.asarray(np.clip(u, 0, np.nextafter(np.float32(1), 0)))
        got = jax.jit(jax.vmap(_draw_family, in_axes=(0, None)))(u, w)
        want = jax.jit(jax.vmap(_family_as_before, in_axes=(0, None)))(u, w)
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
        assert np.all(np.asarray(w)[np.asarray(got)] > 0)  # a zero-weight family is never drawn


def test_paired_sines_equal_separate_calls():
    """Task.evaluate, the volitional torque and the sensor noise take their two sines from one stacked call."""
    import elbow_jax.dynamics as dynamics
    import elbow_jax.env.realism as realism

    arg = jnp.asarray(np.random.default_rng(0).uniform(-40.0, 40.0, 513), jnp.float32)
    pair = jax.jit(jax.vmap(lambda a: tasks._sin_pair(a, a + jnp.pi / 2)))(arg)
    one = jax.jit(jax.vmap(lambda a: (dynamics.sin(a), dynamics.sin(a + jnp.pi / 2))))(arg)
    jax.tree.map(np.testing.assert_array_equal, pair, one)

    rz = realism.Realism(noise_theta_rad=0.01, noise_theta_dot_rad_s=0.2, volitional_nm=0.7)
    v = jnp.asarray(np.random.default_rng(1).uniform(0.0, 7.0, (257, 4)), jnp.float32)
    t = jnp.asarray(np.random.default_rng(2).uniform(0.0, 6.0, 257), jnp.float32)
    act = realism.ActuatorState(command=jnp.zeros(257), torque=jnp.zeros(257), volitional=v)

    def vol_before(vv, tt):
        return 0.5 * rz.volitional_nm * (dynamics.sin(vv[0] * tt + vv[1]) + dynamics.sin(vv[2] * tt + vv[3]))

    got = jax.jit(jax.vmap(lambda a, tt: realism.volitional_torque(a, tt, rz)))(act, t)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(jax.jit(jax.vmap(vol_before))(v, t)))

    u = jnp.asarray(np.random.default_rng(3).uniform(0.0, 1.0, (257, 2)), jnp.float32)

    def noisy_before(th, thd, uu):
        r = jnp.sqrt(-2.0 * jnp.log1p(-uu[0]))
        a = 2 * jnp.pi * uu[1]
        z1, z2 = r * dynamics.sin(a + jnp.pi / 2), r * dynamics.sin(a)
        return th + rz.noise_theta_rad * z1, thd + rz.noise_theta_dot_rad_s * z2

    got = jax.jit(jax.vmap(lambda th, thd, uu: realism.noisy(th, thd, uu, rz)))(t, t, u)
    jax.tree.map(np.testing.assert_array_equal, got, jax.jit(jax.vmap(noisy_before))(t, t, u))

