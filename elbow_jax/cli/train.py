"""Train one learner on the elbow MDP and write a run folder: ``python -m elbow_jax.cli.train`` (or ``train.py``).

``--agent dqn`` (default) is the paper's setup (1 env, 300 episodes x 300
steps, one gradient step per env step, θ_d = π/4) on the documented env
defaults (dt 0.02 s, ±5 N·m, 11 torque levels, α = 1, β = 0.001). ``--agent
td3|ddpg|sac`` learn a continuous torque, ``ppo``/``pqn`` use many envs.
Every hyperparameter and env setting has a flag; ``--help`` lists them, each
learner's in its own group, with each learner's default.

The training scan runs in jitted chunks of ``--chunk-episodes`` episodes (the
progress bar and the checkpoint advance once per chunk, never per step). After
each chunk the ``TrainState``, the episode index and the history so far are
saved to ``checkpoint.msgpack`` (atomically), so ``--resume DIR`` continues an
interrupted run (Ctrl-C included) and finishes with the same result as an
uninterrupted run. The folder's files are described in :mod:`elbow_jax.io`;
the figures in :mod:`elbow_jax.evaluation.plots.training`; the run itself in
:mod:`elbow_jax.cli.training`.

Bad input (a non-number, n_actions < 2, dt <= 0, 0 episodes, a flag the chosen
learner does not have, a missing or foreign ``--resume`` folder, flags that
contradict the resumed run) prints one line to stderr and exits with status 2
before anything is written.
"""

from __future__ import annotations

import argparse
import datetime
import re
import sys
from pathlib import Path

import elbow_jax.cli.flags as F
from elbow_jax.cli.flags import UsageError

PROG = "train.py"
DEFAULT_CHUNK_EPISODES = 10
EXIT_USAGE, EXIT_INTERRUPTED = 2, 130
ENV_FLAGS = ("alpha", "beta", "alpha_abs", "n_actions", "dt", "torque_max", "theta_desired", "integrator")
ELBOW_ONLY = ("n_actions", "torque_max", "theta_desired", "alpha_abs")
DISCRETE_ONLY = ("n_actions", "max_actions")
RUN_FLAGS = ("agent", "env", "seed", "polyak", "max_actions")
TASK_FLAGS = ("task", "targets", "start", "recorded", "patients", "stiffness", "rest_angle", "obs", "delay_steps",
              "noise_theta", "noise_theta_dot", "rate_limit", "lag", "volitional", "integral", "residual",
              "residual_scale", "exo", "exo_spread")
ARM_FLAGS = ("arm_task", "subjects", "arm_levels")
ARM_TASKS = ("joint", "hand", "min_jerk", "mixed")
PATIENT_FLAGS = ("patient_mas", "patient_strength", "patient_intent", "reward", "reward_band")
NOT_PATIENT = ("theta_desired", "alpha_abs", "integrator")  # elbow fields HumanExoParams does not have

_pos_float = F.number(float, lambda v: v > 0, "> 0")
_nonneg_float = F.number(float, lambda v: v >= 0, ">= 0")


def _n_actions(text):
    value = F.number(int)(text)
    if value < 2:
        raise argparse.ArgumentTypeError(f"must be an integer >= 2, got {text!r}")
    return value


def _polyak(text):
    value = F.number(float)(text)
    if not 0 < value <= 1:
        raise argparse.ArgumentTypeError(f"the Polyak rate must be in (0, 1], got {text!r}")
    return value


def _learners():
    import elbow_jax.agents as agents

    return [agents.get(n) for n in agents.names()]


def build_parser() -> argparse.ArgumentParser:
    learners = _learners()
    p = F.Parser(prog=PROG, description="Train a torque controller for the 1-DOF elbow (paper defaults; "
                 "[brackets] give each default, per learner where they differ).", allow_abbrev=False)
    p.add_argument("--agent", choices=[lr.name for lr in learners], help="the learner [dqn]")
    p.add_argument("--env", choices=("elbow", "arm", "patient"), help="the 1-DOF elbow, the two-joint "
                   "shoulder-elbow arm, or the muscle-driven patient in an exoskeleton [elbow]")
    g = p.add_argument_group("MDP (env)")
    g.add_argument("--alpha", type=_nonneg_float, help="reward weight on e² (1/rad²) [1.0]")
    g.add_argument("--beta", type=_nonneg_float, help="reward weight on τ² (1/(N·m)²) [0.001]")
    g.add_argument("--alpha-abs", type=_nonneg_float, help="reward weight on |e| (1/rad) [0.0]")
    g.add_argument("--n-actions", type=_n_actions, help="number of torque levels (discrete learners) [11]")
    g.add_argument("--dt", type=_pos_float, help="control period (s) [0.02]")
    g.add_argument("--torque-max", type=_pos_float, help="torque bound (N·m) [5.0]")
    g.add_argument("--theta-desired", type=F.number(float), help="constant target angle (rad) [π/4]")
    g.add_argument("--integrator", choices=("euler", "semi_implicit_euler", "rk4"), help="ODE integrator [rk4]")
    g = p.add_argument_group("movements, patients, exoskeleton (elbow; off by default: the paper's MDP)")
    from elbow_jax.cli.task_flags import FLAGS as TASK_HELP

    for name, text in TASK_HELP.items():
        extra = {"nargs": "?", "const": "on"} if name == "--exo" else {}  # a bare --exo is on
        g.add_argument(name, metavar=name[2:].upper().replace("-", "_"), help=text, **extra)
    g = p.add_argument_group("two-joint arm (--env arm)")
    g.add_argument("--arm-task", choices=ARM_TASKS, help="reach a joint target, a hand target, follow a "
                   "minimum-jerk hand path, or one drawn per episode [joint]")
    g.add_argument("--subjects", action=argparse.BooleanOptionalAction,
                   help="a subject per episode from body mass 50-100 kg and height 1.5-1.95 m [off]")
    g.add_argument("--arm-levels", type=_n_actions, help="discrete levels per joint (product action set) [5]")
    g = p.add_argument_group("muscle-driven patient (--env patient; elbow_jax.env.human_exo)")
    g.add_argument("--patient-mas", type=F.span(0.0, 3.0, "Ashworth grades"), metavar="LOW[:HIGH]",
                   help="Modified Ashworth grade of the patients, uniform per episode [0:3]")
    g.add_argument("--patient-strength", type=F.span(0.0, 10.0, "strength factors"), metavar="LOW[:HIGH]",
                   help="maximal-force factor of the patients, uniform per episode [0.5:1]")
    g.add_argument("--patient-intent", choices=("passive", "cooperative", "conflicting"),
                   help="the patient's own controller: none, following the target, or aiming 0.3 rad below [passive]")
    g.add_argument("--reward", choices=("tracking", "interaction", "assist"),
                   help="reward preset (elbow_jax.env.human_exo.reward_weights; --alpha/--beta override) [tracking]")
    g.add_argument("--reward-band", type=_pos_float, help="the assist preset's error band (rad) [0.05]")
    p.add_argument("--seed", type=F.number(int, lambda v: v >= 0, "an integer >= 0"), help="PRNG seed [0]")
    p._owners = F.add_learner_groups(p, learners)
    g = p.add_argument_group("dqn extras")
    g.add_argument("--polyak", type=_polyak, nargs="?", const=0.005, metavar="TAU",
                   help="dqn: soft target update with rate TAU after every gradient step (bare flag: 0.005)")
    g.add_argument("--max-actions", type=_n_actions, help="Q-network outputs (>= n_actions) [n_actions]")
    g = p.add_argument_group("run")
    g.add_argument("--out", help="run folder [runs/<name or timestamp>]")
    g.add_argument("--name", help="run name: the folder runs/NAME when --out is not given")
    g.add_argument("--resume", metavar="DIR", help="continue the interrupted run in DIR from its last chunk")
    g.add_argument("--chunk-episodes", type=F.number(int, lambda v: v >= 1, "a positive integer"),
                   help=f"episodes per jitted chunk (progress and checkpoint period) [{DEFAULT_CHUNK_EPISODES}]")
    g.add_argument("--stop-after", type=F.number(int, lambda v: v >= 1, "a positive integer"), metavar="N",
                   help="stop (resumable, exit 0) once N more episodes are done, at a chunk boundary")
    g.add_argument("--no-plots", action="store_true", help="skip the five PNG figures")
    g.add_argument("--no-compare", action="store_true", help="skip the comparison table at the end")
    return p


def parse_args(argv=None) -> argparse.Namespace:
    """Parse ``argv`` (no jax import); ``UsageError`` on bad input."""
    return build_parser().parse_args(argv)


def result_flags(parser: argparse.ArgumentParser) -> tuple[str, ...]:
    """Every flag that defines a run's result (stored under ``args`` and checked on ``--resume``)."""
    return (*RUN_FLAGS, *ENV_FLAGS, *TASK_FLAGS, *ARM_FLAGS, *PATIENT_FLAGS, *parser._owners)


# --------------------------------------------------------------------------- resolution

def library_defaults(agent: str = "dqn", env_name: str = "elbow") -> dict:
    """The default of every result flag of ``agent`` on ``env_name`` (the learner's ``Config``/``HParams``, the env's)."""
    import elbow_jax.agents as agents
    from elbow_jax.env import EnvParams

    learner = agents.get(agent)
    out = {F.dest(f): (list(v) if isinstance(v, tuple) else v) for f, (v, _) in F.learner_fields(learner).items()}
    env = EnvParams()
    out.update(agent=agent, env=env_name, seed=0, polyak=None, max_actions=None, alpha=env.alpha, beta=env.beta,
               alpha_abs=env.alpha_abs, n_actions=env.n_actions, dt=env.dt, torque_max=env.torque_max,
               theta_desired=float(env.reference.theta), integrator=env.integrator)
    if env_name == "arm":
        from elbow_jax.arm.env import ArmEnvParams

        arm = ArmEnvParams()
        for k in ELBOW_ONLY:
            out.pop(k)
        out.update(alpha=arm.alpha, beta=arm.beta, dt=arm.dt, arm_task="joint", subjects=False,
                   arm_levels=arm.levels_per_joint)
    elif env_name == "patient":
        from elbow_jax.env.human_exo import HumanExoParams

        patient = HumanExoParams()
        for k in (*NOT_PATIENT, "alpha", "beta"):  # α and β come from --reward unless given
            out.pop(k)
        out.update(dt=patient.dt, torque_max=patient.torque_max, patient_mas=[0.0, 3.0], patient_strength=[0.5, 1.0],
                   patient_intent="passive", reward="tracking", reward_band=patient.band_rad)
    else:
        out.update(task="paper", patients="0", obs="paper", delay_steps=0, integral=0.0, residual="none",
                   residual_scale=1.0)
    if not learner_is_discrete(learner, out):
        out.pop("max_actions")
        out.pop("n_actions", None)
        out.pop("arm_levels", None)
    if agent != "dqn":
        out.pop("polyak")
    return out


def learner_is_discrete(learner, resolved: dict) -> bool:
    """Whether the learner, with these flags, acts on the masked torque levels."""
    fn = getattr(learner.module, "is_discrete", None)
    if fn is None:
        return bool(learner.DISCRETE)
    return bool(fn(learner.config(**{f: _config_value(resolved[F.dest(f)]) for f in _config_names(learner)
                                     if F.dest(f) in resolved})))


def _config_names(learner):
    import dataclasses

    return [f.name for f in dataclasses.fields(learner.Config) if f.name not in F.SKIP]


def _config_value(v):
    return tuple(v) if isinstance(v, list) else v


def _normalize(value):
    return list(value) if isinstance(value, tuple) else value


def _config_hparam_defaults(learner, resolved: dict, explicit: dict) -> dict:
    """The learner's ``hparam_defaults(config)`` (HParams defaults that depend on the config, such as PPO's
    continuous ``ent_coef``) for the flags not given; ``{}`` if it has none or the flags do not build."""
    fn = getattr(learner.module, "hparam_defaults", None)
    if fn is None:
        return {}
    try:
        config = build_objects(resolved)[1]
    except ValueError:
        return {}  # resolve() reports it when it builds the objects
    return {F.dest(k): v for k, v in fn(config).items() if F.dest(k) in resolved and F.dest(k) not in explicit}


def build_objects(resolved: dict):
    """``(learner, Config, HParams)`` of resolved flags; ``ValueError`` on an inconsistent combination."""
    import dataclasses

    import elbow_jax.agents as agents

    learner = agents.get(resolved["agent"])
    cfg_kw = {f: _config_value(resolved[F.dest(f)]) for f in _config_names(learner) if F.dest(f) in resolved}
    hp_names = [f.name for f in dataclasses.fields(learner.HParams) if f.name not in F.SKIP]
    hp_kw = {f: resolved[F.dest(f)] for f in hp_names if F.dest(f) in resolved}
    env_kw = {k: resolved[k] for k in ENV_FLAGS if k in resolved}
    env_name = resolved.get("env", "elbow")
    cfg_kw["env"] = env_name
    if env_name == "patient":
        from elbow_jax.cli.patient_suite import env_fields

        env_kw = {**env_fields(resolved), **env_kw}
    elif env_name == "arm":
        env_kw.update(_arm_env_kwargs(resolved))
        if "arm_levels" in resolved:
            cfg_kw["max_actions"] = int(resolved["arm_levels"]) ** 2
    else:
        options, changes = _task_options(resolved)
        if options:
            if "env_options" not in {f.name for f in dataclasses.fields(learner.Config)}:
                raise ValueError(f"--agent {learner.name} cannot take --obs/--delay-steps/--integral/--residual "
                                 "(no env_options)")
            cfg_kw["env_options"] = tuple(sorted(options.items()))
        env_kw.update(changes)
    if "n_actions" in env_kw:
        n_actions = int(env_kw["n_actions"])
        max_actions = n_actions if resolved.get("max_actions") is None else int(resolved["max_actions"])
        if max_actions < n_actions:
            raise ValueError(f"--max-actions ({max_actions}) must be >= --n-actions ({n_actions})")
        if "max_actions" in {f.name for f in dataclasses.fields(learner.Config)}:
            cfg_kw["max_actions"] = max_actions
    if resolved["agent"] == "dqn":
        cfg_kw["polyak"] = resolved.get("polyak") is not None
        hp_kw["target_tau"] = resolved["polyak"] if cfg_kw["polyak"] else 0.005
    config = learner.config(**cfg_kw)
    hp = learner.make_hparams(config, **hp_kw, **env_kw)
    return learner, config, hp


def _task_options(resolved: dict) -> tuple[dict, dict]:
    """The rehabilitation flags as ``(ElbowEnv options, EnvParams fields)`` (:mod:`elbow_jax.cli.task_flags`)."""
    from elbow_jax.cli.task_flags import env_options_from_flags

    given = {k: resolved[k] for k in TASK_FLAGS if resolved.get(k) is not None}
    return env_options_from_flags(**given)


def _arm_env_kwargs(resolved: dict) -> dict:
    task = ARM_TASKS.index(resolved.get("arm_task") or "joint")
    return {"task": -1 if task == 3 else task, "random_subject": bool(resolved.get("subjects"))}


def _explain(exc: Exception, owners: dict) -> str:
    """A library ``ValueError`` with the flag that caused it named first."""
    text = str(exc)
    for m in re.finditer(r"\b[A-Za-z]*(?:Config|HParams|Params)\.([a-z_0-9]+)", text):
        d = F.dest(m.group(1))
        if d in owners or d in ENV_FLAGS:
            return f"{F.flag(m.group(1))}: {text}"
    return text


def _explicit(args: argparse.Namespace, names) -> dict:
    return {k: _normalize(getattr(args, k)) for k in names if getattr(args, k, None) is not None}


def _check_applicable(agent: str, explicit: dict, owners: dict, learner) -> None:
    for k in explicit:
        if k in owners and agent not in owners[k]:
            raise UsageError(f"{F.flag(k)} does not apply to --agent {agent} (it is a flag of "
                             f"{', '.join(owners[k])})")
    env_name = explicit.get("env", "elbow")
    defaults = library_defaults(agent, env_name)
    for k in (*DISCRETE_ONLY, "polyak", "arm_levels"):
        if k in explicit and k not in defaults and k in (*ELBOW_ONLY, *DISCRETE_ONLY, "polyak", "arm_levels"):
            why = {"polyak": "dqn only"}.get(k, "it learns a continuous torque")
            if env_name == "arm" and k in ELBOW_ONLY:
                why = "an elbow flag"
            raise UsageError(f"{F.flag(k)} does not apply to --agent {agent} ({why})")
    wrong = [k for k in explicit if (env_name == "arm" and (k in ELBOW_ONLY or k in TASK_FLAGS))
             or (env_name == "elbow" and k in ARM_FLAGS)
             or (env_name == "patient" and k in (*NOT_PATIENT, *TASK_FLAGS, *ARM_FLAGS))
             or (env_name != "patient" and k in PATIENT_FLAGS)]
    if wrong:
        raise UsageError(f"{F.flag(wrong[0])} does not apply to --env {env_name}")


def resolve(args: argparse.Namespace, parser: argparse.ArgumentParser | None = None) -> dict:
    """Everything a run needs, checked, without writing anything; ``UsageError`` on bad input."""
    import elbow_jax.io as io

    parser = parser or build_parser()
    owners, names = parser._owners, result_flags(parser)
    explicit = _explicit(args, names)
    resume, stored = args.resume is not None, None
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
        stored_args = dict(stored.get("args") or {})
        if "learner" not in stored:
            raise UsageError(f"--resume {args.resume}: the run was written before the learner registry and "
                             "cannot be resumed (runs.load_policy still loads its parameters)")
        if "agent" not in stored_args:
            raise UsageError(f"--resume {args.resume}: config.json was not written by train.py (no 'agent')")
        for k, v in explicit.items():
            if k not in stored_args or _normalize(stored_args[k]) != v:
                shown = _show(stored_args[k]) if k in stored_args else "its default"
                raise UsageError(f"--resume {args.resume}: the run was made with {F.flag(k)} {shown}, "
                                 f"not {_show(v)} (another config)")
        resolved = {k: _normalize(v) for k, v in stored_args.items() if k in names}
        chunk = args.chunk_episodes or stored.get("chunk_episodes") or DEFAULT_CHUNK_EPISODES
    else:
        agent = explicit.get("agent", "dqn")
        import elbow_jax.agents as agents

        _check_applicable(agent, explicit, owners, agents.get(agent))
        resolved = {k: _normalize(v) for k, v in library_defaults(agent, explicit.get("env", "elbow")).items()}
        resolved.update(explicit)
        resolved.update(_config_hparam_defaults(agents.get(agent), resolved, explicit))
        chunk = args.chunk_episodes or DEFAULT_CHUNK_EPISODES
        out = Path(args.out) if args.out is not None else \
            Path("runs") / (args.name or datetime.datetime.now().strftime("%Y%m%d-%H%M%S"))
        if out.exists() and (not out.is_dir() or any(out.iterdir())):
            raise UsageError(f"output folder {str(out)!r} exists and is not empty "
                             f"(choose another --out, or continue it with --resume {out})")
    try:
        learner, config, hp = build_objects(resolved)
    except ValueError as exc:
        raise UsageError(_explain(exc, owners)) from None
    record = io.config_record(config, hp, resolved["seed"], args=resolved, learner=learner.name)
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
    return {"out": out, "resume": resume, "learner": learner, "config": config, "hparams": hp,
            "resolved": resolved, "record": record, "chunk_episodes": int(chunk), "plots": not args.no_plots,
            "compare": not args.no_compare, "stored": stored, "stop_after": args.stop_after}


def _show(v) -> str:
    return ",".join(str(x) for x in v) if isinstance(v, list) else str(v)


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point; returns the exit status (0, 2 bad input, 130 interrupted)."""
    import elbow_jax.cli.training as training

    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        cpu_note = training.configure_runtime_before_jax()
        spec = resolve(args, parser)
    except UsageError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    return training.execute(spec, argv, cpu_note)


if __name__ == "__main__":
    sys.exit(main())
