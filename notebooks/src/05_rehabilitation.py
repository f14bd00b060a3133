# %% [markdown]
# # 05 · Rehabilitation: one controller for many movements and many patients
#
# The paper's controller tracks one step (rest to π/4) for one patient. A therapist needs more: steps across
# the range of motion, smooth reaches, cycles, a recorded movement, for patients who differ. This notebook
# draws those tasks and patients per episode, trains one controller over them, and runs the held-out suite
# (`elbow_jax.evaluation.rehab`) against PID, computed torque, LQR and the trajectory-optimization oracle.

# %%
import os

FAST = os.environ.get("ELBOW_NB_FAST") == "1"  # the tests set this: tiny budgets, same story

import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Image, Markdown, display

from elbow_jax.cli import task_flags
from elbow_jax import agents
from elbow_jax.dynamics import anthropometry
from elbow_jax.env import patients
from elbow_jax.evaluation import rehab
from elbow_jax.env import tasks
from elbow_jax.env import ElbowEnv, EnvParams

# %% [markdown]
# ## Patients: the paper's arm and a real forearm
#
# Winter's tables (forearm + hand: mass 0.022 of body mass, length 0.146 of height, centre of mass at 0.682
# and radius of gyration about the elbow 0.827 *of the forearm length*) give, for a 75 kg, 1.75 m adult,
# m = 1.65 kg, l = 0.174 m and I ≈ 0.074 kg·m². The paper's I = 1 kg·m² is about 13x that. Passive elbow
# damping is about 0.2 N·m·s/rad (Bennett et al. 1992), a tenth of the paper's b = 2.

# %%
adult = anthropometry.elbow_patient(75.0, 1.75)
print(f"75 kg, 1.75 m: m = {adult.mass:.3f} kg, l = {adult.length:.3f} m, I = {adult.inertia:.4f} kg·m², "
      f"b = {adult.damping} N·m·s/rad; paper I / adult I = {1.0 / adult.inertia:.1f}x")

# %% [markdown]
# ## Tasks drawn per episode
#
# `EnvParams(task=tasks.family(name))` draws the episode's reference in `reset`, from the env's key: one compiled
# step covers every family and every mixture (the weights are traced). Reaches are slowed to a peak
# acceleration of 1 rad/s², which the paper's heavy arm can follow under ±5 N·m.

# %%
env = ElbowEnv()
t = jnp.arange(301) * 0.02
reset = jax.jit(jax.vmap(env.reset, (0, None)))  # the task is a traced argument: one compile for every family
reference = jax.jit(jax.vmap(lambda task: jax.vmap(task.evaluate)(t)[0]))
fig, axes = plt.subplots(1, 4, figsize=(15, 3), sharey=True)
for ax, name in zip(axes, ["steps", "reaches", "sinusoids", "submovements"]):
    p = EnvParams(task=tasks.family(name), population=patients.uniform(0.3))
    _, states = reset(jax.random.split(jax.random.key(0), 5), p)
    theta_d = reference(states.task)
    ax.plot(t, theta_d.T)
    ax.set(title=name, xlabel="t (s)")
axes[0].set_ylabel("θ_d (rad)")
plt.show()

# %% [markdown]
# ## Train one controller over movements and patients
#
# The flags `--task mixed --patients 0.3 --obs rates --integral 0.02:0.05` become env options through
# `task_flags.env_options_from_flags`. The observation adds ė, θ̇_d and θ̈_d, so that a moving reference is Markov,
# and ∫e dt (clipped to ±0.02 rad·s, integrated only while |e| ≤ 0.05 rad), so that the policy can find the
# torque a patient it cannot see needs to hold a target. The reward `-10 e² - 10 |e| - 0.001 τ²` asks for
# accuracy: with the paper's α = 1 the reward-optimal hold sits ~1e-3 rad off.
#
# The learner is `apg`: analytic policy gradients, the tracking cost of 64 envs (each its own movement and
# patient) differentiated through the simulator over 50-step windows. 3,000 iterations take about 15 s on
# two cores (`python train.py --agent apg --task mixed --patients 0.3 --obs rates --integral 0.02:0.05
# --alpha 10 --alpha-abs 10 --episodes 3000` is the same run from the command line). The window cost drops within
~100 iterations and then sits near the floor that the transients after each jump of a step reference set; what the
later iterations buy is the hold accuracy the suite below measures (300 iterations: steps 0.00026 rad, reaches
0.0031; 3,000: 0.00029 and 0.00049).

# %%
env_kw, changes = task_flags.env_options_from_flags(task="mixed", patients="0.3", obs="rates", integral="0.02:0.05")
learner = agents.get("apg")
config = learner.config(n_episodes=4 if FAST else 3000, env_options=tuple(sorted(env_kw.items())))
hp = learner.make_hparams(config, alpha=10.0, alpha_abs=10.0, **changes)
train = jax.jit(learner.make_train(config)[0])
state, history = train(jax.random.key(0), hp)
policy = learner.policy(state, config, which="final")
cost = np.asarray(history["loss"])
window = min(50, len(cost))
plt.figure(figsize=(6, 3))
plt.semilogy(np.convolve(cost, np.ones(window) / window, mode="valid"))
plt.gca().set(title=f"APG over movements and patients: window cost ({window}-iteration mean)", xlabel="iteration",
              ylabel="α e² + α_abs |e| + β τ² per step")
plt.show()

# %% [markdown]
# ## The held-out suite
#
# Every family on patients drawn with a seed no training uses; the learned row against PID, computed
# torque (nominal model), LQR with feed-forward, computed torque with each patient's true model and the
# oracle (open-loop trajectory optimization per patient: a lower bound on moving references, not on holds,
# where it optimises a discounted cost rather than the RMS after 2 s; fewer episodes, it is costly).

# %%
n = 2 if FAST else 300  # FAST: the README chain's suite size (tests/test_readme.py): one compile per classical row
families = ("reaches", "paper") if FAST else rehab.SUITE_FAMILIES  # FAST: fewer compiles, same story
builtins = ("pid", "computed_torque") if FAST else rehab.BUILTIN  # FAST: what the verdicts below need
out = Path(tempfile.mkdtemp(prefix="elbow_rehab_"))
details = {}
rows = rehab.suite({"learned": rehab.fixed(policy)}, n, base=hp.env, env=learner.make_env(config),
                   families=families, builtins=builtins, n_oracle=2 if FAST else 16,
                   oracle_iter=20 if FAST else 150, details=details)
paths = rehab.write_outputs(out, rows, details)
display(Markdown(rehab.format_table(rows)))
display(Image(filename=str(paths["box"])))
display(Image(filename=str(paths["tracking_reaches"])))

# %% [markdown]
# Where learned control wins or loses: compare the `learned` rows with `pid` and `computed_torque` per family.
# Computed torque knows the reference's derivatives and the nominal model, PID's integral removes the patient's
# model error on holds; the learned policy sees the same derivatives and its own integral, and was tuned on the
# whole population at once. Only the controllers that know each patient's true model (and the oracle) do better.

# %%
for fam in families:
    by = {r["controller"]: r["rms_after_2s_median"] for r in rows if r["family"] == fam}
    verdict = "wins" if by["learned"] <= min(by["pid"], by["computed_torque"]) else "loses"
    print(f"{fam:15s} learned {by['learned']:.3g} rad, PID {by['pid']:.3g}, CT {by['computed_torque']:.3g}: {verdict}")

# %% [markdown]
# ## Anthropometric patients
#
# The same suite on Winter's adults (50-100 kg, 1.5-1.95 m). Controllers tuned for the paper's 1 kg·m² arm
# now drive an arm 13x lighter: gains that placed poles at 5 rad/s place them far faster, beyond what a
# 0.02 s control period holds. Only the controllers that know the true model keep their accuracy.
#
# A controller learned on these patients needs a faster loop too. Measured (1,000 patients per family, seed 0):
# APG trained on adults at the paper's 0.02 s period fails (median RMS after 2 s 0.25-0.40 rad, success 0-14 %,
# torque chattering), worse than PID (0.008-0.013 rad); at 0.005 s (200 Hz, `--dt 0.005 --steps 1200
# --unroll-steps 100`, 1,000 iterations, ~10 s of training) it beats PID on every family (reaches 0.00035 vs
# 0.00098 rad, recorded-style 0.00046 vs 0.0014; holds settle to float32 zero) and is within 1.5x of computed
# torque with each patient's true model on the moving references. The cell below is that run.

# %%
anthro = patients.anthropometric_range()
env_kw_a, changes_a = task_flags.env_options_from_flags(task="mixed", patients="anthro", obs="rates", integral="0.02:0.05")
if FAST:  # the first run's static config (its compiled program; the adults and dt = 0.005 s are traced)
    config_a, train_a = config, train
else:
    config_a = learner.config(n_episodes=1000, steps_per_episode=1200, unroll_steps=100,
                              env_options=tuple(sorted(env_kw_a.items())))
    train_a = jax.jit(learner.make_train(config_a)[0])
hp_a = learner.make_hparams(config_a, alpha=10.0, alpha_abs=10.0, dt=0.005, **changes_a)
state_a, _ = train_a(jax.random.key(0), hp_a)
rows_a = rehab.suite({"learned (adults, 200 Hz)": rehab.fixed(learner.policy(state_a, config_a, which="final"))},
                     8 if FAST else 300, population=anthro, base=hp_a.env.replace(max_steps_in_episode=1200),
                     env=learner.make_env(config_a),
                     families=("steps",) if FAST else ("steps", "reaches"),
                     builtins=("pid",) if FAST else ("pid", "computed_torque", "computed_torque_true"), n_oracle=0)
display(Markdown(rehab.format_table(rows_a)))
