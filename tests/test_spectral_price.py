"""pid_mlp's price on the torque's power above a cutoff (agents.spectral_price): the energy against a NumPy rfft
reference on hand-made signals, the split at an episode end, its gradient, the off default and bad values."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax.agents import hybrid, spectral_price

DT, HZ, T = 0.02, 5.0, 50


def _reference(x, dt=DT, hz=HZ):
    """NumPy: the energy at DFT frequencies above ``hz`` (Parseval, one-sided bins) of the segment less the line
    through its end samples."""
    n = len(x)
    if n < 3:
        return 0.0
    y = x - np.linspace(x[0], x[-1], n)
    spec = np.abs(np.fft.rfft(y)) ** 2
    k = np.arange(len(spec))
    w = np.where((k == 0) | (2 * k == n), 1.0, 2.0) / n  # the Nyquist bin (n even) and DC are not doubled
    return float(np.sum(np.where(k / (n * dt) > hz, w * spec, 0.0)))


def _energy(x, done):
    f = jax.jit(lambda x, d: spectral_price.hf_energy(x, d, DT, HZ))
    return np.asarray(f(jnp.asarray(x, jnp.float32)[:, None], jnp.asarray(done)[:, None]))[0]


def test_energy_matches_an_rfft_on_hand_made_signals():
    t = np.arange(T) * DT
    ramp = 0.3 + 2.0 * t
    slow, fast = np.sin(2 * np.pi * 2.0 * t), 0.1 * np.cos(2 * np.pi * 10.0 * t)
    none = np.zeros(T, bool)
    assert abs(_energy(ramp, none)) < 1e-5  # a line is all low frequency: detrended away
    assert _energy(slow + ramp, none) < 2e-3 * np.sum(slow**2)  # leakage of a slow sine cut mid-period: small
    for x in (fast + ramp, slow + fast, np.random.default_rng(0).normal(size=T)):
        assert _energy(x, none) == pytest.approx(_reference(x), rel=1e-3, abs=1e-6)


def test_an_episode_end_splits_the_window():
    x = np.random.default_rng(1).normal(size=T)
    done = np.zeros(T, bool)
    done[19] = True  # steps 0..19 end one episode, 20.. start the next
    assert _energy(x, done) == pytest.approx(_reference(x[:20]) + _reference(x[20:]), rel=1e-3)
    jump = np.where(np.arange(T) < 20, 1.0, -1.0)  # a reset's jump is not the controller's high frequency
    assert abs(_energy(jump, done)) < 1e-5 and _energy(jump, np.zeros(T, bool)) > 1.0


def test_price_gradient_and_weight():
    price = spectral_price.make_price(HZ)
    hp = hybrid.make_hparams(hybrid.HybridConfig(), beta_hf=2.0)
    x = jnp.asarray(np.random.default_rng(2).normal(size=(T, 3, 1)), jnp.float32)
    done = jnp.zeros((T, 3), bool)
    value, grad = jax.jit(jax.value_and_grad(lambda x, hp: price(x, done, hp)))(x, hp)  # one program
    expected = 2.0 * np.mean([_reference(np.asarray(x[:, j, 0])) for j in range(3)]) / T
    assert float(value) == pytest.approx(expected, rel=1e-3)
    assert np.all(np.isfinite(grad)) and float(jnp.abs(grad).max()) > 0


def test_off_by_default_and_bad_values():
    assert hybrid.HybridConfig().hf_price_hz == 0.0 and hybrid.HParams().beta_hf == 0.0
    with pytest.raises(ValueError, match="hf_price_hz"):
        hybrid.HybridConfig(hf_price_hz=-1.0).validate()
    with pytest.raises(ValueError, match="beta_hf"):
        hybrid.make_hparams(hybrid.HybridConfig(), beta_hf=-1.0)
    bench = Path(__file__).resolve().parents[1] / "benchmarks" / "exo.py"
    for flags in (["--beta-hf", "-1"], ["--beta-hf", "x"], ["--hf-price-hz", "-5"], ["--beta-hf", "1,2"],
                  ["--which", "both"], ["--which", "last"]):
        out = subprocess.run([sys.executable, str(bench), *flags], capture_output=True, text=True)
        assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, (flags, out.stderr)


@pytest.mark.slow  # two tiny hybrid compiles
def test_training_with_the_price():
    """A zero weight trains as no price (to float rounding: the term is added, times 0); a weight changes the run."""
    tiny = dict(hidden=(6,), n_envs=4, unroll_steps=10, n_episodes=3, steps_per_episode=20, eval_every=2,
                env_options=(("integral_band_rad", 0.1), ("integral_max_rad_s", 0.05), ("obs", "rates")))
    key = jax.random.PRNGKey(3)
    off = hybrid.HybridConfig(**tiny)
    on = hybrid.HybridConfig(**tiny, hf_price_hz=HZ)
    hp = hybrid.make_hparams(off, torque_max=50.0)
    train_on = jax.jit(hybrid.make_train(on)[0])
    base = jax.jit(hybrid.make_train(off)[0])(key, hp)[0].params
    np.testing.assert_allclose(train_on(key, hp)[0].params, base, rtol=1e-5, atol=1e-6)
    priced = train_on(key, hp.replace(beta_hf=1e3))[0].params
    assert np.all(np.isfinite(priced)) and float(jnp.max(jnp.abs(priced - base))) > 1e-5
