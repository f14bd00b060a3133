"""agents.pick_terms.lower_reference_row: the one margin on a row of the pick's reference, behind both
``lower_reference_rms`` (row 0) and ``lower_reference_share`` (row 1, re-exported by agents.hybrid)."""

import jax.numpy as jnp
import numpy as np
import pytest

from elbow_jax.agents import hybrid, pick_terms

REF = jnp.asarray([[-5.0, -6.0, -7.0], [-5.2, -5.3, -4.7]], jnp.float32)


@pytest.mark.parametrize("row", [0, 1])
def test_a_row_gets_float32_log_factor_added_the_other_stays(row):
    got = np.asarray(pick_terms.lower_reference_row(REF, row, 0.9))
    want = np.asarray(REF).copy()
    want[row] = want[row] + np.float32(np.log(0.9))  # one float32 addition, the same rounding
    np.testing.assert_array_equal(got, want)
    assert not np.array_equal(got, np.asarray(REF))
    assert pick_terms.lower_reference_row(REF, row, 1.0) is REF


def test_the_two_named_margins_are_its_rows_and_name_their_factor():
    assert hybrid.lower_reference_share is pick_terms.lower_reference_share
    np.testing.assert_array_equal(np.asarray(pick_terms.lower_reference_rms(REF, 0.8)),
                                  np.asarray(pick_terms.lower_reference_row(REF, 0, 0.8)))
    np.testing.assert_array_equal(np.asarray(hybrid.lower_reference_share(REF, 0.8)),
                                  np.asarray(pick_terms.lower_reference_row(REF, 1, 0.8)))
    for row, name in enumerate(("rms_factor", "share_factor")):
        with pytest.raises(ValueError, match=name):
            pick_terms.lower_reference_row(REF, row, 0.0)
