"""The learned controller of ``benchmarks/patient.py`` (issue 21): impedance plus feed-forward plus an MLP residual,
trained by APG through the muscle patient (:func:`train_hybrid`), from the tuned impedance and the average patient's
holding torque (:func:`holding_torque_fit`). Imported by ``patient.py``, which re-exports every name here."""

from __future__ import annotations

import time

from elbow_jax.controllers.assist import holding_torque  # noqa: F401 (re-exported: patient.py, tests)

N_LAW = 8  # the learner's structured parameters ahead of the net's: log K, log B, c_a, c_i, c_v, g_s, g_c, g_0
# Each structured parameter is LAW_SCALE × its flat entry, so that Adam's steps (about lr per iteration, whatever
# the gradient's size) move the feed-forward gains (N·m per unit) as fast as the log-gains move K and B.
LAW_SCALE = (1.0, 1.0, 10.0, 10.0, 10.0, 10.0, 10.0, 10.0)
OBS_SCALE = (1.0, 0.3, 10.0, 2.0, 0.25, 0.2)  # [φ, φ̇, e, ė, θ̈_d, τ_int] to order one for the residual net


def holding_torque_fit(params, n_patients: int = 256, key=None):
    """``(3,)`` N·m: the least-squares ``[g_s, g_c, g_0]`` of ``g_s sin θ + g_c cos θ + g_0`` to the mean static
    holding torque (gravity less the muscles' torque at rest at the tone) of ``n_patients`` drawn from
    ``params.population`` over θ in 0-2.2 rad: the average patient's gravity compensation, the learner's start."""
    import jax
    import jax.numpy as jnp

    from elbow_jax.env.hashing import hash_uniforms
    from elbow_jax.env.human_exo import N_UNIFORMS, draw_patient

    keys = jax.random.split(jax.random.PRNGKey(7) if key is None else key, n_patients)
    theta = jnp.linspace(0.0, 2.2, 45)

    def hold(k):
        body, person = draw_patient(hash_uniforms(k, N_UNIFORMS, salt=2), params.population, params.muscles)
        return jax.vmap(lambda t: holding_torque(t, body, person))(theta)

    mean = jnp.mean(jax.vmap(hold)(keys), axis=0)
    basis = jnp.stack([jnp.sin(theta), jnp.cos(theta), jnp.ones_like(theta)], -1)
    return jnp.linalg.lstsq(basis, mean)[0]


def with_patient_obs(obs, state):
    """``obs`` with the episode's patient's holding torque at the device angle appended: the support a clinic
    calibrates per patient (its weight and height give m g l, a relaxed static hold its tone), not the average's."""
    import jax.numpy as jnp

    return jnp.concatenate([obs, holding_torque(state.device[0], state.body, state.person)[None]])


def patient_obs_env(max_actions: int):
    """A :class:`~elbow_jax.env.human_exo.HumanExoEnv` (continuous) whose observation carries
    :func:`with_patient_obs`'s 7th entry; the dynamics and reward unchanged."""
    from elbow_jax.env.human_exo import HumanExoEnv

    class PatientObsEnv(HumanExoEnv):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            self.obs_shape = (self.obs_shape[0] + 1,)

        def observe(self, key, state, params):
            return with_patient_obs(super().observe(key, state, params), state)

    return PatientObsEnv(max_actions, continuous=True)


def hybrid_family(config, env):
    """The learned controller's :class:`~elbow_jax.agents.apg.Family` (module docstring) on a flat vector
    ``[log K, log B, c_a, c_i, c_v, g_s, g_c, g_0, net...]`` (each × :data:`LAW_SCALE`): the law adds the reference's
    velocity feed-forward ``c_v θ̇_d`` (θ̇_d = φ̇ − ė) and the gravity feed-forward ``g_s sin φ + g_c cos φ + g_0`` on the
    device's angle, which starts at :func:`holding_torque_fit` (set by :func:`train_hybrid`). On
    :func:`patient_obs_env`'s 7-entry observation one more parameter follows the eight, ``c_h``, and the law adds
    ``c_h h`` (h the patient's own holding torque, the 7th entry; the net sees the first six)."""
    import jax.numpy as jnp

    import elbow_jax.agents.apg as apg
    import elbow_jax.agents.networks as networks

    net = networks.MLP(tuple(config.hidden), 1, config.activation, head_scale=0.01)
    n_obs = len(OBS_SCALE)
    apply = networks.flat_apply(net, n_obs)
    scale = jnp.asarray(OBS_SCALE)
    n_law = N_LAW + (env.obs_shape[0] - n_obs)  # c_h on the patient observation

    law_scale = jnp.asarray(LAW_SCALE)

    def act(flat, obs, hp):
        phi, phi_dot, e, e_dot, acc, tau_int = (obs[..., i] for i in range(6))
        c = flat[:N_LAW] * law_scale
        law = (-jnp.exp(c[0]) * e - jnp.exp(c[1]) * e_dot + c[2] * acc + c[3] * tau_int
               + c[4] * (phi_dot - e_dot))
        gravity = c[5] * jnp.sin(phi) + c[6] * jnp.cos(phi) + c[7]
        if n_law > N_LAW:
            gravity = gravity + flat[N_LAW] * obs[..., n_obs]
        tau = law + gravity + apply(flat[n_law:], obs[..., :n_obs] * scale)[..., 0]
        return jnp.clip(tau, -hp.env.torque_max, hp.env.torque_max)[..., None]

    def init(keys):
        return jnp.concatenate([jnp.log(jnp.asarray([30.0, 2.0])), jnp.zeros(n_law - 2),
                                networks.init_flat(net, keys[0], n_obs)])

    return apg.Family(init=init, act=act, n_init_keys=1), act


def train_hybrid(args, params, log_gains):
    """``(flat params (S, P), act, train_s, compile_s)``: the learner on every seed, from each seed's tuned
    impedance log-gains ``log_gains`` (S, 2)."""
    import jax
    import jax.numpy as jnp

    import elbow_jax.agents.apg as apg

    config = apg.APGConfig(hidden=(32, 32), n_envs=args.n_envs, unroll_steps=args.window,
                           n_episodes=args.iterations, steps_per_episode=args.horizon,
                           eval_every=max(1, args.iterations // 10), eval_episodes=16, env="patient").validate()
    env = apg.make_env(config)
    patient_ff = bool(getattr(args, "patient_ff", 0))
    if patient_ff:
        env = patient_obs_env(env.max_actions)
    family, act = hybrid_family(config, env)
    _, init, run = apg.make_loop(config, env, family)
    hp = apg.HParams(env=params, lr=args.lr)

    # --gravity-ff is the support's start as a fraction: of the patient's own holding torque (c_h, the average's
    # fit then 0) with --patient-ff 1, else of the average patient's fit
    gravity = holding_torque_fit(params) * (0.0 if patient_ff else float(args.gravity_ff))

    def train(key, g):
        ts = init(key, hp)
        flat = ts.params.at[:2].set(g).at[5:8].set(gravity / jnp.asarray(LAW_SCALE[5:8]))
        if patient_ff:
            flat = flat.at[N_LAW].set(float(args.gravity_ff))
        if args.cuff_ff:
            flat = flat.at[3].set(jnp.exp(g[0]) / params.cuff_stiffness_nm_rad / LAW_SCALE[3])
        ts = ts.replace(params=flat, best=ts.best.replace(params=flat))
        ts, _ = run(ts, hp, 0, config.n_episodes)
        return apg.select_params(ts, "best")

    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(args.seeds))
    t0 = time.perf_counter()
    compiled = jax.jit(jax.vmap(train)).lower(keys, log_gains).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    flat = jax.block_until_ready(compiled(keys, log_gains))
    return flat, act, time.perf_counter() - t0, compile_s
