"""Exploration schedules, per (0-based) episode, pure and vmappable over their rates."""

from __future__ import annotations

import jax.numpy as jnp


def exponential(start, decay, floor, episode):
    """``max(floor, start · decay**episode)``: the DQN's ε, or a decaying noise scale."""
    return jnp.maximum(floor, start * decay ** episode)


def linear(start, end, n_episodes, episode):
    """From ``start`` at episode 0 to ``end`` at ``n_episodes`` and after."""
    frac = jnp.clip(episode / jnp.maximum(n_episodes, 1), 0.0, 1.0)
    return start + frac * (end - start)
