"""Train one DQN on the elbow MDP and write a run folder: ``python -m elbow_jax.train`` (or ``train.py``).

Defaults are the paper's setup (1 env, 300 episodes x 300 steps, one gradient
step per env step, θ_d = π/4) on the documented env defaults (dt 0.02 s,
±5 N·m, 11 torque levels, α = 1, β = 0.001). Every hyperparameter and env
setting has a flag; ``--help`` lists them.

The training scan runs in jitted chunks of ``--chunk-episodes`` episodes (the
progress bar and the checkpoint advance once per chunk, never per step). After
each chunk the ``TrainState``, the episode index and the history so far are
saved to ``checkpoint.msgpack`` (atomically), so ``--resume DIR`` continues an
interrupted run (Ctrl-C included) and finishes with the same result as an
uninterrupted run. The folder's files are described in :mod:`elbow_jax.io`;
the figures in :mod:`elbow_jax.plots.training`.

Bad input (a non-number, n_actions < 2, dt <= 0, 0 episodes, a missing or
foreign ``--resume`` folder, flags that contradict the resumed run) prints one
line to stderr and exits with status 2 before anything is written.
"""

from __future__ import annotations

import argparse
import datetime
import math
import os
import shlex
import sys
import time
from pathlib import Path

PROG = "train.py"
DEFAULT_CHUNK_EPISODES = 10
DEFAULT_CACHE_DIR = Path.home() / ".cache" / "elbow_jax" / "jax_cache"
EXIT_USAGE, EXIT_INTERRUPTED = 2, 130

# Flags that define the result (stored under "args" in config.json and checked on --resume).
CONFIG_FLAGS = {  # flag dest -> DQNConfig field
    "hidden": "hidden", "max_actions": "max_actions", "buffer_size": "buffer_size", "batch_size": "batch_size",
    "n_envs": "n_envs", "episodes": "n_episodes", "steps": "steps_per_episode",
    "learning_starts": "learning_starts", "updates_per_step": "updates_per_step",
    "target_update": "target_update_period",
}
AGENT_FLAGS = ("lr", "gamma", "eps_start", "eps_decay", "eps_min", "double_dqn", "huber")
ENV_FLAGS = ("alpha", "beta", "n_actions", "dt", "torque_max", "theta_desired", "integrator")
RESULT_FLAGS = (*CONFIG_FLAGS, *AGENT_FLAGS, *ENV_FLAGS, "polyak", "seed")


class UsageError(Exception):
    """Bad command-line input: reported as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one clear line instead of usage + message
        raise UsageError(message)


# --------------------------------------------------------------------------- flag types

def _number(kind, check=None, what=""):
    def parse(text):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'}, got {text!r}")
        if kind is float and not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
        if check is not None and not check(value):
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
        return value

    return parse


_pos_int = _number(int, lambda v: v >= 1, "a positive integer")
_nonneg_int = _number(int, lambda v: v >= 0, "an integer >= 0")
_pos_float = _number(float, lambda v: v > 0, "> 0")
_nonneg_float = _number(float, lambda v: v >= 0, ">= 0")
_unit_float = _number(float, lambda v: 0 <= v <= 1, "in [0, 1]")
_any_float = _number(float)


def _n_actions(text):
    value = _number(int)(text)
    if value < 2:
        raise argparse.ArgumentTypeError(f"must be an integer >= 2, got {text!r}")
    return value


def _hidden(text):
    try:
        widths = tuple(int(w) for w in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers such as 64,64, got {text!r}")
    if not widths or any(w < 1 for w in widths):
        raise argparse.ArgumentTypeError(f"widths must be positive integers, got {text!r}")
    return widths


def _polyak(text):
    value = _number(float)(text)
    if not 0 < value <= 1:
        raise argparse.ArgumentTypeError(f"the Polyak rate must be in (0, 1], got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG, description="Train a DQN torque controller for the 1-DOF elbow (paper defaults; "
                "[brackets] give each default).", allow_abbrev=False)
    # Every default is None: resolved later (from the library defaults, or from the resumed run).
    g = p.add_argument_group("MDP (env)")
    g.add_argument("--alpha", type=_nonneg_float, help="reward weight on e² (1/rad²) [1.0]")
    g.add_argument("--beta", type=_nonneg_float, help="reward weight on τ² (1/(N·m)²) [0.001]")
    g.add_argument("--n-actions", type=_n_actions, help="number of torque levels [11]")
    g.add_argument("--dt", type=_pos_float, help="control period (s) [0.02]")
    g.add_argument("--torque-max", type=_pos_float, help="torque bound (N·m) [5.0]")
    g.add_argument("--theta-desired", type=_any_float, help="constant target angle (rad) [π/4]")
    g.add_argument("--integrator", choices=("euler", "semi_implicit_euler", "rk4"), help="ODE integrator [rk4]")
    g = p.add_argument_group("DQN")
    g.add_argument("--episodes", type=_pos_int, help="training episodes [300]")
    g.add_argument("--steps", type=_pos_int, help="steps per episode (the horizon) [300]")
    g.add_argument("--n-envs", type=_pos_int, help="envs stepped together, N transitions per update (fast mode "
                   "when > 1: pair it with fewer --episodes and --eps-decay 0.995**N) [1]")
    g.add_argument("--lr", type=_pos_float, help="Adam learning rate [1e-3]")
    g.add_argument("--gamma", type=_unit_float, help="discount factor [0.99]")
    g.add_argument("--eps-start", type=_unit_float, help="initial ε [1.0]")
    g.add_argument("--eps-decay", type=_number(float, lambda v: 0 < v <= 1, "in (0, 1]"),
                   help="ε factor per episode [0.995]")
    g.add_argument("--eps-min", type=_unit_float, help="ε floor [0.05]")
    g.add_argument("--double-dqn", action=argparse.BooleanOptionalAction, help="Double-DQN target [off]")
    g.add_argument("--huber", action=argparse.BooleanOptionalAction, help="Huber loss instead of MSE [off]")
    g.add_argument("--buffer-size", type=_pos_int, help="replay capacity (transitions) [10000]")
    g.add_argument("--batch-size", type=_pos_int, help="minibatch size [64]")
    g.add_argument("--learning-starts", type=_nonneg_int, help="transitions stored before learning [1000]")
    g.add_argument("--updates-per-step", type=_pos_int, help="gradient steps per (vectorized) env step [1]")
    g.add_argument("--target-update", type=_pos_int, help="env steps between hard target copies [500]")
    g.add_argument("--polyak", type=_polyak, nargs="?", const=0.005, metavar="TAU",
                   help="soft target update with rate TAU after every gradient step (bare flag: 0.005)")
    g.add_argument("--hidden", type=_hidden, help="hidden layer widths, comma-separated [64,64]")
    g.add_argument("--max-actions", type=_n_actions, help="Q-network outputs (>= n_actions) [n_actions]")
    g.add_argument("--seed", type=_nonneg_int, help="PRNG seed [0]")
    g = p.add_argument_group("run")
    g.add_argument("--out", help="run folder [runs/<name or timestamp>]")
    g.add_argument("--name", help="run name: the folder runs/NAME when --out is not given")
    g.add_argument("--resume", metavar="DIR", help="continue the interrupted run in DIR from its last chunk")
    g.add_argument("--chunk-episodes", type=_pos_int,
                   help=f"episodes per jitted chunk (progress and checkpoint period) [{DEFAULT_CHUNK_EPISODES}]")
    g.add_argument("--stop-after", type=_pos_int, metavar="N",
                   help="stop (resumable, exit 0) once N more episodes are done, at a chunk boundary")
    g.add_argument("--no-plots", action="store_true", help="skip the five PNG figures")
    g.add_argument("--no-compare", action="store_true", help="skip the comparison table at the end")
    return p


def parse_args(argv=None) -> argparse.Namespace:
    """Parse ``argv`` (no jax import); ``UsageError`` on bad input."""
    return build_parser().parse_args(argv)


# --------------------------------------------------------------------------- resolution

def library_defaults() -> dict:
    """The default of every result flag, from ``DQNConfig``, ``HParams`` and ``EnvParams``."""
    from elbow_jax.agents.dqn import DQNConfig, HParams

    cfg, hp = DQNConfig(), HParams()
    out = {flag: getattr(cfg, field) for flag, field in CONFIG_FLAGS.items()}
    out["hidden"] = tuple(cfg.hidden)
    out["max_actions"] = None  # = n_actions
    out.update({name: getattr(hp, name) for name in AGENT_FLAGS})
    env = hp.env
    out.update(alpha=env.alpha, beta=env.beta, n_actions=env.n_actions, dt=env.dt, torque_max=env.torque_max,
               theta_desired=float(env.reference.theta), integrator=env.integrator)
    out["polyak"] = None
    out["seed"] = 0
    return {k: (float(v) if isinstance(v, float) else v) for k, v in out.items()}


def _normalize(value):
    return list(value) if isinstance(value, tuple) else value


def _explicit(args: argparse.Namespace) -> dict:
    return {k: _normalize(getattr(args, k)) for k in RESULT_FLAGS if getattr(args, k) is not None}


def build_objects(resolved: dict):
    """``(DQNConfig, HParams)`` of resolved flags; ``ValueError`` on an inconsistent combination."""
    from elbow_jax.agents.dqn import DQNConfig, make_hparams

    n_actions = int(resolved["n_actions"])
    max_actions = n_actions if resolved["max_actions"] is None else int(resolved["max_actions"])
    if max_actions < n_actions:
        raise ValueError(f"--max-actions ({max_actions}) must be >= --n-actions ({n_actions})")
    polyak = resolved["polyak"] is not None
    config = DQNConfig(
        hidden=tuple(int(h) for h in resolved["hidden"]), max_actions=max_actions,
        buffer_size=resolved["buffer_size"], batch_size=resolved["batch_size"], n_envs=resolved["n_envs"],
        n_episodes=resolved["episodes"], steps_per_episode=resolved["steps"],
        learning_starts=resolved["learning_starts"], updates_per_step=resolved["updates_per_step"],
        target_update_period=resolved["target_update"], polyak=polyak,
    ).validate()
    hp = make_hparams(
        config, lr=resolved["lr"], gamma=resolved["gamma"], eps_start=resolved["eps_start"],
        eps_decay=resolved["eps_decay"], eps_min=resolved["eps_min"], double_dqn=bool(resolved["double_dqn"]),
        huber=bool(resolved["huber"]), target_tau=resolved["polyak"] if polyak else 0.005,
        alpha=resolved["alpha"], beta=resolved["beta"], n_actions=n_actions, dt=resolved["dt"],
        torque_max=resolved["torque_max"], theta_desired=resolved["theta_desired"],
        integrator=resolved["integrator"],
    )
    return config, hp


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def resolve(args: argparse.Namespace) -> dict:
    """Everything a run needs, checked, without writing anything; ``UsageError`` on bad input."""
    from elbow_jax import io

    explicit = _explicit(args)
    resume = args.resume is not None
    stored = None
    if resume:
        if args.out is not None or args.name is not None:
            raise UsageError("--out/--name cannot be combined with --resume (a run continues in its own folder)")
        out = Path(args.resume)
        if not out.is_dir():
            raise UsageError(f"--resume {args.resume}: no such folder")
        try:
            stored = io.read_config(out)
        except ValueError as exc:
            raise UsageError(f"--resume {args.resume}: {exc}") from None
        stored_args = stored.get("args") or {}
        missing = [k for k in RESULT_FLAGS if k not in stored_args]
        if missing:
            raise UsageError(f"--resume {args.resume}: config.json was not written by train.py (no {missing[0]!r})")
        for k, v in explicit.items():
            if _normalize(stored_args[k]) != v:
                raise UsageError(f"--resume {args.resume}: the run was made with {_flag(k)} "
                                 f"{_show(stored_args[k])}, not {_show(v)} (another config)")
        resolved = {k: _normalize(stored_args[k]) for k in RESULT_FLAGS}
        chunk = args.chunk_episodes or stored.get("chunk_episodes") or DEFAULT_CHUNK_EPISODES
    else:
        resolved = {k: _normalize(v) for k, v in library_defaults().items()}
        resolved.update(explicit)
        chunk = args.chunk_episodes or DEFAULT_CHUNK_EPISODES
        if args.out is not None:
            out = Path(args.out)
        else:
            out = Path("runs") / (args.name or datetime.datetime.now().strftime("%Y%m%d-%H%M%S"))
        if out.exists() and (not out.is_dir() or any(out.iterdir())):
            raise UsageError(f"output folder {str(out)!r} exists and is not empty "
                             f"(choose another --out, or continue it with --resume {out})")
    try:
        config, hp = build_objects(resolved)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    record = io.config_record(config, hp, resolved["seed"], args=resolved)
    if stored is not None and stored.get("fingerprint") != record["fingerprint"]:
        raise UsageError(f"--resume {args.resume}: the stored config does not rebuild to the same run "
                         "(written by another version?)")
    if resume and (out / io.CHECKPOINT_FILE).exists():
        try:
            header = io.checkpoint_header(out / io.CHECKPOINT_FILE, record["fingerprint"])
        except ValueError as exc:
            raise UsageError(f"--resume {args.resume}: {exc}") from None
        if not 0 <= header["episodes_done"] <= config.n_episodes:
            raise UsageError(f"--resume {args.resume}: checkpoint has {header['episodes_done']} episodes, "
                             f"the run {config.n_episodes}")
    return {"out": out, "resume": resume, "config": config, "hparams": hp, "resolved": resolved,
            "record": record, "chunk_episodes": int(chunk), "plots": not args.no_plots,
            "compare": not args.no_compare, "stored": stored, "stop_after": args.stop_after}


def _show(v) -> str:
    return ",".join(str(x) for x in v) if isinstance(v, list) else str(v)


# --------------------------------------------------------------------------- runtime setup

def configure_runtime_before_jax() -> str:
    """Pin a single run the fastest way (``elbow_jax._cpu``) if jax is not imported yet."""
    if "jax" in sys.modules:
        return "jax already imported: CPU settings left as they are"
    try:
        from elbow_jax._cpu import configure_cpu
    except ImportError:
        return "elbow_jax._cpu not available: XLA default threading"
    result = configure_cpu(single_run=True)
    return f"configure_cpu(single_run=True): {result}" if result is not None else "configure_cpu(single_run=True)"


def enable_compilation_cache() -> str | None:
    """Turn on JAX's persistent compilation cache (``$ELBOW_JAX_CACHE_DIR``, '' disables it)."""
    import jax

    path = os.environ.get("ELBOW_JAX_CACHE_DIR", str(DEFAULT_CACHE_DIR))
    if not path:
        return None
    try:
        Path(path).mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return path


def chunk_sizes(first_episode: int, n_episodes: int, chunk: int) -> list[int]:
    """Chunk lengths that cover episodes ``first_episode .. n_episodes-1`` on the grid of ``chunk``."""
    sizes, ep = [], first_episode
    while ep < n_episodes:
        n = min(chunk - ep % chunk, n_episodes - ep)
        sizes.append(n)
        ep += n
    return sizes


# --------------------------------------------------------------------------- the run

def execute(spec: dict, argv_for_record: list[str] | None = None, cpu_note: str = "") -> int:
    """Train, evaluate and write the run folder of a :func:`resolve` spec; return the exit status.

    Ctrl-C at any point leaves the folder as the last completed write left it
    (every write is atomic; the checkpoint is that of the last finished chunk).
    """
    try:
        return _execute(spec, argv_for_record, cpu_note)
    except KeyboardInterrupt:
        print(f"\n{PROG}: interrupted; the folder is consistent. Continue with: "
              f"python train.py --resume {spec['out']}", file=sys.stderr)
        return EXIT_INTERRUPTED


def _execute(spec: dict, argv_for_record: list[str] | None, cpu_note: str) -> int:
    import jax
    import jax.numpy as jnp
    import numpy as np
    from tqdm import tqdm

    from elbow_jax import evaluate, io
    from elbow_jax.agents import dqn

    out: Path = spec["out"]
    config, hp, record = spec["config"], spec["hparams"], dict(spec["record"])
    seed, chunk = int(spec["resolved"]["seed"]), spec["chunk_episodes"]
    cache_dir = enable_compilation_cache()

    out.mkdir(parents=True, exist_ok=True)
    command = [PROG, *(argv_for_record if argv_for_record is not None else sys.argv[1:])]
    record.update(status="running", chunk_episodes=chunk, versions=io.package_versions(),
                  command=shlex.join(command), cpu_setting=cpu_note, compilation_cache=cache_dir,
                  created=datetime.datetime.now().isoformat(timespec="seconds"))
    if spec["stored"] is not None:
        record["created"] = spec["stored"].get("created", record["created"])
        record["resumed"] = [*spec["stored"].get("resumed", []), shlex.join(command)]
    io.write_json_atomic(out / io.CONFIG_FILE, record)
    if config.n_episodes * config.steps_per_episode * config.n_envs < config.learning_starts:
        print(f"{PROG}: warning: {config.n_episodes * config.steps_per_episode * config.n_envs} transitions "
              f"< --learning-starts {config.learning_starts}: no gradient step will be taken", file=sys.stderr)

    train, init, run = dqn.make_train(config)
    key = jax.random.PRNGKey(seed)
    t_compile = time.perf_counter()
    init_c = jax.jit(init).lower(key, hp).compile()
    compile_s = time.perf_counter() - t_compile
    state = init_c(key, hp)
    done, history, prev_train_s = 0, {k: np.zeros((0,), np.float32) for k in io.HISTORY_KEYS}, 0.0
    ckpt = out / io.CHECKPOINT_FILE
    if spec["resume"] and ckpt.exists():
        try:
            state, done, history, prev_train_s = io.load_checkpoint(ckpt, state, record["fingerprint"])
        except ValueError as exc:
            print(f"{PROG}: error: --resume {out}: {exc}", file=sys.stderr)
            return EXIT_USAGE
        state = jax.device_put(state)

    sizes = chunk_sizes(done, config.n_episodes, chunk)
    run_jit = jax.jit(run, static_argnums=3)
    compiled = {}
    t_compile = time.perf_counter()
    for n in sorted(set(sizes)):
        compiled[n] = run_jit.lower(state, hp, jnp.int32(done), n).compile()
    compile_s += time.perf_counter() - t_compile
    print(f"compiled in {compile_s:.1f} s (chunks of {sorted(set(sizes))} episodes; "
          f"cache {cache_dir or 'off'})", file=sys.stderr)

    train_s, budget = 0.0, spec.get("stop_after")
    bar = tqdm(total=config.n_episodes, initial=done, desc="train", unit="ep", file=sys.stderr,
               dynamic_ncols=True, mininterval=0.0)
    try:
        for n in sizes:
            if budget is not None and budget <= 0:
                bar.close()
                print(f"{PROG}: stopped after {done}/{config.n_episodes} episodes (--stop-after). "
                      f"Continue with: python train.py --resume {out}", file=sys.stderr)
                return 0
            t0 = time.perf_counter()
            state, h = compiled[n](state, hp, jnp.int32(done))
            h = jax.device_get(h)
            jax.block_until_ready(state)
            train_s += time.perf_counter() - t0
            history = {k: np.concatenate([history[k], np.asarray(h[k])]) for k in io.HISTORY_KEYS}
            done += n
            budget = None if budget is None else budget - n
            io.save_checkpoint(ckpt, state, done, history, record["fingerprint"], prev_train_s + train_s)
            bar.update(n)
            bar.set_postfix({"episode": done, "eps": f"{h['epsilon'][-1]:.3f}",
                             "return": f"{h['episode_return'][-1]:.2f}", "loss": f"{h['loss'][-1]:.3g}",
                             "mste": f"{h['mste'][-1]:.4f}"})
    except KeyboardInterrupt:
        bar.close()
        print(f"\n{PROG}: interrupted after {done}/{config.n_episodes} episodes; the folder is consistent. "
              f"Continue with: python train.py --resume {out}", file=sys.stderr)
        return EXIT_INTERRUPTED
    bar.close()
    train_s += prev_train_s

    t_eval = time.perf_counter()
    eval_fn = jax.jit(lambda q, k: evaluate.evaluate(dqn.greedy_policy(q, config), hp.env, k, gamma=hp.gamma))
    traj, m = jax.device_get(eval_fn(state.q_params, jax.random.PRNGKey(seed)))
    eval_s = time.perf_counter() - t_eval
    n_transitions = config.n_episodes * config.steps_per_episode * config.n_envs
    metrics = {k: float(v) for k, v in m.items()}
    metrics.update(train_time_s=train_s, compile_time_s=compile_s, eval_time_s=eval_s,
                   env_steps=n_transitions, env_steps_per_s=n_transitions / train_s if train_s > 0 else None,
                   gradient_steps=_gradient_steps(config),
                   final_train_episode_mste=float(history["mste"][-1]),
                   final_train_episode_return=float(history["episode_return"][-1]))

    io.save_params(out / io.PARAMS_FILE, dqn.params_tree(state.q_params, config))
    io.write_history_csv(out / io.HISTORY_FILE, history)
    figures = {}
    if spec["plots"]:
        from elbow_jax.plots import training as training_plots

        figures = {k: p.name for k, p in training_plots.write_all(history, traj, out, float(hp.env.torque_max)).items()}
    io.write_json_atomic(out / io.METRICS_FILE, metrics)
    record.update(status="complete", figures=figures,
                  timings={"compile_s": compile_s, "train_s": train_s, "eval_s": eval_s},
                  finished=datetime.datetime.now().isoformat(timespec="seconds"))
    io.write_json_atomic(out / io.CONFIG_FILE, record)
    print(summary(out, metrics))
    if spec["compare"]:
        _print_comparison(out, dqn.greedy_policy(state.q_params, config), hp.env, float(hp.gamma))
    return 0


def _gradient_steps(config) -> int:
    total_steps = config.n_episodes * config.steps_per_episode
    first = max(0, math.ceil(config.learning_starts / config.n_envs) - 1)
    return max(0, total_steps - first) * config.updates_per_step


def summary(out: Path, m: dict) -> str:
    """A few lines: where the run is, the greedy policy's metrics, the timings."""
    settle = "never" if not math.isfinite(m["settling_time"]) else f"{m['settling_time']:.2f} s"
    return "\n".join([
        f"run folder: {out}",
        f"greedy policy: MSTE {m['mste']:.4f} rad² (with initial state {m['mste_with_initial']:.4f}), "
        f"steady-state MSE {m['steady_state_mse']:.2e} rad², settling {settle}, overshoot {m['overshoot']:.3f} rad, "
        f"Σ|τ| {m['sum_abs_tau']:.1f} N·m, return {m['episode_return']:.2f}",
        f"time: compile {m['compile_time_s']:.1f} s, train {m['train_time_s']:.1f} s "
        f"({m['env_steps_per_s']:.0f} env steps/s)" if m["env_steps_per_s"] else
        f"time: compile {m['compile_time_s']:.1f} s",
    ])


def _print_comparison(out: Path, policy, env_params, gamma: float) -> None:
    """The DQN against the reference controllers (``elbow_jax.compare``, when installed) on the training MDP."""
    try:
        from elbow_jax import compare as compare_mod
    except ImportError:
        return
    if not hasattr(compare_mod, "compare"):
        return
    from elbow_jax import io

    try:
        t0 = time.perf_counter()
        policies = {"dqn": policy, **compare_mod.reference_policies(env_params, gamma)}
        rows = compare_mod.compare(policies, env_params, gamma=gamma)
        table = compare_mod.format_table(rows)
    except Exception as exc:  # an optional extra: never fail a finished run over it
        print(f"{PROG}: comparison skipped ({type(exc).__name__}: {exc})", file=sys.stderr)
        return
    io.write_text_atomic(out / "comparison.md", table + "\n")
    print(f"\ncomparison on the training MDP ({time.perf_counter() - t0:.1f} s; also in {out / 'comparison.md'}):")
    print(table)


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point; returns the exit status (0, 2 bad input, 130 interrupted)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        args = parse_args(argv)
        cpu_note = configure_runtime_before_jax()
        spec = resolve(args)
    except UsageError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    return execute(spec, argv, cpu_note)


if __name__ == "__main__":
    sys.exit(main())
