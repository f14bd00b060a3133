"""Per-call latency of an exported controller for ONE observation: NumPy, ONNX Runtime, C, and jax.jit.

``python benchmarks/deploy_latency.py`` (about 1 minute on 2 cores; ``--quick`` times 10,000 calls;
``--run DIR [--which best|final]`` times a run folder's policy instead of the synthetic ones).

Policies (synthetic, random weights of the default sizes; latency does not depend on the values):
``dqn``: 3 -> 64 -> 64 -> 11, relu, argmax over 11 levels; ``sac``: 3 -> 256 -> 256 -> 1, relu, tanh head.

Contenders, each called ``--calls`` times (default 100,000) after ``--warmup`` calls, cycling through
1,024 observations drawn over the trained ranges, and timed one call at a time (``perf_counter_ns``
around each call from Python, ``clock_gettime(CLOCK_MONOTONIC)`` around each call in C):

- ``numpy``: ``elbow_jax.deploy.Controller`` on a ``(3,)`` float32 array (returns a new array);
- ``onnxruntime run``: ``InferenceSession.run`` on a ``(1, 3)`` array, one intra- and one inter-op thread;
- ``onnxruntime iobinding``: the same session with input and output bound once (``run_with_iobinding``),
  the observation copied into the bound buffer inside the timed call;
- ``C ctypes``: the generated ``elbow_policy`` (``-O2``) called through ``ctypes``;
- ``C loop -O2`` and ``C loop -O3 -march=native``: the same function timed in a generated C harness;
- ``jax.jit``: the reference policy, jitted, on a NumPy ``(3,)`` array, with ``block_until_ready``.

The timer's own cost (an empty timed call) is in the table. Garbage collection stays on, as in a
control loop. BLAS, OpenMP and XLA are set to one thread before NumPy and JAX load. The table goes to
``benchmarks/results/deploy_latency.md`` (raw numbers in ``.json``), written atomically.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import ctypes  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from _common import RESULTS_DIR, OneLineParser, log, machine_info  # noqa: E402

TARGETS_US = {"numpy": {"p99": 50.0}, "onnxruntime run": {"p50": 20.0, "p99": 50.0},
              "C loop -O2": {"p50": 2.0, "p99": 2.0}}
N_OBS = 1024

HARNESS = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "elbow_policy.h"

static long long now_ns(void) { struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t); return t.tv_sec * 1000000000LL + t.tv_nsec; }
static int cmp(const void *a, const void *b) { long long x = *(const long long *)a, y = *(const long long *)b; return (x > y) - (x < y); }
static void report(const char *name, long long *d, long n) {
    double mean = 0; long i;
    for (i = 0; i < n; ++i) mean += d[i];
    qsort(d, n, sizeof *d, cmp);
    printf("%s %lld %lld %lld %.1f\n", name, d[n / 2], d[(long)(0.99 * n)], d[n - 1], mean / n);
}

int main(int argc, char **argv) {
    long n = argc > 2 ? atol(argv[1]) : 100000, warm = argc > 2 ? atol(argv[2]) : 1000, i;
    const int m = @N_OBS@, d = ELBOW_POLICY_OBS_DIM;
    static const float lo[ELBOW_POLICY_OBS_DIM] = {@LO@}, hi[ELBOW_POLICY_OBS_DIM] = {@HI@};
    float *obs = malloc(sizeof(float) * m * d), tau[ELBOW_POLICY_ACTION_DIM];
    long long *dt = malloc(sizeof(long long) * n);
    volatile float sink = 0.0f;
    unsigned int s = 12345u;
    for (i = 0; i < (long)m * d; ++i) { s = s * 1664525u + 1013904223u; obs[i] = lo[i % d] + (hi[i % d] - lo[i % d]) * (float)(s >> 8) / 16777216.0f; }
    for (i = 0; i < warm; ++i) { elbow_policy_vec(obs + (i % m) * d, tau); sink += tau[0]; }
    for (i = 0; i < n; ++i) { long long t0 = now_ns(); elbow_policy_vec(obs + (i % m) * d, tau); dt[i] = now_ns() - t0; sink += tau[0]; }
    report("policy", dt, n);
    for (i = 0; i < n; ++i) { long long t0 = now_ns(); dt[i] = now_ns() - t0; }
    report("timer", dt, n);
    return sink == 12345.0f;
}
"""


def synthetic_spec(kind: str, hidden: tuple, n_levels: int = 11, seed: int = 0) -> dict:
    import numpy as np

    rng = np.random.default_rng(seed)
    dims = [3, *hidden, n_levels if kind == "argmax" else 1]
    layers = [{"W": rng.normal(0, a**-0.5, (a, b)), "b": rng.normal(0, 0.1, b), "layernorm": None,
               "activation": "none" if i == len(dims) - 2 else "relu"} for i, (a, b) in enumerate(zip(dims, dims[1:]))]
    head = ({"kind": "argmax", "n_valid": n_levels, "levels_Nm": np.linspace(-5, 5, n_levels)[:, None]}
            if kind == "argmax" else {"kind": "tanh", "low_Nm": [-5.0], "high_Nm": [5.0]})
    return {"format": "elbow_jax.controller/1", "learner": "synthetic", "env": "elbow", "obs_dim": 3, "action_dim": 1,
            "obs_names": ["theta_rad", "theta_dot_rad_s", "error_rad"], "obs_mean": None, "obs_std": None,
            "layers": layers, "head": head, "torque_low_Nm": [-5.0], "torque_high_Nm": [5.0],
            "obs_low": [-np.pi, -10.0, -2 * np.pi], "obs_high": [np.pi, 10.0, 2 * np.pi], "metadata": {}}


def _stats(ns) -> dict:
    import numpy as np

    us = np.asarray(ns, np.float64) / 1e3
    out = {"p50_us": float(np.percentile(us, 50)), "p99_us": float(np.percentile(us, 99)),
           "max_us": float(us.max()), "mean_us": float(us.mean()), "calls": int(us.size)}
    return out


def time_python(fn, inputs, calls: int, warmup: int) -> dict:
    """Latency of ``fn(inputs[i % len])``, one ``perf_counter_ns`` pair around each call."""
    import numpy as np

    pc, m = time.perf_counter_ns, len(inputs)
    for i in range(warmup):
        fn(inputs[i % m])
    ns = np.empty(calls, np.int64)
    for i in range(calls):
        x = inputs[i % m]
        t0 = pc()
        fn(x)
        ns[i] = pc() - t0
    return _stats(ns)


def time_c_loop(c_path: Path, spec: dict, calls: int, warmup: int, flags: tuple, tmp: Path) -> dict:
    from elbow_jax.deploy.c import _lit, compile_c

    fmt = lambda v: ", ".join(_lit(x) for x in v)  # noqa: E731
    src = tmp / "harness.c"
    src.write_text(HARNESS.replace("@N_OBS@", str(N_OBS)).replace("@LO@", fmt(spec["obs_low"]))
                   .replace("@HI@", fmt(spec["obs_high"])))
    exe = compile_c([src, c_path], tmp / "harness", shared=False, flags=(*flags, f"-I{c_path.parent}"))
    out = subprocess.run([str(exe), str(calls), str(warmup)], capture_output=True, text=True, check=True).stdout
    rows = {line.split()[0]: [float(v) for v in line.split()[1:]] for line in out.strip().splitlines()}
    p = rows["policy"]
    return {"p50_us": p[0] / 1e3, "p99_us": p[1] / 1e3, "max_us": p[2] / 1e3, "mean_us": p[3] / 1e3, "calls": calls,
            "timer_p50_us": rows["timer"][0] / 1e3}


def bench_policy(label: str, spec: dict, calls: int, warmup: int, tmp: Path) -> list[dict]:
    import jax
    import numpy as np

    from elbow_jax import deploy
    from elbow_jax.deploy import export
    from elbow_jax.deploy import verify as export_verify
    from elbow_jax.deploy.c import C_FLAGS, find_c_compiler

    rng = np.random.default_rng(0)
    s = deploy.validate_spec(spec)
    obs = rng.uniform(s["obs_low"], s["obs_high"], size=(N_OBS, s["obs_dim"])).astype(np.float32)
    singles = [np.ascontiguousarray(o) for o in obs]
    rows = []

    def add(impl, res):
        rows.append({"policy": label, "impl": impl, **res})
        log(f"{label:>4} {impl:<26} p50 {res['p50_us']:8.2f} µs  p99 {res['p99_us']:8.2f} µs  max {res['max_us']:9.1f} µs")

    d = tmp / label
    npz = export.to_numpy(s, d)
    add("timer (empty call)", time_python(lambda x: None, singles, calls, warmup))
    add("numpy", time_python(deploy.Controller.load(npz), singles, calls, warmup))
    try:
        onnx_path = export.to_onnx(s, d)
    except RuntimeError as exc:
        log(f"onnx skipped: {exc}")
    else:
        import onnxruntime as ort

        sess = export_verify.onnx_session(onnx_path)
        batch1 = [o[None] for o in singles]
        add("onnxruntime run", time_python(lambda x: sess.run(None, {"obs": x}), batch1, calls, warmup))
        buf_in, buf_out = np.zeros((1, s["obs_dim"]), np.float32), np.zeros((1, s["action_dim"]), np.float32)
        binding = sess.io_binding()
        binding.bind_ortvalue_input("obs", ort.OrtValue.ortvalue_from_numpy(buf_in))
        binding.bind_ortvalue_output("tau_Nm", ort.OrtValue.ortvalue_from_numpy(buf_out))

        def bound(x):
            buf_in[0] = x
            sess.run_with_iobinding(binding)
            return buf_out

        bound(singles[0])
        assert abs(float(buf_out[0, 0]) - float(deploy.Controller(s)(singles[0])[0])) <= 1e-5
        add("onnxruntime iobinding", time_python(bound, singles, calls, warmup))
    if find_c_compiler() is None:
        log("C skipped: no C compiler")
    else:
        c_path, _ = export.to_c(s, d)
        pol = export_verify.CPolicy(c_path, s["obs_dim"], s["action_dim"])
        fp = ctypes.POINTER(ctypes.c_float)
        ptrs = [o.ctypes.data_as(fp) for o in singles]
        fn = pol.scalar if s["action_dim"] == 1 else None
        if fn is not None:
            add("C ctypes", time_python(fn, ptrs, calls, warmup))
        add("C loop -O2", time_c_loop(c_path, s, calls, warmup, C_FLAGS, d))
        add("C loop -O3 -march=native", time_c_loop(c_path, s, calls, warmup, (*C_FLAGS, "-O3", "-march=native"), d))
    f = jax.jit(export.jax_policy_from_spec(s))
    add("jax.jit (baseline)", time_python(lambda x: f(x).block_until_ready(), singles, calls, warmup))
    return rows


def render(res: dict) -> str:
    m = res["machine"]
    lines = [f"# Deploy latency: one observation per call ({res['calls']:,} calls after {res['warmup']:,} warm-up)", "",
             f"Machine: {m['cpu']}, {m['usable_cores']} usable cores, {m['os']}, Python {m['python']}; "
             f"load average before {res['load_before']}, after {res['load_after']} (1, 5, 15 min).",
             f"Versions: {', '.join(f'{k} {v}' for k, v in res['versions'].items())}. C: {res['cc']}.",
             f"Policies: {'; '.join(f'{k}: {v}' for k, v in res['policies'].items())}.", "",
             "| policy | implementation | p50 (µs) | p99 (µs) | max (µs) | mean (µs) | p99 / 1 kHz budget |",
             "|---|---|---:|---:|---:|---:|---:|"]
    for r in res["rows"]:
        lines.append(f"| {r['policy']} | {r['impl']} | {r['p50_us']:.2f} | {r['p99_us']:.2f} | {r['max_us']:.1f} | "
                     f"{r['mean_us']:.2f} | {r['p99_us'] / 1000:.2%} |")
    lines += ["", "Targets (first policy): " + "; ".join(res["targets"]) + "."]
    return "\n".join(lines)


def main(argv=None) -> int:
    p = OneLineParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", metavar="DIR", help="time this run folder's policy instead of the synthetic ones")
    p.add_argument("--which", default="best", choices=("best", "final"))
    p.add_argument("--calls", type=int, default=100_000)
    p.add_argument("--warmup", type=int, default=5_000)
    p.add_argument("--quick", action="store_true", help="10,000 calls")
    p.add_argument("--out", type=Path, default=RESULTS_DIR / "deploy_latency.md")
    args = p.parse_args(argv)
    calls = 10_000 if args.quick else args.calls
    if calls < 100 or args.warmup < 0:
        print("error: --calls must be >= 100 and --warmup >= 0", file=sys.stderr)
        return 2
    from elbow_jax.cli.cpu import configure_cpu

    configure_cpu(single_run=True)
    from elbow_jax import io
    from elbow_jax.deploy import export
    from elbow_jax.deploy.c import find_c_compiler

    if args.run:
        try:
            from elbow_jax.cli import export as export_cli

            specs = {"run": export_cli.run_spec(args.run, args.which)}
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        policies = {"run": f"{args.run} ({specs['run']['learner']}, {args.which})"}
    else:
        specs = {"dqn": synthetic_spec("argmax", (64, 64)), "sac": synthetic_spec("tanh", (256, 256))}
        policies = {"dqn": "3-64-64-11 relu, argmax over 11 levels", "sac": "3-256-256-1 relu, tanh head"}
    cc = find_c_compiler()
    cc_version = subprocess.run([cc, "--version"], capture_output=True, text=True).stdout.splitlines()[0] if cc else "none"
    load_before = [round(v, 2) for v in os.getloadavg()]
    rows = []
    with tempfile.TemporaryDirectory(prefix="deploy_latency_") as tmp:
        for label, spec in specs.items():
            rows += bench_policy(label, spec, calls, args.warmup, Path(tmp))
    first = rows[0]["policy"]
    targets = []
    for impl, lims in TARGETS_US.items():
        r = next((r for r in rows if r["policy"] == first and r["impl"] == impl), None)
        for q, lim in lims.items():
            if r is not None:
                targets.append(f"{impl} {q} {r[q + '_us']:.2f} µs <= {lim:g} µs: {'met' if r[q + '_us'] <= lim else 'NOT met'}")
    versions = {k: v for k, v in io.package_versions().items() if k in ("jax", "jaxlib", "numpy", "python")}
    try:
        from importlib import metadata

        versions.update({k: metadata.version(k) for k in ("onnxruntime", "jax2onnx")})
    except Exception:  # noqa: BLE001  (optional extras)
        pass
    res = {"calls": calls, "warmup": args.warmup, "machine": machine_info(), "load_before": load_before,
           "load_after": [round(v, 2) for v in os.getloadavg()], "versions": versions, "cc": cc_version,
           "policies": policies, "rows": rows, "targets": targets}
    report = render(res)
    print(report)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    io.write_text_atomic(args.out, report + "\n")
    io.write_json_atomic(args.out.with_suffix(".json"), res)
    log(f"wrote {args.out} and {args.out.with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
