# %% [markdown]
# # 02 · Training a DQN, and how close it gets to the optimum
#
# The paper's agent: a Q-network over the state $[\theta, \dot\theta, e]$ with one output per torque
# level, trained by DQN (replay, target network, ε-greedy) to maximise $\sum_k \gamma^k r_k$ with
# $r = -\alpha e^2 - \beta\tau^2$. `elbow_jax.agents.dqn.make_train` builds the whole run as one jittable
# function; here it runs in chunks for a progress line. We then look inside the trained network (its
# value and greedy policy over $(\theta, \dot\theta)$), and put it next to the exact optimum of the same
# MDP (value iteration, `elbow_jax.controllers`) and the continuous-torque optimum
# (`elbow_jax.controllers.trajopt`).

# %%
import os

FAST = os.environ.get("ELBOW_NB_FAST") == "1"  # the tests set this: a tiny run, same story

import time

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

from elbow_jax import controllers
from elbow_jax.env import evaluate
from elbow_jax.controllers import trajopt
from elbow_jax.agents import dqn
from elbow_jax.env import EnvState, action_to_torque

if FAST:
    config = dqn.DQNConfig(hidden=(32, 32), n_episodes=5, steps_per_episode=100, buffer_size=2_000,
                           learning_starts=200)
    chunk = 5
else:  # the paper's run: 300 episodes of 300 steps (a few minutes on a CPU)
    config = dqn.DQNConfig()
    chunk = 25
hparams = dqn.make_hparams(config)  # the defaults: θ_d = π/4, ±5 N·m in 11 levels, α = 1, β = 1e-3, γ = 0.99
env_params = hparams.env
print(config)

# %% [markdown]
# ## Training

# %%
train, init, run = dqn.make_train(config)
run_chunk = jax.jit(run, static_argnums=3)
state = jax.jit(init)(jax.random.PRNGKey(0), hparams)
chunks, start = [], time.perf_counter()
for first in range(0, config.n_episodes, chunk):
    state, h = run_chunk(state, hparams, first, chunk)
    chunks.append(jax.device_get(h))
    print(f"episodes {first + chunk:4d}/{config.n_episodes}: return {h['episode_return'][-1]:8.2f}, "
          f"MSTE {h['mste'][-1]:.4f} rad², ε {h['epsilon'][-1]:.3f}  ({time.perf_counter() - start:.0f} s)")
history = {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}

fig, axes = plt.subplots(1, 3, figsize=(13, 3.2))
for ax, key, label in zip(axes, ("episode_return", "mste", "loss"), ("episode return", "MSTE (rad²)", "TD loss")):
    ax.plot(history[key])
    ax.set(xlabel="episode", ylabel=label)
axes[1].set_yscale("log")
axes[2].set_yscale("log")
fig.suptitle("Learning curves")
plt.show()

# %% [markdown]
# ## The exact optimum of the same MDP
#
# Value iteration on a $(\theta, \dot\theta)$ grid with the env's own transition and the same 11 torque
# levels gives $V^*$ and the optimal policy; trajectory optimization over a continuous torque sequence
# gives the best any controller can do from the start state.

# %%
grid = controllers.Grid(n_theta=61, n_theta_dot=61) if FAST else controllers.Grid()
solution = controllers.value_iteration(env_params, grid, gamma=float(hparams.gamma))
print(f"value iteration: {int(solution.n_iter)} Bellman sweeps, residual {float(solution.residual):.1e}")
best = trajopt.optimize(env_params, gamma=float(hparams.gamma), n_iter=50 if FAST else 300)

# %% [markdown]
# ## Inside the network: value and greedy policy over $(\theta, \dot\theta)$
#
# At each state on a grid (with $e = \theta - \theta_d$) the network's value $\max_a Q$ and its greedy
# torque, next to $V^*$ and the optimal torque. The optimum is bang-bang far from the target with a
# switching curve through it; a well-trained DQN reproduces that curve.

# %%
theta_d = float(env_params.reference.theta)
th, om = np.meshgrid(np.linspace(theta_d - 1.5, theta_d + 1.5, 81), np.linspace(-5, 5, 81), indexing="ij")
x = jnp.stack([th, om], -1).reshape(-1, 2)
obs = jnp.concatenate([x, x[:, :1] - theta_d], -1)
q = dqn.masked_q(dqn.q_values(state.q_params, obs, config), env_params.n_actions)
dqn_value = np.asarray(q.max(-1)).reshape(th.shape)
dqn_torque = np.asarray(action_to_torque(q.argmax(-1), env_params)).reshape(th.shape)
optimum = controllers.optimum_policy(solution)
opt_act = jax.jit(jax.vmap(lambda o, s: optimum.act((), o, EnvState(x=s, time=jnp.zeros((), jnp.int32)), env_params)[0]))
opt_torque = np.asarray(opt_act(obs, x)).reshape(th.shape)

v_star = np.asarray(solution.v)
fig, axes = plt.subplots(2, 2, figsize=(11, 8), sharex=True, sharey=True)
value_scale = dict(cmap="viridis", vmin=v_star.min(), vmax=v_star.max(), shading="auto")
torque_scale = dict(cmap="coolwarm", vmin=-env_params.torque_max, vmax=env_params.torque_max, shading="auto")
panels = [(th[:, 0], om[0], dqn_value, "DQN value max Q", value_scale),
          (solution.theta, solution.theta_dot, v_star, "V* (value iteration)", value_scale),
          (th[:, 0], om[0], dqn_torque, "DQN greedy torque (N·m)", torque_scale),
          (th[:, 0], om[0], opt_torque, "optimal torque (N·m)", torque_scale)]
for ax, (xs, ys, z, title, style) in zip(axes.flat, panels):
    fig.colorbar(ax.pcolormesh(xs, ys, z.T, **style), ax=ax)
    ax.axvline(theta_d, color="k", lw=0.5)
    ax.set(title=title, xlim=(th.min(), th.max()), ylim=(-5, 5))
for ax in axes[1]:
    ax.set(xlabel="θ (rad)")
for ax in axes[:, 0]:
    ax.set(ylabel="θ̇ (rad/s)")
plt.show()

# %% [markdown]
# ## Tracking against the optimum
#
# Each controller runs one episode from rest at $\theta = 0$ to $\theta_d = \pi/4$. The cost is the
# discounted cost the DQN minimises, $\sum_k \gamma^k(\alpha e_{k+1}^2 + \beta\tau_k^2)$; no controller
# can beat trajectory optimization on it, and no controller restricted to the 11 levels can beat
# value iteration by more than its grid error. The exact episode optimum lets the arm sag in the last
# steps (holding the arm costs $\beta\tau^2$ and errors after the end are free), so it never "settles"
# (NaN settling time); `trajopt.optimize(..., tail_steps=100)` plans past the end and holds on, which is
# the behaviour of the infinite-horizon MDP that the DQN's bootstrapping targets.

# %%
gamma = float(hparams.gamma)
runs = {
    "DQN (greedy)": evaluate.evaluate(dqn.greedy_policy(state.q_params, config), env_params, gamma=gamma),
    "value iteration": evaluate.evaluate(optimum, env_params, gamma=gamma),
    "trajopt (continuous τ)": (best.trajectory, best.metrics),
}
fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
for name, (traj, _) in runs.items():
    ax1.plot(traj["time"], traj["theta"], label=name)
    ax2.step(traj["time"][:-1], traj["torque"], where="post", lw=0.8, label=name)
ax1.axhline(theta_d, color="k", ls="--", lw=0.8)
ax1.set(ylabel="θ (rad)", title="One episode from rest")
ax2.set(xlabel="t (s)", ylabel="τ (N·m)")
ax1.legend()
plt.show()
print(f"{'controller':>24} {'cost':>8} {'MSTE (rad²)':>12} {'settling (s)':>12} {'steady-state MSE':>17}")
for name, (_, m) in runs.items():
    print(f"{name:>24} {-float(m['discounted_return']):8.3f} {float(m['mste']):12.5f} "
          f"{float(m['settling_time']):12.2f} {float(m['steady_state_mse']):17.2e}")
