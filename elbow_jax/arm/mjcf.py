"""The two-link arm as a MuJoCo model, for validation and as the CPU simulator peer.

:func:`mjcf` writes the MJCF of an :class:`~elbow_jax.arm.model.ArmParams`: two hinges about
-y (so that, as in :mod:`elbow_jax.arm.model`, a positive angle swings the arm forward, +x,
from hanging straight down along -z), each link's mass at its COM with ``diaginertia``
about the COM, joint damping and stiffness (``springref`` = rest angle), one motor per
joint (gear 1, unlimited), gravity, no geoms and no contacts, MuJoCo's classical RK4.
``mujoco`` is optional and imported only when a function runs.
"""

from __future__ import annotations

import numpy as np

from elbow_jax.arm.model import ArmParams


def mjcf(params: ArmParams = ArmParams(), timestep: float = 1e-3) -> str:
    """MJCF XML of the arm (SI units; ``timestep`` in s)."""
    p = {k: float(v) for k, v in vars(params).items()}
    return f"""
<mujoco model="two_link_arm">
  <compiler angle="radian"/>
  <option timestep="{timestep!r}" integrator="RK4" gravity="0 0 {-p['gravity']!r}">
    <flag contact="disable" constraint="disable"/>
  </option>
  <worldbody>
    <body name="upper_arm">
      <joint name="shoulder" type="hinge" axis="0 -1 0" damping="{p['b1']!r}"
             stiffness="{p['k1']!r}" springref="{p['q1_rest']!r}"/>
      <inertial pos="0 0 {-p['lc1']!r}" mass="{p['m1']!r}" diaginertia="{p['I1']!r} {p['I1']!r} {p['I1']!r}"/>
      <body name="forearm_hand" pos="0 0 {-p['l1']!r}">
        <joint name="elbow" type="hinge" axis="0 -1 0" damping="{p['b2']!r}"
               stiffness="{p['k2']!r}" springref="{p['q2_rest']!r}"/>
        <inertial pos="0 0 {-p['lc2']!r}" mass="{p['m2']!r}" diaginertia="{p['I2']!r} {p['I2']!r} {p['I2']!r}"/>
        <site name="hand" pos="0 0 {-p['l2']!r}"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="shoulder" joint="shoulder" gear="1"/>
    <motor name="elbow" joint="elbow" gear="1"/>
  </actuator>
</mujoco>
"""


def model(params: ArmParams = ArmParams(), timestep: float = 1e-3):
    """A compiled ``mujoco.MjModel`` of :func:`mjcf`."""
    import mujoco

    return mujoco.MjModel.from_xml_string(mjcf(params, timestep))


def simulate(params: ArmParams, x0, taus, dt: float = 0.01, timestep: float = 1e-3) -> np.ndarray:
    """MuJoCo trajectory under zero-order-hold torques ``taus`` ((T, 2), N·m, each held ``dt`` s).

    ``dt`` must be a whole number of ``timestep``. Returns ``(T + 1, 4)`` states
    ``[q1, q2, q̇1, q̇2]`` (rad, rad/s), ``x0`` first, in float64.
    """
    import mujoco

    substeps = int(round(dt / timestep))
    if substeps < 1 or abs(substeps * timestep - dt) > 1e-12 * dt:
        raise ValueError(f"dt={dt} must be a whole number of timestep={timestep}")
    m = model(params, timestep)
    d = mujoco.MjData(m)
    x0 = np.asarray(x0, np.float64)
    d.qpos[:], d.qvel[:] = x0[:2], x0[2:]
    out = [x0.copy()]
    for tau in np.asarray(taus, np.float64):
        d.ctrl[:] = tau
        mujoco.mj_step(m, d, nstep=substeps)
        out.append(np.concatenate([d.qpos, d.qvel]))
    return np.stack(out)
