"""A plain PyTorch DQN in the paper's style: the hand-written peer of ``elbow_jax.agents.dqn``.

A Python loop over episodes and steps on :class:`elbow_jax.env.gym.ElbowGymEnv`, a
NumPy circular replay buffer, the same network (3 -> 64 -> 64 -> n_actions,
ReLU), Adam, MSE loss, one gradient step per env step once ``learning_starts``
transitions are stored, a hard target copy every ``target_update_period`` env
steps, ε-greedy with ε ×0.995 per episode (floor 0.05). Every setting comes
from our ``DQNConfig``/``HParams`` defaults (:func:`_common.peer_settings`).
The time limit is a truncation: the target bootstraps through it.

Run one training and print the result::

    python benchmarks/torch_dqn.py --seed 0 [--episodes 300 --steps 300]
"""

from __future__ import annotations

import copy
import sys
import time

import numpy as np

from _common import PeerSettings, greedy_mste_gym, gym_env_params, peer_main


class ReplayBuffer:
    """Circular NumPy replay of (obs, action, reward, next_obs, terminated); uniform sampling."""

    def __init__(self, capacity: int, obs_dim: int = 3):
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.action = np.zeros(capacity, np.int64)
        self.reward = np.zeros(capacity, np.float32)
        self.terminated = np.zeros(capacity, np.float32)
        self.capacity, self.index, self.size = capacity, 0, 0

    def add(self, obs, action, reward, next_obs, terminated) -> None:
        i = self.index
        self.obs[i], self.action[i], self.reward[i] = obs, action, reward
        self.next_obs[i], self.terminated[i] = next_obs, terminated
        self.index = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, rng: np.random.Generator, batch_size: int):
        idx = rng.integers(0, self.size, batch_size)
        return self.obs[idx], self.action[idx], self.reward[idx], self.next_obs[idx], self.terminated[idx]


def make_q_network(settings: PeerSettings, n_actions: int, obs_dim: int = 3):
    import torch.nn as nn

    layers, width = [], obs_dim
    for h in settings.hidden:
        layers += [nn.Linear(width, h), nn.ReLU()]
        width = h
    return nn.Sequential(*layers, nn.Linear(width, n_actions))


def train(seed: int, settings: PeerSettings, n_threads: int = 1) -> dict:
    """Train once; return wall time (s, training loop only), env steps/s and the greedy MSTE (rad²)."""
    import torch
    import torch.nn.functional as F

    from elbow_jax.env.gym import ElbowGymEnv

    torch.set_num_threads(n_threads)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    env = ElbowGymEnv(gym_env_params(settings))
    n_actions = int(env.action_space.n)
    q = make_q_network(settings, n_actions)
    target = copy.deepcopy(q)
    opt = torch.optim.Adam(q.parameters(), lr=settings.lr)
    buffer = ReplayBuffer(settings.buffer_size)
    gamma, batch_size = settings.gamma, settings.batch_size
    returns, losses = [], []
    global_step = 0

    t0, c0 = time.perf_counter(), time.process_time()
    obs, _ = env.reset(seed=seed)
    for episode in range(settings.n_episodes):
        eps = settings.epsilon(episode)
        if episode > 0:
            obs, _ = env.reset()
        ep_return, ep_losses = 0.0, []
        for _ in range(settings.steps_per_episode):
            if rng.random() < eps:
                action = int(rng.integers(n_actions))
            else:
                with torch.no_grad():
                    action = int(q(torch.from_numpy(obs)).argmax())
            next_obs, reward, terminated, truncated, _ = env.step(action)
            buffer.add(obs, action, reward, next_obs, terminated)
            ep_return += reward
            learn = global_step + 1 >= settings.learning_starts
            if learn:
                o, a, r, o2, term = (torch.from_numpy(v) for v in buffer.sample(rng, batch_size))
                q_sa = q(o).gather(1, a[:, None])[:, 0]
                with torch.no_grad():
                    y = r + gamma * (1.0 - term) * target(o2).max(1).values
                loss = F.mse_loss(q_sa, y)
                opt.zero_grad()
                loss.backward()
                opt.step()
                ep_losses.append(loss.item())
                if global_step % settings.target_update_period == 0:
                    target.load_state_dict(q.state_dict())
            obs = next_obs
            global_step += 1
            if terminated or truncated:
                break
        returns.append(ep_return)
        losses.append(float(np.mean(ep_losses)) if ep_losses else float("nan"))
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0

    def act(o):
        with torch.no_grad():
            return int(q(torch.from_numpy(o)).argmax())

    mste = greedy_mste_gym(act, ElbowGymEnv(gym_env_params(settings)))
    return {"impl": "torch", "seed": seed, "wall_s": wall, "cpu_s": cpu, "env_steps": global_step,
            "steps_per_s": global_step / wall, "mste": mste, "final_return": returns[-1],
            "torch_threads": n_threads}


def main(argv=None) -> int:
    return peer_main(train, __doc__.split("\n")[0], argv)


if __name__ == "__main__":
    sys.exit(main())
