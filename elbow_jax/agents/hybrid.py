"""A tuned classical law plus a small MLP residual, trained jointly through the simulator by APG's loop.

The policy is ``τ = clip(law(obs; exp(g)) + net(obs), ±torque_max)``: ``law`` one of
:mod:`elbow_jax.controllers.tuned_laws` (``pid`` by default: PID with gravity and reference feed-forward) with its
log-gains ``g`` starting at the paper-tuned design (:data:`~elbow_jax.controllers.tuned_laws.INITIAL`), and ``net``
an MLP (``hidden``, ``activation``) on the same observation whose **last layer starts at zero**, so the run starts
as the law itself. Both parts are one flat parameter vector ``[g, net]`` trained by
:func:`elbow_jax.agents.apg.make_loop` (truncated windows, Adam with a global-norm clip, ``beta_rate``, the in-scan
greedy batch keeping the best evaluated parameters, the first after ``eval_every`` Adam steps: the law itself is not
evaluated). ``gain_lr_scale`` scales the log-gains' steps; ``initial_log_gains`` starts the law at a tuned law's
gains and ``freeze_gains`` holds them there; the loop's objective window (``reward_window_s``, ``early_weight``) applies as for APG; ``residual_inputs``
restricts what ``net`` reads (e.g. ``"reference"``: only the reference's angle and rates, a learned feed-forward
that passes no sensor noise on; :class:`HybridConfig`), ``residual_filter_hz`` low-passes its output and
``residual_rate_scale`` prices its rate (:mod:`elbow_jax.agents.residual_filter`), ``hf_price_hz`` prices the
torque's power above a cutoff (:mod:`elbow_jax.agents.spectral_price`) and ``pick_hf_hz`` scores it in the best
pick, all of them off by default.

Why a hybrid: under the exoskeleton preset (sensor, delay, lag, friction) a plain MLP trained from scratch by APG
rings or lags on moving references where a PID with feed-forward is already good; the law carries the
structure (integral action, gravity and the reference's inverse dynamics) and the residual learns what it lacks.

The observation is the tuned law's (``obs="rates"`` and the ``∫e dt`` entry,
:class:`~elbow_jax.agents.tuned.TunedConfig`'s env options). Export: the MLP's layers plus the law as the spec's ``feedforward`` (its linear part and its gravity
term, :func:`elbow_jax.agents.tuned.deploy_spec`) before the ``clip`` head, so the NumPy, ONNX and C controllers are
the trained policy.

Registry name: ``pid_mlp`` (``--law`` picks another law under the residual).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from jax.flatten_util import ravel_pytree

import elbow_jax.agents.apg as apg
import elbow_jax.agents.evaluation as evaluation
import elbow_jax.agents.networks as networks
from elbow_jax.agents.pick_terms import lower_reference_share
import elbow_jax.agents.residual_filter as residual_filter
import elbow_jax.agents.spec as spec
import elbow_jax.agents.spectral_price as spectral_price
import elbow_jax.agents.tuned as tuned
import elbow_jax.controllers.tuned_laws as laws
import elbow_jax.env.evaluate as evaluate

NAME, DISCRETE = "pid_mlp", False
N_LEVELS = tuned.N_LEVELS
RESIDUAL_INPUTS = ("all", "reference", "reference_error", "reference_motion")
_LOOP_FIELDS = ("n_envs", "unroll_steps", "n_episodes", "steps_per_episode", "anneal_lr", "stagger", "eval_every",
                "eval_episodes", "env", "env_options")


@dataclasses.dataclass(frozen=True)
class HybridConfig(apg.APGConfig):
    """Static settings (changing one recompiles): :class:`~elbow_jax.agents.apg.APGConfig`'s loop, and the law.

    Attributes:
      hidden, activation: the residual MLP's hidden widths and activation (its last layer starts at zero).
      law, gravity: the classical law under the residual and its gravity term mgl·sin θ (as
        :class:`~elbow_jax.agents.tuned.TunedConfig`'s, tuned with the residual).
      gain_lr_scale: the log-gains' Adam step as a multiple of the residual's (> 0; 1: one learning rate).
      initial_log_gains: the law's starting log-gains in :func:`~elbow_jax.agents.tuned.names` order, e.g. a tuned
        law's (:func:`elbow_jax.agents.tuned.select_params`); empty: the paper design.
      freeze_gains: train the residual alone, the law's log-gains held at their start (``initial_log_gains``): their
        gradient is stopped, so Adam never moves them (with a reference-only residual the loop's stability is the
        law's).
      residual_inputs: what the residual reads (:data:`RESIDUAL_INPUTS`): ``"all"``, the whole observation;
        ``"reference"``, only the reference's ``θ_d = θ - e``, ``θ̇_d``, ``θ̈_d``: a learned feed-forward, which
        cannot pass the encoder's and the velocity estimate's noise on to the torque; ``"reference_error"``, those
        and the measured error ``e`` and ``∫e dt`` (the integral entry): no velocity signal (θ̇, ė);
        ``"reference_motion"``, the reference's, as ``net(θ_d, θ̇_d, θ̈_d) - net(θ_d, 0, 0)``: a feed-forward of
        the reference's motion, exactly 0 while it rests (a held step is the law's alone).
      residual_filter_hz: a first-order low-pass on the residual's output at this cutoff (Hz; 0: none), its state in
        the controller (:mod:`elbow_jax.agents.residual_filter`; not exportable yet).
      residual_rate_scale: a training price on the residual's own torque rate, this multiple of ``beta_rate``
        (0: none; :mod:`elbow_jax.agents.residual_filter`).
      hf_price_hz: the cutoff (Hz) of a training price on the motor torque's power above it, weighted by the
        traced ``HParams.beta_hf`` (0: no price built; :mod:`elbow_jax.agents.spectral_price`).
      pick_hf_hz: the cutoff (Hz) of a term of the in-scan best pick: each family's log median share of torque
        power above it, weighted by the traced ``HParams.pick_hf_weight`` (0: the pick as every learner's;
        :func:`elbow_jax.agents.evaluation.family_batch`'s ``hf``; task distributions only).
    """

    hidden: tuple[int, ...] = (32, 32)
    env_options: tuple = tuned.TunedConfig().env_options
    law: str = "pid"
    gravity: bool = True
    gain_lr_scale: float = 1.0
    initial_log_gains: tuple[float, ...] = ()
    residual_inputs: str = "all"
    freeze_gains: bool = False
    residual_filter_hz: float = 0.0
    residual_rate_scale: float = 0.0
    hf_price_hz: float = 0.0
    pick_hf_hz: float = 0.0

    def validate(self) -> "HybridConfig":
        """``ValueError`` naming the first invalid field (APG's checks, the law's); the config, with the env options
        the law adds (``obs="rates"``, the integral)."""
        super().validate()
        if self.residual_inputs not in RESIDUAL_INPUTS:
            raise ValueError(f"HybridConfig.residual_inputs must be one of {RESIDUAL_INPUTS}, got "
                             f"{self.residual_inputs!r}")
        rates = (self.residual_filter_hz, self.residual_rate_scale, self.hf_price_hz, self.pick_hf_hz)
        if not all(v >= 0 for v in rates):
            raise ValueError(f"HybridConfig.residual_filter_hz, residual_rate_scale, hf_price_hz and pick_hf_hz must "
                             f"be >= 0, got {rates!r}")
        if not self.gain_lr_scale > 0:
            raise ValueError(f"HybridConfig.gain_lr_scale must be > 0, got {self.gain_lr_scale!r}")
        n = len(tuned.names(law_config(self)))
        if self.initial_log_gains and len(self.initial_log_gains) != n:
            raise ValueError(f"HybridConfig.initial_log_gains must hold the law's {n} log-gains, got "
                             f"{len(self.initial_log_gains)}")
        return dataclasses.replace(self, env_options=law_config(self).env_options)


Config = HybridConfig
@struct.dataclass
class HParams(apg.HParams):
    """Traced hyperparameters: :class:`elbow_jax.agents.apg.HParams` with the hybrid's learning rate.

    Attributes:
      lr: Adam learning rate of the log-gains and the residual (annealed linearly to 0 with anneal_lr).
      beta_hf: weight (1/(N·m)²) of the price on the motor torque's power above ``HybridConfig.hf_price_hz``
        (read only when that is > 0).
      pick_hf_weight: the weight of the best pick's high-frequency term (read only when
        ``HybridConfig.pick_hf_hz`` > 0).
      pick_ref: None, or a reference controller's (2, n_families) log median RMS and log median share of power
        above ``pick_hf_hz`` on the pick's batch: the pick then charges each family's shortfall against it
        (:func:`elbow_jax.agents.evaluation.family_batch`; :func:`reference_terms` computes it).
    """

    lr: float = 1e-3  # 3e-3 (APG's) moved the gains off the law and lost accuracy; 3e-4 and 1e-3 were alike
    beta_hf: float = 0.0
    pick_hf_weight: float = 0.0
    pick_ref: Any = None


def make_hparams(config: HybridConfig = HybridConfig(), **flat: Any) -> HParams:
    """Validated :class:`HParams` from flat names (agent fields and
    :class:`~elbow_jax.env.EnvParams` fields)."""
    return apg.build_hparams(HParams, config, flat, {"beta_hf": lambda v: v >= 0, "pick_hf_weight": lambda v: v >= 0})


TrainState = apg.TrainState


def law_config(config: HybridConfig) -> tuned.TunedConfig:
    """The validated :class:`~elbow_jax.agents.tuned.TunedConfig` of the law under the residual."""
    return tuned.TunedConfig(law=config.law, gravity=config.gravity,
                             **{k: getattr(config, k) for k in _LOOP_FIELDS}).validate()


def make_env(config: HybridConfig):
    return tuned.make_env(law_config(config))


def make_residual(config: HybridConfig) -> networks.MLP:
    """The residual MLP (one output, N·m)."""
    return networks.MLP(tuple(config.hidden), 1, config.activation)


def n_gains(config: HybridConfig) -> int:
    return len(tuned.names(law_config(config)))


def input_map(config: HybridConfig, env=None):
    """``S`` (``(obs_dim, n_inputs)`` float32) with the residual's inputs ``obs @ S`` (see ``residual_inputs``);
    None for ``"all"`` (the observation itself)."""
    env = make_env(config) if env is None else env
    if config.residual_inputs == "all":
        return None
    layout = laws.obs_layout(env)
    rows = [layout["theta_d_dot"], layout["theta_d_ddot"]]
    if config.residual_inputs == "reference_error":
        rows += [layout["e"]] + ([layout["z"]] if "z" in layout else [])
    s = np.zeros((env.obs_shape[0], 1 + len(rows)), np.float32)
    s[layout["theta"], 0], s[layout["e"], 0] = 1.0, -1.0  # θ_d = θ - e
    s[rows, np.arange(1, 1 + len(rows))] = 1.0
    return s


def n_inputs(config: HybridConfig, env=None) -> int:
    env = make_env(config) if env is None else env
    s = input_map(config, env)
    return env.obs_shape[0] if s is None else s.shape[1]


def initial_params(config: HybridConfig, key, env=None):
    """``[log-gains, net]`` (flat float32): the law's initial log-gains (``initial_log_gains`` or the paper
    design's), the MLP from ``key`` with a zero head."""
    env = make_env(config) if env is None else env
    net = make_residual(config)
    tree = net.init(key, jnp.zeros((n_inputs(config, env),)))
    head = f"Dense_{len(config.hidden)}"
    tree = {**tree, "params": {**tree["params"], head: jax.tree.map(jnp.zeros_like, tree["params"][head])}}
    start = config.initial_log_gains or laws.initial_log_gains(config.law, tuned.names(law_config(config)))
    return jnp.concatenate([jnp.asarray(start, jnp.float32), ravel_pytree(tree)[0]])


def _parts(config: HybridConfig, env):
    """``(law(g, obs, env_params), residual(w, obs))``, both N·m before the clip; ``g`` held when ``freeze_gains``."""
    law = tuned.make_act(law_config(config), env, clip=False)
    apply = networks.flat_apply(make_residual(config), n_inputs(config, env))
    s = input_map(config, env)
    inputs = (lambda obs: obs) if s is None else (lambda obs: obs @ jnp.asarray(s))
    if config.residual_inputs == "reference_motion":
        rest = jnp.asarray([1.0, 0.0, 0.0])  # θ_d kept, the reference's rates zeroed
        residual = lambda p, x: apply(p, x) - apply(p, x * rest)
    else:
        residual = apply

    gains = jax.lax.stop_gradient if config.freeze_gains else (lambda g: g)
    return (lambda g, obs, p: law(gains(g), obs, p)), (lambda w, obs: residual(w, inputs(obs)))


def make_act(config: HybridConfig, env=None):
    """``act(flat, obs, env_params) -> τ``: ``clip(law + net)`` (N·m, shape ``(..., 1)``) of ``[log-gains, net]``."""
    env = make_env(config) if env is None else env
    (law, residual), k = _parts(config, env), n_gains(config)

    def act(flat, obs, env_params):
        return jnp.clip(law(flat[:k], obs, env_params) + residual(flat[k:], obs), *env.torque_bounds(env_params))

    return act


def has_carry(config: HybridConfig) -> bool:
    """Whether the residual has a filter state or a rate price (:mod:`elbow_jax.agents.residual_filter`)."""
    return config.residual_filter_hz > 0 or config.residual_rate_scale > 0


def make_carry_act(config: HybridConfig, env=None):
    """``(act(flat, obs_ext, env_params) -> [τ, s·r̄], scale s)`` on the :class:`~.residual_filter.CarryEnv`."""
    env = make_env(config) if env is None else env
    scale, k = residual_filter.action_scale(config.residual_rate_scale), n_gains(config)
    act = residual_filter.make_act(*_parts(config, env), env, config.residual_filter_hz, scale)
    return (lambda flat, obs, p: act(flat[:k], flat[k:], obs, p)), scale


def family(config: HybridConfig, env=None) -> apg.Family:
    """The hybrid as a policy family of APG's loop (one key: the residual's hidden layers)."""
    env = make_env(config) if env is None else env
    act = make_carry_act(config, env)[0] if has_carry(config) else make_act(config, env)
    return apg.Family(init=lambda keys: initial_params(config, keys[0], env),
                      act=lambda flat, obs, hp: act(flat, obs, hp.env), n_init_keys=1)


def reference_terms(config: HybridConfig, flat, hp, share_factor: float = 1.0):
    """``pick_ref`` of the hybrid ``flat`` (e.g. a tuned law's log-gains with a zero residual: that law itself):
    its (2, n_families) log median RMS after 2 s and log median share of power above ``pick_hf_hz`` on the pick's
    batch (float32).

    ``share_factor`` (in (0, 1]; 1: these values bit for bit) lowers the reference's share by that factor
    (:func:`lower_reference_share`), a margin: the pick then charges a family whose share on the batch exceeds
    ``share_factor`` times the reference's. Checked before the batch runs."""
    lower_reference_share(jnp.zeros((2, 1), jnp.float32), share_factor)
    config = config.validate()
    env, act = make_env(config), make_act(config)
    n = evaluation.n_eval_episodes(config.eval_episodes, hp.env)
    logs = jax.jit(lambda: evaluation.family_log_medians(env, lambda o: act(flat, o, hp.env), hp.env,
                                                         config.steps_per_episode, n, config.pick_hf_hz))
    return lower_reference_share(logs().astype(jnp.float32), share_factor)


def make_optimizer(config: HybridConfig, n_params: int):
    """APG's optimizer (:func:`elbow_jax.agents.apg.make_optimizer`), its Adam steps on the log-gains scaled by
    ``gain_lr_scale`` (APG's own optimizer itself when it is 1)."""
    if config.gain_lr_scale == 1.0:
        return apg.make_optimizer()
    scale = jnp.ones((n_params,), jnp.float32).at[:n_gains(config)].set(config.gain_lr_scale)
    per_entry = optax.stateless(lambda updates, params=None: updates * scale)
    return optax.inject_hyperparams(
        lambda learning_rate, max_grad_norm: optax.chain(optax.clip_by_global_norm(max_grad_norm),
                                                         optax.adam(learning_rate), per_entry))(
        learning_rate=3e-3, max_grad_norm=1.0)


def make_train(config: HybridConfig = HybridConfig()):
    """Return ``(train, init, run)``: :func:`elbow_jax.agents.apg.make_train`'s contract and history, with
    ``[log-gains, net]`` as the parameters."""
    config = config.validate()
    env = make_env(config)
    n_params = initial_params(config, jax.random.PRNGKey(0), env).shape[0]
    loop_env = residual_filter.CarryEnv(env, make_carry_act(config, env)[1]) if has_carry(config) else env
    price = spectral_price.make_price(config.hf_price_hz) if config.hf_price_hz > 0 else None
    pick = (lambda hp: {"hf": (config.pick_hf_hz, hp.pick_hf_weight, hp.pick_ref)}) if config.pick_hf_hz > 0 else None
    return apg.make_loop(config, loop_env, family(config, env), make_optimizer(config, n_params), price, pick)


# --------------------------------------------------------------------------- the trained controller

def select_params(ts: TrainState, which: str = "best"):
    """The ``"best"`` evaluated ``[log-gains, net]`` (the final ones if never evaluated) or the ``"final"`` ones."""
    return evaluation.select(ts.best, ts.params, which)


def params_to_save(params, config: HybridConfig) -> dict:
    """``{"log_gains": {gain name: log gain}, "net": the residual's flax pytree}``."""
    flat, k, env = jnp.asarray(params, jnp.float32), n_gains(config), make_env(config)
    return {"log_gains": tuned.params_to_save(flat[:k], law_config(config)),
            "net": networks.as_tree(flat[k:], make_residual(config), n_inputs(config, env))}


def _flat(tree, config: HybridConfig):
    if isinstance(tree, dict):
        law = tuned._flat(tree["log_gains"], law_config(config))
        return jnp.concatenate([law, ravel_pytree(tree["net"])[0].astype(jnp.float32)])
    return jnp.asarray(tree, jnp.float32)


def gains(tree, config: HybridConfig) -> dict:
    """``{gain name: value}`` of the law (physical units, :func:`elbow_jax.controllers.tuned_laws.units`)."""
    return tuned.gains(_flat(tree, config)[:n_gains(config)], law_config(config))


def policy_from_saved(tree, config: HybridConfig) -> evaluate.Policy:
    """The policy ``clip(law + net)`` (N·m) of saved parameters (the :func:`params_to_save` dict or the flat vector)."""
    env = make_env(config)
    flat = _flat(tree, config)
    if config.residual_filter_hz > 0:  # the filter's state r̄ (N·m) is the policy's carry
        act, scale = make_carry_act(config, env)

        def step(rf, obs, state, p):
            out = act(flat, jnp.concatenate([obs, rf.astype(obs.dtype)], -1), p)
            return env.action_to_torque(out[..., :1], p), out[..., 1:] / scale

        return evaluate.Policy(init=lambda p: jnp.zeros((1,), jnp.float32), act=step)
    act = make_act(config, env)
    return evaluate.stateless(lambda obs, state, p: env.action_to_torque(act(flat, obs, p), p))


def policy(ts: TrainState, config: HybridConfig, which: str = "best") -> evaluate.Policy:
    """The hybrid with the ``"best"`` evaluated or the ``"final"`` parameters of ``ts``."""
    return policy_from_saved(select_params(ts, which), config)


def _difference_layers(layers: list, s: np.ndarray) -> list:
    """The layers of ``net(obs @ S) - net(obs @ S @ diag(1, 0, 0))`` as one MLP twice as wide: the two copies side by
    side (first layer), block-diagonal (hidden layers), the head's second copy negated (its biases cancel)."""
    f64 = lambda a: np.asarray(a, np.float64)
    rest = s.copy()
    rest[:, 1:] = 0.0
    out = []
    for i, layer in enumerate(layers):
        w, b = f64(layer["W"]), f64(layer["b"])
        if i == 0:
            w = np.concatenate([f64(s) @ w, f64(rest) @ w], 1)
        elif i == len(layers) - 1:
            w, b = np.concatenate([w, -w], 0), np.zeros_like(b)
        else:
            w = np.block([[w, np.zeros_like(w)], [np.zeros_like(w), w]])
        if i < len(layers) - 1:
            b = np.concatenate([b, b])
        out.append({**layer, "W": w.astype(np.float32), "b": b.astype(np.float32)})
    return out


def deploy_spec(tree, config: HybridConfig, hparams: apg.HParams) -> dict:
    """The export spec: the residual's layers, the law as the ``feedforward``
    (:func:`elbow_jax.agents.tuned.deploy_spec`'s), the ``clip`` head."""
    config = config.validate()
    if config.residual_filter_hz > 0:
        raise ValueError("the residual's low-pass (residual_filter_hz) has a state that the export spec cannot hold "
                         "yet: this hybrid cannot be exported")
    env, flat, k = make_env(config), _flat(tree, config), n_gains(config)
    law_spec = tuned.deploy_spec(flat[:k], law_config(config), tuned.HParams(env=hparams.env))
    if law_spec.get("feedforward") is None:
        raise ValueError("this export format has no feedforward term: the hybrid's law cannot be exported")
    net = networks.as_tree(flat[k:], make_residual(config), n_inputs(config, env))
    meta = {**law_spec["metadata"], "residual_hidden": list(config.hidden), "residual_inputs": config.residual_inputs}
    layers = spec.layers(net, config.activation)
    s = input_map(config, env)
    if config.residual_inputs == "reference_motion":
        layers = _difference_layers(layers, s)
    elif s is not None:  # the inputs are linear in the observation: fold them into the first layer
        w = s.astype(np.float64) @ np.asarray(layers[0]["W"], np.float64)
        layers[0] = {**layers[0], "W": w.astype(np.float32)}
    out = spec.spec(NAME, config, hparams, env, policy_from_saved(tree, config), layers, law_spec["head"],
                    metadata=meta)
    return out | {"feedforward": law_spec["feedforward"]}


__all__ = ["NAME", "DISCRETE", "Config", "HybridConfig", "HParams", "make_hparams", "make_train", "TrainState",
           "law_config", "initial_params", "gains", "reference_terms", "lower_reference_share", "policy",
           "select_params", "params_to_save", "policy_from_saved", "deploy_spec"]
