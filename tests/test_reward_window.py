"""The learners' objective levers: the reward window (``reward_window_s``, ``early_weight``; weights on a
hand-made clock, the window cost by hand, the defaults' identity to the plain cost) and pid_mlp's ``gain_lr_scale``;
validation and bad flags."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax.agents import apg, objective

CFG = apg.APGConfig(hidden=(4,), n_envs=2)
ENV, HP = apg.make_env(CFG), apg.make_hparams(CFG)


def test_reward_weight_on_a_hand_made_clock():
    """At dt 0.02 s and a 0.1 s window the states reached at 0.02..0.08 s (counters 0-3) weigh ``early_weight``,
    from 0.1 s (counter 4) on 1; a 0 s window weighs every step exactly 1."""
    time = jnp.arange(8)
    np.testing.assert_array_equal(np.asarray(objective.reward_weight(time, 0.02, 0.1, 0.25)),
                                  [0.25] * 4 + [1.0] * 4)
    np.testing.assert_array_equal(np.asarray(objective.reward_weight(time, 0.02, 0.0, 0.25)), np.ones(8))


@pytest.fixture(scope="module")
def window():
    obs, state = jax.vmap(ENV.reset, in_axes=(0, None))(jax.random.split(jax.random.PRNGKey(0), 2), HP.env)
    state = state.replace(time=jnp.array([0, 2], jnp.int32))  # env 1 two steps further into its episode
    keys = jax.random.split(jax.random.PRNGKey(1), (4, 2))
    prev = jnp.zeros((2, 1))
    run = lambda *extra: objective.rate_window_cost(ENV, lambda o: jnp.full((2, 1), 0.5), obs, state, prev, keys, HP.env,
                                              1.0, 1e-3, *extra)
    return run


def test_window_cost_by_hand(window):
    """Window 0.08 s, early weight 0.1: env 0 reaches 0.02..0.08 s (weights 0.1, 0.1, 0.1, 1), env 1 0.06..0.12 s
    (0.1, 1, 1, 1); the cost is mean(rate - w·reward), the returned rewards unweighted."""
    cost, (_, _, _, reward, _, rate) = window(0.08, 0.1)
    w = np.array([[0.1, 0.1], [0.1, 1.0], [0.1, 1.0], [1.0, 1.0]])
    np.testing.assert_allclose(float(cost), float(np.mean(np.asarray(rate) - w * np.asarray(reward))), rtol=1e-6)
    plain, (_, _, _, reward0, _, _) = window()
    np.testing.assert_array_equal(np.asarray(reward), np.asarray(reward0))
    assert float(cost) < float(plain)  # the early steps' costs are down-weighted


def test_defaults_are_the_plain_cost(window):
    """``reward_window_s = 0`` (any early weight) and the defaults give the plain cost bit for bit."""
    plain = float(window()[0])
    assert float(window(0.0, 1.0)[0]) == plain and float(window(0.0, 0.0)[0]) == plain
    assert HP.reward_window_s == 0.0 and HP.early_weight == 1.0


def test_validation_names_the_field():
    with pytest.raises(ValueError, match="early_weight"):
        apg.make_hparams(CFG, early_weight=-0.5)
    with pytest.raises(ValueError, match="reward_window_s"):
        apg.make_hparams(CFG, reward_window_s=-1.0)


@pytest.mark.parametrize("argv, needle", [(["--early-weight", "-1"], "early_weight"),
                                          (["--reward-window-s", "x"], "--reward-window-s"),
                                          (["--gain-lr-scale", "0"], "gain_lr_scale")])
def test_bad_flags_exit_2_with_one_line(argv, needle, tmp_path, capsys):
    from elbow_jax.cli import train as train_cli

    out = tmp_path / "run"
    status = train_cli.main(["--agent", "pid_mlp", *argv, "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1 and needle in err[0], err
    assert not out.exists()


def test_gain_lr_scale_scales_the_log_gains_steps_only():
    """pid_mlp's ``gain_lr_scale``: Adam's steps on the log-gains are ``gain_lr_scale`` times those of scale 1, the
    residual's unchanged; scale 1 is APG's own optimizer; 0 is rejected naming the field."""
    from elbow_jax.agents import hybrid

    cfg = hybrid.HybridConfig(hidden=(4,), n_envs=2)
    k, n = hybrid.n_gains(cfg), 12 + hybrid.n_gains(cfg)
    grads = jax.random.normal(jax.random.PRNGKey(0), (n,))
    steps = {}
    for scale in (1.0, 10.0):
        tx = hybrid.make_optimizer(hybrid.HybridConfig(hidden=(4,), n_envs=2, gain_lr_scale=scale), n)
        steps[scale] = np.asarray(tx.update(grads, tx.init(jnp.zeros(n)), jnp.zeros(n))[0])
    np.testing.assert_allclose(steps[10.0][:k], 10.0 * steps[1.0][:k], rtol=1e-6)
    np.testing.assert_array_equal(steps[10.0][k:], steps[1.0][k:])
    assert type(hybrid.make_optimizer(cfg, n)) is type(apg.make_optimizer())
    with pytest.raises(ValueError, match="gain_lr_scale"):
        hybrid.HybridConfig(gain_lr_scale=0.0).validate()


@pytest.mark.parametrize("argv", [["--early-weight", "-1"], ["--reward-window-s", "-2"], ["--gain-lr-scale", "0"]])
def test_exo_benchmark_bad_lever_flags_exit_2(argv, capsys, load_benchmark):
    exo = load_benchmark("exo")
    with pytest.raises(SystemExit) as stop:
        exo.parse_args(argv)
    assert stop.value.code == 2 and capsys.readouterr().err.startswith("exo.py: error:")
    assert exo.parse_args([]).early_weight == exo.WINDOW["early_weight"]
