"""What the replay actor-critics (:mod:`.td3`, :mod:`.sac`) share: the continuous env, the critics, the
exploring and storing env step, an episode's random numbers, the episode loop's frame (per-episode rates, the
in-scan greedy evaluation, ``run`` and ``train``), and the greedy tanh policy with its saving functions.

Both act in the tanh's [-1, 1] action space and store torques in N·m (:func:`scale_action`,
:func:`unscale_action`); the critics see actions normalised to [-1, 1]. Parameters are flat float32 vectors,
the critics' stacked ``(n_critics, P)`` and applied together by :meth:`Nets.q_all`.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax

import elbow_jax.env.evaluate as evaluate
import elbow_jax.agents.common as common
import elbow_jax.agents.evaluation as evaluation
import elbow_jax.agents.replay as replay
import elbow_jax.agents.schedules as schedules
from elbow_jax.agents.networks import MLP, as_tree, flat_apply, init_flat
from elbow_jax.agents.replay import buffer_add, buffer_gather

ENV_MAX_ACTIONS = 11  # unused by a continuous learner; the EnvParams default, so hp.env equals the DQN's MDP


def scale_action(u, low, high):
    """[-1, 1] -> N·m."""
    return low + (u + 1.0) * 0.5 * (high - low)


def unscale_action(a, low, high):
    """N·m -> [-1, 1]."""
    return 2.0 * (a - low) / (high - low) - 1.0


def nanmean(x):
    """Mean of the non-NaN entries; NaN if there are none."""
    n = jnp.sum(~jnp.isnan(x))
    return jnp.where(n > 0, jnp.nansum(x) / jnp.maximum(n, 1), jnp.nan).astype(jnp.float32)


def make_env(config):
    """The env of ``config`` (``config.env``, ``config.env_options``) with continuous torque."""
    return common.make_env(config.env, True, ENV_MAX_ACTIONS, config.env_options)


def make_critic(config) -> MLP:
    """A Q-network on ``[obs, action in [-1, 1]]``: ``config.critic_hidden`` where a config has it non-empty, else
    ``config.hidden``; ``config.activation``, optional LayerNorm."""
    hidden = getattr(config, "critic_hidden", ()) or config.hidden
    return MLP(tuple(hidden), 1, config.activation, config.critic_layernorm)


def make_optimizer():
    """Adam with an injected learning rate (:func:`with_lr` sets it per episode)."""
    return optax.inject_hyperparams(optax.adam)(learning_rate=1e-3)


def with_lr(opt_state, lr):
    """``opt_state`` of :func:`make_optimizer` with its learning rate set to ``lr``."""
    return opt_state._replace(hyperparams={**opt_state.hyperparams, "learning_rate": jnp.asarray(lr, jnp.float32)})


def lr_fraction(config, hp, episode):
    """The learning rates' factor at (0-based) ``episode``: linear from 1 to ``hp.lr_final_frac`` at the last."""
    return schedules.linear(1.0, hp.lr_final_frac, max(config.n_episodes - 1, 1), episode)


class Nets(NamedTuple):
    """The env, its widths, the actor and critic MLPs with their flat-parameter ``apply``, the buffer's layout."""

    env: Any
    obs_dim: int
    act_dim: int
    actor: MLP
    critic: MLP
    actor_apply: Callable
    critic_apply: Callable
    lay: replay.Layout
    critic_obs_scale: float = 1.0  # the critics see ``obs · critic_obs_scale`` (1: the raw observation)

    def q_all(self, critics, obs, u):
        """``(n_critics, batch)`` Q-values of normalised actions ``u`` under the stacked ``critics``."""
        x = jnp.concatenate([obs if self.critic_obs_scale == 1.0 else obs * self.critic_obs_scale, u], -1)
        return jax.vmap(lambda c: self.critic_apply(c, x)[..., 0])(critics)


def make_nets(config, make_actor: Callable) -> Nets:
    """The :class:`Nets` of ``config``, the actor from ``make_actor(config, action_dim)`` (``config.critic_obs_scale``
    where a config has it)."""
    env = make_env(config)
    obs_dim, act_dim = env.obs_shape[0], env.action_dim
    actor, critic = make_actor(config, act_dim), make_critic(config)
    return Nets(env, obs_dim, act_dim, actor, critic, flat_apply(actor, obs_dim),
                flat_apply(critic, obs_dim + act_dim), replay.layout(obs_dim, act_dim),
                float(getattr(config, "critic_obs_scale", 1.0)))


def init_nets(nets: Nets, config, key, n_critics: int, env_params):
    """``(key, actor, critics, obs, env_state, buffer)``: fresh flat actor, ``n_critics`` stacked critics,
    ``config.n_envs`` reset envs and an empty buffer of ``config.buffer_size`` rows."""
    key, k_actor, k_critic, k_env = jax.random.split(key, 4)
    actor = init_flat(nets.actor, k_actor, nets.obs_dim)
    critics = jax.vmap(lambda k: init_flat(nets.critic, k, nets.obs_dim + nets.act_dim))(
        jax.random.split(k_critic, n_critics))
    obs, env_state = jax.vmap(nets.env.reset, in_axes=(0, None))(jax.random.split(k_env, config.n_envs), env_params)
    buffer = jnp.zeros((config.buffer_size, nets.lay.width), jnp.float32)
    return key, actor, critics, obs, env_state, buffer


class EpisodeNoise(NamedTuple):
    """All of an episode's random numbers, leading axis ``steps_per_episode``."""

    step_keys: jax.Array  # (steps, n_envs) env keys
    u_random: jax.Array   # (steps, n_envs, act_dim) uniforms of the warm-up actions
    eps_act: jax.Array    # (steps, n_envs, act_dim) standard normals of the exploring actions
    u_batch: jax.Array    # (steps, updates_per_step, batch_size) uniforms of the minibatch rows
    eps_update: jax.Array  # (steps, updates_per_step, ...) standard normals of the updates, ``update_shape``


def episode_noise(key, config, act_dim: int, update_shape: tuple) -> EpisodeNoise:
    """An episode's :class:`EpisodeNoise`, drawn at once; ``eps_update`` is ``(steps, updates_per_step) +
    update_shape``."""
    steps, n_envs, n_upd = config.steps_per_episode, config.n_envs, config.updates_per_step
    k1, k2, k3, k4, k5 = jax.random.split(key, 5)
    return EpisodeNoise(jax.random.split(k1, (steps, n_envs)), jax.random.uniform(k2, (steps, n_envs, act_dim)),
                        jax.random.normal(k3, (steps, n_envs, act_dim)),
                        jax.random.uniform(k4, (steps, n_upd, config.batch_size)),
                        jax.random.normal(k5, (steps, n_upd) + update_shape))


class Stored(NamedTuple):
    """One env step of :func:`make_store`: the envs after it, the buffer with its transitions, and a minibatch."""

    obs: jax.Array
    env_state: Any
    buffer: jax.Array
    reward: jax.Array    # (n_envs,)
    batches: jax.Array   # (updates_per_step, batch_size, width) rows drawn from the buffer
    learn: jax.Array     # whether learning_starts transitions are stored
    err2: jax.Array      # mean over envs of Σ e² (rad²)


def make_store(config, nets: Nets) -> Callable:
    """``store(obs, env_state, buffer, u, noise, global_step, env_params) -> Stored``: one step of the
    ``n_envs`` envs under ``u`` in [-1, 1] (uniform until ``learning_starts`` transitions are stored),
    its transitions written to the buffer, and the step's minibatches drawn from it (``noise``: this step's
    :class:`EpisodeNoise` entries)."""
    n_envs = config.n_envs

    def store(obs, env_state, buffer, u, noise: EpisodeNoise, global_step, env_params) -> Stored:
        low, high = nets.env.torque_bounds(env_params)
        u = jnp.where(global_step * n_envs < config.learning_starts, 2.0 * noise.u_random - 1.0, u)
        action = scale_action(u, low, high)
        obs2, env_state, reward, terminated, _, info = jax.vmap(nets.env.step, in_axes=(0, 0, 0, None))(
            noise.step_keys, env_state, action, env_params)
        rows = replay.rows(nets.lay, obs, action, reward, info["final_observation"], terminated)
        buffer = buffer_add(buffer, rows, global_step * n_envs)
        n_stored = (global_step + 1) * n_envs
        # Sampled here, outside the learner's cond: the buffer never enters a branch, so it is never copied.
        batches = buffer_gather(buffer, noise.u_batch, jnp.minimum(n_stored, config.buffer_size))
        err2 = jnp.mean(jnp.sum(jnp.reshape(info["error"] ** 2, (n_envs, -1)), -1))
        return Stored(obs2, env_state, buffer, reward, batches, n_stored >= config.learning_starts, err2)

    return store


# --------------------------------------------------------------------------- the episode loop's frame

def begin_episode(ts, config, hp, episode, rates: dict):
    """``(ts, k_ep)``: ``ts`` with its key split off and each optimizer state named in ``rates`` (field ->
    base learning rate) at ``rate · lr_fraction(episode)``; ``k_ep`` is the episode's key."""
    key, k_ep = jax.random.split(ts.key)
    frac = lr_fraction(config, hp, episode)
    return ts.replace(key=key, **{f: with_lr(getattr(ts, f), lr * frac) for f, lr in rates.items()}), k_ep


def make_greedy_eval(env, config, mean: Callable) -> Callable:
    """``evaluate(actor, hp) -> (mste, return)``: :func:`~.evaluation.greedy_batch` of the policy
    ``tanh(mean(actor, obs))`` scaled onto the torque bounds, ``config.eval_episodes`` episodes."""

    def evaluate_greedy(actor, hp):
        low, high = env.torque_bounds(hp.env)
        return evaluation.greedy_batch(env, lambda obs: scale_action(jnp.tanh(mean(actor, obs)), low, high), hp.env,
                                       config.steps_per_episode, config.eval_episodes)

    return evaluate_greedy


def end_episode(ts, scored, episode, config, evaluate: Callable):
    """``(ts, eval_history)`` after an episode: ``ts.best`` updated by :func:`~.evaluation.maybe_evaluate` of
    the ``scored`` actor (``evaluate(actor) -> (mste, return)``); ``eval_mste``, ``eval_return`` (NaN when the
    episode is not evaluated)."""
    best, eval_mste, eval_return = evaluation.maybe_evaluate(ts.best, scored, episode, config.eval_every,
                                                             config.n_episodes, evaluate)
    return ts.replace(best=best), {"eval_mste": eval_mste, "eval_return": eval_return}


def make_loop(config, init: Callable, episode: Callable):
    """``(train, init, run)`` of ``episode(ts, hp, ep) -> (ts, history)``: ``run(state, hp, first_episode,
    n_episodes)`` scans ``n_episodes`` (static) episodes from ``first_episode``; ``train(key, hp)`` is ``init``
    then all ``config.n_episodes``."""

    def run(ts, hp, first_episode, n_episodes: int):
        return jax.lax.scan(lambda t, ep: episode(t, hp, ep), ts, first_episode + jnp.arange(n_episodes))

    def train(key, hp):
        return run(init(key, hp), hp, 0, config.n_episodes)

    return train, init, run


# --------------------------------------------------------------------------- policy, saving

def select_params(ts, which: str = "best"):
    """The actor of ``ts.best`` (``"best"``; the final one if never evaluated) or ``ts.actor`` (``"final"``)."""
    return evaluation.select(ts.best, ts.actor, which)


def actor_tree(params, config, make_actor: Callable):
    """The actor's flax pytree of ``params`` (a flat vector or already a pytree): what a run folder stores."""
    env = make_env(config)
    return as_tree(params, make_actor(config, env.action_dim), env.obs_shape[0])


def greedy_policy(actor_params, config, make_actor: Callable) -> evaluate.Policy:
    """``tanh`` of the actor's first ``action_dim`` outputs (its mean) onto the torque bounds, as a controller."""
    env = make_env(config)
    net = make_actor(config, env.action_dim)
    tree = as_tree(actor_params, net, env.obs_shape[0])

    def act(obs, state, params):
        low, high = env.torque_bounds(params)
        mean = net.apply(tree, obs)[..., :env.action_dim]
        return env.action_to_torque(scale_action(jnp.tanh(mean), low, high), params)

    return evaluate.stateless(act)


class ActorFunctions(NamedTuple):
    """A replay actor-critic's module-level policy and saving functions (:func:`actor_functions`)."""

    greedy_policy: Callable      # (actor_params, config) -> Policy: flat vector or flax pytree
    policy: Callable             # (ts, config, which="best") -> Policy: the "best" evaluated or "final" actor
    params_to_save: Callable     # (params, config) -> the actor's flax pytree (what a run folder stores)
    policy_from_saved: Callable  # (tree, config) -> Policy


def actor_functions(make_actor: Callable) -> ActorFunctions:
    """The :class:`ActorFunctions` of a learner whose actor is ``make_actor(config, action_dim)`` and whose greedy
    action is ``tanh`` of its first ``action_dim`` outputs (:func:`greedy_policy`)."""

    def greedy(actor_params, config) -> evaluate.Policy:
        """The greedy policy (``tanh`` of the actor's mean) of a flat vector or flax pytree, as a controller."""
        return greedy_policy(actor_params, config, make_actor)

    def policy(ts, config, which: str = "best") -> evaluate.Policy:
        """The greedy policy of the ``"best"`` evaluated or the ``"final"`` actor of the train state ``ts``."""
        return greedy(select_params(ts, which), config)

    return ActorFunctions(greedy, policy, lambda params, config: actor_tree(params, config, make_actor), greedy)
