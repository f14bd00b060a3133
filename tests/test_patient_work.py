"""Issue 21's assist levers in ``benchmarks/patient.py``: the patient's own holding torque as the learner's 7th
observation (``--patient-ff``), the support's start as a fraction (``--gravity-ff``) and the split of the device's
positive work by phase and patient weight (``--work-split``, ``benchmarks/patient_work.py``)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import elbow_jax.env.human_exo as hx
import elbow_jax.muscles.elbow as me


def _patient(key=0):
    env = hx.HumanExoEnv(continuous=True)
    params = hx.HumanExoParams(max_steps_in_episode=12)
    return env, params, jax.jit(env.reset)(jax.random.PRNGKey(key), params)  # one program, not op by op


def test_the_patients_own_holding_torque_holds_its_forearm_still(load_benchmark):
    pb = load_benchmark("patient")
    _, _, (_, state) = _patient(3)

    @jax.jit
    def held(theta):  # the forearm at rest at the tone, the device giving h(θ): θ̈
        h = pb.holding_torque(theta, state.body, state.person)
        x = jnp.concatenate([jnp.stack([theta, 0.0]), jnp.full((6,), state.person.tone)])
        return h, me.derivative(x, h, jnp.full((6,), state.person.tone), state.body)[1]

    h, theta_ddot = jax.vmap(held)(jnp.asarray([0.4, 1.2, 2.0]))
    assert np.all(np.abs(np.asarray(theta_ddot)) < 1e-3) and np.all(np.abs(np.asarray(h)) > 0.1)


def test_the_patient_observation_appends_that_torque_and_keeps_the_rest(load_benchmark):
    pb = load_benchmark("patient")
    env = hx.HumanExoEnv(continuous=True)
    params = hx.HumanExoParams(max_steps_in_episode=12)
    wrapped = pb.patient_obs_env(env.max_actions)
    obs7, state = jax.jit(wrapped.reset)(jax.random.PRNGKey(1), params)
    assert wrapped.obs_shape == (7,) and env.obs_shape == (6,) and wrapped.continuous
    np.testing.assert_array_equal(obs7[:6], env.observe(None, state, params))
    np.testing.assert_allclose(obs7[6], pb.holding_torque(state.device[0], state.body, state.person), rtol=1e-6)


def test_the_learner_adds_c_h_times_the_patients_torque(load_benchmark):
    pb = load_benchmark("patient")
    import elbow_jax.agents.apg as apg

    config = apg.APGConfig(hidden=(4,), n_envs=2, unroll_steps=2, n_episodes=1, steps_per_episode=4,
                           env="patient").validate()
    plain_family, _ = pb.hybrid_family(config, apg.make_env(config))
    family, act = pb.hybrid_family(config, pb.patient_obs_env(apg.N_LEVELS))
    flat = family.init([jax.random.PRNGKey(0)])
    assert flat.size == plain_family.init([jax.random.PRNGKey(0)]).size + 1  # one more: c_h
    law = jnp.asarray([np.log(30.0), np.log(2.0), 0.0, 0.0, 0.0, 0.0, 0.0, 0.5])
    flat = flat.at[:pb.N_LAW].set(law / jnp.asarray(pb.LAW_SCALE)).at[pb.N_LAW].set(0.7).at[pb.N_LAW + 1:].set(0.0)
    hp = type("HP", (), {"env": hx.HumanExoParams()})
    obs = jnp.asarray([1.0, 0.5, 0.01, -0.1, 2.0, 1.5, 2.5])  # the 7th: the patient's holding torque (N·m)
    want = -30.0 * 0.01 - 2.0 * -0.1 + 0.5 + 0.7 * 2.5
    np.testing.assert_allclose(float(act(flat, obs, hp)[0]), want, rtol=1e-5)


def test_the_support_flags_parse(load_benchmark):
    pb = load_benchmark("patient")
    a = pb.parse_args(["--gravity-ff", "0.6", "--patient-ff", "1"])
    assert (a.gravity_ff, a.patient_ff) == (0.6, 1)
    d = pb.parse_args([])
    assert (d.gravity_ff, d.patient_ff, d.work_split) == (1.0, 0, False)


@pytest.mark.slow
def test_the_phases_split_the_episodes_positive_work(load_benchmark):
    load_benchmark("patient")
    import patient_work as pw
    import elbow_jax.evaluation.patient_suite as ps
    import elbow_jax.env.evaluate as evaluate
    from elbow_jax.controllers import assist

    env = hx.HumanExoEnv(continuous=True)
    params = hx.HumanExoParams(max_steps_in_episode=12)
    policy = evaluate.stateless(lambda obs, state, p: 6.0 - 3.0 * obs[1])  # lifts the forearm: positive work
    key = jax.random.PRNGKey(5)

    @jax.jit
    def run(key):
        _, infos = assist.episode(env, policy, params, key, 12)
        return ps.episode_metrics(infos, params.dt), pw.episode_split(env, infos, key, params)

    metrics, split = run(key)
    total = sum(float(split[f"work_{p}_j"]) for p in pw.PHASES)
    np.testing.assert_allclose(total, float(metrics["device_work_j"]), rtol=1e-5)
    assert float(metrics["device_work_j"]) > 0 and 1.0 < float(split["mgl_nm"]) < 5.0
    groups = pw.by_mass({"mgl_nm": np.asarray([[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]]),
                         **{m: np.ones((1, 6)) for m in pw.SPLIT_METRICS}},
                        np.asarray([[1, 1, 0, 1, 1, 1.0]]), np.arange(6.0)[None])
    np.testing.assert_allclose(groups["device_work_j"], [[0.5, 2.5, 4.5]])
    np.testing.assert_allclose(groups["in_band"], [[1.0, 0.5, 1.0]])
