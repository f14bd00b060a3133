"""Sweep a hyperparameter grid of DQN runs in one vmapped, sharded call: ``python sweep.py --help``.

A thin front for :mod:`elbow_jax.cli.sweep` (the same as ``python -m elbow_jax.cli.sweep``).
It runs the module as ``__main__`` so that, on CPU, the host device count is
set before JAX is imported.
"""

import runpy

if __name__ == "__main__":
    runpy.run_module("elbow_jax.cli.sweep", run_name="__main__", alter_sys=True)
