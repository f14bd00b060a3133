"""`best` against `final` parameters on the held-out rehabilitation suite, for every mixture-trained learner.

Issue 22's target: the default ``best`` parameters (the in-scan greedy evaluation's pick,
:mod:`elbow_jax.agents.evaluation`) must be at least as good as the ``final`` ones on the held-out suite
(:mod:`elbow_jax.evaluation.rehab`, its own seed and population) for every learner that trains on a mixture.

Per learner: built as ``train.py`` builds it (``elbow_jax.cli.train.resolve``) with the README's rehabilitation
flags (:data:`REHAB_FLAGS`: ``--task mixed --patients 0.3 --obs rates --integral 0.02:0.05 --alpha 10
--alpha-abs 10``) and ``--episodes`` from :data:`BUDGETS` (small but real: each learner improves on its start
within it), compiled once, trained once per seed (``PRNGKey(seed)``, the key ``train.py`` uses; the same
executable for every seed), then both parameter sets of every seed go through the suite's rollout and metric
(:func:`rehab.rollout_from`, :func:`rehab.episode_metrics`: RMS error after 2 s) on ``--suite-patients`` held-out
episodes per family, in one vmapped call per family. Reported per learner and family: the median over seeds of
each seed's median RMS after 2 s, best against final, and how many seeds have best ≤ final. A learner meets the
target when its best median is ≤ its final median on every family.

    python benchmarks/best_vs_final.py                        # every learner, 5 seeds, 200 episodes per family
    python benchmarks/best_vs_final.py --learners apg,ppo --seeds 5 --suite-patients 1000
    python benchmarks/best_vs_final.py --quick                # apg and pid, 2 seeds, tiny budgets: checks the script

Writes ``benchmarks/results/best_vs_final.md`` (and ``.json``) atomically and prints the table. Bad flags: one line,
exit status 2.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from _common import (RESULTS_DIR, OneLineParser, finish, log, machine_info, package_versions,  # noqa: E402
                     write_atomic)

REHAB_FLAGS = ("--task", "mixed", "--patients", "0.3", "--obs", "rates", "--integral", "0.02:0.05",
               "--alpha", "10", "--alpha-abs", "10")
# Episodes (iterations for the many-env learners) per learner: the defaults, but PPO and PQN at half the rehab
# benchmark's budgets (at their default 300 PPO's suite RMS stayed near 0.5 rad, PQN's 0.03-0.09: not learned).
BUDGETS = {"dqn": 300, "td3": 300, "ddpg": 300, "sac": 300, "ppo": 2000, "pqn": 1000, "apg": 1000, "pid": 300,
           "ct_integral": 300, "impedance": 300, "pid_mlp": 1000}
QUICK = {"learners": ("apg", "pid"), "seeds": 2, "episodes": 20, "suite_patients": 16}


def train_seeds(name: str, episodes: int, seeds, extra=()) -> tuple:
    """``(learner, config, hparams, [TrainState per seed], compile_s, train_s)`` of ``name`` under
    :data:`REHAB_FLAGS`, one compiled ``train`` run once per seed."""
    import jax

    from elbow_jax.cli import train as train_cli

    argv = ["--agent", name, *REHAB_FLAGS, "--episodes", str(episodes), *extra,
            "--out", str(HERE / "results" / ".unused")]
    spec = train_cli.resolve(train_cli.parse_args(argv))
    learner, config, hp = spec["learner"], spec["config"], spec["hparams"]
    train, _, _ = learner.make_train(config)
    t0 = time.perf_counter()
    compiled = jax.jit(train).lower(jax.random.PRNGKey(0), hp).compile()
    compile_s, t0 = time.perf_counter() - t0, time.perf_counter()
    states = []
    for seed in seeds:
        ts, _ = compiled(jax.random.PRNGKey(seed), hp)
        states.append(jax.block_until_ready(ts))
    return learner, config, hp, states, compile_s, time.perf_counter() - t0


def suite_rms(learner, config, env_params, states, n_episodes: int, families) -> dict:
    """``{which: {family: (n_seeds, n_episodes) RMS after 2 s (rad)}}`` of ``learner.policy(ts, config, which)``,
    ``which`` best and final, for each seed's TrainState on the suite's held-out episodes
    (:func:`rehab.draw_episodes`, seed ``SUITE_SEED``, the suite's ±30 % population, keys as
    :func:`rehab.run_policy` draws them); the families vmapped too: one compiled call."""
    import jax
    import numpy as np

    import elbow_jax.env.patients as patients
    from elbow_jax.agents.common import rollout_env
    from elbow_jax.evaluation import rehab

    env = rollout_env(config)
    base = rehab.suite_base(env_params).replace(task=None, population=None)
    stack = lambda trees: jax.tree.map(lambda *xs: jax.numpy.stack(xs), *trees)  # noqa: E731
    drawn = [rehab.draw_episodes(f, n_episodes, base, patients.uniform(0.3), rehab.SUITE_SEED, env) for f in families]
    fam_params, fam_states = stack([d[0] for d in drawn]), stack([d[1] for d in drawn])
    keys = jax.random.split(jax.random.key(rehab.SUITE_SEED + 1), n_episodes)
    n_steps = int(base.max_steps_in_episode)  # static: the rollout's scan length

    def per_family(params, states0, ts_seeds):
        params = params.replace(max_steps_in_episode=n_steps)

        def rms(policy, state0, key):
            traj = rehab.rollout_from(env, policy, params, state0, key, key if params.realism is not None else None)
            return rehab.episode_metrics(traj["error"], traj["torque"], params.dt)["rms_after_2s"]

        def per_seed(ts):
            return tuple(jax.vmap(lambda s, k: rms(learner.policy(ts, config, w), s, k))(states0, keys)
                         for w in ("best", "final"))

        return jax.vmap(per_seed)(ts_seeds)

    best, final = jax.jit(jax.vmap(per_family, in_axes=(0, 0, None)))(fam_params, fam_states, stack(states))
    return {w: {f: np.asarray(v[i]) for i, f in enumerate(families)} for w, v in (("best", best), ("final", final))}


def batch_scores(learner, config, hp, states) -> dict:
    """``{which: (n_seeds, 3)}``: per seed, the mean return, the mean RMS after 2 s (rad) and the geometric mean of
    the RMS after 2 s (rad) of best and final on the training distribution's batch (:func:`evaluation.eval_keys`,
    keys from ``EVAL_SEED``: the in-scan batch before task-distribution runs picked on the suite's families),
    through the suite's rollout. Tells a pick on the wrong metric (best's return higher, its RMS worse here too)
    from a batch that does not carry over to the suite (best better here, worse there)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import elbow_jax.agents.evaluation as evaluation
    from elbow_jax.agents.common import rollout_env
    from elbow_jax.evaluation import rehab

    env, params = rollout_env(config), hp.env
    keys = evaluation.eval_keys(evaluation.n_eval_episodes(getattr(config, "eval_episodes", 0), params))

    def scores(policy, key):
        k_reset, k_steps = jax.random.split(key)
        _, state0 = env.reset(k_reset, params)
        traj = rehab.rollout_from(env, policy, params, state0, k_steps, k_steps if params.realism is not None else None)
        e, tau = traj["error"][1:], traj["torque"]
        ret = jnp.sum(-params.alpha * e**2 - params.alpha_abs * jnp.abs(e) - params.beta * tau**2)
        return ret, rehab.episode_metrics(traj["error"], tau, params.dt)["rms_after_2s"]

    def per_seed(ts):
        def means(w):
            ret, rms = jax.vmap(lambda k: scores(learner.policy(ts, config, w), k))(keys)
            return jnp.stack([jnp.mean(ret), jnp.mean(rms), jnp.exp(jnp.mean(jnp.log(rms)))])

        return tuple(means(w) for w in ("best", "final"))

    best, final = jax.jit(jax.vmap(per_seed))(jax.tree.map(lambda *xs: jnp.stack(xs), *states))
    return {"best": np.asarray(best).tolist(), "final": np.asarray(final).tolist()}


def measure(name: str, args) -> dict:
    """One learner's row: per family and seed, the median RMS after 2 s of best and of final."""
    import numpy as np

    from elbow_jax.evaluation import rehab

    episodes = args.episodes or BUDGETS.get(name, 300)
    log(f"{name}: training {len(args.seed_list)} seeds x {episodes} episodes")
    learner, config, hp, states, compile_s, train_s = train_seeds(name, episodes, args.seed_list,
                                                                  tuple(args.train_flags.split()))
    t0 = time.perf_counter()
    rms = suite_rms(learner, config, hp.env, states, args.suite_patients, rehab.SUITE_FAMILIES)
    per_seed = {w: {f: np.median(v, axis=1).tolist() for f, v in rms[w].items()} for w in rms}
    batch = batch_scores(learner, config, hp, states)
    best_episode = [int(ts.best.episode) for ts in states]
    log(f"{name}: compile {compile_s:.1f} s, train {train_s:.1f} s, suite {time.perf_counter() - t0:.1f} s; "
        f"best episodes {best_episode}")
    return {"learner": name, "episodes": episodes, "seeds": list(args.seed_list), "compile_s": compile_s,
            "train_s": train_s, "suite_s": time.perf_counter() - t0, "best_episode": best_episode,
            "eval_every": int(getattr(config, "eval_every", 0)), "median_rms": per_seed, "in_scan_batch": batch}


def verdict(row: dict) -> tuple[bool, dict]:
    """``(met, {family: (best median, final median, seeds with best <= final)})`` over seeds."""
    import numpy as np

    cells, met = {}, True
    for fam, best in row["median_rms"]["best"].items():
        final = row["median_rms"]["final"][fam]
        b, f = float(np.median(best)), float(np.median(final))
        cells[fam] = (b, f, sum(x <= y for x, y in zip(best, final)))
        met &= b <= f
    return met, cells


def orchestrate(args) -> dict:
    from elbow_jax.cli import training

    training.enable_compilation_cache()
    machine, rows = machine_info(), []
    result = lambda: {"machine": machine, "versions": package_versions(("jax", "jaxlib", "flax", "optax")),  # noqa
                      "argv": sys.argv[1:], "suite_patients": args.suite_patients, "rows": rows,
                      "train_flags": args.train_flags,
                      "load_at_end": machine_info()["load_avg_1_5_15"]}
    for name in args.learner_list:
        rows.append(measure(name, args))
        met, cells = verdict(rows[-1])
        log(f"{name}: best ≥ final {'met' if met else 'not met'}; best / final per family: "
            + ", ".join(f"{f} {b:.3g} / {v:.3g} ({k})" for f, (b, v, k) in cells.items()))
        partial = args.out.with_suffix(".partial.json")  # the learners so far, should a long run stop
        write_atomic(partial, json.dumps(result(), indent=1) + "\n")
    partial.unlink(missing_ok=True)
    return result()


def render(res: dict) -> str:
    m, rows = res["machine"], res["rows"]
    fams = list(rows[0]["median_rms"]["best"]) if rows else []
    lines = ["# `best` against `final` on the held-out rehabilitation suite (issue 22)", "",
             f"Machine: {m['cpu']}, {m['usable_cores']} usable cores; load average at start {m['load_avg_1_5_15']}, "
             f"at the end {res['load_at_end']}. {res['suite_patients']} held-out episodes per family.", "",
             "Each cell: median over seeds of each seed's median RMS error after 2 s (rad), best / final, and the "
             "seeds with best ≤ final. Flags: `" + " ".join(REHAB_FLAGS) + "`" +
             (f", and `{res['train_flags']}`" if res.get("train_flags") else "") + ".", "",
             "`in-scan batch`: the training distribution's episodes from `EVAL_SEED` (the in-scan batch of a run "
             "without a task distribution; a mixture run picks on the suite's families instead), medians over "
             "seeds of the batch-mean return, mean RMS after 2 s and its geometric mean, best / final, and the "
             "seeds whose best has the lower one.", "",
             "`best is final`: the seeds whose best is the last evaluation (the final parameters).", "",
             "| learner | episodes | seeds | " + " | ".join(fams) + " | best ≥ final | best picked at | "
             "best is final | in-scan batch return | in-scan batch RMS | in-scan batch RMS, geometric mean |",
             "|---|---:|---:|" + "---|" * len(fams) + "---|---|---|---|---|---|"]
    for row in rows:
        met, cells = verdict(row)
        n = len(row["seeds"])
        text = [f"{b:.3g} / {f:.3g} ({k}/{n})" for b, f, k in cells.values()]
        lines.append(f"| {row['learner']} | {row['episodes']} | {n} | " + " | ".join(text) +
                     f" | {'met' if met else 'not met'} | {', '.join(map(str, row['best_episode']))} | "
                     f"{sum(e == row['episodes'] - 1 for e in row['best_episode'])}/{n} | " + _batch_cells(row) + " |")
    lines += ["", "Seconds (compile, train all seeds, suite): " + "; ".join(
        f"{r['learner']} {r['compile_s']:.0f}, {r['train_s']:.0f}, {r['suite_s']:.0f}" for r in rows) + ".", "",
        f"Command: `python benchmarks/best_vs_final.py {' '.join(res['argv'])}`"]
    return "\n".join(lines)


def _batch_cells(row: dict) -> str:
    """``return best / final | RMS best / final (k/n)`` of the in-scan batch (medians over seeds)."""
    import numpy as np

    if "in_scan_batch" not in row:
        return " | | "
    b, f = (np.asarray(row["in_scan_batch"][w]) for w in ("best", "final"))
    cell = lambda i: (f"{np.median(b[:, i]):.3g} / {np.median(f[:, i]):.3g} "  # noqa: E731
                      f"({int(np.sum(b[:, i] <= f[:, i]))}/{len(b)})")
    geo = cell(2) if b.shape[1] > 2 else ""
    return f"{np.median(b[:, 0]):.4g} / {np.median(f[:, 0]):.4g} | {cell(1)} | {geo}"


def parse(argv=None):
    p = OneLineParser(description=__doc__.splitlines()[0])
    p.add_argument("--learners", default=None, help="comma list of registry names [all]")
    p.add_argument("--seeds", type=int, default=5, help="training seeds 0..N-1 [5]")
    p.add_argument("--episodes", type=int, default=None, help="every learner's episodes [BUDGETS]")
    p.add_argument("--suite-patients", type=int, default=200, help="held-out episodes per family [200]")
    p.add_argument("--train-flags", default="", help="more train.py flags for every learner, one string "
                   "(e.g. '--eval-episodes 64')")
    p.add_argument("--quick", action="store_true", help="apg and pid, 2 seeds, 20 episodes, 16 per family")
    p.add_argument("--out", type=Path, default=RESULTS_DIR / "best_vs_final.md")
    args = p.parse_args(argv)
    import elbow_jax.agents as agents

    known = agents.names()
    if args.quick:
        args.learners = args.learners or ",".join(QUICK["learners"])
        args.seeds, args.episodes = min(args.seeds, QUICK["seeds"]), args.episodes or QUICK["episodes"]
        args.suite_patients = min(args.suite_patients, QUICK["suite_patients"])
    args.learner_list = tuple(n.strip() for n in (args.learners or ",".join(known)).split(",") if n.strip())
    unknown = [n for n in args.learner_list if n not in known]
    if unknown or not args.learner_list:
        p.error(f"unknown learner {unknown[0] if unknown else '(none)'!r}; choose from {', '.join(known)}")
    for flag, v in (("--seeds", args.seeds), ("--suite-patients", args.suite_patients),
                    ("--episodes", 1 if args.episodes is None else args.episodes)):
        if v < 1:
            p.error(f"{flag} must be >= 1, got {v}")
    args.seed_list = tuple(range(args.seeds))
    return args


def check_train_flags(text: str) -> None:
    """Exit 2 in one line unless ``text`` parses as train.py flags (imports jax: call it after the CPU settings)."""
    from elbow_jax.cli import train as train_cli
    from elbow_jax.cli.flags import UsageError

    try:
        train_cli.parse_args(text.split())
    except UsageError as exc:
        print(f"best_vs_final.py: error: --train-flags: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


def main(argv=None) -> int:
    from elbow_jax.cli import training

    args = parse(argv)
    training.configure_runtime_before_jax()
    check_train_flags(args.train_flags)
    return finish(orchestrate, render, args)


if __name__ == "__main__":
    sys.exit(main())
