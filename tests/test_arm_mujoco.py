"""The arm against MuJoCo, an independent rigid-body simulator (CRBA + RNE, its own RK4).

Bounds, from the integrators: MuJoCo's RK4 is the classical 4-stage Runge-Kutta with the
control held over the step, so at the same step (1 ms) both solve the same ODE with the
same arithmetic and may differ by round-off only: we allow 1e-10 rad over 1 s (observed
~2e-15). At the env's dt = 0.01 s our RK4's global error is O(dt⁴), ≤ 1e-6 rad over 100 steps
for these torques (``test_arm.py`` checks it against DOP853), and MuJoCo's at 1 ms is 10⁴
times smaller, so the two agree within 2e-6 rad (observed ~9e-7).
"""

import jax.numpy as jnp
import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

from elbow_jax import arm
from elbow_jax.dynamics import anthropometry
from elbow_jax.arm import mjcf as arm_mjcf  # noqa: E402

PARAMS = [
    arm.ArmParams(k1=1.0, k2=0.5, q1_rest=0.2, q2_rest=0.3),
    arm.arm_subject(95.0, 1.9),
]


@pytest.mark.parametrize("params", PARAMS)
def test_same_step_agrees_to_round_off(x64, params):
    rng = np.random.default_rng(0)
    taus = rng.uniform(-2.0, 2.0, (100, 2)) * [1.0, 0.5]
    x0 = np.array([0.3, 0.6, 0.5, -0.5])
    mj = arm_mjcf.simulate(params, x0, taus, dt=0.01, timestep=1e-3)
    ours = np.asarray(arm.rollout(x0, np.repeat(taus, 10, 0), params, 1e-3))[::10]
    assert np.abs(mj - ours).max() <= 1e-10
    assert np.abs(mj[:, :2] - x0[:2]).max() > 0.3  # it moved


@pytest.mark.parametrize("params", PARAMS)
def test_env_step_agrees_within_the_rk4_bound(x64, params):
    rng = np.random.default_rng(1)
    taus = rng.uniform(-2.0, 2.0, (100, 2)) * [1.0, 0.5]
    x0 = np.array([0.0, 0.5, 0.0, 0.0])
    mj = arm_mjcf.simulate(params, x0, taus, dt=0.01, timestep=1e-3)
    ours = np.asarray(arm.rollout(x0, taus, params, 0.01))
    err = np.abs(mj[:, :2] - ours[:, :2]).max()
    assert err <= 2e-6
    assert err > 1e-9  # the dt = 0.01 s truncation error is really there (not the same computation)


def test_kinematics_and_gravity_match_mujoco(x64):
    params = PARAMS[1]
    m = arm_mjcf.model(params)
    d = mujoco.MjData(m)
    for q in ([0.0, 0.0], [0.7, 1.2], [-0.5, 2.4]):
        d.qpos[:], d.qvel[:] = q, 0.0
        mujoco.mj_forward(m, d)
        _, hand = arm.forward_kinematics(jnp.asarray(q), params)
        np.testing.assert_allclose(d.site_xpos[0][[0, 2]], hand, atol=1e-12)
        np.testing.assert_allclose(d.qfrc_bias, arm.gravity_torque(jnp.asarray(q), params), atol=1e-12)
    with pytest.raises(ValueError, match="whole number"):
        arm_mjcf.simulate(params, np.zeros(4), np.zeros((1, 2)), dt=0.0105, timestep=1e-3)
