"""Issue 21's learned-control levers: the hinge on the cuff's peak torque (off by default, the reward unchanged),
the average patient's holding-torque fit and the learner's gravity feed-forward in ``benchmarks/patient.py``."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

import elbow_jax.env.human_exo as hx



def test_the_peak_hinge_charges_only_the_torque_above_its_threshold():
    params = hx.HumanExoParams(alpha=0.0, beta=0.0, gamma_peak=2.0, peak_threshold_nm=3.0)
    np.testing.assert_allclose(hx.step_reward(0.0, 0.0, -4.5, 0.0, params), -2.0 * 1.5 ** 2, rtol=1e-6)
    assert float(hx.step_reward(0.0, 0.0, 2.9, 0.0, params)) == 0.0


def test_the_default_reward_is_the_formula_without_the_hinge():
    rng = np.random.default_rng(0)
    e, tau, tau_int, power = (jnp.asarray(rng.normal(size=64), jnp.float32) for _ in range(4))
    params = hx.HumanExoParams(**{**hx.reward_weights("assist"), "gamma_interaction": 0.05})
    outside = jax.nn.relu(jnp.abs(e) - params.band_rad)
    by_hand = -(params.alpha * e ** 2 + params.beta * tau ** 2 + params.gamma_interaction * tau_int ** 2
                + params.alpha_band * outside ** 2 + params.beta_power * jax.nn.relu(power))
    np.testing.assert_array_equal(hx.step_reward(e, tau, tau_int, power, params), by_hand)


def test_bad_hinge_fields_raise():
    with pytest.raises(ValueError, match="gamma_peak"):
        hx.HumanExoParams(gamma_peak=-1.0).validate()
    with pytest.raises(ValueError, match="peak_threshold_nm"):
        hx.HumanExoParams(peak_threshold_nm=float("nan")).validate()


@pytest.mark.slow
def test_the_holding_fit_is_the_average_patients_gravity_less_its_muscles(load_benchmark):
    pb = load_benchmark("patient")
    base = hx.HumanExoParams()
    fit = np.asarray(pb.holding_torque_fit(base, n_patients=8))
    assert fit.shape == (3,) and np.all(np.isfinite(fit))
    # a 50-100 kg Winter forearm-hand: m g l of about 1.5-3 N·m; the fit's torque at θ = π/2 lies near it
    hold_at_horizontal = fit[0] + fit[2]
    assert 1.0 < hold_at_horizontal < 4.0


@pytest.mark.slow
def test_the_learner_adds_its_gravity_feed_forward_to_the_impedance_law(load_benchmark):
    pb = load_benchmark("patient")
    import elbow_jax.agents.apg as apg

    config = apg.APGConfig(hidden=(4,), n_envs=2, unroll_steps=2, n_episodes=1, steps_per_episode=4,
                           env="patient").validate()
    env = apg.make_env(config)
    family, act = pb.hybrid_family(config, env)
    flat = family.init([jax.random.PRNGKey(0)])
    law = jnp.asarray([np.log(30.0), np.log(2.0), 0.1, 0.2, 0.3, 2.0, -1.0, 0.5])  # K, B, c_a, c_i, c_v, g_s, g_c, g_0
    flat = flat.at[:pb.N_LAW].set(law / jnp.asarray(pb.LAW_SCALE)).at[pb.N_LAW:].set(0.0)  # the net's output 0
    hp = type("HP", (), {"env": hx.HumanExoParams()})
    obs = jnp.asarray([1.0, 0.5, 0.01, -0.1, 2.0, 1.5])  # φ, φ̇, e, ė, θ̈_d, τ_int: θ̇_d = φ̇ − ė = 0.6
    want = (-30.0 * 0.01 - 2.0 * -0.1 + 0.1 * 2.0 + 0.2 * 1.5 + 0.3 * 0.6
            + 2.0 * np.sin(1.0) - np.cos(1.0) + 0.5)
    np.testing.assert_allclose(float(act(flat, obs, hp)[0]), want, rtol=1e-5)


def test_the_cuff_impedance_acts_on_the_forearm_angle_the_cuff_implies():
    from elbow_jax.controllers import assist

    params = hx.HumanExoParams(cuff_stiffness_nm_rad=150.0)
    gains = assist.ImpedanceGains(stiffness_nm_rad=100.0, damping_nms_rad=3.0)
    obs = jnp.asarray([1.0, 0.5, 0.01, -0.1, 2.0, 4.5])  # τ_int 4.5 N·m: the forearm 0.03 rad behind the link
    tau, _ = assist.make("impedance_cuff", gains).act(None, obs, None, params)
    np.testing.assert_allclose(float(tau), -100.0 * (0.01 - 4.5 / 150.0) - 3.0 * -0.1, rtol=1e-6)
    plain, _ = assist.make("impedance", gains).act(None, obs, None, params)
    np.testing.assert_allclose(float(tau - plain), 100.0 * 4.5 / 150.0, rtol=1e-6)
    assert "impedance_cuff" not in assist.LAWS  # the defaults' rows are unchanged


def test_the_assist_cells_and_baseline_flags(load_benchmark):
    pb = load_benchmark("patient")
    a = pb.parse_args(["--cells", "assist_volitional", "--laws", "impedance,impedance_cuff", "--cuff-ff", "1"])
    assert a.cells == ("assist_volitional",) and a.laws == ("impedance", "impedance_cuff") and a.cuff_ff == 1
    assert pb.parse_args([]).laws == ("impedance", "pid", "aan", "impedance_tracking")
    vol = pb.CELLS["assist_volitional"]
    assert vol["held_out"] == [(0.0, 0.5, "cooperative")] and vol["train"]["mas_high"] == 0.0
    assert pb.cell_reward("assist_volitional", a) == pb.cell_reward("assist", a)


def test_the_learner_reward_overrides_only_the_named_fields(load_benchmark):
    pb = load_benchmark("patient")
    assert pb.parse_args([]).learner_reward == {}  # the default: the learner's reward is the cell's
    a = pb.parse_args(["--learner-reward", "beta_power=5,alpha=0,band_rad=0.035",
                       "--laws", "impedance,impedance_learner_reward"])
    assert a.learner_reward == {"beta_power": 5.0, "alpha": 0.0, "band_rad": 0.035}
    cell = hx.HumanExoParams().replace(**pb.cell_reward("assist", a))
    learner = cell.replace(**a.learner_reward)
    assert (learner.beta_power, learner.alpha, learner.band_rad) == (5.0, 0.0, 0.035)
    assert (learner.alpha_band, learner.beta) == (cell.alpha_band, cell.beta)


@pytest.mark.parametrize("argv", [["--laws", "pid"], ["--laws", "impedance,foo"], ["--cuff-ff", "2"],
                                  ["--cells", "assist,bar"], ["--learner-reward", "beta_power"],
                                  ["--learner-reward", "beta_power=x"], ["--learner-reward", "torque_max=3"],
                                  ["--learner-reward", "alpha=-1"], ["--learner-reward", "band_rad=0"],
                                  ["--learner-reward", "beta_power=inf"],
                                  ["--laws", "impedance,impedance_learner_reward"], ["--gravity-ff", "1.5"],
                                  ["--gravity-ff", "nan"], ["--gravity-ff", "x"], ["--patient-ff", "2"]])
def test_bad_patient_flags_exit_2(argv, load_benchmark):
    with pytest.raises(SystemExit) as e:
        load_benchmark("patient").parse_args(argv)
    assert e.value.code == 2


def test_the_table_shows_the_in_band_fraction_per_held_out_row(load_benchmark):
    pb = load_benchmark("patient")
    row = {m: [0.5, 0.7] for m in pb.METRICS}
    row["in_band_by_row"] = [[1.0, 1.0, 0.9, 0.5], [1.0, 0.98, 0.94, 0.6]]  # seeds × the four MAS rows
    table = pb.format_table("assist", {"learned": row})
    assert "MAS 3 × 0.5 cooperative" in table and "0.55 [0.5-0.6]" in table and "0.99 [0.98-1]" in table


@pytest.mark.parametrize("argv", [["--mas", "4"], ["--mas", "x"], ["--episodes", "0"], ["--lr", "-1"]])
def test_bad_oracle_flags_exit_2(argv, load_benchmark):
    module = load_benchmark("patient_oracle")
    with pytest.raises(SystemExit) as e:
        module.parse_args(argv)
    assert e.value.code == 2
