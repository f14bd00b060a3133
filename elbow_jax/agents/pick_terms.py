"""Margins on the reference of pid_mlp's in-scan best pick (``HParams.pick_ref``, the tuned PID's terms on the pick's
batch: :func:`elbow_jax.agents.hybrid.reference_terms`).

The pick (:func:`elbow_jax.agents.evaluation.family_batch`'s ``hf``) charges each family ``SHORTFALL_WEIGHT`` times
its shortfall in log against the reference's log median RMS after 2 s (row 0) and log median share of torque power
above the cutoff (row 1). :func:`elbow_jax.agents.hybrid.lower_reference_share` lowers row 1 (a margin on the
share); :func:`lower_reference_rms` here lowers row 0, a margin on the RMS: with ``rms_factor`` F < 1 the pick
charges a family whose median RMS on the batch exceeds F times the reference's, so it prefers iterates that beat
the reference's RMS by a margin, which the batch's noise against the suite's held-out episodes may then keep.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def lower_reference_rms(ref, rms_factor: float):
    """``ref`` (a (2, n_families) reference of log median RMS and log median share) with its RMS lowered by
    ``rms_factor`` (in (0, 1], else ``ValueError``): ``log(rms_factor)`` added to the first row, on every family;
    ``ref`` itself (the same object) at 1, so the default pick is unchanged bit for bit."""
    if not 0.0 < rms_factor <= 1.0:  # also refuses nan
        raise ValueError(f"the reference's rms_factor must be within (0, 1], got {rms_factor!r}")
    return ref if rms_factor == 1.0 else ref.at[0].add(jnp.float32(np.log(rms_factor)))
