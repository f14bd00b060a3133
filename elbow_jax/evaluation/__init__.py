"""Evaluation of any :class:`~elbow_jax.env.evaluate.Policy`: the paper comparison (:mod:`~elbow_jax.evaluation.compare`),
the studies (:mod:`~elbow_jax.evaluation.studies`), the rehabilitation suite (:mod:`~elbow_jax.evaluation.rehab`),
statistics (:mod:`~elbow_jax.evaluation.stats`) and every figure (:mod:`~elbow_jax.evaluation.plots`).

It knows policies and envs, never the learners that made them. The greedy rollout and the tracking metrics
live one level down, in :mod:`elbow_jax.env.evaluate`, and are re-exported here.
"""

from elbow_jax.env.evaluate import DEFAULT_BAND_RAD, Policy, evaluate, metrics, rollout, stateless  # noqa: F401
