"""Where the time of a sweep goes, op by op: the README sweep (16 runs) and one run, at the paper config.

Each case runs in its own process (its own XLA device and thread settings):

- ``sweep``: ``--alpha 1,10 --n-actions 11,21 --seeds 4`` (16 runs), the
  training chunk of :mod:`elbow_jax.cli.sweep` (one episode per call) sharded over
  one XLA host device per usable core;
- ``single``: one run, ``jax.jit`` of the DQN's unbatched ``run``, one-thread
  pools (what ``train.py`` uses);
- layout variants: the sweep on one device; the sweep with all HParams leaves
  batched (``--all-batched``, the behaviour before the grid split);
- precision: the sweep with ``jax_default_matmul_precision=bfloat16``.

Each worker first trains ``--warm`` episodes (learning starts after 1,000
transitions), then times ``--timed`` one-episode chunks (wall and process CPU
seconds), then records one chunk with ``jax.profiler.trace(...,
create_perfetto_trace=True)`` and sums the XLA:CPU thunk events by HLO
instruction (self time: an op's time minus the ops it encloses, such as a
``while`` around its body). The table names each op's HLO opcode from the
optimized module (``compiled.as_text()``; ``--dump DIR`` also writes XLA's
own dump, ``XLA_FLAGS=--xla_dump_to=DIR``). FLOPs: counted analytically per
env step (``benchmarks/sweep_speed_report.py:step_flops``); the reference rate is a
batched matmul of the update's own shapes (runs x 64-row minibatch through the
3-64-64-A network, forward, input gradient and weight gradient), sharded over
the same devices and timed in the same process.

    python benchmarks/profile_sweep.py                 # about 5-10 minutes on 2 cores
    python benchmarks/profile_sweep.py --quick         # tiny config, to check the script

Writes ``benchmarks/results/profile_sweep.md`` (and ``.json``) atomically.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from _common import RESULTS_DIR, emit_json, finish, log, machine_info, package_versions  # noqa: E402
from profile_sweep_report import hlo_opcodes, op_times, render  # noqa: E402

GRID = {"alpha": [1.0, 10.0], "n_actions": [11, 21]}
SEEDS = 4


def _config(args):
    from elbow_jax.agents.dqn import DQNConfig

    if args.quick:
        return DQNConfig(n_episodes=args.warm + args.timed + 1, steps_per_episode=100, learning_starts=200)
    return DQNConfig(n_episodes=args.warm + args.timed + 1)


def _matmul_rate(runs_per_device: int, mesh, hidden=(64, 64), n_out=21, batch=64, dtype="float32") -> float:
    """GFLOP/s of the update's matmuls (forward, input and weight gradients) batched over runs, all devices."""
    import jax
    import jax.numpy as jnp
    from jax.sharding import NamedSharding, PartitionSpec

    widths = (3, *hidden, n_out)
    r = runs_per_device * len(mesh.devices.ravel())
    shard = NamedSharding(mesh, PartitionSpec("runs"))
    dt = jnp.dtype(dtype)
    ws = [jax.device_put(jnp.full((r, i, o), 0.01, dt), shard) for i, o in zip(widths[:-1], widths[1:])]
    x0 = jax.device_put(jnp.ones((r, batch, 3), dt), shard)
    n_iter = 200

    @jax.jit
    def loop(ws, x0):
        def body(_, x):
            acts, h = [], x
            for w in ws:
                acts.append(h)
                h = jnp.einsum("rbi,rio->rbo", h, w)
            g, grads = h, []
            for w, a in zip(reversed(ws), reversed(acts)):
                grads.append(jnp.einsum("rbi,rbo->rio", a, g))
                g = jnp.einsum("rbo,rio->rbi", g, w)
            return x + 1e-6 * g + 1e-6 * sum(jnp.sum(gr) for gr in grads)
        return jax.lax.fori_loop(0, n_iter, body, x0)

    jax.block_until_ready(loop(ws, x0))
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        jax.block_until_ready(loop(ws, x0))
        best = min(best, time.perf_counter() - t0)
    macs = sum(i * o for i, o in zip(widths[:-1], widths[1:]))
    flops = n_iter * r * batch * macs * 2 * 3  # forward + input gradient + weight gradient
    return flops / best / 1e9


def _layout_rates(runs: int, mesh, batch=64, width=64) -> dict:
    """GFLOP/s of one hidden-layer product batched over runs in three layouts, and of a fused pair of passes.

    ``runs_major``: (runs, batch, in) @ (runs, in, out), what vmap gives;
    ``batch_major``: (batch, runs, in) @ (runs, in, out); ``two_passes``: two
    64-row products with the same weights (q(s) and q(s') of the online net)
    against ``fused_pass``: one 128-row product of the stacked inputs.
    """
    import jax
    import jax.numpy as jnp
    from jax.sharding import NamedSharding, PartitionSpec

    n_dev = len(mesh.devices.ravel())
    r = max(runs, n_dev)
    w = jax.device_put(jnp.full((r, width, width), 0.01), NamedSharding(mesh, PartitionSpec("runs")))
    x_rm = jax.device_put(jnp.ones((r, batch, width)), NamedSharding(mesh, PartitionSpec("runs")))
    x_bm = jax.device_put(jnp.ones((batch, r, width)), NamedSharding(mesh, PartitionSpec(None, "runs")))
    n_iter = 400

    def timed(f, *xs):
        f = jax.jit(f)
        jax.block_until_ready(f(*xs))
        best = float("inf")
        for _ in range(3):
            t0 = time.perf_counter()
            jax.block_until_ready(f(*xs))
            best = min(best, time.perf_counter() - t0)
        return best

    loop = lambda body, x0: jax.lax.fori_loop(0, n_iter, body, x0)  # noqa: E731
    flops = 2 * n_iter * r * batch * width * width
    out = {
        "runs_major": flops / timed(lambda w, x: loop(lambda _, h: jnp.tanh(jnp.einsum("rbi,rio->rbo", h, w)), x),
                                    w, x_rm) / 1e9,
        "batch_major": flops / timed(lambda w, x: loop(lambda _, h: jnp.tanh(jnp.einsum("bri,rio->bro", h, w)), x),
                                     w, x_bm) / 1e9,
    }
    two = lambda w, x: loop(lambda _, h: jnp.tanh(jnp.einsum("rbi,rio->rbo", h, w))  # noqa: E731
                            + jnp.tanh(jnp.einsum("rbi,rio->rbo", h * 0.5, w)), x)
    fused = lambda w, x: loop(lambda _, h: jnp.sum(jnp.tanh(jnp.einsum(  # noqa: E731
        "rbi,rio->rbo", jnp.concatenate([h, h * 0.5], 1), w)).reshape(h.shape[0], 2, *h.shape[1:]), 1), x)
    out["two_passes"] = 2 * flops / timed(two, w, x_rm) / 1e9
    out["fused_pass"] = 2 * flops / timed(fused, w, x_rm) / 1e9
    return out


def _max_target():
    """A candidate change inside the DQN, measured here by patching ``dqn.td_target`` (not applied there).

    Without Double DQN (a constant ``double_dqn`` false, as the grid split makes it) the target's
    ``Q⁻(s', argmax_a Q⁻(s', a))`` over the valid actions is exactly ``max_a`` of the masked values:
    one plain reduction instead of XLA:CPU's variadic (value, index) argmax reduce and a gather.
    """
    import jax.numpy as jnp
    import numpy as np

    from elbow_jax.agents import dqn

    original = dqn.td_target

    def td_target(reward, terminated, gamma, q_next_target, q_next_online, n_actions, double_dqn):
        if isinstance(double_dqn, (bool, np.bool_, np.ndarray)) and not np.any(double_dqn):
            q_next = jnp.max(dqn.masked_q(q_next_target, n_actions), -1)
            return reward + gamma * (1.0 - terminated) * q_next
        return original(reward, terminated, gamma, q_next_target, q_next_online, n_actions, double_dqn)

    dqn.td_target = td_target


def worker(args) -> dict:
    if args.max_target:
        _max_target()
    if args.single:
        os.environ.setdefault("PJRT_NPROC", "1")
    import jax
    import numpy as np

    jax.config.update("jax_enable_compilation_cache", False)
    if args.precision:
        jax.config.update("jax_default_matmul_precision", args.precision)
    from jax.sharding import Mesh

    from elbow_jax.cli import sweep
    from elbow_jax.agents import dqn
    from elbow_jax.cli.sweep import execute
    from sweep_speed_report import step_flops

    cfg = _config(args)
    if args.single:
        spec = sweep.SweepSpec({}, 1, cfg, 1).resolved()
    else:
        spec = sweep.SweepSpec(GRID, SEEDS, cfg, 1).resolved()
    runs = spec.runs()
    devices = jax.devices()
    mesh = Mesh(np.array(devices), ("runs",))
    hp_np = sweep.stack_hparams(spec.config, runs)
    init = jax.jit(dqn.make_train(spec.config)[1])
    _, _, run = dqn.make_train(spec.config)
    if args.single:
        hp1 = jax.tree.map(lambda x: x[0], hp_np)
        state = init(jax.random.PRNGKey(0), hp1)
        fn = jax.jit(lambda s, first: run(s, hp1, first, 1), donate_argnums=0)
        args_of = lambda s, first: (s, first)  # noqa: E731
    else:
        split = execute.HParamsSplit(jax.tree.structure(hp_np), tuple(True for _ in jax.tree.leaves(hp_np)),
                                     tuple(None for _ in jax.tree.leaves(hp_np))) if args.all_batched \
            else sweep.grid_split(spec)
        programs = execute._programs(spec.learner, spec.config, mesh, split)
        padded = sweep.padded_size(len(runs), len(devices))
        state_np = execute._initial_state(programs, execute._pad(hp_np, padded), [r["seed"] for r in runs])
        state = execute._put(execute._pad(state_np, padded), mesh)
        hp_var = execute._put(split.batched(execute._pad(hp_np, padded)), mesh)
        fn = programs.chunk_fn
        args_of = lambda s, first: (s, hp_var, first)  # noqa: E731
    t0 = time.perf_counter()
    compiled = fn.lower(*args_of(state, 0), *([] if args.single else [1])).compile()
    compile_s = time.perf_counter() - t0
    for ep in range(args.warm):
        state, _ = compiled(*args_of(state, ep))
    jax.block_until_ready(state)
    walls, cpus = [], []
    for ep in range(args.warm, args.warm + args.timed):
        t0, c0 = time.perf_counter(), time.process_time()
        state, hist = compiled(*args_of(state, ep))
        jax.block_until_ready(state)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    import hashlib

    digest = hashlib.sha256(b"".join(np.asarray(x).tobytes() for x in jax.tree.leaves(jax.device_get(state)))).hexdigest()
    trace_dir = tempfile.mkdtemp(prefix="elbow_profile_")
    ep = args.warm + args.timed
    with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
        t0 = time.perf_counter()
        state, _ = compiled(*args_of(state, ep))
        jax.block_until_ready(state)
        traced_s = time.perf_counter() - t0
    opcodes = hlo_opcodes(compiled.as_text())
    times = op_times(trace_dir, opcodes)
    n_runs = len(runs)
    fl = step_flops(spec.config.hidden, spec.config.max_actions, spec.config.batch_size, spec.config.n_envs,
                    spec.config.updates_per_step)
    flop_chunk = n_runs * spec.config.steps_per_episode * fl["per_learning_step"]
    per_dev = max(1, n_runs // len(devices))
    rate = _matmul_rate(per_dev if not args.single else 1, mesh, spec.config.hidden, spec.config.max_actions,
                        spec.config.batch_size)
    rate_bf16 = _matmul_rate(per_dev if not args.single else 1, mesh, spec.config.hidden,
                             spec.config.max_actions, spec.config.batch_size, "bfloat16")
    layouts = _layout_rates(n_runs, mesh) if args.case == "sweep" else None
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    wall = float(np.median(walls))
    return {"case": args.case, "runs": n_runs, "devices": len(devices), "compile_s": compile_s,
            "episode_wall_s": walls, "episode_cpu_s": cpus, "traced_s": traced_s, "median_wall_s": wall,
            "median_cpu_s": float(np.median(cpus)), "flop_per_episode": flop_chunk,
            "achieved_gflops": flop_chunk / wall / 1e9, "matmul_gflops": rate, "matmul_bf16_gflops": rate_bf16, "layouts": layouts,
            "xla_cost_flops": float(cost.get("flops", float("nan"))) if cost else None,
            "ops": {n: {"opcode": opcodes[n], "self_us": t, "count": times["count"][n]}
                    for n, t in times["self_us"].items()},
            "hlo_op_count": len(opcodes), "load": os.getloadavg(), "trace_dir": trace_dir,
            "xla_flags": os.environ.get("XLA_FLAGS", ""), "precision": args.precision,
            "steps": spec.config.steps_per_episode, "state_sha256": digest[:16]}


CASES = {  # name -> (worker flags, environment)
    "sweep": ([], {}),
    "single": (["--single"], {"PJRT_NPROC": "1"}),
    "sweep_1_device": ([], {"devices": "1"}),
    "sweep_all_batched": (["--all-batched"], {}),
    "sweep_bf16_precision": (["--precision", "bfloat16"], {}),
    "sweep_max_target": (["--max-target"], {}),
    "single_max_target": (["--single", "--max-target"], {"PJRT_NPROC": "1"}),
}


def _run_case(name: str, args) -> dict:
    flags, env_extra = CASES[name]
    env = dict(os.environ)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    n_dev = 1 if name.startswith("single") else int(env_extra.get("devices", cores))
    xla = f"--xla_force_host_platform_device_count={n_dev}"
    if args.dump:
        xla += f" --xla_dump_to={Path(args.dump) / name} --xla_dump_hlo_as_text"
    env["XLA_FLAGS"] = xla
    env.update({k: v for k, v in env_extra.items() if k != "devices"})
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--case", name, "--warm", str(args.warm),
           "--timed", str(args.timed), *flags, *(["--quick"] if args.quick else [])]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    lines = [ln[7:] for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"case {name} failed: " + " | ".join((proc.stderr or proc.stdout).strip().splitlines()[-5:]))
    return json.loads(lines[-1])


def orchestrate(args) -> dict:
    res = {"machine": machine_info(), "versions": package_versions(), "quick": args.quick,
           "started": time.strftime("%Y-%m-%d %H:%M:%S"), "cases": {}}
    for name in args.cases:
        log(f"case {name} (load {os.getloadavg()[0]:.1f})")
        res["cases"][name] = _run_case(name, args)
    res["finished_load"] = os.getloadavg()
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="tiny config (100-step episodes) to check the script")
    p.add_argument("--warm", type=int, default=4, help="episodes before timing (learning starts at 1,000 steps)")
    p.add_argument("--timed", type=int, default=3, help="timed one-episode chunks")
    p.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    p.add_argument("--dump", default=None, metavar="DIR", help="also write XLA's HLO dump of each case under DIR")
    p.add_argument("--out", type=Path, default=RESULTS_DIR / "profile_sweep.md")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--case", default="sweep", help=argparse.SUPPRESS)
    p.add_argument("--single", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--all-batched", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--precision", default=None, help=argparse.SUPPRESS)
    p.add_argument("--max-target", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.warm < 0 or args.timed < 1:
        print("error: --warm must be >= 0 and --timed >= 1", file=sys.stderr)
        return 2
    if args.worker:
        emit_json(worker(args))
        return 0
    return finish(orchestrate, render, args)


if __name__ == "__main__":
    sys.exit(main())
