"""The in-scan best pick's optional high-frequency term (agents.evaluation.family_batch's ``hf``, pid_mlp's
``pick_hf_hz`` / ``pick_hf_weight``): the share of power against the suites' own, the term per family, off by
default (bit for bit), refused on a fixed task, and exo.py's bad flags."""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax.agents import evaluation, hybrid, pick_terms
from elbow_jax.cli import task_flags
from elbow_jax.env.evaluate import power_fraction_above
from elbow_jax.evaluation import rehab

DT, HZ, N_STEPS = 0.02, 5.0, 20
TINY = dict(hidden=(6,), n_envs=4, unroll_steps=10, n_episodes=4, steps_per_episode=N_STEPS, eval_every=2,
            eval_episodes=2, env_options=(("integral_band_rad", 0.1), ("integral_max_rad_s", 0.05), ("obs", "rates")))


def test_share_of_power_is_the_suites():
    """The one measure (env.evaluate, used by the suite and the pick) against a NumPy rfft written out."""
    t = np.arange(300) * DT
    rng = np.random.default_rng(0)
    for tau in (np.sin(2 * np.pi * t) + 0.1 * np.sin(2 * np.pi * 8 * t), rng.normal(size=300)):
        x = tau.astype(np.float32) - np.mean(tau.astype(np.float32))
        spectrum = np.abs(np.fft.rfft(x)) ** 2
        expected = spectrum[np.fft.rfftfreq(300, DT) > HZ].sum() / spectrum.sum()
        ours = float(power_fraction_above(jnp.asarray(tau, jnp.float32), DT, HZ))
        assert ours == pytest.approx(expected, rel=1e-5)
    assert float(power_fraction_above(jnp.asarray(np.full(300, 1.5), jnp.float32), DT, HZ)) == 0.0
    assert rehab.power_fraction_above is power_fraction_above  # the suite scores the same function


def _mixed_hparams(config):
    return hybrid.make_hparams(config, **task_flags.env_options_from_flags(task="mixed")[1])


@pytest.mark.slow  # two compiles of a tiny five-family batch
def test_the_term_per_family_and_its_default():
    config = hybrid.HybridConfig(**TINY).validate()
    env, hp = hybrid.make_env(config), _mixed_hparams(config)
    act = lambda o: jnp.clip(-30.0 * o[..., 2:3] - 3.0 * o[..., 1:2], -5.0, 5.0)  # a stiff PD on e and θ̇: chatters
    plain = jax.jit(lambda: evaluation.family_batch(env, act, hp.env, N_STEPS, 2))()
    priced = jax.jit(lambda w, ref: evaluation.family_batch(env, act, hp.env, N_STEPS, 2, hf=(HZ, w, ref)))
    loose = jnp.full((2, 5), 10.0)  # a reference far worse than anything: no shortfall
    zero, one, two = (priced(jnp.float32(w), loose) for w in (0.0, 1.0, 2.0))  # one program
    for a, b in zip(plain, zero):  # weight 0: every output as without the term
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    d1, d2 = np.asarray(one[3] - plain[3]), np.asarray(two[3] - plain[3])
    weighted = np.asarray(plain[3]) != 0
    assert np.all(d1[weighted] > 0) and np.all(np.isfinite(d1))  # minus the log of a share < 1
    np.testing.assert_allclose(d2, 2 * d1, rtol=1e-5)
    assert float(two[2]) > float(one[2]) > float(plain[2])
    own = jnp.stack([-plain[3], plain[3] - one[3]])  # the policy's own log RMS and log share: its reference
    logs = jax.jit(lambda: evaluation.family_log_medians(env, act, hp.env, N_STEPS, 2, HZ))()  # what exo.py reads
    np.testing.assert_allclose(np.asarray(logs)[:, weighted], np.asarray(own)[:, weighted], rtol=1e-5, atol=1e-6)
    better = own - jnp.asarray([[0.01], [0.0]])  # a reference 1 % better on RMS on every family
    np.testing.assert_allclose(np.asarray(priced(jnp.float32(1.0), own)[3]), np.asarray(one[3]), atol=1e-4)
    short = np.asarray(priced(jnp.float32(1.0), better)[3] - one[3])
    np.testing.assert_allclose(short[weighted], -evaluation.SHORTFALL_WEIGHT * 0.01, rtol=1e-3)
    margin = np.asarray(priced(jnp.float32(1.0), hybrid.lower_reference_share(own, 0.97))[3] - one[3])
    np.testing.assert_allclose(margin[weighted], evaluation.SHORTFALL_WEIGHT * np.log(0.97), rtol=1e-3)  # own share
    rms_margin = np.asarray(priced(jnp.float32(1.0), pick_terms.lower_reference_rms(own, 0.97))[3] - one[3])
    np.testing.assert_allclose(rms_margin[weighted], evaluation.SHORTFALL_WEIGHT * np.log(0.97), rtol=1e-3)  # own RMS


def test_refused_on_a_fixed_task_and_off_by_default():
    config = hybrid.HybridConfig(**TINY).validate()
    env, hp = hybrid.make_env(config), hybrid.make_hparams(config)  # the paper's fixed task
    with pytest.raises(ValueError, match="task distribution"):
        evaluation.greedy_batch(env, lambda o: jnp.zeros((1,)), hp.env, N_STEPS, 0, hf=(HZ, 1.0))
    assert hybrid.HybridConfig().pick_hf_hz == 0.0 and hybrid.HParams().pick_hf_weight == 0.0
    with pytest.raises(ValueError, match="pick_hf_hz"):
        hybrid.HybridConfig(pick_hf_hz=-1.0).validate()
    with pytest.raises(ValueError, match="pick_hf_weight"):
        hybrid.make_hparams(hybrid.HybridConfig(), pick_hf_weight=-1.0)


def test_the_reference_share_margin():
    """hybrid.lower_reference_share (exo.py --pick-ref-hf-factor): 1 is the reference itself (the default pick bit for
    bit), F < 1 adds log F to the share's row only, values outside (0, 1] are refused."""
    ref = jnp.asarray([[-5.0, -6.0, -7.0, -6.5, -5.5], [-5.2, -5.3, -4.7, -5.8, -5.0]], jnp.float32)
    assert hybrid.lower_reference_share(ref, 1.0) is ref
    low = np.asarray(hybrid.lower_reference_share(ref, 0.97))
    np.testing.assert_array_equal(low[0], np.asarray(ref)[0])
    np.testing.assert_allclose(np.exp(low[1]), 0.97 * np.exp(np.asarray(ref)[1]), rtol=1e-6)
    for bad in (0.0, -0.5, 1.01, float("nan")):
        with pytest.raises(ValueError, match="share_factor"):
            hybrid.lower_reference_share(ref, bad)


def test_the_reference_rms_margin():
    """pick_terms.lower_reference_rms (exo.py --pick-ref-rms-factor): 1 is the reference itself (the default pick bit
    for bit), F < 1 adds log F to the RMS row only, on every family; values outside (0, 1] are refused."""
    ref = jnp.asarray([[-5.0, -6.0, -7.0, -6.5, -5.5], [-5.2, -5.3, -4.7, -5.8, -5.0]], jnp.float32)
    assert pick_terms.lower_reference_rms(ref, 1.0) is ref
    low = np.asarray(pick_terms.lower_reference_rms(ref, 0.97))
    np.testing.assert_array_equal(low[1], np.asarray(ref)[1])
    np.testing.assert_allclose(np.exp(low[0]), 0.97 * np.exp(np.asarray(ref)[0]), rtol=1e-6)
    both = np.asarray(pick_terms.lower_reference_rms(hybrid.lower_reference_share(ref, 0.9), 0.95))
    np.testing.assert_allclose(np.exp(both), np.exp(np.asarray(ref)) * np.asarray([[0.95], [0.9]]), rtol=1e-6)
    for bad in (0.0, -0.5, 1.01, float("nan")):
        with pytest.raises(ValueError, match="rms_factor"):
            pick_terms.lower_reference_rms(ref, bad)


def test_exo_bad_flags(capsys):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import exo

    for flags in (["--pick-hf-weight", "-1"], ["--pick-hf-weight", "x"], ["--pick-hf-hz", "-5"],
                  ["--eval-episodes", "-1"], ["--pick-ref-hf-factor", "0"], ["--pick-ref-hf-factor", "1.5"],
                  ["--pick-ref-hf-factor", "x"], ["--pick-ref-hf-factor", "nan"],
                  ["--pick-ref-hf-factor", "0.97"], ["--print-pick-batch"],
                  ["--pick-ref-exo-only"],  # the last three: no --pick-ref-tuned
                  ["--pick-ref-rms-factor", "0.97"],  # nor here
                  *(["--pick-hf-hz", "5", "--pick-ref-tuned", "--pick-ref-rms-factor", v] for v in ("0", "1.5", "x",
                                                                                                 "nan")),
                  ["--start-blend-kd", "0"], ["--start-tuned", "--start-blend-kd", "1.5"],
                  ["--start-tuned", "--start-blend", "0.3,x"], ["--start-tuned", "--start-blend", "0.3,1.2"],
                  ["--start-tuned", "--start-blend-kd", "0.1,nan"]):
        with pytest.raises(SystemExit) as out:
            exo.parse_args(flags)
        assert out.value.code == 2 and len(capsys.readouterr().err.strip().splitlines()) == 1, flags
    with pytest.raises(SystemExit) as out:
        exo.parse_args(["--pick-ref-tuned"])  # needs the term's cutoff
    assert out.value.code == 2
    for sweep in (["--pick-hf-weight", "1,2"],
                  ["--pick-hf-hz", "5", "--pick-ref-tuned", "--pick-ref-hf-factor", "1,0.97"],
                  ["--pick-hf-hz", "5", "--pick-ref-tuned", "--pick-ref-rms-factor", "1,0.97"],
                  ["--start-tuned", "--start-blend", "0.3,0.5"], ["--start-tuned", "--start-blend-kd", "0.1,0.2"],
                  ["--pick-hf-hz", "5", "--pick-ref-tuned", "--print-pick-batch"]):
        with pytest.raises(SystemExit) as out:
            exo.main(sweep)  # a sweep (and the batch's printout) is exo_quick.py's
        assert out.value.code == 2
    assert exo.parse_args(["--pick-hf-hz", "5", "--pick-ref-tuned", "--pick-ref-hf-factor", "0.97,1"]
                          ).pick_ref_hf_factor == (0.97, 1.0)
    grid = exo.parse_args(["--start-tuned", "--start-blend", "0.3,0.5", "--start-blend-kd", "0.1,0.25"])
    assert (grid.start_blend, grid.start_blend_kd) == (0.3, 0.1)  # the first of each: what exo.py trains
    import exo_quick

    assert exo_quick.start_grid(grid) == [(0.3, 0.1), (0.3, 0.25), (0.5, 0.1), (0.5, 0.25)]
    plain = exo.parse_args([])
    assert (plain.start_blend, plain.start_blend_kd, exo_quick.start_grid(plain)) == (0.0, None, [(0.0, None)])
    assert exo.parse_args(["--pick-hf-hz", "5", "--pick-ref-tuned"]).pick_ref_rms_factor == (1.0,)


@pytest.mark.slow  # one tiny hybrid compile
def test_training_with_the_pick_term():
    """The term reaches the loop's pick (its score rises by the weight's term) and never the training."""
    on = hybrid.HybridConfig(**TINY, pick_hf_hz=HZ)
    hp, key = _mixed_hparams(on), jax.random.PRNGKey(3)
    train_on = jax.jit(hybrid.make_train(on)[0])
    base, scored = (train_on(key, hp.replace(pick_hf_weight=w))[0] for w in (0.0, 1.0))
    np.testing.assert_array_equal(np.asarray(scored.params), np.asarray(base.params))
    assert float(scored.best.eval_score) > float(base.best.eval_score)
