"""Soft actor-critic for continuous torque, in one ``lax.scan``, in the PureJaxRL style.

Haarnoja et al. (2018, "SAC: algorithms and applications"): a Gaussian actor
squashed by tanh onto the torque range ``env.torque_bounds``, two Q-networks
(the min of the two in the targets and in the actor loss), Polyak-averaged
target critics, and a temperature α tuned so that the policy's entropy moves
toward a target. Loop structure, random warm-up, counters and truncation
handling as in :mod:`.td3`
(the pieces both share: :mod:`.actor_critic`).

Each gradient step, in this order (as CleanRL and SB3):

1. critics: ``y = r + γ (1 - terminated) (min_i Q⁻_i(s', a') - α log π(a'|s'))``, ``a' ~ π(·|s')``;
2. actor: minimise ``E[α log π(a|s) - min_i Q_i(s, a)]``, ``a ~ π(·|s)`` (reparametrised), with the new critics;
3. temperature: minimise ``-log α · (log π(a|s) + H̄)`` (α = exp(log α)); α rises while the entropy
   ``-log π`` is below the target ``H̄`` and falls while it is above;
4. target critics: ``θ⁻ ← τ θ + (1 - τ) θ⁻``.

Log-probabilities are those of the action in the tanh's [-1, 1] space (SB3's
convention): ``log N(u; m, σ) - Σ log(1 - tanh(u)²)`` with ``a = tanh(u)``, the
last term computed as ``2 (log 2 - u - softplus(-2u))``. The target entropy is
``H̄ = target_entropy · action_dim``, by default 0 per dimension (not the usual -1, see below).
The log-std is squashed smoothly into [LOG_STD_MIN, LOG_STD_MAX].

The temperature target (issue 22, item 3; seeds whose in-scan greedy MSTE reaches and keeps 2 % of trajopt,
5 seeds each): ``python benchmarks/tune.py --agent sac --target-entropy=-1,0``: **0: 5/5** (final greedy MSTE
0.0353 0.0353 0.0353 0.0352 0.0354 rad², median +1.6 %), -1 (the former default): 4/5 (0.0354 0.0348 0.0352
0.0358 0.0350; 2-3/5 in the earlier time-to-quality runs); ``--target-entropy=-3,-6``: 1/5, 0/5 (median +14 %,
+24 %). A lower target makes the policy near-deterministic before the critics have resolved the hold's small
torques. Preliminary (2 cores, load 2-15).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

import elbow_jax.agents.actor_critic as ac
import elbow_jax.agents.common as common
import elbow_jax.agents.evaluation as evaluation
import elbow_jax.agents.replay as replay
import elbow_jax.agents.spec as spec
from elbow_jax.agents.actor_critic import ENV_MAX_ACTIONS, make_env, nanmean, select_params, unscale_action, with_lr
from elbow_jax.agents.evaluation import Best
from elbow_jax.agents.networks import MLP
from elbow_jax.env import EnvParams, EnvState

NAME, DISCRETE = "sac", False
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """Static settings: shapes and loop lengths (changing one recompiles).

    Attributes:
      hidden: hidden widths of the actor's and each critic's MLP.
      activation: hidden activation of both, ``"relu"`` or ``"tanh"`` (smooth: a smooth critic has a
        smooth action gradient near the set point, which the hold's precision needs).
      critic_layernorm: LayerNorm before each hidden activation of the critics.
      buffer_size: replay capacity in transitions.
      batch_size: minibatch size.
      n_envs: envs stepped together; each step adds ``n_envs`` transitions.
      n_episodes, steps_per_episode: loop lengths (the horizon is ``steps_per_episode``).
      learning_starts: transitions stored (with uniform random actions) before the first gradient step.
      updates_per_step: gradient steps per (vectorized) env step.
      eval_every: episodes between greedy evaluations inside the scan (and the last episode).
      eval_episodes: greedy episodes per evaluation, a fixed batch from EVAL_SEED scored by its mean return
        (0: 16 when the env draws tasks or patients, 1 on a fixed task such as the paper's).
      env: ``"elbow"`` or ``"arm"``.
    """

    hidden: tuple[int, ...] = (64, 64)
    activation: str = "tanh"
    critic_layernorm: bool = False
    buffer_size: int = 100_000
    batch_size: int = 64
    n_envs: int = 1
    n_episodes: int = 300
    steps_per_episode: int = 300
    learning_starts: int = 1_000
    updates_per_step: int = 1
    eval_every: int = 10
    eval_episodes: int = 0
    env: str = "elbow"
    env_options: tuple = ()  # static (keyword, value) pairs of the elbow env (obs mode, delay)

    def validate(self) -> "SACConfig":
        """Raise ``ValueError`` naming the first invalid field; return self."""
        common.check_config(self, ("buffer_size", "batch_size", "n_envs", "n_episodes", "steps_per_episode",
                                   "learning_starts", "updates_per_step", "eval_every"), replay=True)
        return self


Config = SACConfig


@struct.dataclass
class HParams:
    """Traced hyperparameters (each leaf may carry a batch axis under vmap).

    Attributes:
      env: the MDP, :class:`~elbow_jax.env.EnvParams`.
      lr_actor, lr_critic, lr_alpha: Adam learning rates (actor, critics, log α).
      gamma: discount factor.
      tau: Polyak rate of the target critics (every gradient step).
      init_alpha: the temperature α before the first step.
      target_entropy: target entropy per action dimension (nats, in the [-1, 1] action space).
      lr_final_frac: the three learning rates decay linearly per episode from ``lr`` to ``lr · lr_final_frac``
        at the last episode (1: constant).
    """

    env: EnvParams = EnvParams()
    lr_actor: float = 1e-3
    lr_critic: float = 1e-3
    lr_alpha: float = 1e-3
    gamma: float = 0.99
    tau: float = 0.005
    init_alpha: float = 0.1
    target_entropy: float = 0.0
    lr_final_frac: float = 0.1


_AGENT_FIELDS = ("lr_actor", "lr_critic", "lr_alpha", "gamma", "tau", "init_alpha", "target_entropy", "lr_final_frac")


def make_hparams(config: SACConfig = SACConfig(), **flat: Any) -> HParams:
    """Validated :class:`HParams` from flat names: agent fields, ``lr`` (all three rates), else env fields."""
    if "lr" in flat:
        lr = flat.pop("lr")
        for k in ("lr_actor", "lr_critic", "lr_alpha"):
            flat.setdefault(k, lr)
    agent, rest = common.split_agent_fields(flat, _AGENT_FIELDS)
    env = common.env_params(config.env, ENV_MAX_ACTIONS, config.steps_per_episode, rest)
    hp = HParams(env=env, **agent)
    common.check_ranges(hp, {
        "lr_actor": lambda v: v > 0, "lr_critic": lambda v: v > 0, "lr_alpha": lambda v: v >= 0,
        "gamma": lambda v: (v >= 0) & (v <= 1), "tau": lambda v: (v > 0) & (v <= 1),
        "init_alpha": lambda v: v > 0, "target_entropy": lambda v: v == v,
        "lr_final_frac": lambda v: (v > 0) & (v <= 1)}, "HParams")
    return hp


def squash_log_std(raw):
    """Network output -> log σ in [LOG_STD_MIN, LOG_STD_MAX] (smooth)."""
    return LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (jnp.tanh(raw) + 1.0)


def tanh_gaussian_log_prob(mean, log_std, u):
    """``log π(tanh(u))`` (last axis summed) of ``a = tanh(u)``, ``u ~ N(mean, exp(log_std)²)``."""
    z = (u - mean) * jnp.exp(-log_std)
    log_normal = -0.5 * z ** 2 - log_std - 0.5 * math.log(2.0 * math.pi)
    log_det = 2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u))  # log(1 - tanh(u)²), stable
    return jnp.sum(log_normal - log_det, axis=-1)


def sample_action(mean, log_std, eps):
    """Reparametrised ``(a, log π(a))``: ``a = tanh(mean + σ eps)`` in [-1, 1]."""
    u = mean + jnp.exp(log_std) * eps
    return jnp.tanh(u), tanh_gaussian_log_prob(mean, log_std, u)


def td_target(reward, terminated, gamma, q_next, alpha, log_prob_next):
    """``r + γ (1 - terminated) (min_i Q⁻_i(s', a') - α log π(a'|s'))``; ``q_next`` is ``(2, batch)``.

    A truncation is not ``terminated``: it bootstraps from the stored ``final_observation``.
    """
    return reward + gamma * (1.0 - terminated) * (jnp.min(q_next, axis=0) - alpha * log_prob_next)


def alpha_loss(log_alpha, log_prob, target_entropy):
    """``-log α · mean(log π + H̄)`` with ``log π`` held fixed: its gradient raises α when the entropy is below H̄."""
    return -log_alpha * jnp.mean(jax.lax.stop_gradient(log_prob) + target_entropy)


@struct.dataclass
class TrainState:
    """The training carry. Parameters are flat float32 vectors; the critics' are stacked ``(2, P)``."""

    actor: jax.Array
    critics: jax.Array
    target_critics: jax.Array
    log_alpha: jax.Array
    actor_opt: Any
    critic_opt: Any
    alpha_opt: Any
    buffer: jax.Array
    obs: jax.Array
    env_state: EnvState
    key: jax.Array
    best: Best


def make_actor(config: SACConfig, action_dim: int) -> MLP:
    """Outputs ``[mean (action_dim), raw log-std (action_dim)]``."""
    return MLP(tuple(config.hidden), 2 * action_dim, config.activation)


def make_target(config: SACConfig):
    """``target(actor, target_critics, log_alpha, batch, eps, hp) -> y``: the critics' soft regression target of
    packed buffer rows, ``a' = tanh(m + σ eps)`` (``eps``: standard normals ``(batch, action_dim)``)."""
    nets = ac.make_nets(config, make_actor)
    act_dim = nets.act_dim

    def target(actor, target_critics, log_alpha, batch, eps, hp: HParams):
        _, _, reward, next_obs, terminated = replay.unpack(nets.lay, batch)
        out = nets.actor_apply(actor, next_obs)
        u_next, logp_next = sample_action(out[..., :act_dim], squash_log_std(out[..., act_dim:]), eps)
        q_next = nets.q_all(target_critics, next_obs, u_next)
        return td_target(reward, terminated, hp.gamma, q_next, jnp.exp(log_alpha), logp_next)

    return target


def make_train(config: SACConfig = SACConfig()):
    """Return ``(train, init, run)`` closures for ``config``; see the module docstring.

    - ``init(key, hparams) -> TrainState``
    - ``run(state, hparams, first_episode, n_episodes) -> (state, history)``:
      ``n_episodes`` static, ``first_episode`` an unbatched int; chunked runs equal one long run.
    - ``train(key, hparams)``: ``init`` then all ``config.n_episodes`` episodes.

    ``history`` holds per-episode arrays: ``episode_return`` (mean over envs of
    the summed reward), ``mste`` (mean over envs and steps of Σ e², rad²),
    ``critic_loss`` (summed critics' MSE), ``actor_loss`` and ``entropy``
    (``-log π`` of the actor's samples), each the mean over the episode's
    gradient steps (NaN before learning starts), ``alpha`` (α at the episode's
    end), ``eval_mste``, ``eval_return`` (greedy evaluation, means over its
    ``eval_episodes`` episodes; NaN on episodes without one).
    """
    config.validate()
    nets = ac.make_nets(config, make_actor)
    env, lay, q_all, act_dim = nets.env, nets.lay, nets.q_all, nets.act_dim
    tx = ac.make_optimizer()
    store = ac.make_store(config, nets)
    steps = config.steps_per_episode

    def dist(actor, obs):
        out = nets.actor_apply(actor, obs)
        return out[..., :act_dim], squash_log_std(out[..., act_dim:])

    def init(key, hp: HParams) -> TrainState:
        key, actor, critics, obs, env_state, buffer = ac.init_nets(nets, config, key, 2, hp.env)
        log_alpha = jnp.log(jnp.asarray(hp.init_alpha, jnp.float32))
        return TrainState(actor, critics, critics, log_alpha, with_lr(tx.init(actor), hp.lr_actor),
                          with_lr(tx.init(critics), hp.lr_critic), with_lr(tx.init(log_alpha), hp.lr_alpha),
                          buffer, obs, env_state, key, evaluation.init_best(actor))

    target = make_target(config)

    def critic_loss(critics, actor, target_critics, log_alpha, batch, eps, hp: HParams):
        obs, a, _, _, _ = replay.unpack(lay, batch)
        low, high = env.torque_bounds(hp.env)
        y = target(actor, target_critics, log_alpha, batch, eps, hp)
        q = q_all(critics, obs, unscale_action(a, low, high))
        return jnp.sum(jnp.mean((q - jax.lax.stop_gradient(y)[None]) ** 2, axis=1))

    def actor_loss(actor, critics, log_alpha, obs, eps):
        u, logp = sample_action(*dist(actor, obs), eps)
        return jnp.mean(jnp.exp(log_alpha) * logp - jnp.min(q_all(critics, obs, u), axis=0)), logp

    def gradient_step(nets, batch, eps, hp: HParams):
        actor, critics, t_critics, log_alpha, a_opt, c_opt, al_opt = nets
        c_loss, grads = jax.value_and_grad(critic_loss)(critics, actor, t_critics, log_alpha, batch, eps[0], hp)
        updates, c_opt = tx.update(grads, c_opt, critics)
        critics = optax.apply_updates(critics, updates)
        obs = replay.unpack(lay, batch)[0]
        (a_loss, logp), grads = jax.value_and_grad(actor_loss, has_aux=True)(actor, critics, log_alpha, obs, eps[1])
        updates, a_opt = tx.update(grads, a_opt, actor)
        actor = optax.apply_updates(actor, updates)
        grad = jax.grad(alpha_loss)(log_alpha, logp, hp.target_entropy * act_dim)
        updates, al_opt = tx.update(grad, al_opt, log_alpha)
        log_alpha = optax.apply_updates(log_alpha, updates)
        t_critics = optax.incremental_update(critics, t_critics, hp.tau)
        return (actor, critics, t_critics, log_alpha, a_opt, c_opt, al_opt), (c_loss, a_loss, -jnp.mean(logp))

    def update(nets, batches, eps, hp: HParams):
        nets, out = jax.lax.scan(lambda n, xs: gradient_step(n, xs[0], xs[1], hp), nets, (batches, eps))
        return nets, tuple(jnp.mean(v) for v in out)

    def env_step(ts: TrainState, hp: HParams, global_step, noise: ac.EpisodeNoise):
        u, _ = sample_action(*dist(ts.actor, ts.obs), noise.eps_act)
        s = store(ts.obs, ts.env_state, ts.buffer, u, noise, global_step, hp.env)
        nets = (ts.actor, ts.critics, ts.target_critics, ts.log_alpha, ts.actor_opt, ts.critic_opt, ts.alpha_opt)
        nan = jnp.float32(jnp.nan)
        nets, losses = jax.lax.cond(s.learn, lambda n: update(n, s.batches, noise.eps_update, hp),
                                    lambda n: (n, (nan, nan, nan)), nets)
        ts = TrainState(*nets, s.buffer, s.obs, s.env_state, ts.key, ts.best)
        return ts, (jnp.mean(s.reward), s.err2) + losses

    evaluate_greedy = ac.make_greedy_eval(env, config, lambda actor, obs: dist(actor, obs)[0])

    def episode(ts: TrainState, hp: HParams, ep):
        ts, k_ep = ac.begin_episode(ts, config, hp, ep, {"actor_opt": hp.lr_actor, "critic_opt": hp.lr_critic,
                                                         "alpha_opt": hp.lr_alpha})
        noise = ac.episode_noise(k_ep, config, act_dim, (2, config.batch_size, act_dim))  # critic and actor
        ts, (reward, err2, c_loss, a_loss, entropy) = jax.lax.scan(
            lambda t, xs: env_step(t, hp, ep * steps + xs[0], xs[1]), ts, (jnp.arange(steps), noise))
        ts, ev = ac.end_episode(ts, ts.actor, ep, config, lambda a: evaluate_greedy(a, hp))
        return ts, {"episode_return": jnp.sum(reward), "mste": jnp.mean(err2), "critic_loss": nanmean(c_loss),
                    "actor_loss": nanmean(a_loss), "entropy": nanmean(entropy), "alpha": jnp.exp(ts.log_alpha), **ev}

    return ac.make_loop(config, init, episode)


# --------------------------------------------------------------------------- policy, saving, export

# greedy_policy(actor_params, config): the deterministic policy tanh(mean) of an actor (flat vector or flax pytree)
# as a torque controller; policy(ts, config, which="best"|"final"), params_to_save, policy_from_saved(tree, config)
greedy_policy, policy, params_to_save, policy_from_saved = ac.actor_functions(make_actor)


def deploy_spec(tree, config: SACConfig, hparams: HParams) -> dict:
    """The export spec of a saved actor: its mean head (the log-std outputs dropped) and a tanh head onto the
    torque bounds."""
    env = make_env(config)
    return spec.spec(NAME, config, hparams, env, greedy_policy(tree, config),
                     spec.layers(tree, config.activation, n_out=env.action_dim), spec.tanh_head(env, hparams.env))


__all__ = ["NAME", "DISCRETE", "Config", "SACConfig", "HParams", "make_hparams", "make_train", "TrainState",
           "greedy_policy", "policy", "select_params", "params_to_save", "policy_from_saved", "deploy_spec",
           "td_target", "make_target", "tanh_gaussian_log_prob", "sample_action", "squash_log_std", "alpha_loss"]
