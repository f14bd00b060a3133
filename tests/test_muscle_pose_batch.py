"""env.muscle_pose_batch: the muscle-major batch step of MyoSuite's pose task against the vmapped per-env step
(float32 to rounding, float64 to ~1e-12, across an episode end), its fused structure, two devices, bad input."""

import importlib.util
import os
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import elbow_jax.env.muscle_pose as mp
import elbow_jax.env.muscle_pose_batch as mpb
import elbow_jax.muscles.elbow as me

ROOT = Path(__file__).resolve().parents[1]
N_ENVS = 4
# one RK4 step of 5 ms per control period (the default's step size, a quarter of its program to compile) and
# 8-step episodes: the runs below hold an episode end and its reset
FAST = {"dt": 0.005, "n_substeps": 1, "max_steps_in_episode": 8}


def _both(env, params, n_steps, n_envs=N_ENVS):
    """Every output of ``n_steps`` steps (random actions, episode ends included) of the vmapped step and of the
    batch step, each run on its own states, stacked over steps."""
    batch = mpb.MusclePoseBatch(env, n_envs)
    vstep = jax.vmap(env.step, in_axes=(0, 0, 0, None))

    def run(step, state):
        def body(state, k):
            k_act, k_step = jax.random.split(k)
            action = jax.random.uniform(k_act, (n_envs, mp.N_MUSCLES), state.x.dtype, -1.0, 1.0)
            out = step(k_step, state, action)
            return out[1], out

        return jax.lax.scan(body, state, jax.random.split(jax.random.PRNGKey(7), n_steps))[1]

    _, state = batch.reset(jax.random.PRNGKey(3), params)
    ref = jax.jit(lambda s: run(lambda k, s, a: vstep(jax.random.split(k, n_envs), s, a, params), s))(state)
    out = jax.jit(lambda s: run(lambda k, s, a: batch.step(k, s, a, params), s))(state)
    return ref, out


def _compare(ref, out, atol):
    for (path, r), o in zip(jax.tree_util.tree_flatten_with_path(ref)[0], jax.tree.leaves(out)):
        assert r.shape == o.shape and r.dtype == o.dtype, jax.tree_util.keystr(path)
        np.testing.assert_allclose(np.asarray(o, np.float64), np.asarray(r, np.float64), atol=atol,
                                   err_msg=jax.tree_util.keystr(path))


@pytest.mark.slow
def test_float32_equals_the_vmapped_step_across_an_episode_end():
    env = mp.MusclePoseEnv()  # MyoSuite's muscles (the DeGroote path: the two-device test)
    ref, out = _both(env, env.default_params.replace(**FAST), 11)
    truncated = np.asarray(ref[4])
    assert truncated[7].all() and not truncated[:7].any()  # the run holds an episode end and its reset
    assert float(np.ptp(np.asarray(ref[1].x[-1, :, 0]))) > 1e-3  # the envs differ: the test can fail
    # float32 rounding of two orderings of the same sums, relative to each field's size
    for (path, r), o in zip(jax.tree_util.tree_flatten_with_path(ref)[0], jax.tree.leaves(out)):
        scale = max(1.0, float(np.max(np.abs(np.asarray(r, np.float64)))))
        np.testing.assert_allclose(np.asarray(o, np.float64), np.asarray(r, np.float64), atol=2e-4 * scale,
                                   err_msg=jax.tree_util.keystr(path))


@pytest.mark.slow
def test_float64_equals_the_vmapped_step_to_1e_12(x64):
    env = mp.MusclePoseEnv()
    params = env.default_params.replace(muscles=me.cast(env.default_params.muscles, jnp.float64), **FAST)
    ref, out = _both(env, params, 11)
    assert ref[1].x.dtype == jnp.float64
    _compare(ref, out, atol=1e-11)


def test_the_muscle_kernels_hold_no_gather():
    """What makes the batch fast on XLA:CPU: the table lookups gather in a kernel of their own, so the kernels
    that evaluate the muscles are plain loops LLVM vectorizes (a gather inside keeps the whole loop scalar)."""
    spec = importlib.util.spec_from_file_location("hlo_fusions", ROOT / "benchmarks" / "hlo_fusions.py")
    hf = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(hf)
    env = mp.MusclePoseEnv()
    params = env.default_params.replace(n_substeps=1)
    x = jnp.zeros((2 + mp.N_MUSCLES, 8))
    text = jax.jit(lambda x: mpb.physics_step(x, jnp.full((mp.N_MUSCLES, 8), 0.2), params)).lower(x).compile().as_text()
    comps = hf.parse_computations(text)
    muscle_kernels = [body for body in comps.values() if any(" divide(" in ln for ln in body)]
    assert muscle_kernels  # the activation dynamics' divisions sit in the muscle kernels
    assert not any(" gather(" in ln for body in muscle_kernels for ln in body)
    assert any(" gather(" in ln for body in comps.values() for ln in body)  # the lookup is still there


def test_bad_input():
    env = mp.MusclePoseEnv(muscles="degroote")
    with pytest.raises(ValueError, match="n_envs"):
        mpb.MusclePoseBatch(env, 0)
    with pytest.raises(ValueError, match="divide"):
        mpb.MusclePoseBatch(env, 3, devices=[jax.devices()[0]] * 2)
    params = env.default_params
    compliant = params.replace(muscles=params.muscles.replace(
        muscles=params.muscles.muscles.replace(compliant_tendon=True)))
    with pytest.raises(ValueError, match="rigid tendons"):
        mpb.physics_step(jnp.zeros((8, 2)), jnp.zeros((6, 2)), compliant)
    path = params.replace(muscles=me.arm26())
    with pytest.raises(ValueError, match="hinge or tabulated"):
        mpb.physics_step(jnp.zeros((8, 2)), jnp.zeros((6, 2)), path)


@pytest.mark.skipif(os.name != "posix", reason="a subprocess with two host devices")
@pytest.mark.slow
def test_two_host_devices_equal_one(two_host_devices):
    code = (
        "import jax, numpy as np\n"
        "import elbow_jax.env.muscle_pose as mp, elbow_jax.env.muscle_pose_batch as mpb\n"
        "assert len(jax.devices()) == 2\n"
        "env = mp.MusclePoseEnv(muscles='degroote')\n"
        "p = env.default_params.replace(max_steps_in_episode=3, dt=0.005, n_substeps=1)\n"
        "one, two = mpb.MusclePoseBatch(env, 4), mpb.MusclePoseBatch(env, 4, devices=jax.devices())\n"
        "_, s1 = jax.jit(one.reset)(jax.random.PRNGKey(0), p); s2 = s1\n"  # jitted: one compile, not one per op
        "f1, f2 = jax.jit(one.step), jax.jit(two.step)\n"
        "for i in range(4):\n"
        "    a = jax.random.uniform(jax.random.PRNGKey(i), (4, mp.N_MUSCLES), minval=-1, maxval=1)\n"
        "    o1, o2 = f1(jax.random.PRNGKey(9 + i), s1, a, p), f2(jax.random.PRNGKey(9 + i), s2, a, p)\n"
        "    s1, s2 = o1[1], o2[1]\n"
        "    for x, y in zip(jax.tree.leaves(o1), jax.tree.leaves(o2)):\n"
        "        np.testing.assert_allclose(np.asarray(y), np.asarray(x), atol=1e-6)\n"
        "assert int(s1.time[0]) == 1 and float(np.ptp(np.asarray(s1.x[:, 0]))) > 1e-3\n"
    )
    two_host_devices(code)


@pytest.mark.parametrize("script, argv", [("muscle_pose_throughput", ["--n-envs", "0"]),
                                          ("muscle_pose_throughput", ["--repeats", "0"]),
                                          ("myosuite_pose", ["--n-envs", "4096,x"])])
def test_the_throughput_benchmarks_refuse_bad_flags(script, argv, capsys):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        spec = importlib.util.spec_from_file_location(script, ROOT / "benchmarks" / f"{script}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        with pytest.raises(SystemExit) as exit_info:
            (module.main if script == "muscle_pose_throughput" else module.parse)(argv)
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    assert exit_info.value.code == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
