# %% [markdown]
# # 03 · System identification, then control with the identified model
#
# A new patient straps into the exoskeleton. The controller knows only the nominal arm (the paper's);
# the patient is heavier, with a longer forearm and less damping. We record 10 s of the patient's elbow
# angle (0.5° sensor noise) under random torque steps, fit $I$, $b$ and $m\,l$ (plus a constant torque
# bias) by gradient descent through `dynamics.rollout` with `elbow_jax.controllers.sysid`, and then track a
# flexion-extension cycle with computed torque using the nominal model and using the identified one.

# %%
import os

FAST = os.environ.get("ELBOW_NB_FAST") == "1"  # the tests set this: smaller sizes, same story

import time

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

from elbow_jax import controllers
from elbow_jax.env import evaluate
from elbow_jax.controllers import sysid
from elbow_jax.dynamics import ElbowParams
from elbow_jax.env import EnvParams
from elbow_jax.env.references import Sinusoid

nominal = ElbowParams()  # what the controller is told: the paper's arm
patient = ElbowParams(inertia=1.35, damping=1.3, mass=1.5, length=0.22)  # the truth, unknown to the fit
bias = 0.15  # N·m, e.g. a strap pulling on the forearm, also unknown
truth = {"inertia": patient.inertia, "damping": patient.damping,
         "mass_length": patient.mass * patient.length, "bias": bias}
print(truth)

# %% [markdown]
# ## The recording
#
# 10 s at 50 Hz (the control period, $dt = 0.02$ s): a torque level drawn uniformly in ±5 N·m every
# half second, and the measured angle with 0.5° of Gaussian noise. `simulate_recording` integrates the
# true patient with four RK4 sub-steps per sample, so the fit is not handed its own simulator.

# %%
dt, n_steps = 0.02, 500
key_tau, key_noise, key_validation = jax.random.split(jax.random.PRNGKey(2024), 3)
torque = sysid.random_steps(key_tau, n_steps, hold_steps=25, torque_max=5.0)
rec = sysid.simulate_recording(key_noise, patient, torque, dt, noise_deg=0.5, bias=bias)

t = np.arange(n_steps + 1) * dt
fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 4.5), sharex=True)
ax1.step(t[:-1], torque, where="post")
ax1.set(ylabel="τ (N·m)", title="Excitation and recorded response")
ax2.plot(t, rec.theta, ".", ms=2, label="measured (0.5° noise)")
ax2.plot(t, rec.x_true[:, 0], lw=1, label="true")
ax2.set(xlabel="t (s)", ylabel="θ (rad)")
ax2.legend(loc="upper right")
plt.show()

# %% [markdown]
# ## Identification
#
# Start from the nominal arm ($m\,l$ 39 % low, $b$ 54 % high) and no bias. The recording is cut into
# 0.4 s windows, each simulated from its own free initial state; L-BFGS first fits the windows
# independently (a nearly quadratic loss, hence robust from a poor guess) and then joins them with a
# continuity penalty (the information of the whole 10 s). Standard errors come from the Gauss-Newton
# Hessian $J^\top J / \hat\sigma^2$.

# %%
start = time.perf_counter()
fit = sysid.fit(dt, rec.theta, rec.tau, init=nominal, fit_bias=True)
jax.block_until_ready(fit.stderr)
print(f"fit in {time.perf_counter() - start:.1f} s (including compilation); "
      f"residual σ = {np.rad2deg(float(fit.sigma)):.3f}°\n")
initial = {"inertia": nominal.inertia, "damping": nominal.damping,
           "mass_length": nominal.mass * nominal.length, "bias": 0.0}
print(f"{'':>12} {'true':>8} {'initial':>8} {'estimate':>9} {'± stderr':>9} {'error':>8}")
for name in sysid.NAMES:
    est, se = float(fit.estimate[name]), float(fit.stderr[name])
    err = (est - truth[name]) / truth[name]
    print(f"{name:>12} {truth[name]:8.4f} {initial[name]:8.4f} {est:9.4f} {se:9.4f} {100 * err:+7.2f}%")

fig, ax = plt.subplots(figsize=(6, 3))
ax.semilogy(np.rad2deg(np.sqrt(np.asarray(fit.loss_history))))  # sqrt of the loss: RMS residual + gaps
ax.set(xlabel="L-BFGS step (three stages: continuity weight 0, 1e2, 1e4)", ylabel="√loss (°)",
       title="Fit progress")
plt.show()

# %% [markdown]
# ## Does the identified model predict?
#
# A fresh excitation the fit has never seen (a multisine), simulated open loop from the same initial
# state by the true patient, the nominal model and the identified model (with its bias).

# %%
validation = sysid.multisine(key_validation, n_steps, dt, torque_max=4.0)
true_run = sysid.simulate_recording(key_validation, patient, validation, dt, noise_deg=0.0, bias=bias).x_true
nominal_run = sysid.simulate_recording(key_validation, nominal, validation, dt, noise_deg=0.0).x_true
identified_run = sysid.simulate_recording(key_validation, fit.params, validation, dt, noise_deg=0.0,
                                          bias=fit.estimate["bias"]).x_true
fig, ax = plt.subplots(figsize=(9, 3.5))
ax.plot(t, true_run[:, 0], "k", lw=2, label="patient")
for name, run in (("nominal model", nominal_run), ("identified model", identified_run)):
    rms = float(jnp.sqrt(jnp.mean((run[:, 0] - true_run[:, 0]) ** 2)))
    ax.plot(t, run[:, 0], label=f"{name} (RMS error {np.rad2deg(rms):.2f}°)")
ax.set(xlabel="t (s)", ylabel="θ (rad)", title="Open-loop prediction on a fresh multisine")
ax.legend()
plt.show()

# %% [markdown]
# ## Control with the identified model
#
# Computed torque (`controllers.computed_torque`, bandwidth 8 rad/s) cancels the model's dynamics and
# places the error poles; it is only as good as its model. Track $\theta_d = 1 + 0.6\sin(2\pi t / 4)$ on
# the true patient (the strap's bias acting as an unseen disturbance torque), starting on the
# reference, within ±5 N·m. With the nominal model the gravity and inertia mismatch leaves a periodic
# error of more than a degree; with the identified model, which also subtracts the identified bias, the
# error is as small as the oracle's (told the true parameters and bias).

# %%
def compensated(policy, bias_Nm):
    """``policy`` with a known bias torque (N·m) subtracted from its output."""
    def act(carry, obs, state, params):
        tau, carry = policy.act(carry, obs, state, params)
        return tau - bias_Nm, carry
    return evaluate.Policy(policy.init, act)


ref = Sinusoid(offset=1.0, amplitude=0.6, period=4.0)
start_speed = float(ref(0.0)[1])
task = EnvParams(physics=patient, reference=ref, max_steps_in_episode=200 if FAST else 500,
                 theta0_low=1.0, theta0_high=1.0, theta_dot0_low=start_speed, theta_dot0_high=start_speed)
policies = {
    "nominal": controllers.computed_torque(model=nominal),
    "identified": compensated(controllers.computed_torque(model=fit.params), fit.estimate["bias"]),
    "oracle": compensated(controllers.computed_torque(model=patient), bias),
}
runs = {}
for name, policy in policies.items():
    traj = evaluate.rollout(policy, task, jax.random.PRNGKey(0), disturbance=lambda t_s: bias + 0.0 * t_s)
    runs[name] = (traj, evaluate.metrics(traj))

fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
traj = runs["nominal"][0]
ax1.plot(traj["time"], traj["theta_d"], "k--", lw=1, label="reference")
for name, (traj, _) in runs.items():
    ax1.plot(traj["time"], traj["theta"], label=name)
    ax2.plot(traj["time"], np.rad2deg(traj["error"]), label=name)
ax1.set(ylabel="θ (rad)", title="Computed-torque tracking on the patient")
ax2.set(xlabel="t (s)", ylabel="e (°)")
ax1.legend(loc="upper right")
plt.show()
print(f"{'model':>10} {'MSTE (rad²)':>12} {'max |e| (°)':>12} {'Σ|τ| (N·m)':>11}")
for name, (traj, m) in runs.items():
    print(f"{name:>10} {float(m['mste']):12.2e} {np.rad2deg(float(jnp.max(jnp.abs(traj['error'])))):12.3f} "
          f"{float(m['sum_abs_tau']):11.1f}")
