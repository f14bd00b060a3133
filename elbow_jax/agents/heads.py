"""Policy heads shared by the learners: the masked categorical over torque levels and the tanh-squashed Gaussian.

Pure ``jnp`` functions on the last axis. A level count (indices ``>=`` it invalid) or a boolean mask (the arm's
product action set) says which levels are valid; invalid logits are set to ``MASKED_LOGIT``, probability exactly 0
in float32.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

MASKED_LOGIT = -1e9


def _valid(valid, n: int):
    """A boolean mask of ``n`` actions from a count (indices ``< count`` valid) or a mask (the arm's product)."""
    valid = jnp.asarray(valid)
    return valid if valid.dtype == jnp.bool_ else jnp.arange(n) < valid


def masked_logits(logits, n_actions):
    """Logits of the invalid actions (``n_actions``: a count, indices ``>=`` it; or a boolean mask) set to -1e9
    (last axis): probability exactly 0 in float32."""
    return jnp.where(_valid(n_actions, logits.shape[-1]), logits, MASKED_LOGIT)


def categorical_logp_entropy(logits, action, n_actions):
    """``(log π(action), entropy)`` of the masked categorical."""
    logp_all = jax.nn.log_softmax(masked_logits(logits, n_actions), -1)
    valid = _valid(n_actions, logits.shape[-1])
    ent = -jnp.sum(jnp.where(valid, jnp.exp(logp_all) * logp_all, 0.0), -1)
    return jnp.take_along_axis(logp_all, action[..., None], -1)[..., 0], ent


def sample_discrete(logits, n_actions, gumbel):
    """``(action, log π(action))``: Gumbel-max sampling of the masked categorical (``gumbel`` like ``logits``)."""
    masked = masked_logits(logits, n_actions)
    action = jnp.argmax(masked + gumbel, -1)
    return action, jnp.take_along_axis(jax.nn.log_softmax(masked, -1), action[..., None], -1)[..., 0]


def gaussian_logp_entropy(mean, log_std, u):
    """``(log N(u; mean, σ), entropy)`` summed over the action axis (``u`` is the pre-tanh sample)."""
    logp = -0.5 * ((u - mean) / jnp.exp(log_std)) ** 2 - log_std - 0.5 * jnp.log(2 * jnp.pi)
    ent = log_std + 0.5 * jnp.log(2 * jnp.pi * jnp.e)
    return jnp.sum(logp, -1), jnp.sum(jnp.broadcast_to(ent, mean.shape), -1)


def squash(u, low, high):
    """``low + (tanh(u) + 1) / 2 · (high - low)``: the continuous head's torque (N·m)."""
    return low + 0.5 * (jnp.tanh(u) + 1.0) * (high - low)
