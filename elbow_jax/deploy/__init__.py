"""Deployment: the NumPy runtime (:mod:`~elbow_jax.deploy.runtime`, re-exported here; NumPy alone) and the spec it
runs (:mod:`~elbow_jax.deploy.spec_io`: format, validation, ``.npz``; the envelope in :mod:`~elbow_jax.deploy.safety`), the exporters
to NumPy, ONNX and C (:mod:`~elbow_jax.deploy.export`, :mod:`~elbow_jax.deploy.c`) and their verification
(:mod:`~elbow_jax.deploy.verify`).

Importing this package imports only NumPy: the exporters (jax, onnx) load when their module is imported.
"""

from elbow_jax.deploy.runtime import (  # noqa: F401
    ACTIVATIONS, FORMAT, HEADS, Controller, spec_from_npz, spec_to_npz, validate_spec,
)
