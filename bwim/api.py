"""The Python API: the same path the command line takes.

``load_problem(path)`` -> ``simulate(problem)`` -> :class:`~bwim.record.Record` ->
``identify(problem, record, method=...)`` -> :class:`~bwim.estimate.Estimate`.
"""
from __future__ import annotations

from dataclasses import replace

from bwim.estimate import Estimate
from bwim.estimators.settings import METHODS, resolve
from bwim.problem import Problem
from bwim.record import Record
from bwim.record_checks import check_record
from bwim.estimators.preflight import check_method
from bwim.trust import result_warnings


def simulate(problem: Problem, progress=None) -> Record:
    """Simulate the problem's crossing and measure it (Sections 3.2.5 and 3.3).

    A second call with a problem of the same structure reuses the built CasADi graph.
    ``progress(done, total)`` is called as the crossing advances, if given.  A traffic problem
    (``[traffic]``) gives the whole record, event by event (:func:`bwim.traffic.simulate_traffic`).
    """
    problem.require_passages("simulate")
    if problem.traffic_record is not None:
        from bwim.traffic import simulate_traffic

        return simulate_traffic(problem, progress=progress)
    from bwim.model.interaction import simulate_crossing
    from bwim.model.measurement import measure

    return measure(problem, simulate_crossing(problem, progress=progress))


def identify(problem: Problem, record: Record, method: str = "static", settings=None, progress=None,
             **options) -> Estimate:
    """Identify the axle weights (and loads) of the problem's vehicle from ``record``.

    Parameters
    ----------
    method : "static" (Method I, Section 3.4.1), "dp" or "dp-usc" (Method II, Section 3.4.2),
        "mhe" (moving-horizon Method II), "lfm" (Method II with a learned dynamic-load prior,
        :mod:`bwim.estimators.lfm`).
    settings : the method's settings (:class:`~bwim.estimators.settings.StaticSettings`,
        ``DPSettings`` or ``MHESettings``); default the problem's ``[identification]`` table's.
    options : fields of those settings in place of their values (``solver``,
        ``influence_lines``, ``regularization``, ``window``, ...); one that is not a setting of the
        method is a :class:`~bwim.estimators.settings.SettingKeyError` (a ValueError) naming it and
        the ones that are, before anything is built.
    progress : ``progress(done, total, task)``, called as long solves advance (GCV over the
        lambda grid, the MHE's windows; :mod:`bwim.progress`); default silent.

    The record is checked first (:func:`bwim.record_checks.check_record`: the problem's sensor
    count, finite moments within range, the whole crossing covered, a uniform sample interval for
    Method II; a ValueError naming the field otherwise), as ``bwim identify`` checks it.  The
    estimate's ``warnings`` are the result flags of :func:`bwim.trust.result_warnings`: a weight at
    a bound, <= 0 or implausible, a fit far off, no signal, lambda at an end of its grid, a record
    too sparse; empty when nothing is wrong.
    """
    problem.require_passages("identify")
    if problem.traffic_record is not None:
        raise ValueError("identify: a [traffic] problem is a record of many vehicles; find its "
                         "events with bwim.find_events and weigh each as its own problem")
    if progress is not None:
        from bwim.progress import reporting

        with reporting(progress):
            return identify(problem, record, method, settings, **options)
    settings = resolve(method, problem, settings, options)
    check_method(method, settings, problem)       # solver options, bounds, B: before the record
    check_record(problem, record, method)          # what `bwim identify` checks, before any solve
    if method == "static":
        from bwim.estimators.static import identify_static

        estimate = identify_static(problem, record, settings)
    elif method in ("dp", "dp-usc"):
        from bwim.estimators.dp import identify_dp

        estimate = identify_dp(problem, record, usc=(method == "dp-usc"), settings=settings)
    elif method == "lfm":
        from bwim.estimators.lfm.estimator import identify_lfm

        estimate = identify_lfm(problem, record, settings)
    else:
        from bwim.estimators.mhe import identify_mhe

        estimate = identify_mhe(problem, record, settings)
    lines = getattr(settings, "influence_lines", None)          # Method II: the FE beam's
    return replace(estimate, warnings=result_warnings(problem, record, estimate, lines))
