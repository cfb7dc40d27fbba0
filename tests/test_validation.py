"""bwim.validation: the shared checks name the field and the value."""
import numpy as np
import pytest

from bwim.validation import check_count, covers_interval


@pytest.mark.parametrize("value, expected", [(0, 0), (3, 3), (3.0, 3), (np.int64(7), 7)])
def test_check_count_accepts_whole_numbers(value, expected):
    assert check_count("identification.modes", value) == expected
    assert type(check_count("identification.modes", value)) is int


@pytest.mark.parametrize("value", [-1, 2.5, True, None, "3", float("nan")])
def test_check_count_rejects_naming_the_field_and_the_value(value):
    with pytest.raises(ValueError, match=r"identification\.modes must be a non-negative integer, got"):
        check_count("identification.modes", value)


def test_check_count_minimum_one_says_positive():
    with pytest.raises(ValueError, match="window must be a positive integer, got 0"):
        check_count("window", 0, minimum=1)


def test_covers_interval_allows_one_sample_of_slack_at_each_end():
    t = np.arange(0.0, 1.0001, 0.01)               # 0 .. 1 s every 10 ms
    assert covers_interval(t, 0.0, 1.0)
    assert covers_interval(t, -0.01, 1.01)         # one interval beyond either end
    assert not covers_interval(t, -0.03, 1.0)      # starts too late
    assert not covers_interval(t, 0.0, 1.03)       # ends too early
