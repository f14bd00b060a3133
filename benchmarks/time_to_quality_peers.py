"""The peers of ``benchmarks/time_to_quality.py`` (rejax's PPO and PQN, Stable-Baselines3's PPO), each a worker
run in its own process at our PPO / PQN defaults' env steps. Imported by that script."""

from __future__ import annotations

import time


def _peer_settings(quick: bool) -> dict:
    """Our PPO / PQN defaults, and their total env steps, for the peers (same env steps as ours)."""
    from elbow_jax.agents import ppo, pqn

    pc, ph = ppo.PPOConfig(), ppo.HParams()
    qc, qh = pqn.PQNConfig(), pqn.HParams()
    if quick:
        pc, qc = ppo.PPOConfig(n_episodes=40), pqn.PQNConfig(n_episodes=40)
    p_steps = pc.n_episodes * pc.n_envs * pc.rollout_steps
    q_steps = qc.n_episodes * qc.n_envs * qc.rollout_steps
    return {
        "ppo": {"n_envs": pc.n_envs, "rollout_steps": pc.rollout_steps, "n_epochs": pc.n_epochs,
                "n_minibatches": pc.n_minibatches, "lr": float(ph.lr), "gamma": float(ph.gamma),
                "gae_lambda": float(ph.gae_lambda), "clip_eps": float(ph.clip_eps), "vf_coef": float(ph.vf_coef),
                "ent_coef": float(ph.ent_coef), "max_grad_norm": float(ph.max_grad_norm), "hidden": list(pc.hidden),
                "activation": pc.activation, "total_steps": p_steps,
                "eval_steps": pc.eval_every * pc.n_envs * pc.rollout_steps},
        "pqn": {"n_envs": qc.n_envs, "rollout_steps": qc.rollout_steps, "n_epochs": qc.n_epochs,
                "n_minibatches": qc.n_minibatches, "lr": float(qh.lr), "gamma": float(qh.gamma), "lam": float(qh.lam),
                "eps_start": float(qh.eps_start), "eps_end": float(qh.eps_end), "eps_decay": float(qh.eps_decay),
                "max_grad_norm": float(qh.max_grad_norm), "hidden": list(qc.hidden), "total_steps": q_steps,
                "eval_steps": qc.eval_every * qc.n_envs * qc.rollout_steps},
    }


def rejax_worker(algo: str, seeds: int, quick: bool) -> dict:
    from elbow_jax.cli.cpu import configure_cpu

    configure_cpu(single_run=True)
    from ttq_rejax import train_rejax

    return train_rejax(algo, _peer_settings(quick)[algo], seeds)


def sb3_worker(seed: int, quick: bool) -> dict:
    import torch

    torch.set_num_threads(1)
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    from _common import greedy_mste_gym
    from elbow_jax.env import EnvParams
    from elbow_jax.env.gym import ElbowGymEnv

    s = _peer_settings(quick)["ppo"]
    venv = DummyVecEnv([lambda: ElbowGymEnv(EnvParams()) for _ in range(s["n_envs"])])
    batch = s["n_envs"] * s["rollout_steps"]
    model = PPO("MlpPolicy", venv, learning_rate=lambda f: s["lr"] * f, n_steps=s["rollout_steps"],
                batch_size=batch // s["n_minibatches"], n_epochs=s["n_epochs"], gamma=s["gamma"],
                gae_lambda=s["gae_lambda"], clip_range=s["clip_eps"], ent_coef=s["ent_coef"], vf_coef=s["vf_coef"],
                max_grad_norm=s["max_grad_norm"], seed=seed, device="cpu", verbose=0,
                policy_kwargs={"net_arch": list(s["hidden"]), "activation_fn": torch.nn.Tanh})
    t0, c0 = time.perf_counter(), time.process_time()
    model.learn(total_timesteps=s["total_steps"])
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    env = ElbowGymEnv(EnvParams())
    mste = greedy_mste_gym(lambda o: int(model.predict(o, deterministic=True)[0]), env)
    return {"impl": "sb3 ppo", "seed": seed, "wall_s": wall, "cpu_s": cpu, "mste": float(mste),
            "env_steps": s["total_steps"], "settings": s}
