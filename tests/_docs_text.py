"""The documentation's quoted text, for the tests that keep it true (tests/test_docs_names.py, test_docs_commands.py).

The pages read: every ``docs/**/*.md``, ``README.md`` and ``benchmarks/README.md`` (and, for the commands, the
shell scripts under ``docs/``). Each is cut into
:class:`Snippet`\\ s, each with its file and line: the inline code spans of the prose (a span may run over a line
break inside its paragraph, as Markdown allows), the lines of the fenced code blocks (with their language), and the
indented (4-space) lines of the prose, which Markdown renders as code when they follow a blank line. A block line
ending in ``\\`` is joined with the next ones (a shell continuation). Standard library only.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FENCE = re.compile(r"^\s*(`{3,}|~{3,})\s*([\w+-]*)")
SPAN = re.compile(r"(?<!`)(`+)(?!`)(.+?)(?<!`)\1(?!`)", re.S)


@dataclasses.dataclass(frozen=True)
class Snippet:
    """One piece of quoted text: ``kind`` is ``"inline"`` (a code span), ``"block"`` (a fenced block's line, ``lang``
    its language) or ``"indented"`` (an indented prose line); ``line`` is 1-based, where the text starts."""

    path: Path
    line: int
    kind: str
    text: str
    lang: str = ""

    @property
    def where(self) -> str:
        return f"{self.path.relative_to(ROOT)}:{self.line}"


def doc_files() -> list[Path]:
    """The Markdown files the documentation tests read, in a stable order."""
    return sorted((ROOT / "docs").rglob("*.md")) + [ROOT / "README.md", ROOT / "benchmarks" / "README.md"]


def _joined(lines: list[tuple[int, str]]) -> list[tuple[int, str]]:
    """Shell continuations (a trailing backslash) joined into one logical line, numbered by its first line."""
    out, pending, start = [], "", 0
    for number, text in lines:
        if not pending:
            start = number
        if text.rstrip().endswith("\\"):
            pending += text.rstrip()[:-1] + " "
            continue
        out.append((start, pending + text))
        pending = ""
    if pending:
        out.append((start, pending))
    return out


def snippets(path: Path) -> list[Snippet]:
    """Every snippet of one Markdown file (see the module docstring)."""
    out: list[Snippet] = []
    fence, lang, block, prose = None, "", [], []
    for number, text in enumerate(path.read_text().splitlines(), 1):
        opened = FENCE.match(text)
        if fence is None and opened:
            fence, lang, block = opened.group(1), opened.group(2).lower(), []
            prose.append((number, ""))  # a block ends the paragraph before it
            continue
        if fence is not None:
            if text.strip().startswith(fence) and not text.strip().strip(fence[0]):
                out += [Snippet(path, n, "block", t.strip(), lang) for n, t in _joined(block)]
                fence = None
                prose.append((number, ""))
            else:
                block.append((number, text))
            continue
        prose.append((number, text))
    indented, previous_blank = [], True
    for number, text in prose:
        if text.startswith("    ") and text.strip() and (previous_blank or indented):
            indented.append((number, text))
        elif indented:
            out += [Snippet(path, n, "indented", t.strip()) for n, t in _joined(indented)]
            indented = []
        previous_blank = not text.strip()
    out += [Snippet(path, n, "indented", t.strip()) for n, t in _joined(indented)]
    paragraph: list[tuple[int, str]] = []
    for number, text in prose + [(0, "")]:
        if text.strip():
            paragraph.append((number, text))
            continue
        if paragraph:
            body = "\n".join(t for _, t in paragraph)
            for found in SPAN.finditer(body):
                line = paragraph[body.count("\n", 0, found.start())][0]
                out.append(Snippet(path, line, "inline", " ".join(found.group(2).split())))
        paragraph = []
    return sorted(out, key=lambda s: (s.line, s.kind))


def all_snippets() -> list[Snippet]:
    """The snippets of every file of :func:`doc_files`."""
    return [s for path in doc_files() for s in snippets(path)]


def shell_files() -> list[Path]:
    """The documentation's shell scripts (``docs/regenerate.sh``: the commands behind the site's run figures)."""
    return sorted((ROOT / "docs").rglob("*.sh"))


def shell_snippets(path: Path) -> list[Snippet]:
    """A shell script's logical lines (continuations joined), each a ``"block"`` snippet of language ``bash``."""
    lines = [(n, t) for n, t in enumerate(path.read_text().splitlines(), 1) if t.strip()]
    return [Snippet(path, n, "block", t.strip(), "bash") for n, t in _joined(lines)]
