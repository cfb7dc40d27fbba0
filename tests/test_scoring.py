"""bwim.scoring: the scores of an estimate against a truth (Eqs. 3.86-3.88)."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from bwim.scoring import (estimate_load_errors, group_error_percent, load_error_percent, on_times,
                          weight_error_percent)


def test_group_error_is_the_weight_error_of_the_group_sums():
    est, true = np.array([100.0, 52.0, 48.0]), np.array([100.0, 50.0, 40.0])
    np.testing.assert_allclose(group_error_percent(est, true, [(0,), (1, 2)]), [0.0, 100 * 10 / 90])
    # the whole vehicle as one group is the gross error of Eq. 3.88
    np.testing.assert_allclose(group_error_percent(est, true, [(0, 1, 2)]), weight_error_percent(est, true)[-1:])


def test_on_times_interpolates_and_keeps_values_on_the_same_times():
    t = np.array([0.0, 1.0, 2.0])
    v = np.array([[0.0, 10.0], [2.0, 20.0], [4.0, 30.0]])
    assert on_times(t, v, t.copy()) is v
    np.testing.assert_allclose(on_times(t, v, np.array([0.5, 1.5])), [[1.0, 15.0], [3.0, 25.0]])


def test_load_errors_use_the_estimate_times_and_skip_samples_without_a_load():
    truth = SimpleNamespace(t=np.array([0.0, 1.0, 2.0, 3.0]), axle_forces=np.array([[10.0], [20.0], [30.0], [40.0]]))
    loads = np.array([[np.nan], [22.0], [27.0]])
    est = SimpleNamespace(loads=loads, t=np.array([0.5, 1.5, 2.5]))
    expected = load_error_percent(loads[1:], np.array([[25.0], [35.0]]))
    np.testing.assert_allclose(estimate_load_errors(est, truth), expected)
    assert estimate_load_errors(SimpleNamespace(loads=None, t=None), truth) is None
