"""TD3 (and DDPG as a setting of it) for continuous torque, in one ``lax.scan``, in the PureJaxRL style.

Fujimoto et al. (2018): a deterministic actor ``μ(s)`` squashed by tanh onto ``env.torque_bounds``, ``n_critics``
Q-networks (2: clipped double Q), Polyak-averaged target networks, target policy smoothing (clipped Gaussian noise
on the target action) and delayed actor and target updates (every ``policy_delay`` gradient steps). DDPG
(Lillicrap et al.) is ``n_critics=1, policy_delay=1, policy_noise=0``: the registry name ``ddpg``.

Loop structure as in :mod:`.dqn`: an outer scan over episodes, an inner scan over the ``steps_per_episode`` steps
of ``n_envs`` synchronous envs. Each step stores ``n_envs`` transitions; until ``learning_starts`` transitions are
stored the actions are uniform over the torque range, then ``μ(s) + N(0, σ_k²)`` clipped to it, ``σ_k`` the
exploration schedule of episode k. From then on each step takes ``updates_per_step`` gradient steps.

Gradient steps are counted ``c = 1, 2, ...`` from the first one; every one updates the critics; the actor and all
target networks are updated on the steps with ``c % policy_delay == 0`` only (with the default 2: the 2nd, 4th,
...; Fujimoto's and SB3's convention). Every counter comes from the scan's ``xs``, so under vmap the
``lax.cond``s stay branches. Targets bootstrap through truncation: the buffer's ``next_obs`` is
``info["final_observation"]`` and only ``terminated`` stops the bootstrap; ``n_step > 1``: n-step targets cut at
episode ends (:mod:`.nstep`). Actions are stored in N·m; the critics see them normalised to [-1, 1]. The pieces
SAC shares (critics, replay step, tanh policy): :mod:`.actor_critic`.

Defaults' provenance (issue 22, item 3): a run's outcome is chaotic in the program's rounding, so only a count over
seeds means anything (docs, *Time to quality*, "TD3's seeds"). No setting tried reaches and keeps 2 % of trajopt
on 4 of 5 seeds ("TD3 and DDPG: the seeds search"): the defaults' misses are hold offsets frozen by the decaying
rates, on critics that overestimate by ≈ 2 (``benchmarks/td3_probe.py``; maximisation bias through a
near-deterministic buffer). Matching SAC on all but its stochastic actor (``actor_min_q``, ``target_from_actor``,
``pre_tanh_noise``, ``actor_noise``; off by default) removes the bias but gives 1/5 in four variants (H22).
A smaller ``gamma`` (0.9-0.97) and n-step targets (``n_step`` 3, 5; with γ 0.95-0.98, constant rates, wider
noise): 0-1/5 each ("The discount and n-step returns"). 5 critics with a mean-minus-std target, or 128-128 critics
(``target_rule``, ``critic_hidden``; off by default with the other critic switches): 0-2/5 ("Critic ensembles").
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

import elbow_jax.agents.actor_critic as ac
import elbow_jax.agents.common as common
import elbow_jax.agents.evaluation as evaluation
import elbow_jax.agents.nstep as nstep
import elbow_jax.agents.replay as replay
import elbow_jax.agents.schedules as schedules
import elbow_jax.agents.spec as spec
from elbow_jax.agents.actor_critic import (ENV_MAX_ACTIONS, make_env, nanmean, scale_action, select_params,
                                           unscale_action, with_lr)
from elbow_jax.agents.evaluation import Best
from elbow_jax.agents.networks import MLP
from elbow_jax.agents.nstep import smoothed_target_action, td_target
from elbow_jax.env import EnvParams, EnvState

NAME, DISCRETE = "td3", False


@dataclasses.dataclass(frozen=True)
class TD3Config:
    """Static settings: shapes and loop lengths (changing one recompiles).

    Attributes:
      hidden: hidden widths of the actor's and each critic's MLP.
      activation: hidden activation of both, ``"relu"`` or ``"tanh"`` (smooth: a smooth critic has a
        smooth action gradient near the set point, which the hold's precision needs).
      critic_layernorm: LayerNorm before each hidden activation of the critics.
      n_critics: 2 (TD3's clipped double Q: the min of the two targets) or 1 (DDPG).
      policy_delay: gradient steps per actor and target update (1: every step, DDPG).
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
      eval_target: the in-scan greedy evaluation (and so ``best``) scores the target actor, a Polyak average
        of the actor's weights (rate ``tau``), instead of the current actor.
      actor_min_q: the actor maximises ``min_i Q_i`` (SAC's loss) instead of ``Q₁`` (Fujimoto's).
      target_from_actor: the critics' target action is the current actor's (as SAC's), not the target actor's.
      pre_tanh_noise: exploration and smoothing noise go before the tanh (SAC's ``tanh(y + σ ε)``), not after it.
      n_step: the critics' targets are n-step returns cut at episode ends (:mod:`.nstep`); 1: the 1-step target.
      critic_hidden: the critics' hidden widths (the actor keeps ``hidden``); empty: ``hidden``.
      critic_obs_scale: the critics see the observation times this factor (1: raw; the hold's e ≈ 0.09 rad).
      huber_delta: the critics' loss is ``2 · huber(q - y, δ)`` (the squared error inside ``|q - y| <= δ``,
        linear outside); 0: the squared error.
      target_rule, ensemble_k: ``"min"`` (the min over the critics' targets: TD3's clipped double Q) or ``"mean_std"``
        (an ensemble's ``mean - ensemble_k · std`` over its ``n_critics`` <= MAX_CRITICS targets, ddof 0; the actor
        then maximises the critics' mean).
    """

    hidden: tuple[int, ...] = (64, 64)
    activation: str = "relu"
    critic_layernorm: bool = False
    n_critics: int = 2
    policy_delay: int = 2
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
    eval_target: bool = False
    actor_min_q: bool = False
    target_from_actor: bool = False
    pre_tanh_noise: bool = False
    n_step: int = 1
    critic_hidden: tuple[int, ...] = ()
    critic_obs_scale: float = 1.0
    huber_delta: float = 0.0
    target_rule: str = "min"
    ensemble_k: float = 1.0

    def validate(self) -> "TD3Config":
        """Raise ``ValueError`` naming the first invalid field; return self."""
        common.check_config(self, ("n_critics", "policy_delay", "buffer_size", "batch_size", "n_envs",
                                   "n_episodes", "steps_per_episode", "learning_starts", "updates_per_step",
                                   "eval_every", "n_step"), replay=True)
        name = type(self).__name__
        if self.target_rule not in ("min", "mean_std"):
            raise ValueError(f"{name}.target_rule must be 'min' or 'mean_std', got {self.target_rule!r}")
        most = MAX_CRITICS if self.target_rule == "mean_std" else 2
        if self.n_critics > most:
            raise ValueError(f"{name}.n_critics must be 1 to {most} with target_rule {self.target_rule!r}, "
                             f"got {self.n_critics}")
        if self.critic_hidden:
            common.check_hidden(self.critic_hidden, name, "critic_hidden")
        for field in ("critic_obs_scale", "huber_delta", "ensemble_k"):
            v = getattr(self, field)
            bad = isinstance(v, bool) or not isinstance(v, (int, float))
            if bad or v < 0 or (v == 0 and field == "critic_obs_scale"):
                raise ValueError(f"{name}.{field} must be a number >= 0 (> 0 for critic_obs_scale), got {v!r}")
        return self


Config = TD3Config


@struct.dataclass
class HParams:
    """Traced hyperparameters (each leaf may carry a batch axis under vmap).

    Noise scales are fractions of the torque half-range (``torque_max``), i.e.
    standard deviations in the tanh's [-1, 1] action space.

    Attributes:
      env: the MDP, :class:`~elbow_jax.env.EnvParams`.
      lr_actor, lr_critic: Adam learning rates.
      gamma: discount factor.
      tau: Polyak rate of the target networks (at each actor update).
      expl_noise: exploration std at episode 0; episode k uses
        ``max(expl_noise_min, expl_noise · expl_noise_decay**k)``.
      policy_noise: std of the target policy smoothing noise (0: none, DDPG).
      noise_clip: the smoothing noise is clipped to ±noise_clip.
      saturation_penalty: λ of the actor's saturation leash ``λ · mean(max(|y| - SATURATION_LIMIT, 0)²)`` on
        its pre-tanh output ``y``: zero inside ``|y| <= 3`` (|torque| <= 0.995 torque_max), it pulls a saturated
        actor back to where tanh has a gradient (0: plain TD3).
      lr_final_frac: both learning rates decay linearly per episode from ``lr`` to ``lr · lr_final_frac``
        at the last episode (1: constant).
      actor_noise: the actor's loss at ``tanh(y + actor_noise · ε)`` (SAC's sample at a fixed std; ε: the
        update's smoothing normals), 0: at ``tanh(y)`` (Fujimoto's).
    """

    env: EnvParams = EnvParams()
    lr_actor: float = 1e-3
    lr_critic: float = 1e-3
    gamma: float = 0.99
    tau: float = 0.005
    expl_noise: float = 0.3
    expl_noise_decay: float = 0.99
    expl_noise_min: float = 0.01
    policy_noise: float = 0.1
    noise_clip: float = 0.25
    saturation_penalty: float = 1.0
    lr_final_frac: float = 0.1
    actor_noise: float = 0.0


_AGENT_FIELDS = ("lr_actor", "lr_critic", "gamma", "tau", "expl_noise", "expl_noise_decay", "expl_noise_min",
                 "policy_noise", "noise_clip", "saturation_penalty", "lr_final_frac", "actor_noise")
MAX_CRITICS = 10  # the most critics of target_rule "mean_std"
SATURATION_LIMIT = 3.0  # pre-tanh |y| beyond which the leash pulls (tanh(3) = 0.995)


def make_hparams(config: TD3Config = TD3Config(), **flat: Any) -> HParams:
    """Validated :class:`HParams` from flat names: agent fields, ``lr`` (both rates), else env fields."""
    if "lr" in flat:
        lr = flat.pop("lr")
        flat.setdefault("lr_actor", lr)
        flat.setdefault("lr_critic", lr)
    agent, rest = common.split_agent_fields(flat, _AGENT_FIELDS)
    env = common.env_params(config.env, ENV_MAX_ACTIONS, config.steps_per_episode, rest)
    hp = HParams(env=env, **agent)
    frac = lambda v: (v >= 0) & (v <= 1)
    common.check_ranges(hp, {
        "lr_actor": lambda v: v > 0, "lr_critic": lambda v: v > 0, "gamma": frac,
        "tau": lambda v: (v > 0) & (v <= 1), "expl_noise": lambda v: v >= 0,
        "expl_noise_decay": lambda v: (v > 0) & (v <= 1), "expl_noise_min": lambda v: v >= 0,
        "policy_noise": lambda v: v >= 0, "noise_clip": lambda v: v >= 0, "saturation_penalty": lambda v: v >= 0,
        "lr_final_frac": lambda v: (v > 0) & (v <= 1), "actor_noise": lambda v: v >= 0}, "HParams")
    return hp


def expl_noise(hp: HParams, episode):
    """Exploration std (fraction of the half-range) of (0-based) ``episode``."""
    return schedules.exponential(hp.expl_noise, hp.expl_noise_decay, hp.expl_noise_min, episode)


@struct.dataclass
class TrainState:
    """The training carry. Parameters are flat float32 vectors; the critics' are stacked ``(n_critics, P)``."""

    actor: jax.Array
    critics: jax.Array
    target_actor: jax.Array
    target_critics: jax.Array
    actor_opt: Any
    critic_opt: Any
    buffer: jax.Array
    obs: jax.Array
    env_state: EnvState
    key: jax.Array
    best: Best
    window: Any = None  # n_step > 1: the last n steps' 1-step rows (:mod:`.nstep`)


def make_actor(config: TD3Config, action_dim: int) -> MLP:
    """The deterministic actor: ``action_dim`` pre-tanh outputs."""
    return MLP(tuple(config.hidden), action_dim, config.activation)


def make_target(config: TD3Config):
    """``target(target_actor, target_critics, batch, noise, hp) -> y``: the critics' regression target of packed
    buffer rows, with target policy smoothing (``noise``: standard normals ``(batch, action_dim)``)."""
    nets = ac.make_nets(config, make_actor)

    def target(target_actor, target_critics, batch, noise, hp: HParams):
        _, _, reward, next_obs, terminated = replay.unpack(nets.lay, batch)
        y_next = nets.actor_apply(target_actor, next_obs)
        u_next = (jnp.tanh(y_next + jnp.clip(hp.policy_noise * noise, -hp.noise_clip, hp.noise_clip))
                  if config.pre_tanh_noise else smoothed_target_action(jnp.tanh(y_next), noise, hp.policy_noise,
                                                                       hp.noise_clip))
        q_next = nets.q_all(target_critics, next_obs, u_next)
        if config.target_rule == "mean_std":  # one row: the targets' min over it is the ensemble's value
            q_next = (jnp.mean(q_next, 0) - config.ensemble_k * jnp.std(q_next, 0))[None]
        if config.n_step > 1:
            return nstep.n_step_target(batch, nets.lay, q_next)
        return td_target(reward, terminated, hp.gamma, q_next)

    return target


def make_train(config: TD3Config = TD3Config()):
    """Return ``(train, init, run)`` closures for ``config``; see the module docstring.

    - ``init(key, hparams) -> TrainState``
    - ``run(state, hparams, first_episode, n_episodes) -> (state, history)``:
      ``n_episodes`` static, ``first_episode`` an unbatched int; chunked runs equal one long run.
    - ``train(key, hparams)``: ``init`` then all ``config.n_episodes`` episodes.

    ``history`` holds per-episode arrays: ``episode_return`` (mean over envs of
    the summed reward), ``mste`` (mean over envs and steps of Σ e², rad²),
    ``critic_loss`` (mean over the episode's gradient steps of the summed
    critics' MSE; NaN before learning starts), ``actor_loss`` (mean of
    ``-Q₁(s, μ(s))`` plus the leash over its actor updates; NaN without one), ``expl_noise``
    (the episode's exploration std), ``eval_mste``, ``eval_return`` (greedy
    evaluation, means over its ``eval_episodes`` episodes; NaN on episodes without one).
    """
    config.validate()
    nets = ac.make_nets(config, make_actor)
    env, lay, q_all = nets.env, nets.lay, nets.q_all
    tx = ac.make_optimizer()
    store = nstep.make_store(config, nets)
    steps, n_upd = config.steps_per_episode, config.updates_per_step
    delay = config.policy_delay
    # the global step that stores learning_starts (n-step rows are written n - 1 steps late)
    first_learn_step = -(-config.learning_starts // config.n_envs) - 1 + config.n_step - 1

    def explore(actor, obs, noise):
        """The exploring action in [-1, 1]: ``noise`` added before the tanh or after it (clipped)."""
        y = nets.actor_apply(actor, obs)
        return jnp.tanh(y + noise) if config.pre_tanh_noise else jnp.clip(jnp.tanh(y) + noise, -1.0, 1.0)

    def init(key, hp: HParams) -> TrainState:
        key, actor, critics, obs, env_state, buffer = ac.init_nets(nets, config, key, config.n_critics, hp.env)
        buffer, window = nstep.init(config, lay, buffer)
        return TrainState(actor, critics, actor, critics, with_lr(tx.init(actor), hp.lr_actor),
                          with_lr(tx.init(critics), hp.lr_critic), buffer, obs, env_state, key,
                          evaluation.init_best(actor), window)

    target = make_target(config)

    def critic_loss(critics, target_actor, target_critics, batch, noise, hp: HParams):
        obs, a, _, _, _ = replay.unpack(lay, batch)
        low, high = env.torque_bounds(hp.env)
        y = jax.lax.stop_gradient(target(target_actor, target_critics, batch, noise, hp))
        q = q_all(critics, obs, unscale_action(a, low, high))
        err, d = q - y[None], config.huber_delta
        if d > 0:  # 2 · huber(err, δ), written as a select: no δ-sized terms that cancel in the gradient
            return jnp.sum(jnp.mean(jnp.where(jnp.abs(err) <= d, err ** 2, 2.0 * d * jnp.abs(err) - d * d), axis=1))
        return jnp.sum(jnp.mean(err ** 2, axis=1))

    def actor_loss(actor, critics, obs, noise, hp: HParams):
        y = nets.actor_apply(actor, obs)
        leash = jnp.mean(jnp.sum(jax.nn.relu(jnp.abs(y) - SATURATION_LIMIT) ** 2, -1))
        u = jnp.tanh(y + hp.actor_noise * noise)
        if config.target_rule == "mean_std":
            q = jnp.mean(q_all(critics, obs, u), 0)
        else:
            q = jnp.min(q_all(critics, obs, u), 0) if config.actor_min_q else q_all(critics[:1], obs, u)[0]
        return -jnp.mean(q) + hp.saturation_penalty * leash

    def gradient_step(nets, batch, noise, count, hp: HParams):
        """One critic step, then (when ``count % policy_delay == 0``) the actor step and the target updates."""
        actor, critics, t_actor, t_critics, a_opt, c_opt = nets
        bootstrap_actor = actor if config.target_from_actor else t_actor
        c_loss, grads = jax.value_and_grad(critic_loss)(critics, bootstrap_actor, t_critics, batch, noise, hp)
        updates, c_opt = tx.update(grads, c_opt, critics)
        critics = optax.apply_updates(critics, updates)

        def actor_step(args):
            actor, t_actor, t_critics, a_opt = args
            obs = replay.unpack(lay, batch)[0]
            a_loss, grads = jax.value_and_grad(actor_loss)(actor, critics, obs, noise, hp)
            updates, a_opt = tx.update(grads, a_opt, actor)
            actor = optax.apply_updates(actor, updates)
            t_actor = optax.incremental_update(actor, t_actor, hp.tau)
            t_critics = optax.incremental_update(critics, t_critics, hp.tau)
            return (actor, t_actor, t_critics, a_opt), a_loss

        args = (actor, t_actor, t_critics, a_opt)
        if delay == 1:
            args, a_loss = actor_step(args)
        else:
            args, a_loss = jax.lax.cond(count % delay == 0, actor_step,
                                        lambda a: (a, jnp.float32(jnp.nan)), args)
        actor, t_actor, t_critics, a_opt = args
        return (actor, critics, t_actor, t_critics, a_opt, c_opt), (c_loss, a_loss)

    def update(nets, batches, noises, first_count, hp: HParams):
        """``updates_per_step`` gradient steps on the pre-sampled ``batches``; counts from ``first_count``."""
        counts = first_count + jnp.arange(n_upd)
        nets, (c_loss, a_loss) = jax.lax.scan(
            lambda n, xs: gradient_step(n, xs[0], xs[1], xs[2], hp), nets, (batches, noises, counts))
        return nets, (jnp.mean(c_loss), nanmean(a_loss))

    def env_step(ts: TrainState, hp: HParams, sigma, global_step, noise: ac.EpisodeNoise):
        u = explore(ts.actor, ts.obs, sigma * noise.eps_act)
        s, window = store(ts.obs, ts.env_state, ts.buffer, ts.window, u, noise, global_step, hp.env, hp.gamma)
        first_count = (global_step - first_learn_step) * n_upd + 1
        nets = (ts.actor, ts.critics, ts.target_actor, ts.target_critics, ts.actor_opt, ts.critic_opt)
        nan = jnp.float32(jnp.nan)
        nets, (c_loss, a_loss) = jax.lax.cond(
            s.learn, lambda n: update(n, s.batches, noise.eps_update, first_count, hp), lambda n: (n, (nan, nan)),
            nets)
        ts = TrainState(*nets, s.buffer, s.obs, s.env_state, ts.key, ts.best, window)
        return ts, (jnp.mean(s.reward), c_loss, a_loss, s.err2)

    evaluate_greedy = ac.make_greedy_eval(env, config, nets.actor_apply)

    def episode(ts: TrainState, hp: HParams, ep):
        sigma = expl_noise(hp, ep)
        ts, k_ep = ac.begin_episode(ts, config, hp, ep, {"actor_opt": hp.lr_actor, "critic_opt": hp.lr_critic})
        noise = ac.episode_noise(k_ep, config, nets.act_dim, (config.batch_size, nets.act_dim))
        ts, (reward, c_loss, a_loss, err2) = jax.lax.scan(
            lambda t, xs: env_step(t, hp, sigma, ep * steps + xs[0], xs[1]), ts, (jnp.arange(steps), noise))
        scored = ts.target_actor if config.eval_target else ts.actor
        ts, ev = ac.end_episode(ts, scored, ep, config, lambda a: evaluate_greedy(a, hp))
        return ts, {"episode_return": jnp.sum(reward), "mste": jnp.mean(err2), "critic_loss": nanmean(c_loss),
                    "actor_loss": nanmean(a_loss), "expl_noise": sigma, **ev}

    return ac.make_loop(config, init, episode)


# --------------------------------------------------------------------------- policy, saving, export

# greedy_policy(actor_params, config): the deterministic actor μ (flat vector or flax pytree) as a torque controller;
# policy(ts, config, which="best"|"final"), params_to_save(params, config), policy_from_saved(tree, config)
greedy_policy, policy, params_to_save, policy_from_saved = ac.actor_functions(make_actor)


def deploy_spec(tree, config: TD3Config, hparams: HParams) -> dict:
    """The export spec (:mod:`elbow_jax.deploy`) of a saved actor: its MLP and a tanh head onto the torque bounds."""
    env = make_env(config)
    learner = "ddpg" if config.n_critics == 1 and config.policy_delay == 1 else NAME
    return spec.spec(learner, config, hparams, env, greedy_policy(tree, config),
                     spec.layers(tree, config.activation), spec.tanh_head(env, hparams.env))


__all__ = ["NAME", "DISCRETE", "Config", "TD3Config", "HParams", "make_hparams", "make_train", "TrainState",
           "greedy_policy", "policy", "select_params", "params_to_save", "policy_from_saved", "deploy_spec",
           "td_target", "make_target", "smoothed_target_action", "expl_noise", "scale_action", "unscale_action"]
