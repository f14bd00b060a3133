"""Every notebook in notebooks/ runs top to bottom on a fresh kernel (small sizes: ELBOW_NB_FAST=1)."""

import json
import os
import sys
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
ipykernel_kernelspec = pytest.importorskip("ipykernel.kernelspec")

NOTEBOOK_DIR = Path(__file__).resolve().parents[1] / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))
KERNEL_NAME = "elbow-jax-test"


@pytest.fixture(scope="module")
def jupyter_path(tmp_path_factory):
    """A kernelspec directory whose python3 kernel is this interpreter (whatever venv runs the tests)."""
    root = tmp_path_factory.mktemp("jupyter")
    spec_dir = Path(ipykernel_kernelspec.write_kernel_spec(root / "kernels" / KERNEL_NAME))
    spec = json.loads((spec_dir / "kernel.json").read_text())
    assert spec["argv"][0] == sys.executable
    return root


def test_the_notebooks_are_there():
    names = {p.name for p in NOTEBOOKS}
    assert {"01_elbow_model.ipynb", "03_system_identification.ipynb"} <= names, names


def test_notebooks_are_stored_without_outputs_and_match_their_sources():
    for path in NOTEBOOKS:
        nb = nbformat.read(path, as_version=4)
        for cell in nb.cells:
            if cell.cell_type == "code":
                assert cell.outputs == [] and cell.execution_count is None, f"{path.name} has stored outputs"
    sys.path.insert(0, str(NOTEBOOK_DIR))
    try:
        import _build
    finally:
        sys.path.remove(str(NOTEBOOK_DIR))
    for source in sorted(_build.SOURCES.glob("*.py")):
        target = NOTEBOOK_DIR / f"{source.stem}.ipynb"
        assert target.read_text() == _build.build(source), f"{target.name} is stale: run python notebooks/_build.py"


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_runs_top_to_bottom(path, jupyter_path, monkeypatch):
    monkeypatch.setenv("JUPYTER_PATH", str(jupyter_path))
    monkeypatch.setenv("ELBOW_NB_FAST", "1")
    if os.environ.get("JAX_COMPILATION_CACHE_DIR") and os.environ.get("ELBOW_JAX_NB_CACHE_ALL", "1") == "1":
        # the kernel shares the session's cache (the conftest exports its folder) for every program, as the tests
        # do in process, not only for those compiling over JAX's default 1 s: the notebooks' many small eager ops
        monkeypatch.setenv("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
        monkeypatch.setenv("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(nb, kernel_name=KERNEL_NAME, timeout=600, startup_timeout=300,
                                     resources={"metadata": {"path": str(NOTEBOOK_DIR)}})
    client.execute()  # raises CellExecutionError, naming the cell, on the first error
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors
