"""agents.common.stagger: the warm-up without the auto-reset gives the same bits as with it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import elbow_jax.agents.common as common
from elbow_jax.cli.task_flags import env_options_from_flags

N_ENVS, HORIZON = 4, 12


def _stagger_both(env, params, action, monkeypatch):
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(jax.random.PRNGKey(1), N_ENVS), params)
    run = lambda: jax.jit(lambda o, s: common.stagger(env, o, s, params, action, jax.random.PRNGKey(2), HORIZON))(
        obs, state)
    lean = run()
    monkeypatch.setattr(common, "NEVER_TERMINATE", set())  # force env.step, the auto-reset one
    full = run()
    return lean, full


def _assert_same(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


REHAB_REALISM = {"task": "mixed", "patients": "0.3", "obs": "rates", "integral": "0.02:0.05", "noise_theta": 0.002,
                 "noise_theta_dot": 0.05, "lag": 0.043}


@pytest.mark.parametrize("flags", [{}, pytest.param(REHAB_REALISM, marks=pytest.mark.slow)])
def test_elbow_warm_up_is_bit_identical_without_the_reset(flags, monkeypatch):
    env_kw, changes = env_options_from_flags(**flags)
    env = common.make_env("elbow", True, 11, tuple(sorted(env_kw.items())))
    params = common.env_params("elbow", 11, HORIZON, {}).replace(**changes)
    assert common.warm_up_step(env) == env.step_env
    lean, full = _stagger_both(env, params, jnp.full((N_ENVS, 1), 0.5), monkeypatch)
    _assert_same(lean, full)
    np.testing.assert_array_equal(np.asarray(lean[1].time), [0, 3, 6, 9])


def test_a_subclass_or_a_terminating_env_keeps_the_auto_reset():
    from elbow_jax.env import ElbowEnv

    class Mine(ElbowEnv):
        pass

    env = Mine(11, continuous=True)
    assert common.warm_up_step(env) != env.step_env
