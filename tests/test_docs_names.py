"""Every name of the package the documentation quotes is real: its module exists and each attribute is defined.

Read: the pages of :func:`_docs_text.doc_files` (the site's ``docs/**/*.md``, README.md, benchmarks/README.md).
Checked, each with its file and line:

- an inline code span that starts with a dotted name (``elbow_jax.agents.hybrid.RESIDUAL_INPUTS``,
  ``hybrid.lower_reference_share``, ``TD3Config.n_step``, ``agents.names()``; what follows the name is ignored);
- an inline span that starts with a ``.py`` path (``agents/hybrid.py``, ``benchmarks/exo.py``,
  ``benchmarks/patient_learner.py:holding_torque_fit``);
- the ``import`` and ``from ... import`` statements of the Python code blocks that name ``elbow_jax``, and the
  dotted attributes a block reads from the names they bind (``evaluate.evaluate`` after
  ``from elbow_jax.env import evaluate``).

How a dotted name is resolved (the first rule that applies; a name no rule claims is not the package's: skipped):

1. ``elbow_jax.a.b.c``: the longest prefix that is a module of the package, then the rest as attributes.
2. A short form whose leading segments end a module path of the package (``hybrid`` -> ``elbow_jax.agents.hybrid``,
   ``agents.apg`` -> ``elbow_jax.agents.apg``; the longest such leading run wins): that module, then the rest.
   Where several modules end the same way (``env``: ``elbow_jax.env`` and ``elbow_jax.arm.env``) the name passes
   if it resolves in one of them and fails if in none (no reading makes it real).
3. A leading CamelCase segment (``TD3Config``, ``HParams``): the modules that define a class or a top-level name of
   that spelling (imports excluded); pass if one of them resolves the rest. A name no module defines
   (``Exported``: jax's) is skipped.

The module is imported (:mod:`importlib`) and each attribute read with ``getattr``; a dataclass or NamedTuple field
without a default, which is no class attribute, counts as one of its class. Nothing is compiled.

A path must exist under the repository root or under ``elbow_jax/``; a bare file name (``replay.py``) somewhere in
the repository; ``path.py:name`` must define ``name`` at its top level, and ``path.py:LINE`` (or ``:LINE-LINE``) must
have that many lines (a weak check: a line number moves with every edit above it). Spans that name a data file (``config.json``,
``params.msgpack``) are not names. Quotes that are right although they do not resolve (a name quoted as gone, a
variable that only looks like a module's) are in :data:`ALLOWED`, each with its reason; stale quotes in files another
hand edits are in :data:`PENDING`. Every entry must still match a quote, so a fixed quote leaves its entry to remove.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import importlib
import os
import re
from pathlib import Path

from _docs_text import ROOT, Snippet, all_snippets, doc_files

PACKAGE = ROOT / "elbow_jax"
DATA_SUFFIXES = {"json", "csv", "md", "png", "npz", "msgpack", "xml", "txt", "yml", "yaml", "toml", "html", "ipynb",
                 "onnx", "c", "h", "sh", "pdf", "svg", "gif", "log", "osim", "mot", "sto", "pkl", "npy"}
DOTTED = re.compile(r"[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)+")
PATH = re.compile(r"[\w./*-]*\.py(?::(\d+(?:-\d+)?|\w+))?(?![\w.])")
PYTHON_BLOCK = re.compile(r"^\s*```python\n(.*?)^\s*```", re.S | re.M)

#: (file, quoted text) -> why the quote is right although it does not resolve.
ALLOWED: dict[tuple[str, str], str] = {
}

#: (file, quoted text) -> a stale quote in a file another hand edits (the fix is theirs; see the task's report).
PENDING: dict[tuple[str, str], str] = {}


@functools.cache
def package_modules() -> frozenset[str]:
    """Every module of the package by its dotted path (from the file tree: nothing imported)."""
    out = set()
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(ROOT).with_suffix("").parts
        out.add(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return frozenset(out)


def _source(module: str) -> Path:
    parts = module.split(".")
    path = ROOT.joinpath(*parts).with_suffix(".py")
    return path if path.is_file() else ROOT.joinpath(*parts, "__init__.py")


def _statements(body: list) -> list:
    """The statements of a module or class body, those under an ``if`` / ``try`` of that body included."""
    out = []
    for node in body:
        if isinstance(node, ast.If):
            out += _statements(node.body) + _statements(node.orelse)
        elif isinstance(node, ast.Try):
            out += _statements(node.body) + _statements(node.orelse) + _statements(node.finalbody)
            for handler in node.handlers:
                out += _statements(handler.body)
        else:
            out.append(node)
    return out


def _targets(node) -> set[str]:
    """The names an assignment statement binds (none for other statements)."""
    targets = node.targets if isinstance(node, ast.Assign) else [node.target] if isinstance(node, ast.AnnAssign) else []
    return {n.id for t in targets for n in ast.walk(t) if isinstance(n, ast.Name)}


@functools.cache
def defined_names(module: str) -> frozenset[str]:
    """The classes, functions and assigned names at the top level of ``module``'s source (imports excluded; read
    with :mod:`ast`, nothing imported)."""
    body = _statements(ast.parse(_source(module).read_text()).body)
    return frozenset({getattr(n, "name", None) for n in body if not isinstance(n, (ast.Import, ast.ImportFrom))}
                     - {None} | {t for n in body for t in _targets(n)})


_MISSING, _FIELD = object(), object()


def _attribute(obj, name: str):
    """``getattr``, or a dataclass / NamedTuple field or an annotation of a class (``_MISSING`` if none)."""
    try:
        return getattr(obj, name)
    except AttributeError:
        pass
    if isinstance(obj, type):
        if dataclasses.is_dataclass(obj) and name in {f.name for f in dataclasses.fields(obj)}:
            return _FIELD
        if any(name in getattr(k, "__annotations__", {}) or name in getattr(k, "_fields", ()) for k in obj.__mro__):
            return _FIELD
    return _MISSING


def walk(module: str, attrs: list[str]) -> str | None:
    """None if ``module`` imports and ``getattr`` resolves ``attrs`` one after the other from it, else the missing
    part (``"a.b"``). A dataclass or NamedTuple field counts as an attribute of its class; what follows a field is
    not checked (only an instance has it)."""
    obj, done = importlib.import_module(module), []
    for name in attrs:
        if obj is _FIELD:
            return None
        obj = _attribute(obj, name)
        done.append(name)
        if obj is _MISSING:
            return ".".join(done)
    return None


def resolve(name: str) -> tuple[bool, str] | None:
    """``(resolves, what was tried)`` by the module docstring's rules, or None where no rule claims ``name``."""
    parts, modules = name.split("."), package_modules()
    if parts[0] == "elbow_jax":
        for k in range(len(parts), 0, -1):
            module = ".".join(parts[:k])
            if module in modules:
                missing = walk(module, parts[k:])
                return missing is None, f"{module} has no {missing}" if missing else module
        return False, "no such module"
    for k in range(len(parts) - 1, 0, -1):
        suffix = "." + ".".join(parts[:k])
        candidates = sorted(m for m in modules if m.endswith(suffix))
        if candidates:
            tried = [(m, walk(m, parts[k:])) for m in candidates]
            if any(missing is None for _, missing in tried):
                return True, "resolves"
            return False, "; ".join(f"{m} has no {missing}" for m, missing in tried)
    if parts[0][:1].isupper() and not parts[0].isupper():
        candidates = sorted(m for m in modules if parts[0] in defined_names(m))
        if candidates:
            tried = [(m, walk(m, parts)) for m in candidates]
            if any(missing is None for _, missing in tried):
                return True, "resolves"
            return False, "; ".join(f"{m} has no {missing}" for m, missing in tried)
    return None


def resolve_path(text: str) -> tuple[bool, str]:
    """``(exists, what was found)`` for a ``.py`` path, with an optional ``:name`` it must define."""
    path, _, name = text.partition(":")
    if "/" in path:
        found = [p for base in (ROOT, PACKAGE) for p in sorted(base.glob(path))]
    else:
        found = sorted(p for p in repository_files() if p.name == path)
    if not found:
        return False, f"no file {path} in the repository or under elbow_jax/"
    if re.fullmatch(r"\d+(-\d+)?", name):
        lines = len(found[0].read_text().splitlines())
        if int(name.split("-")[-1]) > lines:
            return False, f"{found[0].relative_to(ROOT)} has {lines} lines, not {name.split('-')[-1]}"
    elif name:
        tree = ast.parse(found[0].read_text()).body
        if name not in {getattr(n, "name", None) for n in tree} | {t for n in tree for t in _targets(n)}:
            return False, f"{found[0].relative_to(ROOT)} defines no {name}"
    return True, str(found[0].relative_to(ROOT))


@functools.cache
def repository_files() -> tuple[Path, ...]:
    """The repository's files, hidden folders (``.git``, ``.venv``) and run outputs (``runs``) left out."""
    out = []
    for folder, subfolders, files in os.walk(ROOT):
        subfolders[:] = [d for d in subfolders if not d.startswith(".") and d not in ("runs", "site", "__pycache__")]
        out += [Path(folder) / f for f in files]
    return tuple(out)


def _dotted(node) -> str | None:
    parts = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    return ".".join([node.id, *reversed(parts)]) if isinstance(node, ast.Name) else None


def _inline_quote(snippet: Snippet) -> tuple[str, str] | None:
    """``("name" | "path", text)`` for the name or path an inline span starts with, or None."""
    path = PATH.match(snippet.text)
    if path:
        return "path", path.group(0)
    name = DOTTED.match(snippet.text)
    if not name or name.group(0).rsplit(".", 1)[-1].lower() in DATA_SUFFIXES:
        return None
    return "name", name.group(0)


def code_quotes(code: str) -> list[str]:
    """The package's names a Python block imports, and the dotted attributes it reads from the names they bind."""
    try:
        tree = ast.parse(code)
    except SyntaxError:
        return []
    bound, out = {}, []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == "elbow_jax":
                    out.append(alias.name)
                    bound[alias.asname or "elbow_jax"] = alias.name if alias.asname else "elbow_jax"
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").split(".")[0] == "elbow_jax":
            for alias in node.names:
                out.append(f"{node.module}.{alias.name}")
                bound[alias.asname or alias.name] = f"{node.module}.{alias.name}"
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Load):
            dotted = _dotted(node)
            head = dotted.split(".")[0] if dotted else None
            if head in bound:
                out.append(bound[head] + dotted[len(head):])
    return list(dict.fromkeys(out))


@functools.cache
def quotes() -> tuple[tuple[str, str, str, str], ...]:
    """``(where, file, kind, text)`` for every name and path quoted: inline spans, then the Python blocks."""
    out = []
    for s in all_snippets():
        found = _inline_quote(s) if s.kind == "inline" else None
        if found:
            out.append((s.where, str(s.path.relative_to(ROOT)), *found))
    for path in doc_files():
        text, file = path.read_text(), str(path.relative_to(ROOT))
        for block in PYTHON_BLOCK.finditer(text):
            where = f"{file}:{text.count(chr(10), 0, block.start()) + 1}"
            out += [(where, file, "name", name) for name in code_quotes(block.group(1))]
    return tuple(dict.fromkeys(out))


def check() -> tuple[list[str], set]:
    """The quotes that do not resolve and are on neither list (``file:line: `text`: why``), and the list entries
    some quote used."""
    bad, used = [], set()
    for where, file, kind, text in quotes():
        result = resolve_path(text) if kind == "path" else resolve(text)
        if result is None or result[0]:
            continue
        if (file, text) in ALLOWED or (file, text) in PENDING:
            used.add((file, text))
        else:
            bad.append(f"{where}: `{text}`: {result[1]}")
    return bad, used


def test_the_pages_quote_names_and_paths():
    kinds = {kind for _, _, kind, _ in quotes()}
    assert kinds == {"name", "path"}
    assert len(quotes()) > 100
    assert any(":" in where and text.startswith("elbow_jax.env") for where, _, _, text in quotes())


def test_the_rules_tell_a_stale_name():
    assert resolve("elbow_jax.agents.dqn.FAST_CONFIG") == (True, "elbow_jax.agents.dqn")
    assert resolve("elbow_jax.agents.dqn.NO_SUCH_THING")[0] is False
    assert resolve("elbow_jax.no_such_module.x")[0] is False
    assert resolve("dqn.NO_SUCH_THING")[0] is False  # rule 2
    assert resolve("agents.pick_terms.lower_reference_share")[0] is True
    assert resolve("hybrid.lower_reference_share")[0] is True  # imported there: an attribute of the module
    assert resolve("TD3Config.n_step")[0] is True and resolve("TD3Config.no_such_field")[0] is False  # rule 3
    assert resolve("ppo.CONTINUOUS_CONFIG")[0] is False
    assert resolve("jax.jit") is None and resolve("Exported.call") is None  # not the package's: skipped
    assert resolve_path("agents/no_such_file.py")[0] is False
    assert resolve_path("agents/hybrid.py")[0] and resolve_path("benchmarks/exo.py")[0]
    assert resolve_path("benchmarks/exo.py:no_such_function")[0] is False
    assert resolve_path("agents/apg.py:1-2")[0] and resolve_path("agents/apg.py:99999")[0] is False
    assert set(code_quotes("from elbow_jax.env import evaluate\nevaluate.evaluate(p)\nevaluate.nope")) == \
        {"elbow_jax.env.evaluate", "elbow_jax.env.evaluate.evaluate", "elbow_jax.env.evaluate.nope"}


def test_every_quoted_name_resolves():
    bad, used = check()
    assert not bad, "stale names in the documentation:\n" + "\n".join(bad)
    unused = sorted((set(ALLOWED) | set(PENDING)) - used)
    assert not unused, f"ALLOWED / PENDING entries no quote needs any more (remove them): {unused}"


def test_every_python_block_parses():
    """A Python block that does not parse would hide its names from the check above."""
    bad = []
    for path in doc_files():
        text = path.read_text()
        for block in PYTHON_BLOCK.finditer(text):
            try:
                ast.parse(block.group(1))
            except SyntaxError as exc:
                bad.append(f"{path.relative_to(ROOT)}:{text.count(chr(10), 0, block.start()) + 1}: {exc}")
    assert not bad, "\n".join(bad)
