"""Robustness margins (evaluation.margins) against brute-force loops over the env's own delay and lag.

The tests share one env, one PID factory, one draw of the episodes and the brute-force runs per delay: the margins'
and the rollouts' programs are cached per (env, factory) object and their jit per shape, so the same objects and
batch sizes let a later test reuse an earlier test's trace and compile."""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest

from elbow_jax import controllers as ctl
from elbow_jax.env import ElbowEnv, EnvParams
from elbow_jax.env.realism import Realism
from elbow_jax.evaluation import margins, rehab

BASE = EnvParams(max_steps_in_episode=150)
ENV = ElbowEnv()
PID = rehab.fixed(ctl.saturated(ctl.pid()))
N_PER_FAMILY = 6
DELAY_GRID = tuple(range(0, 16, 3))  # steps; the paper PID fails inside it (test_the_delay_margin_...)
_DELAYED = {0: ENV}
_PROGRAMS = {}  # run_policy's programs, shared by the tests
_BRUTE = {}


@pytest.fixture(scope="module")
def drawn():
    """``{family: (params, states)}``: the episodes :func:`margins.margins` draws for ``n_per_family`` 6."""
    from elbow_jax.env import patients

    return {f: rehab.draw_episodes(f, N_PER_FAMILY, BASE, patients.uniform(0.3), env=ENV)
            for f in ("steps", "sinusoids")}


@pytest.fixture(scope="module")
def episodes(drawn):
    return drawn["steps"]


def _brute_delay(family, params, states, k):
    """Per-episode metrics of the PID on ``ElbowEnv(delay_steps=k)`` from the same episodes (k pending torques at
    rest), one program per delay for every test and family."""
    if (family, k) not in _BRUTE:
        env = _DELAYED.setdefault(k, ElbowEnv(delay_steps=k))
        _, s = rehab.reset_batch(env)(jax.random.split(jax.random.key(0), states.x.shape[0]), params)
        _BRUTE[family, k] = rehab.run_policy(env, PID, params, states.replace(actuator=s.actuator),
                                             programs=_PROGRAMS)[0]
    return _BRUTE[family, k]


@pytest.mark.slow
def test_extra_delay_equals_the_env_delay(episodes):
    params, states = episodes
    got = margins.sweep_axis(PID, ENV, params, states, "delay_steps", DELAY_GRID)
    for i, k in enumerate(DELAY_GRID):
        np.testing.assert_allclose(got["rms"][i], _brute_delay("steps", params, states, k)["rms_after_2s"],
                                   rtol=1e-4, atol=1e-6)


def _pd_on_obs():
    """A PD with gravity feed-forward on the true state: an env with ``realism`` set observes through its sensor
    model even at zero noise, so a policy reading the observation would not see the same signals in both runs."""
    import jax.numpy as jnp

    from elbow_jax.env import state_error
    from elbow_jax.env.evaluate import stateless

    def act(o, s, p):
        e = state_error(s, p)
        return 1.962 * jnp.sin(s.x[0] - e) - 40.0 * e - 8.0 * s.x[1]

    return rehab.fixed(stateless(act))


@pytest.mark.slow
def test_extra_lag_equals_the_env_lag(episodes):
    params, states = episodes
    grid = (0.0, 0.05)
    factory = _pd_on_obs()
    got = margins.sweep_axis(factory, ENV, params, states, "lag_s", grid)
    programs = {}  # the lag is in the params: one program for the grid
    for i, lag in enumerate(grid):
        p = params.replace(realism=Realism(lag_s=lag))
        _, s = rehab.reset_batch(ENV)(jax.random.split(jax.random.key(0), states.x.shape[0]), p)
        m, _ = rehab.run_policy(ENV, factory, p, s.replace(x=states.x, time=states.time, task=states.task,
                                                          patient=states.patient), programs=programs)
        np.testing.assert_allclose(got["rms"][i], m["rms_after_2s"], rtol=1e-4, atol=1e-6)
    assert not np.allclose(got["rms"][0], got["rms"][1])


@pytest.mark.slow
def test_inertia_scaling_scales_the_patient(episodes):
    params, states = episodes
    got = margins.sweep_axis(PID, ENV, params, states, "inertia_pct+", (0.0, 50.0))
    heavy = states.replace(patient=states.patient.replace(
        physics=states.patient.physics.replace(inertia=states.patient.physics.inertia * 1.5)))
    m, _ = rehab.run_policy(ENV, PID, params, heavy, programs=_PROGRAMS)
    np.testing.assert_allclose(got["rms"][1], m["rms_after_2s"], rtol=1e-4, atol=1e-6)
    assert not np.allclose(got["rms"][0], got["rms"][1])


def test_margin_of_takes_the_last_value_before_the_first_failure():
    grid = (0, 1, 2, 3, 4)
    assert margins.margin_of(grid, [1, 1, 1, 0.5, 1], [1, 1, 1, 1, 1]) == (2.0, False)
    assert margins.margin_of(grid, [1, 1, 1, 1, 1], [1, 1.5, 2.5, 1, 1]) == (1.0, False)
    assert margins.margin_of(grid, [1] * 5, [1] * 5) == (4.0, True)
    assert margins.margin_of(grid, [0.9] * 5, [1] * 5) == (0.0, False)


@pytest.mark.slow
def test_the_delay_margin_is_the_brute_force_one(drawn):
    """The margin on a tiny subset equals the one from a loop over ElbowEnv(delay_steps=k), and a known
    fact holds: the paper PID (kd 13, a 0.02 s step) fails well before 15 steps (0.3 s) of delay."""
    rows = margins.margins({"pid": PID}, base=BASE, env=ENV, n_per_family=N_PER_FAMILY,
                           families=tuple(drawn), axes=("delay_steps",), grids={"delay_steps": DELAY_GRID})
    (row,) = rows
    succ, med = [], []
    for k in DELAY_GRID:
        ms = [_brute_delay(f, *drawn[f], k) for f in drawn]
        succ.append(np.concatenate([m["success"] for m in ms]).mean())
        med.append(np.median(np.concatenate([m["rms_after_2s"] for m in ms])))
    np.testing.assert_allclose(row["median_rms"], med, rtol=1e-4)
    assert row["margin"] == margins.margin_of(DELAY_GRID, succ, med)[0]
    assert 0 < row["margin"] < 15 and not row["censored"]
    assert "delay_steps (steps)" in margins.format_table(rows)
    assert math.isfinite(row["nominal_median_rms"])


@pytest.mark.slow
def test_one_compiled_program_serves_every_axis_and_family():
    grids = {"delay_steps": (0, 3), "lag_s": (0.0, 0.05), "mass_pct-": (0.0, 50.0)}
    before = margins.program.cache_info().misses
    rows = margins.margins({"pid": PID}, base=BASE, env=ENV, n_per_family=N_PER_FAMILY,
                           families=("steps", "sinusoids"), axes=tuple(grids), grids=grids)
    assert margins.program.cache_info().misses == before + 1
    run = margins.program(ENV, PID, 3, 150)
    assert run._cache_size() == 1  # two families, three axes: one trace, one compile
    assert [r["axis"] for r in rows] == list(grids) and all(r["n"] == 2 * N_PER_FAMILY for r in rows)
    alone = margins.margins({"pid": PID}, base=BASE, env=ENV, n_per_family=N_PER_FAMILY,
                            families=("steps", "sinusoids"), axes=("lag_s",), grids=grids)  # max_delay 0: the same
    np.testing.assert_allclose(alone[0]["median_rms"], rows[1]["median_rms"], rtol=1e-5)
