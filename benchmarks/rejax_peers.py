"""rejax 0.1.x's TD3 and SAC on our elbow MDP through a small gymnax-0.0.x adapter (peers of ``learners.py``).

rejax 0.1.x unpacks gymnax's old 5-tuple ``step`` (``obs, state, reward, done,
info``); our env has gymnax 1.x's 6-tuple with ``terminated`` and ``truncated``
apart. :class:`OldGymnaxStep` wraps it without changing rejax: ``done =
terminated | truncated``, and the ``obs`` it returns at the end of an episode is
the auto-reset one. So rejax stores the horizon as terminal and never
bootstraps through it (its own behaviour on every gymnax env, which the issue
calls out); our learners bootstrap from ``info["final_observation"]``.

Same settings as ours (``elbow_jax.agents.td3`` / ``sac`` defaults): env steps,
one gradient step per env step (``num_epochs=1``), ``fill_buffer`` =
``learning_starts``, batch, buffer, hidden sizes, γ, τ (rejax's ``polyak`` =
1 - τ), noise scales (rejax's are in N·m: ours × ``torque_max``). rejax has one
learning rate for every network (ours: ``lr_critic``), no exploration-noise
decay (ours: its episode-mean value), α starting at 1 (ours: ``init_alpha``).
Its in-training evaluation (128 episodes every ``eval_freq`` steps) is turned off;
the greedy policy (TD3: the actor; SAC: tanh of the mean) is scored afterwards by
``elbow_jax.env.evaluate`` exactly as ours.

    python benchmarks/rejax_peers.py --algo sac --seeds 5 [--episodes 300 --steps 300]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import OneLineParser, emit_json, machine_info  # noqa: E402


class OldGymnaxStep:
    """An ``ElbowEnv`` seen through gymnax 0.0.x's ``step``: ``(obs, state, reward, done, info)``."""

    def __init__(self, env):
        self.env = env

    def reset(self, key, params=None):
        return self.env.reset(key, params)

    def step(self, key, state, action, params=None):
        obs, state, reward, terminated, truncated, info = self.env.step(key, state, action, params)
        return obs, state, reward, terminated | truncated, info

    def action_space(self, params=None):
        return self.env.action_space(params)

    def observation_space(self, params=None):
        return self.env.observation_space(params)

    @property
    def default_params(self):
        return self.env.default_params

    @property
    def num_actions(self):
        return self.env.action_dim


def make_algo(name: str, episodes: int, steps: int):
    """The rejax algorithm ``name`` ("td3" or "sac") with our defaults' settings, and our ``(config, hparams)``."""
    import gymnax  # noqa: F401  (our env then returns gymnax's own spaces)
    import rejax

    from elbow_jax import agents
    from elbow_jax.env import ElbowEnv

    learner = agents.get(name)
    cfg = learner.config(n_episodes=episodes, steps_per_episode=steps)
    hp = learner.make_hparams(cfg)
    tmax = float(hp.env.torque_max)
    common = dict(env=OldGymnaxStep(ElbowEnv(continuous=True)), env_params=hp.env, total_timesteps=episodes * steps,
                  eval_freq=episodes * steps, skip_initial_evaluation=True, num_envs=cfg.n_envs,
                  buffer_size=cfg.buffer_size, fill_buffer=cfg.learning_starts, batch_size=cfg.batch_size,
                  num_epochs=cfg.updates_per_step, learning_rate=float(hp.lr_critic), gamma=float(hp.gamma),
                  polyak=1.0 - float(hp.tau))
    if name == "td3":
        import numpy as np

        if tuple(cfg.hidden) != (64, 64):  # rejax 0.1.x's TD3 hard-codes (64, 64)
            raise RuntimeError(f"rejax's TD3 has (64, 64) networks; ours are {cfg.hidden}")
        common.update(actor_kwargs={"activation": cfg.activation}, critic_kwargs={"activation": cfg.activation})

        k = np.arange(episodes)
        sigma = float(np.mean(np.maximum(float(hp.expl_noise_min), float(hp.expl_noise) * float(hp.expl_noise_decay) ** k)))
        algo = rejax.TD3.create(**common, exploration_noise=sigma * tmax, target_noise=float(hp.policy_noise) * tmax,
                                target_noise_clip=float(hp.noise_clip) * tmax, policy_delay=cfg.policy_delay)
    else:
        algo = rejax.SAC.create(**common, hidden_layer_sizes=tuple(cfg.hidden),
                                agent_kwargs={"activation": cfg.activation})
    algo = algo.replace(eval_callback=lambda algo, ts, rng: ())
    return algo, cfg, hp


def greedy_policy(name: str, algo, ts):
    """The deterministic policy of a trained rejax state as an ``elbow_jax.env.evaluate.Policy``."""
    import jax.numpy as jnp

    from elbow_jax.env import evaluate

    if name == "td3":
        fn = lambda obs: algo.actor.apply(ts.actor_ts.params, obs)
    else:
        def fn(obs):
            mean = algo.actor.apply(ts.actor_ts.params, obs, method="_action_dist").mean()
            return algo.actor.action_loc + jnp.tanh(mean) * algo.actor.action_scale
    return evaluate.stateless(lambda obs, state, params: jnp.reshape(fn(obs), ()))


def worker(name: str, seeds: int, episodes: int, steps: int) -> dict:
    from elbow_jax.cli.cpu import configure_cpu

    configure_cpu(single_run=True)
    import jax

    jax.config.update("jax_enable_compilation_cache", False)
    from elbow_jax.env import evaluate

    algo, cfg, hp = make_algo(name, episodes, steps)
    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    out = {"impl": f"rejax {name}", "seeds": seeds, "episodes": episodes, "steps": steps,
           "env_steps": episodes * steps * cfg.n_envs, "updates": (episodes * steps - cfg.learning_starts) * cfg.updates_per_step}
    t0 = time.perf_counter()
    one = jax.jit(algo.train).lower(keys[0]).compile()
    out["compile_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    ts0 = jax.block_until_ready(one(keys[0]))[0]
    out["run_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    many = jax.jit(jax.vmap(algo.train)).lower(keys).compile()
    out["compile_vmap_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    ts = jax.block_until_ready(many(keys))[0]
    out["vmap_s"] = time.perf_counter() - t0

    def score(ts):
        return evaluate.evaluate(greedy_policy(name, algo, ts), hp.env)[1]

    m = jax.jit(jax.vmap(score))(ts)
    out["metrics"] = {k: [float(v) for v in m[k]] for k in m}
    out["machine"] = machine_info()
    del ts0
    return out


def main(argv=None) -> int:
    p = OneLineParser(description="rejax TD3/SAC on the elbow MDP (same settings as ours)")
    p.add_argument("--algo", choices=("td3", "sac"), required=True)
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--episodes", type=int, default=300)
    p.add_argument("--steps", type=int, default=300)
    a = p.parse_args(argv)
    if min(a.seeds, a.episodes, a.steps) < 1:
        p.error("--seeds, --episodes and --steps must be positive")
    emit_json(worker(a.algo, a.seeds, a.episodes, a.steps))
    return 0


if __name__ == "__main__":
    sys.exit(main())
