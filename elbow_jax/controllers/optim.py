"""A jittable L-BFGS minimiser (optax) shared by :mod:`sysid` and :mod:`trajopt`."""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import optax


def lbfgs_minimize(fun: Callable[[Any], jax.Array], x0: Any, n_iter: int = 200,
                   memory_size: int = 20) -> tuple[Any, jax.Array]:
    """Minimise the scalar ``fun`` over the pytree ``x0`` with ``n_iter`` (static) L-BFGS steps.

    Uses optax's L-BFGS with its zoom line search inside one ``lax.scan``; the
    iterate stops moving once the line search can no longer decrease ``fun``.
    Returns ``(x, history)`` with ``history[i]`` the value of ``fun`` before step i.
    """
    solver = optax.lbfgs(memory_size=memory_size)
    value_and_grad = optax.value_and_grad_from_state(fun)

    def body(carry, _):
        x, state = carry
        value, grad = value_and_grad(x, state=state)
        updates, new_state = solver.update(grad, state, x, value=value, grad=grad, value_fn=fun)
        new_x = optax.apply_updates(x, updates)
        ok = jnp.isfinite(optax.tree.get(new_state, "value"))
        x, state = jax.tree.map(lambda a, b: jnp.where(ok, a, b), (new_x, new_state), (x, state))
        return (x, state), value

    (x, _), history = jax.lax.scan(body, (x0, solver.init(x0)), None, length=n_iter)
    return x, history
