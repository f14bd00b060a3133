# %% [markdown]
# # 01 · The elbow model
#
# The forearm and hand swing about the elbow as a damped pendulum,
#
# $$I\,\ddot\theta + b\,\dot\theta + m g l \sin\theta = \tau,$$
#
# with the paper's values $I = 1$ kg·m², $b = 2$ N·m·s/rad, $m = 1$ kg, $l = 0.2$ m, $g = 9.81$ m/s²
# ($\theta$ in rad from hanging down, $\tau$ in N·m). `elbow_jax.dynamics` holds this model as pure JAX
# functions, so the same code can be simulated, vmapped over patients and differentiated. This notebook:
# step responses, the phase portrait, integrator accuracy against scipy, gradients and Jacobians, and a
# population of patients in one `vmap`.

# %%
import os

FAST = os.environ.get("ELBOW_NB_FAST") == "1"  # the tests set this: smaller sizes, same story

import jax

jax.config.update("jax_enable_x64", True)  # float64 here, to see integrator errors down to 1e-13
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
import scipy.linalg
from scipy.integrate import solve_ivp

from elbow_jax import dynamics
from elbow_jax.dynamics import ElbowParams

arm = ElbowParams()
mgl = arm.mass * arm.gravity * arm.length
print(arm)
print(f"gravity torque m·g·l = {mgl:.3f} N·m, small-angle natural frequency = "
      f"{dynamics.natural_frequency(arm):.3f} rad/s")

# %% [markdown]
# ## Step responses
#
# A constant torque from rest. Below $mgl$ the arm settles at the static equilibrium
# $\theta^* = \arcsin(\tau / mgl)$ (dotted); above it, gravity cannot hold the arm and it goes over the
# top. One `vmap` over the torque runs all five.

# %%
dt, n_steps = 0.01, 1000
torques = jnp.array([0.5, 1.0, 1.5, 1.8, 2.5])
step_response = jax.vmap(lambda tau: dynamics.rollout(jnp.zeros(2), jnp.full(n_steps, tau), arm, dt))
xs = step_response(torques)  # (5, T + 1, 2)
t = np.arange(n_steps + 1) * dt

fig, ax = plt.subplots(figsize=(7, 3.5))
for tau, x in zip(np.asarray(torques), np.asarray(xs)):
    (line,) = ax.plot(t, x[:, 0], label=f"τ = {tau:.1f} N·m")
    if tau < mgl:
        ax.axhline(np.arcsin(tau / mgl), color=line.get_color(), ls=":")
ax.set(xlabel="t (s)", ylabel="θ (rad)", ylim=(-0.1, 4.0),
       title="Step responses from rest (dotted: arcsin(τ / mgl))")
ax.legend(loc="upper left")
plt.show()
for tau, x in zip(np.asarray(torques), np.asarray(xs)):
    if tau < mgl:
        print(f"τ = {tau:.1f}: θ(10 s) = {x[-1, 0]:.4f} rad, arcsin(τ/mgl) = {np.arcsin(tau / mgl):.4f} rad")

# %% [markdown]
# ## Phase portrait
#
# Free motion ($\tau = 0$) from a grid of initial states: `rollout` takes a batch of initial states
# directly (shape `(N, 2)`, torques `(T, N)`). Every trajectory converges to the stable focus at
# $\theta = 0$; the saddles at $\pm\pi$ separate the swings that go over the top. Damping only removes
# energy, $\dot E = -b\dot\theta^2 \le 0$, which the right panel checks.

# %%
n_grid = 7 if FAST else 13
theta0, omega0 = np.meshgrid(np.linspace(-3.0, 3.0, n_grid), np.linspace(-6.0, 6.0, n_grid))
x0 = jnp.stack([theta0.ravel(), omega0.ravel()], axis=-1)
free = dynamics.rollout(x0, jnp.zeros((500, x0.shape[0])), arm, 0.01)  # (T + 1, N, 2)
energy = dynamics.mechanical_energy(free, arm)

field_th, field_om = np.meshgrid(np.linspace(-4.5, 4.5, 31), np.linspace(-8, 8, 31))
field = dynamics.derivative(jnp.stack([field_th, field_om], -1), 0.0, arm)
fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
ax1.streamplot(field_th, field_om, np.asarray(field[..., 0]), np.asarray(field[..., 1]), color="0.85")
ax1.plot(free[:, :, 0], free[:, :, 1], lw=0.8)
ax1.plot([0, -np.pi, np.pi], [0, 0, 0], "k*", ms=10)
ax1.set(xlabel="θ (rad)", ylabel="θ̇ (rad/s)", xlim=(-4.5, 4.5), ylim=(-8, 8), title="Phase portrait, τ = 0")
ax2.plot(np.arange(501) * 0.01, energy, lw=0.8)
ax2.set(xlabel="t (s)", ylabel="E (J)", title="Mechanical energy only decreases")
plt.show()
print("largest energy increase over one step:", float(jnp.max(jnp.diff(energy, axis=0))), "J")

# %% [markdown]
# ## Integrator accuracy against scipy
#
# The reference is scipy's DOP853 at tolerance 1e-13 on the same ODE, written here in plain numpy so
# that it shares no code with `elbow_jax`. The error of the state after 2 s falls as $dt^1$ for
# explicit and semi-implicit Euler and as $dt^4$ for RK4 (the default): at the env's $dt = 0.02$ s RK4
# is millions of times more accurate than Euler.

# %%
TAU, T_END = 1.5, 2.0
x_start = np.array([0.3, 2.0])


def elbow_ode(t, x):  # independent of elbow_jax
    theta, omega = x
    return [omega, (TAU - arm.damping * omega - mgl * np.sin(theta)) / arm.inertia]


reference = solve_ivp(elbow_ode, (0.0, T_END), x_start, method="DOP853", rtol=1e-13, atol=1e-13).y[:, -1]
dts = [0.1, 0.05, 0.02, 0.01] if FAST else [0.1, 0.05, 0.02, 0.01, 0.005, 0.002, 0.001]
errors = {
    name: [float(jnp.linalg.norm(
        dynamics.rollout(x_start, jnp.full(round(T_END / h), TAU), arm, h, name)[-1] - reference))
        for h in dts]
    for name in dynamics.INTEGRATORS
}
fig, ax = plt.subplots(figsize=(6, 4))
for name, err in errors.items():
    order = np.polyfit(np.log(dts), np.log(err), 1)[0]
    ax.loglog(dts, err, "o-", label=f"{name} (slope {order:.2f})")
ax.axvline(0.02, color="0.6", ls=":")
ax.set(xlabel="dt (s)", ylabel="|x(2 s) - scipy| ", title="Integrator error against scipy DOP853")
ax.legend()
plt.show()
print({name: f"{err[dts.index(0.02)]:.2e}" for name, err in errors.items()}, "at dt = 0.02 s")

# %% [markdown]
# ## Gradients and Jacobians
#
# Every function is differentiable in the state, the torque and every field of `ElbowParams`. The
# sensitivity of the angle after 2 s of a 1 N·m push to each physical parameter, by `jax.grad`
# through the whole rollout, against central finite differences:

# %%
push = jnp.full(200, 1.0)
final_angle = jax.jit(lambda p: dynamics.rollout(jnp.zeros(2), push, p, 0.01)[-1, 0])
grads = jax.jit(jax.grad(final_angle))(arm)
print(f"{'parameter':>9} {'jax.grad':>12} {'finite diff':>12}")
for name in ("inertia", "damping", "mass", "length", "gravity"):
    h = 1e-6 * getattr(arm, name)
    fd = (final_angle(arm.replace(**{name: getattr(arm, name) + h}))
          - final_angle(arm.replace(**{name: getattr(arm, name) - h}))) / (2 * h)
    print(f"{name:>9} {float(getattr(grads, name)):12.6f} {float(fd):12.6f}")

# %% [markdown]
# `jax.jacfwd` of one step gives the discrete-time linearisation $x_{k+1} \approx A x_k + B \tau_k$
# used by LQR. At rest it must equal the exact discretisation of the continuous linear model,
# $A = e^{A_c dt}$, up to RK4's $O(dt^5)$ error (checked with `scipy.linalg.expm`). The sensitivity of
# the whole trajectory to each parameter is one more `jacfwd`.

# %%
dt = 0.02
A = jax.jacfwd(dynamics.step, argnums=0)(jnp.zeros(2), 0.0, arm, dt)
B = jax.jacfwd(dynamics.step, argnums=1)(jnp.zeros(2), 0.0, arm, dt)
A_c = np.array([[0.0, 1.0], [-mgl / arm.inertia, -arm.damping / arm.inertia]])
B_c = np.array([[0.0], [1.0 / arm.inertia]])
exact = scipy.linalg.expm(np.block([[A_c, B_c], [np.zeros((1, 3))]]) * dt)
print("A =", np.asarray(A).round(6).tolist(), " B =", np.asarray(B).round(6).tolist())
print("max |A - expm|, |B - exact| =", float(np.abs(A - exact[:2, :2]).max()), float(np.abs(B - exact[:2, 2]).max()))

sens = jax.jit(jax.jacfwd(lambda p: dynamics.rollout(jnp.zeros(2), push, p, 0.01)[:, 0]))(arm)
fig, ax = plt.subplots(figsize=(7, 3.5))
for name in ("inertia", "damping", "mass", "length"):
    ax.plot(np.arange(201) * 0.01, getattr(sens, name), label=f"∂θ/∂{name}")
ax.set(xlabel="t (s)", ylabel="sensitivity (rad per unit)", title="Trajectory sensitivity to each parameter, 1 N·m push")
ax.legend()
plt.show()

# %% [markdown]
# ## A population of patients, one `vmap`
#
# Patients differ. Draw $I, b, m, l$ log-normally (15 % spread) around the nominal arm, push every one
# with the same 1 N·m and simulate the whole population as one jitted, vmapped call (the fields of
# `ElbowParams` carry the batch axis). Each settles at its own $\arcsin(\tau / m_i g l_i)$, unless its
# $m_i g l_i$ is below 1 N·m (a rare light, short forearm), and then it goes over the top.

# %%
n_patients = 64 if FAST else 4096
scale = jnp.exp(0.15 * jax.random.normal(jax.random.PRNGKey(0), (4, n_patients)))
patients = ElbowParams(inertia=arm.inertia * scale[0], damping=arm.damping * scale[1],
                       mass=arm.mass * scale[2], length=arm.length * scale[3],
                       gravity=jnp.full(n_patients, arm.gravity))
simulate = jax.jit(jax.vmap(lambda p: dynamics.rollout(jnp.zeros(2), jnp.full(1500, 1.0), p, 0.01)[:, 0]))
thetas = np.asarray(simulate(patients))  # (n_patients, T + 1)
patient_mgl = np.asarray(patients.mass * patients.gravity * patients.length)
holds = patient_mgl > 1.0  # below 1 N·m gravity cannot balance the 1 N·m push
equilibrium = np.arcsin(1.0 / patient_mgl[holds])

t = np.arange(1501) * 0.01
fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
lo, mid, hi = np.percentile(thetas, [5, 50, 95], axis=0)
ax1.fill_between(t, lo, hi, alpha=0.3, label="5-95 %")
ax1.plot(t, mid, label="median")
ax1.plot(t, thetas[:20].T, color="0.5", lw=0.4)
ax1.set(xlabel="t (s)", ylabel="θ (rad)", ylim=(-0.05, 1.6), title=f"{n_patients} patients, τ = 1 N·m")
ax1.legend()
ax2.plot(equilibrium, thetas[holds, -1], ".", ms=3)
ax2.plot([equilibrium.min(), equilibrium.max()], [equilibrium.min(), equilibrium.max()], "k--", lw=0.8)
ax2.set(xlabel="arcsin(τ / m g l) (rad)", ylabel="θ(15 s) (rad)", title="Each patient settles at its own equilibrium")
plt.show()
gap = np.abs(thetas[holds, -1] - equilibrium)
print(f"|θ(15 s) - arcsin(τ/mgl)|: median {np.median(gap):.1e} rad, max {gap.max():.1e} rad (the slowest: weak gravity); "
      f"{np.sum(~holds)} of {n_patients} patients have m g l < 1 N·m and go over the top")
