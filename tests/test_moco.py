"""OpenSim Moco's minimum-effort reach of the muscle elbow (a coarse mesh), and the benchmark's flags."""

import importlib.util
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax.muscles import moco

ROOT = Path(__file__).resolve().parents[1]


def test_hold_on_intervals_takes_each_interval_midpoint():
    result = {"times_s": np.array([0.0, 0.5, 1.0]), "excitation": np.array([[0.0, 1.0], [1.0, 1.0], [0.0, 0.0]])}
    held = moco.hold_on_intervals(result, 1.0, 4)
    np.testing.assert_allclose(held[:, 0], [0.25, 0.75, 0.75, 0.25])
    np.testing.assert_allclose(held[:, 1], [1.0, 1.0, 0.75, 0.25])


def test_moco_reach_meets_its_bounds_and_replays_in_jax():
    pytest.importorskip("opensim")
    from elbow_jax.controllers import muscle_trajopt as mt
    from elbow_jax.muscles import elbow as me

    theta0, target, duration = 0.2, 0.6, 0.3
    sol = moco.solve_reach(theta0_rad=theta0, target_rad=target, duration_s=duration, n_mesh_intervals=8)
    assert sol["success"], sol["status"]
    assert sol["theta"][0] == pytest.approx(theta0, abs=1e-8)
    assert sol["theta"][-1] == pytest.approx(target, abs=1e-6)
    assert abs(sol["theta_dot"][-1]) < 1e-6
    u = sol["excitation"]
    assert u.shape == (17, 6) and u.min() >= 0.01 - 1e-6 and u.max() <= 1.0 + 1e-6
    # the objective is Moco's ∫ Σ u² dt (its quadrature; the trapezoid agrees to a few %)
    effort = np.trapezoid(np.sum(u ** 2, axis=1), sol["times_s"])
    assert sol["objective"] == pytest.approx(effort, rel=0.05)
    # the JAX model, fed Moco's excitations, makes the same reach (the oracle solves our model)
    with jax.enable_x64(True):
        problem = mt.Reach(theta0_rad=theta0, target_rad=target, duration_s=duration, n_intervals=60, n_substeps=1)
        params = me.prepare(me.cast(me.arm26(), jnp.float64))
        replay = mt.summarize(moco.hold_on_intervals(sol, duration, 60), params, problem)
    assert abs(float(replay.final_error_rad)) < 0.02
    moco_theta = np.interp(np.asarray(replay.times_s), sol["times_s"], sol["theta"])
    assert np.sqrt(np.mean((np.asarray(replay.states[:, 0]) - moco_theta) ** 2)) < 0.01


def _benchmark():
    spec = importlib.util.spec_from_file_location("moco_oracle", ROOT / "benchmarks" / "moco_oracle.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("argv", [["--intervals", "0"], ["--duration", "nan"], ["--target", "3.0"],
                                  ["--iters", "1.5"], ["--bogus"]])
def test_benchmark_bad_flags_exit_2(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        _benchmark().parse_args(argv)
    assert exc.value.code == 2
    assert capsys.readouterr().err.startswith("moco_oracle: ")
