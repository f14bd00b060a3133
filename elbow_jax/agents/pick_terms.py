"""Margins on the reference of pid_mlp's in-scan best pick (``HParams.pick_ref``, the tuned PID's terms on the pick's
batch: :func:`elbow_jax.agents.hybrid.reference_terms`).

The pick (:func:`elbow_jax.agents.evaluation.family_batch`'s ``hf``) charges each family ``SHORTFALL_WEIGHT`` times
its shortfall in log against the reference's log median RMS after 2 s (row 0) and log median share of torque power
above the cutoff (row 1). :func:`lower_reference_row` lowers either: :func:`lower_reference_share` row 1 (a margin
on the share; re-exported by :mod:`elbow_jax.agents.hybrid`), :func:`lower_reference_rms` row 0, a margin on the RMS:
with ``rms_factor`` F < 1 the pick charges a family whose median RMS on the batch exceeds F times the reference's, so
it prefers iterates that beat the reference's RMS by a margin, which the batch's noise against the suite's held-out
episodes may then keep.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


ROW_FACTORS = ("rms_factor", "share_factor")  # the factor's name per row of the reference, for the error message


def lower_reference_row(reference, row: int, factor: float):
    """``reference`` (a (2, n_families) reference of log median RMS and log median share) with row ``row`` (0: the
    RMS, 1: the share) lowered by ``factor`` (in (0, 1], else ``ValueError`` naming :data:`ROW_FACTORS`' entry):
    ``log(factor)`` (float32) added to that row, on every family; ``reference`` itself (the same object) at 1, so the
    default pick is unchanged bit for bit."""
    if not 0.0 < factor <= 1.0:  # also refuses nan
        raise ValueError(f"the reference's {ROW_FACTORS[row]} must be within (0, 1], got {factor!r}")
    return reference if factor == 1.0 else reference.at[row].add(jnp.float32(np.log(factor)))


def lower_reference_rms(ref, rms_factor: float):
    """:func:`lower_reference_row` on row 0: the reference's RMS times ``rms_factor`` (exo.py --pick-ref-rms-factor)."""
    return lower_reference_row(ref, 0, rms_factor)


def lower_reference_share(ref, share_factor: float):
    """:func:`lower_reference_row` on row 1: the reference's share of power above the cutoff times ``share_factor``
    (exo.py --pick-ref-hf-factor; :func:`elbow_jax.agents.hybrid.reference_terms`' ``share_factor``)."""
    return lower_reference_row(ref, 1, share_factor)
