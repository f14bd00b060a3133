"""PPO's networks and its two action heads: everything that differs between masked torque levels and a Gaussian.

:mod:`.ppo` builds its training loop on :func:`make_heads` and never branches on the head itself.

- ``discrete`` (``config.discrete``): the actor's ``max_actions`` outputs are the logits of a categorical over the
  torque levels, those at indices ``>= n_actions`` (traced) masked (:func:`~elbow_jax.agents.heads.masked_logits`);
  it is sampled by Gumbel-max; the greedy action is the argmax.
- continuous: the actor's ``action_dim`` outputs are the mean of a Gaussian with a state-independent log σ (a
  parameter of its own), sampled in an unbounded space and squashed by ``tanh`` onto ``env.torque_bounds``
  (:func:`~elbow_jax.agents.heads.squash`); the log-probability is that of the pre-squash sample, where the tanh
  Jacobian cancels in the ratio; the greedy action is ``tanh`` of the mean.

The parameters live as one flat float32 vector: :func:`unraveler` gives back ``{"actor", "critic"[, "log_std"]}``.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax
from jax.flatten_util import ravel_pytree

import elbow_jax.agents.common as common
from elbow_jax.agents.heads import (categorical_logp_entropy, gaussian_logp_entropy, masked_logits,
                                    sample_discrete, squash)
from elbow_jax.agents.networks import MLP

#: ``(n_epochs, n_minibatches)`` of each head (key: ``discrete``) where the config leaves them 0 (issue 22, item 3).
#: The levels: 4 x 4 (the grids of :mod:`.ppo`'s docstring). Continuous: 8 x 8 minibatches of 128, 4x the Adam
#: steps on the same 300 rollouts (~2.5x the CPU: 6.5 s against 2.6 s per run at load 15-20), at
#: :data:`CONTINUOUS_ENT_COEF`; issue 22 H5's time-to-quality preset (formerly ``CONTINUOUS_CONFIG``), the default
#: since. Reach and keep 2 % of trajopt, one process per seed as ``benchmarks/time_to_quality.py`` runs them (load
#: 15-20, preliminary): 4/5 on seeds 0-4 (seed 4 at +3.0 %) and 5/5 on 5-9, no seed spinning; the former 4 x 4 at
#: entropy 1e-3: 2/5 and 0/5 (seeds 6, 8 spin to the end, 21-36 rad²); 8 epochs x 4 minibatches at 3e-3: 2/5
#: (docs/learners/time_to_quality.md).
HEAD_UPDATES = {True: (4, 4), False: (8, 8)}

#: The continuous head's entropy weight (issue 22, item 3), :func:`~elbow_jax.agents.ppo.make_hparams`'s default on
#: that head, set with the 8 x 8 updates of :data:`HEAD_UPDATES` (4/5 and 5/5, above). At 4 x 4 before (``python
#: benchmarks/tune.py --agent ppo --discrete 0 --n-epochs 4 --n-minibatches 4 --ent-coef 0.01,0.001,0
#: --init-log-std 0,-1``, 5 seeds, load ~20, preliminary): 0.01 0/5 (σ stays wide, the greedy mean drifts around
#: the hold); 1e-3 4/5 in that program but 1/5 with clip_eps, max_grad_norm, gae_lambda traced beside it and 2/5
#: one process per seed (a rounding, not a rate); 0: 1/5; init_log_std -1 worse at every weight; no neighbour
#: (ent_coef 3e-4-3e-3, lr 2e-3-5e-3, clip_eps 0.1, max_grad_norm 2, gae_lambda 0.9) above 3/5
#: (docs/learners/time_to_quality.md).
CONTINUOUS_ENT_COEF = 3e-3


class Actor(NamedTuple):
    """What the deterministic policy needs: all flat parameters and the observation statistics."""

    params: jax.Array
    obs_mean: jax.Array
    obs_var: jax.Array


def make_env(config):
    """The env of ``config`` (a :class:`~elbow_jax.agents.ppo.PPOConfig`) in its head's action mode."""
    return common.make_env(config.env, not config.discrete, config.max_actions, config.env_options)


def networks(config):
    """``(actor, critic, obs_dim, action_dim)``: the two MLPs and the widths they work on."""
    env = make_env(config)
    n_out = config.max_actions if config.discrete else env.action_dim
    actor = MLP(tuple(config.hidden), n_out, config.activation, head_scale=0.01)
    critic = MLP(tuple(config.hidden), 1, config.activation)
    return actor, critic, env.obs_shape[0], env.action_dim


def init_tree(config, key):
    """Fresh ``{"actor", "critic"[, "log_std"]}`` (log σ zero: :func:`make_heads`' ``init`` sets it)."""
    actor, critic, obs_dim, action_dim = networks(config)
    k_a, k_c = jax.random.split(key)
    x = jnp.zeros((obs_dim,))
    tree = {"actor": actor.init(k_a, x), "critic": critic.init(k_c, x)}
    if not config.discrete:
        tree["log_std"] = jnp.zeros((action_dim,), jnp.float32)
    return tree


def unraveler(config):
    """``flat -> {"actor", "critic"[, "log_std"]}`` (shapes only, no compute)."""
    shapes = jax.eval_shape(lambda: init_tree(config, jax.random.PRNGKey(0)))
    return ravel_pytree(jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes))[1]


def make_optimizer():
    """Adam with an injected learning rate (the loop anneals it)."""
    return optax.inject_hyperparams(optax.adam)(learning_rate=3e-4, eps=1e-5)


def greedy_action(out, env, env_params, discrete: bool):
    """The deterministic action of actor outputs ``out``: the argmax level index, or the torque (N·m)."""
    if discrete:
        return jnp.argmax(masked_logits(out, env.valid_action_mask(env_params)), -1)
    low, high = env.torque_bounds(env_params)
    return squash(out, low, high)


class Heads(NamedTuple):
    """The closures of :func:`make_heads`; ``flat`` is the parameter vector, ``obs_n`` a normalised observation.

    Attributes:
      init: ``(key, init_log_std) -> flat``: fresh parameters, log σ (continuous) set to ``init_log_std``.
      apply: ``(flat, obs_n) -> (out, value, log_std)``: actor outputs, V(s), log σ (None when discrete).
      value: ``(flat, obs_n) -> V(s)``.
      greedy: ``(flat, obs_n, env_params) -> env action`` (:func:`greedy_action`).
      noise: ``(key, shape) -> noise``: a rollout's noise, ``shape`` its leading ``(steps, n_envs)``.
      sample: ``(out, log_std, noise, env_params, low, high) -> (action, logp, env_action)``: the stored action
        (index, or pre-tanh sample), its log-probability, and what the env is stepped with.
      logp_entropy: ``(out, log_std, action, env_params) -> (logp, entropy)`` of stored actions.
      neutral: ``(env_params, n_envs) -> actions``: the middle torque level (0 N·m when continuous), per env.
    """

    init: Callable
    apply: Callable
    value: Callable
    greedy: Callable
    noise: Callable
    sample: Callable
    logp_entropy: Callable
    neutral: Callable


def make_heads(config) -> Heads:
    """The :class:`Heads` of ``config``'s action mode, ``config.discrete`` resolved here once."""
    env = make_env(config)
    actor_net, critic_net, _, action_dim = networks(config)
    unravel = unraveler(config)
    discrete = config.discrete

    def init(key, init_log_std):
        tree = init_tree(config, key)
        if not discrete:
            tree["log_std"] = jnp.full((action_dim,), init_log_std, jnp.float32)
        return ravel_pytree(tree)[0]

    def apply(flat, obs_n):
        tree = unravel(flat)
        out = actor_net.apply(tree["actor"], obs_n)
        value = critic_net.apply(tree["critic"], obs_n)[..., 0]
        log_std = tree["log_std"] if not discrete else None
        return out, value, log_std

    def value(flat, obs_n):
        return critic_net.apply(unravel(flat)["critic"], obs_n)[..., 0]

    def greedy(flat, obs_n, env_params):
        return greedy_action(actor_net.apply(unravel(flat)["actor"], obs_n), env, env_params, discrete)

    def noise(key, shape):
        if discrete:
            u = jax.random.uniform(key, shape + (config.max_actions,), minval=1e-10, maxval=1.0)
            return -jnp.log(-jnp.log(u))  # Gumbel: argmax(logits + g) samples the categorical
        return jax.random.normal(key, shape + (action_dim,))

    def sample(out, log_std, g, env_params, low, high):
        if discrete:
            action, logp = sample_discrete(out, env.valid_action_mask(env_params), g)
            return action, logp, action
        action = out + jnp.exp(log_std) * g
        return action, gaussian_logp_entropy(out, log_std, action)[0], squash(action, low, high)

    def logp_entropy(out, log_std, action, env_params):
        if discrete:
            return categorical_logp_entropy(out, action, env.valid_action_mask(env_params))
        return gaussian_logp_entropy(out, log_std, action)

    def neutral(env_params, n_envs):
        if not discrete:
            return jnp.zeros((n_envs, action_dim), jnp.float32)
        if hasattr(env_params, "n_actions"):
            return jnp.full((n_envs,), (jnp.asarray(env_params.n_actions) - 1) // 2, jnp.int32)
        n = jnp.asarray(env_params.n_levels)  # the arm: each joint's middle level
        return jnp.full((n_envs,), ((n[0] - 1) // 2) * env.levels_per_joint + (n[1] - 1) // 2, jnp.int32)

    return Heads(init, apply, value, greedy, noise, sample, logp_entropy, neutral)
