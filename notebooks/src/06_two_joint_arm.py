# %% [markdown]
# # 06 · The two-joint shoulder-elbow arm
#
# The paper's future work asks for "more complex upper-limb models". The next one after the 1-DOF elbow
# is the planar two-link arm in the sagittal plane under gravity, shoulder flexion $q_1$ and elbow
# flexion $q_2$ (rad, from hanging straight down):
#
# $$M(q)\,\ddot q + C(q,\dot q)\,\dot q + G(q) + B\dot q + K(q - q_{rest}) = \tau .$$
#
# `elbow_jax.arm` holds it as pure JAX functions (jittable, vmappable, differentiable),
# `elbow_jax.dynamics.anthropometry` gives its segments from body mass and height (Winter's tables),
# `elbow_jax.arm.env.ArmEnv` is the reaching MDP and `elbow_jax.arm.baselines` the classical
# baselines and the trajopt oracle. This notebook: step responses and an energy check, agreement with
# scipy and MuJoCo, subjects, the baselines, a learned reach across subjects and a strobe figure.

# %%
import os
import tempfile
import time
from pathlib import Path

FAST = os.environ.get("ELBOW_NB_FAST") == "1"  # the tests set this: smaller sizes, same story

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
from scipy.integrate import solve_ivp

from elbow_jax import agents, arm
from elbow_jax.dynamics import anthropometry
from elbow_jax.arm import mjcf as arm_mjcf
from elbow_jax.arm import ArmParams
from elbow_jax.arm.env import ArmEnv, ArmEnvParams, physics_of
from elbow_jax.arm import baselines as arm_ctl
from elbow_jax.evaluation.plots import arm as arm_plots

p = ArmParams()
print(p)
print("gravity torque of the straight horizontal arm (q = (π/2, 0)):",
      np.asarray(arm.gravity_torque(jnp.array([np.pi / 2, 0.0]), p)).round(2), "N·m")

# %% [markdown]
# ## Step responses
#
# Constant torques (shoulder, elbow) from rest, hanging down. Under a torque below the static gravity
# load the arm settles where gravity balances it: there $G(q) = \tau$ (dotted lines: the equilibrium
# found by Newton's method on $G(q) - \tau$ with `jax.jacobian`).

# %%
dt, n_steps = 0.01, 300
torques = jnp.array([[3.0, 0.5], [6.0, 1.0], [8.0, 2.0]])
xs = jax.vmap(lambda tau: arm.rollout(jnp.zeros(4), jnp.broadcast_to(tau, (n_steps, 2)), p, dt))(torques)
t = np.arange(n_steps + 1) * dt


@jax.jit  # one compiled Newton loop: run eagerly, its 30 steps of small ops cost ~20x more
def equilibrium(tau, q=jnp.array([0.3, 0.3])):
    newton = lambda _, q: q - jnp.linalg.solve(jax.jacobian(arm.gravity_torque)(q, p), arm.gravity_torque(q, p) - tau)
    return jax.lax.fori_loop(0, 30, newton, q)


fig, axes = plt.subplots(1, 2, figsize=(10, 3.5), sharex=True)
for tau, x in zip(np.asarray(torques), np.asarray(xs)):
    q_eq = np.asarray(equilibrium(jnp.asarray(tau)))
    for j, ax in enumerate(axes):
        (line,) = ax.plot(t, x[:, j], label=f"τ = {tau[0]:.0f}, {tau[1]:.1f} N·m")
        ax.axhline(q_eq[j], color=line.get_color(), ls=":")
axes[0].set(xlabel="t (s)", ylabel="q1 (rad)", title="shoulder")
axes[1].set(xlabel="t (s)", ylabel="q2 (rad)", title="elbow")
axes[0].legend(fontsize=8)
plt.show()

# %% [markdown]
# ## Energy: with B = 0 and K = 0 the free arm conserves it
#
# A free swing (τ = 0) of the undamped arm from a raised start: RK4's energy drift over 5 s against
# the energy's swing between kinetic and potential, and the damped arm's monotone loss.

# %%
with jax.enable_x64(True):
    p64 = jax.tree.map(lambda v: jnp.asarray(v, jnp.float64), p)
    undamped = p64.replace(b1=0.0, b2=0.0, k1=0.0, k2=0.0)
    x0 = jnp.array([1.2, 0.8, 0.0, 0.0])
    free = arm.rollout(x0, jnp.zeros((500, 2)), undamped, 0.01)
    damped = arm.rollout(x0, jnp.zeros((500, 2)), p64, 0.01)
    e_free, e_damped = np.asarray(arm.mechanical_energy(free, undamped)), np.asarray(arm.mechanical_energy(damped, p64))
print(f"undamped: energy drift {np.ptp(e_free):.2e} J over 5 s (energy {e_free[0]:.3f} J); "
      f"damped: loses {e_damped[0] - e_damped[-1]:.3f} J, never gains: {bool(np.all(np.diff(e_damped) <= 1e-12))}")
fig, ax = plt.subplots(figsize=(6, 3))
ax.plot(np.arange(501) * 0.01, e_free - e_free[0], label="B = K = 0")
ax.plot(np.arange(501) * 0.01, e_damped - e_damped[0], label="passive damping")
ax.set(xlabel="t (s)", ylabel="E(t) - E(0) (J)", title="Mechanical energy of the free arm")
ax.legend()
plt.show()

# %% [markdown]
# ## Validation: scipy's DOP853 and MuJoCo
#
# The same torques (random, zero-order hold over 0.01 s) through our RK4 at the env's dt, scipy's
# DOP853 at tight tolerances, and MuJoCo's own rigid-body model of the same arm (`elbow_jax.arm.mjcf`,
# RK4 at 1 ms). Our RK4's global error at dt = 0.01 s is O(dt⁴), a few 1e-6 rad over 1 s for these torques;
# MuJoCo at 1 ms is 10⁴ times more accurate, so it should agree with DOP853 far more closely than with us. The MuJoCo part is
# skipped when `mujoco` is not installed (it is in the test extra).

# %%
rng = np.random.default_rng(0)
taus = rng.uniform(-1.0, 1.0, (100, 2)) * [8.0, 3.0]
x0 = np.array([0.2, 0.5, 0.0, 0.0])
with jax.enable_x64(True):
    ours = np.asarray(arm.rollout(jnp.asarray(x0), jnp.asarray(taus), p64, 0.01))
    f = jax.jit(lambda x, tau: arm.derivative(x, tau, p64))
    ref, x = [x0], x0
    for tau in taus:
        x = solve_ivp(lambda _, y: np.asarray(f(jnp.asarray(y), jnp.asarray(tau))), (0, 0.01), x,
                      method="DOP853", rtol=1e-12, atol=1e-12).y[:, -1]
        ref.append(x)
ref = np.array(ref)
print(f"RK4 (dt 0.01 s) vs DOP853: max |Δq| = {np.abs(ours[:, :2] - ref[:, :2]).max():.1e} rad over 1 s")
try:
    import mujoco  # noqa: F401
except ImportError:
    mj = None
    print("mujoco is not installed: MuJoCo comparison skipped (pip install -e '.[test]')")
else:
    mj = arm_mjcf.simulate(p, x0, taus, dt=0.01, timestep=1e-3)
    print(f"RK4 (dt 0.01 s) vs MuJoCo (RK4, 1 ms): max |Δq| = {np.abs(ours[:, :2] - mj[:, :2]).max():.1e} rad; "
          f"MuJoCo vs DOP853: {np.abs(mj[:, :2] - ref[:, :2]).max():.1e} rad")
fig, ax = plt.subplots(figsize=(7, 3.2))
tt = np.arange(101) * 0.01
for j, name in enumerate(("q1", "q2")):
    ax.plot(tt, ours[:, j], lw=3, alpha=0.5, label=f"{name} elbow-jax")
    ax.plot(tt, ref[:, j], "k:", label=f"{name} DOP853" if j == 0 else None)
    if mj is not None:
        ax.plot(tt, mj[:, j], "--", label=f"{name} MuJoCo")
ax.set(xlabel="t (s)", ylabel="angle (rad)", title="The same torques through three simulators")
ax.legend(fontsize=8, ncol=2)
plt.show()

# %% [markdown]
# ## Subjects from body mass and height
#
# Winter's segment tables: upper arm 2.8 % of body mass, 0.186 of height; forearm + hand 2.2 %,
# 0.146 of height. The env draws body mass in 50-100 kg and height in 1.5-1.95 m per episode
# (`random_subject=True`); the static shoulder load of the horizontal arm spans about 2x.

# %%
for mass, height in ((50.0, 1.5), (75.0, 1.75), (100.0, 1.95)):
    ua, fh = anthropometry.upper_arm(mass, height), anthropometry.forearm_hand(mass, height)
    s = arm.arm_subject(mass, height)
    g = np.asarray(arm.gravity_torque(jnp.array([np.pi / 2, 0.0]), s))
    print(f"{mass:5.0f} kg {height:.2f} m: upper arm {float(ua.mass_kg):.2f} kg {float(ua.length_m):.3f} m, "
          f"forearm+hand {float(fh.mass_kg):.2f} kg {float(fh.length_m):.3f} m; horizontal-arm gravity "
          f"torque {g[0]:.1f} / {g[1]:.1f} N·m")
masses, heights = np.meshgrid(np.linspace(50, 100, 21), np.linspace(1.5, 1.95, 21))
horizontal = jnp.array([np.pi / 2, 0.0])
load = jax.vmap(lambda m, h: arm.gravity_torque(horizontal, arm.arm_subject(m, h))[0])(
    jnp.asarray(masses.ravel()), jnp.asarray(heights.ravel())).reshape(masses.shape)
fig, ax = plt.subplots(figsize=(5, 3.5))
cs = ax.contourf(masses, heights, np.asarray(load), levels=12)
fig.colorbar(cs, label="shoulder gravity torque, arm horizontal (N·m)")
ax.set(xlabel="body mass (kg)", ylabel="height (m)", title="The subjects the env draws")
plt.show()

# %% [markdown]
# ## The baselines across subjects
#
# Joint-space reaching (task 0): a target in [0, π/2] x [0.2, 2.0] rad, a subject per episode,
# 200 steps of 0.01 s, reward $-\|e\|^2 - 10^{-4}\|\tau\|^2$, torques within ±(30, 15) N·m. Every
# controller knows the episode's arm (a perfect model): computed torque, PD + gravity compensation,
# discounted LQR about the target; the oracle is trajopt (L-BFGS on the open-loop torques of that
# subject and target, warm-started from LQR), here on a few episodes (skipped in the fast mode: its
# compile alone takes tens of seconds). Figures: the discounted cost (γ = 0.99).

# %%
params = ArmEnvParams(task=0, random_subject=True).validate()
n_eval = 16 if FAST else 256
keys = jax.random.split(jax.random.PRNGKey(2024), n_eval)


first = {}  # each controller's trajectory of the first episode, from the same program (the strobe figure below)


def costs(policy, name=None, keys=keys):
    def run(k):
        traj = arm_ctl.arm_rollout(policy, params, k)
        return arm_ctl.arm_metrics(traj, 0.99)["discounted_cost"], traj

    cost, trajs = jax.device_get(jax.jit(jax.vmap(run))(keys))
    if name is not None:
        first[name] = jax.tree.map(lambda v: v[0], trajs)
    return np.asarray(cost)


baselines = {"computed torque": arm_ctl.computed_torque(), "PD + gravity": arm_ctl.pd_gravity(),
             "LQR": arm_ctl.lqr(0.99)}
base = {k: costs(v, k) for k, v in baselines.items()}
zero = costs(arm_ctl.open_loop(jnp.zeros((200, 2))))
for k, c in {**base, "zero torque": zero}.items():
    print(f"{k:16s} discounted cost median {np.median(c):7.3f}, vs LQR median x{np.median(c / base['LQR']):.3f}")
if not FAST:
    n_or = 8
    oracle = np.asarray(jax.jit(jax.vmap(lambda k: arm_ctl.arm_trajopt(params, k, 0.99, 200, 100)[1]))(keys[:n_or]))
    for k, c in base.items():
        print(f"{k:16s} vs trajopt oracle (first {n_or} episodes): median x{np.median(c[:n_or] / oracle):.3f}")

# %% [markdown]
# ## A learned reach across subjects
#
# PPO with the continuous (tanh-Gaussian) torque head from `elbow_jax.agents`, unchanged: the env
# gives it its sizes (8 observations, 2 torques). `benchmarks/arm_learning.py` trains it for the full
# budget (512 envs x 20 steps x 300 iterations = 3.1M env steps, about 20 s of one core) over 3 seeds
# against the oracle; here the same run (tiny in the fast mode), evaluated on the same held-out
# episodes as the baselines.

# %%
ppo = agents.get("ppo")
config = ppo.config(env="arm", discrete=False, hidden=(64, 64), n_envs=8 if FAST else 512,
                    rollout_steps=20, n_epochs=4, n_minibatches=8, n_episodes=2 if FAST else 300,
                    steps_per_episode=200, eval_every=2 if FAST else 50)
hp = ppo.make_hparams(config, task=0, random_subject=True, lr=1e-3, gamma=0.99, ent_coef=0.0)
train = jax.jit(ppo.make_train(config)[0])
t0 = time.perf_counter()
compiled = train.lower(jax.random.PRNGKey(0), hp).compile()
t1 = time.perf_counter()
ts, history = jax.block_until_ready(compiled(jax.random.PRNGKey(0), hp))
print(f"compile {t1 - t0:.1f} s, training {time.perf_counter() - t1:.1f} s "
      f"({config.n_episodes * config.n_envs * config.rollout_steps:,} env steps)")
learned = costs(ppo.policy(ts, config, "final"), "PPO")
print(f"PPO discounted cost median {np.median(learned):.3f}, vs LQR median x{np.median(learned / base['LQR']):.3f}, "
      f"vs zero torque x{np.median(learned / zero):.3f}")
fig, ax = plt.subplots(figsize=(6, 3))
ax.plot(np.asarray(history["episode_return"]))
ax.set(xlabel="iteration", ylabel="mean return of the iteration's steps", title="PPO on the arm")
plt.show()

# %%
fig, ax = plt.subplots(figsize=(6, 3.5))
ax.boxplot([c / base["LQR"] for c in (base["computed torque"], base["PD + gravity"], learned, zero)],
           tick_labels=["computed torque", "PD + gravity", "PPO", "zero torque"])
ax.set(yscale="log", ylabel="discounted cost / LQR's (same episode)",
       title=f"{n_eval} held-out episodes, random subjects")
ax.axhline(1.0, color="k", lw=0.8)
plt.show()

# %% [markdown]
# ## A strobe figure of one reach
#
# The arm every 0.29 s of one held-out episode under each controller (`elbow_jax.evaluation.plots.arm.strobe`).

# %%
key = keys[0]
trajs = {k: dict(first[k]) for k in ("PPO", "LQR", "computed torque")}  # episode keys[0], rolled out above
subject = jnp.stack(jax.jit(lambda k: ArmEnv().reset(k, params)[1].subject)(key))  # the episode's arm
hand = jax.jit(lambda target: arm.forward_kinematics(target, physics_of(subject, params))[1])
for k, tr in trajs.items():
    tr["target_hand"] = np.asarray(hand(jnp.asarray(tr["target"])))
path = arm_plots.strobe(trajs, Path(tempfile.mkdtemp()) / "arm_strobe.png")
fig, ax = plt.subplots(figsize=(11, 4))
ax.imshow(plt.imread(path))
ax.axis("off")
plt.show()
