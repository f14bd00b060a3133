"""Time to quality: how much training each learner needs to reach, and keep, a near-optimal greedy policy.

For every learner in the registry (DQN at the paper config and in fast mode,
DDPG/TD3/SAC when present, PPO with its discrete head and its continuous
head (``PPOConfig(discrete=False)``: 8 epochs x 8 minibatches, entropy 3e-3),
PQN, APG), ``--seeds`` seeds (default 5), each in a process of its own with
``configure_cpu(single_run=True)`` as ``train.py``:

- training wall time, compile apart: ``init`` and ``run`` compiled with
  ``lower().compile()``, then the run in chunks of ``eval_every`` history
  rows (chunked runs equal one long run bit for bit), each chunk timed, so
  every in-scan greedy evaluation has a real cumulative wall time;
- the env steps (and seconds) until the in-scan greedy evaluation first
  reaches **and then keeps** (every later evaluation, to the end of training)
  an MSTE within ``--tolerance`` (2 %) of the learner family's yardstick:
  value iteration on the learner's torque levels for discrete learners,
  trajectory optimisation (continuous torque) for continuous ones.

Env steps count every transition of every env, the stagger warm-up of PPO
and PQN included (``n_envs · H / 2`` steps at rest, not learned from).

Peers in the same run, at the same env steps as our PPO / PQN:
Stable-Baselines3's PPO on ``elbow_jax.env.gym`` (``DummyVecEnv`` of ``n_envs``
envs, our PPO's settings, 1 torch thread; ``--sb3-seeds``, default 2, it is
slow), and rejax's PPO and PQN through the gymnax-1.x adapter
(``ttq_rejax.py``), our settings, its greedy MSTE measured in its own scan.

Writes ``benchmarks/results/time_to_quality.md`` (and ``.json``) and the
figure ``docs/time_to_quality.png`` (greedy MSTE against training seconds,
median over seeds with an interquartile band). ``--sweep`` instead measures the
README sweep target: PQN on α ∈ {1, 10} × n_actions ∈ {11, 21} × 4 seeds (16
runs) in one vmapped call, each setting's median against its own
value-iteration optimum (``results/time_to_quality_sweep.md``).

    python benchmarks/time_to_quality.py                  # everything (~15-25 min on 2 quiet cores)
    python benchmarks/time_to_quality.py --quick          # tiny budgets, to check the script
    python benchmarks/time_to_quality.py --only ppo,pqn --skip-peers
    python benchmarks/time_to_quality.py --sweep
    python benchmarks/time_to_quality.py --learners td3 --set td3.policy_noise=0.4 --set td3.expl_noise_min=0.3 \
        --skip-peers --first-seed 5 --yardsticks-from benchmarks/results/time_to_quality.json --out /tmp/td3.md

``--learners`` picks rows by their slug (``dqn_paper dqn_fast ddpg td3 sac ppo_discrete ppo_continuous pqn
apg``); ``--set KEY.FIELD=VALUE`` (repeatable) overrides a ``Config`` or ``HParams`` field of a row or, with a
registry name as ``KEY``, of every row of that learner (``benchmarks/_overrides.py``; unknown names and bad values
exit 2 in one line); ``--first-seed`` moves the seeds (held-out checks of a search's winner).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(ROOT))

from _common import (RESULTS_DIR, OneLineParser, emit_json, family, log, machine_info, package_versions,  # noqa: E402
                     yardstick_mste)
from _overrides import UsageError, slug  # noqa: E402
from _overrides import parse as parse_overrides  # noqa: E402
from time_to_quality_peers import rejax_worker, sb3_worker  # noqa: E402
from time_to_quality_report import FIGURE, sweep_render, write_outputs  # noqa: E402


# label -> (registry name, Config overrides, HParams overrides) or (name, "PRESET_CONFIG", "PRESET_HPARAMS"): the
# names of two dicts in the learner's module (DQN's fast mode); quick budgets replace n_episodes. PPO continuous
# runs the head's defaults (ppo.HEAD_UPDATES 8 x 8, ppo.CONTINUOUS_ENT_COEF 3e-3; issue 22's preset before); its
# former 4 x 4 at entropy 1e-3: --set ppo_continuous.n_epochs=4 --set ppo_continuous.n_minibatches=4 --set
# ppo_continuous.ent_coef=1e-3.
LEARNERS = {
    "DQN paper config": ("dqn", {}, {}),
    "DQN fast mode (8 envs)": ("dqn", "FAST_CONFIG", "FAST_HPARAMS"),  # elbow_jax.agents.dqn's, read in the worker
    "DDPG": ("ddpg", {}, {}),
    "TD3": ("td3", {}, {}),
    "SAC": ("sac", {}, {}),
    "PPO discrete": ("ppo", {}, {}),
    "PPO continuous": ("ppo", {"discrete": False}, {}),
    "PQN": ("pqn", {}, {}),
    "APG": ("apg", {}, {}),
}
KEYS = {"dqn": "dqn", "ddpg": "ddpg", "td3": "td3", "sac": "sac", "ppo": "ppo", "pqn": "pqn", "apg": "apg"}


# ----------------------------------------------------------------------------------------------- workers

def _configure():
    from elbow_jax.cli.cpu import configure_cpu

    configure_cpu(single_run=True)


def rows_env_steps(config) -> tuple[int, int]:
    """``(env steps per history row, warm-up env steps)`` of a learner's config."""
    per_row = config.n_envs * getattr(config, "rollout_steps", getattr(config, "unroll_steps", config.steps_per_episode))
    warm = 0
    if getattr(config, "stagger", False):
        warm = sum(i * config.steps_per_episode // config.n_envs for i in range(config.n_envs))
    return per_row, warm


def resolved(label: str) -> tuple[str, dict, dict]:
    """``LEARNERS[label]`` with a preset's names replaced by the dicts they name."""
    name, cfg_over, hp_over = LEARNERS[label]
    if isinstance(cfg_over, str):  # a preset the learner's module owns (DQN's fast mode)
        import importlib

        module = importlib.import_module(f"elbow_jax.agents.{name}")
        cfg_over, hp_over = getattr(module, cfg_over), getattr(module, hp_over)
    return name, dict(cfg_over), dict(hp_over)


def ours_worker(label: str, seeds: int, quick: bool, overrides: tuple = ({}, {}), first_seed: int = 0) -> dict:
    _configure()
    import jax
    import numpy as np

    jax.config.update("jax_enable_compilation_cache", False)
    from elbow_jax import agents

    name, cfg_over, hp_over = resolved(label)
    learner = agents.get(name)
    cfg_over, hp_over = {**cfg_over, **overrides[0]}, {**hp_over, **overrides[1]}
    if quick:
        cfg_over["n_episodes"] = 20 if name == "dqn" else 40
    config = learner.config(**cfg_over)
    hp = learner.make_hparams(config, **hp_over)
    _, init, run = learner.make_train(config)
    chunk, n_rows = config.eval_every, config.n_episodes
    n_full, tail = divmod(n_rows, chunk)
    key0 = jax.random.PRNGKey(0)
    t0 = time.perf_counter()
    init_c = jax.jit(init).lower(key0, hp).compile()
    state0 = init_c(key0, hp)
    run_j = jax.jit(run, static_argnums=3)
    run_c = run_j.lower(state0, hp, 0, chunk).compile()
    tail_c = run_j.lower(state0, hp, 0, tail).compile() if tail else None
    compile_s = time.perf_counter() - t0
    per_row, warm = rows_env_steps(config)
    out = {"label": label, "learner": name, "family": family(learner, config), "config": repr(config),
           "overrides": [overrides[0], overrides[1]], "seed_list": list(range(first_seed, first_seed + seeds)),
           "compile_s": compile_s, "rows": n_rows, "env_steps_per_row": per_row, "warmup_env_steps": warm,
           "env_steps": n_rows * per_row + warm, "wall_s": [], "cpu_s": [], "init_s": [], "eval_rows": None,
           "eval_mste": [], "eval_wall_s": [], "eval_cpu_s": [], "final_mste": [], "best_mste": []}
    for seed in range(first_seed, first_seed + seeds):
        key = jax.random.PRNGKey(seed)
        t0 = time.perf_counter()
        state = jax.block_until_ready(init_c(key, hp))
        out["init_s"].append(time.perf_counter() - t0)
        wall, cpu, ev, ev_t, ev_c = 0.0, 0.0, [], [], []
        first = 0
        for c in range(n_full + (1 if tail else 0)):
            n = chunk if c < n_full else tail
            fn = run_c if c < n_full else tail_c
            t0, c0 = time.perf_counter(), time.process_time()
            state, hist = jax.block_until_ready(fn(state, hp, first))
            wall += time.perf_counter() - t0
            cpu += time.process_time() - c0
            e = np.asarray(hist["eval_mste"])
            for j in np.where(~np.isnan(e))[0]:
                ev.append((first + int(j), float(e[j])))
                ev_t.append(wall)
                ev_c.append(cpu)
            first += n
        out["wall_s"].append(wall)
        out["cpu_s"].append(cpu)
        out["eval_rows"] = [r for r, _ in ev]
        out["eval_mste"].append([m for _, m in ev])
        out["eval_wall_s"].append(ev_t)
        out["eval_cpu_s"].append(ev_c)
        out["final_mste"].append(ev[-1][1])
        out["best_mste"].append(float(state.best.eval_mste))
        log(f"{label} seed {seed}: {wall:.2f} s, final greedy MSTE {ev[-1][1]:.4f}")
    return out


def yardstick_worker(quick: bool) -> dict:
    _configure()
    from elbow_jax.env import EnvParams

    out = {"vi": {}, "trajopt": None}
    for alpha in (1.0, 10.0):
        for n in (11, 21):
            p = EnvParams(alpha=alpha, n_actions=n, max_actions=max(n, 11))
            out["vi"][f"{alpha:g},{n}"] = yardstick_mste(p, "discrete", quick)
            log(f"value iteration alpha={alpha:g} n_actions={n}: MSTE {out['vi'][f'{alpha:g},{n}']:.5f}")
    # the full trajopt even when quick: its yardstick is the same one in every table
    out["trajopt"] = yardstick_mste(EnvParams(), "continuous")
    log(f"trajopt: MSTE {out['trajopt']:.5f}")
    return out


def sweep_worker(quick: bool) -> dict:
    """PQN over α ∈ {1, 10} × n_actions ∈ {11, 21} × 4 seeds in one vmapped, jitted call on one device
    (``sweep.py --agent pqn`` shards the same grid over the cores)."""
    os.environ.setdefault("XLA_FLAGS", "")
    _configure()
    import jax
    import jax.numpy as jnp
    import numpy as np

    from elbow_jax.agents import pqn

    cfg = pqn.PQNConfig(max_actions=21, **({"n_episodes": 40} if quick else {}))
    settings = [(a, n) for a in (1.0, 10.0) for n in (11, 21)]
    hps = [pqn.make_hparams(cfg, alpha=a, n_actions=n) for a, n in settings for _ in range(4)]
    keys = jnp.stack([jax.random.PRNGKey(s) for _ in settings for s in range(4)])
    hp = jax.tree.map(lambda *x: jnp.stack(x), *hps)
    train = jax.jit(jax.vmap(pqn.make_train(cfg)[0]))
    t0 = time.perf_counter()
    compiled = train.lower(keys, hp).compile()
    compile_s = time.perf_counter() - t0
    t0, c0 = time.perf_counter(), time.process_time()
    state, hist = jax.block_until_ready(compiled(keys, hp))
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0

    # the in-scan greedy MSTE of each run's best parameters (the env is deterministic: the same episode
    # evaluate.evaluate would play from the reset state)
    mste = np.asarray(state.best.eval_mste).reshape(len(settings), 4)
    final = np.asarray(hist["eval_mste"])[:, -1].reshape(len(settings), 4)
    return {"compile_s": compile_s, "wall_s": wall, "cpu_s": cpu, "settings": settings, "mste": mste.tolist(),
            "final_mste": final.tolist(),
            "env_steps_per_run": cfg.n_episodes * cfg.n_envs * cfg.rollout_steps, "config": repr(cfg)}


# ----------------------------------------------------------------------------------------------- orchestrator

def _worker(args_list: list[str]) -> dict:
    env = {**os.environ}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), *args_list], env=env, capture_output=True,
                          text=True)
    results = [line[7:] for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    for line in proc.stderr.splitlines():
        if line.startswith("["):
            print(line, file=sys.stderr, flush=True)
    if proc.returncode != 0 or not results:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-6:]
        raise RuntimeError(f"worker {' '.join(args_list)} failed (exit {proc.returncode}): " + " | ".join(tail))
    return json.loads(results[-1])


def orchestrate(args) -> dict:
    from elbow_jax import agents

    res = {"machine": machine_info(), "versions": package_versions(("jax", "jaxlib", "flax", "optax", "numpy", "torch",
                                                                     "stable-baselines3", "rejax", "gymnax")),
           "started": time.strftime("%Y-%m-%d %H:%M:%S"), "quick": args.quick, "tolerance": args.tolerance,
           "seeds": args.seeds}
    log(f"load average at start {res['machine']['load_avg_1_5_15']}")
    log("yardsticks (value iteration, trajopt)")
    if args.yardsticks_from is not None:  # a search's shortcut: the yardsticks are deterministic
        res["yardsticks"] = json.loads(args.yardsticks_from.read_text())["yardsticks"]
        res["yardsticks_from"] = str(args.yardsticks_from)
    else:
        res["yardsticks"] = _worker(["--worker", "yardsticks"] + (["--quick"] if args.quick else []))
    res["ours"] = []
    res["overrides"], res["first_seed"] = args.set or [], args.first_seed
    for label in args.rows:
        log(f"{label}: {args.seeds} seed(s)" + (f" from seed {args.first_seed}" if args.first_seed else "")
            + (f", overrides {args.overrides[label]}" if label in args.overrides else ""))
        r = _worker(["--worker", "ours", "--label", label, "--seeds", str(args.seeds),
                     "--first-seed", str(args.first_seed), "--overrides", json.dumps(args.overrides.get(label, [{}, {}]))]
                    + (["--quick"] if args.quick else []))
        r["load_after"] = os.getloadavg()[0]
        res["ours"].append(r)
    res["peers"] = {}
    if not args.skip_peers:
        for algo in ("ppo", "pqn"):
            log(f"rejax {algo}: {args.seeds} seed(s)")
            try:
                res["peers"][f"rejax {algo}"] = _worker(["--worker", "rejax", "--algo", algo, "--seeds",
                                                         str(args.seeds)] + (["--quick"] if args.quick else []))
            except RuntimeError as err:
                res["peers"][f"rejax {algo}"] = {"error": str(err)}
                log(f"rejax {algo} failed: {err}")
        sb3 = []
        for seed in range(args.sb3_seeds):
            log(f"SB3 PPO seed {seed}")
            sb3.append(_worker(["--worker", "sb3", "--seed", str(seed)] + (["--quick"] if args.quick else [])))
        res["peers"]["sb3 ppo"] = sb3
    res["finished"] = time.strftime("%Y-%m-%d %H:%M:%S")
    res["load_at_end"] = [round(v, 2) for v in os.getloadavg()]
    return res


def select_rows(args) -> tuple[list[str], dict]:
    """The labels ``--only`` and ``--learners`` keep (present in the registry), and their ``--set`` overrides."""
    from elbow_jax import agents

    present = set(agents.names())
    only = set(args.only.split(",")) if args.only else None
    wanted = set(args.learners.split(",")) if args.learners else None
    unknown = sorted((wanted or set()) - {slug(label) for label in LEARNERS})
    if unknown:
        raise UsageError(f"--learners: unknown row(s) {', '.join(unknown)}; choose from "
                         + ", ".join(slug(label) for label in LEARNERS))
    rows = [label for label, (name, _, _) in LEARNERS.items() if name in present and (not only or name in only)
            and (not wanted or slug(label) in wanted)]
    overrides = parse_overrides(args.set or [], {label: resolved(label) for label in rows}, agents.get)
    return rows, {label: [c, h] for label, (c, h) in overrides.items()}


def main(argv=None) -> int:
    parser = OneLineParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--sb3-seeds", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="tiny budgets (checks the script, numbers meaningless)")
    parser.add_argument("--only", default=None, help="comma-separated registry names (dqn,ppo,pqn,...)")
    parser.add_argument("--learners", default=None,
                        help="comma-separated rows: " + ", ".join(slug(label) for label in LEARNERS))
    parser.add_argument("--set", action="append", default=None, metavar="KEY.FIELD=VALUE",
                        help="override a Config or HParams field of a row (td3.policy_noise=0.4) or of every row of "
                             "a learner (ppo.lr=1e-3); repeatable")
    parser.add_argument("--first-seed", type=int, default=0, help="seeds first-seed .. first-seed+seeds-1 [0]")
    parser.add_argument("--yardsticks-from", type=Path, default=None,
                        help="read the yardsticks from a saved run's JSON instead of recomputing them (searches)")
    parser.add_argument("--skip-peers", action="store_true")
    parser.add_argument("--tolerance", type=float, default=0.02)
    parser.add_argument("--sweep", action="store_true", help="measure the README sweep target with PQN instead")
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--figure", type=Path, default=None,
                        help="the figure's path [docs/time_to_quality.png; beside --out when --out is given]")
    parser.add_argument("--from-json", type=Path, default=None, help="re-render the table and figure of a saved run")
    parser.add_argument("--worker", choices=["ours", "yardsticks", "rejax", "sb3", "sweep"], help=argparse.SUPPRESS)
    parser.add_argument("--label", help=argparse.SUPPRESS)
    parser.add_argument("--algo", help=argparse.SUPPRESS)
    parser.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument("--overrides", default="[{}, {}]", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.seeds < 1 or args.sb3_seeds < 0 or not 0 <= args.tolerance < 1 or args.first_seed < 0:
        print("error: --seeds must be >= 1, --sb3-seeds >= 0, --first-seed >= 0 and --tolerance in [0, 1)",
              file=sys.stderr)
        return 2
    if args.sweep and (args.set or args.learners is not None):
        print("time_to_quality.py: error: --sweep runs the README sweep's own PQN config: --set and --learners do not "
              "apply to it", file=sys.stderr)
        return 2
    if args.worker is None and not args.sweep and args.from_json is None:
        try:
            args.rows, args.overrides = select_rows(args)
        except UsageError as err:
            print(f"time_to_quality.py: error: {err}", file=sys.stderr)
            return 2
        if args.yardsticks_from is not None and not args.yardsticks_from.is_file():
            print(f"time_to_quality.py: error: --yardsticks-from {args.yardsticks_from}: no such file", file=sys.stderr)
            return 2
        if not args.rows:
            print("time_to_quality.py: error: --only / --learners select no row", file=sys.stderr)
            return 2
    if args.worker == "ours":
        emit_json(ours_worker(args.label, args.seeds, args.quick, tuple(json.loads(args.overrides)), args.first_seed))
    elif args.worker == "yardsticks":
        emit_json(yardstick_worker(args.quick))
    elif args.worker == "rejax":
        emit_json(rejax_worker(args.algo, args.seeds, args.quick))
    elif args.worker == "sb3":
        emit_json(sb3_worker(args.seed, args.quick))
    elif args.worker == "sweep":
        emit_json(sweep_worker(args.quick))
    elif args.from_json is not None:
        try:
            saved = json.loads(args.from_json.read_text())
        except (OSError, ValueError) as err:
            saved = {"error": str(err)}
        if not isinstance(saved, dict) or not {"machine", "ours", "yardsticks"} <= set(saved):
            why = saved.get("error", "no machine/ours/yardsticks keys") if isinstance(saved, dict) else "not an object"
            print(f"time_to_quality.py: error: --from-json {args.from_json}: not a saved time-to-quality run ({why})",
                  file=sys.stderr)
            return 2
        write_outputs(saved, args.out or RESULTS_DIR / "time_to_quality.md")
    elif args.sweep:
        from elbow_jax.io import write_text_atomic

        out = args.out or RESULTS_DIR / "time_to_quality_sweep.md"
        try:
            ys = _worker(["--worker", "yardsticks"] + (["--quick"] if args.quick else []))
            r = _worker(["--worker", "sweep"] + (["--quick"] if args.quick else []))
        except RuntimeError as err:
            print(f"error: {err}", file=sys.stderr)
            return 1
        report = sweep_render(r, ys, 0.05)
        print(report)
        write_text_atomic(out, report + "\n")
        write_text_atomic(out.with_suffix(".json"), json.dumps({"sweep": r, "yardsticks": ys}, indent=1) + "\n")
    else:
        try:
            res = orchestrate(args)
        except RuntimeError as err:
            print(f"error: {err}", file=sys.stderr)
            return 1
        # a subset (--only, --out) keeps the README's figure: its own figure goes beside its table
        figure = args.figure or (FIGURE if args.out is None else args.out.with_suffix(".png"))
        write_outputs(res, args.out or RESULTS_DIR / "time_to_quality.md", figure)
    return 0


if __name__ == "__main__":
    sys.exit(main())
