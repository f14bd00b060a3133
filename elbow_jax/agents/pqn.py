"""PQN (Gallici et al., "Simplifying Deep Temporal Difference Learning", ICLR 2025) for the elbow MDP.

Q-learning with no replay buffer and no target network, stabilised by a
LayerNorm MLP and many parallel envs, with Q(λ) targets; after the paper and
``mttga/purejaxql``, in the PureJaxRL style. ``make_train(config)`` returns
``(train, init, run)``: one jittable function of ``lax.scan``s, vmappable over
keys and :class:`HParams` together.

What a history row is. One row of ``history`` (one step of the outer scan,
what ``n_episodes``, ``first_episode`` and ``eval_every`` count) is one
**iteration**: ε-greedy rollouts of ``rollout_steps`` steps of each of the
``n_envs`` envs, Q(λ) targets over them by a reverse scan, then
``n_epochs`` passes of ``n_minibatches`` Adam steps on ``(Q(s, a) - G)²``
over a fresh permutation.

- **Q(λ) targets** (:func:`q_lambda_targets`), computed once per iteration with
  the parameters that acted (they play the target network's part):
  ``G_t = r_t + γ (1 - terminated_t) [λ' G_{t+1} + (1 - λ') max_a Q(s'_t, a)]``
  with ``λ' = λ`` inside an episode, ``λ' = 0`` at its last step (and at the
  rollout's last step, where ``G_{t+1}`` does not exist). ``s'_t`` is
  ``info["final_observation"]``, the true successor, so a truncation bootstraps
  from the last state of its own episode. rejax's PQN caches Q(s_{t+1}) where
  Q(s_t) is needed (keraJLi/rejax#34) and purejaxql's targets are off by one
  step (mttga/purejaxql#12); ``tests/test_pqn.py`` checks ours against a plain
  Python loop over a hand-built rollout with a truncation and a termination.
- **ε-greedy over the valid levels**: with probability ε a uniform level below
  ``n_actions`` (traced), else the argmax of the masked Q-values. ε is linear
  from ``eps_start`` to ``eps_end`` over the first ``eps_decay`` fraction of
  the ``n_episodes`` iterations (a function of the iteration index from xs).
- **Staggered envs** (``stagger``), as in :mod:`.ppo`: env ``i`` starts
  ``i · H // n_envs`` steps into its first episode (middle torque level, at
  rest, not learned from), so every rollout covers every phase of the episode.
- Every ``eval_every`` iterations a fixed batch of ``eval_episodes`` greedy
  episodes (16 on a drawn task or patient, one on a fixed task) runs inside the
  scan and the parameters of the best batch-mean return are kept
  (:mod:`elbow_jax.agents.evaluation`).

Defaults (64 envs x 16 steps, 4 epochs x 16 minibatches of 64 (8 of 128 before issue 22's seeds search, below),
LayerNorm ReLU 64-64, lr 3e-3 annealed to 0 over 300 iterations = 307k env steps, λ 0.65, ε 1 -> 0.01 over the
first quarter). λ, ε and lr come from vmapped grids on the paper scenario (2 seeds each): λ 0.8-0.95 learns the
ε-greedy behaviour's values (Peng's Q(λ) is on-policy-biased), 4-9 % above the value-iteration optimum; ε 0.05 too.
Width and minibatches (issue 22, item 5): ``sweep.py --agent pqn --alpha 1,10 --n-actions 11,21 --seeds 5``
with ``--hidden``, ``--n-epochs``, ``--n-minibatches`` varied; worst setting's median best-parameter MSTE
over its value-iteration optimum (0.03478, 0.03476, 0.03446, 0.03446 rad²), seeds within 5 %: 128-128 x 4
minibatches (the former default, 4 seeds) +3.0 %, 15/16; 64-64 x 4 +22 %, 14/20; 64-64 x 2 epochs +83 %;
128-128 x 2 epochs x 150 iterations +209 %; 64-64 x 6 epochs +2.9 %, 18/20; **64-64 x 8 minibatches
+1.8 %, 20/20 (15/20 within 2 %)** at 29 % of the former FLOPs. Preliminary (2 loaded cores, load 13-16).
Seeds to quality (issue 22, item 3: reach and keep 2 % of value iteration on the paper task): the searches,
``benchmarks/tune.py`` and ``benchmarks/time_to_quality.py --set pqn.FIELD=VALUE``, are recorded in
``docs/learners/time_to_quality.md`` (*PQN: the seeds search*). With 8 minibatches and the current weights
evaluated, no neighbour kept more than about half its seeds (3/5 on seeds 0-4, 0/5 on 5-9): a plateau at +2-5 %
over the optimum that flickers across the line. **16 minibatches of 64** (twice the Adam steps, the same FLOPs)
**with the greedy evaluation on a Polyak average of the weights** (``eval_ema`` 0.1 per iteration; ``best`` keeps
that average) keep 7/10 (4/5 on seeds 0-4, 3/5 on 5-9; each alone 2/5 and 5/10); 6 epochs with the average 8/10
at 1.4x the CPU (H5, one process per seed as time_to_quality.py runs them, load 10-19, preliminary).
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

import elbow_jax.env.evaluate as evaluate
import elbow_jax.agents.common as common
import elbow_jax.agents.evaluation as evaluation
import elbow_jax.agents.networks as networks
import elbow_jax.agents.qlearning as qlearning
import elbow_jax.agents.schedules as schedules
from elbow_jax.agents.evaluation import Best
from elbow_jax.agents.qlearning import explore, masked_q
from elbow_jax.env import EnvParams, EnvState

NAME, DISCRETE = "pqn", True


@dataclasses.dataclass(frozen=True)
class PQNConfig:
    """Static settings: shapes and loop lengths (changing one recompiles).

    Attributes:
      hidden: hidden layer widths of the LayerNorm ReLU Q-network.
      max_actions: Q-network outputs; n_actions may be any value in [2, max_actions].
      n_envs: envs stepped together.
      rollout_steps: env steps per env in one iteration (one history row).
      n_epochs: passes over each rollout.
      n_minibatches: minibatches per pass (n_envs * rollout_steps must divide by it).
      n_episodes: iterations (history rows), each a rollout then its updates.
      steps_per_episode: env steps per episode (the env horizon).
      anneal_lr: learning rate linear from lr to 0 over the n_episodes iterations.
      stagger: start env i i*horizon/n_envs steps into its first episode (at rest, not learned from).
      eval_every: iterations between greedy evaluations inside the scan (and the last one).
      eval_episodes: greedy episodes per evaluation, a fixed batch from EVAL_SEED scored by its mean return
        (0: 16 when the env draws tasks or patients, 1 on a fixed task such as the paper's).
      env: "elbow" or "arm".
      eval_ema: Polyak rate τ of the evaluated parameters: the in-scan greedy evaluation (and so ``best``) scores
        an average of the Q-network's weights, ``ema += τ (q - ema)`` after every iteration (0: the current
        ones; the default 0.1 comes from issue 22's seeds search, in the module docstring).
    """

    hidden: tuple[int, ...] = (64, 64)
    max_actions: int = 11
    n_envs: int = 64
    rollout_steps: int = 16
    n_epochs: int = 4
    n_minibatches: int = 16
    n_episodes: int = 300
    steps_per_episode: int = 300
    anneal_lr: bool = True
    stagger: bool = True
    eval_every: int = 10
    eval_episodes: int = 0
    env: str = "elbow"
    env_options: tuple = ()  # static (keyword, value) pairs of the elbow env (obs mode, delay)
    eval_ema: float = 0.1

    def validate(self) -> "PQNConfig":
        """Raise ``ValueError`` naming the first invalid field; return self."""
        common.check_config(self, ("max_actions", "n_envs", "rollout_steps", "n_epochs", "n_minibatches",
                                   "n_episodes", "steps_per_episode", "eval_every"))
        if not 0 <= self.eval_ema <= 1:
            raise ValueError(f"PQNConfig.eval_ema must be in [0, 1], got {self.eval_ema}")
        if self.max_actions < 2:
            raise ValueError(f"PQNConfig.max_actions must be >= 2, got {self.max_actions}")
        if (self.n_envs * self.rollout_steps) % self.n_minibatches:
            raise ValueError(f"PQNConfig.n_minibatches ({self.n_minibatches}) must divide n_envs * rollout_steps "
                             f"({self.n_envs * self.rollout_steps})")
        return self


Config = PQNConfig


@struct.dataclass
class HParams:
    """Traced hyperparameters (each leaf may carry a batch axis under vmap).

    Attributes:
      env: the MDP, :class:`~elbow_jax.env.EnvParams`.
      lr: Adam learning rate (annealed linearly to 0 with anneal_lr).
      gamma: discount factor.
      lam: λ of the Q(λ) targets.
      eps_start, eps_end: ε of the ε-greedy rollouts, linear from start to end.
      eps_decay: fraction of the n_episodes iterations over which ε decays.
      max_grad_norm: global gradient-norm clip.
    """

    env: EnvParams = EnvParams()
    lr: float = 3e-3
    gamma: float = 0.99
    lam: float = 0.65
    eps_start: float = 1.0
    eps_end: float = 0.01
    eps_decay: float = 0.25
    max_grad_norm: float = 10.0


_AGENT_FIELDS = ("lr", "gamma", "lam", "eps_start", "eps_end", "eps_decay", "max_grad_norm")


def make_hparams(config: PQNConfig = PQNConfig(), **flat: Any) -> HParams:
    """Validated :class:`HParams` from flat names (agent fields, ``theta_desired``, :class:`EnvParams` fields)."""
    agent, rest = common.split_agent_fields(flat, _AGENT_FIELDS)
    env = common.env_params(config.env, config.max_actions, config.steps_per_episode, rest)
    hp = HParams(env=env, **agent)
    unit = lambda v: (v >= 0) & (v <= 1)
    common.check_ranges(hp, {"lr": lambda v: v > 0, "gamma": unit, "lam": unit, "eps_start": unit, "eps_end": unit,
                             "eps_decay": lambda v: (v > 0) & (v <= 1), "max_grad_norm": lambda v: v > 0}, "HParams")
    return hp


def epsilon(hp: HParams, iteration, n_iterations: int):
    """ε of (0-based) ``iteration``: linear from ``eps_start`` to ``eps_end`` over ``eps_decay · n_iterations``."""
    return schedules.linear(hp.eps_start, hp.eps_end, hp.eps_decay * n_iterations, iteration)


def q_lambda_targets(reward, terminated, done, q_next_max, gamma, lam):
    """Q(λ) returns ``G`` (time on the leading axis) by a reverse scan; see the module docstring.

    ``q_next_max[t]`` is ``max_a Q(s'_t, a)`` over the valid levels, ``s'_t`` the
    true successor of step t; ``done`` (terminated or truncated) ends the trace.
    """
    def body(g_next, x):
        r, term, d, qn, last = x
        lam_t = jnp.where(d | last, 0.0, lam)
        g = r + gamma * (1.0 - term.astype(r.dtype)) * (lam_t * g_next + (1.0 - lam_t) * qn)
        return g, g

    last = jnp.zeros(reward.shape, bool).at[-1].set(True)
    _, g = jax.lax.scan(body, jnp.zeros_like(reward[0]), (reward, terminated, done, q_next_max, last), reverse=True)
    return g


def bootstrap_max(q_apply, q_params, final_obs, n_valid):
    """``max_a Q(s', a)`` over the valid levels, the net on one ``(rows, obs)`` matrix (rank-3 ran ~10x slower)."""
    q = q_apply(q_params, final_obs.reshape((-1, final_obs.shape[-1]))).reshape(final_obs.shape[:-1] + (-1,))
    return jnp.max(masked_q(q, n_valid), -1)


@struct.dataclass
class TrainState:
    """The scan carry: flat Q-net parameters, Adam state, envs, key, best, evaluated weights' average (or empty)."""

    q_params: jax.Array
    opt_state: Any
    obs: jax.Array
    env_state: EnvState
    key: jax.Array
    best: Best
    ema_params: jax.Array


class Transition(NamedTuple):
    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    terminated: jax.Array
    done: jax.Array
    final_obs: jax.Array
    err2: jax.Array


def make_network(config: PQNConfig) -> networks.MLP:
    return networks.MLP(tuple(config.hidden), config.max_actions, "relu", layernorm=True)


def make_env(config: PQNConfig):
    return common.make_env(config.env, False, config.max_actions, config.env_options)


def make_optimizer():
    return optax.inject_hyperparams(optax.adam)(learning_rate=1e-3)


def make_train(config: PQNConfig = PQNConfig()):
    """Return ``(train, init, run)`` closures for ``config``; see the module docstring.

    - ``init(key, hparams) -> TrainState`` (staggers the envs when ``config.stagger``).
    - ``run(state, hparams, first_episode, n_episodes) -> (state, history)``:
      ``n_episodes`` iterations (static); ``first_episode`` (int, unbatched under
      vmap) is the index of the first, for ε, the lr schedule and the evaluation cadence.
    - ``train(key, hparams)``: ``init`` then ``config.n_episodes`` iterations.

    ``history`` has one row per iteration: ``episode_return`` (mean reward per
    env step of the rollout × ``steps_per_episode``: with staggered envs, an
    estimate of the ε-greedy policy's episode return), ``mste`` (mean over the
    rollout's envs and steps of Σ e², rad²), ``eval_mste``, ``eval_return``
    (means over the ``eval_episodes`` greedy episodes; NaN on iterations
    without one), ``loss`` (mean over the
    iteration's minibatch steps), ``q_mean`` (mean Q(s, a) of the rollout),
    ``epsilon`` and ``lr``.
    """
    config.validate()
    env = make_env(config)
    obs_dim = env.obs_shape[0]
    net = make_network(config)
    q_apply = networks.flat_apply(net, obs_dim)
    tx = make_optimizer()
    n_envs, T, H = config.n_envs, config.rollout_steps, config.steps_per_episode
    batch_n = n_envs * T
    mb_size = batch_n // config.n_minibatches

    def init(key, hp: HParams) -> TrainState:
        key, k_net, k_env, k_warm = jax.random.split(key, 4)
        q_params = networks.init_flat(net, k_net, obs_dim)
        opt_state = tx.init(q_params)
        opt_state.hyperparams["learning_rate"] = jnp.asarray(hp.lr, jnp.float32)
        obs, env_state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_env, n_envs), hp.env)
        if config.stagger:
            obs, env_state = stagger(obs, env_state, hp.env, k_warm)
        ema = q_params if config.eval_ema else jnp.zeros((0,), q_params.dtype)
        return TrainState(q_params, opt_state, obs, env_state, key, evaluation.init_best(q_params), ema)

    def middle_action(env_params):
        """The middle torque level (0 N·m for odd counts): the elbow's, or each joint's of the arm's product."""
        if hasattr(env_params, "n_actions"):
            return (jnp.asarray(env_params.n_actions) - 1) // 2
        n = jnp.asarray(env_params.n_levels)
        return ((n[0] - 1) // 2) * env.levels_per_joint + (n[1] - 1) // 2

    def stagger(obs, env_state, env_params, key):
        action = jnp.full((n_envs,), middle_action(env_params), jnp.int32)
        return common.stagger(env, obs, env_state, env_params, action, key, H)

    def rollout(ts: TrainState, hp: HParams, eps, key):
        k_u, k_a, k_step = jax.random.split(key, 3)
        u_explore = jax.random.uniform(k_u, (T, n_envs))
        u_action = jax.random.uniform(k_a, (T, n_envs))
        n_act = env.valid_action_mask(hp.env)

        def step(carry, xs):
            obs, env_state = carry
            ue, ua, keys = xs
            action = explore(q_apply(ts.q_params, obs), n_act, eps, ue, ua)
            obs2, env_state, reward, term, trunc, info = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
                keys, env_state, action, hp.env)
            err2 = jnp.sum(jnp.reshape(info["error"] ** 2, (n_envs, -1)), -1)
            return (obs2, env_state), Transition(obs, action, reward, term, term | trunc,
                                                 info["final_observation"], err2)

        (obs, env_state), traj = jax.lax.scan(step, (ts.obs, ts.env_state),
                                              (u_explore, u_action, jax.random.split(k_step, (T, n_envs))))
        return obs, env_state, traj

    def loss_fn(q_params, mb):
        q = jnp.take_along_axis(q_apply(q_params, mb["obs"]), mb["action"][:, None], -1)[:, 0]
        return 0.5 * jnp.mean((q - mb["target"]) ** 2), q

    def sgd_step(carry, mb, hp: HParams):
        q_params, opt_state = carry
        (loss, q), grads = jax.value_and_grad(loss_fn, has_aux=True)(q_params, mb)
        grads = grads * jnp.minimum(1.0, hp.max_grad_norm / jnp.maximum(optax.tree.norm(grads), 1e-12))
        updates, opt_state = tx.update(grads, opt_state, q_params)
        return (optax.apply_updates(q_params, updates), opt_state), (loss, jnp.mean(q))

    def iteration(ts: TrainState, hp: HParams, it):
        eps = epsilon(hp, it, config.n_episodes)
        key, k_roll, k_perm = jax.random.split(ts.key, 3)
        obs, env_state, traj = rollout(ts, hp, eps, k_roll)
        q_next_max = bootstrap_max(q_apply, ts.q_params, traj.final_obs, env.valid_action_mask(hp.env))
        target = q_lambda_targets(traj.reward, traj.terminated, traj.done, q_next_max, hp.gamma, hp.lam)
        batch = {"obs": traj.obs, "action": traj.action, "target": target}
        batch = jax.tree.map(lambda x: x.reshape((batch_n,) + x.shape[2:]), batch)
        lr = hp.lr * (jnp.maximum(0.0, 1.0 - it / config.n_episodes) if config.anneal_lr else 1.0)
        opt_state = ts.opt_state
        opt_state.hyperparams["learning_rate"] = jnp.asarray(lr, jnp.float32)

        def epoch(carry, k):
            perm = jax.random.permutation(k, batch_n)
            mbs = jax.tree.map(lambda x: x[perm].reshape((config.n_minibatches, mb_size) + x.shape[1:]), batch)
            return jax.lax.scan(lambda c, mb: sgd_step(c, mb, hp), carry, mbs)

        (q_params, opt_state), (loss, q_mean) = jax.lax.scan(epoch, (ts.q_params, opt_state),
                                                             jax.random.split(k_perm, config.n_epochs))
        ema = ts.ema_params + config.eval_ema * (q_params - ts.ema_params) if config.eval_ema else ts.ema_params
        best, eval_mste, eval_return = evaluation.maybe_evaluate(
            ts.best, ema if config.eval_ema else q_params, it, config.eval_every, config.n_episodes,
            lambda q: evaluate_greedy(q, hp))
        ts = TrainState(q_params, opt_state, obs, env_state, key, best, ema)
        return ts, {"episode_return": jnp.mean(traj.reward) * H, "mste": jnp.mean(traj.err2),
                    "eval_mste": eval_mste, "eval_return": eval_return, "loss": jnp.mean(loss),
                    "q_mean": jnp.mean(q_mean), "epsilon": jnp.asarray(eps, jnp.float32),
                    "lr": jnp.asarray(lr, jnp.float32)}

    def evaluate_greedy(q_params, hp: HParams):
        return qlearning.evaluate_greedy(env, q_apply, q_params, hp.env, H, config.eval_episodes)

    def run(ts: TrainState, hp: HParams, first_episode, n_episodes: int):
        return jax.lax.scan(lambda t, it: iteration(t, hp, it), ts, first_episode + jnp.arange(n_episodes))

    def train(key, hp: HParams):
        return run(init(key, hp), hp, 0, config.n_episodes)

    return train, init, run


# --------------------------------------------------------------------------- the trained policy

def q_values(q_params, obs, config: PQNConfig):
    """Q-values ``(*batch, max_actions)`` of ``obs``; ``q_params`` flat or the flax pytree."""
    return qlearning.q_values(q_params, obs, make_network(config), make_env(config).obs_shape[0])


def greedy_policy(q_params, config: PQNConfig) -> evaluate.Policy:
    """The greedy (masked argmax) policy of ``q_params`` (flat or pytree) as a torque controller."""
    return qlearning.greedy_policy(q_params, make_network(config), make_env(config))


def select_params(ts: TrainState, which: str = "best"):
    """``ts.best.params`` (``"best"``; the final ones if never evaluated) or ``ts.q_params`` (``"final"``)."""
    return evaluation.select(ts.best, ts.q_params, which)


def policy(ts: TrainState, config: PQNConfig, which: str = "best") -> evaluate.Policy:
    """The greedy policy of the ``"best"`` evaluated or the ``"final"`` parameters of ``ts``."""
    return greedy_policy(select_params(ts, which), config)


def params_to_save(params, config: PQNConfig):
    """The flax pytree of the Q-network written to a run folder."""
    net = make_network(config)
    return networks.as_tree(params, net, make_env(config).obs_shape[0])


def policy_from_saved(tree, config: PQNConfig) -> evaluate.Policy:
    return greedy_policy(jax.tree.map(jnp.asarray, tree), config)


def deploy_spec(tree, config: PQNConfig, hparams: HParams) -> dict:
    """The export spec of a saved LayerNorm Q-network: argmax over the valid levels."""
    return qlearning.deploy_spec(NAME, tree, config, hparams, make_network(config), make_env(config))


__all__ = ["NAME", "DISCRETE", "Config", "PQNConfig", "HParams", "make_hparams", "make_train", "TrainState",
           "q_lambda_targets", "bootstrap_max", "explore", "masked_q", "epsilon", "q_values", "greedy_policy", "policy",
           "select_params", "params_to_save", "policy_from_saved", "deploy_spec"]
