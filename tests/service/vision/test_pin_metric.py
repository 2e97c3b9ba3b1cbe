"""Helpers of the metric pin check (service/vision/pins/metric.py, stations.py) against their plain numpy meaning."""

import numpy as np

from service.vision.pins.metric import _medians_of_the_others
from service.vision.pins.stations import row_medians


def test_medians_of_the_others_are_the_medians_without_each_entry():
    rng = np.random.default_rng(5)
    for n in range(2, 14):
        for _ in range(20):
            x = np.round(rng.normal(size=n), 1)  # ties included
            expected = [np.median(np.delete(x, k)) for k in range(n)]
            np.testing.assert_array_equal(_medians_of_the_others(x), expected)


def test_row_medians_skip_what_is_not_finite():
    y = np.array([[1.0, np.nan, 3.0, 2.0], [np.inf, 5.0, np.nan, np.nan], [np.nan] * 4])
    finite = np.isfinite(y)
    np.testing.assert_array_equal(row_medians(y, finite)[:, 0], [2.0, 5.0, 0.0])
