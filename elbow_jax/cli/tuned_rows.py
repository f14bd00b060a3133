"""The suites' tuned classical rows (``pid_tuned``, ``ct_integral_tuned``, ``impedance_tuned``): the laws of
:mod:`elbow_jax.agents.tuned` tuned by gradient on the training distribution of the run being evaluated, with a tiny
budget, or loaded from ``--tuned DIR`` run folders.

The evaluation package knows no learner (tests/test_imports.py), so these rows are built here, in the jobs layer,
and handed to :func:`elbow_jax.evaluation.rehab.suite` / :func:`elbow_jax.evaluation.exo_suite.run` as factories
with their own envs (each law reads the rates and ``∫e dt`` observation that its config adds; the delay comes from
the training env, so it sees the same sensor and actuator as the run).

Same distribution: the run's :class:`~elbow_jax.env.EnvParams` (movements, patients, realism, reward, dt, torque
bound, horizon) and its env's ``delay_steps``; without a run, the caller's ``EnvParams`` (the suites use the
``mixed`` task on their population). Budget: :data:`DEFAULT_ITERATIONS` iterations of 32 envs x 50-step windows.
"""

from __future__ import annotations

import time

import jax

import elbow_jax.agents.runs as runs
import elbow_jax.agents.tuned as tuned
from elbow_jax.env import ElbowEnv, EnvParams
from elbow_jax.evaluation.rehab import fixed

LAWS = ("pid", "ct_integral", "impedance")
DEFAULT_ITERATIONS = 200
N_ENVS, UNROLL_STEPS, EVAL_EVERY = 32, 50, 25


def config_for(law: str, train_params: EnvParams, delay_steps: int = 0, iterations: int = DEFAULT_ITERATIONS,
               beta_rate: float = 0.0) -> tuple[tuned.TunedConfig, tuned.HParams]:
    """``(config, hparams)`` tuning ``law`` on ``train_params`` with the env's ``delay_steps``."""
    options = dict(tuned.TunedConfig().env_options)
    if delay_steps:
        options["delay_steps"] = int(delay_steps)
    config = tuned.TunedConfig(law=law, n_envs=N_ENVS, unroll_steps=UNROLL_STEPS, n_episodes=iterations,
                               steps_per_episode=int(train_params.max_steps_in_episode), eval_every=EVAL_EVERY,
                               env_options=tuple(sorted(options.items()))).validate()
    hp = tuned.make_hparams(config, beta_rate=beta_rate)
    return config, hp.replace(env=train_params.replace(n_actions=min(int(train_params.n_actions), tuned.N_LEVELS)))


def train_law(law: str, train_params: EnvParams, delay_steps: int = 0, iterations: int = DEFAULT_ITERATIONS,
              seed: int = 0, beta_rate: float = 0.0) -> dict:
    """Tune ``law``: ``{"policy", "env", "gains", "compile_s", "train_s", "config", "hparams", "state"}``
    (``train_s`` the run without compilation, measured apart)."""
    config, hp = config_for(law, train_params, delay_steps, iterations, beta_rate)
    train = jax.jit(tuned.make_train(config)[0])
    key = jax.random.PRNGKey(seed)
    t0 = time.perf_counter()
    compiled = train.lower(key, hp).compile()
    t1 = time.perf_counter()
    ts, _ = jax.block_until_ready(compiled(key, hp))
    t2 = time.perf_counter()
    best = tuned.select_params(ts, "best")
    return {"policy": tuned.policy_from_saved(best, config), "env": tuned.make_env(config),
            "gains": tuned.gains(best, config), "compile_s": t1 - t0, "train_s": t2 - t1, "config": config,
            "hparams": hp, "state": ts}


def trained_rows(train_params: EnvParams, delay_steps: int = 0, iterations: int = DEFAULT_ITERATIONS,
                 seed: int = 0, laws=LAWS, log=None, beta_rate: float = 0.0) -> tuple[dict, dict, dict]:
    """``(factories, envs, info)`` keyed ``<law>_tuned``; ``info[name]``: gains and seconds (compile, train).
    ``beta_rate`` (1/(N·m/s)²) is the torque-rate training cost, as a learner's ``--beta-rate``."""
    factories, envs, info = {}, {}, {}
    for law in laws:
        out = train_law(law, train_params, delay_steps, iterations, seed, beta_rate)
        name = f"{law}_tuned"
        factories[name], envs[name] = fixed(out["policy"]), out["env"]
        info[name] = {"gains": out["gains"], "compile_s": out["compile_s"], "train_s": out["train_s"]}
        if log:
            log(f"{name}: tuned in {out['train_s']:.1f} s (+{out['compile_s']:.1f} s compile), gains "
                + ", ".join(f"{k} {v:.3g}" for k, v in out["gains"].items()))
    return factories, envs, info


def loaded_rows(dirs, which: str = "best") -> tuple[dict, dict]:
    """``(factories, envs)`` of tuned-law run folders, keyed ``<law>_tuned`` (``ValueError`` for another learner)."""
    factories, envs = {}, {}
    for d in dirs:
        run = runs.load_run(d, which)
        if run.agent.module is not tuned:
            raise ValueError(f"--tuned {d!r} is a {run.agent.name!r} run, not a tuned classical law")
        name = f"{run.config.law}_tuned"
        factories[name] = fixed(run.agent.policy_from_saved(run.params, run.config))
        envs[name] = tuned.make_env(run.config)
    return factories, envs


def run_training(run_dir, which: str = "best") -> tuple[EnvParams, int]:
    """``(training EnvParams, delay_steps)`` of a run folder: the distribution its tuned rows train on."""
    run = runs.load_run(run_dir, which)
    return run.hparams.env, int(dict(run.config.env_options).get("delay_steps", 0) or 0)


def delay_of(env: ElbowEnv) -> int:
    return int(env.delay_steps)
