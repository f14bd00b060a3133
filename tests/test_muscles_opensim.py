"""The JAX muscle elbow against OpenSim 4.6 and against MuJoCo on MyoSuite's elbow (slow)."""

import numpy as np
import pytest


@pytest.mark.slow
def test_jax_matches_opensim_on_a_short_step_pattern():
    pytest.importorskip("opensim")
    from elbow_jax.muscles import opensim_model as om

    pattern = [("linear", (0.05, 0.06), (0.05, 0.3))] * 3 + [("constant", 0.05)] * 3
    result, ref, ours = om.compare(pattern=pattern, duration_s=0.3, dt=1e-3)
    assert np.ptp(ref["theta"]) > 0.05  # the arm moves: the comparison can fail
    assert result["rms_theta_rad"] < 1e-6
    assert np.all(result["force_err_pct"] < 0.01)


@pytest.mark.slow
def test_jax_matches_mujoco_on_myosuite_elbow():
    pytest.importorskip("mujoco")
    pytest.importorskip("myo_sim")
    from elbow_jax.muscles import mujoco_model as mm

    result, ref, ours, report = mm.compare(pattern="sine", duration_s=0.3, dt=1e-3)
    assert np.ptp(ref["theta"]) > 0.05
    assert report["moment_arm_err_m"] < 1e-4
    assert result["rms_theta_rad"] < 1e-4
    assert np.all(result["force_err_pct"] < 0.1)


@pytest.mark.slow
def test_jax_matches_opensim_with_compliant_tendons():
    pytest.importorskip("opensim")
    from elbow_jax.muscles import elbow as me
    from elbow_jax.muscles import opensim_model as om

    base = me.arm26()
    params = base.replace(muscles=base.muscles.replace(compliant_tendon=True))
    pattern = [("linear", (0.02, 0.03), (0.05, 0.3))] * 3 + [("constant", 0.05)] * 3
    x0 = np.asarray([1.0, 0.0] + [0.05] * 6)
    ref = om.simulate(params, pattern, x0, 0.15, 1e-3)
    ours = om.jax_simulate(params, pattern, x0, 0.15, 5e-4)
    ours = {k: v[::2] for k, v in ours.items()}
    result = om.agreement(ref, ours)
    assert np.ptp(ref["theta"]) > 0.02  # the arm moves: the comparison can fail
    np.testing.assert_allclose(ours["force"][0], ref["force"][0], rtol=1e-6)  # both start in equilibrium
    assert result["rms_theta_rad"] < 1e-6
    assert np.all(result["force_err_pct"] < 0.01)
