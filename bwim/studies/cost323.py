"""COST 323 accuracy classes of weigh-in-motion systems, in one place.

Source
------
COST 323, *European Specification on Weigh-in-Motion of Road Vehicles*, draft 3.0, EUCO-COST/323/8/99
(1999), reprinted in B. Jacob, E. J. O'Brien, S. Jehaes (eds.), *Weigh-in-Motion of Road Vehicles:
Final Report of the COST 323 Action*, LCPC, Paris (2002); the statistics are those of B. Jacob,
"Assessment of the accuracy and classification of weigh-in-motion systems, Part 1: Statistical
background", Int. J. Heavy Vehicle Systems 7(2/3), 136-152 (2000).  The formulas below are those of
the accuracy-calculation spreadsheet distributed with the specification (as transcribed, cell by
cell, in the open-source ``pywim`` project of OpenWIM, ``estimation/accuracy_calculation/cost323.py``);
the tolerance table is Table 2 of the specification.

Definitions (all errors relative, in %, Eq. 3.88 of the chapter: ``100 (N_hat - N) / N``)
------------------------------------------------------------------------------------------
**Tolerances** ``delta`` [%] (half-width of the centred confidence interval ``[-delta, +delta]``)
per class and criterion, :data:`TOLERANCES`::

    class        A(5)  B+(7)  B(10)  C(15)  D+(20)  D(25)  E(30)
    gross weight   5      7     10     15     20     25     30
    axle group     7     10     13     18     23     28     33
    single axle    8     11     15     20     25     30     36
    axle of group 10     14     20     25     30     35     41

(E has no fixed tolerance in the specification's table, "> D(25)"; E(30) is the next class of the
spreadsheet, whose interpolation rules give 33, 36, 41 for the other criteria.)

**Minimum level of confidence** ``pi0`` of ``[-delta, +delta]`` for a sample of ``n`` results,
by the specification's normal approximation (:func:`pi0`)::

    pi0 = 2 Phi( u_inf / f_env  -  t_{n-1, 0.975} / sqrt(n) ) - 1

with ``Phi`` the standard normal CDF, ``t_{n-1, 0.975}`` the two-sided 95 % Student quantile, and
``u_inf`` = 2.675 (r1 full repeatability), 2.36 (r2 extended repeatability), 2.155 (RI limited
reproducibility), 2.00 (RII full reproducibility) for the test conditions, ``f_env`` = 1.00 (I
environmental repeatability), 1.05 (II limited), 1.10 (III full environmental reproducibility).
For n -> infinity and RII/I, pi0 -> 2 Phi(2) - 1 = 95.4 %; for n = 10 and r1/I, pi0 = 95.0 %.

**Level of confidence of the sample** in ``[-delta, +delta]`` (:func:`confidence_level`), from its
mean ``m`` and standard deviation ``s`` with ``nu = n - 1`` and ``T_nu`` the Student CDF::

    pi(delta) = T_nu( (delta - m)/s - t_{n-1,0.975}/sqrt(n) ) + T_nu( (delta + m)/s - t_{n-1,0.975}/sqrt(n) ) - 1

A criterion is **accepted** in a class when ``pi(delta_class) >= pi0``; ``delta_min`` solves
``pi(delta_min) = pi0``, and the class reached is the best one whose tolerance is at least
``delta_min`` (:func:`classify`).  A system's class is the worst of its criteria's.
"""
from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np
from scipy import optimize, stats

CLASSES = ("A(5)", "B+(7)", "B(10)", "C(15)", "D+(20)", "D(25)", "E(30)")
"""Accuracy classes, best first."""

CRITERIA = ("gross", "group", "single", "axle_of_group")
"""Criteria: gross weight, group of axles (the group's sum), single axle (an axle not in a group),
axle of a group (one axle inside a tandem/tridem)."""

CRITERION_NAMES = {"gross": "gross weight", "group": "group of axles", "single": "single axle",
                   "axle_of_group": "axle of a group"}

TOLERANCES = {
    "gross":         (5.0, 7.0, 10.0, 15.0, 20.0, 25.0, 30.0),
    "group":         (7.0, 10.0, 13.0, 18.0, 23.0, 28.0, 33.0),
    "single":        (8.0, 11.0, 15.0, 20.0, 25.0, 30.0, 36.0),
    "axle_of_group": (10.0, 14.0, 20.0, 25.0, 30.0, 35.0, 41.0),
}
"""delta [%] per criterion, one a class of :data:`CLASSES` (COST 323 Table 2; E(30) from the
specification's spreadsheet)."""

TEST_CONDITIONS = {"r1": 2.675, "r2": 2.36, "RI": 2.155, "RII": 2.0}
"""u_inf of the test conditions: r1 full repeatability (one vehicle, many runs), r2 extended
repeatability (a few vehicles), RI limited reproducibility (a few vehicles, several loads and
speeds), RII full reproducibility (a sample of the traffic flow)."""

ENVIRONMENTS = {"I": 1.0, "II": 1.05, "III": 1.10}
"""f_env of the environmental conditions: I repeatability (a short test), II limited
reproducibility (some weeks), III full reproducibility (a year, all seasons)."""

CONFIDENCE = 0.95
"""1 - alpha of the Student quantile t_{n-1, 0.975} (two-sided 95 %)."""

NOT_CLASSIFIED = "worse than E(30)"


def _check_conditions(test_conditions: str, environment: str) -> None:
    if test_conditions not in TEST_CONDITIONS:
        raise ValueError(f"cost323.test_conditions must be one of {', '.join(TEST_CONDITIONS)}, "
                         f"got {test_conditions!r}")
    if environment not in ENVIRONMENTS:
        raise ValueError(f"cost323.environment must be one of {', '.join(ENVIRONMENTS)}, "
                         f"got {environment!r}")


def _t_factor(n: int) -> float:
    """t_{n-1, 0.975} / sqrt(n)."""
    return float(stats.t.ppf(0.5 + CONFIDENCE / 2, n - 1)) / math.sqrt(n)


def pi0(n: int, test_conditions: str = "RII", environment: str = "I") -> float:
    """Minimum level of confidence pi0 (a fraction) for ``n`` results (COST 323; module docstring).

    Parameters
    ----------
    n : int
        Sample size (>= 2).
    test_conditions : {"r1", "r2", "RI", "RII"}
    environment : {"I", "II", "III"}
    """
    if isinstance(n, bool) or int(n) != n or n < 2:
        raise ValueError(f"cost323: the sample size n must be an integer >= 2, got {n!r}")
    _check_conditions(test_conditions, environment)
    u = TEST_CONDITIONS[test_conditions] / ENVIRONMENTS[environment]
    return float(2.0 * stats.norm.cdf(u - _t_factor(int(n))) - 1.0)


def confidence_level(delta: float, mean: float, std: float, n: int) -> float:
    """pi(delta): level of confidence of ``[-delta, +delta]`` [%] for a sample of ``n`` relative
    errors with mean ``mean`` and standard deviation ``std`` [%] (COST 323; module docstring)."""
    if std <= 0:
        return 1.0 if abs(mean) <= delta else 0.0
    k = _t_factor(n)
    nu = n - 1
    return float(stats.t.cdf((delta - mean) / std - k, nu) + stats.t.cdf((delta + mean) / std - k, nu) - 1.0)


def delta_min(mean: float, std: float, n: int, level: float) -> float:
    """The tolerance [%] at which the sample's level of confidence equals ``level`` (pi0)."""
    if std <= 0:
        return abs(mean)
    f = lambda d: confidence_level(d, mean, std, n) - level  # noqa: E731 (increasing in d)
    if f(0.0) >= 0:                  # tiny samples: pi0 <= pi(0), any tolerance is accepted
        return 0.0
    hi = abs(mean) + std
    while f(hi) < 0:
        hi *= 2.0
    return float(optimize.brentq(f, 0.0, hi, xtol=1e-10))


@dataclass(frozen=True)
class CriterionResult:
    """The COST 323 assessment of one criterion for one sample.

    Attributes
    ----------
    criterion : one of :data:`CRITERIA`.
    n, mean, std : sample size and the errors' mean and standard deviation [%].
    pi0 : minimum level of confidence (fraction).
    delta_min : tolerance at which the level of confidence is exactly pi0 [%].
    cls : best class accepted (a name of :data:`CLASSES`, or :data:`NOT_CLASSIFIED`).
    delta : that class's tolerance for this criterion [%] (NaN if not classified).
    pi : level of confidence of the sample in ``[-delta, +delta]`` (fraction).
    """

    criterion: str
    n: int
    mean: float
    std: float
    pi0: float
    delta_min: float
    cls: str
    delta: float
    pi: float


def classify(errors, criterion: str = "gross", test_conditions: str = "RII",
             environment: str = "I") -> CriterionResult:
    """The COST 323 class a sample of relative errors [%] reaches for one criterion.

    Parameters
    ----------
    errors : sequence of float
        Relative errors (WIM - static) / static * 100 (Eq. 3.88); NaN entries are left out.
    criterion : one of :data:`CRITERIA`.
    test_conditions, environment : see :func:`pi0`.
    """
    if criterion not in TOLERANCES:
        raise ValueError(f"cost323: criterion must be one of {', '.join(CRITERIA)}, got {criterion!r}")
    _check_conditions(test_conditions, environment)
    e = np.asarray(errors, dtype=float).ravel()
    e = e[np.isfinite(e)]
    if e.size < 2:
        raise ValueError(f"cost323: {CRITERION_NAMES[criterion]} needs at least 2 finite errors, got {e.size}")
    n = int(e.size)
    m, s = float(e.mean()), float(e.std(ddof=1))
    level = pi0(n, test_conditions, environment)
    dmin = delta_min(m, s, n, level)
    for name, delta in zip(CLASSES, TOLERANCES[criterion]):
        if confidence_level(delta, m, s, n) >= level:
            return CriterionResult(criterion, n, m, s, level, dmin, name, delta,
                                   confidence_level(delta, m, s, n))
    return CriterionResult(criterion, n, m, s, level, dmin, NOT_CLASSIFIED, math.nan, math.nan)


def worst_class(classes) -> str:
    """The worst of several class names (a system's class is that of its worst criterion)."""
    order = {c: i for i, c in enumerate(CLASSES + (NOT_CLASSIFIED,))}
    classes = list(classes)
    if not classes:
        raise ValueError("cost323: worst_class needs at least one class")
    for c in classes:
        if c not in order:
            raise ValueError(f"cost323: unknown class {c!r}")
    return max(classes, key=order.__getitem__)


def tolerance_table_markdown() -> str:
    """The tolerance table (:data:`TOLERANCES`) as Markdown."""
    lines = ["| criterion | " + " | ".join(CLASSES) + " |", "|---|" + "---|" * len(CLASSES)]
    for c in CRITERIA:
        lines.append(f"| {CRITERION_NAMES[c]} | " + " | ".join(f"{d:g}" for d in TOLERANCES[c]) + " |")
    return "\n".join(lines)


def definition_markdown(test_conditions: str = "RII", environment: str = "I") -> str:
    """What the classes mean and how pi0 is computed, for reports (one source: this module)."""
    _check_conditions(test_conditions, environment)
    u = TEST_CONDITIONS[test_conditions]
    f = ENVIRONMENTS[environment]
    return "\n".join([
        "Classes and tolerances delta [%] of COST 323 (European specification on WIM, 1999/2002, "
        "Table 2; E(30) from the specification's accuracy spreadsheet):",
        "",
        tolerance_table_markdown(),
        "",
        f"Test conditions **{test_conditions}**, environment **{environment}**: minimum level of "
        f"confidence `pi0 = 2 Phi({u:g} / {f:g} - t(n-1, 0.975) / sqrt(n)) - 1` (the specification's "
        "normal approximation). A criterion is accepted in a class when the level of confidence of "
        "the sample in `[-delta, +delta]`, `pi = T(n-1)((delta - m)/s - t/sqrt(n)) + "
        "T(n-1)((delta + m)/s - t/sqrt(n)) - 1` (m, s: mean and standard deviation of the relative "
        "errors, Eq. 3.88), is at least `pi0`; `delta_min` is the tolerance where `pi = pi0`.",
    ])
