"""The NumPy side of ``benchmarks/env_throughput.py``: :class:`NumpyElbow` (the same elbow MDP, vectorized over
envs in NumPy, RK4 and auto-reset), its check against the vmapped JAX env, and its timing. Imported by that
script."""

from __future__ import annotations

import time

import numpy as np


class NumpyElbow:
    """The elbow MDP on NumPy arrays, one row per env: RK4, reward, obs, truncation and reset."""

    def __init__(self, n_envs: int, seed: int = 0, dtype=None):
        import numpy as np

        from elbow_jax.env import EnvParams

        self.np, p = np, EnvParams()
        self.dtype = np.float32 if dtype is None else dtype
        f = self.dtype
        self.inertia, self.damping = f(p.physics.inertia), f(p.physics.damping)
        self.mgl = f(p.physics.mass * p.physics.gravity * p.physics.length)
        self.dt, self.torque_max, self.n_actions = f(p.dt), f(p.torque_max), int(p.n_actions)
        self.alpha, self.beta, self.horizon = f(p.alpha), f(p.beta), int(p.max_steps_in_episode)
        self.theta_d = f(p.reference.theta)
        self.low = np.array([p.theta0_low, p.theta_dot0_low], dtype=f)
        self.high = np.array([p.theta0_high, p.theta_dot0_high], dtype=f)
        self.rng = np.random.default_rng(seed)
        self.theta = np.zeros(n_envs, f)
        self.theta_dot = np.zeros(n_envs, f)
        self.time = np.zeros(n_envs, np.int32)
        self.n = n_envs

    def _acc(self, theta, theta_dot, tau):
        return (tau - self.damping * theta_dot - self.mgl * self.np.sin(theta)) / self.inertia

    def step(self, actions):
        """One auto-resetting step; returns (obs (n, 3), reward, truncated)."""
        np, dt = self.np, self.dt
        tau = self.torque_max * (actions.astype(self.dtype) * self.dtype(2.0 / (self.n_actions - 1)) - 1)
        th, om = self.theta, self.theta_dot
        a1 = self._acc(th, om, tau)
        om2 = om + (0.5 * dt) * a1
        a2 = self._acc(th + (0.5 * dt) * om, om2, tau)
        om3 = om + (0.5 * dt) * a2
        a3 = self._acc(th + (0.5 * dt) * om2, om3, tau)
        om4 = om + dt * a3
        a4 = self._acc(th + dt * om3, om4, tau)
        self.theta = th + (dt / 6) * (om + 2 * om2 + 2 * om3 + om4)
        self.theta_dot = om + (dt / 6) * (a1 + 2 * a2 + 2 * a3 + a4)
        self.time += 1
        e = self.theta - self.theta_d
        reward = -self.alpha * e * e - self.beta * tau * tau
        obs = np.stack([self.theta, self.theta_dot, e], axis=1)
        truncated = self.time >= self.horizon
        done = np.flatnonzero(truncated)
        if done.size:  # NumPy resets only the finished envs; vmap must compute every reset
            x0 = self.low + self.rng.random((done.size, 2), dtype=self.dtype) * (self.high - self.low)
            self.theta[done], self.theta_dot[done], self.time[done] = x0[:, 0], x0[:, 1], 0
            obs[done] = np.stack([x0[:, 0], x0[:, 1], x0[:, 0] - self.theta_d], axis=1)
        return obs, reward, truncated

    def random_actions(self):
        """One uniform action index per env."""
        return self.rng.integers(0, self.n_actions, self.n, dtype=self.np.int32)



def check_numpy_matches_jax(n_envs: int = 64, n_steps: int = 310) -> float:
    """Max |obs difference| between NumpyElbow and the vmapped ElbowEnv over an episode boundary."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from elbow_jax.env import ElbowEnv

    env, ref = ElbowEnv(), NumpyElbow(n_envs, seed=1)
    params = env.default_params
    actions = np.random.default_rng(2).integers(0, 11, (n_steps, n_envs))
    _, states = jax.vmap(env.reset, (0, None))(jax.random.split(jax.random.key(0), n_envs), params)

    def body(states, a):
        out = jax.vmap(env.step, (None, 0, 0, None))(jax.random.key(0), states, a, params)
        return out[1], out[0]

    _, obs_jax = jax.jit(lambda s, a: jax.lax.scan(body, s, a))(states, jnp.asarray(actions))
    obs_np = np.stack([ref.step(actions[t])[0] for t in range(n_steps)])
    return float(np.abs(np.asarray(obs_jax) - obs_np).max())



def time_numpy(n_envs: int, n_steps: int, repeats: int):
    """Best wall and CPU seconds of ``repeats`` runs of ``n_steps`` NumPy steps (actions drawn inside)."""
    sim = NumpyElbow(n_envs)
    acc = 0.0
    for _ in range(3):
        acc += float(sim.step(sim.random_actions())[1][0])
    walls, cpus = [], []
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        for _ in range(n_steps):
            obs, reward, _ = sim.step(sim.random_actions())
            acc += float(reward[0])
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    return min(walls), min(cpus)
