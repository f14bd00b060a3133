"""The README's quick start runs: every command of its bash block (tiny sizes where a flag allows) and every Python
block, so the front page cannot rot; cut into independent chains (a run and the commands that read it) that run in
parallel under xdist."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
TINY = ((r"--episodes \d+(?=\s|$)", "--episodes 2"), (r"--patients \d+(?=\s|$)", "--patients 2"),
        (r"--seeds \d+(?=\s|$)", "--seeds 1"))


def blocks(lang: str, section: str = "## Quick start") -> list[str]:
    """The ``lang`` code blocks of README ``section`` (up to the next ``## `` heading)."""
    text = README.read_text()
    start = text.index(section)
    end = text.find("\n## ", start + len(section))
    body = text[start:end if end > 0 else None]
    return re.findall(rf"```{lang}\n(.*?)```", body, flags=re.S)


def commands() -> list[list[str]]:
    out = []
    for block in blocks("bash"):
        for line in block.splitlines():
            line = line.split("  #")[0].strip()
            if not line:
                continue
            for pattern, tiny in TINY:
                line = re.sub(pattern, tiny, line)
            argv = shlex.split(line)
            if argv[1:2] in (["train"], ["sweep"]) and "--episodes" not in argv:
                argv += ["--episodes", "2"]  # the default budget trains for real: tiny here too
            out.append(argv)
    return out


def test_the_quick_start_lists_every_console_command():
    names = {argv[1] for argv in commands() if argv[0] == "elbow-jax"}
    assert names == {"train", "compare", "export", "suite", "sweep"}
    assert len(blocks("python")) >= 4


def _run_folder(text: str) -> str:
    """The first ``runs/NAME`` a command or code block names: the run it makes or reads (``"python"`` if none)."""
    found = re.search(r"runs/([\w.-]+)", text)
    return found.group(1) if found else "python"


def groups() -> dict[str, tuple[list[list[str]], list[str]]]:
    """The quick start cut into independent chains, in README order within each: a command joins the first run
    folder it names (``compare --run runs/dqn`` and ``export runs/dqn`` the ``dqn`` chain), a code block the run
    folder it reads, else the ``python`` chain of the self-contained blocks."""
    out: dict[str, tuple[list, list]] = {}
    for argv in commands():
        out.setdefault(_run_folder(" ".join(argv)), ([], []))[0].append(argv)
    for code in blocks("python"):
        out.setdefault(_run_folder(code), ([], []))[1].append(code)
    return out


def test_the_chains_hold_every_command_and_block_once():
    chains = groups()
    assert sum(len(c) for c, _ in chains.values()) == len(commands())
    assert sum(len(b) for _, b in chains.values()) == len(blocks("python"))
    assert {"dqn", "rehab", "python"} <= set(chains), sorted(chains)


@pytest.mark.slow
@pytest.mark.parametrize("chain", sorted(groups()))
def test_every_quick_start_command_and_code_block_runs(chain, tmp_path, monkeypatch, capsys):
    from elbow_jax.cli import main, run_report

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(run_report, "SUITE_PATIENTS", 2)  # the end-of-training suite of the rehabilitation run
    argvs, codes = groups()[chain]
    for argv in argvs:
        assert argv[0] == "elbow-jax", argv
        status = main.run(argv[1:] + (["--oracle", "0", "--no-tuned"] if argv[1] == "suite" else []))
        assert status == 0, (argv, capsys.readouterr().err[-2000:])
    if chain == "dqn":
        assert (tmp_path / "runs" / "dqn" / "params_best.msgpack").is_file()
        assert (tmp_path / "runs" / "deploy" / "elbow_policy.npz").is_file()
    scope: dict = {}
    for code in codes:
        exec(compile(code, str(README), "exec"), scope)  # noqa: S102 (the README's own code)
    if chain == "dqn":
        assert "MSTE" in capsys.readouterr().out
        assert scope["metrics"]["mste"] > 0


def test_the_console_command_refuses_an_unknown_job_with_one_line(capsys):
    from elbow_jax.cli import main

    assert main.run(["fly"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown command 'fly'" in err[0]
    assert main.run([]) == 2
    assert main.run(["--help"]) == 0 and "commands:" in capsys.readouterr().out
