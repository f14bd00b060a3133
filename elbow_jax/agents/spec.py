"""The export spec of a learner's deterministic policy (the format of :mod:`elbow_jax.deploy`), built in one place.

Each learner's ``deploy_spec`` picks its layers and head and calls :func:`spec`; the observation
box (what ``Controller.in_distribution`` checks and the exporters verify over) comes from greedy
rollouts of the policy itself (:func:`observation_box`), on any env.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from elbow_jax.agents.evaluation import EVAL_SEED

FORMAT = "elbow_jax.controller/1"
ELBOW_OBS_NAMES = ("theta_rad", "theta_dot_rad_s", "error_rad")


def layers(tree, activation: str, n_out: int | None = None) -> list:
    """The spec's layer list of an :class:`~elbow_jax.agents.networks.MLP` pytree (LayerNorm included).

    ``n_out`` keeps only the head's first ``n_out`` outputs (SAC's mean, without its log-std).
    """
    out = mlp_layers(jax.device_get(tree), activation)
    if n_out is not None:
        out[-1] = {**out[-1], "W": out[-1]["W"][:, :n_out], "b": out[-1]["b"][:n_out]}
    return out


def argmax_head(env, env_params) -> dict:
    """Argmax over the valid levels; ``ValueError`` unless they come first (the arm's masked product may not)."""
    mask = np.asarray(env.valid_action_mask(env_params))
    if not mask[: mask.sum()].all():
        raise ValueError("the export's argmax head needs the valid actions first (the arm's masked product is not)")
    levels = np.asarray(jax.device_get(env.action_to_torque(jnp.arange(env.num_actions), env_params)), np.float32)
    return {"kind": "argmax", "n_valid": int(mask.sum()), "levels_Nm": levels.reshape(env.num_actions, -1)}


def tanh_head(env, env_params) -> dict:
    """``low + (tanh(y) + 1) / 2 · (high - low)`` onto the env's torque bounds."""
    low, high = (np.asarray(v, np.float32).reshape(-1) for v in env.torque_bounds(env_params))
    return {"kind": "tanh", "low_Nm": low, "high_Nm": high}


def observation_box(env, policy, env_params, n_rollouts: int = 8, margin: float = 0.25):
    """``(low, high)`` of the observations of ``n_rollouts`` greedy episodes (one per reset key), widened
    by ``margin`` of their span (at least 0.1 per entry) on each side."""
    steps = int(np.max(np.asarray(env_params.max_steps_in_episode)))
    low_t, high_t = env.torque_bounds(env_params)

    def one(key):
        obs, state = env.reset(key, env_params)

        def body(carry, k):
            obs, state, pc = carry
            tau, pc = policy.act(pc, obs, state, env_params)
            tau = jnp.reshape(jnp.clip(jnp.reshape(tau, (-1,)), low_t, high_t), jnp.shape(tau))
            obs, state, _, _, _ = env.step_torque(k, state, tau, env_params)
            return (obs, state, pc), obs

        _, seen = jax.lax.scan(body, (obs, state, policy.init(env_params)), jax.random.split(key, steps))
        return jnp.concatenate([obs[None], seen])

    keys = jax.random.split(jax.random.PRNGKey(EVAL_SEED), n_rollouts)
    seen = np.asarray(jax.jit(jax.vmap(one))(keys)).reshape(-1, env.obs_shape[0])
    low, high = seen.min(0), seen.max(0)
    pad = np.maximum(margin * (high - low), 0.1)
    return (low - pad).astype(np.float32), (high + pad).astype(np.float32)


def obs_names(env) -> list:
    """Names with units of the observation entries: the elbow's ``[θ, θ̇, e]`` first (every elbow observation starts
    with them, :mod:`elbow_jax.env.observations`; what the safety envelope finds θ and θ̇ by), ``obs_i`` otherwise."""
    n = env.obs_shape[0]
    names = [f"obs_{i}" for i in range(n)]
    if n >= 3 and env.action_dim == 1 and hasattr(env, "obs"):  # the elbow env (the arm has 2 joints)
        names[:3] = ELBOW_OBS_NAMES
    return names


def spec(name: str, config, hparams, env, policy, layer_list: list, head: dict, obs_mean=None, obs_std=None,
         metadata: dict | None = None) -> dict:
    """The whole spec: the learner's layers and head, the env's torque range, the policy's observation box."""
    import elbow_jax.io as io

    residual = getattr(env, "residual", "none")
    if residual != "none":
        raise ValueError(f"this run learned a residual on the {residual!r} base controller (--residual {residual}); "
                         "its network alone is only the correction, so residual runs cannot be exported")
    low, high = (np.asarray(v, np.float32).reshape(-1) for v in env.torque_bounds(hparams.env))
    obs_low, obs_high = observation_box(env, policy, hparams.env)
    as32 = lambda v: None if v is None else np.asarray(v, np.float32)
    return {
        "format": FORMAT, "learner": name, "env": config.env, "obs_dim": int(env.obs_shape[0]),
        "action_dim": int(env.action_dim), "obs_names": obs_names(env), "obs_mean": as32(obs_mean),
        "obs_std": as32(obs_std), "layers": layer_list, "head": head, "torque_low_Nm": low, "torque_high_Nm": high,
        "obs_low": obs_low, "obs_high": obs_high,
        "metadata": {"learner_config": io.config_to_dict(config), "hparams": io.flatten_dataclass(hparams),
                     **(metadata or {})},
    }


def mlp_layers(tree, activation: str = "relu", eps: float = 1e-6) -> list[dict]:
    """The spec ``layers`` of a flax MLP parameter tree (``elbow_jax.agents.networks.MLP``'s layout).

    ``tree``: ``{"Dense_0", ..., "Dense_k"}`` with ``kernel`` (in, out) and ``bias``, plus ``LayerNorm_i`` (``scale``,
    ``bias``; epsilon ``eps``, flax's default) applied after ``Dense_i``; optionally under ``"params"``.
    ``activation`` follows every layer but the last (the head, ``"none"``).
    """
    tree = tree.get("params", tree)
    n = sum(1 for k in tree if k.startswith("Dense_"))
    if n == 0 or any(f"Dense_{i}" not in tree for i in range(n)):
        raise ValueError(f"not an MLP parameter tree (keys {sorted(tree)})")
    layers = []
    for i in range(n):
        ln = tree.get(f"LayerNorm_{i}")
        layers.append({"W": np.asarray(tree[f"Dense_{i}"]["kernel"], np.float32),
                       "b": np.asarray(tree[f"Dense_{i}"]["bias"], np.float32),
                       "layernorm": None if ln is None else {"scale": np.asarray(ln["scale"], np.float32),
                                                             "bias": np.asarray(ln["bias"], np.float32), "eps": eps},
                       "activation": "none" if i == n - 1 else activation})
    return layers
