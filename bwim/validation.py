"""Small checks shared by the parameter dataclasses: each error names the field and the value."""
from __future__ import annotations

import math

import numpy as np

SHOWN_LENGTH = 80
"""About how many characters of a value an error message shows (:func:`shorten`)."""


def shorten(text: str, limit: int = SHOWN_LENGTH) -> str:
    """``text`` cut to about ``limit`` characters for a message, its start and end kept.

    An error echoes the value it refuses, and that value may be a 1 MB ``road.profile`` string,
    a list of a million numbers or a 5000-character path: past ``limit`` characters the middle
    is replaced by ``... (N characters) ...`` so the message stays one readable line and still
    shows what kind of value it was.
    """
    text = str(text)
    if len(text) <= limit:
        return text
    keep = max(limit - 24, 12)
    head, tail = keep * 2 // 3, keep - keep * 2 // 3
    return f"{text[:head]}... ({len(text)} characters) ...{text[-tail:]}"


def shown(value, limit: int = SHOWN_LENGTH) -> str:
    """``repr(value)`` shortened by :func:`shorten`: how a message shows the value it refuses."""
    return shorten(repr(value), limit)


def check_finite(name: str, value) -> float:
    # float("3") and float(True) would succeed: a string or a boolean is a wrong type, not a number
    if isinstance(value, (str, bytes, bool, np.bool_)):
        raise ValueError(f"{name} must be a number, got {shown(value)}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {shown(value)}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {shown(value)}")
    return v


def check_positive(name: str, value) -> float:
    v = check_finite(name, value)
    if v <= 0:
        raise ValueError(f"{name} must be positive, got {shown(value)}")
    return v


def check_nonnegative(name: str, value) -> float:
    v = check_finite(name, value)
    if v < 0:
        raise ValueError(f"{name} must be non-negative, got {shown(value)}")
    return v


def check_finite_array(name: str, values) -> np.ndarray:
    try:
        arr = np.asarray(values)
    except (TypeError, ValueError):  # ragged nesting
        raise ValueError(f"{name} must be numbers, got {shown(values)}") from None
    # only integer and real entries: strings ("1.5"), booleans and None are wrong types
    if arr.dtype.kind not in "iuf":
        raise ValueError(f"{name} must be numbers, got {shown(values)}")
    arr = arr.astype(float)
    if not np.all(np.isfinite(arr)):
        bad = arr[~np.isfinite(arr)]
        raise ValueError(f"{name} must be finite, got {shown(bad.tolist()[:5])} in {shown(values)}")
    return arr


def check_length(name: str, values, n: int) -> np.ndarray:
    arr = check_finite_array(name, values)
    if arr.ndim != 1 or arr.size != n:
        raise ValueError(f"{name} must have {n} values, got {arr.size}: {shown(values)}")
    return arr


def check_count(name: str, value, minimum: int = 0) -> int:
    """``value`` as an int: a whole number (``3`` or ``3.0``, not ``True``) of at least ``minimum``."""
    try:
        whole = not isinstance(value, bool) and int(value) == value and value >= minimum
    except (TypeError, ValueError, OverflowError):
        whole = False
    if not whole:
        kind = "non-negative" if minimum == 0 else "positive" if minimum == 1 else f">= {minimum}"
        raise ValueError(f"{name} must be a {kind} integer, got {shown(value)}")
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


def check_input_file(path, label: str) -> None:
    """An input file must exist and be a file: FileNotFoundError or ValueError naming ``label``
    (the file's kind and its shortened path), so CSV and TOML readers refuse alike."""
    if not path.exists():
        raise FileNotFoundError(f"{label} does not exist")
    if path.is_dir():
        raise ValueError(f"{label} is a folder, not a file")
