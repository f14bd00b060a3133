"""MyoSuite's elbow pose task, side by side: MyoSuite + Stable-Baselines3 PPO against the JAX muscle elbow + our PPO.

The task is ``myoElbowPose1D6MRandom-v0`` (MyoSuite 3.0) and its twin :class:`elbow_jax.env.muscle_pose.MusclePoseEnv`
(MuJoCo's curves, paths, inertia and joint limits read from the same XML; see that module for the definition).

1. **Env throughput.** MyoSuite's env with uniform random actions on one core (steps/s, resets included) against the
   JAX env stepping ``--n-envs`` envs with uniform random actions and its auto-reset in one ``lax.scan`` (steps/s
   after compilation, compile time apart, kernels per step from the optimized HLO), three ways: ``vmap`` (the
   per-env ``MusclePoseEnv.step`` vmapped; the first size only), ``batch`` (``MusclePoseBatch``, the same step
   muscle-major, one device) and ``sharded`` (``MusclePoseBatch`` over one host device per core), the batch rows
   with each ``--lengths`` model (``table``: the env's, gathered; ``piecewise``: gather-free polynomials, within
   1e-5 rad of MuJoCo, see ``benchmarks/muscle_pose_lengths.py``; ``piecewise-shared``: the same polynomials with
   each path shape evaluated once, ``MusclePoseBatch(shared_paths=True)``) and each ``--integrator`` (``rk4``, the
   default: RK4 in 4 substeps; ``euler``: ``MusclePoseEnv(integrator="euler")``, MuJoCo's own Euler in ten 2 ms
   steps, see ``benchmarks/muscle_pose_integrator.py``). The JAX rows
   run in a child process started with ``--xla_force_host_platform_device_count`` = the cores
   (``benchmarks/muscle_pose_throughput.py``, which also runs alone, without MyoSuite).
2. **Wall time to the same success rate.** SB3's PPO with its default hyperparameters (``PPO("MlpPolicy", env)``:
   2048 steps per rollout, batch 64, 10 epochs, lr 3e-4, 64-64 tanh; MyoSuite publishes no SB3 settings for
   this task) trains for ``--sb3-steps`` env steps per seed; every ``--eval-every`` steps its deterministic policy
   is scored on ``--eval-episodes`` episodes by MyoSuite's success (solved on more than 5 of the 100 steps). Our
   PPO (continuous head, settings in :func:`our_config`) then trains on the JAX env, scored the same way after
   every chunk of iterations, until it reaches SB3's final success rate (the mean over SB3's seeds) or its budget.
   Wall times exclude the evaluations on both sides; ours exclude compilation, which is reported apart. The
   headline ratio is SB3's wall time to first reach its final success rate over ours to reach it (the ratio
   against SB3's whole budget is reported beside it).
3. A like-for-like check of the dynamics: one episode of random then constant excitations from the same state in
   both envs, max |θ| difference (with ``--throughput-only``, one per ``--integrator``).

    python benchmarks/myosuite_pose.py [--quick] [--sb3-steps 100000] [--sb3-seeds 3] [--seeds 5]
    python benchmarks/myosuite_pose.py --throughput-only [--n-envs 4096,16384,65536] [--repeats 3] [--lengths ...]
        [--integrator rk4,euler]

Run it under the bench venv (``pip install -e ".[bench]"``, which brings ``myosuite``). Writes
``results/myosuite_pose.json`` atomically; bad flags exit 2.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import muscle_pose_throughput  # noqa: E402
from _common import RESULTS_DIR, OneLineParser, log, machine_info, package_versions  # noqa: E402

TASK = "myoElbowPose1D6MRandom-v0"
HORIZON = 100
SUCCESS_STEPS = 5


def make_myo_env():
    import gymnasium as gym
    import myosuite  # noqa: F401  (registers the tasks)

    return gym.make(TASK)


# --------------------------------------------------------------------------- 1. throughput

def myosuite_throughput(n_steps: int, seed: int = 0) -> dict:
    """MyoSuite env steps/s with uniform random actions on one core (resets on episode ends included)."""
    env = make_myo_env()
    env.reset(seed=seed)
    env.action_space.seed(seed)
    start = time.perf_counter()
    for _ in range(n_steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    wall = time.perf_counter() - start
    return {"steps": n_steps, "wall_s": wall, "steps_per_s": n_steps / wall}


# --------------------------------------------------------------------------- 2a. SB3 PPO on MyoSuite

def myo_success_rate(predict, n_episodes: int, seed0: int = 10_000) -> float:
    """MyoSuite's success rate of ``predict(obs) -> action`` over ``n_episodes`` episodes (seeds ``seed0 + i``)."""
    env = make_myo_env()
    wins = 0
    for i in range(n_episodes):
        obs, _ = env.reset(seed=seed0 + i)
        solved, done = 0, False
        while not done:
            obs, _, terminated, truncated, info = env.step(predict(obs))
            solved += int(info["solved"])
            done = terminated or truncated
        wins += solved > SUCCESS_STEPS
    return wins / n_episodes


def sb3_run(seed: int, total_steps: int, eval_every: int, eval_episodes: int) -> dict:
    """SB3 PPO (defaults) on MyoSuite's env: the success-rate curve against training wall time (evals excluded)."""
    import torch

    torch.set_num_threads(1)
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback

    curve = []

    class Evaluate(BaseCallback):
        def __init__(self):
            super().__init__()
            self.eval_s, self.next_eval, self.start = 0.0, eval_every, time.perf_counter()

        def record(self):
            t0 = time.perf_counter()
            train_s = t0 - self.start - self.eval_s
            rate = myo_success_rate(lambda o: self.model.predict(o, deterministic=True)[0], eval_episodes)
            self.eval_s += time.perf_counter() - t0
            curve.append({"env_steps": int(self.num_timesteps), "wall_s": train_s, "success_rate": rate})

        def _on_step(self) -> bool:
            if self.num_timesteps >= self.next_eval:
                self.next_eval += eval_every
                self.record()
            return True

    model = PPO("MlpPolicy", make_myo_env(), seed=seed, device="cpu", verbose=0)
    callback = Evaluate()
    model.learn(total_timesteps=total_steps, callback=callback)
    if not curve or curve[-1]["env_steps"] < model.num_timesteps:
        callback.record()
    return {"seed": seed, "env_steps": int(model.num_timesteps), "train_wall_s": curve[-1]["wall_s"],
            "eval_s": callback.eval_s, "final_success_rate": curve[-1]["success_rate"], "curve": curve}


# --------------------------------------------------------------------------- 2b. our PPO on the JAX env

def our_config(max_iters: int):
    """Our PPO on the JAX env: continuous head, 256 envs x 16 steps, 4 epochs x 8 minibatches, lr 3e-4 annealed
    over ``max_iters`` iterations, no entropy bonus, 100-step episodes."""
    from elbow_jax.agents import ppo

    cfg = ppo.PPOConfig(env="muscle_pose", discrete=False, n_envs=256, rollout_steps=16, n_epochs=4,
                        n_minibatches=8, n_episodes=max_iters, steps_per_episode=HORIZON, eval_every=max_iters,
                        eval_episodes=16)
    return cfg, ppo.make_hparams(cfg, lr=3e-4, ent_coef=0.0)


def compile_ours(max_iters: int, chunk: int, eval_episodes: int) -> dict:
    """Our PPO's programs compiled once for every seed: ``init``, ``chunk`` iterations, the success rate."""
    import jax

    from elbow_jax.agents import ppo
    from elbow_jax.agents.ppo_heads import make_heads
    from elbow_jax.env.muscle_pose import MusclePoseEnv, success_rate

    cfg, hp = our_config(max_iters)
    _, init, run = ppo.make_train(cfg)
    heads, env = make_heads(cfg), MusclePoseEnv()
    keys = jax.random.split(jax.random.PRNGKey(10_000), eval_episodes)
    start = time.perf_counter()
    init_c = jax.jit(init).lower(jax.random.PRNGKey(0), hp).compile()
    ts = init_c(jax.random.PRNGKey(0), hp)
    run_c = jax.jit(run, static_argnums=3).lower(ts, hp, 0, chunk).compile()
    rate = jax.jit(lambda p: success_rate(env, lambda o: heads.greedy(p, o, hp.env), hp.env, keys))
    return {"cfg": cfg, "hp": hp, "init": init_c, "run": run_c, "rate": rate.lower(ts.params).compile(),
            "compile_s": time.perf_counter() - start, "chunk": chunk, "max_iters": max_iters}


def our_run(seed: int, target: float, prog: dict) -> dict:
    """Our PPO until its greedy success rate reaches ``target`` (or the budget): wall time without compilation."""
    import jax

    cfg, hp, chunk = prog["cfg"], prog["hp"], prog["chunk"]
    start = time.perf_counter()
    ts = jax.block_until_ready(prog["init"](jax.random.PRNGKey(seed), hp))  # the stagger warm-up counts
    wall = time.perf_counter() - start
    curve = [{"iterations": 0, "env_steps": 0, "wall_s": wall, "success_rate": float(prog["rate"](ts.params))}]
    it = 0
    while curve[-1]["success_rate"] < target and it < prog["max_iters"]:
        start = time.perf_counter()
        ts, _ = prog["run"](ts, hp, it)
        jax.block_until_ready(ts)
        wall += time.perf_counter() - start
        it += chunk
        curve.append({"iterations": it, "env_steps": it * cfg.n_envs * cfg.rollout_steps, "wall_s": wall,
                      "success_rate": float(prog["rate"](ts.params))})
    reached = curve[-1]["success_rate"] >= target
    return {"seed": seed, "reached": reached, "time_to_target_s": wall if reached else None, "curve": curve}


# --------------------------------------------------------------------------- 3. dynamics check

def dynamics_check(seed: int = 3, integrator: str = "rk4") -> dict:
    """Max |θ| and activation differences (rad, -) over one 100-step episode, same start and actions."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from elbow_jax.env.muscle_pose import MusclePoseEnv, MusclePoseState, N_MUSCLES

    myo = make_myo_env()
    obs, _ = myo.reset(seed=seed)
    env = MusclePoseEnv(integrator=integrator)
    params = env.default_params
    state = MusclePoseState(x=jnp.concatenate([jnp.array([obs[0], 0.0]), jnp.zeros(N_MUSCLES)]),
                            target_rad=jnp.asarray(obs[0] + obs[2]), time=jnp.int32(0))
    step = jax.jit(env.step_env)
    rng = np.random.default_rng(seed)
    d_theta, d_act = 0.0, 0.0
    for k in range(HORIZON):
        a = rng.uniform(-1, 1, N_MUSCLES).astype(np.float32) if k < HORIZON // 2 else np.float32([1, 1, 1, -1, -1, -1])
        obs, *_ = myo.step(a)
        ours, state, *_ = step(None, state, jnp.asarray(a), params)
        d_theta = max(d_theta, abs(float(ours[0]) - float(obs[0])))
        d_act = max(d_act, float(np.max(np.abs(np.asarray(ours[3:]) - obs[3:]))))
    return {"integrator": integrator, "max_theta_diff_rad": d_theta, "max_activation_diff": d_act,
            "actions": "50 uniform random steps then 50 steps of full triceps, no flexors"}


# --------------------------------------------------------------------------- the run

def parse(argv):
    p = OneLineParser(description="MyoSuite's elbow pose task: SB3 PPO on MyoSuite against our PPO on the JAX env")
    p.add_argument("--quick", action="store_true", help="a smoke run: small budgets, 1 SB3 seed, 2 of ours")
    p.add_argument("--sb3-steps", type=int, default=None, help="SB3 env steps per seed (default 100000; quick 20000)")
    p.add_argument("--sb3-seeds", type=int, default=None, help="default 3 (quick 1)")
    p.add_argument("--seeds", type=int, default=None, help="our seeds (default 5; quick 2)")
    p.add_argument("--eval-every", type=int, default=None, help="SB3 env steps between evaluations (default 4096: two rollouts)")
    p.add_argument("--eval-episodes", type=int, default=None, help="episodes per evaluation (default 50)")
    p.add_argument("--max-iters", type=int, default=200, help="our PPO's budget in iterations (4096 steps each)")
    p.add_argument("--chunk", type=int, default=2, help="our iterations between evaluations")
    p.add_argument("--n-envs", default="4096,16384,65536",
                   help="JAX env counts for the throughput, comma-separated (the vmapped row at the first only)")
    p.add_argument("--repeats", type=int, default=3, help="timed runs per JAX throughput row (median)")
    p.add_argument("--lengths", default="table,piecewise",
                   help="the batch rows' length models, comma-separated (table, piecewise, piecewise-shared)")
    p.add_argument("--integrator", default="rk4",
                   help="the JAX env's integrators for the throughput rows, comma-separated (rk4, euler)")
    p.add_argument("--throughput-only", action="store_true", help="only the dynamics check and the throughput rows")
    p.add_argument("--myo-steps", type=int, default=None, help="MyoSuite throughput steps (default 5000)")
    p.add_argument("--out", type=Path, default=RESULTS_DIR / "myosuite_pose.json")
    a = p.parse_args(argv)
    quick = a.quick
    defaults = {"sb3_steps": (100_000, 20_000), "sb3_seeds": (3, 1), "seeds": (5, 2), "eval_every": (4096, 4096),
                "eval_episodes": (50, 20), "myo_steps": (5_000, 1_000)}
    for name, (full, small) in defaults.items():
        if getattr(a, name) is None:
            setattr(a, name, small if quick else full)
    for name in ("sb3_steps", "sb3_seeds", "seeds", "eval_every", "eval_episodes", "max_iters", "chunk",
                 "myo_steps", "repeats"):
        if getattr(a, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be a positive integer, got {getattr(a, name)}")
    a.n_envs = muscle_pose_throughput.parse_sizes(a.n_envs, p)
    a.lengths = muscle_pose_throughput.parse_lengths(a.lengths, p)
    a.integrator = muscle_pose_throughput.parse_integrators(a.integrator, p)
    return a


def summarize(sb3: list, ours: list, target: float) -> dict:
    import numpy as np

    sb3_wall = float(np.mean([r["train_wall_s"] for r in sb3]))
    first = [next((c["wall_s"] for c in r["curve"] if c["success_rate"] >= target), None) for r in sb3]
    sb3_first = float(np.mean([f for f in first if f is not None])) if any(f is not None for f in first) else None
    times = [r["time_to_target_s"] for r in ours if r["reached"]]
    med = float(np.median(times)) if times else None
    return {"target_success_rate": target, "sb3_mean_train_wall_s": sb3_wall, "sb3_first_reach_wall_s": first,
            "sb3_mean_first_reach_wall_s": sb3_first,
            "ours_time_to_target_s": [r["time_to_target_s"] for r in ours],
            "ours_median_time_to_target_s": med, "ours_seeds_reached": len(times),
            "wall_time_ratio": sb3_first / med if med and sb3_first else None,
            "wall_time_ratio_vs_sb3_budget": sb3_wall / med if med else None}


def _versions() -> dict:
    return package_versions(("jax", "jaxlib", "numpy", "torch", "stable-baselines3", "gymnasium", "mujoco", "myosuite",
                             "myo-sim"))


def _args(a) -> dict:
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(a).items()}


def main(argv=None) -> int:
    a = parse(argv)
    from elbow_jax.io import write_json_atomic

    log("dynamics check")
    if a.throughput_only and a.integrator != ("rk4",):
        check = {"by_integrator": [dynamics_check(integrator=k) for k in a.integrator]}
        log("dynamics check: " + ", ".join(f"{c['integrator']} max |Δθ| {c['max_theta_diff_rad']:.2e} rad"
                                           for c in check["by_integrator"]))
    else:
        check = dynamics_check()
    log(f"throughput: MyoSuite {a.myo_steps} steps")
    myo_tp = myosuite_throughput(a.myo_steps)
    jax_rows = muscle_pose_throughput.jax_throughput_rows(a.n_envs, a.repeats, a.quick, a.lengths, a.integrator)
    best = max(jax_rows, key=lambda r: r["steps_per_s"])
    for r in jax_rows:
        r["ratio_to_myosuite"] = r["steps_per_s"] / myo_tp["steps_per_s"]
    by_lengths = {ln: max(r["ratio_to_myosuite"] for r in jax_rows if r["lengths"] == ln)
                  for ln in sorted({r["lengths"] for r in jax_rows})}
    throughput = {"myosuite": myo_tp, "jax": jax_rows,
                  "best": {k: best[k] for k in ("mode", "lengths", "integrator", "n_envs", "steps_per_s")},
                  "ratio": best["steps_per_s"] / myo_tp["steps_per_s"], "ratio_by_lengths": by_lengths,
                  "ratio_by_integrator": {k: max(r["ratio_to_myosuite"] for r in jax_rows if r["integrator"] == k)
                                          for k in a.integrator}}
    print(muscle_pose_throughput.throughput_table(TASK, myo_tp, jax_rows))
    log("best ratio per length model: " + ", ".join(f"{k} {v:,.0f}x" for k, v in by_lengths.items())
        + "; per integrator: " + ", ".join(f"{k} {v:,.0f}x" for k, v in throughput["ratio_by_integrator"].items()))
    if a.throughput_only:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(a.out, {"task": TASK, "machine": machine_info(), "versions": _versions(),
                                  "args": _args(a), "dynamics_check": check, "throughput": throughput})
        log(f"throughput ratio {throughput['ratio']:.0f}x (best row: {best['mode']}, {best['lengths']} lengths, "
            f"{best['integrator']}, "
            f"{best['n_envs']} envs); wrote {a.out}")
        return 0
    sb3 = []
    for seed in range(a.sb3_seeds):
        log(f"SB3 PPO seed {seed}: {a.sb3_steps} steps")
        sb3.append(sb3_run(seed, a.sb3_steps, a.eval_every, a.eval_episodes))
        log(f"  final success {sb3[-1]['final_success_rate']:.2f} after {sb3[-1]['train_wall_s']:.0f} s")
    target = sum(r["final_success_rate"] for r in sb3) / len(sb3)
    log("our PPO: compiling")
    prog = compile_ours(a.max_iters, a.chunk, a.eval_episodes)
    ours = []
    for seed in range(a.seeds):
        log(f"our PPO seed {seed}: to success {target:.2f}")
        ours.append(our_run(seed, target, prog))
        log(f"  reached {ours[-1]['reached']} in {ours[-1]['time_to_target_s']} s")
    result = {"task": TASK, "machine": machine_info(),
              "versions": _versions(), "args": _args(a), "dynamics_check": check, "throughput": throughput,
              "sb3_hyperparameters": "stable_baselines3.PPO('MlpPolicy') defaults", "sb3": sb3, "ours": ours,
              "ours_compile_s": prog["compile_s"], "ours_settings": repr(prog["cfg"]),
              "summary": summarize(sb3, ours, target)}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(a.out, result)
    s = result["summary"]
    print(f"throughput ratio {result['throughput']['ratio']:.0f}x; SB3 success {target:.2f}, first reached in "
          f"{s['sb3_mean_first_reach_wall_s']} s (budget {s['sb3_mean_train_wall_s']:.0f} s); ours median "
          f"{s['ours_median_time_to_target_s']} s ({s['ours_seeds_reached']}/{a.seeds} seeds); "
          f"ratio {s['wall_time_ratio']}")
    log(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
