"""benchmarks/time_to_quality.py's row selection and ``--set`` overrides, without training."""

import types

import pytest


@pytest.fixture
def ttq(load_benchmark):
    return load_benchmark("time_to_quality")


def _args(learners=None, only=None, sets=None):
    return types.SimpleNamespace(learners=learners, only=only, set=sets)


@pytest.mark.parametrize("argv", [["--set", "td3.bogus=1"], ["--set", "nope.lr=1"], ["--set", "td3.policy_noise=abc"],
                                  ["--set", "td3.policy_noise=-1"], ["--set", "noequals"], ["--learners", "xyz"],
                                  ["--set", "pqn.stagger=maybe"], ["--first-seed", "-1"],
                                  ["--only", "apg", "--learners", "td3"], ["--yardsticks-from", "/no/such.json"],
                                  ["--sweep", "--set", "pqn.n_minibatches=8"], ["--sweep", "--learners", "pqn"]])
def test_bad_flags_exit_2_in_one_line(ttq, argv, capsys):
    try:
        status = ttq.main(argv)
    except SystemExit as exc:
        status = exc.code
    assert status == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error" in err[0]


def test_slugs_are_unique_and_pick_rows(ttq):
    slugs = [ttq.slug(label) for label in ttq.LEARNERS]
    assert len(set(slugs)) == len(slugs) and "ppo_continuous" in slugs and "dqn_fast" in slugs
    rows, over = ttq.select_rows(_args(learners="ppo_continuous,td3"))
    assert rows == ["TD3", "PPO continuous"] and over == {}


def test_set_types_and_scope(ttq):
    rows, over = ttq.select_rows(_args(only="ppo,td3", sets=["ppo.lr=1e-3", "ppo_continuous.hidden=32/32",
                                                             "td3.critic_layernorm=1", "td3.batch_size=128"]))
    assert over["PPO discrete"] == [{}, {"lr": 1e-3}]
    assert over["PPO continuous"] == [{"hidden": (32, 32)}, {"lr": 1e-3}]
    assert over["TD3"] == [{"critic_layernorm": True, "batch_size": 128}, {}]
    assert "DDPG" not in over  # a registry name reaches only its own rows
