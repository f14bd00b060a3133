"""TD3's critic switches (issue 22, item 3; all off by default): ``critic_hidden`` (wider critics, the actor kept),
``critic_obs_scale`` (the critics' scaled observation), ``huber_delta`` (a Huber critic loss) and
``target_rule="mean_std"`` (an ensemble's mean-minus-std target, the actor on the critics' mean); their shapes,
values against NumPy, a run equal to the squared error's where the Huber loss is quadratic throughout, and bad
values rejected."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax.agents import actor_critic, get, td3
from elbow_jax.agents.networks import as_tree

CFG = td3.TD3Config(hidden=(8,), buffer_size=64, batch_size=16, n_episodes=3, steps_per_episode=20,
                    learning_starts=24, eval_every=1)


def _nets(cfg, key=0):
    state = jax.jit(td3.make_train(cfg)[1])(jax.random.PRNGKey(key), td3.make_hparams(cfg))
    return state.actor, state.critics


def _q(flat, cfg, x):
    net = actor_critic.make_critic(cfg)
    return np.asarray(net.apply(as_tree(flat, net, x.shape[-1]), jnp.asarray(x, jnp.float32)), np.float64)[:, 0]


def _batch(rng, n=6):
    obs, next_obs = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    torque, reward = rng.uniform(-5, 5, (n, 1)), rng.normal(size=n)
    terminated = np.array([0, 1] * (n // 2), np.float64)
    return (np.concatenate([obs, torque, reward[:, None], next_obs, terminated[:, None]], 1).astype(np.float32),
            next_obs, reward, terminated)


def test_critic_hidden_widens_the_critics_and_keeps_the_actor():
    wide = dataclasses.replace(CFG, critic_hidden=(32, 16))
    (a0, c0), (a1, c1) = _nets(CFG), _nets(wide)
    assert a1.shape == a0.shape  # (3 -> 8 -> 1)
    assert c0.shape == (2, 4 * 8 + 8 + 8 + 1)
    assert c1.shape == (2, 4 * 32 + 32 + 32 * 16 + 16 + 16 + 1)


def test_the_critics_see_the_scaled_observation():
    cfg = dataclasses.replace(CFG, critic_obs_scale=10.0)
    _, critics = _nets(cfg)
    nets = actor_critic.make_nets(cfg, td3.make_actor)
    rng = np.random.default_rng(1)
    obs, u = rng.normal(size=(5, 3)), rng.uniform(-1, 1, (5, 1))
    q = np.asarray(nets.q_all(critics, jnp.asarray(obs, jnp.float32), jnp.asarray(u, jnp.float32)))
    for i in range(2):
        np.testing.assert_allclose(q[i], _q(critics[i], cfg, np.concatenate([10 * obs, u], 1)), rtol=1e-5, atol=1e-6)
        assert not np.allclose(q[i], _q(critics[i], cfg, np.concatenate([obs, u], 1)), atol=1e-3)


def test_mean_std_target_is_the_ensembles_mean_minus_k_std():
    cfg = dataclasses.replace(CFG, n_critics=4, target_rule="mean_std", ensemble_k=0.5)
    actor, critics = _nets(cfg)
    hp = td3.make_hparams(cfg, gamma=0.9, policy_noise=0.0)
    batch, next_obs, reward, terminated = _batch(np.random.default_rng(2))
    y = np.asarray(td3.make_target(cfg)(actor, critics, jnp.asarray(batch), jnp.zeros((6, 1)), hp), np.float64)
    a_net = td3.make_actor(cfg, 1)
    u = np.tanh(np.asarray(a_net.apply(as_tree(actor, a_net, 3), jnp.asarray(next_obs, jnp.float32)))[:, :1])
    q = np.stack([_q(c, cfg, np.concatenate([next_obs, u], 1)) for c in np.asarray(critics)])
    expected = reward + 0.9 * (1 - terminated) * (q.mean(0) - 0.5 * q.std(0))
    np.testing.assert_allclose(y, expected, rtol=1e-5, atol=1e-5)
    assert np.all(np.abs(expected - (reward + 0.9 * (1 - terminated) * q.min(0)))[terminated == 0] > 1e-4)


def test_a_huber_loss_quadratic_throughout_is_the_squared_errors_run_and_a_small_delta_changes_it():
    hp = td3.make_hparams(CFG, dt=0.05)
    runs = {}
    for delta in (0.0, 1e9, 1e-3):
        cfg = dataclasses.replace(CFG, huber_delta=delta)
        state, hist = jax.jit(td3.make_train(cfg)[0])(jax.random.PRNGKey(0), hp)
        runs[delta] = np.asarray(state.critics), np.asarray(hist["critic_loss"])
    np.testing.assert_array_equal(runs[1e9][0], runs[0.0][0])
    np.testing.assert_array_equal(runs[1e9][1], runs[0.0][1])
    assert not np.allclose(runs[1e-3][0], runs[0.0][0])
    assert np.nanmax(runs[1e-3][1]) < np.nanmax(runs[0.0][1])  # linear beyond δ: a smaller loss


@pytest.mark.parametrize("field, value", [("target_rule", "max"), ("critic_obs_scale", 0.0), ("huber_delta", -1.0),
                                          ("ensemble_k", -0.5), ("critic_hidden", (0,)), ("n_critics", 3)])
def test_bad_switch_values_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        td3.TD3Config(**{field: value}).validate()


def test_an_ensemble_takes_up_to_max_critics_and_ddpg_stays_one_critic():
    td3.TD3Config(n_critics=td3.MAX_CRITICS, target_rule="mean_std").validate()
    with pytest.raises(ValueError, match="n_critics"):
        td3.TD3Config(n_critics=td3.MAX_CRITICS + 1, target_rule="mean_std").validate()
    assert get("ddpg").config(critic_hidden=(128, 128)).n_critics == 1
