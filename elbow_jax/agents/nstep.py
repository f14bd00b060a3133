"""The TD targets of :mod:`.td3`: the 1-step target and its smoothed target action, and n-step targets
(``TD3Config.n_step > 1``): each env's last n transitions in a window, and each transition's n-step row written
into the replay n − 1 env steps after it happened, when its n-step return is complete.

The n-step row of transition t (one env): m = the number of its episode's transitions from t on, at most n
(``m < n`` when the episode ends, terminated or truncated, at step ``t + m - 1``); the columns of
:func:`elbow_jax.agents.replay.layout` hold

- ``obs``, ``action``: those of step t;
- ``reward``: the return ``Σ_{k<m} γ^k r_{t+k}``;
- ``next_obs``, ``terminated``: those of step ``t + m - 1`` (its ``info["final_observation"]`` at a truncation);

and one more column, :func:`discount_column` ``= lay.width``: the bootstrap factor ``γ^m (1 - terminated)``.
The critics' target is ``reward + discount · min_i Q⁻_i(next_obs, a')`` (:func:`n_step_target`): a truncation
bootstraps through the final observation, as the 1-step target does, and a termination stops it. With ``n = 1``
the row would be the 1-step row and the factor ``γ (1 - terminated)``, but then :func:`init` and
:func:`make_store` give :mod:`.td3` the 1-step buffer and store of :mod:`.actor_critic` unchanged (no window,
no extra column), and :mod:`.td3` calls :func:`td_target`.

The window carries ``(n, n_envs, lay.width + 1)`` 1-step rows, oldest first, the extra column ``done``
(terminated or truncated). ``γ`` enters the stored return, so the rows are computed with the run's ``hparams``
(traced, vmappable); the last n − 1 transitions of a run are never written.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

import elbow_jax.agents.replay as replay
from elbow_jax.agents.actor_critic import Nets, Stored, make_store as make_store_1, scale_action


def td_target(reward, terminated, gamma, q_next):
    """``r + γ (1 - terminated) min_i Q⁻_i(s', a')``; ``q_next`` is ``(n_critics, batch)``.

    A truncation is not ``terminated``: it bootstraps from the stored ``final_observation``.
    """
    return reward + gamma * (1.0 - terminated) * jnp.min(q_next, axis=0)


def smoothed_target_action(a_next, noise, policy_noise, noise_clip):
    """Target policy smoothing in [-1, 1] units: ``clip(a' + clip(σ ε, -c, c), -1, 1)``."""
    return jnp.clip(a_next + jnp.clip(policy_noise * noise, -noise_clip, noise_clip), -1.0, 1.0)


def discount_column(lay: replay.Layout) -> int:
    """The column of an n-step row holding the bootstrap factor ``γ^m (1 - terminated)`` (and of a window row,
    its ``done`` flag)."""
    return lay.width


def init_window(n: int, n_envs: int, lay: replay.Layout):
    """An empty window: ``(n, n_envs, lay.width + 1)`` zeros (never written to the replay: see :func:`make_store`)."""
    return jnp.zeros((n, n_envs, lay.width + 1), jnp.float32)


def init(config, lay: replay.Layout, buffer):
    """``(buffer, window)`` of a fresh run: ``buffer`` (the 1-step one) and None when ``config.n_step == 1``, else an
    empty buffer of n-step rows (one more column) and :func:`init_window`."""
    if config.n_step == 1:
        return buffer, None
    return (jnp.zeros((config.buffer_size, lay.width + 1), jnp.float32),
            init_window(config.n_step, config.n_envs, lay))


def push(window, new_rows):
    """The window with its oldest step dropped and ``new_rows`` ``(n_envs, lay.width + 1)`` appended."""
    return jnp.concatenate([window[1:], new_rows[None]], 0)


def oldest_rows(window, lay: replay.Layout, gamma):
    """The n-step rows ``(n_envs, lay.width + 1)`` of the window's oldest transitions (module docstring)."""
    n = window.shape[0]
    done = window[:, :, discount_column(lay)]
    alive = jnp.concatenate([jnp.ones_like(done[:1]), jnp.cumprod(1.0 - done[:-1], 0)], 0)  # same episode as t
    is_last = alive * jnp.maximum(done, (jnp.arange(n) == n - 1)[:, None].astype(jnp.float32))
    last_k = jnp.argmax(is_last, 0)  # (n_envs,): m - 1
    last = jnp.take_along_axis(window, last_k[None, :, None], 0)[0]
    powers = gamma ** jnp.arange(n, dtype=jnp.float32)
    ret = jnp.sum(powers[:, None] * alive * window[:, :, lay.reward], 0)
    terminated = last[:, lay.terminated]
    discount = gamma ** (last_k + 1).astype(jnp.float32) * (1.0 - terminated)
    first = window[0]
    return jnp.concatenate([first[:, lay.obs], first[:, lay.action], ret[:, None], last[:, lay.next_obs],
                            terminated[:, None], discount[:, None]], -1)


def n_step_target(batch, lay: replay.Layout, q_next):
    """``reward + discount · min_i Q⁻_i(s', a')`` of n-step rows; ``q_next`` is ``(n_critics, batch)``."""
    return batch[:, lay.reward] + batch[:, discount_column(lay)] * jnp.min(q_next, axis=0)


def make_store(config, nets: Nets) -> Callable:
    """``store(obs, env_state, buffer, window, u, noise, global_step, env_params, gamma) -> (Stored, window)``:
    :func:`elbow_jax.agents.actor_critic.make_store`'s step with n-step rows (``n = config.n_step``); with
    ``n = 1`` that step itself (``window`` None and ``gamma`` unused).

    The step's 1-step rows enter the window; the n-step rows of step ``global_step - n + 1`` (when it is ≥ 0) go
    to the replay at that step's positions, so ``Stored.learn`` and the uniform warm-up actions count written
    rows (learning starts n − 1 steps later than with 1-step rows).
    """
    n, n_envs, size, lay = config.n_step, config.n_envs, config.buffer_size, nets.lay
    if n == 1:
        store_1 = make_store_1(config, nets)
        return lambda obs, env_state, buffer, window, u, noise, global_step, env_params, gamma: (
            store_1(obs, env_state, buffer, u, noise, global_step, env_params), None)

    def store(obs, env_state, buffer, window, u, noise, global_step, env_params, gamma):
        low, high = nets.env.torque_bounds(env_params)
        written = global_step - (n - 1)  # the step whose n-step rows complete now
        u = jnp.where(written * n_envs < config.learning_starts, 2.0 * noise.u_random - 1.0, u)
        action = scale_action(u, low, high)
        obs2, env_state, reward, terminated, truncated, info = jax.vmap(nets.env.step, in_axes=(0, 0, 0, None))(
            noise.step_keys, env_state, action, env_params)
        done = jnp.logical_or(terminated, truncated).astype(jnp.float32)
        rows = replay.rows(lay, obs, action, reward, info["final_observation"], terminated)
        window = push(window, jnp.concatenate([rows, done[:, None]], -1))
        idx = (jnp.maximum(written, 0) * n_envs + jnp.arange(n_envs)) % size
        buffer = buffer.at[idx].set(jnp.where(written >= 0, oldest_rows(window, lay, gamma), buffer[idx]))
        n_stored = jnp.maximum(written + 1, 0) * n_envs
        batches = replay.buffer_gather(buffer, noise.u_batch, jnp.minimum(n_stored, size))
        err2 = jnp.mean(jnp.sum(jnp.reshape(info["error"] ** 2, (n_envs, -1)), -1))
        return Stored(obs2, env_state, buffer, reward, batches, n_stored >= config.learning_starts, err2), window

    return store


__all__ = ["td_target", "smoothed_target_action", "discount_column", "init_window", "init", "push", "oldest_rows",
           "n_step_target", "make_store"]
