"""Where pid_mlp's extra torque power above 5 Hz comes from: the residual's own output, or the law answering it.

Takes ``exo.py``'s flags (same parser and training, :func:`exo.train_learner`; meant for a law whose gains do not
move, ``--start-tuned --freeze-gains``, so that the law alone, the residual's head zeroed, *is* the tuned PID).
For each seed it plays ``--patients`` episodes per family (the suite's family distributions on the training MDP,
keys from :data:`EPISODE_SEED`: not the exo suite's held-out draw) twice on the same keys: the law alone and the
hybrid. Per episode it splits the command ``τ_cmd = law + r`` and the motor torque ``τ`` (``info["torque"]``, what
the suites score) into their energy above 5 Hz (``Σ |rfft(x - mean x)|²`` over the bins above the cutoff) and in
all; it prints, per family, the medians over episodes of the hybrid's over the law alone's:

- ``frac``: the share of the motor torque's power above 5 Hz (the suite's metric, ≤ 1 meets; the ratio of the
  medians, as the suite compares them);
- ``hf`` and ``all``: the motor torque's energy above 5 Hz and in all (the share's numerator and denominator);
- ``r_hf``: the residual's own energy above 5 Hz, over the law alone's motor torque's;
- ``law_hf``: the law's part of the hybrid's command above 5 Hz, over the law alone's command (the feedback
  answering the residual: 1 if it does not).

    python benchmarks/exo_hf_source.py --seeds 3 --patients 64 --start-tuned --freeze-gains \\
        --residual-inputs reference_motion --reward-window-s 2 --early-weight 0.1
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import exo as bench  # noqa: E402

HZ = 5.0
N_STEPS = 300  # the exo suite's 6 s episodes at 50 Hz
EPISODE_SEED = 7_777  # neither training's nor the in-scan evaluation's nor the exo suite's


def hf_and_all(x, dt):
    """``(energy above HZ, energy)`` of ``x - mean(x)`` along the last axis (one-sided rfft bins)."""
    import jax.numpy as jnp

    spec = jnp.abs(jnp.fft.rfft(x - jnp.mean(x, -1, keepdims=True))) ** 2
    return jnp.sum(jnp.where(jnp.fft.rfftfreq(x.shape[-1]) / dt > HZ, spec, 0.0), -1), jnp.sum(spec, -1)


def player(config):
    """``play(flat, env_params, keys)``, jitted once: per episode ``(law command, residual command, motor torque)``,
    each (n, steps) N·m, of ``clip(law + r)`` with the parameters ``flat``."""
    import jax
    import jax.numpy as jnp

    from elbow_jax.agents import hybrid

    env = hybrid.make_env(config)
    (law, residual), k = hybrid._parts(config, env), hybrid.n_gains(config)

    def episode(flat, p, key):
        low, high = env.torque_bounds(p)
        k_reset, k_steps = jax.random.split(key)
        obs, state = env.reset(k_reset, p)

        def body(carry, kk):
            obs, state = carry
            u, r = law(flat[:k], obs, p), residual(flat[k:], obs)
            obs, state, _, _, info = env.step_env(kk, state, jnp.clip(u + r, low, high), p)
            return (obs, state), (u[..., 0], r[..., 0], jnp.reshape(info["torque"], (-1,))[0])

        return jax.lax.scan(body, (obs, state), jax.random.split(k_steps, N_STEPS))[1]

    return jax.jit(jax.vmap(episode, (None, None, 0)))


def main(argv=None) -> int:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from elbow_jax.agents import hybrid
    from elbow_jax.env import suite_families as suite

    p = bench.parse_args(sys.argv[1:] if argv is None else argv)
    start, log = time.perf_counter(), {}
    base = bench.train_learner(p, "pid_mlp", p.seeds, None, log)[2]  # the training MDP
    config = log.pop("config")
    k = hybrid.n_gains(config)
    play, keys = player(config), jax.random.split(jax.random.key(EPISODE_SEED), p.patients)
    print(" ".join(sys.argv[1:] if argv is None else argv))
    print("per family: median over episodes of the hybrid / the law alone (same keys) | seeds "
          + " ".join(map(str, log)))
    for fam in bench.FAMILIES:
        cells = {c: [] for c in ("frac", "hf", "all", "r_hf", "law_hf")}
        for seed, flat in log.items():
            alone = jnp.asarray(flat).at[k:].set(0.0)  # the residual's weights zeroed: the law itself
            env_params = base.replace(task=suite.family_distribution(fam))
            u0, _, m0 = play(alone, env_params, keys)
            u1, r1, m1 = play(jnp.asarray(flat), env_params, keys)
            (h0, a0), (h1, a1) = hf_and_all(m0, base.dt), hf_and_all(m1, base.dt)
            rh, uh0, uh1 = hf_and_all(r1, base.dt)[0], hf_and_all(u0, base.dt)[0], hf_and_all(u1, base.dt)[0]
            med = lambda x: float(np.median(np.asarray(x)))
            cells["frac"].append(med(h1 / a1) / med(h0 / a0))  # the suite's medians
            for c, v in (("hf", h1 / h0), ("all", a1 / a0), ("r_hf", rh / h0),
                         ("law_hf", uh1 / uh0)):
                cells[c].append(med(v))
        print(f"{fam:15s} " + " | ".join(f"{c} " + " ".join(f"{v:.3f}" for v in vals) for c, vals in cells.items()),
              flush=True)
    print(f"wall {time.perf_counter() - start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
