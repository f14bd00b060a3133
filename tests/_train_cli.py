"""``train.py`` in the test process: the training programs are built once per config for the whole worker (with the
compilation cache on, ``elbow_jax.cli.program_store`` keeps them compiled in memory; off, ``cli.training._programs``
keeps the traces), where a subprocess pays the interpreter, JAX's import and every trace or load again."""

from __future__ import annotations

import contextlib
import io
import os

from elbow_jax.cli import train as train_cli


def run_train(argv) -> tuple[int, str, str]:
    """``train.py argv`` in this process: ``(exit status, stdout, stderr)``.

    It uses the session's compilation cache (conftest's ``ELBOW_JAX_CACHE_DIR``); without one, ``''`` for the
    call, so that the run leaves this process's JAX cache settings alone.
    """
    out, err = io.StringIO(), io.StringIO()
    had = "ELBOW_JAX_CACHE_DIR" in os.environ
    os.environ.setdefault("ELBOW_JAX_CACHE_DIR", "")
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            status = train_cli.main(list(argv))
    finally:
        if not had:
            os.environ.pop("ELBOW_JAX_CACHE_DIR", None)
    return status, out.getvalue(), err.getvalue()
