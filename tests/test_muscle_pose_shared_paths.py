"""MusclePoseBatch(lengths="piecewise", shared_paths=True): each path shape evaluated once (issue 21, item 7's
kernel count) gives the per-muscle rows' lengths, slopes and physics step to float rounding, in fewer kernels."""

import importlib.util
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("mujoco")
pytest.importorskip("myo_sim")

import elbow_jax.env.muscle_pose as mp  # noqa: E402
import elbow_jax.env.muscle_pose_batch as mpb  # noqa: E402
import elbow_jax.muscles.piecewise_paths as pwp  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def test_shared_lengths_equal_the_rows_to_rounding():
    paths = pwp.myoelbow_paths()
    theta = jnp.linspace(-0.1, 2.36, 4001)  # both ends' pieces and every break
    rows_l, rows_d = jax.jit(pwp.lengths_fn(paths))(theta)
    shared_l, shared_d = jax.jit(pwp.shared_lengths_fn(paths))(theta)
    assert len(shared_l) == len(shared_d) == mp.N_MUSCLES
    np.testing.assert_allclose(np.stack(shared_l), rows_l, rtol=0, atol=1e-7)  # ~2 ulp of a 0.3 m length
    np.testing.assert_allclose(np.stack(shared_d), rows_d, rtol=0, atol=2e-7)
    assert float(jnp.ptp(rows_d[0])) > 1e-3  # the moment arms vary: the test can fail


def _compiled_step(shared, n_envs=8):
    params = mp.MusclePoseEnv().default_params.replace(n_substeps=1)
    x, u = jnp.zeros((8, n_envs)), jnp.zeros((mp.N_MUSCLES, n_envs))
    return jax.jit(lambda x, u: mpb.physics_step(x, u, params, pwp.myoelbow_paths(), shared)).lower(x, u).compile()


@pytest.mark.slow
def test_the_shared_step_equals_the_rows_step_in_fewer_kernels():
    spec = importlib.util.spec_from_file_location("hlo_fusions", ROOT / "benchmarks" / "hlo_fusions.py")
    hf = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(hf)
    old, new = _compiled_step(False), _compiled_step(True)
    rng = np.random.default_rng(0)
    x0 = jnp.asarray(np.concatenate([rng.uniform(0, 2.2, (1, 8)), np.zeros((7, 8))]), jnp.float32)
    xo = xn = x0
    for _ in range(50):  # 50 RK4 steps of 5 ms under random excitations
        u = jnp.asarray(rng.uniform(0, 1, (mp.N_MUSCLES, 8)), jnp.float32)
        xo, xn = old(xo, u), new(xn, u)
    assert float(jnp.ptp(xo[0] - x0[0])) > 1e-2  # the joints moved, differently per env: the test can fail
    np.testing.assert_allclose(np.asarray(xn), np.asarray(xo), rtol=0, atol=1e-4)

    def count(compiled):
        comps = hf.parse_computations(compiled.as_text())
        return sum(hf.kernels(comps[next(c for c in comps if c.startswith("main"))]).values())

    assert count(new) < count(old)
