"""The held-out rehabilitation suite: every controller on many movements and many patients.

Library::

    from elbow_jax.evaluation import rehab
    rows = rehab.suite({"learned": rehab.fixed(policy)}, n_patients=1000)
    print(rehab.format_table(rows))

Command line (``elbow-jax compare --run DIR --suite rehab`` calls :func:`main`)::

    elbow-jax suite [--run DIR] [--patients N] [--population 0.3|anthro|...] [--out DIR]

Task families (:data:`SUITE_FAMILIES`), each on ``n_patients`` episodes drawn with
:data:`SUITE_SEED` (no training uses it): ``steps`` (one step from rest anywhere in
the range of motion to a target uniform over 0.1-2.2 rad), ``reaches`` (minimum-jerk
reach sequences, from on the reference), ``sinusoids`` (period 2-10 s),
``recorded_style`` (overlapping minimum-jerk submovements, the shape of a recorded
human movement) and ``paper`` (π/4 from rest). Patients: I, b, m, l uniform ±30 %
by default (``population``).

Per episode (``e`` the true error of the states after each step; the window is
t >= 2 s): ``rms_after_2s`` (rad), ``max_error`` (rad, same window), ``success``
(max_error <= 0.175 rad, MyoSuite's pose threshold), ``sum_abs_dtau`` and
``sum_abs_tau`` (N·m), and the torque's smoothness and spectrum over the whole episode:
``peak_dtau_dt`` (max |Δτ|/dt, N·m/s) and ``power_above_5hz`` (the fraction of the power of
``τ - mean(τ)`` at frequencies above :data:`SPECTRUM_HZ` = 5 Hz, from ``jnp.fft.rfft``; the mean is
removed so a constant gravity hold does not mask chatter; 0 for a constant torque). A row per
(controller, family): median and p95 of each, the success rate. Controllers: the given ones, ``pid``, ``computed_torque`` (nominal
model), ``lqr_ff`` (LQR about the episode's final target with inverse-dynamics
feed-forward of the reference, nominal model), ``computed_torque_true`` (each
patient's own model) and ``oracle`` (open-loop trajectory optimization with each
patient's model; on ``n_oracle`` episodes only, as it costs L-BFGS per episode).
"""

from __future__ import annotations

import functools
import time
from pathlib import Path
from typing import Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

import elbow_jax.controllers as ctl
import elbow_jax.controllers.residual as residual
import elbow_jax.dynamics as dynamics
import elbow_jax.env.patients as patients
from elbow_jax.env import ElbowEnv, EnvParams, EnvState, reference_of, reference_terms, state_error
from elbow_jax.env.evaluate import Policy, power_fraction_above
from elbow_jax.env.suite_families import SUITE_FAMILIES, WINDOW_S, family_distribution
from elbow_jax.controllers.optim import lbfgs_minimize

SUITE_SEED = 911_2027  # held out: no training or sweep in elbow_jax uses it
SUCCESS_RAD = 0.175
SUITE_EPISODE_S = 6.0  # episode length of a run folder's policy in the suite (the paper's 300 x 0.02 s)
SPECTRUM_HZ = 5.0
METRICS = ("rms_after_2s", "max_error", "sum_abs_dtau", "sum_abs_tau", "peak_dtau_dt", "power_above_5hz")
BUILTIN = ("pid", "computed_torque", "lqr_ff", "computed_torque_true", "oracle")

Factory = Callable[[EnvParams, EnvState], Policy]


def fixed(policy: Policy) -> Factory:
    """A factory for a policy that is the same on every episode (a learned one)."""
    return lambda params, state0: policy


def builtin_factories(nominal: dynamics.ElbowParams, gamma: float = 0.99, quantize: bool = False) -> dict:
    """The classical rows (all but the oracle), each a factory of (episode params, initial state)."""
    wrap = ctl.quantized if quantize else ctl.saturated
    pid = wrap(residual.classical("pid", nominal))  # the residual envs' bases are these same controllers
    ct = wrap(residual.classical("ct", nominal))

    def lqr_ff(params, state0):
        ref = reference_of(state0, params)
        target = reference_terms(ref, params.max_steps_in_episode * params.dt)[0]
        return wrap(ctl.lqr(params.replace(physics=nominal), gamma, nominal, target))

    def ct_true(params, state0):
        return wrap(ctl.computed_torque(model=state0.patient.physics if state0.patient is not None
                                        else params.physics))

    return {"pid": fixed(pid), "computed_torque": fixed(ct), "lqr_ff": lqr_ff, "computed_torque_true": ct_true}


def draw_episodes(name: str, n: int, base: EnvParams, population, seed: int = SUITE_SEED, env=None):
    """``(params, states)``: the family's params and ``n`` initial states (task and patient drawn)."""
    env = ElbowEnv(base.max_actions) if env is None else env
    params = base.replace(task=family_distribution(name), population=population)
    params.validate()
    key = jax.random.fold_in(jax.random.key(seed), SUITE_FAMILIES.index(name))
    _, states = reset_batch(env)(jax.random.split(key, n), params)
    return params, states


@functools.lru_cache(maxsize=64)
def reset_batch(env: ElbowEnv):
    """``env.reset`` jitted and vmapped over keys, once per env (the params an argument: one compile serves every
    family, where an eager vmap compiled each primitive apart)."""
    return jax.jit(jax.vmap(env.reset, (0, None)))


def rollout_from(env: ElbowEnv, policy: Policy, params: EnvParams, state0: EnvState, key, obs_key=None,
                 n_steps: int | None = None) -> dict:
    """Run ``policy`` from ``state0`` for ``n_steps`` steps (default: the horizon, which then must be concrete);
    true errors (T+1,) and motor torques (T,)."""
    n_steps = int(params.max_steps_in_episode) if n_steps is None else n_steps
    obs0 = env.observe(obs_key, state0, params)

    def body(carry, k):
        obs, state, pc = carry
        tau, pc = policy.act(pc, obs, state, params)
        obs, state, _, _, info = env.step_torque(k if obs_key is not None else None, state, tau, params)
        return (obs, state, pc), (info["error"], info["torque"], state.x[0])

    keys = jax.random.split(key, n_steps)
    _, (err, tau, theta) = jax.lax.scan(body, (obs0, state0, policy.init(params)), keys)
    err = jnp.concatenate([jnp.reshape(state_error(state0, params), (1,)).astype(err.dtype), err])
    theta = jnp.concatenate([state0.x[:1], theta])
    return {"error": err, "torque": tau, "theta": theta, "theta_d": theta - err}


def episode_metrics(err, tau, dt) -> dict:
    """The per-episode metrics of the module docstring (jittable)."""
    t = jnp.arange(err.shape[0]) * dt
    window = t >= WINDOW_S - 1e-9
    e2 = jnp.where(window, err**2, 0.0)
    rms = jnp.sqrt(jnp.sum(e2) / jnp.maximum(jnp.sum(window), 1))
    max_err = jnp.max(jnp.where(window, jnp.abs(err), 0.0))
    dtau = jnp.abs(jnp.diff(tau))
    return {"rms_after_2s": rms, "max_error": max_err, "success": max_err <= SUCCESS_RAD,
            "sum_abs_dtau": jnp.sum(dtau), "sum_abs_tau": jnp.sum(jnp.abs(tau)),
            "peak_dtau_dt": jnp.max(dtau, initial=0.0) / dt, "power_above_5hz": power_fraction_above(tau, dt, SPECTRUM_HZ)}


def run_policy(env, factory: Factory, params: EnvParams, states: EnvState, seed: int = SUITE_SEED,
               keep: int = 0, programs: dict | None = None):
    """Per-episode metrics (numpy) of ``factory`` on every episode, and the first ``keep`` trajectories.

    The episodes run in one jitted, vmapped program that takes ``params`` as an argument, so one trace and one
    compile serve every family of the same shapes: pass the same ``programs`` dict to every call (the suite does)
    and a call with the same ``env`` and ``factory`` reuses it. ``factory(params, state0)`` is therefore called on
    traced params."""
    n_steps = int(params.max_steps_in_episode)
    programs = {} if programs is None else programs
    slot = (id(env), id(factory), n_steps)
    if slot not in programs:
        def one(state0, key, p):
            traj = rollout_from(env, factory(p, state0), p, state0, key, key if p.realism is not None else None,
                                n_steps)
            return episode_metrics(traj["error"], traj["torque"], p.dt), traj

        programs[slot] = jax.jit(jax.vmap(one, (0, 0, None)))
    n = states.x.shape[0]
    keys = jax.random.split(jax.random.key(seed + 1), n)
    m, traj = programs[slot](states, keys, params)
    m = {k: np.asarray(v) for k, v in m.items()}
    traj = {k: np.asarray(v[:keep]) for k, v in traj.items()}
    return m, traj


def oracle(env, params: EnvParams, states: EnvState, n_iter: int = 150, beta: float = 1e-6):
    """Per-episode metrics of the open-loop optimum with each patient's true model.

    Minimises ``Σ_k e_{k+1}² + beta·τ_k²`` (undiscounted: the error bound, not the MDP's
    reward optimum) over ``τ = torque_max·tanh(u)`` with L-BFGS, from each initial state.
    One compile per ``(env, horizon, n_iter, beta)``: ``params`` is an argument, so every family shares it.
    """
    run = _oracle_program(env, int(params.max_steps_in_episode), n_iter, beta)
    return {k: np.asarray(v) for k, v in run(states, params).items()}


@functools.lru_cache(maxsize=16)
def _oracle_program(env: ElbowEnv, n_steps: int, n_iter: int, beta: float):
    """:func:`oracle`'s jitted program ``(states, params) -> metrics``, vmapped over the episodes."""
    def play(torque, state0, params):
        def body(state, tau):
            _, state, _, _, info = env.step_torque(None, state, tau, params)
            return state, (info["error"], info["torque"])
        _, (err, tau) = jax.lax.scan(body, state0, torque)
        return err, tau

    def one(state0, params):
        squash = lambda u: params.torque_max * jnp.tanh(u)
        cost = lambda u: jnp.sum(play(squash(u), state0, params)[0] ** 2) + beta * jnp.sum(squash(u) ** 2)
        u, _ = lbfgs_minimize(cost, jnp.zeros(n_steps, state0.x.dtype), n_iter)
        err, tau = play(squash(u), state0, params)
        err = jnp.concatenate([jnp.reshape(state_error(state0, params), (1,)).astype(err.dtype), err])
        return episode_metrics(err, tau, params.dt)

    return jax.jit(jax.vmap(one, (0, None)))


def summarize(name: str, family: str, m: dict) -> dict:
    """One table row: median and p95 of each metric, the success rate, the episode count."""
    row = {"controller": name, "family": family, "n": int(m["rms_after_2s"].shape[0])}
    for k in METRICS:
        row[f"{k}_median"] = float(np.median(m[k]))
        row[f"{k}_p95"] = float(np.percentile(m[k], 95))
    row["success_rate"] = float(np.mean(m["success"]))
    return row


def suite(policies: Mapping[str, Factory] | None = None, n_patients: int = 1000, seed: int = SUITE_SEED,
          population=None, base: EnvParams | None = None, env: ElbowEnv | None = None,
          families=SUITE_FAMILIES, builtins=BUILTIN, n_oracle: int = 32, oracle_iter: int = 150,
          quantize: bool = False, keep: int = 3, log=None, details: dict | None = None,
          envs: Mapping[str, ElbowEnv] | None = None, labels: Mapping[str, str] | None = None) -> list[dict]:
    """Rows (dicts) of every controller on every family; see the module docstring.

    ``policies``: ``{name: factory}`` (wrap a plain :class:`Policy` with :func:`fixed`);
    ``population`` default: I, b, m, l uniform ±30 %; ``base``: the MDP (the paper's by
    default; a learned policy's own training MDP); ``env``: the observation and delay
    options the learned policies need. ``details`` (a dict), if given, receives the
    per-episode metrics and the first ``keep`` trajectories per (controller, family).
    ``envs``: ``{name: env}`` for policies that read another observation than ``env``'s (a tuned classical law's
    rates and integral); give them the same ``delay_steps`` as ``env``, so every row sees the same sensor and
    actuator (the realism is ``base``'s, shared by all). ``labels``: ``{name: row name}`` (e.g. the builtin
    ``pid`` as ``pid_paper``); the ``details`` keys use the row names too.
    """
    base = EnvParams() if base is None else base
    env = ElbowEnv(base.max_actions) if env is None else env
    population = patients.uniform(0.3) if population is None else population
    if n_patients < 1:
        raise ValueError(f"n_patients must be >= 1, got {n_patients}")
    unknown = set(builtins) - set(BUILTIN)
    if unknown:
        raise ValueError(f"builtins must be among {BUILTIN}, got {sorted(unknown)}")
    base = base.replace(task=None, population=None)
    factories = dict(policies or {})
    classical = {k: v for k, v in builtin_factories(base.physics, quantize=quantize).items() if k in builtins}
    factories.update(classical)
    # The classical rows drive the motor themselves: on a residual env they run without its base.
    plain = ElbowEnv(**{**env.options(), "residual": "none", "residual_base": None}) if env.residual != "none" else env
    envs, labels = dict(envs or {}), dict(labels or {})
    label = lambda name: labels.get(name, name)
    rows, programs = [], {}  # one program per (env, controller), shared by the families
    for fam in families:
        params, states = draw_episodes(fam, n_patients, base, population, seed, env)
        drawn = {id(env): states}  # the same draws; an env with other augmentations (∫e) gets its own aux state
        for name, factory in factories.items():
            t0 = time.perf_counter()
            own = envs.get(name) or (plain if name in classical else env)
            if id(own) not in drawn:
                drawn[id(own)] = draw_episodes(fam, n_patients, base, population, seed, own)[1]
            m, traj = run_policy(own, factory, params, drawn[id(own)], seed, keep, programs)
            rows.append(summarize(label(name), fam, m))
            if details is not None:
                details[(label(name), fam)] = (m, traj)
            if log:
                log(f"{fam:15s} {label(name):22s} median RMS {rows[-1]['rms_after_2s_median']:.4g} rad, "
                    f"success {rows[-1]['success_rate']:.3f} ({time.perf_counter() - t0:.1f} s)")
        if "oracle" in builtins and n_oracle > 0:
            t0 = time.perf_counter()
            sub = jax.tree.map(lambda v: v[:min(n_oracle, n_patients)], states)
            m = oracle(plain, params, sub, oracle_iter)
            rows.append(summarize(label("oracle"), fam, m))
            if details is not None:
                details[(label("oracle"), fam)] = (m, {})
            if log:
                log(f"{fam:15s} oracle (N={m['rms_after_2s'].shape[0]}) median RMS "
                    f"{rows[-1]['rms_after_2s_median']:.4g} rad ({time.perf_counter() - t0:.1f} s)")
    return rows


COLUMNS = (("family", "family"), ("controller", "controller"), ("n", "N"),
           ("rms_after_2s_median", "RMS after 2 s, median (rad)"), ("rms_after_2s_p95", "RMS after 2 s, p95 (rad)"),
           ("max_error_median", "max error, median (rad)"), ("max_error_p95", "max error, p95 (rad)"),
           ("success_rate", "success ≤ 0.175 rad"), ("sum_abs_dtau_median", "Σ\\|Δτ\\| median (N·m)"),
           ("sum_abs_dtau_p95", "Σ\\|Δτ\\| p95"), ("sum_abs_tau_median", "Σ\\|τ\\| median (N·m)"),
           ("sum_abs_tau_p95", "Σ\\|τ\\| p95"), ("peak_dtau_dt_median", "peak \\|Δτ\\|/dt median (N·m/s)"),
           ("power_above_5hz_median", "τ power > 5 Hz, median"), ("power_above_5hz_p95", "τ power > 5 Hz, p95"))


def _fmt(v) -> str:
    if isinstance(v, str):
        return v
    if isinstance(v, (int, np.integer)):
        return str(v)
    return f"{v:.3g}" if abs(v) < 1e4 else f"{v:.0f}"


def format_table(rows: list[dict]) -> str:
    """The rows as a markdown table, grouped by family."""
    head = "| " + " | ".join(label for _, label in COLUMNS) + " |"
    sep = "|" + "|".join("---" if k in ("family", "controller") else "---:" for k, _ in COLUMNS) + "|"
    body = ["| " + " | ".join(_fmt(r[k]) for k, _ in COLUMNS) + " |"
            for fam in dict.fromkeys(r["family"] for r in rows) for r in rows if r["family"] == fam]
    return "\n".join([head, sep, *body]) + "\n"


def write_outputs(out, rows: list[dict], details: dict | None = None, meta: str = "") -> dict:
    """``rehab.csv``, ``rehab.md`` and (with ``details``) the figures; written atomically. Returns the paths."""
    import csv
    import io as _stdio

    import elbow_jax.io as io

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    buf = _stdio.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
    paths = {"csv": io.write_text_atomic(out / "rehab.csv", buf.getvalue()),
             "md": io.write_text_atomic(out / "rehab.md", (meta + "\n\n" if meta else "") + format_table(rows))}
    if details:
        import elbow_jax.evaluation.plots.rehab as rehab_plots

        paths.update(rehab_plots.write_all(out, details))
    return paths


def suite_base(env_params: EnvParams) -> EnvParams:
    """A run's training MDP as the suite's base: its episodes are the paper's 6 s, whatever the training horizon."""
    return env_params.replace(max_steps_in_episode=int(round(SUITE_EPISODE_S / float(env_params.dt))))
