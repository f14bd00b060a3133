# %% [markdown]
# # 04 · A hyperparameter sweep from Python
#
# `elbow_jax.cli.sweep` trains a whole grid of runs of one learner (settings × seeds) as one compiled, vmapped
# call, with the run axis sharded over the devices. The learner is any name of `elbow_jax.agents.names()`
# (`learner="dqn"` here, the default); its traced hyperparameters and env fields are the settings. This notebook runs a small grid (reward weight $\alpha$
# × number of torque levels) from Python, then reads the results table it wrote: the same folder
# `python sweep.py --alpha 1,10 --n-actions 5,11 --seeds 2` would write.

# %%
import os

FAST = os.environ.get("ELBOW_NB_FAST") == "1"  # the tests set this: a tiny grid, same story

# One XLA host device per core, so the runs are sharded over the cores (must precede importing jax).
cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={cores}".strip()

import tempfile
from pathlib import Path

import jax
import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Image, display

from elbow_jax.cli import sweep
from elbow_jax.agents.dqn import DQNConfig

print("devices:", jax.devices())

# %% [markdown]
# ## Run the grid
#
# A `SweepSpec` is the grid, the number of seeds, the learner and its static `Config` shared by every run.
# `run_sweep` trains every run and evaluates its final and its best parameters (the best of the greedy
# evaluations inside the training scan; one greedy episode each), and `write_outputs` writes
# `results.csv` (a row per run), `summary.csv` (per setting over seeds), the training histories, the
# trained parameters and three figures.

# %%
if FAST:
    config = DQNConfig(hidden=(16, 16), n_episodes=4, steps_per_episode=50, buffer_size=500, learning_starts=100)
    grid, seeds = {"alpha": [1.0, 10.0], "n_actions": [5, 11]}, 2
else:  # 24 runs of 100 episodes: a few minutes on a CPU
    config = DQNConfig(n_episodes=100)
    grid, seeds = {"alpha": [1.0, 10.0], "n_actions": [5, 11, 21]}, 4
spec = sweep.SweepSpec(grid=grid, seeds=seeds, config=config, learner="dqn")
out = Path(tempfile.mkdtemp(prefix="elbow_sweep_"))
result = sweep.run_sweep(spec, out=out, progress=False, log=print)
outputs = sweep.write_outputs(out, result)
print("compile", f"{result.timings.get('compile_s', float('nan')):.1f} s,",
      "train", f"{sum(result.timings['train_s']):.1f} s;", f"folder {out}:", sorted(p.name for p in out.iterdir()))

# %% [markdown]
# ## Read the results table
#
# The summary ranks the settings by the mean MSTE of their best parameters over seeds (with a 95 %
# confidence interval and the interquartile mean); `results.csv` has every run, with the final
# parameters' metrics (`mste`, ...) and the best ones' (`best_mste`, `best_episode`, ...).

# %%
varied = sweep.varied_settings(spec.grid)
print(sweep.format_table(outputs["summary"], varied))
print()
rows = sweep.read_csv(out / "results.csv")
columns = ["run", *varied, "seed", "best_mste", "best_episode", "mste", "settling_time_s", "sum_abs_tau"]
print(" ".join(f"{c:>15}" for c in columns))
for row in rows:
    print(" ".join(f"{row[c]:>15.4g}" if isinstance(row[c], float) else f"{row[c]:>15}" for c in columns))

# %% [markdown]
# ## Plot from the table
#
# Every run's MSTE by setting (one dot per seed), and the training curves averaged over seeds, from
# the arrays `run_sweep` returned.

# %%
%matplotlib inline
# (elbow_jax.evaluation.plots.sweep selects matplotlib's Agg backend when write_outputs imports it; back to inline)
labels = [", ".join(f"{k}={s[k]:g}" for k in varied) for s in outputs["summary"]]
fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 3.8))
for i, s in enumerate(outputs["summary"]):
    mste = [r["mste"] for r in rows if r["point"] == s["point"]]
    ax1.plot(np.full(len(mste), i), mste, "o", alpha=0.7)
    runs_of_point = [r["run"] for r in rows if r["point"] == s["point"]]
    ax2.plot(result.histories["mste"][runs_of_point].mean(0), label=labels[i])
ax1.set_xticks(range(len(labels)), labels, rotation=20)
ax1.set(ylabel="greedy MSTE (rad²)", yscale="log", title="One dot per seed")
ax2.set(xlabel="episode", ylabel="training MSTE (rad²)", yscale="log", title="Mean training curve per setting")
ax2.legend(fontsize=8)
fig.tight_layout()
plt.show()

# %% [markdown]
# The sweep's own figures, as written into the run folder:

# %%
for name, path in outputs.get("figures", {}).items():
    print(name)
    display(Image(filename=str(path), width=640))

# %% [markdown]
# The same spec runs on a Ray cluster, one Ray task per batch of runs, with bit-identical results
# (`pip install -e .[cluster]`; see `elbow_jax.cli.sweep.ray_backend` for starting a cluster):
#
# ```python
# from elbow_jax.cli.sweep.ray_backend import RayBackend
# result = sweep.run_sweep(spec, out=out, backend=RayBackend("auto"))  # or RayBackend() for a local instance
# ```
