"""The Python API: the same path the command line takes.

``load_problem(path)`` -> ``simulate(problem)`` -> :class:`~bwim.record.Record` ->
``identify(problem, record, method=...)`` -> :class:`~bwim.estimate.Estimate`.
"""
from __future__ import annotations

from bwim.estimate import Estimate
from bwim.estimators.settings import METHODS, resolve
from bwim.problem import Problem
from bwim.record import Record


def simulate(problem: Problem, progress=None) -> Record:
    """Simulate the problem's crossing and measure it (Sections 3.2.5 and 3.3).

    A second call with a problem of the same structure reuses the built CasADi graph.
    ``progress(done, total)`` is called as the crossing advances, if given.
    """
    from bwim.model.interaction import simulate_crossing
    from bwim.model.measurement import measure

    return measure(problem, simulate_crossing(problem, progress=progress))


def identify(problem: Problem, record: Record, method: str = "static", settings=None, progress=None,
             **options) -> Estimate:
    """Identify the axle weights (and loads) of the problem's vehicle from ``record``.

    Parameters
    ----------
    method : "static" (Method I, Section 3.4.1), "dp" or "dp-usc" (Method II, Section 3.4.2),
        "mhe" (moving-horizon Method II).
    settings : the method's settings (:class:`~bwim.estimators.settings.StaticSettings`,
        ``DPSettings`` or ``MHESettings``); default the problem's ``[identification]`` table's.
    options : fields of those settings in place of their values (``solver``,
        ``influence_lines``, ``regularization``, ``window``, ...); one that is not a setting of the
        method is a :class:`~bwim.estimators.settings.SettingKeyError` (a ValueError) naming it and
        the ones that are, before anything is built.
    progress : ``progress(done, total, task)``, called as long solves advance (GCV over the
        lambda grid, the MHE's windows; :mod:`bwim.progress`); default silent.
    """
    if progress is not None:
        from bwim.progress import reporting

        with reporting(progress):
            return identify(problem, record, method, settings, **options)
    settings = resolve(method, problem, settings, options)
    if method == "static":
        from bwim.estimators.static import identify_static

        return identify_static(problem, record, settings)
    if method in ("dp", "dp-usc"):
        from bwim.estimators.dp import identify_dp

        return identify_dp(problem, record, usc=(method == "dp-usc"), settings=settings)
    from bwim.estimators.mhe import identify_mhe

    return identify_mhe(problem, record, settings)
