# %% [markdown]
# # 08 · The patient's own muscles
#
# Every earlier notebook moved a passive rigid forearm. Here the forearm has the six elbow muscles of OpenSim's
# arm26 model (`elbow_jax.muscles`): DeGroote-Fregly 2016 Hill-type muscles with activation dynamics, moment arms
# from their paths, and rigid or compliant tendons. The notebook shows the model, checks it against OpenSim,
# lets a spastic patient resist a fast passive movement, and sets error-based assist-as-needed against impedance
# control on a volitional patient at half strength (`elbow_jax.env.human_exo`, `elbow_jax.controllers.assist`).

# %%
import dataclasses
import os
import time
from pathlib import Path

FAST = os.environ.get("ELBOW_NB_FAST") == "1"  # the tests set this: tiny sizes, same story
START = time.perf_counter()

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Markdown, display

from elbow_jax.controllers import assist
from elbow_jax.env.human_exo import HumanExoEnv, HumanExoParams, reward_weights
from elbow_jax.evaluation import patient_suite
from elbow_jax.muscles import curves, elbow as me, geometry as geo

# %% [markdown]
# ## The muscle model
#
# Each muscle's force is F_max (a f_L(l̃) f_V(ṽ) + f_P(l̃)) along its fiber, projected on the tendon; l̃ and ṽ are
# the fiber length and velocity in optimal lengths (and optimal lengths per 1/10 s). The compliant tendon's curve
# f_T stretches 4.9 % at one maximal force.

# %%
l = np.linspace(0.3, 1.8, 200)
v = np.linspace(-1.0, 1.0, 200)
lt = np.linspace(1.0, 1.06, 200)
fig, ax = plt.subplots(1, 3, figsize=(12, 3.2))
ax[0].plot(l, curves.active_force_length(l), label="active f_L")
ax[0].plot(l, curves.passive_force_length(l), label="passive f_P")
ax[0].set(xlabel="fiber length l̃ (optimal lengths)", ylabel="force (F_max)", ylim=(0, 1.5), title="force-length")
ax[0].legend()
ax[1].plot(v, curves.force_velocity(v))
ax[1].set(xlabel="fiber velocity ṽ (v_max, < 0 shortening)", title="force-velocity f_V")
ax[2].plot(lt, curves.tendon_force_length(lt))
ax[2].set(xlabel="tendon length l̃_T (slack lengths)", title="tendon force-length f_T")
fig.tight_layout()
plt.show()

# %% [markdown]
# The moment arms r(θ) = −dl_MT/dθ come from each muscle's via points (arm26's, without its wrapping surfaces):
# biceps and brachialis flex, the three triceps heads extend.

# %%
params = me.arm26()
theta = jnp.linspace(0.0, 2.3, 100)
length, arm = geo.length_and_moment_arm(theta, params.geometry)
fig, ax = plt.subplots(1, 2, figsize=(10, 3.2))
ax[0].plot(theta, length * 100)
ax[0].set(xlabel="elbow angle θ (rad)", ylabel="muscle-tendon length (cm)", title="path lengths")
ax[1].plot(theta, arm * 100)
ax[1].set(xlabel="elbow angle θ (rad)", ylabel="moment arm (cm)", title="moment arms (+ flexes)")
ax[1].legend(me.MUSCLE_NAMES, fontsize=7, ncol=2)
fig.tight_layout()
plt.show()

# %% [markdown]
# ## Validation against OpenSim
#
# `elbow_jax.muscles.opensim_model` builds the same model in OpenSim 4.6 (a `PinJoint`, six
# `DeGrooteFregly2016Muscle` on the same path points) and drives both with the same excitations. With OpenSim
# installed (the `opensim` extra) the cell below runs the `sine` pattern (2 Hz, flexors and extensors in
# antiphase), rigid tendons and compliant ones
# (OpenSim's explicit `normalized_tendon_force` state); without it, it shows the stored benchmark tables
# (`python benchmarks/muscles_validation.py`). The targets: joint angle within 1e-3 rad RMS over 1 s, every muscle
# force within 2 % of its peak.

# %%
try:
    from elbow_jax.muscles import opensim_model as om
    import opensim  # noqa: F401
except ImportError:
    om = None

RESULTS = Path("..") / "benchmarks" / "results"
if om is not None:
    seconds = 0.15 if FAST else 1.0
    compliant = params.replace(muscles=params.muscles.replace(compliant_tendon=True))
    fig, ax = plt.subplots(1, 2, figsize=(11, 3.2), sharey=True)
    for axis, (label, p, dt) in zip(ax, (("rigid tendons", params, 1e-3), ("compliant tendons", compliant, 5e-4))):
        x0 = np.asarray([1.0, 0.0] + [0.05] * 6)
        ref = om.simulate(p, om.PATTERNS["sine"], x0, seconds, 1e-3)
        ours = om.jax_simulate(p, om.PATTERNS["sine"], x0, seconds, dt)
        ours = {k: val[::int(round(1e-3 / dt))] for k, val in ours.items()}
        agree = om.agreement(ref, ours)
        axis.plot(ref["t"], ref["theta"], "k", lw=3, alpha=0.4, label="OpenSim")
        axis.plot(ours["t"], ours["theta"], "C1--", label=f"JAX (RK4, dt {dt * 1e3:g} ms)")
        axis.set_xlabel("time (s)")
        axis.set_title(f"sine pattern, {label}: RMS Δθ {agree['rms_theta_rad']:.1e} rad,\n"
                       f"max ΔF {max(agree['force_err_pct']):.1e} % of peak", fontsize=10)
        axis.legend()
    ax[0].set_ylabel("θ (rad)")
    fig.tight_layout()
    plt.show()
stored = [RESULTS / name for name in ("muscles_validation.md", "muscles_validation_compliant.md")
          if (RESULTS / name).exists()]
sections = {}  # the benchmark's OpenSim agreement tables (every pattern, 1 s), where it has been run here
for path in stored:
    for part in path.read_text().split("\n## ")[1:]:
        if part.startswith("JAX vs OpenSim"):
            sections.setdefault(part.splitlines()[0], "### " + part)
if sections:
    display(Markdown("\n\n".join(sections.values())))
if om is None and not stored:
    display(Markdown("Neither OpenSim nor stored results here: `pip install -e .[opensim]` and run "
                     "`python benchmarks/muscles_validation.py`; the figures are in docs/guide/muscles.md."))

# %% [markdown]
# ## A spastic patient resisting a fast passive movement
#
# `elbow_jax.muscles.person` gives the patient a velocity-dependent stretch reflex graded on the Modified Ashworth
# Scale (MAS): each muscle's excitation grows with its lengthening velocity above a threshold, 30 ms late. Below, a
# passive patient (no intent) at MAS 0 and at MAS 3 is moved through the same fast reach (a 0.4 s minimum-jerk
# reach of at least 1 rad after a 50 ms hold, peak acceleration at most 40 rad/s²) by the same impedance-controlled exoskeleton through a cuff; the interaction torque is what the cuff
# sensor measures.

# %%
env = HumanExoEnv(continuous=True)
n_steps = 50 if FAST else 200  # 10 ms control steps
episodes = {law: jax.jit(lambda gains, p, key, law=law: assist.episode(env, assist.make(law, gains), p, key, n_steps))
            for law in ("impedance", "aan")}  # (rewards, infos): one compiled episode per law, reused below
fast = HumanExoParams(max_steps_in_episode=n_steps)
fast = fast.replace(task=fast.task.replace(accel_max_rad_s2=40.0, range_low_rad=0.4, range_high_rad=2.0,
                                           reach_hold_low_s=0.05, reach_hold_high_s=0.05,
                                           reach_duration_low_s=0.4, reach_duration_high_s=0.4))
passive0 = patient_suite.cell_params(fast, 0.0, 1.0, "passive")
steps = jnp.arange(1, n_steps + 1)


@jax.jit
def target_path(key):
    """θ_d (rad) at steps 1..n of the episode ``assist.episode`` plays from ``key`` (the reset's task)."""
    _, state0 = env.reset(jax.random.split(key)[0], passive0)
    return jax.vmap(lambda k: env.reference(state0, passive0, k)[0])(steps)


# the first key after the suite's whose reach spans at least 1 rad (a uniform draw of targets is often short)
keys = jax.random.split(jax.random.PRNGKey(patient_suite.PATIENT_SUITE_SEED + 1), 16)
spans = np.asarray([np.ptp(np.asarray(target_path(k))) for k in keys])
key = keys[int(np.argmax(spans >= 1.0))]
theta_d = np.asarray(target_path(key))
moves = {mas: {k: np.asarray(val) for k, val in episodes["impedance"](
    assist.ImpedanceGains(), patient_suite.cell_params(fast, mas, 1.0, "passive"), key)[1].items()}  # same reach
    for mas in (0.0, 3.0)}
t = fast.dt * np.asarray(steps)
fig, ax = plt.subplots(3, 2, figsize=(11, 7), sharex=True, sharey="row")
for j, (mas, tr) in enumerate(moves.items()):
    ax[0, j].plot(t, theta_d, "k--", label="θ_d (target)")
    ax[0, j].plot(t, theta_d + tr["error"], "k", label="θ (forearm)")
    ax[0, j].set_title(f"MAS {mas:g}: peak |τ_int| {np.max(np.abs(tr['interaction_nm'])):.2f} N·m")
    ax[1, j].plot(t, tr["activation"], lw=1)
    ax[2, j].plot(t, tr["interaction_nm"], "C3")
    ax[2, j].set_xlabel("time (s)")
ax[0, 0].set_ylabel("elbow angle (rad)")
ax[0, 0].legend(fontsize=8)
ax[1, 0].set_ylabel("activation")
ax[1, 1].legend(me.MUSCLE_NAMES, fontsize=7, ncol=2)
ax[2, 0].set_ylabel("interaction torque (N·m)")
fig.suptitle("the same fast passive reach under impedance control")
fig.tight_layout()
plt.show()

# %% [markdown]
# ## Assist-as-needed against impedance control
#
# A volitional patient at half strength tries to follow the therapy target (cooperative intent, 120 ms late). Both
# controllers are tuned on the training distribution of such patients for the assist-as-needed reward: keep the
# error inside a 0.05 rad band while the device does as little positive work as possible. At full size by gradient
# through the differentiable patient (`assist.tune`, Adam on log-gains); under `ELBOW_NB_FAST=1` by picking the
# best of the default gains scaled by ½, 1 and 2 (the same episodes, no gradient program to compile). Then both play the same held-out episodes of the patient suite's half-strength cooperative cells,
# MAS 0 to 3 (`patient_suite.cell_params`, its held-out seed).

# %%
iters, n_train, n_eval = (0, 3, 3) if FAST else (40, 16, 32)
train = HumanExoParams(max_steps_in_episode=n_steps, **reward_weights("assist"))
train = train.replace(population=train.population.replace(strength_low=0.5, strength_high=0.5, intent_low=1.0,
                                                          intent_high=1.0))
def scaled_search(law):
    """The best of the law's default gains scaled by ½, 1, 2 (AAN's forgetting factor kept) on n_train episodes."""
    keys = jax.random.split(jax.random.PRNGKey(1), n_train)
    default = assist.BUILDERS[law][1]()
    candidates = [default.replace(**{f.name: getattr(default, f.name) * c for f in dataclasses.fields(default)
                                     if f.name != "forgetting"}) for c in (0.5, 1.0, 2.0)]
    costs = [-np.mean([float(jnp.sum(episodes[law](g, train, k)[0])) for k in keys]) for g in candidates]
    return candidates[int(np.argmin(costs))]


if FAST:
    gains = {law: scaled_search(law) for law in ("impedance", "aan")}
else:
    gains = {law: assist.tune(law, train, jax.random.PRNGKey(1), iterations=iters, n_episodes=n_train,
                              env=env, n_steps=n_steps)[0] for law in ("impedance", "aan")}
display(Markdown("\n".join(f"- tuned {law}: " + ", ".join(f"{f.name} {float(getattr(g, f.name)):.3g}" for f in dataclasses.fields(g))
                           for law, g in gains.items())))

# %%
def evaluate(law, cell):
    """Per held-out episode (arrays (n_eval,)): the suite's metrics and the fraction of steps within the band."""
    out = []
    for k in jax.random.split(jax.random.PRNGKey(patient_suite.PATIENT_SUITE_SEED), n_eval):
        infos = episodes[law](gains[law], cell, k)[1]
        m = {name: float(val) for name, val in patient_suite.episode_metrics(infos, cell.dt).items()}
        out.append({**m, "in_band": float(np.mean(np.abs(np.asarray(infos["error"])) <= train.band_rad))})
    return {name: np.asarray([o[name] for o in out]) for name in out[0]}


rows = [(law, mas, evaluate(law, patient_suite.cell_params(train, mas, 0.5, "cooperative")))
        for mas in patient_suite.MAS_LEVELS for law in gains]
header = ("| controller | MAS | tracking RMS (rad) | steps in band | episodes always in band | device work (J) | "
          "patient's share |\n|---|---|---|---|---|---|---|")
lines = [f"| {law} | {mas:g} | {m['tracking_rms_rad'].mean():.3f} | {m['in_band'].mean():.2f} | "
         f"{np.mean(m['in_band'] == 1.0):.2f} | {m['device_work_j'].mean():.3f} | {m['patient_share'].mean():.2f} |"
         for law, mas, m in rows]
display(Markdown(header + "\n" + "\n".join(lines)))

# %% [markdown]
# The table is this run's. Under `ELBOW_NB_FAST=1` (what the tests set) the tuning is the coarse search on three
# episodes and each cell has three held-out episodes of 0.5 s: too small to rank the controllers. The full-size comparison over every
# Ashworth grade, strength and intent, with PID and a learned controller beside them, is
# `elbow-jax compare --suite patient` (`elbow_jax.evaluation.patient_suite`).

# %%
print(f"notebook ran in {time.perf_counter() - START:.1f} s (FAST={FAST})")
