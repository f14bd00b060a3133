"""The elbow's action mapping: torque levels over ``[-torque_max, torque_max]`` and the continuous torque.

Pure functions of an action and the :class:`~elbow_jax.env.elbow.EnvParams` (its ``n_actions`` traced, its
``max_actions`` static); :class:`~elbow_jax.env.elbow.ElbowEnv` applies them in its action mode, scaled by a
residual's ``residual_scale``.
"""

from __future__ import annotations

import jax.numpy as jnp


def action_to_torque(action, params):
    """Torque in N·m of action index ``action``; indices are clipped to the valid levels."""
    n = jnp.asarray(params.n_actions)
    a = jnp.clip(action, 0, n - 1)
    return params.torque_max * (2.0 * a / (n - 1) - 1.0)


def valid_action_mask(params):
    """Boolean mask of shape ``(max_actions,)``: True for indices below ``n_actions``."""
    return jnp.arange(params.max_actions) < params.n_actions


def torque_levels(params):
    """All ``max_actions`` torque levels in N·m (entries at invalid indices repeat the top level)."""
    return action_to_torque(jnp.arange(params.max_actions), params)


def continuous_torque(action, params):
    """Torque in N·m of a continuous action (shape ``()`` or ``(1,)``, N·m).

    Out-of-range values are clipped to ±torque_max; NaN maps to 0 N·m (a safe
    zero, never a NaN state).
    """
    a = jnp.reshape(jnp.asarray(action, jnp.result_type(float)), ())
    return jnp.where(jnp.isnan(a), 0.0, jnp.clip(a, -params.torque_max, params.torque_max))
