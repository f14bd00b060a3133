"""rejax 0.1.3's PPO and PQN on the elbow MDP, through a gymnax-1.x adapter (a peer of ``time_to_quality.py``).

rejax calls ``env.step(key, state, action, params) -> (obs, state, reward, done, info)``;
``ElbowEnv.step`` returns gymnax 1.x's ``(obs, state, reward, terminated, truncated, info)``.
:class:`RejaxElbow` passes ``done = terminated | truncated`` (so rejax, like
PureJaxRL, treats the time limit as terminal: that is the peer as shipped).
The greedy MSTE is measured in rejax's own evaluation callback (inside its
scan): one deterministic episode from rest on ``ElbowEnv.step_env``, the
argmax of the actor's logits (PPO) or of the Q-values (PQN).

Nothing here imports jax at module level.
"""

from __future__ import annotations

import time


class RejaxElbow:
    """``ElbowEnv`` with the 5-tuple ``step`` rejax expects; everything else forwarded."""

    def __init__(self, env):
        self.env = env

    def __getattr__(self, name):
        if name == "env":  # not set yet (rejax deep-copies its config, env included)
            raise AttributeError(name)
        return getattr(self.env, name)

    def step(self, key, state, action, params):
        obs, state, reward, terminated, truncated, info = self.env.step(key, state, action, params)
        return obs, state, reward, terminated | truncated, {"terminated": terminated, "truncated": truncated}

    def reset(self, key, params):
        return self.env.reset(key, params)

    def step_env(self, key, state, action, params):
        return self.env.step_env(key, state, action, params)

    @property
    def default_params(self):
        return self.env.default_params


def _greedy_mste(env, params, act):
    import jax
    import jax.numpy as jnp

    obs, state = env.reset(jax.random.PRNGKey(10_007), params)

    def body(carry, _):
        obs, state = carry
        obs, state, _, _, info = env.step_env(None, state, act(obs), params)
        return (obs, state), info["error"] ** 2

    _, err2 = jax.lax.scan(body, (obs, state), None, length=int(params.max_steps_in_episode))
    return jnp.mean(err2)


def train_rejax(algo_name: str, settings: dict, seeds: int) -> dict:
    """Compile, then train ``seeds`` seeds one after another; greedy MSTE every ``eval_steps`` env steps.

    ``settings``: ``n_envs, rollout_steps, n_epochs, n_minibatches, lr, gamma, total_steps, eval_steps``
    plus ``gae_lambda, clip_eps, vf_coef, ent_coef, max_grad_norm, hidden`` (PPO) or
    ``lam, eps_start, eps_end, eps_decay, max_grad_norm, hidden`` (PQN).
    """
    import gymnax  # noqa: F401  (ElbowEnv then hands out gymnax's own spaces, which rejax checks)
    import jax
    import jax.numpy as jnp
    import rejax

    from elbow_jax.env import ElbowEnv, EnvParams

    env_params = EnvParams()
    env = RejaxElbow(ElbowEnv(11))
    s = settings
    common = dict(env=env, env_params=env_params, num_envs=s["n_envs"], num_steps=s["rollout_steps"],
                  num_epochs=s["n_epochs"], num_minibatches=s["n_minibatches"], learning_rate=s["lr"],
                  gamma=s["gamma"], max_grad_norm=s["max_grad_norm"], total_timesteps=s["total_steps"],
                  eval_freq=s["eval_steps"], skip_initial_evaluation=True)
    if algo_name == "ppo":
        algo = rejax.PPO.create(**common, gae_lambda=s["gae_lambda"], clip_eps=s["clip_eps"], vf_coef=s["vf_coef"],
                                ent_coef=s["ent_coef"],
                                agent_kwargs={"activation": s.get("activation", "tanh"),
                                              "hidden_layer_sizes": tuple(s["hidden"])})

        def cb(a, ts, rng):
            def act(obs):
                dist = a.actor.apply(ts.actor_ts.params, obs[None], method="_action_dist")
                return jnp.argmax(dist.logits[0])
            return _greedy_mste(env, env_params, act)
    elif algo_name == "pqn":
        algo = rejax.PQN.create(**common, td_lambda=s["lam"], eps_start=s["eps_start"], eps_end=s["eps_end"],
                                exploration_fraction=s["eps_decay"])

        def cb(a, ts, rng):
            return _greedy_mste(env, env_params, lambda obs: jnp.argmax(a.agent.apply(ts.q_ts.params, obs[None])[0]))
    else:
        raise ValueError(f"unknown rejax algorithm {algo_name!r}")
    algo = algo.replace(eval_callback=cb)
    train = jax.jit(lambda key: algo.train(key))
    t0 = time.perf_counter()
    compiled = train.lower(jax.random.PRNGKey(0)).compile()
    compile_s = time.perf_counter() - t0
    walls, cpus, curves = [], [], []
    for seed in range(seeds):
        t0, c0 = time.perf_counter(), time.process_time()
        _, mste = jax.block_until_ready(compiled(jax.random.PRNGKey(seed)))
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
        curves.append([float(x) for x in mste])
    n_eval = len(curves[0])
    return {"impl": f"rejax {algo_name}", "compile_s": compile_s, "wall_s": walls, "cpu_s": cpus,
            "eval_mste": curves, "eval_env_steps": [min((i + 1) * s["eval_steps"], s["total_steps"])
                                                    for i in range(n_eval)],
            "env_steps": s["total_steps"], "settings": s}
