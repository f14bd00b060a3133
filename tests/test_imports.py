"""The package's import graph: no circles, every import downward (read with ``ast``, nothing is imported).

An edge ``a -> b`` is any ``import`` or ``from ... import`` in module ``a`` (at any depth: a function-level import
is a dependency too, and so is one under ``if TYPE_CHECKING:``: an annotation is read too) that names module ``b``. ``from P import name`` is an
edge to ``P`` itself (its ``__init__``, which it runs and reads) and also to ``P.name`` when that is a module;
``import P.sub as s`` is an edge to ``P.sub``. So a package's own modules import their siblings by full path.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "elbow_jax"

# Layers, bottom first: a module may import its own layer's modules and those of lower layers only.
LAYERS = (
    ("io",),
    ("dynamics", "muscles"),
    ("env",),
    ("arm", "arm.model", "arm.mjcf", "arm.env"),
    ("controllers",),
    ("agents", "arm.baselines"),
    ("evaluation",),
    ("deploy",),
    ("cli",),
)


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(ROOT.rglob("*.py"))}


def _resolve(name: str, known: dict) -> str | None:
    """The longest prefix of ``name`` that is a module of the package."""
    while name and name not in known:
        name = name.rpartition(".")[0]
    return name or None


def edges(known: dict[str, Path]) -> dict[str, set[str]]:
    graph = {m: set() for m in known}
    for mod, path in known.items():
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[: len(package.split(".")) - node.level + 1]
                    origin = ".".join(base + ([node.module] if node.module else []))
                else:
                    origin = node.module or ""
                targets.append(origin)  # ``from P import x`` runs P's __init__ and reads it
                for alias in node.names:
                    full = f"{origin}.{alias.name}"
                    if full in known:
                        targets.append(full)
            for t in targets:
                if t.startswith("elbow_jax"):
                    r = _resolve(t, known)
                    if r and r != mod:
                        graph[mod].add(r)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted."""
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def layer_of(mod: str) -> int | None:
    short = mod.removeprefix("elbow_jax").lstrip(".")
    best = None
    for i, names in enumerate(LAYERS):
        for n in names:
            if short == n or short.startswith(n + "."):
                if best is None or len(n) > best[1]:
                    best = (i, len(n))
    return None if best is None else best[0]


def test_the_cycle_finder_finds_a_planted_circle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_circles():
    found = cycles(edges(modules()))
    assert found == [], "import circles: " + "; ".join(" <-> ".join(c) for c in found)


def test_every_module_has_a_layer():
    assert [m for m in modules() if m != "elbow_jax" and layer_of(m) is None] == []


def test_every_import_goes_downward():
    graph = edges(modules())
    upward = [f"{a} -> {b}" for a, bs in graph.items() for b in sorted(bs)
              if a != "elbow_jax" and b != "elbow_jax" and layer_of(b) > layer_of(a)]
    assert upward == []


@pytest.mark.parametrize("low, forbidden", [
    ("elbow_jax.env", ("controllers", "agents", "evaluation", "deploy", "cli")),
    ("elbow_jax.evaluation", ("agents", "cli", "deploy")),
    ("elbow_jax.agents", ("deploy", "evaluation", "cli")),
    ("elbow_jax.controllers", ("agents", "evaluation", "cli")),
])
def test_named_rules(low, forbidden):
    graph = edges(modules())
    bad = [f"{a} -> {b}" for a, bs in graph.items() if a == low or a.startswith(low + ".") for b in bs
           if any(b == f"elbow_jax.{f}" or b.startswith(f"elbow_jax.{f}.") for f in forbidden)]
    assert bad == []


@pytest.mark.parametrize("name", ["runtime.py", "spec_io.py", "safety.py"])
def test_the_numpy_runtime_imports_numpy_the_standard_library_and_its_envelope_only(name):
    tree = ast.parse((ROOT / "deploy" / name).read_text())
    names = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    names |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    names = {n if n.startswith("elbow_jax") else n.split(".")[0] for n in names}
    assert names <= {"numpy", "io", "json", "math", "os", "tempfile", "pathlib", "typing", "__future__",
                     "dataclasses", "zipfile", "sys", "elbow_jax.deploy.safety", "safety",
                     "elbow_jax.deploy.spec_io", "spec_io"}, names


def test_top_level_has_at_most_twelve_entries():
    entries = [p.name for p in ROOT.iterdir() if p.name != "__pycache__"]
    assert len(entries) <= 12, sorted(entries)
