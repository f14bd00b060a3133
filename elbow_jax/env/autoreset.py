"""The gymnax 1.x ``step`` with auto-reset, shared by the muscle-driven envs
(:mod:`~elbow_jax.env.human_exo`, :mod:`~elbow_jax.env.muscle_pose`)."""

from __future__ import annotations

import jax


def auto_reset_step(env, key, state, action, params):
    """``(obs, state, reward, terminated, truncated, info)`` of ``env.step_env(key, state, action, params)``.

    Where the episode ended (``terminated`` or ``env.is_truncated`` of the new state), ``obs`` and ``state`` are
    those of ``env.reset_env(key, params)`` (computed every step and selected, so the step stays one traced
    program) and ``info["final_observation"]`` holds the ended episode's last observation; ``info`` also gains
    ``terminated`` and ``truncated``. The same ``key`` reaches the step and the reset, as each env's docstring says.
    """
    obs_st, state_st, reward, terminated, info = env.step_env(key, state, action, params)
    truncated = env.is_truncated(state_st, params)
    done = terminated | truncated
    obs_re, state_re = env.reset_env(key, params)
    state = jax.tree.map(lambda r, s: jax.lax.select(done, r, s), state_re, state_st)
    obs = jax.lax.select(done, obs_re, obs_st)
    info = {**info, "terminated": terminated, "truncated": truncated, "final_observation": obs_st}
    return obs, state, reward, terminated, truncated, info
