"""Small checks shared by the parameter dataclasses: each error names the field and the value."""
from __future__ import annotations

import math

import numpy as np


def check_finite(name: str, value) -> float:
    # float("3") and float(True) would succeed: a string or a boolean is a wrong type, not a number
    if isinstance(value, (str, bytes, bool, np.bool_)):
        raise ValueError(f"{name} must be a number, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return v


def check_positive(name: str, value) -> float:
    v = check_finite(name, value)
    if v <= 0:
        raise ValueError(f"{name} must be positive, got {value!r}")
    return v


def check_nonnegative(name: str, value) -> float:
    v = check_finite(name, value)
    if v < 0:
        raise ValueError(f"{name} must be non-negative, got {value!r}")
    return v


def check_finite_array(name: str, values) -> np.ndarray:
    try:
        arr = np.asarray(values)
    except (TypeError, ValueError):  # ragged nesting
        raise ValueError(f"{name} must be numbers, got {values!r}") from None
    # only integer and real entries: strings ("1.5"), booleans and None are wrong types
    if arr.dtype.kind not in "iuf":
        raise ValueError(f"{name} must be numbers, got {values!r}")
    arr = arr.astype(float)
    if not np.all(np.isfinite(arr)):
        bad = arr[~np.isfinite(arr)]
        raise ValueError(f"{name} must be finite, got {bad.tolist()[:5]} in {values!r}")
    return arr


def check_length(name: str, values, n: int) -> np.ndarray:
    arr = check_finite_array(name, values)
    if arr.ndim != 1 or arr.size != n:
        raise ValueError(f"{name} must have {n} values, got {arr.size}: {values!r}")
    return arr


def check_count(name: str, value, minimum: int = 0) -> int:
    """``value`` as an int: a whole number (``3`` or ``3.0``, not ``True``) of at least ``minimum``."""
    try:
        whole = not isinstance(value, bool) and int(value) == value and value >= minimum
    except (TypeError, ValueError, OverflowError):
        whole = False
    if not whole:
        kind = "non-negative" if minimum == 0 else "positive" if minimum == 1 else f">= {minimum}"
        raise ValueError(f"{name} must be a {kind} integer, got {value!r}")
    return int(value)


def covers_interval(t, start: float, end: float) -> bool:
    """Whether sample times ``t`` [s] (increasing) span ``[start, end]`` [s].

    One sample interval (the median spacing) of slack is allowed at each end: a record sampled
    every ``dt`` cannot start or end closer to an instant than that.
    """
    t = np.asarray(t, dtype=float)
    slack = float(np.median(np.diff(t))) * (1 + 1e-9)
    return not (t[0] > start + slack or t[-1] < end - slack)


def first_non_increasing(x) -> int | None:
    """The first index ``i`` with ``x[i + 1] <= x[i]`` of a 1-D array, or None when ``x`` increases
    strictly (positions along the span, sample times): the callers word the error for their field."""
    bad = np.flatnonzero(np.diff(np.asarray(x, dtype=float)) <= 0)
    return int(bad[0]) if bad.size else None
