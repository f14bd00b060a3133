"""PPO's head-dependent defaults (issue 22, item 3): the continuous head gets 8 epochs x 8 minibatches and entropy
3e-3 from every entry point (the API, the registry, sweep.py, tune.py, train.py's config flags), a given value wins,
and the discrete head's program is unchanged (its config fingerprint equals the one recorded before the change)."""

import dataclasses
import hashlib

import jax
import numpy as np
import pytest

from elbow_jax import agents, io
from elbow_jax.agents import ppo

# io.config_record(...)["fingerprint"] of make_hparams(config) at seed 0, recorded with the code before the head
# defaults (n_epochs = n_minibatches = 4 fields, CONTINUOUS_CONFIG / CONTINUOUS_HPARAMS a preset): the discrete
# defaults, and the continuous preset that PPOConfig(discrete=False) now is. JSON of the resolved values, so
# machine-independent; equal fingerprints are equal (config, hparams), hence the same traced program.
DISCRETE_DEFAULT_FP = "6603554cf17aaab8"
CONTINUOUS_PRESET_FP = "c8ba3f40fed4ba35"
TINY = dict(n_envs=8, rollout_steps=8, n_episodes=2, steps_per_episode=20, eval_every=2)


def _fingerprint(config, hp) -> str:
    return io.config_record(config, hp, 0, learner="ppo")["fingerprint"]


def _digest(tree) -> str:
    h = hashlib.sha256()
    for leaf in jax.tree.leaves(tree):
        a = np.asarray(leaf)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def test_each_head_resolves_its_updates_and_a_given_count_wins():
    d, c = ppo.PPOConfig(), ppo.PPOConfig(discrete=False)
    assert (d.n_epochs, d.n_minibatches) == ppo.HEAD_UPDATES[True] == (4, 4)
    assert (c.n_epochs, c.n_minibatches) == ppo.HEAD_UPDATES[False] == (8, 8)
    assert d == ppo.PPOConfig(n_epochs=4, n_minibatches=4) and hash(d) == hash(ppo.PPOConfig(n_epochs=4,
                                                                                             n_minibatches=4))
    given = ppo.PPOConfig(discrete=False, n_epochs=4, n_minibatches=2)
    assert (given.n_epochs, given.n_minibatches) == (4, 2)
    assert ppo.PPOConfig(discrete=False, n_epochs=3).n_minibatches == 8  # each field resolves on its own
    assert dataclasses.replace(c, discrete=True).n_epochs == 8  # replace keeps resolved counts (documented)
    assert dataclasses.replace(c, discrete=True, n_epochs=0, n_minibatches=0).n_epochs == 4
    assert "n_epochs=8" in repr(c) and io.config_to_dict(c)["n_minibatches"] == 8


def test_the_defaults_fingerprint_as_before_and_as_the_preset():
    d = ppo.PPOConfig()
    assert _fingerprint(d, ppo.make_hparams(d)) == DISCRETE_DEFAULT_FP
    c = ppo.PPOConfig(discrete=False)
    hc = ppo.make_hparams(c)
    assert float(hc.ent_coef) == ppo.CONTINUOUS_ENT_COEF == 3e-3
    assert _fingerprint(c, hc) == CONTINUOUS_PRESET_FP
    assert ppo.hparam_defaults(d) == {} and ppo.hparam_defaults(c) == {"ent_coef": 3e-3}
    # an explicit value still wins, and changes the fingerprint
    assert float(ppo.make_hparams(c, ent_coef=1e-3).ent_coef) == 1e-3
    assert _fingerprint(c, ppo.make_hparams(c, ent_coef=1e-3)) != CONTINUOUS_PRESET_FP


def test_registry_sweep_and_tune_paths_get_the_head_defaults():
    from elbow_jax.cli.sweep import flags as sweep_flags
    from elbow_jax.cli.sweep.grid import default_settings

    learner = agents.get("ppo")
    cfg = learner.config(discrete=False)
    assert (cfg.n_epochs, cfg.n_minibatches) == (8, 8)
    assert float(learner.make_hparams(cfg).ent_coef) == 3e-3
    for argv in (["--agent", "ppo", "--discrete", "0"], ["--agent", "ppo", "--discrete", "0", "--seeds", "5"]):
        spec = sweep_flags.spec_from_args(sweep_flags.build_parser("ppo").parse_args(argv), "ppo")
        assert (spec.config.discrete, spec.config.n_epochs, spec.config.n_minibatches) == (False, 8, 8)
        assert default_settings("ppo", spec.config)["ent_coef"] == 3e-3
    spec = sweep_flags.spec_from_args(sweep_flags.build_parser("ppo").parse_args(
        ["--agent", "ppo", "--discrete", "0", "--n-epochs", "4", "--ent-coef", "0.001"]), "ppo")
    assert (spec.config.n_epochs, spec.config.n_minibatches) == (4, 8)
    assert spec.grid["ent_coef"] == (0.001,)
    disc = sweep_flags.spec_from_args(sweep_flags.build_parser("ppo").parse_args(["--agent", "ppo"]), "ppo")
    assert disc.config == ppo.PPOConfig() and default_settings("ppo", disc.config)["ent_coef"] == 0.03


def test_train_py_flags_resolve_the_head_updates():
    from elbow_jax.cli import train

    parser = train.build_parser()
    for argv, want in ((["--agent", "ppo", "--no-discrete"], (8, 8)), (["--agent", "ppo"], (4, 4)),
                       (["--agent", "ppo", "--no-discrete", "--n-epochs", "4", "--n-minibatches", "4"], (4, 4))):
        got = train.resolve(parser.parse_args([*argv, "--out", "/nonexistent/ppo-defaults-test"]), parser)["config"]
        assert (got.n_epochs, got.n_minibatches) == want, argv


def test_train_py_gives_the_continuous_head_its_entropy_and_an_explicit_value_wins():
    from elbow_jax.cli import train

    parser = train.build_parser()
    for argv, want in ((["--agent", "ppo", "--no-discrete"], 3e-3), (["--agent", "ppo"], 0.03),
                       (["--agent", "ppo", "--no-discrete", "--ent-coef", "0.03"], 0.03)):
        got = train.resolve(parser.parse_args([*argv, "--out", "/nonexistent/ppo-defaults-test"]), parser)["hparams"]
        assert float(got.ent_coef) == pytest.approx(want), argv


@pytest.mark.slow
def test_a_tiny_discrete_run_is_bit_identical_to_the_explicit_former_defaults():
    """The default config and the former explicit 4 x 4 are one program: same final state and history bits."""
    default = ppo.PPOConfig(**TINY)
    former = ppo.PPOConfig(n_epochs=4, n_minibatches=4, **TINY)
    runs = []
    for cfg, hp in ((default, ppo.make_hparams(default)), (former, ppo.make_hparams(former, ent_coef=0.03))):
        train, _, _ = ppo.make_train(cfg)
        runs.append(_digest(jax.jit(train)(jax.random.PRNGKey(0), hp)))
    assert runs[0] == runs[1]
