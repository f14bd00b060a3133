"""Stable-Baselines3 DQN on :class:`elbow_jax.env.gym.ElbowGymEnv` with our DQN's settings.

Shared with ``elbow_jax.agents.dqn`` (from :func:`_common.peer_settings`): net_arch
[64, 64] ReLU, Adam lr 1e-3, buffer 10,000, batch 64, γ 0.99, one gradient step
per env step (train_freq 1, gradient_steps 1), hard target copy (tau 1) every
``target_update_period`` env steps, ``learning_starts``, 300 × 300 = 90,000 env
steps. SB3 bootstraps through the time limit (its replay buffer's
``handle_timeout_termination``), as we do.

Different, because SB3's DQN fixes it: the loss is Huber (smooth L1) with
gradient-norm clipping at 10 (SB3 defaults; ours is MSE, unclipped), and ε is
linear in env steps rather than ×0.995 per episode. We choose SB3's schedule to
match ours at both ends of training in the way that matters for exploration:
``exploration_final_eps`` = our last episode's ε (0.995^299 = 0.223), and
``exploration_fraction`` so that the mean ε over training, hence the expected
number of random actions, equals ours (0.519): the fraction is
``2 (mean - final) / (start - final)`` = 0.76 of training.

    python benchmarks/sb3_dqn.py --seed 0 [--episodes 300 --steps 300]
"""

from __future__ import annotations

import sys
import time

from _common import PeerSettings, greedy_mste_gym, gym_env_params, peer_main


def exploration_schedule(settings: PeerSettings) -> dict:
    """SB3's (initial, final, fraction) for ε matching our final ε and mean ε; see the module docstring."""
    eps = [settings.epsilon(k) for k in range(settings.n_episodes)]
    start, final, mean = settings.eps_start, eps[-1], sum(eps) / len(eps)
    if start - final <= 1e-12:
        fraction = 1e-6  # constant ε: any short fraction does
    else:
        fraction = min(max(2.0 * (mean - final) / (start - final), 1e-6), 1.0)
    return {"exploration_initial_eps": start, "exploration_final_eps": final,
            "exploration_fraction": fraction}


def train(seed: int, settings: PeerSettings, n_threads: int = 1) -> dict:
    """Train once; return wall time (s, ``learn`` only), env steps/s and the greedy MSTE (rad²)."""
    import torch
    from stable_baselines3 import DQN

    from elbow_jax.env.gym import ElbowGymEnv

    torch.set_num_threads(n_threads)
    env = ElbowGymEnv(gym_env_params(settings))
    schedule = exploration_schedule(settings)
    model = DQN(
        "MlpPolicy", env, learning_rate=settings.lr, buffer_size=settings.buffer_size,
        learning_starts=settings.learning_starts, batch_size=settings.batch_size, tau=1.0,
        gamma=settings.gamma, train_freq=1, gradient_steps=1,
        target_update_interval=settings.target_update_period,
        policy_kwargs={"net_arch": list(settings.hidden)}, seed=seed, device="cpu", verbose=0,
        **schedule,
    )
    t0, c0 = time.perf_counter(), time.process_time()
    model.learn(total_timesteps=settings.total_steps)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0

    def act(obs):
        return int(model.predict(obs, deterministic=True)[0])

    mste = greedy_mste_gym(act, ElbowGymEnv(gym_env_params(settings)))
    return {"impl": "sb3", "seed": seed, "wall_s": wall, "cpu_s": cpu, "env_steps": settings.total_steps,
            "steps_per_s": settings.total_steps / wall, "mste": mste, "torch_threads": n_threads,
            **{k: round(v, 4) for k, v in schedule.items()}}


def main(argv=None) -> int:
    return peer_main(train, __doc__.split("\n")[0], argv)


if __name__ == "__main__":
    sys.exit(main())
