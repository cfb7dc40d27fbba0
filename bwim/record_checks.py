"""What a record must be before an estimator runs on it: one check for the API and the CLI.

:func:`check_record` is called by :func:`bwim.identify` before anything is built or solved, so a
record passed from Python meets the same checks as one read by ``bwim identify`` (which reads the
file, then leaves the record's checks to :func:`bwim.identify`: they run once).
:func:`bwim.io.read_measurements` with a problem runs the same checks on the file it read.

Every error is a ValueError naming the record (``measurements file PATH`` for a record read from
a file, else ``record``), the field and the value.
"""
from __future__ import annotations

import numpy as np

from bwim.validation import covers_interval

MAX_ABS_MOMENT = 1.0e100
"""Largest |moment| a record may hold [N m].  The estimators sum squared moments (Method I's
objective, Method II's residual norms and GCV): a double overflows at 1.8e308, so values of
1e154 and more (over a few samples) make every sum infinite.  Measured on the reference problem:
moments scaled to ~1e300 N m give Ipopt ``Invalid_Number_Detected`` (Method I) and every GCV value
infinite, lambda silently the first grid point and weights of 1e297 N (DP, DP+USC).  Refused
rather than flagged: no estimate can be computed from such numbers.  1e100 leaves room for any
record length and is 90 orders of magnitude above the moments of any bridge (~1e8 N m)."""

METHOD_TWO = ("dp", "dp-usc", "mhe", "lfm")
"""The methods that need a uniformly sampled record of at least 3 samples (the discrete model)."""

UNIFORM_STEP_RTOL = 1e-6
"""Relative spread of the sample intervals a uniform record may have
(as :func:`bwim.model.statespace.uniform_record` checks it)."""


def record_label(record) -> str:
    """How errors name ``record``: ``measurements file PATH`` when it was read from a file
    (:func:`bwim.io.read_measurements` keeps the path in ``info["source"]``), else ``record``."""
    source = (getattr(record, "info", None) or {}).get("source")
    return f"measurements file {source}" if source else "record"


def check_covers_crossing(t, problem, label: str) -> None:
    """Raise ValueError unless ``t`` [s] spans the whole crossing of ``problem``.

    The crossing runs from the first front axle at x = 0 to the last rear axle leaving x = L
    (:attr:`bwim.problem.Problem.time_on_bridge`); one sample interval of slack is allowed at
    each end.
    """
    t = np.asarray(t, dtype=float)
    t_on, t_off = problem.time_on_bridge
    if not covers_interval(t, t_on, t_off):
        starts_late = not covers_interval(t, t_on, float(t[-1]))
        ends_early = not covers_interval(t, float(t[0]), t_off)
        where = ("it starts after the front axle enters and ends before the rear axle leaves"
                 if starts_late and ends_early else
                 "it starts after the front axle enters: is t, or the entry time, offset?" if starts_late else
                 "it ends before the rear axle leaves")
        raise ValueError(
            f"{label}: the record covers t = {t[0]:g}..{t[-1]:g} s but the crossing lasts "
            f"t = {t_on:g}..{t_off:g} s (front axle at x = 0 to the rear axle leaving the "
            f"{problem.bridge.span:g} m span): the record is shorter than the crossing ({where})")


def check_record(problem, record, method: str | None = None, label: str | None = None) -> None:
    """Check ``record`` against ``problem`` (and what ``method`` needs); raise ValueError if unfit.

    Checked: ``t`` a 1-D array of finite, strictly increasing times (at least 2 samples, 3 for
    Method II); ``measured_moments`` of shape (samples, the problem's sensors), finite and at most
    :data:`MAX_ABS_MOMENT` in magnitude; the record covers the whole crossing; for Method II
    (:data:`METHOD_TWO`) a uniform sample interval.  ``label`` names the record in the errors
    (default :func:`record_label`).
    """
    label = record_label(record) if label is None else label
    try:
        t = np.asarray(record.t, dtype=float)
        z = np.asarray(record.measured_moments, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{label}: t and measured_moments must be arrays of numbers") from None
    minimum = 3 if method in METHOD_TWO else 2
    if t.ndim != 1 or t.size < minimum:
        raise ValueError(f"{label}: t must be a 1-D array of at least {minimum} samples"
                         f"{' for Method II' if minimum == 3 else ''}, got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        bad = np.flatnonzero(~np.isfinite(t))
        raise ValueError(f"{label}: t must be finite, got {float(t[bad[0]])!r} at sample {bad[0]}")
    steps = np.diff(t)
    if np.any(steps <= 0):
        i = int(np.argmax(steps <= 0))
        raise ValueError(f"{label}: t must increase strictly, got t = {t[i]:g} then {t[i + 1]:g} s "
                         f"at samples {i}, {i + 1}")
    k = len(problem.sensor_positions)
    if z.ndim != 2 or z.shape[0] != t.size:
        raise ValueError(f"{label}: measured_moments must have shape ({t.size}, {k}) (samples, sensors), "
                         f"got {z.shape}")
    if z.shape[1] != k:
        raise ValueError(f"{label}: {z.shape[1]} moment column(s) (M_1..M_{z.shape[1]}) but the problem has "
                         f"{k} sensor(s) at {list(problem.sensor_positions)} m")
    finite = np.isfinite(z)
    if not finite.all():
        r, c = np.argwhere(~finite)[0]
        raise ValueError(f"{label}: M_{c + 1} at t = {t[r]:g} s is {float(z[r, c])!r}: the moments must be finite "
                         f"({int((~finite).sum())} such value(s))")
    peak = float(np.max(np.abs(z))) if z.size else 0.0
    if peak > MAX_ABS_MOMENT:
        r, c = np.unravel_index(int(np.argmax(np.abs(z))), z.shape)
        raise ValueError(f"{label}: M_{c + 1} at t = {t[r]:g} s is {z[r, c]:.3g} N m, beyond {MAX_ABS_MOMENT:g} "
                         f"N m: squared sums of such moments overflow, no estimate can be computed "
                         f"(the record must be in N m)")
    check_covers_crossing(t, problem, label)
    if method in METHOD_TWO:
        h = float(np.median(steps))
        if not np.all(np.abs(steps - h) <= UNIFORM_STEP_RTOL * h):
            i = int(np.argmax(np.abs(steps - h)))
            raise ValueError(f"{label}: Method II needs a uniformly sampled record, but the sample "
                             f"intervals run from {steps.min():g} to {steps.max():g} s (median {h:g} s; "
                             f"t = {t[i]:g} then {t[i + 1]:g} s at samples {i}, {i + 1})")
