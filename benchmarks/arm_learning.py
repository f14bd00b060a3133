"""Learned joint-space reaching on the two-joint arm against trajopt's per-subject oracle (issue 12's target).

Task: ``ArmEnvParams(task=0, random_subject=True)``: a joint target drawn uniformly in
[0, π/2] x [0.2, 2.0] rad, a subject drawn per episode (body mass 50-100 kg, height
1.5-1.95 m, Winter's segments), start at rest at q = (0, 0.1) rad, 200 steps of 0.01 s,
reward -‖e‖² - 1e-4 ‖τ‖², torques within ±(30, 15) N·m. Every figure is the discounted
cost (γ = 0.99) of one episode, ``arm.baselines.arm_metrics``.

- Held-out episodes: ``--episodes`` resets from ``HELD_OUT_SEED`` (the learners never train on
  these keys); a further ``VALIDATION`` set picks, per run, between the learner's ``best``
  (its in-scan greedy evaluation, one episode) and ``final`` parameters.
- Oracle: ``arm.baselines.arm_trajopt`` per episode (L-BFGS over the open-loop torques of
  that subject and target, warm-started from LQR, ``--oracle-iters`` iterations), vmapped in
  chunks, on the first ``--oracle-episodes`` held-out episodes. The cost ratio of a controller
  is its cost over the oracle's on the same episode; median and 95th percentile.
- Baselines on the same episodes, each with the episode's true arm: computed torque, PD +
  gravity compensation, discounted LQR about the target.
- Learners (SAC, TD3, PPO with the continuous head): one jitted ``train``; compile time apart
  (``lower().compile()``); training wall time and the process's CPU time (one XLA thread,
  ``PJRT_NPROC=1``: the CPU time is what the run takes on one idle core). The first learner
  of ``--learners`` (PPO, the fastest to learn in a first look) runs ``--seeds`` seeds (one compile
  for all: the compile column is ~0 after the first), the others one.

    python benchmarks/arm_learning.py               # all of it (long under load)
    python benchmarks/arm_learning.py --quick       # small budgets, to check it runs
"""

from __future__ import annotations

import os

os.environ.setdefault("PJRT_NPROC", "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results" / "arm_learning.md"
HELD_OUT_SEED, VALIDATION_SEED, VALIDATION = 777_001, 555_001, 64
GAMMA = 0.99
TASK = dict(task=0, random_subject=True, body_mass_range=(50.0, 100.0), height_range=(1.5, 1.95))

# Settings per learner (the env fields come from TASK; the horizon is steps_per_episode = 200).
LEARNERS = {
    "ppo": (dict(hidden=(64, 64), discrete=False, n_envs=512, rollout_steps=20, n_epochs=4, n_minibatches=8,
                 n_episodes=300, steps_per_episode=200, eval_every=50),
            dict(lr=1e-3, gamma=0.99, gae_lambda=0.95, ent_coef=0.0, init_log_std=0.0)),
    "sac": (dict(hidden=(64, 64), n_envs=16, buffer_size=200_000, batch_size=128, learning_starts=2_000,
                 n_episodes=150, steps_per_episode=200, eval_every=10),
            dict(lr=1e-3, gamma=0.99, tau=0.005)),
    "td3": (dict(hidden=(64, 64), n_envs=16, buffer_size=200_000, batch_size=128, learning_starts=2_000,
                 n_episodes=150, steps_per_episode=200, eval_every=10),
            dict(lr_actor=1e-3, lr_critic=1e-3, gamma=0.99, tau=0.005, expl_noise=0.2, expl_noise_decay=0.98)),
}
QUICK_EPISODES = {"ppo": 10, "sac": 4, "td3": 4}


def load() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "load unknown"


def env_params():
    from elbow_jax.arm.env import ArmEnvParams

    return ArmEnvParams(**TASK).validate()


def costs_of(policy, params, keys):
    """Discounted cost (γ = 0.99) of ``policy`` on the reset of every key, ``(n,)``."""
    import jax

    from elbow_jax.arm import baselines as arm_ctl

    run = lambda k: arm_ctl.arm_metrics(arm_ctl.arm_rollout(policy, params, k), GAMMA)["discounted_cost"]
    return np.asarray(jax.jit(jax.vmap(run))(keys))


def oracle_costs(params, keys, n_iter: int, chunk: int = 16):
    """trajopt's cost per episode, ``(n,)``, and the seconds it took (compile included)."""
    import jax

    from elbow_jax.arm import baselines as arm_ctl

    steps = int(params.max_steps_in_episode)
    fn = jax.jit(jax.vmap(lambda k: arm_ctl.arm_trajopt(params, k, GAMMA, steps, n_iter)[1]))
    t0, out = time.perf_counter(), []
    for i in range(0, len(keys), chunk):
        part = keys[i:i + chunk]
        pad = chunk - len(part)
        if pad:
            part = np.concatenate([part, np.repeat(part[-1:], pad, 0)])
        out.append(np.asarray(fn(part))[:chunk - pad])
        print(f"  oracle {min(i + chunk, len(keys))}/{len(keys)} ({time.perf_counter() - t0:.0f} s)", flush=True)
    return np.concatenate(out), time.perf_counter() - t0


_COMPILED = {}


def train_one(name, cfg_kw, hp_kw, seed):
    """Train ``name`` once; ``(train_state, config, hparams, compile_s, wall_s, cpu_s)``."""
    import jax

    from elbow_jax import agents

    learner = agents.get(name)
    config = learner.config(env="arm", **cfg_kw)
    hp = learner.make_hparams(config, **hp_kw, **TASK)
    key = jax.random.PRNGKey(seed)
    t = time.perf_counter()
    cache_key = (name, config)
    if cache_key not in _COMPILED:  # one compile per learner: seeds are an argument
        _COMPILED[cache_key] = jax.jit(learner.make_train(config)[0]).lower(key, hp).compile()
    compiled = _COMPILED[cache_key]
    compile_s = time.perf_counter() - t
    t, c = time.perf_counter(), time.process_time()
    ts, hist = compiled(key, hp)
    jax.block_until_ready(ts)
    return learner, ts, config, hp, hist, compile_s, time.perf_counter() - t, time.process_time() - c


def evaluate_run(learner, ts, config, params, val_keys, keys):
    """The held-out costs of the better of ``best``/``final`` on the validation episodes."""
    picks = {}
    for which in ("best", "final"):
        pol = learner.policy(ts, config, which)
        picks[which] = (float(np.median(costs_of(pol, params, val_keys))), pol)
    which = min(picks, key=lambda w: picks[w][0])
    return which, costs_of(picks[which][1], params, keys)


def ratio_stats(costs, oracle):
    r = costs[: len(oracle)] / oracle
    return float(np.median(r)), float(np.percentile(r, 95))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="small budgets and few episodes")
    ap.add_argument("--episodes", type=int, default=1000, help="held-out episodes [1000]")
    ap.add_argument("--oracle-episodes", type=int, default=64, help="held-out episodes with the oracle [64]")
    ap.add_argument("--oracle-iters", type=int, default=100, help="trajopt L-BFGS iterations [100]")
    ap.add_argument("--learners", default="ppo,sac,td3")
    ap.add_argument("--seeds", type=int, default=3, help="seeds of the first learner [3]")
    ap.add_argument("--n-episodes", default="", metavar="NAME=N,...",
                    help="override a learner's n_episodes (its training budget), e.g. sac=600")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    for item in filter(None, args.n_episodes.split(",")):
        name, n = item.split("=")
        LEARNERS[name] = ({**LEARNERS[name][0], "n_episodes": int(n)}, LEARNERS[name][1])
    if args.quick:
        args.episodes, args.oracle_episodes, args.oracle_iters, args.seeds = 64, 16, 30, 2

    import jax

    from elbow_jax import io
    from elbow_jax.arm import baselines as arm_ctl

    print(load(), flush=True)
    params = env_params()
    keys = np.asarray(jax.random.split(jax.random.PRNGKey(HELD_OUT_SEED), args.episodes))
    val_keys = np.asarray(jax.random.split(jax.random.PRNGKey(VALIDATION_SEED), VALIDATION))
    n_or = min(args.oracle_episodes, args.episodes)

    oracle, oracle_s = oracle_costs(params, keys[:n_or], args.oracle_iters)
    load_oracle = load()
    print(f"oracle: {n_or} episodes in {oracle_s:.0f} s; median cost {np.median(oracle):.3f}; {load_oracle}", flush=True)
    baselines = {"computed torque (ω 10 rad/s, ζ 1)": arm_ctl.computed_torque(),
                 "PD + gravity (Kp 60/20, Kd 8/2)": arm_ctl.pd_gravity(), "LQR (discounted, γ 0.99)": arm_ctl.lqr(GAMMA)}
    base = {k: costs_of(p, params, keys) for k, p in baselines.items()}
    zero = costs_of(arm_ctl.open_loop(np.zeros((int(params.max_steps_in_episode), 2), np.float32)), params, keys)
    for k, c in base.items():
        print(f"{k}: ratio median/p95 {ratio_stats(c, oracle)}", flush=True)

    runs = []  # (name, seed, which, costs, compile_s, wall_s, cpu_s, load)
    names = args.learners.split(",")
    plan = [(names[0], seed) for seed in range(args.seeds)] + [(n, 0) for n in names[1:]]
    for name, seed in plan:  # the first learner (PPO, the expected winner: fastest in a first look) gets every seed
        cfg_kw, hp_kw = LEARNERS[name]
        if args.quick:
            cfg_kw = {**cfg_kw, "n_episodes": QUICK_EPISODES[name]}
        learner, ts, config, hp, hist, comp, wall, cpu = train_one(name, cfg_kw, hp_kw, seed)
        which, c = evaluate_run(learner, ts, config, hp.env, val_keys, keys)
        runs.append((name, seed, which, c, comp, wall, cpu, load()))
        print(f"{name} seed {seed}: compile {comp:.0f} s, train {wall:.0f} s wall / {cpu:.0f} s CPU, {which}: "
              f"ratio median/p95 {ratio_stats(c, oracle)}; {runs[-1][-1]}", flush=True)
        partial = report(args, params, oracle, oracle_s, load_oracle, base, zero, runs, winner_of(runs, oracle))
        io.write_text_atomic(args.out, partial)  # a partial table survives an interrupted run
    winner = winner_of(runs, oracle)

    text = report(args, params, oracle, oracle_s, load_oracle, base, zero, runs, winner)
    io.write_text_atomic(args.out, text)
    print(text)
    return 0


def winner_of(runs, oracle):
    """The learner with the lowest median ratio over its seeds' medians."""
    by = {}
    for r in runs:
        by.setdefault(r[0], []).append(ratio_stats(r[3], oracle)[0])
    return min(by, key=lambda n: float(np.median(by[n])))


def report(args, params, oracle, oracle_s, load_oracle, base, zero, runs, winner) -> str:
    import jax

    n_or = len(oracle)
    lqr = base["LQR (discounted, γ 0.99)"]
    rows = ["| controller | training (s, wall / CPU) | compile (s) | cost ratio vs oracle, median | p95 | "
            f"cost ratio vs LQR ({args.episodes} episodes), median | discounted cost, median |",
            "|---|---|---|---|---|---|---|",
            f"| trajopt oracle (L-BFGS {args.oracle_iters} it., per episode) | - | - | 1 | 1 | - | {np.median(oracle):.3f} |"]
    for k, c in base.items():
        m, p = ratio_stats(c, oracle)
        rows.append(f"| {k} | - | - | {m:.4f} | {p:.4f} | {np.median(c / lqr):.4f} | {np.median(c):.3f} |")
    m, p = ratio_stats(zero, oracle)
    rows.append(f"| zero torque | - | - | {m:.2f} | {p:.2f} | {np.median(zero / lqr):.2f} | {np.median(zero):.3f} |")
    for name, seed, which, c, comp, wall, cpu, _ in runs:
        m, p = ratio_stats(c, oracle)
        rows.append(f"| {name} seed {seed} ({which} params) | {wall:.0f} / {cpu:.0f} | {comp:.0f} | {m:.4f} | "
                    f"{p:.4f} | {np.median(c / lqr):.4f} | {np.median(c):.3f} |")
    win = [r for r in runs if r[0] == winner]
    meds = np.array([ratio_stats(r[3], oracle)[0] for r in win])
    cpus = np.array([r[6] for r in win])
    met = bool(np.all(meds <= 1.10)) and bool(np.all(cpus <= 120))
    settings = "\n".join(f"- `{n}`: Config {LEARNERS[n][0]}, HParams {LEARNERS[n][1]}" for n in LEARNERS)
    loads = "\n".join(f"- {n} seed {s}: {ld}" for n, s, _, _, _, _, _, ld in runs)
    return f"""# Learned joint-space reaching on the two-joint arm vs the trajopt oracle

`python benchmarks/arm_learning.py{' --quick' if args.quick else ''}` ({time.strftime('%Y-%m-%d %H:%M')}, {platform.processor() or platform.machine()},
{os.cpu_count()} cores, jax {jax.__version__}, PJRT_NPROC={os.environ.get('PJRT_NPROC')}).

Task: joint-space reach, subjects drawn per episode (body mass 50-100 kg, height 1.5-1.95 m),
targets in [0, π/2] x [0.2, 2.0] rad, 200 steps of 0.01 s, reward -‖e‖² - 1e-4‖τ‖², γ = 0.99.
{args.episodes} held-out episodes (seed {HELD_OUT_SEED}); the oracle (trajopt per episode) on the first
{n_or} of them, {oracle_s:.0f} s for all ({load_oracle}). Ratios vs the oracle are over those {n_or}
episodes; ratios vs LQR over all {args.episodes}.

{chr(10).join(rows)}

Winner: **{winner}**, {len(win)} seed(s): median cost ratio vs oracle per seed {', '.join(f'{v:.4f}' for v in meds)}
(mean {meds.mean():.4f}); training CPU time per seed {', '.join(f'{v:.0f}' for v in cpus)} s.
Target (median within 10 % of the oracle, trained in <= 2 min): **{'met' if met else 'not met'}**.

Training time: the compiled `train` call alone (compile apart); "CPU" is the process's CPU time with one
XLA thread, what the run takes on one idle core; the wall time is inflated by the machine's load:
{loads}

Settings:
{settings}
"""


if __name__ == "__main__":
    sys.exit(main())
