"""The exact optimum of the discretized elbow MDP, and the open-loop MSTE floor.

:func:`value_iteration` solves ``V(x) = max_a [r(x, a) + γ V(x')]`` on a grid of
``x = (θ, θ̇)`` for every torque level of ``params`` (the DQN's action set), with
the env's own transition (``dynamics.step`` with ``params.dt`` and integrator,
joint limits) and reward ``r = -α e'² - β τ²`` where ``e' = θ' - θ_d`` is the
error *after* the step. ``V`` between grid points is bilinear; next states off
the grid are clamped to its edge. The MDP is the one the DQN learns: infinite
horizon (the time limit is a truncation the DQN bootstraps through) and
stationary, which needs a :class:`~elbow_jax.env.references.Constant` reference;
a time-varying reference would need time in the state and is refused.

:func:`optimum_policy` acts greedily with a one-step lookahead through
``dynamics.step`` from the true state, interpolating the converged ``V``.

:func:`mste_floor` is a lower bound on the MSTE of *any* controller from a
given initial state, continuous torque within ``±torque_max``: the open-loop
optimal torque sequence (deterministic dynamics, so open loop is optimal),
found by L-BFGS-B (scipy) on exact gradients through ``dynamics.rollout``.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import elbow_jax.dynamics as dynamics
from elbow_jax.dynamics import ElbowParams
from elbow_jax.env import EnvParams, apply_joint_limits, torque_levels, valid_action_mask
from elbow_jax.env.evaluate import Policy
from elbow_jax.env.references import Constant


@dataclasses.dataclass(frozen=True)
class Grid:
    """The (θ, θ̇) grid of value iteration (static: changing it recompiles).

    Attributes:
      n_theta, n_theta_dot: points per axis.
      theta_span: half-width in rad of the θ axis, centred on θ_d.
      theta_dot_max: half-width in rad/s of the θ̇ axis, centred on 0.
      warp: density near the centre; node ``i`` of an axis of half-width ``h``
        sits at ``h·sinh(w·u_i)/sinh(w)`` with ``u_i`` uniform on [-1, 1]
        (``w = 0``: uniform). ``w = 2`` makes the spacing at the target about
        3.8 times finer than a uniform grid's.
    """

    n_theta: int = 201
    n_theta_dot: int = 201
    theta_span: float = 1.6
    theta_dot_max: float = 5.0
    warp: float = 2.0

    def validate(self) -> "Grid":
        if self.n_theta < 3 or self.n_theta_dot < 3:
            raise ValueError(f"Grid needs at least 3 points per axis, got {self.n_theta}x{self.n_theta_dot}")
        if not (self.theta_span > 0 and self.theta_dot_max > 0 and self.warp >= 0):
            raise ValueError("Grid.theta_span and theta_dot_max must be > 0 and warp >= 0")
        return self


def _axis(n, half, warp, dtype):
    u = jnp.linspace(-1.0, 1.0, n, dtype=dtype)
    return half * (jnp.sinh(warp * u) / np.sinh(warp) if warp > 0 else u)


def _frac_index(x, n, half, warp):
    """Fractional node index of coordinate ``x`` (centred) on an axis, clamped to [0, n-1]."""
    u = x / half
    if warp > 0:
        u = jnp.arcsinh(u * np.sinh(warp)) / warp
    return jnp.clip((u + 1.0) * 0.5 * (n - 1), 0.0, n - 1.0)


class Solution(NamedTuple):
    """Converged value function and what produced it.

    ``v`` has shape ``(n_theta, n_theta_dot)`` on nodes ``theta`` (rad) ×
    ``theta_dot`` (rad/s); ``residual`` is the final sup-norm Bellman residual
    ``max|TV - V|`` and ``n_iter`` the number of Bellman (greedy) sweeps.
    """

    v: jax.Array
    theta: jax.Array
    theta_dot: jax.Array
    residual: jax.Array
    n_iter: jax.Array
    params: EnvParams
    grid: Grid
    gamma: float


def _theta_d(params: EnvParams):
    if not isinstance(params.reference, Constant):
        raise ValueError("value iteration needs a Constant reference (the state has no time); "
                         f"got {type(params.reference).__name__}")
    return jnp.asarray(params.reference.theta)


def _interp(v_flat, x, theta_d, grid: Grid):
    """Bilinear interpolation of ``V`` (flattened) at states ``x`` (..., 2)."""
    fi = _frac_index(x[..., 0] - theta_d, grid.n_theta, grid.theta_span, grid.warp)
    fj = _frac_index(x[..., 1], grid.n_theta_dot, grid.theta_dot_max, grid.warp)
    i0 = jnp.minimum(jnp.floor(fi), grid.n_theta - 2).astype(jnp.int32)
    j0 = jnp.minimum(jnp.floor(fj), grid.n_theta_dot - 2).astype(jnp.int32)
    wi, wj = fi - i0, fj - j0
    base = i0 * grid.n_theta_dot + j0
    m = grid.n_theta_dot
    return ((1 - wi) * ((1 - wj) * v_flat[base] + wj * v_flat[base + 1])
            + wi * ((1 - wj) * v_flat[base + m] + wj * v_flat[base + m + 1]))


def value_at(solution: Solution, x):
    """Bilinearly interpolated ``V`` of ``solution`` at states ``x = [θ, θ̇]`` (any leading shape)."""
    v_flat = solution.v.reshape(-1)
    return _interp(v_flat, jnp.asarray(x, v_flat.dtype), _theta_d(solution.params), solution.grid)


def _transition(x, params: EnvParams, model: ElbowParams):
    """Next states ``(..., A, 2)`` and rewards ``(..., A)`` for every torque level from ``x`` (..., 2)."""
    taus = torque_levels(params)
    x = jnp.broadcast_to(x[..., None, :], x.shape[:-1] + (taus.shape[0], 2))
    x_next = dynamics.step(x, taus, model, params.dt, params.integrator)
    x_next = jnp.vectorize(lambda s: apply_joint_limits(s, params), signature="(2)->(2)")(x_next)
    e = x_next[..., 0] - params.reference.theta
    reward = -params.alpha * e**2 - params.alpha_abs * jnp.abs(e) - params.beta * taus**2
    reward = jnp.where(valid_action_mask(params), reward, -jnp.inf)
    return x_next, reward, taus


def value_iteration(params: EnvParams, grid: Grid = Grid(), gamma: float = 0.99, tol: float = 1e-4,
                    max_iter: int = 20_000, eval_sweeps: int = 20, model: ElbowParams | None = None,
                    dtype=None) -> Solution:
    """Solve the Bellman optimality equation on ``grid`` (see the module docstring).

    Modified policy iteration: each Bellman sweep over every node and torque
    level (``TV``) is followed by ``eval_sweeps`` cheap sweeps under the greedy
    action (``0``: plain value iteration). Stops when ``max|TV - V| <= tol``
    (then ``|V - V*| <= tol·γ/(1 - γ)``) or after ``max_iter`` Bellman sweeps;
    in float32 the residual cannot fall much below 3e-5 (rounding of |V| up to
    ~300), so ask for a smaller ``tol`` only with ``dtype=float64`` under x64.
    The interpolation stencils of every (node, level) are computed once; one
    jitted ``lax.while_loop`` does the rest. ``model`` defaults to
    ``params.physics``.
    """
    grid.validate()
    model = params.physics if model is None else model
    theta_d = _theta_d(params)
    dtype = jnp.result_type(float) if dtype is None else dtype
    v, theta, theta_dot, res, it = _solve(params, model, grid, jnp.asarray(gamma, dtype), jnp.asarray(tol, dtype),
                                          int(max_iter), int(eval_sweeps), theta_d.astype(dtype), dtype)
    return Solution(v, theta, theta_dot, res, it, params, grid, float(gamma))


@functools.partial(jax.jit, static_argnames=("grid", "max_iter", "eval_sweeps", "dtype"))
def _solve(params, model, grid, gamma, tol, max_iter, eval_sweeps, theta_d, dtype):
    theta = theta_d + _axis(grid.n_theta, grid.theta_span, grid.warp, dtype)
    theta_dot = _axis(grid.n_theta_dot, grid.theta_dot_max, grid.warp, dtype)
    nodes = jnp.stack(jnp.meshgrid(theta, theta_dot, indexing="ij"), -1).reshape(-1, 2)
    x_next, reward, _ = _transition(nodes, params, model)  # (N, A, 2), (N, A)
    m = grid.n_theta_dot
    fi = _frac_index(x_next[..., 0] - theta_d, grid.n_theta, grid.theta_span, grid.warp)
    fj = _frac_index(x_next[..., 1], grid.n_theta_dot, grid.theta_dot_max, grid.warp)
    i0 = jnp.minimum(jnp.floor(fi), grid.n_theta - 2).astype(jnp.int32)
    j0 = jnp.minimum(jnp.floor(fj), grid.n_theta_dot - 2).astype(jnp.int32)
    base, wi, wj = i0 * m + j0, (fi - i0).astype(dtype), (fj - j0).astype(dtype)
    reward = reward.astype(dtype)

    def expect(v, b, a_i, a_j):
        return ((1 - a_i) * ((1 - a_j) * v[b] + a_j * v[b + 1])
                + a_i * ((1 - a_j) * v[b + m] + a_j * v[b + m + 1]))

    def bellman(v):
        q = reward + gamma * expect(v, base, wi, wj)
        return jnp.max(q, axis=-1), jnp.argmax(q, axis=-1)

    def cond(carry):
        _, res, it = carry
        return (res > tol) & (it < max_iter)

    def body(carry):
        v, _, it = carry
        tv, act = bellman(v)
        res = jnp.max(jnp.abs(tv - v))
        pick = lambda arr: jnp.take_along_axis(arr, act[:, None], axis=1)[:, 0]
        b_a, wi_a, wj_a, r_a = pick(base), pick(wi), pick(wj), pick(reward)
        v = jax.lax.fori_loop(0, eval_sweeps, lambda _, u: r_a + gamma * expect(u, b_a, wi_a, wj_a), tv)
        return v, res, it + 1

    v0 = jnp.zeros(nodes.shape[0], dtype)
    v, res, it = jax.lax.while_loop(cond, body, (v0, jnp.asarray(jnp.inf, dtype), jnp.asarray(0)))
    tv, _ = bellman(v)
    res = jnp.max(jnp.abs(tv - v))
    return tv.reshape(grid.n_theta, grid.n_theta_dot), theta, theta_dot, res, it + 1


def optimum_policy(solution: Solution, model: ElbowParams | None = None) -> Policy:
    """Greedy policy of ``solution``: ``argmax_a r(x, a) + γ V(x')`` from the true state ``x``.

    ``x'`` comes from ``dynamics.step`` with ``model`` (default the solved
    MDP's physics) and the solved MDP's dt, levels, α, β and target, whatever
    the ``params`` it is run with; the output is one of its torque levels (N·m).
    """
    sp = solution.params
    model = sp.physics if model is None else model
    v_flat = solution.v.reshape(-1)
    theta_d = _theta_d(sp)

    def act(obs, state, params):
        x_next, reward, taus = _transition(state.x.astype(v_flat.dtype), sp, model)
        q = reward + solution.gamma * _interp(v_flat, x_next, theta_d, solution.grid)
        return taus[jnp.argmax(q)]

    return Policy(init=lambda p: (), act=lambda carry, obs, state, p: (act(obs, state, p), carry))


def _floor_loss(taus, x0, theta_d, physics, dt, integrator):
    xs = dynamics.rollout(x0, taus, physics, dt, integrator)
    return jnp.mean((xs[1:, 0] - theta_d) ** 2)


_floor_value_and_grad = jax.jit(jax.value_and_grad(_floor_loss), static_argnames=("integrator",))


@functools.partial(jax.jit, static_argnames=("n_switch", "integrator"))
def _bang_bang(x0, theta_d, physics, dt, limit, n_switch, integrator):
    n_steps = theta_d.shape[0]
    k = jnp.arange(n_steps)
    hold = jnp.clip(dynamics.gravity_torque(theta_d, physics), -limit, limit)
    sign = jnp.where(theta_d[0] >= x0[0], 1.0, -1.0)
    k1, k2 = jnp.meshgrid(jnp.arange(n_switch), jnp.arange(n_switch), indexing="ij")
    k1, k2 = k1.reshape(-1), (k1 + k2).reshape(-1)

    def cost(a, b):
        taus = jnp.where(k < a, sign * limit, jnp.where(k < b, -sign * limit, hold))
        return _floor_loss(taus, x0, theta_d, physics, dt, integrator), taus

    costs, _ = jax.vmap(cost)(k1, k2)
    best = jnp.argmin(costs)
    return cost(k1[best], k2[best])


def bang_bang_search(params: EnvParams, n_steps: int | None = None, x0=None, n_switch: int = 60):
    """Best open-loop ``+τmax`` for k1 steps, ``-τmax`` for k2 - k1, then the gravity torque of θ_d.

    A brute-force search over ``k1, k2 - k1 < n_switch`` (vmapped); an upper
    bound on :func:`mste_floor` and its starting point. Returns ``(mste, taus)``.
    """
    n_steps = int(params.max_steps_in_episode) if n_steps is None else int(n_steps)
    with jax.enable_x64(True):
        x0, theta_d, physics, dt = _floor_inputs(params, n_steps, x0)
        value, taus = _bang_bang(x0, theta_d, physics, dt, jnp.asarray(params.torque_max, jnp.float64),
                                 min(n_switch, n_steps), params.integrator)
        return float(value), np.asarray(taus)


def _floor_inputs(params, n_steps, x0):
    x0 = jnp.asarray([params.theta0_low, params.theta_dot0_low] if x0 is None else x0, jnp.float64)
    t = jnp.arange(1, n_steps + 1) * params.dt
    theta_d = jnp.broadcast_to(params.reference(t)[0], t.shape).astype(jnp.float64)
    physics = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), params.physics)
    return x0, theta_d, physics, jnp.asarray(params.dt, jnp.float64)


def mste_floor(params: EnvParams, n_steps: int | None = None, x0=None, tau0=None,
               max_iter: int = 1000) -> tuple[float, np.ndarray]:
    """Smallest MSTE (rad², mean e_k² over k = 1..T) of any torque sequence within ±torque_max.

    ``x0`` (rad, rad/s) defaults to ``[theta0_low, theta_dot0_low]`` (rest at 0
    by default); any reference works. Solved in float64 by scipy's L-BFGS-B
    with the box bounds (relative tolerance 1e-12), from ``tau0`` (default:
    :func:`bang_bang_search`'s sequence). A local method, so strictly an upper
    bound on the true floor, but never above the bang-bang search.
    Returns ``(mste, taus)``.
    """
    from scipy.optimize import minimize

    n_steps = int(params.max_steps_in_episode) if n_steps is None else int(n_steps)
    limit = float(params.torque_max)
    if tau0 is None:
        tau0 = bang_bang_search(params, n_steps, x0)[1]
    with jax.enable_x64(True):
        x0, theta_d, physics, dt = _floor_inputs(params, n_steps, x0)

        def fun(z):
            value, grad = _floor_value_and_grad(jnp.asarray(z), x0, theta_d, physics, dt,
                                                integrator=params.integrator)
            return float(value), np.asarray(grad, np.float64)

        res = minimize(fun, np.asarray(tau0, np.float64), jac=True, method="L-BFGS-B",
                       bounds=[(-limit, limit)] * n_steps,
                       options={"maxiter": max_iter, "ftol": 1e-12, "gtol": 1e-10})
        return float(res.fun), res.x
