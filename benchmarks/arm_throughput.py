"""ArmEnv throughput against the number of vmapped envs, beside MuJoCo on the same arm.

The JAX harness is ``env_throughput.jax_runner`` (one jitted ``lax.scan`` of the vmapped
gymnax ``step`` with auto-reset, per-env keys and actions drawn up front; compile time
by ``lower().compile()`` apart; best of ``--repeats`` calls after a warm-up). Rows: the
default task (joint reach, fixed subject) at 1 to 16,384 envs, and at 16,384 envs the
generic path (task drawn per episode, subject drawn per episode: minimum-jerk inverse
kinematics every step).

Peers in the same run: MuJoCo (CPU) on the MJCF of ``elbow_jax.arm.mjcf`` at the env's
dt = 0.01 s as one step (RK4, timestep 0.01, comparable accuracy) through
``mujoco.rollout`` over a batch with all threads, and a Python loop of ``mj_step``
(one env). MuJoCo MJX is reported when ``mujoco.mjx`` imports.

    python benchmarks/arm_throughput.py            # ~2 min on 2 cores
    python benchmarks/arm_throughput.py --quick
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from _common import RESULTS_DIR, write_atomic  # noqa: E402
from env_throughput import jax_runner, steps_for, time_jax  # noqa: E402

SIZES = (1, 256, 4096, 16384)


def jax_rows(sizes, repeats, budget):
    from elbow_jax.arm.env import ArmEnv

    env = ArmEnv()
    default = env.default_params
    generic = default.replace(task=-1, random_subject=True)
    cases = [(f"ArmEnv joint reach, {n:,} env{'s' * (n > 1)}", default, n) for n in sizes]
    cases.append((f"ArmEnv random task + subject, {sizes[-1]:,} envs", generic, sizes[-1]))
    rows = []
    for name, params, n in cases:
        n_steps = steps_for(n, budget)
        compiled, compile_s = jax_runner(env.step, env.reset, params, n, n_steps, env.num_actions)
        wall, _ = time_jax(compiled, repeats)
        rows.append((name, compile_s, n * n_steps / wall))
        print(f"{name}: {n * n_steps / wall:,.0f} steps/s (compile {compile_s:.1f} s)", flush=True)
    return rows


def mujoco_rows(n_batch, n_steps, repeats):
    try:
        import mujoco
        from mujoco import rollout
    except ImportError:
        return [("MuJoCo: not installed", float("nan"), float("nan"))]
    from elbow_jax.arm import mjcf as arm_mjcf
    from elbow_jax.arm import ArmParams

    model = arm_mjcf.model(ArmParams(), timestep=0.01)
    rows = []
    # Python loop of mj_step, one env
    d = mujoco.MjData(model)
    ctrl = np.random.default_rng(0).uniform(-1, 1, (2000, 2)) * [30.0, 15.0]
    best = np.inf
    for _ in range(repeats):
        mujoco.mj_resetData(model, d)
        t = time.perf_counter()
        for u in ctrl:
            d.ctrl[:] = u
            mujoco.mj_step(model, d)
        best = min(best, time.perf_counter() - t)
    rows.append(("MuJoCo mj_step, Python loop, 1 env", float("nan"), len(ctrl) / best))
    # mujoco.rollout: a batch of envs, open-loop controls, all cores
    nthread = os.cpu_count() or 1
    datas = [mujoco.MjData(model) for _ in range(nthread)]
    state = np.zeros((n_batch, mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_FULLPHYSICS)))
    controls = np.random.default_rng(1).uniform(-1, 1, (n_batch, n_steps, 2)) * [30.0, 15.0]
    best = np.inf
    for _ in range(repeats + 1):
        t = time.perf_counter()
        rollout.rollout(model, datas, state, controls, persistent_pool=True)
        best = min(best, time.perf_counter() - t)
    rows.append((f"MuJoCo rollout, {n_batch:,} envs, {nthread} threads", float("nan"), n_batch * n_steps / best))
    try:
        import mujoco.mjx  # noqa: F401
        rows.append(("MuJoCo MJX: importable but not run here", float("nan"), float("nan")))
    except ImportError:
        rows.append(("MuJoCo MJX: not installed (mujoco-mjx not importable)", float("nan"), float("nan")))
    for r in rows:
        print(f"{r[0]}: {r[2]:,.0f} steps/s", flush=True)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="sizes up to 4,096, fewer steps")
    ap.add_argument("--repeats", type=int, default=3, help="timed calls, best kept [3]")
    args = ap.parse_args(argv)
    sizes = SIZES[:3] if args.quick else SIZES
    budget = 400_000 if args.quick else 3_000_000
    load_before = os.getloadavg()
    rows = jax_rows(sizes, args.repeats, budget)
    rows += mujoco_rows(1024 if args.quick else 4096, 200, args.repeats)
    load_after = os.getloadavg()
    import jax

    uptime = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    lines = [
        "# ArmEnv throughput",
        "",
        f"jax {jax.__version__}, {os.cpu_count()} CPUs; load average (1, 5, 15 min) before "
        f"{tuple(round(v, 2) for v in load_before)}, after {tuple(round(v, 2) for v in load_after)}; "
        f"`uptime`: {uptime}",
        "",
        "| contender | compile (s) | steps/s |",
        "|---|---|---|",
    ]
    for name, compile_s, rate in rows:
        c = "-" if np.isnan(compile_s) else f"{compile_s:.1f}"
        r = "-" if np.isnan(rate) else f"{rate:,.0f}"
        lines.append(f"| {name} | {c} | {r} |")
    text = "\n".join(lines) + "\n"
    RESULTS_DIR.mkdir(exist_ok=True)
    write_atomic(RESULTS_DIR / "arm_throughput.md", text)
    print(text)


if __name__ == "__main__":
    main()
