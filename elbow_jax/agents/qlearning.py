"""What the two Q-learners (:mod:`.dqn`, :mod:`.pqn`) share: masked Q-values, ε-greedy over the valid torque
levels, the in-scan greedy evaluation, and the greedy policy of a trained Q-network (to evaluate, save, export).

The number of valid levels is traced (a count: indices ``< n`` valid; or a boolean mask, the arm's product
action set), so every function here masks the ``max_actions`` outputs rather than slicing them. Parameters are
one flat float32 vector in the training carry (:mod:`.networks`) or the flax pytree on disk; every function that
takes parameters accepts either.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

import elbow_jax.agents.evaluation as evaluation
import elbow_jax.agents.networks as networks
import elbow_jax.agents.spec as spec
import elbow_jax.env.evaluate as evaluate


def valid_mask(valid, n: int):
    """A boolean mask of ``n`` actions from a count (indices ``< count`` valid) or a boolean mask."""
    valid = jnp.asarray(valid)
    return valid if valid.dtype == jnp.bool_ else jnp.arange(n) < valid


def masked_q(q, valid):
    """Q-values with the invalid actions set to -inf (last axis).

    ``valid`` is a count ``n`` (indices ``< n`` are valid) or a boolean mask of the last axis.
    """
    return jnp.where(valid_mask(valid, q.shape[-1]), q, -jnp.inf)


def greedy_action(q, valid):
    """The masked argmax over the last axis: the greedy level among the valid ones."""
    return jnp.argmax(masked_q(q, valid), -1)


def random_valid_action(u, mask):
    """A uniform draw over the True entries of ``mask`` from uniforms ``u`` in [0, 1) (the k-th valid index)."""
    n = jnp.sum(mask, -1)
    k = jnp.minimum((u * n).astype(jnp.int32), n - 1)
    return jnp.argmax(jnp.cumsum(mask, axis=-1) > k[..., None], axis=-1)


def explore(q, valid, eps, u_explore, u_action):
    """ε-greedy action indices: where ``u_explore < eps`` the ``floor(u_action · n)``-th of the ``n`` valid
    actions (``valid``: a count or a boolean mask), else the masked argmax."""
    mask = valid_mask(valid, q.shape[-1])
    return jnp.where(u_explore < eps, random_valid_action(u_action, mask), greedy_action(q, mask))


def evaluate_greedy(env, q_apply, q_params, env_params, n_steps: int, eval_episodes: int):
    """``(mste_rad2, return)`` batch means of the greedy policy of flat ``q_params`` over the evaluation batch
    (:func:`elbow_jax.agents.evaluation.greedy_batch`); ``q_apply(flat, obs)`` is the network."""
    act = lambda obs: greedy_action(q_apply(q_params, obs), env.valid_action_mask(env_params))  # noqa: E731
    return evaluation.greedy_batch(env, act, env_params, n_steps, eval_episodes)


def q_values(params, obs, net: nn.Module, obs_dim: int):
    """Q-values ``(*batch, n_outputs)`` of ``net`` at observations ``obs`` (``(*batch, obs_dim)``)."""
    return net.apply(networks.as_tree(params, net, obs_dim), obs)


def greedy_policy(params, net: nn.Module, env) -> evaluate.Policy:
    """The greedy (masked argmax) policy of ``net`` with ``params`` (flat or pytree) as a torque controller."""
    tree = networks.as_tree(params, net, env.obs_shape[0])

    def act(obs, state, env_params):
        return env.action_to_torque(greedy_action(net.apply(tree, obs), env.valid_action_mask(env_params)),
                                    env_params)

    return evaluate.stateless(act)


def deploy_spec(name: str, tree, config, hparams, net: nn.Module, env) -> dict:
    """The export spec of a saved ReLU Q-network ``tree`` (LayerNorm or not): argmax over the valid levels."""
    policy = greedy_policy(jax.tree.map(jnp.asarray, tree), net, env)
    return spec.spec(name, config, hparams, env, policy, spec.layers(tree, "relu"), spec.argmax_head(env, hparams.env))


__all__ = ["valid_mask", "masked_q", "greedy_action", "random_valid_action", "explore", "evaluate_greedy",
           "q_values", "greedy_policy", "deploy_spec"]
