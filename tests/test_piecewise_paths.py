"""muscles.piecewise_paths and MusclePoseBatch(lengths="piecewise"): the gather-free fit of MyoSuite's paths against
the table and MuJoCo, its breaks at the wrap changes, its slope, no gather in its program, the batch step with it
against the table's, and bad input."""

import sys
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


@pytest.fixture(scope="module")
def paths():
    return pwp.myoelbow_paths()


@pytest.fixture(scope="module")
def elbow64():
    """MyoSuite's elbow with its table built in float64 (the env's cached one, built in float32 when x64 is off,
    holds float32-rounded lengths: their slopes then err by ~3e-6 m)."""
    import elbow_jax.muscles.mujoco_model as mm

    with jax.enable_x64(True):
        params = mm.jax_params(mm.load(), fit="table")[0]
    assert params.geometry.lengths_m.dtype == jnp.float64
    return params


def _theta(paths, n=4001):
    lo, hi = paths.report["theta_range_rad"]
    return np.linspace(lo, hi, n)


def test_the_fit_is_within_its_bounds_of_mujoco_and_the_table(paths, elbow64, x64):
    # against MuJoCo (the fit's own report, a fine grid): the table's errors are 2.8e-8 m and 1.2e-5 m
    assert paths.report["length_err_m"] < 5e-8 and paths.report["moment_arm_err_m"] < 3e-6
    geom = elbow64.geometry
    theta = jnp.asarray(_theta(paths))
    fit_l, fit_d = jax.jit(pwp.lengths_fn(paths))(theta)  # jitted: one program, not op by op
    tab_l, tab_d = jax.jit(mpb._table_lengths(geom))(theta)
    assert float(jnp.max(jnp.abs(fit_l - tab_l))) < 1e-7
    # the table's own error at the wrap changes (its cubic spans the kink) dominates: 1.5e-5 m there
    assert float(jnp.max(jnp.abs(fit_d - tab_d))) < 3e-5
    smooth = (jnp.abs(theta - 0.782) > 0.02) & (jnp.abs(theta - 1.243) > 0.02)
    assert float(jnp.max(jnp.where(smooth, jnp.abs(fit_d - tab_d), 0.0))) < 3e-6


def test_pieces_split_where_mujocos_wrap_counts_change(paths):
    assert paths.shape_of == (0, 0, 1, 2, 2, 2)  # biceps heads, BRA, the triceps heads share their paths
    assert paths.report["breaks_rad"][0] == []
    assert paths.report["breaks_rad"][1] == [pytest.approx(0.782, abs=1e-3)]
    assert paths.report["breaks_rad"][2] == [pytest.approx(1.243, abs=1e-3)]
    # l_MT is C¹ at a break: both pieces give the same length and slope there
    for shape in paths.shapes:
        for k, b in enumerate(shape.breaks_rad):
            ends = []
            for piece in (k, k + 1):
                t = (b - shape.centre_rad[piece]) * shape.inv_half_width[piece]
                c = shape.coeffs_m[piece]
                ends.append((np.polyval(c[::-1], t), np.polyval(np.polyder(c[::-1]), t) * shape.inv_half_width[piece]))
            assert abs(ends[0][0] - ends[1][0]) < 1e-8 and abs(ends[0][1] - ends[1][1]) < 2e-6


def test_slope_is_the_lengths_derivative_and_numpy_agrees(paths, x64):
    theta = _theta(paths, 401)
    fn = pwp.lengths_fn(paths)
    length, slope = jax.jit(fn)(jnp.asarray(theta))
    jac = jax.jit(jax.vmap(jax.jacfwd(lambda t: fn(t[None])[0][:, 0])))(jnp.asarray(theta))
    np.testing.assert_allclose(np.asarray(slope), np.asarray(jac).T, atol=1e-12)
    ref_l, ref_d = pwp._eval_numpy(paths, theta)
    np.testing.assert_allclose(np.asarray(length).T, ref_l, atol=1e-13)
    np.testing.assert_allclose(np.asarray(slope).T, ref_d, atol=1e-13)


def test_the_piecewise_physics_holds_no_gather(paths):
    params = mp.MusclePoseEnv().default_params.replace(n_substeps=1)
    x, u = jnp.zeros((2 + mp.N_MUSCLES, 8)), jnp.full((mp.N_MUSCLES, 8), 0.2)
    text = jax.jit(lambda x: mpb.physics_step(x, u, params, paths)).lower(x).compile().as_text()
    assert " gather(" not in text
    assert " gather(" in jax.jit(lambda x: mpb.physics_step(x, u, params)).lower(x).compile().as_text()


@pytest.mark.slow
def test_the_batch_step_with_piecewise_lengths_tracks_the_tables(elbow64, x64):
    env = mp.MusclePoseEnv()
    params = env.default_params.replace(muscles=elbow64, dt=0.005, n_substeps=1)
    out = {}
    for lengths in mpb.LENGTH_MODELS:
        batch = mpb.MusclePoseBatch(env, 16, lengths=lengths)
        _, state = batch.reset(jax.random.PRNGKey(1), params)
        state = state.replace(x=state.x.at[:, 0].set(jnp.linspace(0.05, 2.2, 16)))  # across both wrap changes

        def run(state, batch=batch):
            def body(state, k):
                action = jax.random.uniform(k, (16, mp.N_MUSCLES), jnp.float64, -1.0, 1.0)
                state = batch.step(k, state, action, params)[1]
                return state, state.x[:, 0]

            return jax.lax.scan(body, state, jax.random.split(jax.random.PRNGKey(2), 40))[1]

        out[lengths] = np.asarray(jax.jit(run)(state))
    assert float(np.ptp(out["table"][-1])) > 0.1  # the envs differ: the comparison can fail
    # 0.2 s: the two models differ by the table's error (1.5e-5 m of moment arm at most), not rounding
    np.testing.assert_allclose(out["piecewise"], out["table"], atol=2e-5)
    assert np.max(np.abs(out["piecewise"] - out["table"])) > 1e-12


def test_bad_input():
    with pytest.raises(ValueError, match="lengths must be one of"):
        mpb.MusclePoseBatch(mp.MusclePoseEnv(), 4, lengths="spline")
    with pytest.raises(ValueError, match="MuJoCo muscles"):
        mpb.MusclePoseBatch(mp.MusclePoseEnv(muscles="degroote"), 4, lengths="piecewise")


@pytest.mark.parametrize("script, argv", [("muscle_pose_throughput", ["--lengths", "spline"]),
                                          ("muscle_pose_throughput", ["--lengths", ""]),
                                          ("myosuite_pose", ["--lengths", "table,x"]),
                                          ("muscle_pose_lengths", ["--theta0", "a"]),
                                          ("muscle_pose_lengths", ["--theta0", "3.0"])])
def test_the_benchmarks_refuse_bad_length_flags(script, argv, capsys, load_benchmark):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        module = load_benchmark(script)
        with pytest.raises(SystemExit) as exit_info:
            (module.parse if script == "myosuite_pose" else module.main)(argv)
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    assert exit_info.value.code == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
