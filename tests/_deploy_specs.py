"""Synthetic controller specs for the deploy/export tests: random flax MLPs turned into ``elbow_jax.controller/1``."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

OBS_LOW = np.array([-np.pi, -10.0, -2 * np.pi], np.float32)   # theta (rad), theta_dot (rad/s), error (rad)
OBS_HIGH = np.array([np.pi, 10.0, 2 * np.pi], np.float32)


class MLP(nn.Module):
    hidden: tuple
    n_out: int
    layernorm: bool = False
    activation: str = "relu"

    @nn.compact
    def __call__(self, x):
        for width in self.hidden:
            x = nn.Dense(width)(x)
            if self.layernorm:
                x = nn.LayerNorm()(x)
            x = nn.relu(x) if self.activation == "relu" else jnp.tanh(x)
        return nn.Dense(self.n_out)(x)


def make(kind="argmax", hidden=(64, 64), action_dim=1, layernorm=False, activation="relu", seed=0,
         n_outputs=11, n_valid=9, normalize=True, out_scale=1.0):
    """``(spec, module, params)``: a spec whose network is ``module.apply(params, (obs - mean) / std) * out_scale``.

    Biases and LayerNorm scale/bias are randomised (flax initialises them to 0 and 1); for an argmax head the
    masked outputs (``n_valid:``) get +1 on their bias, so that the mask decides many greedy actions.
    """
    rng = np.random.default_rng(seed)
    n_out = n_outputs if kind == "argmax" else action_dim
    module = MLP(tuple(hidden), n_out, layernorm, activation)
    params = module.init(jax.random.key(seed), jnp.zeros((1, 3)))
    params = jax.tree.map(lambda p: np.asarray(p) + rng.normal(0, 0.1, p.shape).astype(np.float32), params)
    params["params"][f"Dense_{len(hidden)}"]["kernel"] *= np.float32(out_scale)
    params["params"][f"Dense_{len(hidden)}"]["bias"] *= np.float32(out_scale)
    p = params["params"]
    if kind == "argmax":
        p[f"Dense_{len(hidden)}"]["bias"][n_valid:] += np.float32(1.0)
    layers = []
    for i in range(len(hidden) + 1):
        last = i == len(hidden)
        ln = None
        if layernorm and not last:
            ln = {"scale": p[f"LayerNorm_{i}"]["scale"], "bias": p[f"LayerNorm_{i}"]["bias"], "eps": 1e-6}
        layers.append({"W": p[f"Dense_{i}"]["kernel"], "b": p[f"Dense_{i}"]["bias"], "layernorm": ln,
                       "activation": "none" if last else activation})
    if kind == "argmax":
        head = {"kind": "argmax", "n_valid": n_valid,
                "levels_Nm": np.stack([np.linspace(-5, 5, n_outputs) * (j + 1) for j in range(action_dim)], 1)}
    else:
        head = {"kind": kind, "low_Nm": np.full(action_dim, -5.0), "high_Nm": np.full(action_dim, 5.0)}
    mean = ((OBS_LOW + OBS_HIGH) / 2 + rng.normal(0, 0.1, 3)).astype(np.float32) if normalize else None
    std = ((OBS_HIGH - OBS_LOW) / 3).astype(np.float32) if normalize else None
    spec = {
        "format": "elbow_jax.controller/1", "learner": "synthetic", "env": "elbow", "obs_dim": 3,
        "action_dim": action_dim, "obs_names": ["theta_rad", "theta_dot_rad_s", "error_rad"],
        "obs_mean": mean, "obs_std": std, "layers": layers, "head": head,
        "torque_low_Nm": np.full(action_dim, -4.0 * action_dim), "torque_high_Nm": np.full(action_dim, 4.0 * action_dim),
        "obs_low": OBS_LOW, "obs_high": OBS_HIGH, "metadata": {"seed": seed, "hidden": list(hidden), "kind": kind},
    }
    return spec, module, params


def uniform_obs(n, seed=1):
    return np.random.default_rng(seed).uniform(OBS_LOW, OBS_HIGH, size=(n, 3)).astype(np.float32)
