"""The Python API: the same path the command line takes.

``load_problem(path)`` -> ``simulate(problem)`` -> :class:`~bwim.record.Record` ->
``identify(problem, record, method=...)`` -> :class:`~bwim.estimate.Estimate`.
"""
from __future__ import annotations

from bwim.estimate import Estimate
from bwim.problem import Problem
from bwim.record import Record

METHODS = ("static", "dp", "dp-usc", "mhe")


def simulate(problem: Problem, progress=None) -> Record:
    """Simulate the problem's crossing and measure it (Sections 3.2.5 and 3.3).

    A second call with a problem of the same structure reuses the built CasADi graph.
    ``progress(done, total)`` is called as the crossing advances, if given.
    """
    from bwim.model.interaction import simulate_crossing
    from bwim.model.measurement import measure

    return measure(problem, simulate_crossing(problem, progress=progress))


def identify(problem: Problem, record: Record, method: str = "static", **options) -> Estimate:
    """Identify the axle weights (and loads) of the problem's vehicle from ``record``.

    Parameters
    ----------
    method : "static" (Method I, Section 3.4.1), "dp" or "dp-usc" (Method II, Section 3.4.2),
        "mhe" (moving-horizon Method II).
    options : passed to the estimator (``solver``, ``influence_lines``, ``regularization``, ...).
    """
    if method not in METHODS:
        raise ValueError(f"identify: method must be one of {', '.join(METHODS)}, got {method!r}")
    if method == "static":
        from bwim.estimators.static import identify_static

        return identify_static(problem, record, **options)
    if method in ("dp", "dp-usc"):
        from bwim.estimators.dp import identify_dp

        return identify_dp(problem, record, usc=(method == "dp-usc"), **options)
    from bwim.estimators.mhe import identify_mhe

    return identify_mhe(problem, record, **options)
