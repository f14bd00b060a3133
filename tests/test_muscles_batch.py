"""muscles.batch: the fused patients-innermost rollout against the plain ``muscles.elbow.rollout``, its other
paths (per-patient inputs, substeps, MuJoCo muscles, two devices) and the kernel count that
makes it fast."""

import importlib.util
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax.muscles import batch as mbatch
from elbow_jax.muscles import elbow as me
from elbow_jax.muscles import geometry as geo

ROOT = Path(__file__).resolve().parents[1]


def _patients(strengths, prepare=True):
    base = me.cast(me.arm26(), jnp.float64)
    coms = 0.15 + 0.02 * jnp.arange(len(strengths))
    batch = jax.vmap(lambda s, c: me.scale_to_segment(base, base.body, me.ARM26_FOREARM_MASS_KG, c, strength=s))(
        jnp.asarray(strengths), coms)
    return me.prepare(batch) if prepare else batch


def _inputs(n_steps, n_patients, dt):
    t = jnp.arange(n_steps)[:, None, None] * dt
    u = 0.1 + 0.05 * jnp.sin(t * 12.0 + jnp.arange(6.0) + jnp.arange(n_patients)[:, None])  # (T, P, n)
    taus = 0.5 * jnp.cos(t[:, :, 0] * 7.0 + jnp.arange(n_patients))  # (T, P)
    return taus, u


def _plain(x0, taus, u, batch, dt, n_substeps=1):
    return jax.jit(jax.vmap(lambda p, t, e: me.rollout(x0, t, e, p, dt, n_substeps), in_axes=(0, 1, 1),
                            out_axes=1))(batch, taus, u)


@pytest.mark.slow
def test_per_patient_inputs_substeps_and_final_only_equal_the_plain_rollout(x64):
    batch = _patients([0.6, 1.0, 1.4])
    dt, n = 0.01, 10
    taus, u = _inputs(n, 3, dt)
    x0 = me.initial_state(1.0, 0.0, 0.05)
    ref = _plain(x0, taus, u, batch, dt, n_substeps=2)
    out = jax.jit(lambda p: mbatch.rollout_patients(x0, taus, u, p, dt, n_substeps=2))(batch)
    last = jax.jit(lambda p: mbatch.rollout_patients(x0, taus, u, p, dt, n_substeps=2, final_only=True))(batch)
    assert out.shape == (n + 1, 3, 8) and last.shape == (3, 8)
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref), atol=1e-12)
    np.testing.assert_allclose(np.asarray(last), np.asarray(ref[-1]), atol=1e-12)
    assert float(jnp.ptp(ref[-1, :, 0])) > 1e-3  # the patients differ: the test can fail


def test_mujoco_muscles_take_their_own_curves(x64):
    hinge = _patients([0.7, 1.3])
    dt, n = 0.01, 6
    taus, u = _inputs(n, 2, dt)
    x0 = me.initial_state(1.2, 0.3, 0.1)
    forces = hinge.muscles.max_isometric_force_n
    lengths = jnp.stack([geo.muscle_tendon_length(jnp.asarray(t), me.arm26().geometry) for t in (0.0, 2.3)])
    mj = me.MujocoMuscleParams(force_n=forces, lengthrange_lo_m=lengths.min(0), lengthrange_hi_m=lengths.max(0))
    mj = jax.tree.map(lambda v: jnp.broadcast_to(jnp.asarray(v, jnp.float64), forces.shape), mj)
    mujoco = hinge.replace(muscles=mj)
    ref = _plain(x0, taus, u, mujoco, dt)
    out = mbatch.rollout_patients(x0, taus, u, mujoco, dt)
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref), atol=1e-12)
    assert float(jnp.abs(ref[-1, :, 2:] - ref[0, :, 2:]).max()) > 1e-3  # the activations moved


def test_compliant_tendons_are_refused_in_one_line(x64):
    batch = _patients([1.0])
    compliant = batch.replace(muscles=batch.muscles.replace(compliant_tendon=True))
    with pytest.raises(ValueError, match="rigid tendons"):
        mbatch.rollout_patients(me.initial_state(1.0), jnp.zeros(2), jnp.zeros((2, 6)), compliant)


def _kernels_per_step(compiled):
    spec = importlib.util.spec_from_file_location("hlo_fusions", ROOT / "benchmarks" / "hlo_fusions.py")
    hf = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(hf)
    comps = hf.parse_computations(compiled.as_text())
    entry = next(c for c in comps if c.startswith("main"))
    bodies = [name for how, name in hf.children(comps[entry]) if how == "while body"]
    assert len(bodies) == 1
    return sum(hf.kernels(comps[bodies[0]]).values())


def test_an_rk4_step_compiles_to_a_few_kernels():
    """The speed of ``rollout_patients`` on CPU is its kernel count per step (76 before the fused form)."""
    batch = me.cast(_patients([0.8, 1.0, 1.2, 1.1]), jnp.float32)
    x0 = me.initial_state(1.0, 0.0, 0.05, dtype=jnp.float32)
    u = jnp.full((5, 6), 0.1, jnp.float32)
    compiled = jax.jit(lambda p: mbatch.rollout_patients(x0, jnp.zeros(5), u, p, 0.005, final_only=True)).lower(
        batch).compile()
    assert _kernels_per_step(compiled) <= 12  # 4 stages + the state updates + the loop counter


@pytest.mark.skipif(os.name != "posix", reason="a subprocess with two host devices")
@pytest.mark.slow
def test_two_host_devices_with_padding_equal_one(two_host_devices):
    code = (
        "import jax, jax.numpy as jnp, numpy as np\n"
        "from elbow_jax.muscles import batch as mb, elbow as me\n"
        "assert len(jax.devices()) == 2\n"
        "base = me.cast(me.arm26(), jnp.float32)\n"
        "p = me.prepare(jax.vmap(lambda s: me.weaken(base, s))(jnp.asarray([0.6, 0.9, 1.2], jnp.float32)))\n"
        "x0 = me.initial_state(1.0, 0.0, 0.05, dtype=jnp.float32)\n"
        "u = jnp.full((8, 6), 0.12, jnp.float32)\n"
        "one = mb.rollout_patients(x0, jnp.zeros(8), u, p, 0.005)\n"
        "two = mb.rollout_patients_sharded(x0, jnp.zeros(8), u, p, 0.005)\n"
        "assert two.shape == one.shape == (9, 3, 8)\n"
        "np.testing.assert_allclose(np.asarray(two), np.asarray(one), atol=1e-6)\n"
        "assert float(jnp.ptp(one[-1, :, 0])) > 1e-3\n"
    )
    two_host_devices(code)
