"""Env throughput: elbow env steps/s against the number of vmapped envs, with its peers.

Every JAX contender runs the same harness, one jitted ``lax.scan`` over steps
calling the vmapped ``env.step`` (gymnax interface, auto-reset) or
``env.step_env`` (no reset) with one fresh key and one random action per env per
step. The step keys and actions are drawn before the scan and the per-env keys
are derived from the step key by :func:`per_env_keys` (no hashing), because the
stock PureJaxRL recipe (split the carried key each step, ``jax.random.split(key,
n_envs)``, ``randint``; threefry runs as a rolled loop of small kernels on CPU)
costs more than the elbow step itself; the breakdown reports that stock harness
too. Compile time (``lower().compile()``) is timed apart; throughput is the best
of ``--repeats`` timed calls after a warm-up.
Side by side, in the same run:

- ``NumPy``: the same MDP step written with NumPy arrays (RK4, reward,
  observation, truncation and reset of the finished envs), float32 like JAX;
- ``gymnax Pendulum-v1``: vmapped ``Pendulum.step`` with auto-reset, driven by
  the same harness (action index a -> torque 0.4·(a - 5) N·m), when gymnax is
  installed.

A breakdown at one size (16,384 envs; 4,096 with ``--quick``) shows what bounds
the step: the harness alone, RK4 alone, the reset branch, random initial
states, per-env params, and gymnax's own reset recipe (split + threefry
uniform) for comparison. Writes ``benchmarks/results/env_throughput.md`` and
``.json``.

    python benchmarks/env_throughput.py            # full run, < 3 min on 2 cores
    python benchmarks/env_throughput.py --quick    # small sizes, ~30 s
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from _common import RESULTS_DIR, machine_info, package_versions, write_atomic  # noqa: E402
from env_throughput_numpy import check_numpy_matches_jax, time_numpy  # noqa: E402

SIZES = (1, 16, 256, 4096, 16384, 65536)
QUICK_SIZES = (1, 256, 4096)
BREAKDOWN_SIZE, QUICK_BREAKDOWN_SIZE = 16384, 4096


def steps_for(n_envs: int, budget: int) -> int:
    """Scan length so one timed call does about ``budget`` env steps (64 to 2000 steps)."""
    return int(min(2000, max(64, budget // n_envs)))


# --------------------------------------------------------------------------- JAX contenders


def per_env_keys(key, n: int):
    """``n`` distinct keys from one without hashing: the key's last word XOR the env index.

    Valid keys for any consumer (jax.random and the elbow env hash a key before
    use), so each env still gets a fresh key every step, as gymnax asks; the
    threefry ``split(key, n)`` would cost one hash per env per step.
    """
    import jax
    import jax.numpy as jnp

    data = jax.random.key_data(key)
    zeros = [jnp.zeros(n, data.dtype)] * (data.shape[-1] - 1)
    offsets = jnp.stack(zeros + [jnp.arange(n, dtype=data.dtype)], axis=-1)  # no scatter: slow on CPU
    return jax.random.wrap_key_data(data ^ offsets)


def hashed_actions(key, shape, n_actions: int):
    """Uniform action indices of ``shape``, hashed from ``key`` (a few integer ops each)."""
    import jax.numpy as jnp

    from elbow_jax.env import uniform_from_key

    n = int(np.prod(shape))
    return jnp.floor(uniform_from_key(per_env_keys(key, n), ()) * n_actions).astype(jnp.int32).reshape(shape)


def jax_runner(step_fn, reset_fn, params, n_envs: int, n_steps: int, n_actions: int = 11,
               batched_params: bool = False, harness: str = "hashed"):
    """Jitted ``run(seed) -> checksum`` of the harness above; returns (compiled, compile_s).

    ``harness="hashed"``: per-env keys by :func:`per_env_keys` and hashed actions;
    ``"stock"``: PureJaxRL's ``jax.random.split(key, n_envs)`` and ``randint``.
    """
    import jax
    import jax.numpy as jnp

    p_axis = 0 if batched_params else None

    def env_keys(key):
        return jax.random.split(key, n_envs) if harness == "stock" else per_env_keys(key, n_envs)

    def run(seed):
        key = jax.random.key(seed)
        k_reset, k_act, key = jax.random.split(key, 3)
        _, states = jax.vmap(reset_fn, (0, p_axis))(jax.random.split(k_reset, n_envs), params)
        # The hashed harness draws its step keys and actions up front: a threefry
        # split inside the step is a rolled loop of tiny kernels (~4 us per step
        # on CPU), and a hash inside it would be fused (recomputed) into every RK4
        # stage that reads the torque.
        xs = None
        if harness == "hashed":
            xs = (jax.random.split(k_act, n_steps),
                  hashed_actions(jax.random.fold_in(k_act, 1), (n_steps, n_envs), n_actions))

        def body(carry, x):
            states, key, acc = carry
            if harness == "stock":
                key, k_act, k_env = jax.random.split(key, 3)
                actions = jax.random.randint(k_act, (n_envs,), 0, n_actions)
            else:
                k_env, actions = x
            out = jax.vmap(step_fn, (0, 0, 0, p_axis))(env_keys(k_env), states, actions, params)
            obs, states, reward = out[0], out[1], out[2]
            return (states, key, acc + jnp.sum(reward) + jnp.sum(obs)), None

        (_, _, acc), _ = jax.lax.scan(body, (states, key, jnp.zeros(())), xs, length=n_steps)
        return acc

    t0 = time.perf_counter()
    compiled = jax.jit(run).lower(0).compile()
    return compiled, time.perf_counter() - t0


def rk4_only_runner(n_envs: int, n_steps: int):
    """``dynamics.step`` alone on ``(n_envs, 2)`` states under a fixed torque field (no env, no keys)."""
    import jax
    import jax.numpy as jnp

    from elbow_jax import dynamics

    def run(seed):
        x = jnp.zeros((n_envs, 2)) + seed * 1e-3
        tau = jnp.linspace(-5.0, 5.0, n_envs)

        def body(x, _):
            return dynamics.step(x, tau), None

        x, _ = jax.lax.scan(body, x, None, length=n_steps)
        return jnp.sum(x)

    t0 = time.perf_counter()
    compiled = jax.jit(run).lower(0).compile()
    return compiled, time.perf_counter() - t0


def time_jax(compiled, repeats: int):
    """Best wall and CPU seconds of ``repeats`` calls after one warm-up."""
    compiled(1).block_until_ready()
    walls, cpus = [], []
    for seed in range(2, 2 + repeats):
        w, c = time.perf_counter(), time.process_time()
        compiled(seed).block_until_ready()
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    return min(walls), min(cpus)


def gymnax_reset_env_class():
    """``ElbowEnv`` with gymnax's stock recipe: split the key, threefry-uniform reset draw."""
    import jax
    import jax.numpy as jnp

    from elbow_jax.env import ElbowEnv, EnvState, observation

    class StockResetElbowEnv(ElbowEnv):
        def reset_env(self, key, params):
            low = jnp.stack([params.theta0_low, params.theta_dot0_low])
            high = jnp.stack([params.theta0_high, params.theta_dot0_high])
            x = low + jax.random.uniform(key, (2,)) * (high - low)
            time_ = jnp.zeros((), jnp.int32)
            return observation(x, time_, params), EnvState(x=x, time=time_)

        def step(self, key, state, action, params=None):
            key_step, key_reset = jax.random.split(key)
            obs_st, state_st, reward, terminated, info = self.step_env(key_step, state, action, params)
            truncated = self.is_truncated(state_st, params)
            done = terminated | truncated
            obs_re, state_re = self.reset_env(key_reset, params)
            state = jax.tree.map(lambda r, s: jax.lax.select(done, r, s), state_re, state_st)
            obs = jax.lax.select(done, obs_re, obs_st)
            return obs, state, reward, terminated, truncated, info

    return StockResetElbowEnv()


def pendulum():
    """gymnax's Pendulum-v1 and a step taking our harness's action index, or None without gymnax."""
    try:
        from gymnax.environments.classic_control import Pendulum
    except ImportError:
        return None
    env = Pendulum()

    def step(key, state, action, params):
        return env.step(key, state, 0.4 * (action - 5), params)

    return env, step


# --------------------------------------------------------------------------- NumPy contender


# --------------------------------------------------------------------------- the run


def parse_args(argv):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help=f"sizes {QUICK_SIZES}, smaller budget")
    ap.add_argument("--sizes", default=None, help="comma-separated numbers of envs (default: %s)"
                    % ",".join(map(str, SIZES)))
    ap.add_argument("--budget", type=int, default=None,
                    help="env steps per timed call (default 2**20, quick 2**17)")
    ap.add_argument("--repeats", type=int, default=3, help="timed calls per contender (best is kept)")
    ap.add_argument("--no-breakdown", action="store_true", help="skip the breakdown table")
    ap.add_argument("--out", default=str(RESULTS_DIR / "env_throughput.md"),
                    help="markdown output (a .json beside it)")
    args = ap.parse_args(argv)
    try:
        sizes = QUICK_SIZES if args.quick else SIZES
        if args.sizes is not None:
            sizes = tuple(int(s) for s in args.sizes.split(","))
        if not sizes or min(sizes) < 1:
            raise ValueError
    except ValueError:
        ap.exit(2, f"env_throughput.py: --sizes must be positive integers separated by commas, "
                   f"got {args.sizes!r}\n")
    if args.repeats < 1:
        ap.exit(2, f"env_throughput.py: --repeats must be >= 1, got {args.repeats}\n")
    if args.budget is not None and args.budget < 1:
        ap.exit(2, f"env_throughput.py: --budget must be >= 1, got {args.budget}\n")
    args.sizes = sizes
    args.budget = args.budget or (2**17 if args.quick else 2**20)
    args.breakdown_size = QUICK_BREAKDOWN_SIZE if args.quick else BREAKDOWN_SIZE
    return args


def fmt_rate(v):
    return "-" if v is None else f"{v / 1e6:.2f}"


def fmt_ratio(a, b):
    return "-" if a is None or b is None else f"{a / b:.2f}x"


def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    import jax
    import jax.numpy as jnp

    from elbow_jax.env import ElbowEnv, EnvParams
    from elbow_jax.dynamics import ElbowParams

    t_start = time.perf_counter()
    env = ElbowEnv()
    params = env.default_params
    pend = pendulum()
    numpy_err = check_numpy_matches_jax()
    print(f"NumPy vs JAX env over 310 steps x 64 envs: max |obs diff| = {numpy_err:.1e}", flush=True)

    rows = []
    for n in args.sizes:
        n_steps = steps_for(n, args.budget)
        row = {"n_envs": n, "n_steps": n_steps}
        contenders = [("elbow_step", env.step, env.reset, params),
                      ("elbow_step_env", env.step_env, env.reset, params)]
        if pend is not None:
            contenders.append(("pendulum_step", pend[1], pend[0].reset, pend[0].default_params))
        for name, step_fn, reset_fn, p in contenders:
            compiled, compile_s = jax_runner(step_fn, reset_fn, p, n, n_steps)
            wall, cpu = time_jax(compiled, args.repeats)
            row[name] = n * n_steps / wall
            row[name + "_cpu_ns"] = cpu / (n * n_steps) * 1e9
            row[name + "_compile_s"] = compile_s
        wall, cpu = time_numpy(n, n_steps, args.repeats)
        row["numpy"] = n * n_steps / wall
        row["numpy_cpu_ns"] = cpu / (n * n_steps) * 1e9
        rows.append(row)
        print(f"n_envs={n:6d} steps={n_steps:5d}  elbow step {fmt_rate(row['elbow_step'])} M/s  "
              f"step_env {fmt_rate(row['elbow_step_env'])}  numpy {fmt_rate(row['numpy'])}  "
              f"pendulum {fmt_rate(row.get('pendulum_step'))}  "
              f"(compile {row['elbow_step_compile_s']:.2f} s)", flush=True)

    breakdown = []
    if not args.no_breakdown:
        n = args.breakdown_size
        n_steps = steps_for(n, args.budget)
        patients = jax.tree.map(
            lambda v: v * jnp.linspace(0.8, 1.2, n), EnvParams(physics=ElbowParams()).physics)
        batched = jax.tree.map(lambda v: jnp.broadcast_to(jnp.asarray(v), (n,)), params)
        batched = batched.replace(physics=patients)
        random_start = params.replace(theta0_low=0.0, theta0_high=1.0, theta_dot0_low=-1.0,
                                      theta_dot0_high=1.0)
        stock = gymnax_reset_env_class()

        def noop(key, state, action, p):
            return jnp.zeros(3) + action, state, action.astype(jnp.float32)

        cases = [
            ("harness alone: hashed per-env keys + actions, no env", (noop, env.reset, params, False, "hashed")),
            ("harness alone: stock split(key, n) + randint, no env", (noop, env.reset, params, False, "stock")),
            ("RK4 alone (dynamics.step, no env, no keys)", None),
            ("step_env: RK4 + reward + obs, no reset", (env.step_env, env.reset, params, False, "hashed")),
            ("step: + auto-reset (default start at rest)", (env.step, env.reset, params, False, "hashed")),
            ("step: uniform initial ranges", (env.step, env.reset, random_start, False, "hashed")),
            ("step: per-env params (each env its own patient)", (env.step, env.reset, batched, True, "hashed")),
            ("step with gymnax's reset recipe (split + threefry uniform), uniform ranges",
             (stock.step, stock.reset, random_start, False, "hashed")),
            ("step, stock harness", (env.step, env.reset, params, False, "stock")),
        ]
        if pend is not None:
            cases += [("gymnax Pendulum-v1 step (auto-reset)",
                       (pend[1], pend[0].reset, pend[0].default_params, False, "hashed")),
                      ("gymnax Pendulum-v1 step, stock harness",
                       (pend[1], pend[0].reset, pend[0].default_params, False, "stock"))]
        for label, spec in cases:
            if spec is None:
                compiled, compile_s = rk4_only_runner(n, n_steps)
            else:
                step_fn, reset_fn, p, is_batched, harness = spec
                compiled, compile_s = jax_runner(step_fn, reset_fn, p, n, n_steps,
                                                 batched_params=is_batched, harness=harness)
            wall, cpu = time_jax(compiled, args.repeats)
            breakdown.append({"case": label, "steps_per_s": n * n_steps / wall,
                              "wall_ns": wall / (n * n_steps) * 1e9, "cpu_ns": cpu / (n * n_steps) * 1e9,
                              "compile_s": compile_s})
            print(f"  {label:75s} {wall / (n * n_steps) * 1e9:7.1f} ns wall  "
                  f"{cpu / (n * n_steps) * 1e9:7.1f} ns CPU per env step", flush=True)

    info = machine_info()
    versions = package_versions(("jax", "jaxlib", "numpy", "gymnax", "flax"))
    elapsed = time.perf_counter() - t_start
    md = render(args, rows, breakdown, info, versions, numpy_err, elapsed)
    print()
    print(md)
    out = Path(args.out)
    write_atomic(out, md)
    write_atomic(out.with_suffix(".json"), json.dumps(
        {"machine": info, "versions": versions, "xla_flags": os.environ.get("XLA_FLAGS", ""),
         "quick": args.quick, "budget": args.budget, "repeats": args.repeats, "rows": rows,
         "breakdown": breakdown, "numpy_vs_jax_max_obs_diff": numpy_err, "elapsed_s": elapsed},
        indent=2))
    print(f"wrote {out} and {out.with_suffix('.json')}")
    return 0


def render(args, rows, breakdown, info, versions, numpy_err, elapsed) -> str:
    lines = [
        "### Env throughput",
        "",
        f"Machine: {info['cpu']}, {info['usable_cores']} usable cores (of {info['cpu_count']}), "
        f"load average {info['load_avg_1_5_15']} at the end; jax {versions['jax']}, "
        f"jaxlib {versions['jaxlib']}, numpy {versions['numpy']}, gymnax {versions['gymnax']}; "
        f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '') or '(none)'}.",
        f"Million env steps per second (best of {args.repeats} calls, each about {args.budget:,} env "
        f"steps in one jitted `lax.scan`); compile time apart. Total run {elapsed:.0f} s.",
        "",
        "| envs | elbow `step` (auto-reset) | elbow `step_env` (no reset) | NumPy RK4 | gymnax Pendulum-v1 "
        "| elbow / Pendulum | elbow / NumPy | compile `step` (s) |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['n_envs']:,} | {fmt_rate(r['elbow_step'])} | {fmt_rate(r['elbow_step_env'])} "
            f"| {fmt_rate(r['numpy'])} | {fmt_rate(r.get('pendulum_step'))} "
            f"| {fmt_ratio(r['elbow_step'], r.get('pendulum_step'))} | {fmt_ratio(r['elbow_step'], r['numpy'])} "
            f"| {r['elbow_step_compile_s']:.2f} |")
    lines += ["", f"NumPy implementation checked against the JAX env: max |obs difference| {numpy_err:.1e} "
              "over 310 steps x 64 envs (float32, across an auto-reset)."]
    if breakdown:
        n = args.breakdown_size
        lines += ["", f"What a step costs at {n:,} envs (ns per env step; CPU = process CPU time, all "
                  "threads, so it is less sensitive to other load than wall):", "",
                  "| case | M steps/s | wall ns | CPU ns | compile (s) |", "|---|---:|---:|---:|---:|"]
        for b in breakdown:
            lines.append(f"| {b['case']} | {b['steps_per_s'] / 1e6:.2f} | {b['wall_ns']:.1f} "
                         f"| {b['cpu_ns']:.1f} | {b['compile_s']:.2f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
