"""The small networks every learner shares: an MLP (optionally LayerNorm) and flat-parameter helpers.

Learners keep their parameters as flat float32 vectors in the scan carry (one
leaf per network keeps XLA:CPU's carry handling cheap); :func:`unraveler`
gives the flax pytree back.
"""

from __future__ import annotations

from typing import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

ACTIVATIONS = {"relu": nn.relu, "tanh": nn.tanh}


class MLP(nn.Module):
    """``hidden`` Dense layers with ``activation`` (LayerNorm before it when ``layernorm``), then a Dense head.

    The parameter tree is ``{"Dense_0", ..., "Dense_k"}`` (plus ``LayerNorm_i``):
    the layout :mod:`elbow_jax.deploy.export` reads.
    """

    hidden: Sequence[int]
    n_outputs: int
    activation: str = "relu"
    layernorm: bool = False
    head_scale: float = 1.0  # scales the head's initial weights (small for policy heads)

    @nn.compact
    def __call__(self, x):
        act = ACTIVATIONS[self.activation]
        for width in self.hidden:
            x = nn.Dense(width)(x)
            if self.layernorm:
                x = nn.LayerNorm()(x)
            x = act(x)
        init = nn.initializers.variance_scaling(self.head_scale ** 2, "fan_avg", "uniform")
        return nn.Dense(self.n_outputs, kernel_init=init if self.head_scale != 1.0 else nn.linear.default_kernel_init)(x)


def unraveler(net: nn.Module, in_dim: int) -> Callable:
    """``flat -> flax params`` for ``net`` on inputs of width ``in_dim`` (shapes only, no compute)."""
    shapes = jax.eval_shape(net.init, jax.random.PRNGKey(0), jnp.zeros((in_dim,)))
    zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
    return ravel_pytree(zeros)[1]


def init_flat(net: nn.Module, key, in_dim: int):
    """Fresh parameters of ``net`` as one flat vector."""
    return ravel_pytree(net.init(key, jnp.zeros((in_dim,))))[0]


def flat_apply(net: nn.Module, in_dim: int) -> Callable:
    """``apply(flat_params, x)`` for ``net``: flax params rebuilt from the flat vector (free under jit)."""
    unravel = unraveler(net, in_dim)
    return lambda flat, x: net.apply(unravel(flat), x)


def as_tree(params, net: nn.Module, in_dim: int):
    """The flax pytree of ``params`` (a flat vector or already a pytree)."""
    if getattr(params, "ndim", None) == 1:
        return unraveler(net, in_dim)(params)
    return params
