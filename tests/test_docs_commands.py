"""Every command line the documentation quotes for the project's front ends parses with that front end's own parser.

Read: the pages of :func:`_docs_text.doc_files` (the site's ``docs/**/*.md``, README.md, benchmarks/README.md): the
lines of their shell code blocks, their indented code lines and their inline code spans, each with its file and line;
and the lines of the shell scripts under ``docs/`` (``docs/regenerate.sh``: ``$PY`` is its python).
A quoted line is cut into simple commands at ``&&``, ``||``, ``;``, ``|`` and ``&``; redirections (``2>&1``,
``> out``), comments, leading ``VAR=value`` assignments and the wrappers ``time``, ``nice``, ``env``, ``taskset -c
CPUS`` and ``timeout SECONDS`` are dropped. A simple command is a front end's when it is:

- ``[.venv/bin/]python[3] SCRIPT ...`` or, in an inline span, ``SCRIPT ...`` with at least one argument, where SCRIPT
  is ``train.py``, ``sweep.py`` or ``benchmarks/NAME.py`` (a bare ``NAME.py`` is the root's, else benchmarks');
- ``python -m elbow_jax.MODULE ...``;
- ``elbow-jax COMMAND ...``.

Each is parsed, nothing run, by the parser the front end itself builds: train (``train.py``, ``elbow-jax train``,
``-m elbow_jax.cli.train``) by :func:`elbow_jax.cli.train.build_parser`, then the learner / env check of
:func:`elbow_jax.cli.train.resolve` (a flag the chosen learner does not have); sweep by its ``main`` (the parser
of the learner ``--agent`` names); any other module or benchmark by its ``build_parser()`` if it has one, else its
``parse_args(argv)`` / ``parse(argv)``, else its ``main(argv)``, stopped at its first ``parse_args`` call. A parse that
errors (argparse's exit, a ``UsageError``) fails the test with the file and line.

Placeholders: a command holding ``...``, ``<flags>``, an alternative (``pid|ct_integral``), brackets (``[--quick]``),
a ``$VAR``, a ``*`` or an upper-case word (``NAME``, ``N``, ``DIR``, ``LO:HI``) is not parsed whole; instead every
``--flag`` in it must be an option of the front end's parser(s) (one of them, as argparse would accept it). A
front end that is itself a placeholder (``elbow-jax COMMAND``) is skipped. A flag quoted on purpose as gone is
in :data:`ALLOWED`, with its reason. An inline span may quote part of a
command (``elbow-jax compare --run`` where the prose gives the run, ``tune.py --discrete 0`` without its
``--agent``): where its whole parse fails only for a required argument it leaves out or a last flag's missing
value, the flags rule applies to it instead. Stale quotes in files another hand edits
are in :data:`PENDING` (each must still occur, so a fixed quote leaves its entry to remove).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import io
import os
import re
import shlex
import sys
from pathlib import Path

import elbow_jax.cli.main as console
from _docs_text import ROOT, all_snippets, shell_files, shell_snippets

BENCHMARKS = ROOT / "benchmarks"
sys.path.insert(0, str(BENCHMARKS))  # the benchmarks import their siblings by name (as tests/test_tune.py does)
SHELL_LANGS = {"bash", "sh", "shell", "console", "text", ""}
PYTHON = re.compile(r"(?:.*/)?python[\d.]*|\$\{?PY(?:THON)?\}?")
UPPER = re.compile(r"[A-Z][A-Z0-9_]*(?::[A-Z][A-Z0-9_]*)*")
ALT, SLOT = "\x00", "\x01"  # an alternative (a|b) and a <placeholder>, marked before shlex splits the line
WRAPPERS = {"time": 0, "nice": 0, "env": 0, "exec": 0, "timeout": 1, "taskset": 0}

#: (file, flag) -> why a command quoted with a flag that no longer parses is right (a sentence that says so).
ALLOWED: dict[tuple[str, str], str] = {
    ("docs/learners/time_to_quality.md", "--target-max"): "an HParam tried and not kept: 'the command no longer runs'",
}

#: (file, flag) -> a flag quoted stale in a file another hand edits (the fix is theirs; see the task's report).
PENDING: dict[tuple[str, str], str] = {
}


def simple_commands(text: str) -> list[list[str]]:
    """The simple commands of one quoted line, as argv lists (see the module docstring)."""
    text = re.sub(r"<[^<>\s]+>", SLOT, text)
    text = re.sub(r"(?<=[\w\]])\\?\|(?=[\w\[])", ALT, text)
    text = re.sub(r"\d*>&\d+|\d*>>?\s*[^\s;&|]+", " ", text)
    lexer = shlex.shlex(text, posix=True, punctuation_chars=";&|()")
    lexer.whitespace_split, lexer.commenters = True, "#"
    try:
        tokens = list(lexer)
    except ValueError:  # an unclosed quote: prose, not a command
        return []
    out, current = [], []
    for token in tokens + [";"]:
        if token and set(token) <= set(";&|()"):
            if current:
                out.append(current)
            current = []
        else:
            current.append(token)
    return out


def _strip_wrappers(argv: list[str]) -> list[str]:
    while argv and (re.fullmatch(r"\w+=.*", argv[0]) or argv[0] in WRAPPERS):
        head, argv = argv[0], argv[1:]
        if (head, argv[:1]) in (("taskset", ["-c"]), ("nice", ["-n"])):
            argv = argv[2:]
        while head in ("timeout", "nice", "env") and argv and argv[0].startswith("-"):
            argv = argv[1:]
        argv = argv[WRAPPERS.get(head, 0):]
    return argv


def _script(name: str) -> str | None:
    """The front end a script path names (``"train"``, ``"sweep"``, ``"benchmarks/NAME.py"``), or None."""
    name = name.removeprefix("./")
    if name in ("train.py", "sweep.py"):
        return name[:-3]
    if "/" not in name and (BENCHMARKS / name).is_file():
        return f"benchmarks/{name}"
    return name if re.fullmatch(r"benchmarks/\w+\.py", name) else None


def front_end(argv: list[str], inline: bool) -> tuple[str, list[str]] | None:
    """``(front end, its arguments)`` of a simple command, or None where it is no front end's. The front end is
    ``"train"``, ``"sweep"``, a module (``"elbow_jax.cli.compare"``), ``"benchmarks/NAME.py"``, or
    ``"elbow-jax NAME"`` for a console command that does not exist."""
    argv = _strip_wrappers(argv)
    if not argv:
        return None
    if PYTHON.fullmatch(argv[0]):
        rest = argv[1:]
        while rest and re.fullmatch(r"-[uOBEIsSq]+", rest[0]):
            rest = rest[1:]
        if rest[:1] == ["-m"] and len(rest) > 1 and rest[1].split(".")[0] == "elbow_jax":
            module = {"elbow_jax.cli.train": "train", "elbow_jax.cli.sweep": "sweep"}.get(rest[1], rest[1])
            return module, rest[2:]
        script = _script(rest[0]) if rest and rest[0].endswith(".py") else None
        return (script, rest[1:]) if script else None
    if argv[0].rsplit("/", 1)[-1] == "elbow-jax":
        if len(argv) < 2 or argv[1].startswith("-") or _is_placeholder(argv[1]):
            return None
        if argv[1] not in console.COMMANDS:
            return f"elbow-jax {argv[1]}", argv[2:]
        return argv[1] if argv[1] in ("train", "sweep") else f"elbow_jax.cli.{argv[1]}", argv[2:]
    if inline and argv[0].endswith(".py") and len(argv) > 1:
        script = _script(argv[0])
        return (script, argv[1:]) if script else None
    return None


def _is_placeholder(token: str) -> bool:
    return ("..." in token or "…" in token or ALT in token or SLOT in token or bool(set(token) & set("[]${}*"))
            or bool(UPPER.fullmatch(token)))


def quoted_commands() -> list[tuple[str, str, str, list[str], bool]]:
    """``(where, file, front end, argv, inline)`` for every front-end command the pages quote, in file order (an
    inline span that names a front end without arguments, ``elbow-jax export``, is no command)."""
    out = []
    for s in all_snippets() + [s for path in shell_files() for s in shell_snippets(path)]:
        if s.kind == "block" and s.lang not in SHELL_LANGS:
            continue
        for argv in simple_commands(s.text):
            found = front_end(argv, s.kind == "inline")
            if found and (found[1] or s.kind != "inline"):
                out.append((s.where, str(s.path.relative_to(ROOT)), *found, s.kind == "inline"))
    return out


def _fragment(argv: list[str], error: str) -> bool:
    """Whether an inline span's parse error says it quotes part of a command: required arguments left out, or a
    last flag whose value the prose goes on to give."""
    return "arguments are required" in error or ("expected one argument" in error and argv[-1].startswith("-"))


class _Stop(BaseException):
    """Raised at a front end's ``parse_args``: the parsers it had used, and what the parse raised (None when it
    parsed, or was stopped before parsing). A BaseException, so that no ``except Exception`` of the front end's
    catches it."""

    def __init__(self, parsers, error: BaseException | None = None):
        super().__init__()
        self.parsers, self.error = parsers, error


@contextlib.contextmanager
def _stopping(before: bool):
    """Inside: the first ``ArgumentParser.parse_args`` raises :class:`_Stop`, before parsing or after it; every
    parser that ``parse_known_args`` ran until then (a front end's pre-parsers) is recorded too."""
    seen, known, whole = [], argparse.ArgumentParser.parse_known_args, argparse.ArgumentParser.parse_args

    def parse_known_args(self, *args, **kwargs):
        seen.append(self)
        return known(self, *args, **kwargs)

    def parse_args(self, *args, **kwargs):
        seen.append(self)
        if before:
            raise _Stop(seen)
        try:
            whole(self, *args, **kwargs)
        except BaseException as exc:  # noqa: BLE001 (argparse's exit, a front end's UsageError)
            raise _Stop(seen, exc) from None
        raise _Stop(seen)

    argparse.ArgumentParser.parse_known_args, argparse.ArgumentParser.parse_args = parse_known_args, parse_args
    try:
        yield seen
    finally:
        argparse.ArgumentParser.parse_known_args, argparse.ArgumentParser.parse_args = known, whole


@contextlib.contextmanager
def _isolated():
    """The process's environment, ``sys.argv``, ``sys.path`` and working directory as they were after (a benchmark
    sets thread counts when imported, a front end XLA_FLAGS before it parses), and the output captured."""
    environ, argv, path, cwd = dict(os.environ), list(sys.argv), list(sys.path), os.getcwd()
    try:
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()) as err:
            yield err
    finally:
        os.environ.clear()
        os.environ.update(environ)
        sys.argv[:], sys.path[:] = argv, path
        os.chdir(cwd)


def _module(front: str):
    return importlib.import_module(Path(front).stem if front.startswith("benchmarks/") else
                                   "elbow_jax.cli.train" if front == "train" else
                                   "elbow_jax.cli.sweep.cli" if front == "sweep" else front)


def _entry(module):
    """How a front end parses: ``("build", build_parser)`` (defined in the module itself: sweep's ``cli`` imports
    the dqn one, while its ``main`` builds the parser of the learner ``--agent`` names), ``("parse", parse_args)`` or
    ``("parse", parse)``, or ``("main", main)``."""
    build = getattr(module, "build_parser", None)
    if callable(build) and build.__module__ == module.__name__:
        return "build", build
    for kind, name in (("parse", "parse_args"), ("parse", "parse"), ("main", "main")):
        if callable(getattr(module, name, None)):
            return kind, getattr(module, name)
    raise AssertionError(f"{module.__name__} has no build_parser, parse_args, parse or main")


def _error(exc: BaseException, err: io.StringIO) -> str:
    text = err.getvalue().strip().splitlines()
    return (text[-1] if text else "") or f"{type(exc).__name__}: {exc}"


def parsers_of(front: str, argv: list[str]) -> list[argparse.ArgumentParser]:
    """The parser(s) ``front`` builds for ``argv`` (its pre-parsers included), nothing parsed by the last one."""
    with _isolated():
        module = _module(front)
    kind, entry = _entry(module)
    if kind == "build":
        return [entry()]
    with _isolated(), _stopping(before=True) as seen:
        try:
            entry(argv)
        except _Stop as stop:
            return stop.parsers
        except (SystemExit, Exception):  # noqa: BLE001 (a pre-parser refused argv: the parsers it got to)
            if seen:
                return list(seen)
            raise
    raise AssertionError(f"{front} returned without parsing its arguments")


def parse(front: str, argv: list[str], tmp: Path) -> str | None:
    """None if ``front`` parses ``argv`` (``--help`` included), else its one-line error."""
    with _isolated() as err:
        module = _module(front)
        kind, entry = _entry(module)
        try:
            if kind == "build":
                parser = entry()
                args = parser.parse_args(argv)
                if front == "train" and args.resume is None:
                    args.out = str(tmp / "run")  # resolve refuses a used folder; it writes nothing
                    module.resolve(args, parser)
            elif kind == "parse":
                entry(argv)
            else:
                with _stopping(before=False):
                    status = entry(argv)
                return None if status in (0, None) else _error(RuntimeError(f"exit status {status}"), err)
        except _Stop as stop:
            return None if stop.error is None else _outcome(stop.error, err)
        except (SystemExit, Exception) as exc:  # noqa: BLE001 (a front end's UsageError, argparse's errors)
            return _outcome(exc, err)
    return None


def _outcome(exc: BaseException, err: io.StringIO) -> str | None:
    """None for ``--help``'s exit 0, else the one-line error."""
    return None if isinstance(exc, SystemExit) and exc.code in (0, None) else _error(exc, err)


def _known(flag: str, parsers: list[argparse.ArgumentParser]) -> bool:
    """Whether one of ``parsers`` takes ``flag`` as argparse would (exact, or a unique prefix where it allows)."""
    for parser in parsers:
        options = list(parser._option_string_actions)  # noqa: SLF001 (argparse has no public list of them)
        if flag in options or (parser.allow_abbrev and sum(o.startswith(flag) for o in options) == 1):
            return True
    return False


def _flags(argv: list[str]) -> list[str]:
    return [t.strip("[]").split("=", 1)[0] for t in argv
            if re.match(r"\[?--?[A-Za-z]", t.strip("[]")) and not _is_placeholder(t.strip("[]").split("=", 1)[0])]


def _without_placeholders(argv: list[str]) -> list[str]:
    """``argv`` less its placeholders and the flag a placeholder is the value of (what the pre-parsers can read)."""
    out = []
    for token in argv:
        if _is_placeholder(token):
            if out and out[-1].startswith("--") and "=" not in out[-1]:
                out.pop()
            continue
        out.append(token)
    return out


def failures(tmp: Path) -> tuple[list[str], set, int]:
    """Every quoted command that does not parse (``file:line: command: why``), the ALLOWED / PENDING entries used,
    and how many commands were checked."""
    bad, used, checked = [], set(), 0
    for where, file, front, argv, inline in quoted_commands():
        shown = f"{where}: `{front} {' '.join(argv)}`".replace(ALT, "|").replace(SLOT, "<...>")
        if front.startswith("elbow-jax "):
            bad.append(f"{shown}: no console command {front.split()[1]!r} (elbow_jax.cli.main.COMMANDS)")
            continue
        if front.startswith("benchmarks/") and not (ROOT / front).is_file():
            bad.append(f"{shown}: no such benchmark")
            continue
        checked += 1
        error = None if any(_is_placeholder(t) for t in argv) else parse(front, argv, tmp)
        if error is None and not any(_is_placeholder(t) for t in argv):
            continue
        if error is None or (inline and _fragment(argv, error)):
            try:
                parsers = parsers_of(front, _without_placeholders(argv))
            except (SystemExit, Exception) as exc:  # noqa: BLE001 (a module that does not import, a parser that fails)
                bad.append(f"{shown}: no parser to read its flags from ({type(exc).__name__}: {exc})")
                continue
            unknown = [f for f in _flags(argv) if not _known(f, parsers)]
            pending = {f for f in unknown if (file, f) in PENDING or (file, f) in ALLOWED}
            used |= {(file, f) for f in pending}
            if set(unknown) - pending:
                bad.append(f"{shown}: unknown flag(s) {', '.join(sorted(set(unknown) - pending))}")
            continue
        if error:
            flag = next((f for f in _flags(argv) if ((file, f) in PENDING or (file, f) in ALLOWED) and f in error),
                        None)
            if flag:
                used.add((file, flag))
            else:
                bad.append(f"{shown}: {error}")
    return bad, used, checked


def test_the_pages_quote_every_kind_of_front_end():
    fronts = {front for _, _, front, _, _ in quoted_commands()}
    assert {"train", "sweep", "elbow_jax.cli.compare", "elbow_jax.cli.export", "elbow_jax.cli.suite"} <= fronts
    assert any(front.startswith("benchmarks/") for front in fronts)
    assert any(where.startswith("docs/regenerate.sh:") and front == "train" for where, _, front, _, _ in
               quoted_commands())


def test_the_cutting_and_the_placeholder_rule():
    assert simple_commands("ELBOW_JAX_CACHE_DIR= python train.py --seed 1 2>&1 | tee log  # note") == \
        [["ELBOW_JAX_CACHE_DIR=", "python", "train.py", "--seed", "1"], ["tee", "log"]]
    assert front_end(["ELBOW_JAX_CACHE_DIR=", "python", "train.py", "--seed", "1"], False) == ("train", ["--seed", "1"])
    assert front_end(["taskset", "-c", "0", ".venv/bin/python", "benchmarks/exo.py"], False) == \
        ("benchmarks/exo.py", [])
    assert front_end(["exo_quick.py", "--seeds", "3"], True) == ("benchmarks/exo_quick.py", ["--seeds", "3"])
    assert front_end(["train.py"], True) is None  # a file named, not a command
    assert front_end(["elbow-jax", "COMMAND", "--help"], False) is None
    assert front_end(["elbow-jax", "suite", "--run", "r"], False) == ("elbow_jax.cli.suite", ["--run", "r"])
    assert front_end(["elbow-jax", "fly"], False) == ("elbow-jax fly", [])  # no such command: a failure
    argv = simple_commands("elbow-jax train --agent pid|ct_integral --seeds N <flags> ...")[0]
    assert [_is_placeholder(t) for t in argv[3:]] == [True, False, True, True, True]


def test_a_stale_flag_fails(tmp_path):
    assert parse("train", ["--agent", "sac", "--no-such-flag"], tmp_path)
    assert parse("train", ["--agent", "sac", "--n-actions", "21"], tmp_path)  # not sac's: resolve's check
    assert parse("train", ["--agent", "sac", "--episodes", "3"], tmp_path) is None
    assert parse("sweep", ["--agent", "sac", "--lr", "1e-3", "--no-such-flag", "1"], tmp_path)
    assert parse("sweep", ["--agent", "sac", "--eps-decay", "0.9"], tmp_path)  # dqn's: not in sac's parser
    assert parse("sweep", ["--agent", "sac", "--lr-actor", "1e-3,3e-4"], tmp_path) is None
    assert parse("elbow_jax.cli.export", ["runs/x", "--format", "numpy", "--out", "d", "--no-such-flag"], tmp_path)
    assert parse("elbow_jax.cli.export", ["runs/x", "--format", "numpy", "--out", "d"], tmp_path) is None
    assert parse("benchmarks/exo.py", ["--learners", "pid_mlp", "--no-such-flag"], tmp_path)
    assert not _known("--no-such-flag", parsers_of("benchmarks/tune.py", ["--agent", "td3"]))
    assert _known("--quick", parsers_of("benchmarks/tune.py", ["--agent", "td3"]))  # tune's own, before sweep's
    assert _known("--n-step", parsers_of("benchmarks/tune.py", ["--agent", "td3"]))


def test_every_quoted_command_parses(tmp_path):
    bad, used, checked = failures(tmp_path)
    assert checked > 50
    assert not bad, "quoted commands that do not parse:\n" + "\n".join(bad)
    unused = sorted((set(ALLOWED) | set(PENDING)) - used)
    assert not unused, f"ALLOWED / PENDING entries no command needs any more (remove them): {unused}"
