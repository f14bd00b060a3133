"""A pure-functional DQN for the elbow MDP, in the PureJaxRL style.

``make_train(config)`` returns ``train(key, hparams)``: the whole run (env
steps, ε-greedy, replay buffer, Adam updates, target updates) is one jittable
function built from ``lax.scan``s, vmappable over keys and hyperparameters
together. Static shape settings live in :class:`DQNConfig`; everything that can
vary across a vmapped batch (learning rate, γ, ε schedule, α, β, the number of
torque levels, even the patient) lives in :class:`HParams`.

Loop structure: an outer scan over episodes, an inner scan over the
``steps_per_episode`` steps of ``n_envs`` synchronous envs. Each step adds
``n_envs`` transitions to a circular buffer and, once ``learning_starts``
transitions are stored, takes ``updates_per_step`` gradient steps on uniform
minibatches of the stored transitions. The global step counter comes from the
scan's ``xs``, never from the carry, so under vmap it stays unbatched and the
``lax.cond``s it gates are real branches, not selects over both sides. Every
``eval_every`` episodes a fixed batch of ``eval_episodes`` greedy episodes (16
on a drawn task or patient, one on a fixed task) runs inside the scan and the
parameters of the best batch-mean return are kept (:mod:`elbow_jax.agents.evaluation`).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

import elbow_jax.env.evaluate as evaluate
import elbow_jax.agents.common as common
import elbow_jax.agents.evaluation as evaluation
import elbow_jax.agents.networks as networks
import elbow_jax.agents.qlearning as qlearning
import elbow_jax.agents.replay as replay
import elbow_jax.agents.schedules as schedules
from elbow_jax.agents.evaluation import Best
from elbow_jax.agents.qlearning import masked_q, random_valid_action
from elbow_jax.agents.replay import buffer_add, buffer_gather, buffer_sample
from elbow_jax.env import EnvParams, EnvState

NAME, DISCRETE = "dqn", True


@dataclasses.dataclass(frozen=True)
class DQNConfig:
    """Static settings: shapes and loop lengths (changing one recompiles).

    Attributes:
      hidden: hidden layer widths of the ReLU MLP.
      max_actions: Q-network outputs; ``HParams.env.n_actions`` may be any value in [2, max_actions].
      buffer_size: replay capacity in transitions.
      batch_size: minibatch size.
      n_envs: envs stepped together; each step adds ``n_envs`` transitions.
      n_episodes: training episodes (ε decays once per episode).
      steps_per_episode: env steps per episode (the env horizon).
      learning_starts: transitions stored before the first gradient step.
      updates_per_step: gradient steps per (vectorized) env step.
      target_update_period: env steps between hard target copies (ignored with ``polyak``).
      polyak: soft target update ``θ⁻ ← τ θ + (1 - τ) θ⁻`` after every gradient step instead.
      eval_every: episodes between greedy evaluations inside the scan (and the last episode).
      eval_episodes: greedy episodes per evaluation, a fixed batch from EVAL_SEED scored by its mean return
        (0: 16 when the env draws tasks or patients, 1 on a fixed task such as the paper's).
      env: ``"elbow"`` or ``"arm"``.
      env_options: static ``(keyword, value)`` pairs of the elbow env (obs mode, preview, delay).
      lr_final_frac: the learning rate decays linearly per episode from ``lr`` to ``lr · lr_final_frac`` at the
        last episode; 1 keeps it constant (the paper's) and compiles no schedule at all.
    """

    hidden: tuple[int, ...] = (64, 64)
    max_actions: int = 11
    buffer_size: int = 10_000
    batch_size: int = 64
    n_envs: int = 1
    n_episodes: int = 300
    steps_per_episode: int = 300
    learning_starts: int = 1_000
    updates_per_step: int = 1
    target_update_period: int = 500
    polyak: bool = False
    eval_every: int = 10
    eval_episodes: int = 0
    env: str = "elbow"
    env_options: tuple = ()
    lr_final_frac: float = 1.0

    def validate(self) -> "DQNConfig":
        """Raise ``ValueError`` naming the first invalid field; return self."""
        common.check_config(self, ("max_actions", "buffer_size", "batch_size", "n_envs", "n_episodes",
                                   "steps_per_episode", "updates_per_step", "target_update_period", "eval_every"),
                            replay=True)
        if self.max_actions < 2:
            raise ValueError(f"DQNConfig.max_actions must be >= 2, got {self.max_actions}")
        if not 0 < self.lr_final_frac <= 1:
            raise ValueError(f"DQNConfig.lr_final_frac must be in (0, 1], got {self.lr_final_frac}")
        return self


Config = DQNConfig


@struct.dataclass
class HParams:
    """Traced hyperparameters (each leaf may carry a batch axis under vmap).

    Attributes:
      env: the MDP, :class:`~elbow_jax.env.EnvParams` (α, β, n_actions, patient, ...).
      lr: Adam learning rate.
      gamma: discount factor.
      eps_start, eps_decay, eps_min: ε of episode k is ``max(eps_min, eps_start·eps_decay**k)``.
      double_dqn: Double-DQN target (online argmax, target value) when true.
      huber: Huber loss (δ = 1) when true, else mean squared error (the paper's).
      target_tau: Polyak rate, used only with ``DQNConfig.polyak``.
    """

    env: EnvParams = EnvParams()
    lr: float = 1e-3
    gamma: float = 0.99
    eps_start: float = 1.0
    eps_decay: float = 0.995
    eps_min: float = 0.05
    double_dqn: bool = False
    huber: bool = False
    target_tau: float = 0.005


_AGENT_FIELDS = ("lr", "gamma", "eps_start", "eps_decay", "eps_min", "double_dqn", "huber", "target_tau")


#: DQN's fast mode: 8 envs per gradient step (8 transitions per update), 72 episodes (172,800 transitions,
#: 21,600 updates), as ``benchmarks/time_to_quality.py`` runs it (``train.py --n-envs 8 --episodes 72
#: --lr-final-frac 0.1 --eps-decay 0.92296 --eps-min 0.01``). The paper's defaults stay the paper's. Issue 22,
#: item 3 (reach and keep 2 % of value iteration, 5 seeds): with ε decay 0.995^8 per episode (ε per transition
#: as the paper's), a constant lr and ε floor 0.05, 2/5 seeds (quiet table of the last stop; 2/5 again here) and
#: 2/8 in a vmapped sweep: at 72 episodes ε is still 0.056 at the end and the greedy policy jumps 2-10 % around
#: the line from one evaluation to the next. Faster ε (≈ 0.995^16 per episode, floor 0.01, reached at episode 57)
#: 4/8; with the learning rate decaying linearly to 0.1·lr at the last episode as well, 5/8 (floor 0.001: 6/8;
#: lr 2e-3 or a final fraction 0.02: 4/8 each): ``python benchmarks/tune.py --agent dqn --n-envs 8 --episodes 72
#: --eps-decay 0.92296 --eps-min 0.01,0.001 --lr 1e-3,2e-3 --lr-final-frac 0.1,0.02 --seeds 8``. One process per
#: seed, as time_to_quality runs it: **4/5** (seed 3 misses, final +7.7 %; floor 0.001 also 4/5). Preliminary
#: (2 shared cores, load 20-30).
FAST_CONFIG = {"n_envs": 8, "n_episodes": 72, "lr_final_frac": 0.1}
FAST_HPARAMS = {"eps_decay": 0.92296, "eps_min": 0.01}


def make_hparams(config: DQNConfig = DQNConfig(), **flat: Any) -> HParams:
    """Build validated :class:`HParams` from flat names.

    Agent names are :class:`HParams` fields; ``theta_desired`` (rad) sets a
    constant reference; every other name must be an :class:`EnvParams` field
    (``alpha``, ``beta``, ``n_actions``, ``torque_max``, ``dt``, ``physics``, ...).
    ``max_actions`` and the horizon come from ``config``.
    """
    agent, rest = common.split_agent_fields(flat, _AGENT_FIELDS)
    env = common.env_params(config.env, config.max_actions, config.steps_per_episode, rest)
    hp = HParams(env=env, **agent)
    common.check_ranges(hp, {
        "lr": lambda v: v > 0, "gamma": lambda v: (v >= 0) & (v <= 1),
        "eps_start": lambda v: (v >= 0) & (v <= 1), "eps_decay": lambda v: (v > 0) & (v <= 1),
        "eps_min": lambda v: (v >= 0) & (v <= 1), "target_tau": lambda v: (v > 0) & (v <= 1)}, "HParams")
    return hp


class QNetwork(nn.Module):
    """ReLU MLP from the observation ``[θ, θ̇, e]`` to ``n_outputs`` Q-values."""

    hidden: Sequence[int]
    n_outputs: int

    @nn.compact
    def __call__(self, obs):
        x = obs
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        return nn.Dense(self.n_outputs)(x)


def epsilon(hp: HParams, episode):
    """ε of (0-based) ``episode``: ``max(eps_min, eps_start · eps_decay**episode)``."""
    return schedules.exponential(hp.eps_start, hp.eps_decay, hp.eps_min, episode)


def td_target(reward, terminated, gamma, q_next_target, q_next_online, n_actions, double_dqn):
    """Bellman target ``r + γ (1 - terminated) Q⁻(s', a*)`` over valid actions only.

    ``a*`` is argmax of the target net (DQN) or of the online net (Double DQN).
    Truncation at the horizon is not ``terminated``: it bootstraps.
    """
    q_t = masked_q(q_next_target, n_actions)
    a_star = jnp.where(double_dqn, jnp.argmax(masked_q(q_next_online, n_actions), -1), jnp.argmax(q_t, -1))
    q_next = jnp.take_along_axis(q_next_target, a_star[..., None], -1)[..., 0]
    return reward + gamma * (1.0 - terminated) * q_next


@struct.dataclass
class TrainState:
    """Everything the training scan carries: networks, optimizer, replay buffer, envs, key.

    ``q_params`` and ``target_params`` are flat float32 vectors (one array each
    keeps the carry small for XLA:CPU); :func:`params_tree` gives the flax pytree.
    ``best`` holds the best greedy ``q_params`` evaluated so far.
    """

    q_params: Any
    target_params: Any
    opt_state: Any
    buffer: jax.Array
    obs: jax.Array
    env_state: EnvState
    key: jax.Array
    best: Best


def make_network(config: DQNConfig) -> QNetwork:
    return QNetwork(hidden=tuple(config.hidden), n_outputs=config.max_actions)


def make_env(config: DQNConfig):
    return common.make_env(config.env, False, config.max_actions, config.env_options)


def params_tree(flat_params, config: DQNConfig):
    """The flax parameter pytree of a flat ``TrainState.q_params`` vector."""
    return networks.unraveler(make_network(config), make_env(config).obs_shape[0])(flat_params)


def make_optimizer():
    return optax.inject_hyperparams(optax.adam)(learning_rate=1e-3)


def make_train(config: DQNConfig = DQNConfig()):
    """Return ``(train, init, run)`` closures for ``config``; see the module docstring.

    - ``init(key, hparams) -> TrainState``
    - ``run(state, hparams, first_episode, n_episodes) -> (state, history)``:
      ``n_episodes`` is static; ``first_episode`` (int, unbatched under vmap)
      sets ε and the step counter so chunked runs equal one long run.
    - ``train(key, hparams) -> (state, history)``: ``init`` then all
      ``config.n_episodes`` episodes.

    ``history`` holds per-episode arrays: ``episode_return`` (mean over envs),
    ``loss`` (mean over the episode's gradient steps, NaN before learning
    starts), ``epsilon``, ``mste`` (mean e² over the states reached, rad²),
    and ``eval_mste``, ``eval_return`` of the greedy evaluation (means over its
    ``eval_episodes`` episodes; NaN on episodes without one).
    """
    config.validate()
    env = make_env(config)
    obs_dim = env.obs_shape[0]
    net = make_network(config)
    tx = make_optimizer()
    q_apply = networks.flat_apply(net, obs_dim)
    lay = replay.layout(obs_dim, 1)
    n_envs, steps, n_upd, batch_size = config.n_envs, config.steps_per_episode, config.updates_per_step, config.batch_size

    def init(key, hp: HParams) -> TrainState:
        key, k_net, k_env = jax.random.split(key, 3)
        q_params = networks.init_flat(net, k_net, obs_dim)
        opt_state = tx.init(q_params)
        opt_state.hyperparams["learning_rate"] = jnp.asarray(hp.lr, jnp.float32)
        obs, env_state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_env, n_envs), hp.env)
        buffer = jnp.zeros((config.buffer_size, lay.width), jnp.float32)
        return TrainState(q_params, q_params, opt_state, buffer, obs, env_state, key, evaluation.init_best(q_params))

    def loss_fn(q_params, target_params, batch, hp: HParams):
        obs, action, reward, next_obs, terminated = replay.unpack(lay, batch)
        action = action[:, 0].astype(jnp.int32)
        q = jnp.take_along_axis(q_apply(q_params, obs), action[:, None], -1)[:, 0]
        q_next_target = q_apply(target_params, next_obs)
        # The online pass over s' is only needed (and only paid for) with Double DQN.
        q_next_online = jax.lax.cond(hp.double_dqn, lambda: q_apply(q_params, next_obs),
                                     lambda: q_next_target)
        y = td_target(reward, terminated, hp.gamma, q_next_target,
                      jax.lax.stop_gradient(q_next_online), env.valid_action_mask(hp.env), hp.double_dqn)
        y = jax.lax.stop_gradient(y)
        loss = jnp.where(hp.huber, optax.huber_loss(q, y, delta=1.0), (q - y) ** 2)
        return jnp.mean(loss)

    def update(nets, batches, hp: HParams):
        """``updates_per_step`` gradient steps on the pre-sampled ``batches``."""

        def one(carry, batch):
            q_params, target_params, opt_state = carry
            loss, grads = jax.value_and_grad(loss_fn)(q_params, target_params, batch, hp)
            updates, opt_state = tx.update(grads, opt_state, q_params)
            q_params = optax.apply_updates(q_params, updates)
            if config.polyak:
                target_params = optax.incremental_update(q_params, target_params, hp.target_tau)
            return (q_params, target_params, opt_state), loss

        nets, losses = jax.lax.scan(one, nets, batches)
        return nets, jnp.mean(losses)

    def env_step(ts: TrainState, hp: HParams, eps, global_step, noise):
        u_explore, u_action, step_keys, u_batch = noise
        action = qlearning.explore(q_apply(ts.q_params, ts.obs), env.valid_action_mask(hp.env), eps, u_explore,
                                   u_action)
        obs, env_state, reward, terminated, _, info = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
            step_keys, ts.env_state, action, hp.env)
        rows = replay.rows(lay, ts.obs, action, reward, info["final_observation"], terminated)
        buffer = buffer_add(ts.buffer, rows, global_step * n_envs)

        n_stored = (global_step + 1) * n_envs
        n_valid = jnp.minimum(n_stored, config.buffer_size)
        learn = n_stored >= config.learning_starts
        # Sample outside the cond: the buffer never enters a branch, so it is never copied.
        batches = buffer_gather(buffer, u_batch, n_valid)
        nets = (ts.q_params, ts.target_params, ts.opt_state)
        nets, loss = jax.lax.cond(learn, lambda n: update(n, batches, hp),
                                  lambda n: (n, jnp.float32(jnp.nan)), nets)
        q_params, target_params, opt_state = nets
        if not config.polyak:
            sync = learn & (global_step % config.target_update_period == 0)
            target_params = jax.lax.cond(sync, lambda: q_params, lambda: target_params)
        ts = TrainState(q_params, target_params, opt_state, buffer, obs, env_state, ts.key, ts.best)
        return ts, (jnp.mean(reward), loss, jnp.mean(jnp.sum(jnp.reshape(info["error"] ** 2, (n_envs, -1)), -1)))

    def episode_noise(key):
        """All of an episode's random numbers, drawn at once (cheaper than per-step draws)."""
        k1, k2, k3, k4 = jax.random.split(key, 4)
        return (jax.random.uniform(k1, (steps, n_envs)), jax.random.uniform(k2, (steps, n_envs)),
                jax.random.split(k3, (steps, n_envs)), jax.random.uniform(k4, (steps, n_upd, batch_size)))

    def episode(ts: TrainState, hp: HParams, ep):
        eps = epsilon(hp, ep)
        key, k_ep = jax.random.split(ts.key)
        ts = ts.replace(key=key)
        if config.lr_final_frac != 1.0:  # the paper's constant rate keeps its program unchanged
            frac = schedules.linear(1.0, config.lr_final_frac, max(config.n_episodes - 1, 1), ep)
            ts.opt_state.hyperparams["learning_rate"] = jnp.asarray(hp.lr * frac, jnp.float32)
        ts, (reward, loss, err2) = jax.lax.scan(
            lambda t, xs: env_step(t, hp, eps, ep * steps + xs[0], xs[1]), ts,
            (jnp.arange(steps), episode_noise(k_ep)))
        n_loss = jnp.sum(~jnp.isnan(loss))
        mean_loss = jnp.where(n_loss > 0, jnp.nansum(loss) / jnp.maximum(n_loss, 1), jnp.nan)
        best, eval_mste, eval_return = evaluation.maybe_evaluate(
            ts.best, ts.q_params, ep, config.eval_every, config.n_episodes, lambda q: evaluate_greedy(q, hp))
        ts = ts.replace(best=best)
        return ts, {"episode_return": jnp.sum(reward), "loss": mean_loss, "epsilon": eps,
                    "mste": jnp.mean(err2), "eval_mste": eval_mste, "eval_return": eval_return}

    def evaluate_greedy(q_params, hp: HParams):
        return qlearning.evaluate_greedy(env, q_apply, q_params, hp.env, steps, config.eval_episodes)

    def run(ts: TrainState, hp: HParams, first_episode, n_episodes: int):
        eps_idx = first_episode + jnp.arange(n_episodes)
        return jax.lax.scan(lambda t, ep: episode(t, hp, ep), ts, eps_idx)

    def train(key, hp: HParams):
        return run(init(key, hp), hp, 0, config.n_episodes)

    return train, init, run


def q_values(q_params, obs, config: DQNConfig):
    """Q-values, shape ``(*batch, max_actions)``, of observations ``obs`` (``(*batch, obs_dim)``).

    ``q_params`` is a flat ``TrainState.q_params`` vector or the flax pytree.
    """
    return qlearning.q_values(q_params, obs, make_network(config), make_env(config).obs_shape[0])


def greedy_policy(q_params, config: DQNConfig) -> evaluate.Policy:
    """The greedy (masked argmax) policy of ``q_params`` (flat or pytree) as a torque controller."""
    return qlearning.greedy_policy(q_params, make_network(config), make_env(config))


def policy(ts: TrainState, config: DQNConfig, which: str = "best") -> evaluate.Policy:
    """The greedy policy of the ``"best"`` evaluated or the ``"final"`` parameters of ``ts``."""
    return greedy_policy(select_params(ts, which), config)


def select_params(ts: TrainState, which: str = "best"):
    """``ts.best.params`` (``"best"``; the final ones if never evaluated) or ``ts.q_params`` (``"final"``)."""
    return evaluation.select(ts.best, ts.q_params, which)


def params_to_save(params, config: DQNConfig):
    """The flax pytree written to a run folder (``params.msgpack``)."""
    return params_tree(params, config)


def policy_from_saved(tree, config: DQNConfig) -> evaluate.Policy:
    """The greedy policy of a saved flax pytree."""
    return greedy_policy(tree, config)


def deploy_spec(tree, config: DQNConfig, hparams: HParams) -> dict:
    """The greedy policy of a saved Q-network as an export spec: argmax over the valid levels."""
    return qlearning.deploy_spec(NAME, tree, config, hparams, make_network(config), make_env(config))


__all__ = ["NAME", "DISCRETE", "Config", "DQNConfig", "HParams", "make_hparams", "FAST_CONFIG", "FAST_HPARAMS",
           "make_train", "greedy_policy",
           "deploy_spec", "params_to_save", "policy_from_saved",
           "policy", "select_params", "q_values", "QNetwork", "TrainState", "params_tree", "epsilon", "td_target",
           "masked_q", "random_valid_action", "buffer_add", "buffer_sample", "buffer_gather"]
