"""The reading side of ``benchmarks/profile_sweep.py``: the optimized HLO's opcode counts, the per-op times from
a profiler trace, and the report. Imported by that script."""

from __future__ import annotations

import collections
import gzip
import json
import re
from pathlib import Path


def hlo_opcodes(text: str) -> dict:
    """HLO instruction name -> opcode (fusions: ``fusion:<kind>`` and the ops they fuse that matter)."""
    ops = {}
    comps, current = {}, None
    for line in text.splitlines():
        m = re.match(r"\s*(?:ROOT\s+)?%?([\w.\-]+) = [^=]*? ([a-z\-]+)\(", line)
        head = re.match(r"^(?:ENTRY\s+)?%?([\w.\-]+) ", line)
        if head and line.rstrip().endswith("{"):
            current = head.group(1)
            comps[current] = set()
            continue
        if m:
            name, opcode = m.group(1), m.group(2)
            kind = re.search(r"kind=(k\w+)", line)
            calls = re.search(r"calls=%?([\w.\-]+)", line)
            ops[name] = (opcode + (f":{kind.group(1)}" if kind else ""), calls.group(1) if calls else None)
            if current is not None:
                comps[current].add(opcode)
    out = {}
    for name, (opcode, calls) in ops.items():
        inner = comps.get(calls, set()) if calls else set()
        tags = [t for t in ("dot", "scatter", "gather", "dynamic-update-slice", "reduce", "sort") if t in inner]
        out[name] = opcode + (f"[{','.join(tags)}]" if tags else "")
    return out



def op_times(trace_dir: str, names: dict) -> dict:
    """Self time (us) and count per HLO instruction from the perfetto trace of one profiled call."""
    paths = sorted(Path(trace_dir).rglob("perfetto_trace.json.gz"))
    data = json.load(gzip.open(paths[-1]))
    events = [e for e in (data["traceEvents"] if isinstance(data, dict) else data)
              if e.get("ph") == "X" and e.get("name") in names]
    by_thread = collections.defaultdict(list)
    for e in events:
        by_thread[e.get("tid")].append(e)
    self_us, count = collections.Counter(), collections.Counter()
    for evs in by_thread.values():
        evs.sort(key=lambda e: (e["ts"], -e.get("dur", 0)))
        stack = []  # [end, name, child time]
        for e in evs:
            while stack and e["ts"] >= stack[-1][0]:
                end, name, child, dur = stack.pop()
                self_us[name] += dur - child
                if stack:
                    stack[-1][2] += dur
            stack.append([e["ts"] + e.get("dur", 0), e["name"], 0.0, e.get("dur", 0)])
            count[e["name"]] += 1
        while stack:
            end, name, child, dur = stack.pop()
            self_us[name] += dur - child
            if stack:
                stack[-1][2] += dur
    return {"self_us": dict(self_us), "count": dict(count)}



def _group(ops: dict) -> list:
    g = collections.defaultdict(lambda: [0.0, 0])
    for o in ops.values():
        key = o["opcode"]
        g[key][0] += o["self_us"]
        g[key][1] += o["count"]
    return sorted(g.items(), key=lambda kv: -kv[1][0])



def render(res: dict) -> str:
    m = res["machine"]
    lines = ["# Profile: the README sweep and one run, op by op", "",
             f"Machine: {m['cpu']}, {m['usable_cores']} usable cores; load average at start "
             f"{m['load_avg_1_5_15']}, at the end {[round(x, 2) for x in res['finished_load']]} (timings on a loaded "
             "machine are noisy; ratios hold only between cases measured here). Started " + res["started"] + ".", "",
             "| case | runs | devices | episode wall (s, median) | episode CPU (s) | per run-episode wall (ms) | "
             "achieved GFLOP/s | batched-matmul GFLOP/s (same shapes, f32) | bf16 | % of matmul rate | load |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, c in res["cases"].items():
        lines.append(f"| {name} | {c['runs']} | {c['devices']} | {c['median_wall_s']:.3f} | {c['median_cpu_s']:.3f} | "
                     f"{1000 * c['median_wall_s'] / c['runs']:.1f} | {c['achieved_gflops']:.2f} | "
                     f"{c['matmul_gflops']:.1f} | {c['matmul_bf16_gflops']:.1f} | "
                     f"{100 * c['achieved_gflops'] / c['matmul_gflops']:.0f}% | {c['load'][0]:.1f} |")
    cs = res["cases"]
    if "sweep" in cs and "single" in cs:
        lines += ["", f"README sweep / one run, per episode: {cs['sweep']['median_wall_s'] / cs['single']['median_wall_s']:.2f}x "
                  f"wall, {cs['sweep']['median_cpu_s'] / cs['single']['median_cpu_s']:.2f}x CPU (target <= 6x)."]
    for a, b in (("sweep", "sweep_max_target"), ("single", "single_max_target"), ("sweep", "sweep_all_batched")):
        if a in cs and b in cs:
            lines.append(f"{b} vs {a}: {cs[b]['median_wall_s'] / cs[a]['median_wall_s']:.2f}x wall, "
                         f"{cs[b]['median_cpu_s'] / cs[a]['median_cpu_s']:.2f}x CPU per episode; final states "
                         f"{'bit-identical' if cs[a]['state_sha256'] == cs[b]['state_sha256'] else 'differ'}.")
    lay = cs.get("sweep", {}).get("layouts")
    if lay and "sweep" in cs:  # the same-shape reference above includes the 3-wide input and 21-wide output layers
        lines += ["", f"Against the pure 64x64x64 batched product (runs-major, same process, the update's biggest "
                  f"shape and XLA's best case): the sweep reaches {100 * cs['sweep']['achieved_gflops'] / lay['runs_major']:.0f}%."]
    if lay:
        lines += ["", "Batched 64x64 products (GFLOP/s, same process as the sweep case): runs-major "
                  f"(vmap's layout) {lay['runs_major']:.1f}, batch-major {lay['batch_major']:.1f}; two 64-row "
                  f"passes with shared weights {lay['two_passes']:.1f} against one fused 128-row pass "
                  f"{lay['fused_pass']:.1f}."]
    for name, c in cs.items():
        total = sum(o["self_us"] for o in c["ops"].values()) or 1.0
        lines += ["", f"## {name}: time per op kind (one profiled episode, {c['traced_s']:.2f} s traced, "
                  f"{c['hlo_op_count']} HLO instructions)", "",
                  "| HLO opcode [fused ops] | self time (ms) | share | executions |", "|---|---|---|---|"]
        for key, (us, n) in _group(c["ops"])[:14]:
            lines.append(f"| `{key}` | {us / 1000:.1f} | {100 * us / total:.1f}% | {n} |")
        lines += ["", "| top ops | opcode | self time (ms) | share | executions | us per execution |",
                  "|---|---|---|---|---|---|"]
        for n, o in sorted(c["ops"].items(), key=lambda kv: -kv[1]["self_us"])[:12]:
            lines.append(f"| `{n}` | `{o['opcode']}` | {o['self_us'] / 1000:.1f} | {100 * o['self_us'] / total:.1f}% | "
                         f"{o['count']} | {o['self_us'] / max(o['count'], 1):.1f} |")
    return "\n".join(lines)
