"""Classical baselines on the two-link arm, as :class:`elbow_jax.env.evaluate.Policy` objects.

``act(carry, obs, state, params) -> (tau (2,) N·m, carry)`` on :class:`~elbow_jax.arm.env.ArmEnv`.
Every controller takes a ``model`` (:class:`~elbow_jax.arm.model.ArmParams`) of the arm; ``None``
(the default) means the episode's own arm (``arm_env.physics_of``), i.e. a perfect model.
The reference ``q_d(t)`` and its derivatives come from :func:`elbow_jax.arm.env.reference`
(derivatives by central differences over one step). The rollout clips torques to the
env's bounds. :func:`arm_trajopt` is the open-loop optimum (the oracle) of one episode.

Metrics (:func:`arm_metrics`, ``e_k`` the joint error of state k, k = 1..T after each step):
``mste`` = Σ_joints mean_k e_k² (rad²), ``discounted_return`` / ``discounted_cost`` (its
negative), ``episode_return``, ``sum_abs_tau`` = Σ_k Σ_j |τ| (N·m), ``sum_abs_dtau`` =
Σ_k Σ_j |τ_k - τ_{k-1}| (N·m).
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

import elbow_jax.arm.model as arm
import elbow_jax.arm.env as arm_env
from elbow_jax.arm.env import ArmEnv, ArmEnvParams
from elbow_jax.controllers.classical import dare
from elbow_jax.env.evaluate import Policy
from elbow_jax.controllers.optim import lbfgs_minimize

ENV = ArmEnv(continuous=True)


def _model(state, params: ArmEnvParams, model):
    return arm_env.physics_of(jnp.stack(state.subject), params) if model is None else model


def _reference(state, params: ArmEnvParams, physics):
    """(q_d, q̇_d, q̈_d) at the state's time, each (2,), by central differences of the path."""
    ref = lambda k: jnp.stack(arm_env.reference(state, k, physics, params))
    prev, now, nxt = ref(jnp.maximum(state.time - 1, 0)), ref(state.time), ref(state.time + 1)
    dt = params.dt
    return now, (nxt - prev) / (2 * dt), (nxt - 2 * now + prev) / dt**2


def _static_torque(q, model):
    """Torque (N·m) that holds the arm still at ``q``: gravity plus passive stiffness."""
    return arm.gravity_torque(q, model) + arm.passive_torque(q, jnp.zeros_like(q), model)


def computed_torque(omega: float = 10.0, zeta: float = 1.0, model=None) -> Policy:
    """τ = M(q)(q̈_d - 2ζω ė - ω² e) + C q̇ + G + B q̇ + K(q - q_rest), ω in rad/s."""

    def act(carry, obs, state, params):
        physics = _model(state, params, model)
        q, qd = state.x[:2], state.x[2:]
        q_d, qd_d, qdd_d = _reference(state, params, physics)
        accel = qdd_d - 2 * zeta * omega * (qd - qd_d) - omega**2 * (q - q_d)
        return arm.inverse_dynamics(q, qd, accel, physics), carry

    return Policy(init=lambda params: (), act=act)


def pd_gravity(kp=(60.0, 20.0), kd=(8.0, 2.0), model=None) -> Policy:
    """τ = -Kp e - Kd (q̇ - q̇_d) + G(q) + K(q - q_rest): PD with gravity compensation.
    Gains per joint (shoulder, elbow) in N·m/rad and N·m·s/rad."""
    kp, kd = jnp.asarray(kp), jnp.asarray(kd)

    def act(carry, obs, state, params):
        physics = _model(state, params, model)
        q, qd = state.x[:2], state.x[2:]
        q_d, qd_d, _ = _reference(state, params, physics)
        return _static_torque(q, physics) - kp * (q - q_d) - kd * (qd - qd_d), carry

    return Policy(init=lambda params: (), act=act)


def lqr_gain(q_target, params: ArmEnvParams, model, gamma: float = 0.99):
    """(K (2, 4), τ* (2,)): discounted LQR of ``arm.step`` linearised (``jax.jacobian``) at
    rest at ``q_target``, for the MDP cost α‖e'‖² + β‖δτ‖² of the error after each step."""
    x_t = jnp.concatenate([q_target, jnp.zeros_like(q_target)])
    tau_t = _static_torque(q_target, model)
    f = lambda x, tau: arm.step(x, tau, model, params.dt, params.integrator)
    a, b = jax.jacobian(f, (0, 1))(x_t, tau_t)
    ca, cb = a[:2], b[:2]
    q, n = params.alpha * ca.T @ ca, params.alpha * ca.T @ cb
    r = params.alpha * cb.T @ cb + params.beta * jnp.eye(2, dtype=a.dtype)
    sg = jnp.sqrt(gamma)
    p = dare(sg * a, sg * b, q, r, n)
    k = jnp.linalg.solve(r + gamma * b.T @ p @ b, gamma * b.T @ p @ a + n.T)
    return k, tau_t


def lqr(gamma: float = 0.99, model=None) -> Policy:
    """Discounted LQR about the episode's target plus the static torque of the reference; the
    gain (:func:`lqr_gain`, the carry) is computed at the episode's first step (time 0)."""

    def act(k, obs, state, params):
        physics = _model(state, params, model)
        k = jax.lax.cond(state.time == 0, lambda: lqr_gain(jnp.stack(state.target), params, physics, gamma)[0],
                         lambda: k)
        q_d, qd_d, _ = _reference(state, params, physics)
        return _static_torque(q_d, physics) - k @ (state.x - jnp.concatenate([q_d, qd_d])), k

    return Policy(init=lambda params: jnp.zeros((2, 4), jnp.result_type(float)), act=act)


def arm_rollout(policy: Policy, params: ArmEnvParams, key, n_steps: int | None = None) -> dict:
    """Run ``policy`` from the reset of ``key`` for ``n_steps`` (default the horizon).

    Returns ``time`` (T+1,) s, ``q``, ``q_dot``, ``error``, ``q_d``, ``hand`` (T+1, 2),
    ``torque`` (T, 2) N·m, ``reward`` (T,).
    """
    n_steps = int(params.max_steps_in_episode) if n_steps is None else int(n_steps)
    obs0, state0 = ENV.reset(key, params)
    low, high = ENV.torque_bounds(params)

    def body(carry, _):
        obs, state, pc = carry
        tau, pc = policy.act(pc, obs, state, params)
        tau = jnp.clip(tau, low, high)
        obs, state, reward, _, _ = ENV.step_torque(None, state, tau, params)
        return (obs, state, pc), (obs, tau, reward, state.subject)

    _, (obs, tau, reward, _) = jax.lax.scan(body, (obs0, state0, policy.init(params)), None, length=n_steps)
    obs = jnp.concatenate([obs0[None], obs])
    physics = arm_env.physics_of(jnp.stack(state0.subject), params)
    return {"time": jnp.arange(n_steps + 1) * params.dt, "q": obs[:, :2], "q_dot": obs[:, 2:4],
            "error": obs[:, 4:6], "q_d": obs[:, :2] - obs[:, 4:6], "target": obs[0, 6:8],
            "hand": arm.forward_kinematics(obs[:, :2], physics)[1], "elbow": arm.forward_kinematics(obs[:, :2], physics)[0],
            "torque": tau, "reward": reward}


def arm_metrics(traj: dict, gamma: float = 0.99) -> dict:
    """The metrics of the module docstring from an :func:`arm_rollout` trajectory."""
    e, tau, reward = traj["error"], traj["torque"], traj["reward"]
    disc = jnp.sum(gamma ** jnp.arange(reward.shape[0]) * reward)
    return {"mste": jnp.sum(jnp.mean(e[1:] ** 2, axis=0)), "discounted_return": disc, "discounted_cost": -disc,
            "episode_return": jnp.sum(reward), "sum_abs_tau": jnp.sum(jnp.abs(tau)),
            "sum_abs_dtau": jnp.sum(jnp.abs(jnp.diff(tau, axis=0)))}


def open_loop(torque) -> Policy:
    """Play ``torque[k]`` ((T, 2), N·m) at step k (the last row after the end)."""
    torque = jnp.asarray(torque)
    return Policy(init=lambda p: (), act=lambda c, obs, state, p: (torque[jnp.minimum(state.time, len(torque) - 1)], c))


def arm_cost(torque, params: ArmEnvParams, key, gamma: float = 0.99):
    """Discounted cost (-discounted return) of playing ``torque`` ((T, 2), N·m) from ``key``'s reset."""
    _, state0 = ENV.reset(key, params)

    def body(state, tau):
        _, state, reward, _, _ = ENV.step_torque(None, state, tau, params)
        return state, reward

    _, rewards = jax.lax.scan(body, state0, torque)
    return -jnp.sum(gamma ** jnp.arange(rewards.shape[0]) * rewards)


@partial(jax.jit, static_argnames=("n_steps", "n_iter"))
def arm_trajopt(params: ArmEnvParams, key, gamma: float = 0.99, n_steps: int = 200, n_iter: int = 300):
    """The oracle: L-BFGS (optax) over an open-loop torque sequence ``τ = τ_max tanh(u)``
    ((n_steps, 2), N·m) minimising :func:`arm_cost`, warm-started from the LQR rollout
    (so it never ends above LQR's cost). Returns ``(torque, cost, cost_history)``."""
    _, high = ENV.torque_bounds(params)
    warm = arm_rollout(lqr(gamma), params, key, n_steps)["torque"]
    u0 = jnp.arctanh(jnp.clip(warm / high, -0.999, 0.999))
    loss = lambda u: arm_cost(high * jnp.tanh(u), params, key, gamma)
    u, history = lbfgs_minimize(loss, u0, n_iter)
    torque = high * jnp.tanh(u)
    return torque, loss(u), history
