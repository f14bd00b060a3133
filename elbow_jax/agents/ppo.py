"""PPO (Schulman et al. 2017) for the elbow MDP, in the PureJaxRL style, with two action heads.

``make_train(config)`` returns ``(train, init, run)``: the whole run is one
jittable function of ``lax.scan``s, vmappable over keys and :class:`HParams`.

What a history row is. A many-env learner has no "episode" of its own: one
row of ``history`` (one step of the outer scan, what ``n_episodes``,
``first_episode`` and ``eval_every`` count) is one **iteration**: a rollout of
``rollout_steps`` steps of each of the ``n_envs`` envs (``n_envs ·
rollout_steps`` transitions), GAE(λ) over it, then ``n_epochs`` passes of
``n_minibatches`` clipped-surrogate Adam steps over a fresh permutation
(:mod:`.ppo_update`). This module holds the settings, the loop and the trained policy.

- **Heads** (:mod:`.ppo_heads`, with the networks). ``discrete=True``: a categorical over the masked torque levels
  (logits at indices ``>= n_actions``, traced, set to -1e9, so they are never
  sampled and carry no entropy). ``discrete=False``: a Gaussian in an
  unbounded space squashed by ``tanh`` onto ``env.torque_bounds``; the ratio
  is taken on the pre-squash sample, where the tanh Jacobian cancels; the
  deterministic policy is ``tanh`` of the mean.
- **Truncation is not termination.** The value target of every step
  bootstraps from ``V(info["final_observation"])`` (the true successor, also
  at the horizon, where ``obs`` is already the next episode's) unless
  ``terminated``; the GAE trace is cut at every episode end. PureJaxRL's PPO
  treats the time limit as terminal (its issue #20); this one does not.
- **Staggered envs** (``stagger``): all envs start at rest at t = 0, so their
  episodes would stay in phase and every rollout would see one slice of the
  episode. ``init`` plays env ``i`` for ``i · H // n_envs`` steps of the
  middle torque level (0 N·m for odd ``n_actions``; 0 N·m when continuous),
  not learned from, so the rollouts cover every phase. (The elbow at rest
  hanging down stays at rest under zero torque: those envs begin a shorter
  first episode from the same state.)
- **Observation normalisation** (``normalize_obs``): running mean and variance
  (Chan's parallel update) in the carry; a rollout acts with the statistics
  of the previous iterations, stores its normalised inputs and updates the
  statistics after the epochs. The statistics are part of the saved policy.
- Every counter (learning-rate annealing, evaluation) comes from the scan's
  ``xs``, so chunked runs equal one long run and ``lax.cond``s stay real
  branches under vmap. Every ``eval_every`` iterations a fixed batch of
  ``eval_episodes`` greedy episodes (16 on a drawn task or patient, one on a
  fixed task) runs in the scan and the parameters of the best batch-mean
  return are kept.

Defaults (64 envs x 16 steps, lr 3e-3 annealed to 0 over 300 iterations = 307k env steps, λ 0.95, tanh 64-64, no
observation normalisation; per head: 4 epochs x 4 minibatches and entropy 0.03 on the levels, 8 epochs x 8
minibatches and entropy 3e-3 continuous) come from vmapped grids on the paper scenario
(2-3 seeds each, ``benchmarks/time_to_quality.py`` for the 5-seed numbers):
lr 1e-3 learns too slowly, 1e-2 diverges on some seeds; λ 0.8 stays ~10 %
above the optimum; running-statistics normalisation collapsed every run (the
first rollouts at rest have a tiny variance). The actor's and the critic's
gradients are clipped apart: with one global norm, the value error of an arm
spinning over the top starved the policy gradient for the rest of the run.

The discrete head's entropy weight 0.03 (issue 22, item 3: reach and keep 2 % of value iteration, the paper
task, 5 seeds one process per seed as ``benchmarks/time_to_quality.py`` runs them): at the former 0.01, 3/5
(seed 2's policy learns to spin the arm over the top by iteration ~75, training MSTE ~17 rad², its critic's
loss ~1e4, and never leaves; seed 0 reaches only at the end); at 0.03, **4/5** (seed 0 stuck at +58-127 %; no
seed spins); at 0.05, 2/5 (no spin, but the misses sit at +2-3 %: a wider policy, a less precise argmax). In
vmapped sweeps of 8 seeds (``python benchmarks/tune.py --agent ppo --lr 3e-3,1.5e-3 --ent-coef 0.003,0.01,0.03
--seeds 8``, then ``--ent-coef 0.03,0.05,0.1``): 0.03 6/8 and 5/8, 0.01 5/8 (seed 2 spins there too), 0.003
6/8 (two spins), 0.05 5/8, 0.1 5/8; lr 1.5e-3 1-3/8 at every weight. Preliminary (2 shared cores, load 20-30).
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

import elbow_jax.env.evaluate as evaluate
import elbow_jax.agents.common as common
import elbow_jax.agents.evaluation as evaluation
import elbow_jax.agents.spec as spec
from elbow_jax.agents.evaluation import Best
from elbow_jax.agents.heads import (categorical_logp_entropy, gaussian_logp_entropy, masked_logits,
                                    sample_discrete, squash)  # only in __all__: ppo's public surface
from elbow_jax.agents.obs_stats import ObsStats, init_stats, normalize, update_stats
from elbow_jax.agents.ppo_heads import (CONTINUOUS_ENT_COEF, HEAD_UPDATES, Actor, greedy_action, make_env, make_heads,
                                        make_optimizer, networks, unraveler)
from elbow_jax.agents.ppo_update import clipped_surrogate, gae, make_update
from elbow_jax.env import EnvParams, EnvState

NAME, DISCRETE = "ppo", True  # the default head; ``is_discrete(config)`` says per config


def is_discrete(config) -> bool:
    """True for the masked-levels head (``config.discrete``), False for the continuous one."""
    return bool(config.discrete)


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """Static settings: shapes and loop lengths (changing one recompiles).

    Attributes:
      hidden: hidden layer widths of the actor and the critic MLPs.
      activation: "tanh" or "relu".
      discrete: masked torque levels (on) or a tanh-squashed Gaussian torque (off; train.py --agent ppo --no-discrete).
      max_actions: policy outputs of the discrete head; n_actions may be any value in [2, max_actions].
      n_envs: envs stepped together.
      rollout_steps: env steps per env in one iteration (one history row).
      n_epochs: passes over each rollout (0: the head's, 4 on the levels, 8 continuous; see HEAD_UPDATES).
      n_minibatches: minibatches per pass (n_envs * rollout_steps must divide by it; 0: the head's, 4 on the
        levels, 8 continuous).
      n_episodes: iterations (history rows), each a rollout then its updates.
      steps_per_episode: env steps per episode (the env horizon).
      normalize_obs: running mean/variance observation normalisation (off: the raw [θ, θ̇, e] are O(1), and
        statistics from the first rollouts at rest are tiny and blow the later inputs up).
      anneal_lr: learning rate linear from lr to 0 over the n_episodes iterations.
      stagger: start env i i*horizon/n_envs steps into its first episode (at rest, not learned from).
      eval_every: iterations between greedy evaluations inside the scan (and the last one).
      eval_episodes: greedy episodes per evaluation, a fixed batch from EVAL_SEED scored by its mean return
        (0: 16 when the env draws tasks or patients, 1 on a fixed task such as the paper's).
      env: "elbow" or "arm".

    ``n_epochs`` and ``n_minibatches`` left at 0 are resolved at construction to the head's
    :data:`HEAD_UPDATES`, so every reader (``make_train``, ``config.json``, ``repr``) sees the counts that run:
    ``PPOConfig().n_epochs == 4``, ``PPOConfig(discrete=False).n_epochs == 8``, a given count wins.
    ``dataclasses.replace(config, discrete=...)`` keeps the resolved counts (pass ``n_epochs=0,
    n_minibatches=0`` too for the other head's).
    """

    hidden: tuple[int, ...] = (64, 64)
    activation: str = "tanh"
    discrete: bool = True
    max_actions: int = 11
    n_envs: int = 64
    rollout_steps: int = 16
    n_epochs: int = 0
    n_minibatches: int = 0
    n_episodes: int = 300
    steps_per_episode: int = 300
    normalize_obs: bool = False
    anneal_lr: bool = True
    stagger: bool = True
    eval_every: int = 10
    eval_episodes: int = 0
    env: str = "elbow"
    env_options: tuple = ()  # static (keyword, value) pairs of the elbow env (obs mode, delay)

    def __post_init__(self):
        epochs, minibatches = HEAD_UPDATES[bool(self.discrete)]
        if self.n_epochs == 0:
            object.__setattr__(self, "n_epochs", epochs)
        if self.n_minibatches == 0:
            object.__setattr__(self, "n_minibatches", minibatches)

    def validate(self) -> "PPOConfig":
        """Raise ``ValueError`` naming the first invalid field; return self."""
        common.check_config(self, ("max_actions", "n_envs", "rollout_steps", "n_epochs", "n_minibatches",
                                   "n_episodes", "steps_per_episode", "eval_every"))
        if self.max_actions < 2:
            raise ValueError(f"PPOConfig.max_actions must be >= 2, got {self.max_actions}")
        if (self.n_envs * self.rollout_steps) % self.n_minibatches:
            raise ValueError(f"PPOConfig.n_minibatches ({self.n_minibatches}) must divide n_envs * rollout_steps "
                             f"({self.n_envs * self.rollout_steps})")
        return self


Config = PPOConfig


@struct.dataclass
class HParams:
    """Traced hyperparameters (each leaf may carry a batch axis under vmap).

    Attributes:
      env: the MDP, :class:`~elbow_jax.env.EnvParams`.
      lr: Adam learning rate (annealed linearly to 0 with anneal_lr).
      gamma: discount factor.
      gae_lambda: GAE λ.
      clip_eps: PPO ratio clip ε.
      vf_coef: weight of the value loss.
      ent_coef: weight of the entropy bonus. :func:`make_hparams` gives the continuous head
        :data:`CONTINUOUS_ENT_COEF` (3e-3) unless ``ent_coef`` is passed; the field's 0.03 is the discrete head's
        (issue 22, item 3; provenance in the module docstring and at CONTINUOUS_ENT_COEF).
      max_grad_norm: gradient-norm clip, applied to the actor (with log σ) and the critic apart.
      init_log_std: initial log standard deviation of the continuous head (pre-tanh).
    """

    env: EnvParams = EnvParams()
    lr: float = 3e-3
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_eps: float = 0.2
    vf_coef: float = 0.5
    ent_coef: float = 0.03
    max_grad_norm: float = 0.5
    init_log_std: float = 0.0


_AGENT_FIELDS = ("lr", "gamma", "gae_lambda", "clip_eps", "vf_coef", "ent_coef", "max_grad_norm", "init_log_std")


def hparam_defaults(config: PPOConfig) -> dict:
    """The :class:`HParams` defaults that depend on ``config`` (the continuous head's ``ent_coef``): what
    :func:`make_hparams` fills in for a name not given; a front end whose flags carry the field defaults applies
    them to the flags the user did not give."""
    return {} if is_discrete(config) else {"ent_coef": CONTINUOUS_ENT_COEF}


def make_hparams(config: PPOConfig = PPOConfig(), **flat: Any) -> HParams:
    """Validated :class:`HParams` from flat names (agent fields, ``theta_desired``, :class:`EnvParams` fields).

    The continuous head's ``ent_coef`` defaults to :data:`CONTINUOUS_ENT_COEF` (3e-3), the levels' to the field's
    0.03; a given ``ent_coef`` wins.
    """
    agent, rest = common.split_agent_fields(flat, _AGENT_FIELDS)
    for name, value in hparam_defaults(config).items():
        agent.setdefault(name, value)
    env = common.env_params(config.env, config.max_actions, config.steps_per_episode, rest)
    hp = HParams(env=env, **agent)
    unit = lambda v: (v >= 0) & (v <= 1)
    common.check_ranges(hp, {"lr": lambda v: v > 0, "gamma": unit, "gae_lambda": unit, "clip_eps": lambda v: v > 0,
                             "vf_coef": lambda v: v >= 0, "ent_coef": lambda v: v >= 0,
                             "max_grad_norm": lambda v: v > 0, "init_log_std": lambda v: v < 5}, "HParams")
    return hp


# --------------------------------------------------------------------------- the loop

@struct.dataclass
class TrainState:
    """The scan carry: flat parameters (actor, critic, log σ), Adam state, obs statistics, envs, key, best."""

    params: jax.Array
    opt_state: Any
    stats: ObsStats
    obs: jax.Array
    env_state: EnvState
    key: jax.Array
    best: Best


class Transition(NamedTuple):
    obs: jax.Array        # normalised input the policy saw
    raw_obs: jax.Array
    action: jax.Array     # index (discrete) or pre-tanh sample (continuous)
    logp: jax.Array
    value: jax.Array
    reward: jax.Array
    terminated: jax.Array
    done: jax.Array
    final_obs: jax.Array  # the true successor (info["final_observation"])
    err2: jax.Array


def make_train(config: PPOConfig = PPOConfig()):
    """Return ``(train, init, run)`` closures for ``config``; see the module docstring.

    - ``init(key, hparams) -> TrainState`` (staggers the envs when ``config.stagger``).
    - ``run(state, hparams, first_episode, n_episodes) -> (state, history)``:
      ``n_episodes`` iterations (static); ``first_episode`` (int, unbatched
      under vmap) is the index of the first, for the lr schedule and the evaluation cadence.
    - ``train(key, hparams)``: ``init`` then ``config.n_episodes`` iterations.

    ``history`` has one row per iteration: ``episode_return`` (mean reward per
    env step of the rollout × ``steps_per_episode``: with staggered envs, an
    estimate of the behaviour policy's episode return), ``mste`` (mean over
    the rollout's envs and steps of Σ e², rad²), ``eval_mste``, ``eval_return``
    (means over the ``eval_episodes`` greedy episodes; NaN on iterations
    without one), ``loss``, ``pg_loss``,
    ``v_loss``, ``entropy``, ``approx_kl``, ``clip_frac`` (means over the
    iteration's minibatch steps) and ``lr``.
    """
    config.validate()
    env = make_env(config)
    heads = make_heads(config)
    obs_dim = networks(config)[2]
    tx = make_optimizer()
    update = make_update(config, heads, unraveler(config), tx)
    n_envs, T, H = config.n_envs, config.rollout_steps, config.steps_per_episode
    batch_n = n_envs * T

    def prep(stats, obs):
        return normalize(stats, obs) if config.normalize_obs else obs

    def init(key, hp: HParams) -> TrainState:
        key, k_net, k_env, k_warm = jax.random.split(key, 4)
        params = heads.init(k_net, hp.init_log_std)
        opt_state = tx.init(params)
        opt_state.hyperparams["learning_rate"] = jnp.asarray(hp.lr, jnp.float32)
        obs, env_state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_env, n_envs), hp.env)
        if config.stagger:
            obs, env_state = common.stagger(env, obs, env_state, hp.env, heads.neutral(hp.env, n_envs), k_warm, H)
        return TrainState(params, opt_state, init_stats(obs_dim), obs, env_state, key,
                          evaluation.init_best(Actor(params, init_stats(obs_dim).mean, init_stats(obs_dim).var)))

    def rollout(ts: TrainState, hp: HParams, key):
        k_noise, k_step = jax.random.split(key)
        noise = heads.noise(k_noise, (T, n_envs))
        low, high = env.torque_bounds(hp.env)

        def step(carry, xs):
            obs, env_state = carry
            g, keys = xs
            obs_n = prep(ts.stats, obs)
            out, value, log_std = heads.apply(ts.params, obs_n)
            action, logp, env_action = heads.sample(out, log_std, g, hp.env, low, high)
            obs2, env_state, reward, term, trunc, info = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
                keys, env_state, env_action, hp.env)
            err2 = jnp.sum(jnp.reshape(info["error"] ** 2, (n_envs, -1)), -1)
            return (obs2, env_state), Transition(obs_n, obs, action, logp, value, reward, term, term | trunc,
                                                 info["final_observation"], err2)

        (obs, env_state), traj = jax.lax.scan(step, (ts.obs, ts.env_state),
                                              (noise, jax.random.split(k_step, (T, n_envs))))
        return obs, env_state, traj

    def iteration(ts: TrainState, hp: HParams, it):
        key, k_roll, k_perm = jax.random.split(ts.key, 3)
        obs, env_state, traj = rollout(ts, hp, k_roll)
        next_value = heads.value(ts.params, prep(ts.stats, traj.final_obs))
        adv, target = gae(traj.reward, traj.value, next_value, traj.terminated, traj.done, hp.gamma, hp.gae_lambda)
        batch = {"obs": traj.obs, "action": traj.action, "logp": traj.logp, "adv": adv, "target": target}
        batch = jax.tree.map(lambda x: x.reshape((batch_n,) + x.shape[2:]), batch)
        lr = hp.lr * (jnp.maximum(0.0, 1.0 - it / config.n_episodes) if config.anneal_lr else 1.0)
        opt_state = ts.opt_state
        opt_state.hyperparams["learning_rate"] = jnp.asarray(lr, jnp.float32)
        (params, opt_state), stats_out = update(ts.params, opt_state, batch, k_perm, hp)
        loss, pg, v_loss, entropy, kl, clip_frac = (jnp.mean(s) for s in stats_out)
        stats = update_stats(ts.stats, traj.raw_obs.reshape(batch_n, obs_dim)) if config.normalize_obs else ts.stats
        actor = Actor(params, stats.mean, stats.var)
        best, eval_mste, eval_return = evaluation.maybe_evaluate(
            ts.best, actor, it, config.eval_every, config.n_episodes, lambda a: evaluate_greedy(a, hp))
        ts = TrainState(params, opt_state, stats, obs, env_state, key, best)
        return ts, {"episode_return": jnp.mean(traj.reward) * H, "mste": jnp.mean(traj.err2),
                    "eval_mste": eval_mste, "eval_return": eval_return, "loss": loss, "pg_loss": pg,
                    "v_loss": v_loss, "entropy": entropy, "approx_kl": kl, "clip_frac": clip_frac,
                    "lr": jnp.asarray(lr, jnp.float32)}

    def evaluate_greedy(a: Actor, hp: HParams):
        """``(mste_rad2, return)`` of the fixed batch of greedy episodes of ``a``."""
        stats = ObsStats(a.obs_mean, a.obs_var, jnp.float32(1.0))
        act = lambda obs: heads.greedy(a.params, prep(stats, obs), hp.env)
        return evaluation.greedy_batch(env, act, hp.env, H, config.eval_episodes)

    def run(ts: TrainState, hp: HParams, first_episode, n_episodes: int):
        return jax.lax.scan(lambda t, it: iteration(t, hp, it), ts, first_episode + jnp.arange(n_episodes))

    def train(key, hp: HParams):
        return run(init(key, hp), hp, 0, config.n_episodes)

    return train, init, run


# --------------------------------------------------------------------------- the trained policy

def select_params(ts: TrainState, which: str = "best") -> Actor:
    """The ``"best"`` evaluated :class:`Actor` (the final one if never evaluated) or the ``"final"`` one."""
    return evaluation.select(ts.best, Actor(ts.params, ts.stats.mean, ts.stats.var), which)


def params_to_save(actor: Actor, config: PPOConfig):
    """``{"actor": flax params of the actor MLP, "obs_mean", "obs_std"}`` (the critic and σ are not saved)."""
    tree = unraveler(config)(actor.params)
    std = jnp.sqrt(actor.obs_var + 1e-8) if config.normalize_obs else jnp.ones_like(actor.obs_var)
    mean = actor.obs_mean if config.normalize_obs else jnp.zeros_like(actor.obs_mean)
    return {"actor": tree["actor"], "obs_mean": mean, "obs_std": std}


def policy_from_saved(tree, config: PPOConfig) -> evaluate.Policy:
    """The deterministic policy (argmax of the masked logits, or tanh of the mean) of a saved tree."""
    actor_net = networks(config)[0]
    env = make_env(config)
    params = jax.tree.map(jnp.asarray, tree["actor"])
    mean, std = jnp.asarray(tree["obs_mean"]), jnp.asarray(tree["obs_std"])

    def act(obs, state, env_params):
        action = greedy_action(actor_net.apply(params, (obs - mean) / std), env, env_params, config.discrete)
        if config.discrete:
            return env.action_to_torque(action, env_params)
        return action[0] if config.env == "elbow" else action

    return evaluate.stateless(act)


def policy(ts: TrainState, config: PPOConfig, which: str = "best") -> evaluate.Policy:
    """The deterministic policy of the ``"best"`` evaluated or the ``"final"`` parameters of ``ts``."""
    return policy_from_saved(params_to_save(select_params(ts, which), config), config)


def deploy_spec(tree, config: PPOConfig, hparams: HParams) -> dict:
    """The export spec of a saved tree: the actor MLP after the observation normalisation, and an argmax
    head over the valid levels or a tanh head onto the torque bounds."""
    env = make_env(config)
    head = spec.argmax_head(env, hparams.env) if config.discrete else spec.tanh_head(env, hparams.env)
    return spec.spec(NAME, config, hparams, env, policy_from_saved(tree, config),
                     spec.layers(tree["actor"], config.activation), head, tree["obs_mean"], tree["obs_std"])


__all__ = ["NAME", "DISCRETE", "is_discrete", "Config", "PPOConfig", "HParams", "make_hparams", "make_train",
           "HEAD_UPDATES", "CONTINUOUS_ENT_COEF", "hparam_defaults",
           "TrainState", "Actor", "gae", "clipped_surrogate", "masked_logits", "sample_discrete", "categorical_logp_entropy",
           "gaussian_logp_entropy", "squash", "ObsStats", "update_stats", "policy", "select_params",
           "params_to_save", "policy_from_saved", "deploy_spec"]
