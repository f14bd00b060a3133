"""Stable-Baselines3's TD3 and SAC on ``elbow_jax.env.gym.ElbowGymEnv(continuous=True)``: peers of ``learners.py``.

One seed per process. Same settings as ours (``elbow_jax.agents.td3`` / ``sac``
defaults): env steps, ``train_freq=1`` and ``gradient_steps`` = updates per
step, ``learning_starts``, batch, buffer, ``net_arch`` and activation, γ, τ,
the learning-rate decay (SB3's schedule of the remaining progress, per step
where ours is per episode); TD3: ``policy_delay``, target smoothing noise and
clip and the exploration noise (SB3 works in the same [-1, 1] action units) with
its per-episode decay (a callback sets the noise's σ at each episode start);
SAC: ``ent_coef="auto_<init_alpha>"``, the target entropy. SB3 has one learning
rate for all networks: ours are equal by default (checked). SB3 bootstraps
through the truncation (it keeps ``terminal_observation``), as ours do.

The greedy policy (``predict(deterministic=True)``) is scored by ``elbow_jax.env.evaluate.metrics``
on the gym env's trajectory from rest, the same metrics as ours.

    python benchmarks/sb3_continuous.py --algo sac --seed 0 [--episodes 300 --steps 300]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import OneLineParser, emit_json, machine_info  # noqa: E402


def gym_metrics(predict, env) -> dict:
    """``elbow_jax.env.evaluate.metrics`` of one greedy episode of ``predict(obs) -> action`` from ``env.reset``."""
    import numpy as np

    from elbow_jax.env import evaluate

    obs, _ = env.reset(seed=0)
    obs_list, torques, rewards, done = [obs], [], [], False
    while not done:
        obs, r, terminated, truncated, info = env.step(predict(obs))
        obs_list.append(obs), torques.append(info["torque"]), rewards.append(r)
        done = terminated or truncated
    o = np.array(obs_list, np.float64)
    dt = float(np.asarray(env.params.dt))
    traj = {"time": np.arange(len(o)) * dt, "theta": o[:, 0], "theta_dot": o[:, 1], "error": o[:, 2],
            "theta_d": o[:, 0] - o[:, 2], "torque": np.array(torques), "reward": np.array(rewards)}
    return {k: float(v) for k, v in evaluate.metrics(traj).items()}


def train(algo_name: str, seed: int, episodes: int, steps: int) -> dict:
    import numpy as np
    import torch

    torch.set_num_threads(1)
    import stable_baselines3 as sb3
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.noise import NormalActionNoise

    from elbow_jax import agents
    from elbow_jax.env.gym import ElbowGymEnv

    learner = agents.get(algo_name)
    cfg = learner.config(n_episodes=episodes, steps_per_episode=steps)
    hp = learner.make_hparams(cfg)
    lrs = {float(getattr(hp, k)) for k in ("lr_actor", "lr_critic", "lr_alpha") if hasattr(hp, k)}
    if len(lrs) != 1 or cfg.n_envs != 1:
        raise RuntimeError("SB3 needs one learning rate and one env; our defaults differ")
    lr, frac = lrs.pop(), float(hp.lr_final_frac)
    env = ElbowGymEnv(hp.env, continuous=True)
    act_fn = {"relu": torch.nn.ReLU, "tanh": torch.nn.Tanh}[cfg.activation]
    common = dict(learning_rate=lambda p: lr * (frac + (1.0 - frac) * p), buffer_size=cfg.buffer_size,
                  learning_starts=cfg.learning_starts, batch_size=cfg.batch_size, tau=float(hp.tau),
                  gamma=float(hp.gamma), train_freq=1, gradient_steps=cfg.updates_per_step,
                  policy_kwargs={"net_arch": list(cfg.hidden), "activation_fn": act_fn}, seed=seed, device="cpu",
                  verbose=0)
    callbacks = []
    if algo_name in ("td3", "ddpg"):
        noise = NormalActionNoise(np.zeros(1), np.full(1, float(hp.expl_noise)))

        class NoiseSchedule(BaseCallback):
            """σ of episode k: ``max(expl_noise_min, expl_noise · expl_noise_decay**k)`` (ours)."""

            def _on_step(self) -> bool:
                if self.locals["dones"][0]:
                    k = self.num_timesteps // steps
                    noise._sigma[:] = max(float(hp.expl_noise_min), float(hp.expl_noise) * float(hp.expl_noise_decay) ** k)
                return True

        callbacks.append(NoiseSchedule())
        model = sb3.TD3("MlpPolicy", env, action_noise=noise, policy_delay=cfg.policy_delay,
                        target_policy_noise=float(hp.policy_noise), target_noise_clip=float(hp.noise_clip), **common)
    else:
        model = sb3.SAC("MlpPolicy", env, ent_coef=f"auto_{float(hp.init_alpha)}",
                        target_entropy=float(hp.target_entropy) * env.action_space.shape[0], **common)
    t0 = time.perf_counter()
    model.learn(total_timesteps=episodes * steps, callback=callbacks or None)
    wall = time.perf_counter() - t0
    metrics = gym_metrics(lambda o: model.predict(o, deterministic=True)[0], ElbowGymEnv(hp.env, continuous=True))
    return {"impl": f"sb3 {algo_name}", "seed": seed, "episodes": episodes, "steps": steps,
            "env_steps": episodes * steps, "wall_s": wall, "metrics": metrics, "machine": machine_info(),
            "sb3": sb3.__version__, "torch": torch.__version__}


def main(argv=None) -> int:
    p = OneLineParser(description="SB3 TD3/SAC on the continuous gym env (same settings as ours)")
    p.add_argument("--algo", choices=("td3", "sac"), required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episodes", type=int, default=300)
    p.add_argument("--steps", type=int, default=300)
    a = p.parse_args(argv)
    if min(a.episodes, a.steps) < 1:
        p.error("--episodes and --steps must be positive")
    emit_json(train(a.algo, a.seed, a.episodes, a.steps))
    return 0


if __name__ == "__main__":
    sys.exit(main())
