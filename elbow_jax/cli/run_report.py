"""What a finished ``train.py`` run prints and draws: its summary, its figures and its comparison tables.

Every comparison runs after the run folder is complete and never fails the run: an error prints one line
(``comparison skipped``) and leaves the folder as it is.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

PROG = "train.py"


def figures(spec, learner, config, hp, history, traj, out) -> dict:
    import elbow_jax.evaluation.plots.training as training_plots

    if config.env == "patient":
        paths = {k: fn(history, out / training_plots.FIGURES[k], **kw) for k, fn, kw in (
            ("learning_curve", training_plots.learning_curve, {"learner": learner.name}),
            ("training_loss", training_plots.training_loss, {}))}
        return {k: p.name for k, p in paths.items()}
    if config.env == "arm":
        import elbow_jax.evaluation.plots.arm as arm_plots

        paths = {"learning_curve": training_plots.learning_curve(history, out / training_plots.FIGURES["learning_curve"],
                                                                 learner=learner.name),
                 "training_loss": training_plots.training_loss(history, out / training_plots.FIGURES["training_loss"]),
                 "strobe": arm_plots.strobe({learner.name: traj}, out / "arm_strobe.png",
                                            title=f"{learner.name}: greedy reach of the two-joint arm")}
        return {k: p.name for k, p in paths.items()}
    paths = training_plots.write_all(history, traj, out, float(hp.env.torque_max), learner.name)
    return {k: p.name for k, p in paths.items()}


def arm_summary(out: Path, m: dict, learner: str) -> str:
    return "\n".join([
        f"run folder: {out}",
        f"{learner} greedy policy on the arm (best evaluated, episode {m.get('best_episode')}): "
        f"MSTE {m['mste']:.4f} rad² (summed over joints), discounted cost {m['discounted_cost']:.3f}, "
        f"Σ|τ| {m['sum_abs_tau']:.1f} N·m",
        f"time: compile {m['compile_time_s']:.1f} s, train {m['train_time_s']:.1f} s",
    ])


def print_arm_comparison(out: Path, name: str, policy, hp, seed: int) -> None:
    """The learner against the arm's classical controllers and the trajopt oracle on one episode."""
    import jax

    import elbow_jax.evaluation.compare as compare_mod
    import elbow_jax.arm.baselines as arm_ctl

    try:
        key = jax.random.PRNGKey(seed)
        plan = arm_ctl.arm_trajopt(hp.env, key, float(hp.gamma), n_steps=int(hp.env.max_steps_in_episode))
        policies = {name: policy, "computed_torque": arm_ctl.computed_torque(), "pd_gravity": arm_ctl.pd_gravity(),
                    "lqr": arm_ctl.lqr(float(hp.gamma)), "trajopt": arm_ctl.open_loop(_plan_torque(plan))}
        rows = []
        for k, pol in policies.items():
            traj = jax.jit(lambda p=pol: arm_ctl.arm_rollout(p, hp.env, key))()
            rows.append({"controller": k, **{m: float(v) for m, v in arm_ctl.arm_metrics(traj, float(hp.gamma)).items()}})
        table = compare_mod.format_table(rows, tuple((c, c) for c in rows[0] if c != "controller"))
    except Exception as exc:  # never fail a finished run over the comparison
        print(f"{PROG}: comparison skipped ({type(exc).__name__}: {exc})", file=sys.stderr)
        return
    _publish(out, table, "comparison on the training episode", "")


SUITE_PATIENTS = 200  # per family at the end of a train.py run; compare --suite rehab defaults to 1,000


def print_rehab_suite(out: Path, name: str, policy, env_params, env) -> None:
    """A run trained over movements or patients: the held-out rehabilitation suite (:mod:`elbow_jax.evaluation.rehab`,
    ``SUITE_PATIENTS`` per family of the run's population, ±30 % for a movements-only run; no oracle)."""
    import elbow_jax.env.patients as patients
    import elbow_jax.evaluation.rehab as rehab

    try:
        t0 = time.perf_counter()
        population = env_params.population if env_params.population is not None else patients.uniform(0.3)
        rows = rehab.suite({name: rehab.fixed(policy)}, SUITE_PATIENTS, population=population,
                           base=rehab.suite_base(env_params), env=env, n_oracle=0)
        table = rehab.format_table(rows)
        rehab.write_outputs(out / "rehab", rows, meta=f"Held-out suite at the end of training: {SUITE_PATIENTS} "
                            f"episodes per family (seed {rehab.SUITE_SEED}), the run's best parameters.")
    except Exception as exc:  # never fail a finished run over the comparison
        print(f"{PROG}: rehabilitation suite skipped ({type(exc).__name__}: {exc})", file=sys.stderr)
        return
    print(f"\nheld-out rehabilitation suite, {SUITE_PATIENTS} patients per family ({time.perf_counter() - t0:.1f} s; "
          f"also in {out / 'rehab'}; more: elbow-jax compare --run {out} --suite rehab):")
    print(table)


def _plan_torque(plan):
    return plan.torque if hasattr(plan, "torque") else plan[0]


def summary(out: Path, m: dict, learner: str = "dqn") -> str:
    """A few lines: where the run is, the best greedy policy's metrics, the timings."""
    settle = "never" if not math.isfinite(m["settling_time"]) else f"{m['settling_time']:.2f} s"
    return "\n".join([
        f"run folder: {out}",
        f"{learner} greedy policy (best evaluated, episode {m.get('best_episode')}): MSTE {m['mste']:.4f} rad² (with initial state {m['mste_with_initial']:.4f}), "
        f"steady-state MSE {m['steady_state_mse']:.2e} rad², settling {settle}, overshoot {m['overshoot']:.3f} rad, "
        f"Σ|τ| {m['sum_abs_tau']:.1f} N·m, Σ|Δτ| {m['total_variation']:.1f} N·m, return {m['episode_return']:.2f}",
        f"time: compile {m['compile_time_s']:.1f} s, train {m['train_time_s']:.1f} s "
        f"({m['env_steps_per_s']:.0f} env steps/s)" if m["env_steps_per_s"] else
        f"time: compile {m['compile_time_s']:.1f} s",
    ])


def print_comparison(out: Path, name: str, policy, env_params, gamma: float, discrete: bool = True,
                      env=None) -> None:
    """The learner against the reference controllers (``elbow_jax.evaluation.compare``) on the training MDP.

    Discrete learners meet classical control on their levels; continuous ones
    meet it unquantized and beside the ``trajopt`` row, the continuous optimum.
    """
    import elbow_jax.evaluation.compare as compare_mod

    try:
        t0 = time.perf_counter()
        refs = compare_mod.reference_policies(env_params, gamma, quantize=discrete, trajopt=not discrete)
        rows = compare_mod.compare({name: policy, **refs}, env_params, gamma=gamma, envs={name: env})
        table = compare_mod.format_table(rows)
    except Exception as exc:  # never fail a finished run over the comparison
        print(f"{PROG}: comparison skipped ({type(exc).__name__}: {exc})", file=sys.stderr)
        return
    _publish(out, table, "comparison on the training MDP", f"{time.perf_counter() - t0:.1f} s; ")


def _publish(out: Path, table: str, title: str, note: str) -> None:
    """Write ``table`` to ``out/comparison.md`` atomically and print it under ``title``."""
    import elbow_jax.io as io

    io.write_text_atomic(out / "comparison.md", table + "\n")
    print(f"\n{title} ({note}also in {out / 'comparison.md'}):")
    print(table)
