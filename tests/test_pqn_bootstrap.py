"""pqn.bootstrap_max (the Q(λ) bootstrap on one 2-D batch of rows) and hlo_fusions.py's --runs/--max-actions flags."""

import jax
import jax.numpy as jnp
import numpy as np

import elbow_jax.agents.networks as networks
from elbow_jax.agents import pqn


def test_bootstrap_max_is_the_masked_max_of_each_row_under_the_sweeps_vmap():
    config = pqn.PQNConfig(max_actions=5, hidden=(8, 8))
    net = pqn.make_network(config)
    q_apply = networks.flat_apply(net, 3)
    params = jax.jit(jax.vmap(lambda k: networks.init_flat(net, k, 3)))(jax.random.split(jax.random.PRNGKey(0), 2))
    final_obs = jax.random.normal(jax.random.PRNGKey(1), (2, 4, 6, 3))  # (runs, T, n_envs, obs)
    n_valid = jnp.array([3, 5])
    got = jax.jit(jax.vmap(lambda p, o, n: pqn.bootstrap_max(q_apply, p, o, n)))(params, final_obs, n_valid)
    assert got.shape == (2, 4, 6)
    one = jax.jit(q_apply)  # row by row, as the reference, but one program: eagerly each op compiles apart
    for run in range(2):
        q = np.stack([np.asarray(one(params[run], row[None]))[0] for row in final_obs[run].reshape(-1, 3)])
        want = q[:, :int(n_valid[run])].max(-1).reshape(4, 6)
        np.testing.assert_allclose(np.asarray(got[run]), want, rtol=1e-6, atol=1e-7)
    # the mask matters on these inputs: run 0's two invalid levels hold the max of some rows
    full = np.asarray(jax.jit(jax.vmap(lambda o: jnp.max(q_apply(params[0], o), -1)))(final_obs[0]))
    assert np.any(full > np.asarray(got[0]) + 1e-6)


def test_hlo_fusions_rejects_bad_runs_and_a_continuous_max_actions(load_benchmark, capsys):
    hlo = load_benchmark("hlo_fusions")
    assert hlo.main(["--agent", "pqn", "--runs", "-1"]) == 2
    assert hlo.main(["--agent", "td3", "--max-actions", "5"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith("error: ") for line in err)
