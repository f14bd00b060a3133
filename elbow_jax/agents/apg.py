"""APG: analytic policy gradients through the differentiable elbow, in one ``lax.scan``.

No critic, no replay, no likelihood ratio: the episode cost is differentiated
through the simulator itself (:mod:`elbow_jax.dynamics` is differentiable in
the state and the torque), the way Brax's APG trains on a differentiable
physics engine (Freeman et al. 2021) and SHAC shortens the backpropagation
window to keep its gradients well behaved (Xu et al. 2022). What this buys on
the elbow: the exact gradient of the tracking error with respect to every
weight, over a batch of movements and patients: on the rehabilitation suite
it tracks held-out movements on held-out patients to a fraction of a
milliradian, where the sampled-gradient learners here stopped 2-3x short of
PID and computed torque (``benchmarks/README.md``).

What a history row is. As for :mod:`.ppo`, one row (one step of the outer
scan, what ``n_episodes``, ``first_episode`` and ``eval_every`` count) is one
**iteration**: ``n_envs`` envs play ``unroll_steps`` steps of the
deterministic policy ``τ = squash(μ(obs))`` from where the last iteration left
them; the loss is the mean over the envs of the negated reward (``α e² + α_abs
|e| + β τ²``), discounted over the window's steps (``Σ γ^t c_t / Σ γ^t``, as
SHAC discounts within its windows); its gradient by reverse-mode through the
window goes to Adam after clipping its global norm.

- **Truncated windows.** The state entering a window is a constant
  (``stop_gradient``): an action is charged for the errors it causes up to
  the end of its window, not later. ``unroll_steps`` is the horizon of that
  credit (0.02 s · 50 = 1 s by default, about a step response's settling
  time); longer windows see later overshoot, at the cost of longer products
  of Jacobians.
- **Auto-reset inside a window** is the env's own (``step`` selects the reset
  state where an episode ends), so windows straddle episodes; nothing flows
  from one episode into the next, since a reset state does not depend on the
  parameters.
- **Staggered envs** (``stagger``) as in :mod:`.ppo`, with zero torque, so the
  windows cover every phase of the episode.
- **Discontinuities.** The torque clip, the joint stops and the integral's
  band are piecewise: their gradients are those of the branch taken (zero
  through a saturated clip). ``|e|`` has the subgradient ``sign(e)``.
- Every counter (learning-rate annealing, evaluation) comes from the scan's
  ``xs``, so chunked runs equal one long run. Every ``eval_every`` iterations
  a fixed batch of ``eval_episodes`` greedy episodes (16 on a drawn task or
  patient, one on a fixed task; keys from ``EVAL_SEED``, never training's) runs
  in the scan and the parameters of the best batch-mean return are kept.

Continuous torque only (a discrete level has no derivative), on the elbow or
the two-joint arm (:mod:`elbow_jax.arm` is differentiable too).

Defaults (64 envs x 50-step windows, lr 3e-3 annealed to 0, γ 0.99, clip 1.0,
tanh 64-64) come from single-seed runs on the rehabilitation task (``--task
mixed --patients 0.3``, 100 held-out patients per family): 128 envs x 100-step
windows were no better per second; 300 iterations already beat PID there,
3,000 (15 s) is what the benchmark uses; the paper task needs ~100.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
import optax
from flax import struct

import elbow_jax.env.evaluate as evaluate
import elbow_jax.agents.common as common
import elbow_jax.agents.evaluation as evaluation
import elbow_jax.agents.networks as networks
import elbow_jax.agents.objective as objective
import elbow_jax.agents.spec as spec
from elbow_jax.agents.evaluation import Best
from elbow_jax.agents.heads import squash
from elbow_jax.env import EnvParams, EnvState

NAME, DISCRETE = "apg", False


@dataclasses.dataclass(frozen=True)
class APGConfig:
    """Static settings: shapes and loop lengths (changing one recompiles).

    Attributes:
      hidden: hidden layer widths of the policy MLP.
      activation: "tanh" or "relu".
      n_envs: envs stepped together (the batch of movements and patients of one gradient).
      unroll_steps: env steps per env in one iteration: the backpropagation window.
      n_episodes: iterations (history rows), each a window then one Adam step.
      steps_per_episode: env steps per episode (the env horizon).
      anneal_lr: learning rate linear from lr to 0 over the n_episodes iterations.
      stagger: start env i i*horizon/n_envs steps into its first episode (zero torque, not learned from).
      eval_every: iterations between greedy evaluations inside the scan (and the last one).
      eval_episodes: greedy episodes per evaluation, a fixed batch from EVAL_SEED scored by its mean return
        (0: 16 when the env draws tasks or patients, 1 on a fixed task such as the paper's).
      env: "elbow" or "arm" (both models are differentiable).
    """

    hidden: tuple[int, ...] = (64, 64)
    activation: str = "tanh"
    n_envs: int = 64
    unroll_steps: int = 50
    n_episodes: int = 1000
    steps_per_episode: int = 300
    anneal_lr: bool = True
    stagger: bool = True
    eval_every: int = 10
    eval_episodes: int = 0
    env: str = "elbow"
    env_options: tuple = ()  # static (keyword, value) pairs of the elbow env (obs mode, delay, integral)

    def validate(self) -> "APGConfig":
        """Raise ``ValueError`` naming the first invalid field; return self."""
        common.check_config(self, ("n_envs", "unroll_steps", "n_episodes", "steps_per_episode", "eval_every"))
        return self


Config = APGConfig


@struct.dataclass
class HParams:
    """Traced hyperparameters (each leaf may carry a batch axis under vmap).

    Attributes:
      env: the MDP, :class:`~elbow_jax.env.EnvParams`.
      lr: Adam learning rate (annealed linearly to 0 with anneal_lr).
      gamma: discount of the step costs within a window (and of the discounted cost the run reports).
      max_grad_norm: global-norm clip of each iteration's gradient.
      beta_rate: training cost on the commanded torque rate, beta_rate·(Δτ/dt)² per step (1/(N·m/s)²;
        :func:`~elbow_jax.agents.objective.torque_rate_cost`).
      reward_window_s: start of the objective's window (s into the episode): a step whose state is reached before
        it has its reward weighted by ``early_weight`` in the training cost and in the in-scan greedy evaluations'
        return that picks the best parameters (:func:`~elbow_jax.agents.objective.reward_weight`; 0: every step
        counts alike).
      early_weight: the weight of the rewards before ``reward_window_s`` (1: unweighted; 0: only the window counts,
        as the suites' RMS after 2 s). The torque-rate cost is never weighted.
    """

    env: EnvParams = EnvParams()
    lr: float = 3e-3
    gamma: float = 0.99
    max_grad_norm: float = 1.0
    beta_rate: float = 0.0
    reward_window_s: float = 0.0
    early_weight: float = 1.0


_RANGES = {"lr": lambda v: v > 0, "gamma": lambda v: (v > 0) & (v < 1), "max_grad_norm": lambda v: v > 0,
           "beta_rate": lambda v: v >= 0, "reward_window_s": lambda v: v >= 0,
           "early_weight": lambda v: v >= 0}


def build_hparams(cls, config, flat: dict, ranges: dict | None = None):
    """Validated ``cls`` (:class:`HParams` or a subclass) from flat names: agent fields (``cls``'s own, the env
    aside), ``theta_desired`` and :class:`EnvParams` fields; ``ranges`` adds ``{field: check}`` to APG's."""
    names = tuple(f.name for f in dataclasses.fields(cls) if f.name != "env")
    agent, rest = common.split_agent_fields(flat, names)
    env = common.env_params(config.env, N_LEVELS, config.steps_per_episode, rest)
    hp = cls(env=env, **agent)
    common.check_ranges(hp, {**_RANGES, **(ranges or {})}, cls.__name__)
    return hp


def make_hparams(config: APGConfig = APGConfig(), **flat: Any) -> HParams:
    """Validated :class:`HParams` from flat names (agent fields, ``theta_desired``, :class:`EnvParams` fields)."""
    return build_hparams(HParams, config, flat)


@struct.dataclass
class TrainState:
    """The scan carry: flat policy parameters, Adam state, the envs where the last window left them, key, best,
    and each env's last commanded torque (N·m, ``(n_envs, action_dim)``; 0 after a reset) for ``beta_rate``."""

    params: jax.Array
    opt_state: Any
    obs: jax.Array
    env_state: EnvState
    key: jax.Array
    best: Best
    prev_tau: Any = None


N_LEVELS = 11  # unused by the continuous env, but EnvParams carries a level count


def make_env(config: APGConfig):
    return common.make_env(config.env, True, N_LEVELS, config.env_options)


def make_actor(config: APGConfig, action_dim: int = 1) -> networks.MLP:
    return networks.MLP(tuple(config.hidden), action_dim, config.activation, head_scale=0.01)


def make_optimizer():
    return optax.inject_hyperparams(
        lambda learning_rate, max_grad_norm: optax.chain(optax.clip_by_global_norm(max_grad_norm),
                                                         optax.adam(learning_rate)))(
        learning_rate=3e-3, max_grad_norm=1.0)


@dataclasses.dataclass(frozen=True)
class Family:
    """A policy family that APG's loop (:func:`make_loop`) trains: its parameters and how they act.

    Attributes:
      init: ``init(keys) -> params``, the initial parameters (a pytree) from ``n_init_keys`` PRNG keys.
      act: ``act(params, obs, hparams) -> τ`` (N·m, within the env's torque bounds; ``obs`` batched).
      n_init_keys: keys ``init`` takes, split off the run's key between its carry key and the env keys
        (1 for a network, 0 for a law that starts at fixed gains).
    """

    init: Callable
    act: Callable
    n_init_keys: int = 1


def mlp_family(config: APGConfig, env) -> Family:
    """APG's own family: the policy MLP on the flat parameter vector, ``τ = squash(μ(obs))`` onto the bounds."""
    obs_dim = env.obs_shape[0]
    net = make_actor(config, env.action_dim)
    apply = networks.flat_apply(net, obs_dim)

    def act(flat, obs, hp):
        low, high = env.torque_bounds(hp.env)
        return squash(apply(flat, obs), low, high)

    return Family(init=lambda keys: networks.init_flat(net, keys[0], obs_dim), act=act, n_init_keys=1)


def make_loop(config, env, family: Family, tx=None, window_price=None, pick=None):
    """``(train, init, run)`` of APG's loop on ``env`` for any policy ``family`` (:func:`make_train`'s contract).

    ``config`` needs the loop fields of :class:`APGConfig` (``n_envs``, ``unroll_steps``, ``n_episodes``,
    ``steps_per_episode``, ``anneal_lr``, ``stagger``, ``eval_every``, ``eval_episodes``); the hyperparameters
    those of :class:`HParams`; ``tx`` defaults to :func:`make_optimizer`. ``window_price(torques, dones, hp)``
    (None: none) is a training-only term added to each window's cost
    (:func:`~elbow_jax.agents.objective.rate_window_cost`); ``pick(hp) -> dict`` (None: none) adds keyword
    arguments to the in-scan evaluation (:func:`~elbow_jax.agents.evaluation.greedy_batch`'s ``hf``)."""
    tx = make_optimizer() if tx is None else tx
    n_envs, T, H, action_dim = config.n_envs, config.unroll_steps, config.steps_per_episode, env.action_dim

    def init(key, hp) -> TrainState:
        keys = jax.random.split(key, 3 + family.n_init_keys)
        key, k_env, k_warm = keys[0], keys[-2], keys[-1]
        params = family.init(keys[1:1 + family.n_init_keys])
        opt_state = tx.init(params)
        opt_state.hyperparams["learning_rate"] = jnp.asarray(hp.lr, jnp.float32)
        opt_state.hyperparams["max_grad_norm"] = jnp.asarray(hp.max_grad_norm, jnp.float32)
        obs, env_state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_env, n_envs), hp.env)
        zero = jnp.zeros((n_envs, action_dim), jnp.float32)
        if config.stagger:
            obs, env_state = common.stagger(env, obs, env_state, hp.env, zero, k_warm, H)
        return TrainState(params, opt_state, obs, env_state, key, evaluation.init_best(params), zero)

    def iteration(ts: TrainState, hp, it):
        key, k_steps = jax.random.split(ts.key)
        keys = jax.random.split(k_steps, (T, n_envs))
        start = jax.lax.stop_gradient((ts.obs, ts.env_state, ts.prev_tau))
        price = None if window_price is None else (lambda tau, done: window_price(tau, done, hp))
        cost = lambda p: objective.rate_window_cost(env, lambda o: family.act(p, o, hp), *start, keys, hp.env,
                                                    hp.gamma, hp.beta_rate, hp.reward_window_s, hp.early_weight,
                                                    price)
        (loss, (obs, env_state, prev_tau, reward, err2, rate_cost)), grads = jax.value_and_grad(
            cost, has_aux=True)(ts.params)
        lr = hp.lr * (jnp.maximum(0.0, 1.0 - it / config.n_episodes) if config.anneal_lr else 1.0)
        opt_state = ts.opt_state
        opt_state.hyperparams["learning_rate"] = jnp.asarray(lr, jnp.float32)
        updates, opt_state = tx.update(grads, opt_state, ts.params)
        params = optax.apply_updates(ts.params, updates)
        weight = lambda time: objective.reward_weight(time, hp.env.dt, hp.reward_window_s, hp.early_weight)
        greedy = lambda p: evaluation.greedy_batch(env, lambda o: family.act(p, o, hp), hp.env, H,
                                                   config.eval_episodes, weight, **({} if pick is None else pick(hp)))
        best, eval_mste, eval_return = evaluation.maybe_evaluate(ts.best, params, it, config.eval_every,
                                                                 config.n_episodes, greedy)
        row = {"episode_return": jnp.mean(reward) * H, "mste": jnp.mean(err2), "eval_mste": eval_mste,
               "eval_return": eval_return, "loss": loss, "grad_norm": optax.tree.norm(grads),
               "rate_cost": jnp.mean(rate_cost), "lr": jnp.asarray(lr, jnp.float32)}
        return TrainState(params, opt_state, obs, env_state, key, best, prev_tau), row

    def run(ts: TrainState, hp, first_episode, n_episodes: int):
        return jax.lax.scan(lambda t, it: iteration(t, hp, it), ts, first_episode + jnp.arange(n_episodes))

    def train(key, hp):
        return run(init(key, hp), hp, 0, config.n_episodes)

    return train, init, run


def make_train(config: APGConfig = APGConfig()):
    """Return ``(train, init, run)`` closures for ``config``; see the module docstring.

    - ``init(key, hparams) -> TrainState`` (staggers the envs when ``config.stagger``).
    - ``run(state, hparams, first_episode, n_episodes) -> (state, history)``: ``n_episodes``
      iterations (static); ``first_episode`` (int, unbatched under vmap) is the index of the
      first, for the lr schedule and the evaluation cadence.
    - ``train(key, hparams)``: ``init`` then ``config.n_episodes`` iterations.

    ``history`` has one row per iteration: ``episode_return`` (mean reward per env step of
    the window × ``steps_per_episode``), ``mste`` (mean over the window's envs and steps of
    Σ e², rad²), ``eval_mste``, ``eval_return`` (means over the ``eval_episodes`` greedy
    episodes; NaN on iterations without one), ``loss`` (the window's mean cost, the rate cost
    included), ``grad_norm`` (before clipping),
    ``rate_cost`` (the window's mean :func:`~elbow_jax.agents.objective.torque_rate_cost`) and ``lr``.
    """
    config.validate()
    env = make_env(config)
    return make_loop(config, env, mlp_family(config, env))


# --------------------------------------------------------------------------- the trained policy

def select_params(ts: TrainState, which: str = "best"):
    """The ``"best"`` evaluated flat parameters (the final ones if never evaluated) or the ``"final"`` ones."""
    return evaluation.select(ts.best, ts.params, which)


def params_to_save(params, config: APGConfig):
    """The flax pytree of the policy MLP."""
    env = make_env(config)
    return networks.as_tree(params, make_actor(config, env.action_dim), env.obs_shape[0])


def policy_from_saved(tree, config: APGConfig) -> evaluate.Policy:
    """The deterministic policy ``squash(μ(obs))`` (N·m) of a saved tree (or flat vector)."""
    env = make_env(config)
    net = make_actor(config, env.action_dim)
    tree = jax.tree.map(jnp.asarray, networks.as_tree(tree, net, env.obs_shape[0]))

    def act(obs, state, env_params):
        low, high = env.torque_bounds(env_params)
        return env.action_to_torque(squash(net.apply(tree, obs), low, high), env_params)

    return evaluate.stateless(act)


def policy(ts: TrainState, config: APGConfig, which: str = "best") -> evaluate.Policy:
    """The deterministic policy of the ``"best"`` evaluated or the ``"final"`` parameters of ``ts``."""
    return policy_from_saved(select_params(ts, which), config)


def deploy_spec(tree, config: APGConfig, hparams: HParams) -> dict:
    """The export spec (:mod:`elbow_jax.deploy`): the policy MLP and a tanh head onto the torque bounds."""
    env = make_env(config)
    return spec.spec(NAME, config, hparams, env, policy_from_saved(tree, config),
                     spec.layers(params_to_save(tree, config), config.activation), spec.tanh_head(env, hparams.env))


__all__ = ["NAME", "DISCRETE", "Config", "APGConfig", "HParams", "make_hparams", "make_train", "TrainState",
           "Family", "mlp_family", "make_loop", "build_hparams",
           "squash", "policy", "select_params", "params_to_save", "policy_from_saved", "deploy_spec"]
