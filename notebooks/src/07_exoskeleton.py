# %% [markdown]
# # 07 · From the ideal loop to the exoskeleton
#
# Notebook 05 trained one controller for many movements and patients, in an ideal loop: the policy reads the true
# θ and θ̇ and its torque reaches the joint at once. A real elbow exoskeleton has an encoder of finite resolution, a
# velocity estimated from it, one step of computation delay, a series-elastic actuator with a 3.7 Hz bandwidth, a
# torque-rate limit and friction no controller models (`--exo`, `elbow_jax.env.exo`). This notebook switches that
# realism on for a controller trained without it, trains one with it, sets tuned classical controllers beside it,
# measures robustness margins, and shows the deployed controller's safety envelope stopping a bad policy.

# %%
import os

FAST = os.environ.get("ELBOW_NB_FAST") == "1"  # the tests set this: tiny budgets, same story

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Markdown, display

from elbow_jax import agents, dynamics
from elbow_jax.agents import tuned
from elbow_jax.cli import task_flags
from elbow_jax.controllers import tuned_laws
from elbow_jax.deploy import Controller, safety
from elbow_jax.env import patients
from elbow_jax.evaluation import exo_suite, margins, rehab

# %% [markdown]
# ## A controller trained in the ideal loop
#
# APG over the movement repertoire and ±30 % patients, with the reference's rates and ∫e in the observation and a
# small torque-rate cost (`--beta-rate 4e-5`), exactly as the ideal-loop rehabilitation controller of notebook 05
# (`python train.py --agent apg --task mixed --patients 0.3 --obs rates --integral 0.05:0.1 --beta-rate 4e-5`).

# %%
apg = agents.get("apg")
# FAST: notebook 05's ∫e clip and band (static env options), so that the ideal-loop training is its compiled program
FLAGS = dict(task="mixed", patients="0.3", obs="rates", integral="0.02:0.05" if FAST else "0.05:0.1")
ITERS = 4 if FAST else 1500


def train_apg(**flags):
    env_kw, changes = task_flags.env_options_from_flags(**FLAGS, **flags)
    config = apg.config(n_episodes=ITERS, env_options=tuple(sorted(env_kw.items())))
    hp = apg.make_hparams(config, beta_rate=4e-5, **changes)
    state, _ = jax.jit(apg.make_train(config)[0])(jax.random.key(0), hp)
    return apg.policy(state, config, which="best"), apg.make_env(config), hp


ideal_policy, ideal_env, ideal_hp = train_apg()

# %% [markdown]
# ## What breaks when the realism is switched on
#
# The same held-out sinusoids, first in the ideal loop, then under the exoskeleton (`exo_suite.exo_params`: the
# preset with each device value drawn within ±20 %, the suite's held-out seed). The ideal-trained policy does not
# observe the pending torque of the extra delay step, so that step is added outside it (`margins.perturbed`, what the
# delay margin does). Σ|Δτ| is the torque's total variation per episode (N·m), the last column the fraction of its
# power above 5 Hz.

# %%
N = 4 if FAST else 200
FAMILY = "sinusoids"
population = patients.uniform(0.3)
ideal_base = rehab.suite_base(ideal_hp.env)
exo_base = exo_suite.exo_params(ideal_base)
SEED = exo_suite.EXO_SUITE_SEED


def evaluate(env, factory, base, keep=1):
    params, states = rehab.draw_episodes(FAMILY, N, base, population, SEED, env)
    return rehab.run_policy(env, factory, params, states, seed=SEED, keep=keep)


delayed = lambda params, state0: margins.perturbed(ideal_policy, 1, 0.0, 1)
runs = {"ideal-trained, ideal loop": evaluate(ideal_env, rehab.fixed(ideal_policy), ideal_base),
        "ideal-trained, --exo": evaluate(ideal_env, delayed, exo_base)}


def summary(runs):
    lines = ["| controller | median RMS after 2 s (rad) | success | median Σ|Δτ| (N·m) | power > 5 Hz |",
             "|---|---:|---:|---:|---:|"]
    for name, (m, _) in runs.items():
        lines.append(f"| {name} | {np.median(m['rms_after_2s']):.3g} | {m['success'].mean():.2f} | "
                     f"{np.median(m['sum_abs_dtau']):.3g} | {np.median(m['power_above_5hz']):.3f} |")
    return "\n".join(lines)


display(Markdown(summary(runs)))

# %% [markdown]
# ## Training with the preset
#
# `--exo --exo-spread 0.2`: the same learner, observation and reward, trained through the device it will drive
# (its observation now carries the pending torque of the delay step). Evaluated on the same held-out episodes and
# devices.

# %%
exo_policy, exo_env, exo_hp = train_apg(exo="on", exo_spread=0.2)
runs["exo-trained, --exo"] = evaluate(exo_env, rehab.fixed(exo_policy), exo_base)
display(Markdown(summary(runs)))

t = np.arange(runs["ideal-trained, --exo"][1]["torque"].shape[1]) * ideal_hp.env.dt
fig, (left, right) = plt.subplots(1, 2, figsize=(13, 3.5))
for name, (_, traj) in runs.items():
    left.plot(t, traj["torque"][0], label=name, lw=1)
left.set(title="Motor torque on one held-out sinusoid", xlabel="t (s)", ylabel="τ (N·m)")
left.legend(fontsize=8)
names = list(runs)
right.bar(names, [np.median(m["sum_abs_dtau"]) for m, _ in runs.values()], color=["C0", "C1", "C2"])
right.set(title="Torque variation per episode (median Σ|Δτ|)", ylabel="Σ|Δτ| (N·m)")
right.tick_params(axis="x", labelsize=8)
plt.tight_layout()
plt.show()

# %% [markdown]
# ## Tuned classical controllers
#
# A fair contest needs classical controllers tuned on the same distribution with the same budget:
# `train.py --agent pid|ct_integral|impedance` tunes a law's few log-gains by gradient through the simulator with
# APG's loop, on the same movements, patients, device and reward (`elbow_jax.agents.tuned`). The laws read the
# sensor, as the learner does. The exo suite sets them beside the paper-tuned PID (`pid_paper`, the same sensor)
# and the computed torque that knows each patient's true model (`computed_torque_true`). (With `ELBOW_NB_FAST=1`
# only the PID is tuned, for a few iterations, and set beside the learner alone: fewer compiles, same story.)

# %%
TUNE_ITERS = 2 if FAST else 300
tuned_envs, tuned_policies, tuned_gains = {}, {}, {}
for law in ("pid",) if FAST else tuned_laws.LAWS:
    env_kw, changes = task_flags.env_options_from_flags(task="mixed", patients="0.3", exo="on", exo_spread=0.2)
    config = tuned.TunedConfig(law=law, n_episodes=TUNE_ITERS, env_options=tuple(sorted(env_kw.items())))
    hp = tuned.make_hparams(config, **changes)
    state, _ = jax.jit(tuned.make_train(config)[0])(jax.random.key(0), hp)
    log_gains = tuned.select_params(state, "best")
    tuned_policies[f"{law}_tuned"] = tuned.policy_from_saved(log_gains, config)
    tuned_envs[f"{law}_tuned"] = tuned.make_env(config)
    tuned_gains[law] = tuned.gains(log_gains, config)
for law, g in tuned_gains.items():
    print(law, ", ".join(f"{k} {v:.3g} {tuned_laws.units(law, k)}" for k, v in g.items()))

policies = {"apg_exo": rehab.fixed(exo_policy), **{k: rehab.fixed(p) for k, p in tuned_policies.items()}}
rows, _ = exo_suite.run(policies, envs={"apg_exo": exo_env, **tuned_envs}, n_patients=N, base=ideal_base,
                        families=(FAMILY,) if FAST else rehab.SUITE_FAMILIES,
                        builtins=() if FAST else ("pid", "computed_torque_true"), n_oracle=0)
display(Markdown(rehab.format_table(rows)))

# %% [markdown]
# ## Robustness margins
#
# The margins classical control reports, measured in closed loop on a fixed held-out subset: the largest extra
# delay (steps), extra lag (s) and patient mass error before success drops below 99 % or the median RMS doubles
# (`elbow_jax.evaluation.margins`; `≥` when nothing on the grid fails). One compiled program per controller serves
# every axis and family. (With `ELBOW_NB_FAST=1`: the tuned PID alone, on small grids.)

# %%
grids = ({"delay_steps": (0, 1, 2, 4, 8), "lag_s": (0.0, 0.05, 0.2), "mass_pct+": (0.0, 50.0, 200.0)} if FAST
         else {"delay_steps": tuple(range(0, 16)), "lag_s": margins.GRIDS["lag_s"],
               "mass_pct+": margins.GRIDS["mass_pct+"]})
contestants = {"pid_tuned": (policies["pid_tuned"], tuned_envs["pid_tuned"])}
if not FAST:  # FAST: one compile
    contestants["apg_exo"] = (policies["apg_exo"], exo_env)
margin_rows = []
for name, (factory, env) in contestants.items():
    margin_rows += margins.margins({name: factory}, base=exo_suite.exo_params(ideal_base), env=exo_suite.exo_env(env),
                                   n_per_family=2 if FAST else 64, families=("steps", FAMILY), axes=tuple(grids),
                                   grids=grids, seed=SEED)
display(Markdown(margins.format_table(margin_rows)))

fig, axes = plt.subplots(1, len(grids), figsize=(4.2 * len(grids), 3.2))
for ax, axis in zip(axes, grids):
    for r in (r for r in margin_rows if r["axis"] == axis):
        ax.plot(r["grid"], np.asarray(r["median_rms"]) / r["median_rms"][0], marker=".", label=r["controller"])
    ax.axhline(margins.RMS_FACTOR, ls="--", c="gray", lw=0.8)
    ax.set(title=f"Median RMS vs extra {axis}", xlabel=f"{axis} ({margins.UNITS[axis]})", ylabel="RMS / nominal",
           yscale="log")
axes[0].legend(fontsize=8)
plt.tight_layout()
plt.show()

# %% [markdown]
# ## The safety envelope stops a bad policy
#
# Every exported 1-DOF controller carries a safety envelope (`elbow_jax.deploy.safety`, the same in NumPy, ONNX and
# C): a range-of-motion guard ramped over the last 0.2 rad before each joint limit (0 and 2.6 rad), a velocity fault,
# a torque-rate limit (100 N·m/s: 2 N·m per 0.02 s step) and a watchdog. Two deliberately bad policies, written as
# pure-law specs (no layers, only the spec's feed-forward), drive the paper's patient in closed loop through the
# NumPy runtime (`Controller`): one pushes +5 N·m into the upper limit, one alternates ±5 N·m every step (it reads a
# ±1 phase that the loop appends to the observation).

# %%
DT_S, THETA_D_RAD = 0.02, np.pi / 4
PLANT = jax.jit(lambda x, tau: dynamics.step(x, tau, dynamics.ElbowParams(), DT_S))


def bad_spec(kind, with_safety):
    names = ["theta_rad", "theta_dot_rad_s", "error_rad", "phase"]
    W, b = np.zeros((4, 1)), np.zeros(1)
    if kind == "alternate":
        W[3, 0] = 1e3  # ±1e3 N·m before the ±5 N·m clamp
    else:
        b[0] = 1e3
    lim = np.array([5.0])
    return {"format": "elbow_jax.controller/1", "learner": kind, "env": "elbow", "obs_dim": 4, "action_dim": 1,
            "obs_names": names, "obs_mean": None, "obs_std": None, "layers": [],
            "feedforward": {"W": W, "b": b, "gravity": None},
            "head": {"kind": "clip", "low_Nm": -lim, "high_Nm": lim}, "torque_low_Nm": -lim, "torque_high_Nm": lim,
            "obs_low": np.full(4, -10.0), "obs_high": np.full(4, 10.0), "metadata": {},
            "safety": {} if with_safety else None}


def closed_loop(ctrl, n_steps=250 if FAST else 500):
    x, thetas, taus = np.zeros(2, np.float32), [0.0], []
    for k in range(n_steps):
        tau = float(ctrl(np.array([x[0], x[1], x[0] - THETA_D_RAD, (-1.0) ** k], np.float32))[0])
        x = np.asarray(PLANT(x, np.float32(tau)))
        thetas.append(float(x[0])), taus.append(tau)
    return np.array(thetas), np.array(taus)


fig, (left, right) = plt.subplots(1, 2, figsize=(13, 3.5))
limits = safety.DEFAULTS["theta_min_rad"], safety.DEFAULTS["theta_max_rad"]
for with_safety in (False, True):
    label = "with the envelope" if with_safety else "bare policy"
    theta, _ = closed_loop(Controller(bad_spec("push_up", with_safety)))
    left.plot(np.arange(theta.size) * DT_S, theta, label=label)
    _, tau = closed_loop(Controller(bad_spec("alternate", with_safety)))
    right.plot(np.arange(40) * DT_S, tau[:40], marker=".", label=label)
    print(f"{label:18s}: push_up max θ {theta.max():.3f} rad (limit {limits[1]}), "
          f"alternate max |Δτ|/dt {np.abs(np.diff(tau)).max() / DT_S:.0f} N·m/s")
for lim in limits:
    left.axhline(lim, ls="--", c="gray", lw=0.8)
left.set(title="A policy pushing +5 N·m: joint angle", xlabel="t (s)", ylabel="θ (rad)")
right.set(title="A policy alternating ±5 N·m: motor torque", xlabel="t (s)", ylabel="τ (N·m)")
left.legend(), right.legend()
plt.tight_layout()
plt.show()

# %% [markdown]
# Without the envelope the first policy drives the joint far past its 2.6 rad limit and the second swings the full
# 10 N·m every step (500 N·m/s). With it, the first is walled off just inside the range of motion, the second is held
# to 2 N·m per step. `elbow-jax export` puts this envelope into every controller it writes, the tuned classical laws
# (with their gravity compensation, as the spec's feed-forward) included; `verify` checks NumPy, ONNX and C against
# the JAX policy (see the [deploy guide](../docs/guide/deploy.md)).
