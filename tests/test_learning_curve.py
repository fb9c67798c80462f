"""The learning-curve smoothing of ``runfolder.learning_curve`` against hand-computed values."""

import numpy as np

from trafjax.runfolder import trailing_mean


def test_trailing_mean_by_hand():
    curves = np.array([[1.0, 3.0, 5.0, 7.0], [np.nan, 2.0, np.nan, 6.0]])
    got = trailing_mean(curves, 2)
    # row 0: 1, (1+3)/2, (3+5)/2, (5+7)/2; row 1: a NaN window stays NaN, NaNs are skipped
    np.testing.assert_allclose(got, [[1.0, 2.0, 4.0, 6.0], [np.nan, 2.0, 2.0, 6.0]])
    np.testing.assert_array_equal(trailing_mean(curves, 1), curves)
    np.testing.assert_allclose(trailing_mean(curves[:1], 10), [[1.0, 2.0, 3.0, 4.0]])
