"""The JAX side of ``benchmarks/myosuite_pose.py``'s env throughput: MyoSuite's elbow pose task on the JAX muscle
elbow, stepped three ways, steps/s after compilation (apart) and kernels per step (issue 21, item 7).

Rows: ``vmap`` (``jax.vmap`` of ``MusclePoseEnv.step``; the first size only), ``batch``
(:class:`~elbow_jax.env.muscle_pose_batch.MusclePoseBatch`, one device) and ``sharded`` (that, over every host
device), the batch rows with each of ``--lengths``: ``table`` (the env's default, MuJoCo's tabulated lengths
gathered) and ``piecewise`` (``MusclePoseBatch(..., lengths="piecewise")``: the gather-free piecewise polynomials,
validated against MuJoCo by ``benchmarks/muscle_pose_lengths.py``) and ``piecewise-shared`` (the same polynomials,
each path shape evaluated once, ``shared_paths=True``: fewer kernels, to measure against), and each of
``--integrator`` (``rk4``, the default: RK4 in 4 substeps of 5 ms, 16 derivative evaluations a step; ``euler``:
``MusclePoseEnv(integrator="euler")``, MuJoCo's own Euler in ten 2 ms steps, 10 evaluations, validated by
``benchmarks/muscle_pose_integrator.py``); uniform random actions and the auto-reset in
the timed loop (every row but ``--quick`` runs at least one episode end). Run alone it needs no MyoSuite; ``myosuite_pose.py`` starts it as a child with one host device per
core and puts MyoSuite's row beside it.

    XLA_FLAGS=--xla_force_host_platform_device_count=2 python benchmarks/muscle_pose_throughput.py [--n-envs 4096,16384]

Prints the table (or, with ``--json``, the rows as one JSON line); nothing is written; bad flags exit 2.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import OneLineParser, log  # noqa: E402

THROUGHPUT_MODES = ("vmap", "batch", "sharded")
LENGTH_MODELS = ("table", "piecewise", "piecewise-shared")
INTEGRATORS = ("rk4", "euler")


def _kernels_per_step(compiled) -> int:
    """Kernels XLA:CPU launches in the rollout's step loop (its body and the loops nested in it, each once)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("hlo_fusions", Path(__file__).resolve().parent / "hlo_fusions.py")
    hf = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(hf)
    comps = hf.parse_computations(compiled.as_text())
    entry = next(c for c in comps if c.startswith("main"))
    bodies = [name for how, name in hf.children(comps[entry]) if how == "while body"]
    step = max(bodies, key=lambda b: sum(hf.kernels(comps[b]).values()))

    def count(name, seen):
        seen.add(name)
        return sum(hf.kernels(comps.get(name, [])).values()) + sum(
            count(sub, seen) for _, sub in hf.children(comps.get(name, [])) if sub not in seen)

    return count(step, set())


def jax_throughput(n_envs: int, n_steps: int, mode: str, repeats: int = 3, seed: int = 0,
                   lengths: str = "table", integrator: str = "rk4") -> dict:
    """JAX env steps/s: ``n_envs`` envs for ``n_steps`` steps of uniform random actions in one ``lax.scan``, with
    the auto-reset (resets included: every row runs at least one episode end), after compilation (apart).
    ``mode``: ``vmap`` (``jax.vmap`` of ``MusclePoseEnv.step``, per-env keys split every step), ``batch``
    (:class:`~elbow_jax.env.muscle_pose_batch.MusclePoseBatch`, the same step muscle-major) or ``sharded`` (that,
    split over every host device); ``lengths``: the batch's length model (the vmapped env has the table only);
    ``integrator``: the env's (``MusclePoseEnv(integrator=...)``, its default params).
    Wall = median of ``repeats`` runs after a warm-up."""
    import jax
    import numpy as np

    from elbow_jax.env.muscle_pose import N_MUSCLES, MusclePoseEnv
    from elbow_jax.env.muscle_pose_batch import MusclePoseBatch

    env = MusclePoseEnv(integrator=integrator)
    params = env.default_params
    if mode == "vmap":
        reset = lambda k: jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k, n_envs), params)  # noqa: E731
        vstep = jax.vmap(env.step, in_axes=(0, 0, 0, None))
        step = lambda k, s, a: vstep(jax.random.split(k, n_envs), s, a, params)  # noqa: E731
    else:
        batch = MusclePoseBatch(env, n_envs, devices=jax.devices() if mode == "sharded" else None,
                                lengths=lengths.split("-")[0], shared_paths=lengths == "piecewise-shared")
        reset = lambda k: batch.reset(k, params)  # noqa: E731
        step = lambda k, s, a: batch.step(k, s, a, params)  # noqa: E731

    def rollout(key):
        k_reset, k_run = jax.random.split(key)
        _, state = reset(k_reset)

        def body(state, k):
            k_act, k_step = jax.random.split(k)
            action = jax.random.uniform(k_act, (n_envs, N_MUSCLES), minval=-1.0, maxval=1.0)
            obs, state, reward, *_ = step(k_step, state, action)
            return state, reward.sum() + obs.sum()  # the observations are computed, as MyoSuite's step does

        return jax.lax.scan(body, state, jax.random.split(k_run, n_steps))[1].sum()

    start = time.perf_counter()
    compiled = jax.jit(rollout).lower(jax.random.PRNGKey(seed)).compile()
    compile_s = time.perf_counter() - start
    jax.block_until_ready(compiled(jax.random.PRNGKey(seed)))  # warm
    walls = []
    for i in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(compiled(jax.random.PRNGKey(seed + 1 + i)))
        walls.append(time.perf_counter() - start)
    wall = float(np.median(walls))
    return {"mode": mode, "lengths": lengths, "integrator": integrator, "n_envs": n_envs, "steps_per_env": n_steps, "devices": len(jax.devices()) if mode == "sharded" else 1,
            "wall_s": wall, "walls_s": walls, "compile_s": compile_s, "steps_per_s": n_envs * n_steps / wall,
            "kernels_per_step": None if mode == "sharded" else _kernels_per_step(compiled)}


def jax_throughput_rows(sizes, repeats: int, quick: bool, lengths=LENGTH_MODELS, integrators=("rk4",)) -> list:
    """Every JAX throughput row, measured in a child process started with one host device per core
    (``XLA_FLAGS=--xla_force_host_platform_device_count``) so the sharded rows have their devices and the
    caller's JAX (``myosuite_pose.py``'s PPO) keeps XLA's defaults. The vmapped row at the first size only."""
    import json
    import subprocess

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    env = dict(os.environ, XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") +
                                      f" --xla_force_host_platform_device_count={cores}").strip())
    cmd = [sys.executable, str(Path(__file__).resolve()), "--n-envs", ",".join(str(n) for n in sizes),
           "--repeats", str(repeats), "--lengths", ",".join(lengths), "--integrator", ",".join(integrators), "--json"] + (["--quick"] if quick else [])
    out = subprocess.run(cmd, env=env, check=True, stdout=subprocess.PIPE, text=True)  # its log on our stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def measure(sizes, repeats: int, quick: bool, lengths=LENGTH_MODELS, integrators=("rk4",)) -> list:
    """Every row in this process (its JAX as started: the sharded rows use every device it has); the vmapped
    row at the first size with the first integrator only."""
    rows = []
    for i, n in enumerate(sizes):
        n_steps = 50 if quick else (200 if n <= 4096 else 100)  # >= 1 episode end (100 steps) unless quick
        runs = [("vmap", "table", integrators[0])] * (i == 0) + [
            (m, ln, integ) for integ in integrators for ln in lengths for m in THROUGHPUT_MODES[1:]]
        for mode, length_model, integ in runs:
            log(f"throughput: JAX {mode} ({length_model} lengths, {integ}), {n} envs x {n_steps} steps")
            rows.append(jax_throughput(n, n_steps, mode, repeats, lengths=length_model, integrator=integ))
            log(f"  {rows[-1]['steps_per_s']:,.0f} steps/s (compile {rows[-1]['compile_s']:.1f} s apart)")
    return rows


def throughput_table(task: str, myo: dict, rows: list) -> str:
    """The rows as a markdown table (steps/s, x MyoSuite when ``myo`` is given, kernels per step, compile)."""
    lines = ["| env | lengths | integrator | envs | devices | steps/s | x MyoSuite | kernels/step | compile (s) |",
             "|---|---|---|---:|---:|---:|---:|---:|---:|"]
    if myo is not None:
        lines.append(f"| MyoSuite {task}, random actions, 1 core | MuJoCo's | MuJoCo's Euler, 2 ms | 1 | - | "
                     f"{myo['steps_per_s']:,.0f} | 1 | - | - |")
    for r in rows:
        kernels = "-" if r["kernels_per_step"] is None else r["kernels_per_step"]
        ratio = "-" if myo is None else f"{r['steps_per_s'] / myo['steps_per_s']:,.0f}"
        lines.append(f"| JAX {r['mode']} | {r.get('lengths', 'table')} | {r.get('integrator', 'rk4')} | {r['n_envs']:,} | {r['devices']} | {r['steps_per_s']:,.0f} | "
                     f"{ratio} | {kernels} | {r['compile_s']:.1f} |")
    return "\n".join(lines)


def parse_sizes(text: str, parser) -> list:
    """``"4096,16384"`` -> [4096, 16384]; anything else is ``parser.error``'s one line (exit 2)."""
    try:
        sizes = [int(v) for v in str(text).split(",")]
    except ValueError:
        sizes = []
    if not sizes or min(sizes) < 1:
        parser.error(f"--n-envs must be comma-separated positive integers, got {text!r}")
    return sizes


def parse_lengths(text: str, parser) -> tuple:
    """``"table,piecewise"`` -> ("table", "piecewise"); an unknown or empty list is ``parser.error`` (exit 2)."""
    names = tuple(v for v in str(text).split(",") if v)
    if not names or any(v not in LENGTH_MODELS for v in names):
        parser.error(f"--lengths must be comma-separated names from {', '.join(LENGTH_MODELS)}, got {text!r}")
    return names


def parse_integrators(text: str, parser) -> tuple:
    """``"rk4,euler"`` -> ("rk4", "euler"); an unknown or empty list is ``parser.error`` (exit 2)."""
    names = tuple(v for v in str(text).split(",") if v)
    if not names or any(v not in INTEGRATORS for v in names) or len(set(names)) < len(names):
        parser.error(f"--integrator must be comma-separated distinct names from {', '.join(INTEGRATORS)}, got {text!r}")
    return names


def main(argv=None) -> int:
    import json

    p = OneLineParser(description="the JAX env throughput rows of MyoSuite's elbow pose task")
    p.add_argument("--n-envs", default="4096,16384,65536", help="env counts, comma-separated")
    p.add_argument("--repeats", type=int, default=3, help="timed runs per row (median)")
    p.add_argument("--quick", action="store_true", help="50 steps per row (no episode end)")
    p.add_argument("--lengths", default="table,piecewise",
                   help=f"the batch rows' length models, comma-separated ({', '.join(LENGTH_MODELS)})")
    p.add_argument("--integrator", default="rk4",
                   help=f"the env's integrators, comma-separated ({', '.join(INTEGRATORS)})")
    p.add_argument("--json", action="store_true", help="print the rows as one JSON line")
    a = p.parse_args(argv)
    if a.repeats < 1:
        p.error(f"--repeats must be a positive integer, got {a.repeats}")
    rows = measure(parse_sizes(a.n_envs, p), a.repeats, a.quick, parse_lengths(a.lengths, p),
                   parse_integrators(a.integrator, p))
    if a.json:
        print(json.dumps(rows))
    else:
        print(throughput_table("myoElbowPose1D6MRandom-v0", None, rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
