"""Shared helpers of the training benchmarks: machine info, peer settings, greedy MSTE, atomic writes.

Nothing here imports jax, torch or Stable-Baselines3 at module level, so each
benchmark worker process chooses its own threading settings before those load.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import tempfile
from importlib import metadata
from pathlib import Path

RESULTS_DIR = Path(__file__).resolve().parent / "results"


@dataclasses.dataclass(frozen=True)
class PeerSettings:
    """The DQN settings a peer (PyTorch, SB3) must share with ``elbow_jax.agents.dqn``.

    Built by :func:`peer_settings` from ``DQNConfig`` and ``HParams`` defaults,
    so the peers follow our defaults when they change.
    """

    n_episodes: int
    steps_per_episode: int
    hidden: tuple[int, ...]
    lr: float
    gamma: float
    batch_size: int
    buffer_size: int
    learning_starts: int
    target_update_period: int
    eps_start: float
    eps_decay: float
    eps_min: float

    @property
    def total_steps(self) -> int:
        return self.n_episodes * self.steps_per_episode

    def epsilon(self, episode: int) -> float:
        """ε of 0-based ``episode``: ``max(eps_min, eps_start · eps_decay**episode)``."""
        return max(self.eps_min, self.eps_start * self.eps_decay**episode)


def peer_settings(n_episodes: int | None = None, steps_per_episode: int | None = None) -> PeerSettings:
    """Our DQN defaults (``elbow_jax.agents.dqn.DQNConfig`` and ``HParams``), optionally resized."""
    from elbow_jax.agents.dqn import DQNConfig, HParams

    cfg, hp = DQNConfig(), HParams()
    return PeerSettings(
        n_episodes=cfg.n_episodes if n_episodes is None else n_episodes,
        steps_per_episode=cfg.steps_per_episode if steps_per_episode is None else steps_per_episode,
        hidden=tuple(cfg.hidden), lr=float(hp.lr), gamma=float(hp.gamma), batch_size=cfg.batch_size,
        buffer_size=cfg.buffer_size, learning_starts=cfg.learning_starts,
        target_update_period=cfg.target_update_period, eps_start=float(hp.eps_start),
        eps_decay=float(hp.eps_decay), eps_min=float(hp.eps_min),
    )


def gym_env_params(settings: PeerSettings):
    """Our default ``EnvParams`` with the horizon of ``settings`` (the MDP every contender trains on)."""
    from elbow_jax.env import EnvParams

    return EnvParams(max_steps_in_episode=settings.steps_per_episode)


def greedy_mste_gym(act, env, seed: int = 0) -> float:
    """MSTE (rad²) of one greedy episode: mean e² over the states after each step.

    ``act(obs) -> action index``; ``env`` is an :class:`elbow_jax.env.gym.ElbowGymEnv`.
    Same definition as ``elbow_jax.env.evaluate.metrics(...)["mste"]``.
    """
    obs, _ = env.reset(seed=seed)
    total, n, done = 0.0, 0, False
    while not done:
        obs, _, terminated, truncated, info = env.step(act(obs))
        total += info["error"] ** 2
        n += 1
        done = terminated or truncated
    return total / n


def package_versions(names=("jax", "jaxlib", "flax", "optax", "numpy", "torch", "stable-baselines3",
                            "gymnasium")) -> dict:
    out = {}
    for name in names:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def machine_info() -> dict:
    """CPU model, core counts, load average, OS and Python: what a timing depends on."""
    model = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        load = [round(v, 2) for v in os.getloadavg()]
    except OSError:
        load = None
    return {
        "cpu": model,
        "cpu_count": os.cpu_count(),
        "usable_cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "load_avg_1_5_15": load,
        "os": platform.platform(),
        "python": sys.version.split()[0],
    }


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same folder and rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def emit_json(result: dict) -> None:
    """Print ``result`` as one JSON line prefixed ``RESULT `` (what the orchestrator parses)."""
    print("RESULT " + json.dumps(result), flush=True)


class OneLineParser(argparse.ArgumentParser):
    """``ArgumentParser`` whose errors are one line on stderr and exit status 2 (no usage dump)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message}\n")


def start_angles(text: str, parser: argparse.ArgumentParser, flag: str = "--theta0") -> list[float]:
    """Comma-separated start angles (rad) within the pose model's joint range [0, 2.26893]; else ``parser.error``."""
    try:
        angles = [float(v) for v in text.split(",")]
    except ValueError:
        parser.error(f"{flag} must be comma-separated numbers, got {text!r}")
    if not angles or not all(0.0 <= t <= 2.26893 for t in angles):
        parser.error(f"{flag} values must lie in the joint range [0, 2.26893] rad, got {text!r}")
    return angles


def peer_main(train, description: str, argv=None) -> int:
    """The command line of a peer script: ``--seed --episodes --steps --threads``; prints train's JSON.

    ``train(seed, settings, threads) -> dict``. Bad values: one line on stderr, exit 2.
    """
    parser = OneLineParser(description=description)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=None, help="default: DQNConfig.n_episodes")
    parser.add_argument("--steps", type=int, default=None, help="default: DQNConfig.steps_per_episode")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (1 is fastest here)")
    args = parser.parse_args(argv)
    for name in ("episodes", "steps", "threads"):
        v = getattr(args, name)
        if v is not None and v < 1:
            print(f"error: --{name} must be a positive integer, got {v}", file=sys.stderr)
            return 2
    emit_json(train(args.seed, peer_settings(args.episodes, args.steps), args.threads))
    return 0


def log(msg: str) -> None:
    """A time-stamped progress line on stderr."""
    import time

    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def finish(orchestrate, render, args) -> int:
    """Run ``orchestrate(args)``, print ``render(result)`` and write it to ``args.out`` (+ ``.json``).

    A ``RuntimeError`` from a worker is one line on stderr and exit status 1.
    """
    try:
        res = orchestrate(args)
    except RuntimeError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    report = render(res)
    print(report)
    write_atomic(args.out, report + "\n")
    write_atomic(args.out.with_suffix(".json"), json.dumps(res, indent=1) + "\n")
    log(f"wrote {args.out} and {args.out.with_suffix('.json')}")
    return 0


# ----------------------------------------------------------------------------------------------- seeds to quality

def family(learner, config) -> str:
    """``"discrete"`` or ``"continuous"``: which yardstick a learner's greedy MSTE is measured against."""
    disc = learner.is_discrete(config) if hasattr(learner, "is_discrete") else learner.DISCRETE
    return "discrete" if disc else "continuous"


def median(xs) -> float:
    """The median of the non-None, non-NaN entries of ``xs`` (NaN if none); ``inf`` entries count."""
    import math

    xs = sorted(x for x in xs if x is not None and not math.isnan(x))
    if not xs:
        return float("nan")
    n = len(xs)
    return xs[n // 2] if n % 2 else 0.5 * (xs[n // 2 - 1] + xs[n // 2])


def reach_and_keep(rows, mstes, target) -> int | None:
    """Index into ``rows`` of the first evaluation from which every evaluation is <= ``target`` (None: never)."""
    for j in range(len(mstes)):
        if all(m <= target for m in mstes[j:]):
            return j
    return None


def yardstick_mste(env_params, fam: str, quick: bool = False, gamma: float = 0.99) -> float:
    """The greedy MSTE (rad², from the env's reset) of a learner family's yardstick on ``env_params``.

    ``"discrete"``: value iteration on the env's torque levels (``Grid(101, 101)`` when ``quick``);
    ``"continuous"``: trajectory optimisation with the comparison's tail (``n_iter`` 50 when ``quick``).
    """
    from elbow_jax import controllers as ctl
    from elbow_jax.controllers import trajopt
    from elbow_jax.env import evaluate
    from elbow_jax.evaluation import compare

    if fam == "discrete":
        grid = ctl.Grid(101, 101) if quick else ctl.Grid()
        pol = ctl.optimum_policy(ctl.value_iteration(env_params, grid, gamma))
        return float(evaluate.evaluate(pol, env_params)[1]["mste"])
    n_iter = {"n_iter": 50} if quick else {}
    return float(trajopt.optimize(env_params, gamma, tail_steps=compare.TRAJOPT_TAIL_STEPS, **n_iter).mste)
