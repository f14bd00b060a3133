"""The machine's side of ``benchmarks/sweep_speed.py``: the float32 matrix product's GFLOP/s (64³ and 512³, timed
here by :func:`timeit`) and the XLA cost analysis of one DQN update. Also used by ``train_speed.py``."""

from __future__ import annotations

import time


def timeit(fn, *xs, min_s: float = 0.5) -> float:
    import jax

    jax.block_until_ready(fn(*xs))
    n, t = 1, 0.0
    while True:
        t0 = time.perf_counter()
        for _ in range(n):
            out = fn(*xs)
        jax.block_until_ready(out)
        t = time.perf_counter() - t0
        if t >= min_s:
            return t / n
        n *= 4



def worker_machine(args) -> dict:
    """Matrix-multiply rates and the FLOPs of one training update (XLA cost analysis)."""
    import jax
    import jax.numpy as jnp
    import optax

    from elbow_jax.agents import dqn

    out = {"kind": "machine", "device": str(jax.devices()[0]), "matmul": {}}
    for n in (64, 512):
        a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
        b = jax.random.normal(jax.random.PRNGKey(1), (n, n), jnp.float32)
        f = jax.jit(lambda x, y: x @ y)
        out["matmul"][str(n)] = 2 * n**3 / timeit(f, a, b) / 1e9

    cfg = dqn.DQNConfig(max_actions=int(args.max_actions))
    net, tx = dqn.make_network(cfg), dqn.make_optimizer()
    params = net.init(jax.random.PRNGKey(0), jnp.zeros((3,)))
    opt_state = tx.init(params)
    batch = cfg.batch_size

    def update(params, target, opt_state, obs, action, reward, next_obs):
        def loss_fn(p):
            q = jnp.take_along_axis(net.apply(p, obs), action[:, None], -1)[:, 0]
            q_next = net.apply(target, next_obs)
            y = dqn.td_target(reward, jnp.zeros_like(reward), 0.99, q_next, q_next, cfg.max_actions, False)
            return jnp.mean((q - jax.lax.stop_gradient(y)) ** 2)

        loss, grads = jax.value_and_grad(loss_fn)(params)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    obs = jnp.zeros((batch, 3))
    lowered = jax.jit(update).lower(params, params, opt_state, obs, jnp.zeros((batch,), jnp.int32),
                                    jnp.zeros((batch,)), obs)
    cost = lowered.compile().cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    out["update_flops_xla"] = float(cost.get("flops", float("nan")))
    act = jax.jit(lambda p, o: jnp.argmax(net.apply(p, o), -1)).lower(params, jnp.zeros((1, 3))).compile()
    cost = act.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    out["act_flops_xla"] = float(cost.get("flops", float("nan")))
    return out
