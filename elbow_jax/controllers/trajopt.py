"""Trajectory optimization: the open-loop torque sequence that minimises the MDP's cost.

The cost is the one the DQN maximises the negative of, over one episode from
the env's initial state::

    J(τ) = Σ_{k=0}^{T-1} γ^k (α e_{k+1}² + β τ_k²)        (e_{k+1}: error after step k)

i.e. ``-discounted_return`` of :func:`elbow_jax.env.evaluate.metrics`. Single
shooting: the torques are ``τ_k = torque_max · tanh(u_k)`` (a smooth
reparametrisation, so every iterate respects the bound), the trajectory comes
from :meth:`ElbowEnv.step_torque` in a ``lax.scan`` (the env's own transition,
joint limits included), and ``u`` is optimised by optax L-BFGS on exact
gradients, in one ``jax.jit``. The dynamics are deterministic, so this
open-loop optimum is also the best any policy can do over the episode, with
continuous torque; a discrete-level optimum (value iteration) can only cost
more, up to its grid error.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
from flax import struct

import elbow_jax.env.evaluate as evaluate
from elbow_jax.env import ElbowEnv, EnvParams, EnvState
from elbow_jax.controllers.optim import lbfgs_minimize


@struct.dataclass
class TrajOptResult:
    """An optimised torque sequence.

    Attributes:
      torque: ``(T,)`` torques, N·m, within ±torque_max.
      trajectory: the :func:`elbow_jax.env.evaluate.rollout` dict of playing ``torque`` open loop.
      cost: discounted cost ``J`` (the negative discounted return).
      mste: mean e² over the T states after each step, rad² (evaluate's convention).
      metrics: every :func:`elbow_jax.env.evaluate.metrics` value of the trajectory.
      cost_history: ``J`` before each L-BFGS step (over the planned horizon, tail included).
    """

    torque: jax.Array
    trajectory: dict
    cost: jax.Array
    mste: jax.Array
    metrics: dict
    cost_history: jax.Array


def open_loop(torque) -> evaluate.Policy:
    """A policy that plays ``torque[k]`` (N·m) at step k (and the last entry after the end)."""
    torque = jnp.asarray(torque)

    def act(carry, obs, state: EnvState, params: EnvParams):
        return torque[jnp.minimum(state.time, torque.shape[0] - 1)], carry

    return evaluate.Policy(init=lambda params: (), act=act)


def cost(torque, params: EnvParams, gamma: float = 0.99, key=None):
    """Discounted cost ``J`` of playing ``torque`` (``(T,)``, N·m, clipped to the bound) from the reset state of ``key``."""
    env = ElbowEnv(params.max_actions)
    key = jax.random.PRNGKey(0) if key is None else key
    _, state0 = env.reset(key, params)

    def body(state, tau):
        _, state, reward, _, _ = env.step_torque(None, state, tau, params)
        return state, reward

    _, rewards = jax.lax.scan(body, state0, jnp.asarray(torque))
    return -jnp.sum(gamma ** jnp.arange(rewards.shape[0]) * rewards)


@partial(jax.jit, static_argnames=("n_iter",))
def _optimize(u0, params: EnvParams, gamma, key, n_iter: int):
    loss = lambda u: cost(params.torque_max * jnp.tanh(u), params, gamma, key)
    u, history = lbfgs_minimize(loss, u0, n_iter)
    return params.torque_max * jnp.tanh(u), history


def optimize(params: EnvParams, gamma: float = 0.99, key=None, n_steps: int | None = None,
             init_torque=None, n_iter: int = 300, tail_steps: int = 0) -> TrajOptResult:
    """Minimise :func:`cost` over ``n_steps`` torques (default the horizon) with ``n_iter`` L-BFGS steps.

    ``init_torque`` (N·m, strictly inside the bound, length ``n_steps + tail_steps``)
    is the starting sequence (default: zero torque). ``key`` fixes the initial
    state (the env's reset). The exact optimum of an episode relaxes in its last
    steps (holding costs β τ², errors after the end cost nothing); with
    ``tail_steps > 0`` the plan runs that many steps further and is cut back to
    ``n_steps``, approximating the infinite-horizon MDP the DQN bootstraps towards.
    The reported cost, trajectory and metrics are those of the first ``n_steps``.
    """
    params.validate()
    n_steps = int(params.max_steps_in_episode) if n_steps is None else int(n_steps)
    if n_steps < 1 or tail_steps < 0:
        raise ValueError(f"n_steps must be >= 1 and tail_steps >= 0, got {n_steps} and {tail_steps}")
    n_plan = n_steps + int(tail_steps)
    key = jax.random.PRNGKey(0) if key is None else key
    dtype = jnp.result_type(float)
    if init_torque is None:
        u0 = jnp.zeros((n_plan,), dtype)
    else:
        frac = jnp.asarray(init_torque, dtype) / params.torque_max
        if frac.shape != (n_plan,) or not bool(jnp.all(jnp.abs(frac) < 1)):
            raise ValueError(f"init_torque must have shape ({n_plan},) and lie strictly inside ±torque_max")
        u0 = jnp.arctanh(frac)
    torque, history = _optimize(u0, params, jnp.asarray(gamma, dtype), key, n_iter)
    return summarize(torque[:n_steps], params, gamma, key, history)


def summarize(torque, params: EnvParams, gamma: float = 0.99, key=None, cost_history=None) -> TrajOptResult:
    """Play ``torque`` open loop through :func:`evaluate.rollout` and collect its cost and metrics."""
    key = jax.random.PRNGKey(0) if key is None else key
    torque = jnp.asarray(torque)
    traj = evaluate.rollout(open_loop(torque), params, key, n_steps=torque.shape[0])
    m = evaluate.metrics(traj, gamma)
    history = jnp.zeros((0,)) if cost_history is None else cost_history
    return TrajOptResult(torque=torque, trajectory=traj, cost=-m["discounted_return"], mste=m["mste"],
                         metrics=m, cost_history=history)


def quantize(result: TrajOptResult, params: EnvParams, gamma: float = 0.99, key=None) -> TrajOptResult:
    """``result``'s torques on the env's ``n_actions`` levels by error diffusion, replayed open loop.

    Each step plays the level nearest to the optimal torque plus the rounding
    error carried from the previous steps (first-order sigma-delta), so the
    running torque impulse stays within half a level spacing of the optimum's.
    """
    n = jnp.asarray(params.n_actions)
    spacing = 2.0 * params.torque_max / (n - 1)

    def body(carry, tau):
        want = tau + carry
        a = jnp.clip(jnp.round((want + params.torque_max) / spacing), 0, n - 1)
        level = a * spacing - params.torque_max
        return want - level, level

    _, levels = jax.lax.scan(body, jnp.zeros((), result.torque.dtype), result.torque)
    return summarize(levels, params, gamma, key)
