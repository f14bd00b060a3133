"""The documentation site builds with ``mkdocs build --strict``: a broken link, a missing page or an API reference
that cannot be generated from the docstrings fails it."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_every_api_page_names_a_package_of_the_library():
    import importlib

    pages = sorted((ROOT / "docs" / "api").glob("*.md"))
    assert pages
    for page in pages:
        importlib.import_module(f"elbow_jax.{page.stem}")
        assert f"::: elbow_jax.{page.stem}" in page.read_text()
    packages = {p.name for p in (ROOT / "elbow_jax").iterdir() if (p / "__init__.py").is_file()} | {"io"}
    assert packages <= {p.stem for p in pages}


@pytest.mark.slow
def test_the_site_builds_strict(tmp_path):
    pytest.importorskip("mkdocs")
    pytest.importorskip("mkdocstrings")
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-q", "-d", str(tmp_path / "site")],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (tmp_path / "site" / "api" / "env" / "index.html").is_file()
    assert "elbow_jax.env.evaluate.rollout" in (tmp_path / "site" / "api" / "env" / "index.html").read_text()
