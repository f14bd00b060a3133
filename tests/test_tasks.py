"""elbow_jax.env.tasks: per-episode reference draws (ranges, smoothness, derivatives), mixtures, one compile, flags."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from elbow_jax.cli import task_flags
from elbow_jax.env import tasks
from elbow_jax.env import ElbowEnv, EnvParams
from elbow_jax.env.tasks import FAMILIES, Task

ENV = ElbowEnv()
N = 2000
T = jnp.arange(301) * 0.02  # the 6 s episode's state times
TRACES = []


def _draw_and_sample(key, params):
    TRACES.append(1)  # counts traces: one compile for every family and mixture
    obs, state = jax.vmap(ENV.reset, (0, None))(jax.random.split(key, N), params)
    ref = jax.vmap(lambda task: jax.vmap(task.evaluate)(T))(state.task)
    return obs, state, ref


draw_and_sample = jax.jit(_draw_and_sample)


def _family(name, **kw):
    return EnvParams(task=tasks.family(name, **kw)).validate()


def test_step_targets_uniform_over_the_range_of_motion():
    _, state, (theta, theta_dot, _) = draw_and_sample(jax.random.key(0), _family("steps"))
    first = np.asarray(theta[:, 0])
    assert np.all((first >= 0.1) & (first <= 2.2))
    assert stats.kstest(first, stats.uniform(0.1, 2.1).cdf).pvalue > 1e-3
    np.testing.assert_array_equal(theta_dot, 0.0)  # steps: θ̇_d = 0 like the paper's Constant
    # Steps happen after holds of 2-4 s: the first change of θ_d lies in that window.
    changed = np.argmax(np.abs(np.diff(np.asarray(theta), axis=1)) > 0, axis=1) + 1
    assert np.all((changed * 0.02 >= 2.0 - 1e-6) & (changed * 0.02 <= 4.0 + 0.02))
    # Start mode "range": at rest anywhere in the range of motion.
    x = np.asarray(state.x)
    np.testing.assert_array_equal(x[:, 1], 0.0)
    assert np.all((x[:, 0] >= 0.1) & (x[:, 0] <= 2.2)) and np.std(x[:, 0]) > 0.5


@pytest.mark.parametrize("name", ["reaches", "submovements"])
def test_minimum_jerk_sequences_stay_in_range_and_are_smooth(x64, name):
    _, state, (theta, theta_dot, theta_ddot) = draw_and_sample(jax.random.key(1), _family(name))
    theta, theta_dot = np.asarray(theta), np.asarray(theta_dot)
    assert theta.min() >= 0.1 - 1e-9 and theta.max() <= 2.2 + 1e-9
    # Smooth: starts on the reference at rest, no jumps (|Δθ_d| <= max|θ̇_d| dt), peak speed bounded
    # by a 2.1 rad reach in 0.6 s (15/8 · 2.1 / 0.6 = 6.6 rad/s).
    np.testing.assert_allclose(np.asarray(state.x)[:, 0], theta[:, 0], atol=1e-12)
    np.testing.assert_allclose(np.asarray(state.x)[:, 1], theta_dot[:, 0], atol=1e-12)
    assert np.abs(np.diff(theta, axis=1)).max() <= 1.05 * np.abs(theta_dot).max() * 0.02
    assert np.abs(theta_dot).max() <= 15 / 8 * 2.1 / 0.6 + 1e-9
    if name == "reaches":  # slowed to the peak acceleration a_max = 1 rad/s²
        assert np.abs(np.asarray(theta_ddot)).max() <= 1.0 + 1e-6
    assert np.mean(np.abs(theta_dot).max(axis=1) > 0.1) > 0.99  # they do move
    # θ̇_d and θ̈_d against central differences of θ_d and θ̇_d, for a few episodes.
    h = 1e-6
    some = jax.tree.map(lambda v: v[::397], state.task)
    t = jnp.linspace(0.013, 5.97, 200)
    (_, thd, thdd), p, m = _evaluate_at(some, jnp.stack([t, t + h, t - h]))  # one compile, not eager op by op
    np.testing.assert_allclose(thd, (p[0] - m[0]) / (2 * h), atol=1e-5)
    np.testing.assert_allclose(thdd, (p[1] - m[1]) / (2 * h), atol=1e-4)


@jax.jit
def _evaluate_at(tasks_batch, times):
    """``(θ_d, θ̇_d, θ̈_d)`` of each task at each time, for each row of ``times``: a list of three triples."""
    on_row = lambda task, row: jax.vmap(task.evaluate)(row)
    ev = jax.vmap(lambda task: jax.vmap(lambda row: on_row(task, row))(times))(tasks_batch)  # each (k, 3, 200)
    return [tuple(v[:, j] for v in ev) for j in range(times.shape[0])]


def test_sinusoid_draws():
    _, state, (theta, _, _) = draw_and_sample(jax.random.key(2), _family("sinusoids"))
    period = 2 * np.pi / np.asarray(state.task.sin_omega_rad_s)
    amp = np.asarray(state.task.sin_amp_rad)
    assert np.all((period >= 2.0 - 1e-5) & (period <= 10.0 + 1e-4))
    assert stats.kstest(period, stats.uniform(2.0, 8.0).cdf).pvalue > 1e-3
    assert np.all(amp <= 0.8 + 1e-6) and np.all((amp >= 0.2 - 1e-6) | np.isclose(amp, (period / 2 / np.pi) ** 2, rtol=1e-4))
    assert np.all(amp * (2 * np.pi / period) ** 2 <= 1.0 + 1e-5)  # peak acceleration capped
    assert np.asarray(theta).min() >= 0.1 - 1e-5 and np.asarray(theta).max() <= 2.2 + 1e-5


def test_mixture_frequencies_follow_the_weights_in_one_compile():
    weights = np.array([0.1, 0.2, 0.3, 0.4, 0.0, 0.0])
    p = EnvParams(task=tasks.TaskDistribution(weights=jnp.asarray(weights))).validate()
    _, state, _ = draw_and_sample(jax.random.key(13), p)
    task = state.task
    is_sine = np.asarray(task.sin_amp_rad) > 0
    moving = np.asarray(task.seg_rate_1_s[:, 0]) > 0
    changes = np.any(np.asarray(task.seg_delta_rad) != 0, axis=1)
    counts = [np.sum(~changes & ~is_sine), np.sum(changes & ~moving), np.sum(moving), np.sum(is_sine)]
    assert stats.chisquare(counts, N * weights[:4]).pvalue > 1e-3
    # Other mixtures (the paper family alone, all families): the same compiled function.
    n_traces = len(TRACES)
    draw_and_sample(jax.random.key(4), EnvParams(task=tasks.family("paper", start_mode=1)))
    draw_and_sample(jax.random.key(4), EnvParams(task=tasks.family("mixed")))
    assert n_traces >= 1 and len(TRACES) == n_traces


def test_paper_family_is_the_paper_mdp():
    p_task = EnvParams(task=tasks.family("paper"))
    actions = jnp.asarray(np.random.default_rng(0).integers(0, 11, 320))

    def run(params):
        _, s = ENV.reset(jax.random.key(0), params)

        def body(s, a):
            out = ENV.step(jax.random.key(1), s, a, params)
            return out[1], (out[0], out[2], out[4])
        return jax.lax.scan(body, s, actions)[1]

    want, got = jax.jit(run)(EnvParams()), jax.jit(run)(p_task)
    for w, g in zip(want, got):
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-6, atol=1e-7)


def test_task_is_a_reference_for_controllers():
    task = Task(start=0.5, seg_t0_s=jnp.asarray([1.0, 3.0]), seg_delta_rad=jnp.asarray([0.6, -0.2]),
                seg_rate_1_s=jnp.asarray([0.5, 0.0]))
    theta, theta_dot = task(jnp.asarray([0.0, 2.0, 3.0, 4.0]))
    np.testing.assert_allclose(theta, [0.5, 0.8, 1.1 - 0.2, 0.9], atol=1e-6)  # midpoint of a 2 s reach at t=2
    np.testing.assert_allclose(theta_dot, [0.0, 0.6 * 1.875 / 2, 0.0, 0.0], atol=1e-6)


@pytest.mark.parametrize("change, field", [
    (dict(weights=jnp.zeros(6)), "TaskDistribution.weights"),
    (dict(weights=jnp.asarray([1.0, -1, 0, 0, 0, 0])), "TaskDistribution.weights"),
    (dict(weights=jnp.ones(5)), "TaskDistribution.weights"),
    (dict(weights=jnp.asarray([0.0, 0, 0, 0, 0, 1])), "TaskDistribution.recorded"),
    (dict(range_low_rad=2.5), "TaskDistribution.range_low_rad"),
    (dict(reach_duration_low_s=0.0), "TaskDistribution.reach_duration_low_s"),
    (dict(sine_period_high_s=float("nan")), "TaskDistribution.sine_period_high_s"),
    (dict(start_mode=3), "TaskDistribution.start_mode"),
])
def test_bad_task_values_raise_naming_the_field(change, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        EnvParams(task=tasks.TaskDistribution(**change)).validate()


def test_flags_to_env_options():
    env_kw, changes = task_flags.env_options_from_flags(task="mixed", targets="0.2:2.0", patients="0.3", obs="preview:4",
                                                   delay_steps="2", lag="0.043", noise_theta="0.002")
    assert env_kw == {"obs": "preview", "preview_steps": 4, "delay_steps": 2}
    assert ElbowEnv(**env_kw).obs_shape == (3 + 4 + 2,)
    assert float(changes["task"].range_low_rad) == 0.2 and float(changes["population"].spread) == 0.3
    assert float(changes["realism"].lag_s) == 0.043 and float(changes["realism"].noise_theta_rad) == 0.002
    np.testing.assert_array_equal(changes["task"].weights, [1, 1, 1, 1, 1, 0])
    assert task_flags.env_options_from_flags() == ({}, {})
    anthro = task_flags.env_options_from_flags(patients="anthro:60-90:1.6-1.9")[1]["population"]
    assert (anthro.anthropometric, anthro.body_mass_low_kg, anthro.height_high_m) == (1.0, 60.0, 1.9)
    for bad, flag in [(dict(task="walk"), "--task"), (dict(patients="x"), "--patients"),
                      (dict(patients="1.5"), "--patients"), (dict(obs="rates:2"), "--obs"),
                      (dict(targets="2:1"), "--targets"), (dict(lag="-1"), "--lag"),
                      (dict(delay_steps="1.5"), "--delay-steps"), (dict(task="recorded"), "--task"),
                      (dict(start="upside"), "--start")]:
        with pytest.raises(ValueError, match=flag):
            task_flags.env_options_from_flags(**bad)
