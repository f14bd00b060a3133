"""Classical controllers tuned by gradient: APG's training loop with a tiny structured policy, a few log-gains.

The policy is a classical law of :mod:`elbow_jax.controllers.tuned_laws` (``pid``: PID with gravity and reference
feed-forward; ``ct_integral``: computed torque with integral action on a tuned model; ``impedance``: stiffness,
viscosity and feed-forward) whose 3-6 gains are ``exp(params)``, so they stay positive. It reads the observation
the learners read (measured θ, θ̇, e; the reference's rates with ``obs="rates"``; ``∫e dt`` from the env's integral
entry) and its torque is ``clip(law, ±torque_max)``. The gains start at the paper-tuned designs
(:data:`~elbow_jax.controllers.tuned_laws.INITIAL`) and are trained exactly as :mod:`.apg` trains its network:
``n_envs`` envs on the training distribution (the same movements, patients, realism and reward as any learner)
play ``unroll_steps``-step windows; the window's discounted mean cost is differentiated through the simulator and
Adam (global-norm clip, lr annealed) moves the log-gains; every ``eval_every`` iterations a fixed batch of
``eval_episodes`` greedy episodes (16 on a drawn task or patient, one on a fixed task) keeps the gains of the best
batch-mean return. What a history row is and the truncated-window semantics are :mod:`.apg`'s.

**Torque rate** (``beta_rate``, 1/(N·m/s)²): each step's cost adds ``beta_rate · (Δτ/dt)²`` of the commanded torque
(Δτ from the previous step's command; 0 at an episode's start, where the actuator rests at 0 N·m), the same
:func:`elbow_jax.agents.objective.torque_rate_cost` as APG's ``--beta-rate``. With the
default dt 0.02 s a 0.1 N·m step costs ``beta_rate · 25``: ``beta_rate = 4e-5`` prices it as ``β = 1e-3`` prices a
1 N·m hold. It is a training cost only: the greedy evaluation and the in-scan best keep the env's reward.

**Observation and integral action.** The laws' reference feed-forward reads ``θ̇_d, θ̈_d``: :meth:`TunedConfig.validate`
sets ``obs="rates"`` when the env options name no ``obs``. ``pid`` and ``ct_integral`` need ``∫e dt``: when the
options lack it, ``validate`` adds ``integral_max_rad_s`` = :data:`INTEGRAL_MAX_RAD_S` (0.05 rad·s, the integral's
clip) and ``integral_band_rad`` = :data:`INTEGRAL_BAND_RAD` (0.1 rad: integrate only while ``|e| <= 0.1 rad``), so a
run's observation carries it and the exported controller reads it as an input. Both bounds are anti-windup: with
the clip at 1 rad·s a step of a radian or two saturates the motor for most of a second, the integral winds up to
``ki·z`` ≈ 100 N·m and the joint overshoots for seconds (the tuned PID failed 30 % of the exo suite's steps); at
0.05 rad·s ``ki·z`` is bounded by about the torque bound (ki ≈ 130 N·m/(rad·s)), which still covers the ±30 %
patients' gravity mismatch (≈ 0.6 N·m) and the device's friction, and the band keeps the transient out of it.

**Export.** :func:`deploy_spec` writes each law as a spec with no layers and only the ``feedforward`` of
:mod:`elbow_jax.deploy.spec_io` before the ``clip`` head: the law's linear part ``w·obs + b`` (its gains over the
observation entries) and its gravity compensation ``mgl·sin(a·obs)`` (``a`` picks θ, or θ_d = θ - e for ``pid``;
none with ``gravity=False``): the exported NumPy, ONNX and C controller *is* the tuned law.

Registry names: ``pid``, ``ct_integral``, ``impedance`` (this module with ``law`` set).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

import elbow_jax.agents.apg as apg
import elbow_jax.agents.common as common
import elbow_jax.agents.evaluation as evaluation
import elbow_jax.agents.spec as spec
import elbow_jax.controllers.tuned_laws as laws
import elbow_jax.env.evaluate as evaluate

NAME, DISCRETE = "tuned", False
N_LEVELS = 11  # unused by the continuous env, but EnvParams carries a level count
INTEGRAL_MAX_RAD_S = 0.05  # rad·s: the integral's clip (anti-windup; module docstring)
INTEGRAL_BAND_RAD = 0.1  # rad: integrate only within this error


@dataclasses.dataclass(frozen=True)
class TunedConfig:
    """Static settings: the law, shapes and loop lengths (changing one recompiles).

    Attributes:
      law: the classical law, "pid", "ct_integral" or "impedance" (tuned_laws.LAWS).
      gravity: tune a gravity compensation mgl·sin θ (off: the law is linear in the observation).
      n_envs: envs stepped together (the batch of movements and patients of one gradient).
      unroll_steps: env steps per env in one iteration: the backpropagation window.
      n_episodes: iterations (history rows), each a window then one Adam step.
      steps_per_episode: env steps per episode (the env horizon).
      anneal_lr: learning rate linear from lr to 0 over the n_episodes iterations.
      stagger: start env i i*horizon/n_envs steps into its first episode (zero torque, not learned from).
      eval_every: iterations between greedy evaluations inside the scan (and the last one).
      eval_episodes: greedy episodes per evaluation, a fixed batch from EVAL_SEED scored by its mean return
        (0: 16 when the env draws tasks or patients, 1 on a fixed task such as the paper's).
      env: "elbow" (the laws are the elbow's).
    """

    law: str = "pid"
    gravity: bool = True
    n_envs: int = 64
    unroll_steps: int = 50
    n_episodes: int = 300
    steps_per_episode: int = 300
    anneal_lr: bool = True
    stagger: bool = True
    eval_every: int = 10
    eval_episodes: int = 0
    env: str = "elbow"
    env_options: tuple = (("integral_band_rad", INTEGRAL_BAND_RAD), ("integral_max_rad_s", INTEGRAL_MAX_RAD_S),
                          ("obs", "rates"))

    def validate(self) -> "TunedConfig":
        """``ValueError`` naming the first invalid field; the config, with ``obs`` and the integral added if needed."""
        common.check_positive_ints(self, ("n_envs", "unroll_steps", "n_episodes", "steps_per_episode", "eval_every"),
                                   type(self).__name__)
        common.check_eval_episodes(self, type(self).__name__)
        common.check_env(self, type(self).__name__)
        if self.env != "elbow":
            raise ValueError(f"TunedConfig.env must be 'elbow' (the laws are the elbow's), got {self.env!r}")
        laws.gain_names(self.law)  # ValueError for an unknown law
        options = dict(self.env_options)
        added = {} if "obs" in options else {"obs": "rates"}
        if "ki" in laws.INITIAL[self.law] and not options.get("integral_max_rad_s"):
            added.update(integral_max_rad_s=INTEGRAL_MAX_RAD_S, integral_band_rad=INTEGRAL_BAND_RAD)
        if added:
            return dataclasses.replace(self, env_options=tuple(sorted({**options, **added}.items())))
        return self


Config = TunedConfig


@struct.dataclass
class HParams(apg.HParams):
    """Traced hyperparameters: :class:`elbow_jax.agents.apg.HParams` with the log-gains' learning rate.

    Attributes:
      lr: Adam learning rate of the log-gains (annealed linearly to 0 with anneal_lr).
    """

    lr: float = 1e-2


def make_hparams(config: TunedConfig = TunedConfig(), **flat: Any) -> HParams:
    """Validated :class:`HParams` from flat names (agent fields, ``theta_desired``, :class:`EnvParams` fields)."""
    return apg.build_hparams(HParams, config, flat)


TrainState = apg.TrainState  # the scan carry: log-gains, Adam state, the envs, key, best, last commands (N·m)


def make_env(config: TunedConfig):
    return common.make_env(config.env, True, N_LEVELS, config.validate().env_options)


def names(config: TunedConfig) -> tuple[str, ...]:
    """The tuned gains of ``config``, in the order of the parameter vector."""
    config = config.validate()
    return laws.gain_names(config.law, config.gravity, "integral_max_rad_s" in dict(config.env_options))


def make_act(config: TunedConfig, env=None, clip: bool = True):
    """``act(log_gains, obs, env_params) -> τ`` (N·m, shape ``(..., 1)``; clipped to the env's bounds with ``clip``)."""
    env = make_env(config) if env is None else env
    layout, keys = laws.obs_layout(env), names(config)

    def act(log_gains, obs, env_params):
        gains = {k: jnp.exp(log_gains[..., i]) for i, k in enumerate(keys)}
        tau = laws.torque(config.law, gains, obs, layout)[..., None]
        return jnp.clip(tau, *env.torque_bounds(env_params)) if clip else tau

    return act


def family(config: TunedConfig, env=None) -> apg.Family:
    """The law as a policy family of APG's loop: its log-gains, starting at
    :data:`~elbow_jax.controllers.tuned_laws.INITIAL`."""
    config = config.validate()
    act, start = make_act(config, env), jnp.asarray(laws.initial_log_gains(config.law, names(config)))
    return apg.Family(init=lambda keys: start, act=lambda p, obs, hp: act(p, obs, hp.env), n_init_keys=0)


def make_train(config: TunedConfig = TunedConfig()):
    """Return ``(train, init, run)`` closures for ``config``: :func:`elbow_jax.agents.apg.make_train`'s contract and
    history (plus ``rate_cost``, the window's mean ``beta_rate·(Δτ/dt)²``), with the law's log-gains as parameters."""
    config = config.validate()
    env = make_env(config)
    return apg.make_loop(config, env, family(config, env))


# --------------------------------------------------------------------------- the trained controller

def select_params(ts: TrainState, which: str = "best"):
    """The ``"best"`` evaluated log-gains (the final ones if never evaluated) or the ``"final"`` ones."""
    return evaluation.select(ts.best, ts.params, which)


def params_to_save(params, config: TunedConfig) -> dict:
    """``{gain name: log gain}`` (float32 scalars)."""
    flat = _flat(params, config)
    return {k: np.asarray(flat[i], np.float32) for i, k in enumerate(names(config))}


def _flat(tree, config: TunedConfig):
    if isinstance(tree, dict):
        return jnp.stack([jnp.asarray(tree[k], jnp.float32) for k in names(config)])
    return jnp.asarray(tree, jnp.float32)


def gains(tree, config: TunedConfig) -> dict:
    """``{gain name: value}`` in physical units (:func:`elbow_jax.controllers.tuned_laws.units`) of saved log-gains."""
    flat = np.exp(np.asarray(jax.device_get(_flat(tree, config)), np.float64))
    return {k: float(flat[i]) for i, k in enumerate(names(config))}


def policy_from_saved(tree, config: TunedConfig) -> evaluate.Policy:
    """The tuned law ``clip(law(obs), ±torque_max)`` (N·m) of saved log-gains (a dict or the flat vector)."""
    env = make_env(config)
    act, flat = make_act(config, env), _flat(tree, config)
    return evaluate.stateless(lambda obs, state, p: env.action_to_torque(act(flat, obs, p), p))


def policy(ts: TrainState, config: TunedConfig, which: str = "best") -> evaluate.Policy:
    """The tuned law with the ``"best"`` evaluated or the ``"final"`` gains of ``ts``."""
    return policy_from_saved(select_params(ts, which), config)


def deploy_spec(tree, config: TunedConfig, hparams: HParams) -> dict:
    """The export spec: no layers, the law as the ``feedforward`` (its linear part and its gravity term), the
    ``clip`` head."""
    config = config.validate()
    env = make_env(config)
    g, layout, obs_dim = gains(tree, config), laws.obs_layout(env), env.obs_shape[0]
    w, b = laws.linear_weights(config.law, {k: v for k, v in g.items() if k != "mgl"}, layout, obs_dim)
    gravity = None
    if "mgl" in g:  # the angle tuned_laws.torque takes the sine of: θ_d = θ - e for pid, the measured θ otherwise
        angle = np.zeros(obs_dim, np.float32)
        angle[layout["theta"]] = 1.0
        if config.law == "pid":
            angle[layout["e"]] = -1.0
        gravity = {"angle_weights": angle, "mgl_Nm": np.array([g["mgl"]], np.float32)}
    low, high = (np.asarray(v, np.float32).reshape(-1) for v in env.torque_bounds(hparams.env))
    meta = {"law": config.law, "gains": g, "gain_units": {k: laws.units(config.law, k) for k in g}}
    out = spec.spec(config.law, config, hparams, env, policy_from_saved(tree, config), [],
                    {"kind": "clip", "low_Nm": low, "high_Nm": high}, metadata=meta)
    return out | {"feedforward": {"W": w.astype(np.float32)[:, None], "b": np.array([b], np.float32),
                                  "gravity": gravity}}


__all__ = ["NAME", "DISCRETE", "Config", "TunedConfig", "HParams", "make_hparams", "make_train", "TrainState",
           "names", "gains", "policy", "select_params", "params_to_save", "policy_from_saved", "deploy_spec"]
