"""bwim: bridge weigh-in-motion on CasADi.

Data flow: a problem file -> :func:`load_problem` -> :class:`Problem` (bridge, vehicles or forces,
road, sensors; :mod:`bwim.problem`) -> :func:`simulate` (the coupled crossing,
:mod:`bwim.model.interaction`, and its measurement) or :func:`read_measurements` -> a
:class:`Record` -> :func:`identify` (Method I static, Method II DP, DP+USC or MHE;
:mod:`bwim.estimators`; the record checked first, :mod:`bwim.record_checks`) -> an
:class:`Estimate` (flagged where the record contradicts it: ``warnings``, :mod:`bwim.trust`) ->
scoring and :func:`classify_cost323`.
:func:`explain` shows the optimisation problem an estimator builds; :func:`calibrate` turns runs
of known trucks into influence lines for Method I.  A ``[traffic]`` problem simulates a
continuous record of many vehicles (:mod:`bwim.traffic`); :func:`find_events` finds the
intervals with something on the bridge in a record of any length (:mod:`bwim.events`);
:func:`weigh` finds and weighs every vehicle of a record: a :class:`TrafficLog` (:mod:`bwim.weighing`).

Units are SI throughout; sign conventions are stated once in :mod:`bwim.conventions`.
"""
from bwim.problem import Problem, load_problem
from bwim.record import Record
from bwim.estimate import Estimate, SolveError
from bwim.api import identify, simulate
from bwim.io import read_measurements
from bwim.influence import InfluenceLines
from bwim.influence import closed_form as closed_form_influence_lines
from bwim.influence import from_beam as fe_influence_lines
from bwim.influence import from_csv as read_influence_lines
from bwim.calibration import Calibration, CalibrationRun, calibrate
from bwim.studies.cost323 import classify as classify_cost323
from bwim.explanation import Explanation, explain
from bwim.events import Event, find_events
from bwim.weighing import TrafficLog, WeighedVehicle, weigh

__all__ = ["Problem", "load_problem", "Record", "Estimate", "SolveError", "simulate", "identify",
           "read_measurements", "InfluenceLines", "closed_form_influence_lines",
           "fe_influence_lines", "read_influence_lines", "calibrate", "Calibration",
           "CalibrationRun", "classify_cost323", "explain", "Explanation"]
__all__ += ["find_events", "Event"]
__all__ += ["weigh", "WeighedVehicle", "TrafficLog"]
__version__ = "0.1.0"
