"""Probe a trained replay actor-critic's critics against the truth along its greedy episode (issue 22, item 3).

Trains one seed of ``td3``, ``ddpg`` or ``sac`` with its defaults (or ``--set FIELD=VALUE`` overrides of its
``Config``/``HParams``), plays the greedy actor from the evaluation reset, and prints at a few steps the critics'
``Q_i(s_t, μ(s_t))`` beside the greedy policy's discounted return-to-go (the episode's rewards, then the last
step's reward held for ever: the hold), and the critics' profile over actions ``μ ± 0.1`` at the last state.
For SAC it also prints the actor's std, pre-tanh and in [-1, 1] units, at those steps.

    python benchmarks/td3_probe.py --agent td3 --seed 0
    python benchmarks/td3_probe.py --agent sac --seed 0
    python benchmarks/td3_probe.py --agent td3 --set activation=tanh --set expl_noise=0.45
    python benchmarks/td3_probe.py --agent td3 --seed 2 --set target_rule=mean_std --set n_critics=5
"""

from __future__ import annotations

import argparse
import ast
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import elbow_jax.agents.actor_critic as ac  # noqa: E402
from elbow_jax.agents import sac, td3  # noqa: E402
from elbow_jax.agents.evaluation import EVAL_SEED  # noqa: E402

STEPS_SHOWN = (0, 20, 50, 100, 200, 299)


def parse_sets(mod, items):
    """``(config kwargs, hparams kwargs)`` of ``FIELD=VALUE`` strings; exits 2 on an unknown field."""
    cfg, hp = {}, {}
    for item in items:
        name, _, text = item.partition("=")
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            value = text
        if name in mod.Config.__dataclass_fields__:
            cfg[name] = value
        elif name in mod.HParams.__dataclass_fields__ and name != "env":
            hp[name] = float(value)
        else:
            print(f"td3_probe.py: error: --set {item!r}: no such field", file=sys.stderr)
            sys.exit(2)
    return cfg, hp


def greedy_episode(nets, actor, cfg, hp):
    """Observations ``(T, obs_dim)``, pre-tanh actor outputs ``(T, out)`` and rewards ``(T,)`` of the greedy run
    (one jitted scan: no per-step dispatch or host round trip)."""
    env = nets.env
    low, high = env.torque_bounds(hp.env)

    @jax.jit
    def run(actor):
        obs, state = env.reset(jax.random.PRNGKey(EVAL_SEED), hp.env)

        def body(carry, _):
            obs, state = carry
            tau = ac.scale_action(jnp.tanh(nets.actor_apply(actor, obs)[:1]), low, high)[0]
            next_obs, state, reward = env.step_torque(None, state, tau, hp.env)[:3]
            return (next_obs, state), (obs, reward)

        _, (observations, rewards) = jax.lax.scan(body, (obs, state), None, length=cfg.steps_per_episode)
        return observations, nets.actor_apply(actor, observations), rewards

    observations, outputs, rewards = run(actor)
    return observations, outputs, np.asarray(rewards, np.float64)


def return_to_go(rewards, gamma):
    """Discounted return from each step, the last reward held for ever after the episode."""
    acc, out = rewards[-1] / (1.0 - gamma), np.zeros_like(rewards)
    for k in range(len(rewards) - 1, -1, -1):
        acc = rewards[k] + gamma * acc
        out[k] = acc
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agent", choices=("td3", "ddpg", "sac"), default="td3")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    args = parser.parse_args(argv)
    mod = sac if args.agent == "sac" else td3
    cfg_kw, hp_kw = parse_sets(mod, args.set)
    if args.agent == "ddpg":
        cfg_kw = {"n_critics": 1, "policy_delay": 1, **cfg_kw}
        hp_kw = {"policy_noise": 0.0, **hp_kw}
    cfg = mod.Config(**cfg_kw)
    hp = mod.make_hparams(cfg, **hp_kw)
    start = time.perf_counter()
    ts, hist = jax.block_until_ready(jax.jit(mod.make_train(cfg)[0])(jax.random.PRNGKey(args.seed), hp))
    evals = np.asarray(hist["eval_mste"])
    print(f"{args.agent} seed {args.seed}: trained in {time.perf_counter() - start:.1f} s (compile included); "
          f"last evaluations {np.round(evals[~np.isnan(evals)][-6:], 4)}")
    nets = ac.make_nets(cfg, mod.make_actor)
    obs, out, rewards = greedy_episode(nets, ts.actor, cfg, hp)
    u = jnp.tanh(out[:, :nets.act_dim])
    g, q = return_to_go(rewards, float(hp.gamma)), np.asarray(nets.q_all(ts.critics, obs, u))
    low, high = nets.env.torque_bounds(hp.env)
    torque_nm = np.asarray(ac.scale_action(u, low, high))[:, 0]
    for k in STEPS_SHOWN:
        line = (f"t={k:3d} obs={np.round(np.asarray(obs[k]), 3)} torque={torque_nm[k]:.3f} N·m  "
                f"return-to-go={g[k]:.3f}  Q={np.round(q[:, k], 3)}")
        if args.agent == "sac":
            sd = float(jnp.exp(sac.squash_log_std(out[k, 1])))
            line += f"  std pre-tanh {sd:.3f}, in [-1,1] {sd * (1 - float(u[k, 0]) ** 2):.3f}"
        print(line)
    du = jnp.linspace(-0.1, 0.1, 11)
    profile = np.asarray(nets.q_all(ts.critics, jnp.tile(obs[-1], (11, 1)), u[-1][None] + du[:, None]))
    print("action offsets", np.round(np.asarray(du), 2))
    for i, row in enumerate(profile):
        print(f"Q{i + 1} at the last state", np.round(row, 3))
    if len(profile) > 2:  # an ensemble (target_rule "mean_std"): the actor climbs the critics' mean
        print("mean at the last state", np.round(profile.mean(0), 3), " std", np.round(profile.std(0), 3))


if __name__ == "__main__":
    main()
