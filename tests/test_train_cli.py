"""train.py end to end on a tiny config: the run folder, load_policy, --resume equality, Ctrl-C, bad flags.

The runs call ``main(argv)`` in this process (``_train_cli``: one program per config, traced once);
Ctrl-C and the exit status of the real commands run in subprocesses (their own jax, the session's compilation
cache, else a temporary one for this module).
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax  # imported first: the in-process main() then leaves the CPU settings alone
import numpy as np
import pytest

from elbow_jax import io
from elbow_jax.agents import runs
from elbow_jax.env import evaluate
from elbow_jax.cli import train as train_cli
from elbow_jax.evaluation.plots.training import FIGURES
from _train_cli import run_train as _train

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--episodes", "4", "--steps", "20", "--buffer-size", "64", "--batch-size", "16", "--learning-starts", "16",
        "--target-update", "7", "--hidden", "16,16", "--chunk-episodes", "2", "--dt", "0.05", "--n-actions", "3",
        "--seed", "3", "--eval-every", "2", "--no-compare"]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def cli_env(tmp_path_factory):
    env = dict(os.environ)  # the session's compilation cache (conftest.py), else a fresh one
    env.setdefault("ELBOW_JAX_CACHE_DIR", str(tmp_path_factory.mktemp("jax_cache")))
    return env


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "full"
    status, stdout, stderr = _train([*TINY, "--out", str(out)])
    assert status == 0, stderr[-2000:]
    return out, stdout


# --------------------------------------------------------------------------- the run folder

def test_cli_writes_every_file_of_the_run_folder(full_run):
    out, stdout = full_run
    for name in (io.CONFIG_FILE, io.METRICS_FILE, io.HISTORY_FILE, io.PARAMS_FILE, io.BEST_PARAMS_FILE,
                 io.CHECKPOINT_FILE):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    for name in FIGURES.values():
        data = (out / name).read_bytes()
        assert data.startswith(PNG_MAGIC) and len(data) > 5_000, name
    assert not list(out.glob(".*.tmp")) and not list(out.glob(".*.png"))  # no temporary leftovers
    cfg = json.loads((out / io.CONFIG_FILE).read_text())
    assert cfg["status"] == "complete" and cfg["format"] == io.RUN_FORMAT
    assert cfg["learner"] == "dqn" and cfg["args"]["agent"] == "dqn"
    assert cfg["learner_config"]["n_episodes"] == 4 and cfg["learner_config"]["hidden"] == [16, 16]
    assert cfg["hparams"]["env.n_actions"] == 3 and cfg["hparams"]["env.dt"] == 0.05 and cfg["seed"] == 3
    assert cfg["versions"]["jax"] == jax.__version__ and "--episodes 4" in cfg["command"]
    assert set(cfg["timings"]) >= {"compile_s", "train_s"}
    hist = io.read_history_csv(out / io.HISTORY_FILE)
    np.testing.assert_array_equal(hist["episode"], np.arange(4))
    np.testing.assert_allclose(hist["epsilon"], 0.995 ** np.arange(4), rtol=1e-6)
    metrics = json.loads((out / io.METRICS_FILE).read_text())
    assert set(metrics) >= {"mste", "mste_with_initial", "steady_state_mse", "settling_time", "overshoot",
                            "sum_abs_tau", "discounted_return", "train_time_s", "compile_time_s", "env_steps_per_s",
                            "total_variation", "n_switches", "steady_state_rms", "final", "best_episode"}
    assert metrics["best_episode"] in (1, 3)  # evaluated at episodes 2 and 4 (eval_every 2)
    np.testing.assert_allclose(hist["eval_mste"][[1, 3]] > 0, True)
    assert np.isnan(hist["eval_mste"][[0, 2]]).all()
    assert metrics["env_steps"] == 80
    assert "MSTE" in stdout and "run folder" in stdout


def test_load_policy_rebuilds_the_greedy_policy_of_the_run(full_run):
    out, _ = full_run
    policy, params = runs.load_policy(out)
    assert int(params.n_actions) == 3 and float(params.dt) == 0.05 and params.max_actions == 3
    traj, m = jax.jit(lambda k: evaluate.evaluate(policy, params, k))(jax.random.PRNGKey(3))
    metrics = json.loads((out / io.METRICS_FILE).read_text())
    np.testing.assert_allclose(float(m["mste"]), metrics["mste"], rtol=1e-5)
    np.testing.assert_allclose(float(m["sum_abs_tau"]), metrics["sum_abs_tau"], rtol=1e-5)
    assert set(np.round(np.asarray(traj["torque"]), 6)) <= {-5.0, 0.0, 5.0}


def test_load_policy_refuses_missing_foreign_and_unfinished_folders(tmp_path, full_run):
    with pytest.raises(ValueError, match="does not exist"):
        runs.load_policy(tmp_path / "nope")
    with pytest.raises(ValueError, match="not an elbow_jax run folder"):
        runs.load_policy(tmp_path)
    (tmp_path / "config.json").write_text('{"hello": 1}')
    with pytest.raises(ValueError, match="not an elbow_jax run config"):
        runs.load_policy(tmp_path)
    unfinished = tmp_path / "unfinished"
    unfinished.mkdir()
    (unfinished / io.CONFIG_FILE).write_bytes((full_run[0] / io.CONFIG_FILE).read_bytes())
    with pytest.raises(ValueError, match="no params_best.msgpack"):
        runs.load_policy(unfinished)


# --------------------------------------------------------------------------- resume

def _assert_same_result(a: Path, b: Path):
    assert (a / io.PARAMS_FILE).read_bytes() == (b / io.PARAMS_FILE).read_bytes()
    assert (a / io.BEST_PARAMS_FILE).read_bytes() == (b / io.BEST_PARAMS_FILE).read_bytes()
    assert (a / io.HISTORY_FILE).read_text() == (b / io.HISTORY_FILE).read_text()
    ma, mb = (json.loads((d / io.METRICS_FILE).read_text()) for d in (a, b))
    assert ma["mste"] == mb["mste"] and ma["episode_return"] == mb["episode_return"]


def test_resume_after_a_stop_equals_the_uninterrupted_run(tmp_path, full_run):
    out = tmp_path / "stopped"
    status, _, stderr = _train([*TINY, "--out", str(out), "--stop-after", "2", "--no-plots"])
    assert status == 0, stderr[-2000:]
    assert "--resume" in stderr
    assert json.loads((out / io.CONFIG_FILE).read_text())["status"] == "running"
    assert not (out / io.PARAMS_FILE).exists()
    assert io.checkpoint_header(out / io.CHECKPOINT_FILE)["episodes_done"] == 2
    status, _, stderr = _train(["--resume", str(out), "--no-plots", "--no-compare"])
    assert status == 0, stderr[-2000:]
    assert json.loads((out / io.CONFIG_FILE).read_text())["status"] == "complete"
    _assert_same_result(full_run[0], out)


@pytest.mark.slow
def test_ctrl_c_leaves_a_consistent_folder_that_resumes_to_the_same_result(tmp_path, full_run, cli_env):
    out = tmp_path / "interrupted"
    proc = subprocess.Popen([sys.executable, str(ROOT / "train.py"), *TINY, "--out", str(out), "--no-plots"],
                            env=cli_env, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            # a background shell may hand SIGINT down ignored; Ctrl-C must reach the child
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 240
    while not (out / io.CONFIG_FILE).exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=240)
    if proc.returncode == 0:
        pytest.skip("the tiny run finished before the signal arrived")
    assert proc.returncode == 130, err[-2000:]
    assert "Traceback" not in err and "--resume" in err
    assert json.loads((out / io.CONFIG_FILE).read_text())["status"] == "running"
    assert not list(out.glob(".*.tmp"))
    status, _, stderr = _train(["--resume", str(out), "--no-plots"])  # in process: the same bits (checked)
    assert status == 0, stderr[-2000:]
    _assert_same_result(full_run[0], out)


# --------------------------------------------------------------------------- bad input

BAD = [
    (["--lr", "abc"], "--lr"),
    (["--n-actions", "1"], "--n-actions"),
    (["--dt", "-0.1"], "--dt"),
    (["--dt", "0"], "--dt"),
    (["--episodes", "0"], "--episodes"),
    (["--episodes", "2.5"], "--episodes"),
    (["--gamma", "1.5"], "--gamma"),
    (["--theta-desired", "nan"], "--theta-desired"),
    (["--hidden", "64,x"], "--hidden"),
    (["--n-actions", "12", "--max-actions", "11"], "--max-actions"),
    (["--batch-size", "64", "--learning-starts", "10"], "learning_starts"),
    (["--bogus", "1"], "--bogus"),
]


def _main_in_process(argv, capsys):
    status = train_cli.main(argv)
    captured = capsys.readouterr()
    return status, captured.out, captured.err


@pytest.mark.parametrize("argv, needle", BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_flags_exit_2_with_one_clear_line_and_write_nothing(argv, needle, tmp_path, capsys):
    out = tmp_path / "run"
    status, stdout, stderr = _main_in_process([*argv, "--out", str(out)], capsys)
    assert status == 2
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("train.py: error:") and needle in lines[0], stderr
    assert stdout == "" and not out.exists()


def test_bad_resume_folders_exit_2_and_leave_them_untouched(tmp_path, full_run, capsys):
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "config.json").write_text('{"hello": 1}')
    empty = tmp_path / "empty"
    empty.mkdir()
    run = full_run[0]
    before = {p.name: p.read_bytes() for p in run.iterdir()}
    cases = [
        (["--resume", str(tmp_path / "missing")], "no such folder"),
        (["--resume", str(foreign)], "not an elbow_jax run config"),
        (["--resume", str(empty)], "not an elbow_jax run folder"),
        (["--resume", str(run), "--lr", "0.5"], "another config"),
        (["--resume", str(run), "--n-actions", "5"], "another config"),
        (["--resume", str(run), "--out", str(tmp_path / "x")], "--resume"),
        ([*TINY, "--out", str(run)], "not empty"),
    ]
    for argv, needle in cases:
        status, stdout, stderr = _main_in_process(argv, capsys)
        lines = stderr.strip().splitlines()
        assert status == 2 and len(lines) == 1 and needle in lines[0], (argv, stderr)
    assert {p.name: p.read_bytes() for p in run.iterdir()} == before
    assert list(foreign.iterdir()) == [foreign / "config.json"] and not list(empty.iterdir())
    assert not (tmp_path / "x").exists()


def test_resume_with_a_checkpoint_of_another_run_exits_2(tmp_path, full_run, capsys):
    other = tmp_path / "other"
    other.mkdir()
    cfg = json.loads((full_run[0] / io.CONFIG_FILE).read_text())
    cfg["args"]["lr"], cfg["hparams"]["lr"] = 0.5, 0.5
    cfg["fingerprint"] = io.fingerprint(cfg)
    (other / io.CONFIG_FILE).write_text(json.dumps(cfg))
    (other / io.CHECKPOINT_FILE).write_bytes((full_run[0] / io.CHECKPOINT_FILE).read_bytes())
    status, _, stderr = _main_in_process(["--resume", str(other)], capsys)
    assert status == 2 and "another config" in stderr and len(stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_the_real_command_exits_2_without_a_traceback(tmp_path, cli_env):
    for cmd in ([sys.executable, str(ROOT / "train.py"), "--lr", "abc"],
                [sys.executable, "-m", "elbow_jax.cli.train", "--n-actions", "1"]):
        proc = subprocess.run([*cmd, "--out", str(tmp_path / "r")], env=cli_env, cwd=tmp_path,
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2 and proc.stdout == ""
        assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr
    assert not (tmp_path / "r").exists()


def test_help_states_the_library_defaults():
    """The [bracketed] defaults in --help are those train.py actually uses, for every learner."""
    import re

    from elbow_jax import agents

    parser = train_cli.build_parser()
    special = {"π/4": np.pi / 4, "off": False, "on": True, "n_actions": None}
    checked = 0
    for action in parser._actions:
        if not action.help or action.dest in ("polyak", "seed", "agent", "env", "max_actions", *train_cli.TASK_FLAGS):
            continue
        found = re.findall(r"\[([^\]]*)\]$", action.help)
        if not found:
            continue
        parts = found[0].split(", ")
        per = dict(p.split(" ", 1) for p in parts) if all(" " in p for p in parts) and \
            all(p.split(" ", 1)[0] in agents.names() for p in parts) else None
        for name in agents.names():
            defaults = train_cli.library_defaults(name)
            if action.dest not in defaults:
                continue
            text = per[name] if per else found[0]
            expected = defaults[action.dest]
            value = special.get(text, text)
            if isinstance(expected, list):
                assert value == ",".join(map(str, expected)), (name, action.dest)
            elif isinstance(expected, bool) or expected is None:
                assert value == expected, (name, action.dest)
            elif isinstance(expected, (int, float)):
                assert float(value) == pytest.approx(float(expected), rel=1e-5), (name, action.dest)
            else:
                assert value == expected, (name, action.dest)
            checked += 1
    assert checked >= 20


def test_flags_of_another_learner_exit_2_with_one_line(tmp_path, capsys):
    from elbow_jax import agents

    if "sac" not in agents.names():
        pytest.skip("sac not in the registry yet")
    for argv, needle in ((["--agent", "sac", "--n-actions", "5"], "--n-actions does not apply to --agent sac"),
                         (["--agent", "sac", "--eps-decay", "0.9"], "--eps-decay does not apply"),
                         (["--agent", "sac", "--polyak"], "--polyak does not apply")):
        status, stdout, stderr = _main_in_process([*argv, "--out", str(tmp_path / "r")], capsys)
        lines = stderr.strip().splitlines()
        assert status == 2 and len(lines) == 1 and needle in lines[0], (argv, stderr)
    assert not (tmp_path / "r").exists()


def test_a_run_folder_from_before_the_registry_still_loads(tmp_path, full_run):
    """A pre-registry folder (``dqn_config``, ``elbow_jax.dqn`` class paths, no best params) loads its final params."""
    import json as _json
    import shutil

    old = tmp_path / "old"
    shutil.copytree(full_run[0], old)
    cfg = _json.loads((old / io.CONFIG_FILE).read_text())
    cfg["dqn_config"] = {k: v for k, v in cfg.pop("learner_config").items() if k not in ("eval_every", "env")}
    del cfg["learner"]
    cfg["hparams"] = {k: (v.replace("elbow_jax.agents.dqn.", "elbow_jax.dqn.") if isinstance(v, str) else v)
                      for k, v in cfg["hparams"].items()}
    (old / io.CONFIG_FILE).write_text(_json.dumps(cfg))
    (old / io.BEST_PARAMS_FILE).unlink()
    run = runs.load_run(old)
    assert run.which == "final" and run.agent.name == "dqn"
    policy, params = runs.load_policy(old)
    _, m = jax.jit(lambda k: evaluate.evaluate(policy, params, k))(jax.random.PRNGKey(3))
    final = _json.loads((full_run[0] / io.METRICS_FILE).read_text())["final"]
    np.testing.assert_allclose(float(m["mste"]), final["mste"], rtol=1e-5)
    status = train_cli.main(["--resume", str(old)])
    assert status == 2


# --------------------------------------------------------------------------- other learners and the arm

def _tiny_for(agent):
    from elbow_jax import agents

    if agent not in agents.names():
        pytest.skip(f"{agent} not in the registry")
    flags = ["--agent", agent, "--episodes", "4", "--steps", "20", "--hidden", "16,16", "--chunk-episodes", "2",
             "--dt", "0.05", "--seed", "1", "--eval-every", "2", "--no-compare"]
    names = {a.dest for a in train_cli.build_parser()._actions}
    for flag, value in (("buffer_size", "64"), ("batch_size", "16"), ("learning_starts", "16")):
        if flag in names and flag in train_cli.library_defaults(agent):
            flags += ["--" + flag.replace("_", "-"), value]
    return flags


@pytest.mark.slow
def test_a_continuous_learner_resumes_to_the_same_run_and_loads(tmp_path):
    """SAC through the same front end: run folder, resume equality, load_policy, a continuous torque."""
    tiny = _tiny_for("sac")
    full, stopped = tmp_path / "sac", tmp_path / "sac_stopped"
    for argv in ([*tiny, "--out", str(full), "--no-plots"], [*tiny, "--out", str(stopped), "--no-plots", "--stop-after",
                                                            "2"], ["--resume", str(stopped), "--no-plots"]):
        status, _, stderr = _train(argv)
        assert status == 0, stderr[-2000:]
    _assert_same_result(full, stopped)
    assert json.loads((full / io.CONFIG_FILE).read_text())["learner"] == "sac"
    policy, params = runs.load_policy(full)
    traj, _ = jax.jit(lambda k: evaluate.evaluate(policy, params, k))(jax.random.PRNGKey(0))
    tau = np.asarray(traj["torque"])
    assert np.all(np.abs(tau) <= 5.0) and len(np.unique(np.round(tau, 4))) > 3  # not a few levels


@pytest.mark.slow
def test_the_arm_trains_through_train_py(tmp_path):
    out = tmp_path / "arm"
    tiny = [a for a in _tiny_for("dqn") if a not in ("--dt", "0.05")]
    status, _, stderr = _train([*tiny, "--env", "arm", "--arm-levels", "3", "--out", str(out)])
    assert status == 0, stderr[-2000:]
    cfg = json.loads((out / io.CONFIG_FILE).read_text())
    assert cfg["learner_config"]["env"] == "arm" and cfg["learner_config"]["max_actions"] == 9
    assert (out / "arm_strobe.png").read_bytes().startswith(PNG_MAGIC)
    metrics = json.loads((out / io.METRICS_FILE).read_text())
    assert metrics["mste"] > 0 and np.isfinite(metrics["discounted_cost"])
