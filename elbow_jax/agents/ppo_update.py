"""PPO's learning step: GAE(λ) over a rollout, the clipped surrogate, and the epochs of minibatch Adam steps.

Pure functions of their arguments; :func:`make_update` closes over the static config, the
:class:`~elbow_jax.agents.ppo_heads.Heads` and the optimizer.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax
from jax.flatten_util import ravel_pytree


def gae(reward, value, next_value, terminated, done, gamma, lam):
    """``(advantages, value_targets)`` by a reverse scan over the leading (time) axis.

    ``δ_t = r_t + γ (1 - terminated_t) V(s'_t) - V(s_t)`` with ``s'_t`` the true
    successor (``final_observation``), ``A_t = δ_t + γ λ (1 - done_t) A_{t+1}``
    (``done`` = terminated or truncated cuts the trace), ``A_T = 0``.
    """
    def body(adv_next, x):
        r, v, nv, term, d = x
        delta = r + gamma * (1.0 - term) * nv - v
        adv = delta + gamma * lam * (1.0 - d) * adv_next
        return adv, adv

    xs = (reward, value, next_value, terminated.astype(reward.dtype), done.astype(reward.dtype))
    _, adv = jax.lax.scan(body, jnp.zeros_like(reward[0]), xs, reverse=True)
    return adv, adv + value


def clipped_surrogate(ratio, advantage, clip_eps):
    """PPO's loss ``-mean(min(ρ A, clip(ρ, 1 - ε, 1 + ε) A))``."""
    return -jnp.mean(jnp.minimum(ratio * advantage, jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * advantage))


def clip_apart(grads, max_norm):
    """``grads`` (``{"actor", "critic"[, "log_std"]}``) with the critic's and the rest's norms clipped apart to
    ``max_norm``: a burst of value error (an arm that spun over the top) must not shrink the policy's step to
    nothing, as one global norm would."""
    clip = lambda t: jax.tree.map(lambda x: x * jnp.minimum(1.0, max_norm / jnp.maximum(
        optax.tree.norm(t), 1e-12)), t)
    return {**grads, "critic": clip(grads["critic"]), **clip({k: v for k, v in grads.items() if k != "critic"})}


def make_update(config, heads, unravel, tx):
    """``update(params, opt_state, batch, key, hp) -> ((params, opt_state), stats)``: ``config.n_epochs`` passes
    of ``config.n_minibatches`` Adam steps over fresh permutations (one per epoch, from ``key``) of ``batch``.

    ``batch`` holds ``obs`` (normalised), ``action``, ``logp`` (the behaviour policy's), ``adv`` and ``target``,
    each with a leading axis of ``n_envs · rollout_steps``; ``stats`` are ``(loss, pg_loss, v_loss, entropy,
    approx_kl, clip_frac)`` per minibatch step, ``(n_epochs, n_minibatches)``.
    """
    batch_n = config.n_envs * config.rollout_steps
    mb_size = batch_n // config.n_minibatches

    def loss_fn(params, mb, hp):
        out, value, log_std = heads.apply(params, mb["obs"])
        logp, ent = heads.logp_entropy(out, log_std, mb["action"], hp.env)
        log_ratio = logp - mb["logp"]
        ratio = jnp.exp(log_ratio)
        adv = (mb["adv"] - jnp.mean(mb["adv"])) / (jnp.std(mb["adv"]) + 1e-8)
        pg = clipped_surrogate(ratio, adv, hp.clip_eps)
        v_loss = 0.5 * jnp.mean((value - mb["target"]) ** 2)
        entropy = jnp.mean(ent)
        total = pg + hp.vf_coef * v_loss - hp.ent_coef * entropy
        kl = jnp.mean((ratio - 1.0) - log_ratio)
        clip_frac = jnp.mean((jnp.abs(ratio - 1.0) > hp.clip_eps).astype(jnp.float32))
        return total, (pg, v_loss, entropy, kl, clip_frac)

    def sgd_step(carry, mb, hp):
        params, opt_state = carry
        (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, mb, hp)
        grads = ravel_pytree(clip_apart(unravel(grads), hp.max_grad_norm))[0]
        updates, opt_state = tx.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), (loss,) + aux

    def update(params, opt_state, batch, key, hp):
        def epoch(carry, k):
            perm = jax.random.permutation(k, batch_n)
            mbs = jax.tree.map(lambda x: x[perm].reshape((config.n_minibatches, mb_size) + x.shape[1:]), batch)
            return jax.lax.scan(lambda c, mb: sgd_step(c, mb, hp), carry, mbs)

        return jax.lax.scan(epoch, (params, opt_state), jax.random.split(key, config.n_epochs))

    return update
