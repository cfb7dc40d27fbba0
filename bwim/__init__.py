"""bwim: bridge weigh-in-motion on CasADi.

Data flow: parameters (:mod:`bwim.problem`) -> models (:mod:`bwim.model.bridge`, :mod:`bwim.model.vehicle`,
:mod:`bwim.model.road`) -> a record (:mod:`bwim.model.interaction`, or measured) -> an estimator
(:mod:`bwim.estimators`) -> an :class:`~bwim.estimate.Estimate`.

Units are SI throughout; sign conventions are stated once in :mod:`bwim.conventions`.
"""
from bwim.problem import Problem, load_problem
from bwim.record import Record
from bwim.estimate import Estimate, SolveError
from bwim.api import identify, simulate
from bwim.io import read_measurements
from bwim.calibration import CalibrationRun, calibrate

__all__ = ["Problem", "load_problem", "Record", "Estimate", "SolveError", "simulate", "identify",
           "read_measurements", "calibrate", "CalibrationRun"]
__version__ = "0.1.0"
