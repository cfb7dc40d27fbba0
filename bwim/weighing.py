"""Weighing traffic: from a record of any length to a log of vehicles.

:func:`weigh` takes a weighing problem (``[bridge]``, ``[sensors]``, ``[measurement]``; a vehicle
table, if any, is ignored) and a record, and returns a :class:`TrafficLog`, one
:class:`WeighedVehicle` a vehicle:

1. **Events** (:func:`bwim.events.find_events`): the intervals with something on the bridge, the
   record read in chunks (bounded memory), its baseline removed, each gauge's noise level
   ``sigma_j``; each event's samples by :func:`bwim.events.event_records`.
2. **Axles** (:func:`bwim.axle_detection.detect_axles`): per event, each vehicle's entry time,
   speed, axle count and spacings, with the ``[sensors] axle_detectors``.
3. **Geometry step** (:func:`_geometry_step`): by default Method I (Eq. 3.58) on the
   detection's geometry as found, each gauge's residual weighted by ``1/sigma_j^2`` (Eq. 3.55's
   B, the maximum-likelihood weighting), the geometry checked against the record
   (:func:`check_geometry`: a speed and entry time the record explains clearly better are taken,
   a spurious light axle dropped by BIC, else ``geometry_uncertain``; each event's summary.json
   keeps the detection's own in ``detection``); ``geometry="nlp"``: the joint geometry-and-weight NLP
   (:func:`bwim.estimators.geometry.fit_geometry`): every vehicle's entry time, speed, spacings
   and axle weights of the event fitted together from the detection's estimate, with the same
   weighting, the axle count by an information criterion, standard errors from the Gauss-Newton
   curvature (:data:`GEOMETRIES` says when to choose which).
4. **Method** (``method`` other than "static"): :func:`bwim.identify` with that method (dp-usc,
   mhe, dp, lfm) on the event's geometry-only problem; its weights are the row's.

The events are independent, so they are weighed one by one in this process, in ``processes``
local worker processes (:func:`bwim.studies.workers.run_in_processes`) or on a Dask cluster
(``scheduler``); the parent reads the record and hands out one event's samples at a time.
Vehicle numbers follow the order of entry over the whole log.  Units: SI (s, m, m/s, N).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
import math
from pathlib import Path
import time

import numpy as np

from bwim.validation import shown

WEIGH_METHODS = ("static", "dp-usc", "mhe", "dp", "lfm")
"""Methods :func:`weigh` runs on the found geometry ("static": Method I of the geometry step)."""


# --------------------------------------------------------------------------- the log
@dataclass(frozen=True)
class WeighedVehicle:
    """One vehicle of the traffic log (a row of ``vehicles.csv``).

    vehicle : number, 1 first, in order of entry over the log.
    entry_time_s : time at which the front axle is at x = 0 [s], in the record's time.
    speed_m_s : [m/s]; axles : axle count.
    gross_weight_N : sum of the axle weights [N]; axle_weights_N : front first [N].
    spacings_m : gap from each axle to the next, front first [m].
    warnings : result-flag codes (:mod:`bwim.trust`), empty when clean.
    event : the event it was found in (1 first over the log); source : the record's file ("" for
        a Record).
    std_* : standard deviations [s, m/s, m, N] where the method gives them, else None.
    """

    vehicle: int
    entry_time_s: float
    speed_m_s: float
    axles: int
    gross_weight_N: float
    axle_weights_N: tuple[float, ...]
    spacings_m: tuple[float, ...]
    warnings: tuple[str, ...] = ()
    event: int = 0
    source: str = ""
    std_entry_time_s: float | None = None
    std_speed_m_s: float | None = None
    std_spacings_m: tuple[float, ...] | None = None
    std_axle_weights_N: tuple[float, ...] | None = None
    std_gross_weight_N: float | None = None

    def __post_init__(self):
        if isinstance(self.axles, bool) or int(self.axles) != self.axles or self.axles < 1:
            raise ValueError(f"WeighedVehicle.axles must be a positive integer, got {shown(self.axles)}")
        if len(self.axle_weights_N) != self.axles or len(self.spacings_m) != self.axles - 1:
            raise ValueError(f"WeighedVehicle {self.vehicle}: {self.axles} axles need {self.axles} axle "
                             f"weights and {self.axles - 1} spacings, got {len(self.axle_weights_N)} and "
                             f"{len(self.spacings_m)}")
        object.__setattr__(self, "axle_weights_N", tuple(float(w) for w in self.axle_weights_N))
        object.__setattr__(self, "spacings_m", tuple(float(s) for s in self.spacings_m))
        object.__setattr__(self, "warnings", tuple(str(w) for w in self.warnings))

    def to_dict(self) -> dict:
        from dataclasses import asdict

        return asdict(self)


def log_columns(max_axles: int) -> list[str]:
    """The columns of the traffic log ``vehicles.csv`` for at most ``max_axles`` axles: ``vehicle,
    entry_time_s, speed_m_s, axles, gross_weight_N, axle_weight_1_N..axle_weight_K_N,
    spacing_1_m..spacing_{K-1}_m, warnings`` (the simulator's truth, :func:`bwim.traffic.vehicle_columns`,
    with ``warnings`` in place of ``event``)."""
    from bwim.traffic import vehicle_columns

    return vehicle_columns(max_axles)[:-1] + ["warnings"]


def _cell(x) -> str:
    return "" if x is None or not math.isfinite(float(x)) else repr(float(x))


@dataclass(frozen=True)
class TrafficLog:
    """The vehicles :func:`weigh` found and weighed, in order of entry.

    rows : the :class:`WeighedVehicle` s (also ``len``, iteration and indexing).
    method : the method of the weights.
    events : one summary dict an event (index, source, start, end, vehicles, the detection, the
        solves' status and times); empty events included.
    notes : one-line remarks (a vehicle table ignored, no vehicle found, ...).
    times_s : wall time of each stage, summed over the events [s] (events, detection, geometry,
        method).
    """

    rows: tuple[WeighedVehicle, ...]
    method: str = "static"
    events: tuple[dict, ...] = field(default=(), repr=False)
    notes: tuple[str, ...] = ()
    times_s: dict = field(default_factory=dict, repr=False)

    def __len__(self) -> int:
        return len(self.rows)

    def __iter__(self):
        return iter(self.rows)

    def __getitem__(self, i) -> WeighedVehicle:
        return self.rows[i]

    @property
    def max_axles(self) -> int:
        """K: the most axles of a vehicle in the log (1 for an empty log)."""
        return max((r.axles for r in self.rows), default=1)

    @property
    def columns(self) -> list[str]:
        """The columns of :meth:`to_csv` (:func:`log_columns`)."""
        return log_columns(self.max_axles)

    def to_csv(self, path) -> Path:
        """Write the log as ``vehicles.csv`` (:attr:`columns`; cells empty where a vehicle has fewer
        axles or a weight could not be computed; ``warnings`` "|"-joined codes), atomically."""
        import csv

        from bwim.io import replacing

        k = self.max_axles
        with replacing(path) as tmp:
            with open(tmp, "w", newline="", encoding="utf-8") as fh:
                w = csv.writer(fh)
                w.writerow(self.columns)
                for r in self.rows:
                    w.writerow([r.vehicle, repr(r.entry_time_s), repr(r.speed_m_s), r.axles,
                                _cell(r.gross_weight_N),
                                *[_cell(x) for x in r.axle_weights_N], *[""] * (k - r.axles),
                                *[_cell(x) for x in r.spacings_m], *[""] * (k - r.axles),
                                "|".join(dict.fromkeys(r.warnings))])
        return Path(path)


def read_log(path) -> tuple[WeighedVehicle, ...]:
    """Read a traffic log written by :meth:`TrafficLog.to_csv` (empty cells are NaN)."""
    import csv

    from bwim.validation import check_input_file

    path = Path(path)
    check_input_file(path, f"traffic log {path}")
    with path.open(newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    num = (lambda c: float(c) if c != "" else math.nan)
    out = []
    for r in rows:
        n = int(r["axles"])
        out.append(WeighedVehicle(
            vehicle=int(r["vehicle"]), entry_time_s=float(r["entry_time_s"]),
            speed_m_s=float(r["speed_m_s"]), axles=n, gross_weight_N=num(r["gross_weight_N"]),
            axle_weights_N=tuple(num(r[f"axle_weight_{i + 1}_N"]) for i in range(n)),
            spacings_m=tuple(num(r[f"spacing_{i + 1}_m"]) for i in range(n - 1)),
            warnings=tuple(c for c in r["warnings"].split("|") if c)))
    return tuple(out)


# --------------------------------------------------------------------------- one event
def event_problem(problem, vehicles):
    """The geometry-only problem of an event: ``problem``'s bridge, sensors and settings with
    one passage of kind "geometry" a found vehicle (speed, entry time, axle offsets from the
    spacings)."""
    from bwim.problem import Passage

    passages = tuple(Passage(float(v.speed_m_s), float(v.entry_time_s),
                             axle_offsets=tuple(np.concatenate([[0.0], np.cumsum(v.spacings_m)])))
                     for v in vehicles)
    return replace(problem, passages=passages, weighing_only=False, geometry_from_record=False,
                   traffic_record=None)


def _split(values, vehicles):
    out, a = [], 0
    for v in vehicles:
        out.append(tuple(float(x) for x in values[a:a + v.axles]))
        a += v.axles
    return out


def _row(v, weights, warnings, gross=None, std_weights=None, std_gross=None) -> dict:
    """One row dict: the geometry of ``v`` (a detected or fitted vehicle), its axle weights [N]
    (the gross their sum unless given), its codes and, where the method gives them, stds [N]."""
    weights = tuple(float(x) for x in weights)
    row = {"entry_time_s": float(v.entry_time_s), "speed_m_s": float(v.speed_m_s), "axles": int(v.axles),
           "spacings_m": tuple(float(x) for x in v.spacings_m), "axle_weights_N": weights,
           "gross_weight_N": float(sum(weights) if gross is None else gross), "warnings": tuple(warnings)}
    if std_weights is not None or std_gross is not None:
        row["std_axle_weights_N"] = None if std_weights is None else tuple(float(x) for x in std_weights)
        row["std_gross_weight_N"] = None if std_gross is None else float(std_gross)
    return row


def _rows_from(estimate, vehicles, extra_warnings=()):
    """Per-vehicle row dicts from one estimate of the event's geometry-only problem."""
    codes = tuple(dict.fromkeys(w.code for w in estimate.warnings)) + tuple(extra_warnings)
    if not estimate.solver_report.success:
        codes += ("solver_failed",)
    weights = _split(np.asarray(estimate.axle_weights, dtype=float), vehicles)
    std = estimate.details.get("axle_weights_std_N")
    stds = _split(np.asarray(std, dtype=float), vehicles) if std is not None else [None] * len(vehicles)
    rows = []
    for v, w, s in zip(vehicles, weights, stds):
        row = _row(v, w, codes, std_weights=s,
                   std_gross=None if s is None else math.sqrt(sum(x * x for x in s)))
        row.setdefault("std_axle_weights_N", None)
        row.setdefault("std_gross_weight_N", None)
        rows.append(row)
    return rows


def _failed_rows(vehicles, code):
    return [_row(v, (math.nan,) * v.axles, (code,), gross=math.nan) for v in vehicles]


GEOMETRIES = ("detection", "nlp")
"""Where a row's geometry comes from: "detection" (default: the detection's geometry as found,
weighed by Method I on it) or "nlp" (the joint geometry-and-weight NLP,
:func:`bwim.estimators.geometry.fit_geometry`, started from the detection).

Why the detection is the default, measured on the one-hour record of ``scripts/benchmark_weigh.py``
(384 two-axle trucks, 2 processes): detection 79 s, peak memory 0.62 GB, gross weight COST 323
A(5) (std 1.19 %), 332 of 379 axle counts right, 7 vehicles flagged (with the geometry check,
:func:`check_geometry`: std 0.79 %, 336 counts right, no vehicle more than 5 % off unflagged; with
its axle test, step 3: 351 counts right, no wrong count unflagged); the NLP 266 s, 1.46 GB (its
cached solvers), 359 counts right but gross B+(7) (std 2.52 %, max 32 %): where the detection
joins two close vehicles into one, the NLP's axle-count choice fits one vehicle and drops the
other's axles unflagged (its relative residual, 0.10 median on clean fits of rough roads, does not
separate them).  On the bundled mixed-traffic record the NLP is the better (single axles B+(7)
against B(10), axles of groups A(5) against worse than E(30)): choose it where vehicles are
well separated."""


def _nlp_rows(fit):
    """Per-vehicle row dicts of a :class:`~bwim.estimators.geometry.GeometryFit`."""
    codes_event = tuple(w.code for w in fit.warnings)
    if not fit.solver.success:
        codes_event += ("solver_failed",)
    return [_row(v, v.axle_weights_N, dict.fromkeys(tuple(w.code for w in v.warnings) + codes_event),
                 gross=v.gross_weight_N, std_weights=v.std_axle_weights_N, std_gross=v.std_gross_weight_N)
            for v in fit.vehicles]


def _geometry_step(event_record, detection, lines, settings, problem=None):
    """The vehicles of one event on their geometry: ``(rows, vehicles, estimate)``.

    ``settings["geometry"]`` "nlp": the joint NLP
    (:func:`bwim.estimators.geometry.fit_geometry`: entry times, speeds, spacings and axle
    weights of the event's vehicles fitted together from the detection's estimate, each gauge's
    residual over its noise sigma, the axle count by BIC), its weights the rows'.  "detection":
    Method I (Eq. 3.58) on the geometry-only problem of the event (:func:`event_problem`: the
    detection's entry times, speeds and spacings), the residual of gauge j weighted by
    ``1/sigma_j^2`` (Eq. 3.55's B; ``settings["noise_sigma"]``), then :func:`check_geometry`
    (``settings["check_geometry"]``, default true).  ``lines`` are the influence
    lines (None: the FE beam's).  ``vehicles`` carry the geometry the method then runs on; a
    geometry the event's samples do not cover, or a solve that raises, gives rows with NaN weights
    flagged ``weigh_failed`` and the error's text as ``estimate``.
    """
    from bwim.api import identify

    vehicles = list(detection.vehicles)
    if not vehicles:
        return [], [], None
    if settings.get("geometry", "detection") == "nlp":
        from bwim.estimators.geometry import fit_geometry
        from bwim.influence import resolve

        try:
            fit = fit_geometry(event_record, detection, resolve(problem, lines))
        except ValueError as exc:
            return _failed_rows(vehicles, "weigh_failed"), vehicles, str(exc)
        return _nlp_rows(fit), list(fit.vehicles), fit
    sigma = np.asarray(settings["noise_sigma"], dtype=float)
    options = {"weights": tuple(float(x) for x in 1.0 / sigma ** 2)}
    if lines is not None:
        options["influence_lines"] = lines
    try:
        estimate = identify(event_problem(problem, vehicles), event_record, method="static", **options)
    except ValueError as exc:
        return _failed_rows(vehicles, "weigh_failed"), vehicles, str(exc)
    if settings.get("check_geometry", True):
        try:
            checked = check_geometry(event_record, vehicles, estimate, sigma, lines, problem, options)
        except ValueError:                      # a moved geometry the event does not cover: keep the detection's
            checked = None
        if checked is not None:
            vehicles, estimate, flagged = checked
            rows = _rows_from(estimate, vehicles)
            for i, codes in flagged.items():
                rows[i]["warnings"] = tuple(dict.fromkeys(rows[i]["warnings"] + codes))
            return rows, vehicles, estimate
    return _rows_from(estimate, vehicles), vehicles, estimate


def _weighted_rss(estimate, event_record, sigma) -> tuple[float, int]:
    """Method I's weighted residual sum of squares sum ((Z - Z_fit) / sigma_j)^2 and its count."""
    from bwim.scoring import on_times

    t = event_record.t if estimate.t is None else np.asarray(estimate.t, dtype=float)
    z = on_times(np.asarray(event_record.t, dtype=float), np.asarray(event_record.measured_moments, dtype=float), t)
    r = (z - np.asarray(estimate.fitted_moments, dtype=float)) / sigma[None, :]
    return float(np.sum(r * r)), int(r.size)


def _bic(rss: float, m: int, q: int) -> float:
    """The joint NLP's information criterion (:mod:`bwim.estimators.geometry`), BIC = m ln(E / m)
    + c q ln(m), c its ``criterion_penalty``."""
    from bwim.estimators.settings import GeometrySettings

    return float(m * math.log(max(rss, 1e-300) / m) + GeometrySettings().criterion_penalty * q * math.log(m))


def _moved(v, factor: float, shift: float):
    """Detected vehicle ``v`` at ``factor`` times its speed, entering ``shift`` s later, its axles'
    time gaps kept (the spacings scale with the speed)."""
    times = np.asarray(v.axle_times_s, dtype=float) + shift
    speed = float(v.speed_m_s * factor)
    x = np.asarray(v.passage_times_s[0], dtype=float) - v.axle_times_s[0]      # x_j / v
    return replace(v, entry_time_s=float(times[0]), speed_m_s=speed,
                   spacings_m=tuple(float(d * factor) for d in v.spacings_m),
                   axle_times_s=tuple(float(q) for q in times),
                   passage_times_s=tuple(tuple(float(q) for q in q0 + x / factor) for q0 in times))


def _without_axle(v, j: int):
    """Detected vehicle ``v`` without its axle ``j`` (0 first)."""
    keep = [i for i in range(v.axles) if i != j]
    times = np.asarray(v.axle_times_s, dtype=float)[keep]
    return replace(v, entry_time_s=float(times[0]), axles=v.axles - 1,
                   spacings_m=tuple(float(d) for d in np.diff(times) * v.speed_m_s),
                   axle_times_s=tuple(float(q) for q in times),
                   passage_times_s=tuple(v.passage_times_s[i] for i in keep),
                   axle_loads_N=tuple(v.axle_loads_N[i] for i in keep))


def check_geometry(event_record, vehicles, estimate, sigma, lines, problem, options):
    """The default path's check of the detection's geometry (Method I on it, :func:`_geometry_step`):
    ``(vehicles, estimate, flagged)`` (``flagged``: vehicle index -> the codes of
    :data:`bwim.trust.WEIGH_CODES` to add to its row) when the record asks for another geometry or
    a flag, None when the detection's stands.

    1. **Speed and entry.**  For each vehicle, Method I's unconstrained weighted fit of the whole
       event with its speed and entry time moved (:func:`bwim.trust.geometry_offset`; the others
       held).  Where the best residual is below :data:`bwim.trust.GEOMETRY_RESIDUAL_RATIO` of the
       detection's, the detection's speed was off (measured on the one-hour benchmark record: the
       slow vehicle of an event where a faster one follows it onto the bridge, 7-10 % slow, its
       gross 5.5-9.6 % light, unflagged): the moved geometry is taken (Method I again), and the
       vehicle flagged ``geometry_uncertain`` (its axles were found at the wrong speed) unless
       step 2 drops a spurious axle of it.
    2. **A spurious axle.**  A vehicle of three or more axles whose lightest axle is below
       :data:`bwim.trust.LIGHT_AXLE_FRACTION` of its lighter neighbour's is refitted without it;
       the smaller model is taken where it explains the record as well by the joint NLP's BIC
       (:func:`_bic`, its ``criterion_penalty``; the axle's weight is one unknown fewer).  Where
       the axle is needed (a light axle the record supports, e.g. an empty trailer's) the vehicle
       keeps it, unflagged.
    3. **Axles the record cannot separate.**  Each axle's t-value, its weight over its standard
       error with the residual's own autocorrelation (:func:`bwim.trust.axle_t_values`): while a
       vehicle of three or more axles has one below :data:`bwim.trust.AXLE_DROP_T`, its least
       significant axle is dropped (all vehicles' t-values recomputed), and the drops stand
       where they leave two axles that both reach :data:`bwim.trust.AXLE_COUNT_T`; else the
       detection's axles come back, flagged (three or more left: the others were found with the
       spurious one; a real tridem the record cannot resolve keeps its count).  A vehicle of three
       or more axles with an axle below :data:`bwim.trust.AXLE_COUNT_T`, or with a light axle (as
       in step 2) whose t-value is below :data:`bwim.trust.LIGHT_AXLE_T`, is flagged
       ``axle_count_uncertain``.  Measured on the one-hour benchmark record: the static BIC keeps
       extra axles in two-axle trucks at 25-30 m/s (they fit the dynamic loads; its sample count
       treats the correlated residual as white), whose t-values are 0.6-4.5 in 36 of 42 cases; the
       real tandems of three-axle trucks (1.2-1.3 m) 4.7 and more, of 3S2 tridems 2.2-6.5.
    """
    from bwim.api import identify
    from bwim.influence import resolve
    from bwim.trust import (AXLE_COUNT_T, AXLE_DROP_T, GEOMETRY_RESIDUAL_RATIO, LIGHT_AXLE_FRACTION,
                            LIGHT_AXLE_T, axle_t_values, geometry_offset)

    il = resolve(problem, lines)
    vehicles = list(vehicles)
    moved = set()
    for i, v in enumerate(vehicles):
        geo = [(u.entry_time_s, u.speed_m_s, np.concatenate([[0.0], np.cumsum(u.spacings_m)])) for u in vehicles]
        f, dT, best, given = geometry_offset(event_record.t, event_record.measured_moments, sigma, il, geo, i)
        if best < GEOMETRY_RESIDUAL_RATIO * given:
            vehicles[i] = _moved(v, f, dT)
            moved.add(i)
    if moved:
        estimate = identify(event_problem(problem, vehicles), event_record, method="static", **options)
    flagged, dropped = set(moved), False
    for i in range(len(vehicles) - 1, -1, -1):
        v = vehicles[i]
        w = np.asarray(_split(np.asarray(estimate.axle_weights, dtype=float), vehicles)[i])
        if v.axles < 3:
            continue
        j = int(np.argmin(w))
        neighbour = min(w[k] for k in (j - 1, j + 1) if 0 <= k < w.size)
        if not w[j] < LIGHT_AXLE_FRACTION * neighbour:
            continue
        trial = vehicles[:i] + [_without_axle(v, j)] + vehicles[i + 1:]
        est2 = identify(event_problem(problem, trial), event_record, method="static", **options)
        e1, m = _weighted_rss(estimate, event_record, sigma)
        e2, _ = _weighted_rss(est2, event_record, sigma)
        q = sum(u.axles for u in vehicles)
        if _bic(e2, m, q - 1) <= _bic(e1, m, q):          # as well without it: the axle was spurious
            vehicles, estimate, dropped = trial, est2, True
            flagged.discard(i)
    split, original = set(), list(vehicles)
    while True:
        tv = axle_t_values(event_record.t, event_record.measured_moments, sigma, il, _offsets(vehicles))
        worst = min(((float(np.min(x)), i, int(np.argmin(x))) for i, x in enumerate(tv) if x.size >= 3),
                    default=None)
        if worst is None or not worst[0] < AXLE_DROP_T:
            break
        vehicles[worst[1]] = _without_axle(vehicles[worst[1]], worst[2])
        split.add(worst[1])
    if split:
        # a drop stands where it leaves a two-axle vehicle the record supports; else the detection's
        # axles come back, flagged (a real group with a member the record cannot resolve keeps its count)
        back = {i for i in split if vehicles[i].axles >= 3 or not np.min(tv[i]) >= AXLE_COUNT_T}
        for i in back:
            vehicles[i] = original[i]
        if back:
            tv = axle_t_values(event_record.t, event_record.measured_moments, sigma, il, _offsets(vehicles))
        if split - back:
            estimate = identify(event_problem(problem, vehicles), event_record, method="static", **options)
            dropped = True
        split = back
    uncertain = {i for i, x in enumerate(tv) if x.size >= 3 and (np.min(x) < AXLE_COUNT_T or i in split)}
    weights = _split(np.asarray(estimate.axle_weights, dtype=float), vehicles)
    for i, x in enumerate(tv):                  # a light axle step 2 kept, barely significant
        w = np.asarray(weights[i])
        if x.size >= 3 and any(w[j] < LIGHT_AXLE_FRACTION * min(w[k] for k in (j - 1, j + 1) if 0 <= k < w.size)
                               and x[j] < LIGHT_AXLE_T for j in range(w.size)):
            uncertain.add(i)
    if not (moved or flagged or dropped or split or uncertain):
        return None
    codes = {i: ("geometry_uncertain",) for i in flagged}
    for i in uncertain:
        codes[i] = codes.get(i, ()) + ("axle_count_uncertain",)
    return vehicles, estimate, codes


def _offsets(vehicles):
    """``(entry_time, speed, axle_offsets)`` of each detected vehicle."""
    return [(u.entry_time_s, u.speed_m_s, np.concatenate([[0.0], np.cumsum(u.spacings_m)])) for u in vehicles]


def weigh_event(task: dict) -> dict:
    """Weigh one event (a worker's task): detection, geometry step and method.

    ``task``: ``problem``, ``t``, ``z`` (baseline removed), ``event`` (its :class:`bwim.events.Event`
    as a dict), ``noise_sigma``, ``method``, ``options`` (of the method), ``source``, ``plot``
    (a PNG path or None).  Returns a dict: ``rows`` (per-vehicle dicts, unnumbered), ``summary``
    (JSON-ready), ``times_s``.
    """
    from bwim.axle_detection import detect_axles
    from bwim.record import Record

    problem = task["problem"]
    x = np.asarray(problem.sensor_positions, dtype=float)
    rec = Record(t=np.asarray(task["t"]), measured_moments=np.asarray(task["z"]), sensor_positions=x,
                 info={"event": task["event"]["index"]})
    t0 = time.perf_counter()
    found = detect_axles(rec, problem.bridge.span, axle_detectors=problem.axle_detectors,
                         sigma=task["noise_sigma"])
    t1 = time.perf_counter()
    rows, vehicles, estimate = _geometry_step(
        rec, found, task["options"].get("influence_lines"),
        {"noise_sigma": task["noise_sigma"], "geometry": task.get("geometry", "detection")}, problem=problem)
    from bwim.estimators.geometry import GeometryFit

    fit = estimate if isinstance(estimate, GeometryFit) else None
    t2 = time.perf_counter()
    method = task["method"]
    if method != "static" and rows and not isinstance(estimate, str):
        from bwim.api import identify

        try:
            from bwim.trust import WEIGH_CODES

            kept = [tuple(c for c in r["warnings"] if c in WEIGH_CODES) for r in rows]   # the geometry's flags stay
            estimate = identify(event_problem(problem, vehicles), rec, method=method, **task["options"])
            rows = _rows_from(estimate, vehicles)
            for r, k in zip(rows, kept):
                r["warnings"] = tuple(dict.fromkeys(r["warnings"] + k))
        except ValueError as exc:
            rows, estimate = _failed_rows(vehicles, "weigh_failed"), str(exc)
    t3 = time.perf_counter()
    ev = task["event"]
    summary = {"event": ev["index"], "source": task["source"], "start_s": ev["start"], "end_s": ev["end"],
               "peak_N_m": list(ev["peak"]), "sensors": list(ev["sensors"]), "method": method,
               "vehicles": len(rows),
               "detection": [{"entry_time_s": v.entry_time_s, "speed_m_s": v.speed_m_s, "axles": v.axles,
                              "spacings_m": list(v.spacings_m), "axle_loads_N": list(v.axle_loads_N),
                              "fit_residual": v.fit_residual} for v in found.vehicles],
               "dropped_peaks": found.dropped_peaks}
    if fit is not None:
        summary["geometry"] = fit.to_dict()
    if isinstance(estimate, str):
        summary["error"] = estimate
    elif isinstance(estimate, GeometryFit):
        rep = estimate.solver
        summary.update({"solver": rep.name, "solver_status": rep.status, "solver_success": bool(rep.success),
                        "iterations": rep.iterations, "solve_time_s": rep.time_s,
                        "axle_weights_N": [float(w) for v in estimate.vehicles for w in v.axle_weights_N],
                        "warnings": [w.to_dict() for v in estimate.vehicles for w in v.warnings]
                        + [w.to_dict() for w in estimate.warnings]})
        if task.get("plot") and estimate.fitted_moments is not None:
            from bwim.plots import plot_fit

            Path(task["plot"]).parent.mkdir(parents=True, exist_ok=True)
            plot_fit(task["plot"], rec.t, rec.measured_moments, np.asarray(estimate.fitted_moments, dtype=float))
    elif estimate is not None:
        summary.update({"solver": estimate.solver, "solver_status": estimate.solver_status,
                        "solver_success": bool(estimate.solver_report.success),
                        "iterations": estimate.iterations, "solve_time_s": estimate.time_s,
                        "axle_weights_N": [float(w) for w in estimate.axle_weights],
                        "warnings": [w.to_dict() for w in estimate.warnings]})
        if task.get("plot") and estimate.fitted_moments is not None:
            from bwim.plots import plot_fit
            from bwim.scoring import on_times

            tt = rec.t if estimate.t is None else np.asarray(estimate.t)
            Path(task["plot"]).parent.mkdir(parents=True, exist_ok=True)
            plot_fit(task["plot"], tt, on_times(rec.t, rec.measured_moments, tt),
                     np.asarray(estimate.fitted_moments, dtype=float))
    times = {"detection": t1 - t0, "geometry": t2 - t1, "method": t3 - t2}
    summary["geometry_source"] = task.get("geometry", "detection")
    summary["times_s"] = times
    return {"rows": rows, "summary": summary, "times_s": times, "index": ev["index"]}


# --------------------------------------------------------------------------- a record
def _check_columns(problem, source) -> None:
    """A measurements file's gauge columns against ``[sensors] positions`` (one line)."""
    from bwim.io import iter_measurements

    if isinstance(source, (str, Path)):
        for _, z in iter_measurements(source, 2):
            k = z.shape[1]
            break
        else:
            raise ValueError(f"measurements file {source}: no samples")
        label = f"measurements file {source}"
    else:
        k = np.asarray(source.measured_moments).shape[1]
        label = "record"
    n = len(problem.sensor_positions)
    if k != n:
        raise ValueError(f"{label}: {k} moment column(s) (M_1..M_{k}) but [sensors] positions lists {n} "
                         f"gauge(s) at {list(problem.sensor_positions)} m")


def event_tasks(problem, source, method: str = "static", options: dict | None = None,
                events_settings=None, chunk_rows: int = 50_000, plot_dir=None, first_event: int = 1,
                stats: dict | None = None, geometry: str = "detection"):
    """The events of one record (a Record or a measurements file) as :func:`weigh_event` tasks,
    made one at a time while the record is read (bounded memory).  Event numbers start at
    ``first_event``; ``stats`` (a dict) receives ``events`` (the count), ``detection`` (the
    :class:`bwim.events.Detection`) and ``events_s`` (time spent finding and cutting them)."""
    from bwim.events import event_records, find_events

    stats = {} if stats is None else stats
    _check_columns(problem, source)
    t0 = time.perf_counter()
    found = find_events(source, events_settings, chunk_rows=chunk_rows)
    stats.update(events=len(found), detection=found, events_s=time.perf_counter() - t0)
    name = str(source) if isinstance(source, (str, Path)) else ""
    sigma = tuple(float(s) for s in found.noise_sigma)
    it = event_records(source, found, chunk_rows=chunk_rows, sensor_positions=problem.sensor_positions)
    while True:
        t1 = time.perf_counter()
        item = next(it, None)
        stats["events_s"] += time.perf_counter() - t1
        if item is None:
            return
        ev, rec = item
        index = first_event + ev.index - 1
        yield {"problem": problem, "t": rec.t, "z": rec.measured_moments, "noise_sigma": sigma,
               "event": {"index": index, "start": ev.start, "end": ev.end, "peak": ev.peak,
                         "sensors": ev.sensors},
               "method": method, "options": dict(options or {}), "source": name, "geometry": geometry,
               "plot": (None if plot_dir is None else str(Path(plot_dir) / f"{index:04d}" / "fit.png"))}


def check_method_options(problem, method: str, options: dict | None, geometry: str = "detection") -> None:
    """Refuse an unknown method or geometry, or an option that does not apply, before any work."""
    from bwim.estimators.settings import settings_class

    if geometry not in GEOMETRIES:
        raise ValueError(f"--geometry {geometry!r} is not one of {', '.join(GEOMETRIES)}")
    if method not in WEIGH_METHODS:
        raise ValueError(f"--method {method!r} is not one of {', '.join(WEIGH_METHODS)}")
    from dataclasses import fields

    names = {f.name for f in fields(settings_class(method))}
    bad = [k for k in (options or {}) if k not in names]
    if bad:
        raise ValueError(f"weigh: {', '.join(bad)} not a setting of method {method} "
                         f"(its settings: {', '.join(sorted(names))})")


def run_tasks(tasks, on_result, processes: int = 0, scheduler=None) -> None:
    """``on_result(weigh_event(task))`` for every task: in this process (``processes`` 0), in
    local worker processes (:func:`bwim.studies.workers.run_in_processes`, one BLAS thread each)
    or on a Dask cluster (``scheduler``: an address or a ``distributed.Client``; the tasks of the
    iterable are submitted in batches)."""
    if scheduler is not None:
        from distributed import as_completed

        from bwim.studies.study import _connect

        client = _connect(scheduler)
        try:
            batch = []
            for task in list(tasks) + [None]:
                if task is not None:
                    batch.append(task)
                if len(batch) >= 64 or (task is None and batch):
                    futures = client.map(weigh_event, batch, pure=False,
                                         key=[f"bwim-weigh-{t['event']['index']}-{time.time_ns()}" for t in batch])
                    for fut in as_completed(futures):
                        on_result(fut.result())
                    batch = []
        finally:
            if client is not scheduler:
                client.close()
        return
    if not processes:
        for task in tasks:
            on_result(weigh_event(task))
        return
    from bwim.studies.workers import run_in_processes

    run_in_processes(weigh_event, tasks, int(processes), on_result,
                     describe=lambda t: f"event {t['event']['index']} of {t['source'] or 'the record'}")


def number_rows(results, first_vehicle: int = 1):
    """The :class:`WeighedVehicle` s of event results (any order), in order of entry, numbered
    from ``first_vehicle``."""
    rows = []
    for res in sorted(results, key=lambda r: r["index"]):
        for r in res["rows"]:
            rows.append((r["entry_time_s"], res["index"], res["summary"]["source"], r))
    rows.sort(key=lambda x: (x[1], x[0]))
    out = []
    for n, (_, ev, src, r) in enumerate(rows):
        out.append(WeighedVehicle(vehicle=first_vehicle + n, event=ev, source=src, **r))
    return out


def weigh(problem, record, method: str = "static", progress=None, processes: int = 0,
          scheduler=None, events_settings=None, chunk_rows: int = 50_000, plot_dir=None,
          geometry: str = "detection", **options) -> TrafficLog:
    """Find and weigh every vehicle of ``record`` (module docstring): a :class:`TrafficLog`.

    Parameters
    ----------
    problem : a :class:`~bwim.problem.Problem`; only its bridge, sensors (``positions`` in the
        order of the ``M_j`` columns, ``axle_detectors``) and ``[identification]`` are used (a
        vehicle table is ignored, and the log's ``notes`` say so).
    record : a :class:`~bwim.record.Record` or the path of a measurements file ``t, M_1..M_k``
        (read in chunks of ``chunk_rows`` rows).
    method : "static" (Method I on the found geometry) or "dp-usc", "mhe", "dp", "lfm".
    progress : ``progress(done, total, task)`` as the events are weighed (:mod:`bwim.progress`).
    processes : local worker processes (0: this process); scheduler : a Dask scheduler.
    events_settings : :class:`bwim.events.EventSettings`.
    plot_dir : if given, each event's ``NNNN/fit.png`` (measured against fitted moments).
    geometry : "detection" (default) or "nlp" (the joint geometry-and-weight NLP; :data:`GEOMETRIES`).
    options : settings of the method (``influence_lines``, ``regularization``, ...).

    A record with a gap in time or a non-uniform step is refused naming the time
    (:func:`bwim.events.find_events`); gauge columns other than ``[sensors] positions``: one line.
    """
    check_method_options(problem, method, options, geometry)
    notes = []
    if not problem.weighing_only:
        notes.append("the problem's vehicle table is ignored: the vehicles are found in the record")
    stats = {}
    tasks = event_tasks(problem, record, method, options, events_settings, chunk_rows, plot_dir,
                        stats=stats, geometry=geometry)
    results = []
    first = next(tasks, None)                        # finds the events (stats) before any weighing

    def feed():
        if first is not None:
            yield first
            yield from tasks

    def on_result(res):
        results.append(res)
        if progress is not None:
            progress(len(results), stats["events"], "events weighed")

    run_tasks(feed(), on_result, processes, scheduler)
    rows = number_rows(results)
    if not rows:
        notes.append(f"no vehicle found in the record ({stats['events']} event(s))")
    times = {"events": stats["events_s"]}
    for key in ("detection", "geometry", "method"):
        times[key] = float(sum(r["times_s"][key] for r in results))
    return TrafficLog(rows=tuple(rows), method=method,
                      events=tuple(r["summary"] for r in sorted(results, key=lambda r: r["index"])),
                      notes=tuple(notes), times_s=times)


# --------------------------------------------------------------------------- many files
PARTS = "parts"
"""Folder of ``weigh_files``'s per-file results (``PARTS/<name>-<hash>.json``): what a rerun reuses."""
LOCK = "weigh.lock"


def measurement_files(spec) -> list[Path]:
    """The measurements files of ``--measurements``: a file, a folder (its ``*.csv``) or a glob
    pattern, sorted by path; a ValueError naming the argument when none is found."""
    import glob

    p = Path(spec)
    if p.is_dir():
        files = sorted(q for q in p.glob("*.csv") if q.is_file())
        where = f"folder {spec}"
    elif p.is_file():
        return [p]
    else:
        files = sorted(Path(q) for q in glob.glob(str(spec)) if Path(q).is_file())
        where = f"pattern {spec!r}"
        if not any(c in str(spec) for c in "*?["):
            raise FileNotFoundError(2, "No such file or directory", str(spec))
    if not files:
        raise ValueError(f"--measurements: no measurements file (*.csv) in the {where}")
    return files


def _part_path(out: Path, file: Path) -> Path:
    import hashlib

    digest = hashlib.sha1(str(file.resolve()).encode()).hexdigest()[:10]
    return out / PARTS / f"{file.stem}-{digest}.json"


def _fingerprint(problem, file: Path, method: str, options: dict, geometry: str = "detection") -> dict:
    """What a file's result depends on: the file (size, modification time), the problem's
    contents, the method and its options."""
    import hashlib

    st = file.stat()
    text = problem.source.read_bytes() if problem.source is not None and Path(problem.source).is_file() else repr(problem).encode()
    return {"file": str(file.resolve()), "size": st.st_size, "mtime_ns": st.st_mtime_ns,
            "problem": hashlib.sha1(text).hexdigest(), "method": method, "geometry": geometry,
            "options": {k: str(v) for k, v in sorted(options.items())}}


@dataclass(frozen=True)
class WeighRun:
    """What :func:`weigh_files` did: the log, the files weighed now and those reused."""

    log: TrafficLog
    files: tuple[str, ...]
    computed: tuple[str, ...]
    reused: tuple[str, ...]
    wall_time_s: float
    workers: int | str


def weigh_files(problem, files, out, method: str = "static", processes: int = 0, scheduler=None,
                plot: bool = False, progress=None, events_settings=None, say=None, geometry: str = "detection",
                **options) -> WeighRun:
    """Weigh every file of ``files`` into the folder ``out``, resumably: one log for all.

    Each file's events are weighed (:func:`weigh_event`) in this process, in ``processes`` local
    worker processes or on a Dask cluster (``scheduler``), the parent reading the files one after
    another and handing out one event at a time; a file's result is kept in
    ``out/parts/<name>-<hash>.json`` as soon as its last event is in, and a rerun reuses the
    results whose file (size, modification time), problem, method and options are unchanged.
    ``out`` is locked for the run (``out/weigh.lock``, :func:`bwim.studies.lock.locked`).  The
    merged log numbers the events and vehicles over the files in path order (events from 1,
    vehicles from 1 in order of entry).  ``plot``: each event's fit.png (kept beside its part).
    """
    import json

    from bwim.studies.lock import locked

    check_method_options(problem, method, options, geometry)
    files = [Path(f) for f in files]
    out = Path(out)
    (out / PARTS).mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    with locked(out, name=LOCK, **({"say": say} if say else {})):
        parts, todo = {}, []
        for f in files:
            fp = _fingerprint(problem, f, method, options, geometry)
            path = _part_path(out, f)
            if path.is_file():
                try:
                    part = json.loads(path.read_text())
                except ValueError:
                    part = None
                if part is not None and part.get("fingerprint") == fp:
                    parts[f] = part
                    continue
            todo.append((f, fp, path))
        pending = {}                                   # file -> {"fp", "path", "events", "results"}
        found_total = {"events": sum(len(p["results"]) for p in parts.values())}
        done_count = {"n": found_total["events"]}

        def finish(f):
            st = pending.pop(f)
            part = {"fingerprint": st["fp"], "events": st["events"], "events_s": st["stats"]["events_s"],
                    "results": sorted(st["results"], key=lambda r: r["index"])}
            from bwim.io import write_text

            write_text(st["path"], json.dumps(part, allow_nan=True))
            parts[f] = part

        def tasks():
            for f, fp, path in todo:
                stats = {}
                pending[f] = {"fp": fp, "path": path, "results": [], "stats": stats, "events": None}
                gen = event_tasks(problem, f, method, options, events_settings,
                                  plot_dir=(path.with_suffix("") if plot else None), stats=stats,
                                  geometry=geometry)
                first = next(gen, None)
                pending[f]["events"] = stats["events"]
                found_total["events"] += stats["events"]
                if first is None:
                    finish(f)
                    continue
                for task in [first, *gen]:
                    task["file_key"] = str(f)
                    yield task

        def on_result(res):
            f = Path(res["summary"]["source"])
            st = pending[f]
            st["results"].append(res)
            done_count["n"] += 1
            if progress is not None:
                progress(done_count["n"], max(found_total["events"], done_count["n"]), "events weighed")
            if st["events"] is not None and len(st["results"]) == st["events"]:
                finish(f)

        if todo:
            run_tasks(tasks(), on_result, processes, scheduler)
        log = _merge(problem, files, parts, method, out, plot)
    workers = "dask" if scheduler is not None else int(processes)
    return WeighRun(log=log, files=tuple(str(f) for f in files),
                    computed=tuple(str(f) for f, _, _ in todo),
                    reused=tuple(str(f) for f in files if str(f) not in {str(g) for g, _, _ in todo}),
                    wall_time_s=time.perf_counter() - t_start, workers=workers)


def _merge(problem, files, parts, method, out: Path, plot: bool) -> TrafficLog:
    """One log of the files' parts, in path order: events and vehicles numbered over all."""
    results, offset, times = [], 0, {"events": 0.0, "detection": 0.0, "geometry": 0.0, "method": 0.0}
    for f in files:
        part = parts[f]
        times["events"] += float(part.get("events_s", 0.0))
        for res in part["results"]:
            local = res["index"]
            res = dict(res, index=offset + local, summary=dict(res["summary"], event=offset + local,
                                                                file_event=local, source=str(f)))
            for key in ("detection", "geometry", "method"):
                times[key] += float(res["times_s"][key])
            res["rows"] = [dict(r, spacings_m=tuple(r["spacings_m"]), axle_weights_N=tuple(r["axle_weights_N"]),
                                warnings=tuple(r["warnings"]),
                                **({"std_axle_weights_N": tuple(r["std_axle_weights_N"])}
                                   if r.get("std_axle_weights_N") is not None else {}))
                           for r in res["rows"]]
            if plot:
                res["plot_from"] = str(_part_path(out, f).with_suffix("") / f"{local:04d}" / "fit.png")
            results.append(res)
        offset += int(part["events"])
    rows = number_rows(results)
    notes = []
    if not problem.weighing_only:
        notes.append("the problem's vehicle table is ignored: the vehicles are found in the record")
    if not rows:
        notes.append(f"no vehicle found in the record{'s' if len(files) > 1 else ''} ({offset} event(s))")
    summaries = []
    for res in sorted(results, key=lambda r: r["index"]):
        s = dict(res["summary"])
        s["vehicle_numbers"] = [r.vehicle for r in rows if r.event == res["index"]]
        if plot:
            s["_plot_from"] = res.get("plot_from")
        summaries.append(s)
    return TrafficLog(rows=tuple(rows), method=method, events=tuple(summaries), notes=tuple(notes),
                      times_s=times)


# --------------------------------------------------------------------------- one vehicle
def found_vehicle_problem(problem, record):
    """The geometry-only problem of the one vehicle of ``record`` (a problem with an empty
    ``[vehicle]`` table, :attr:`bwim.problem.Problem.geometry_from_record`) and the
    :class:`~bwim.axle_detection.DetectedVehicle`: the whole record is the event (a crossing's
    record: no baseline to remove), its axles, speed and spacings found by
    :func:`bwim.axle_detection.detect_axles` and refined by the joint geometry-and-weight NLP
    (:func:`bwim.estimators.geometry.fit_geometry`) as :func:`weigh` finds them; ``bwim
    identify`` then weighs the record on that geometry (a
    :class:`~bwim.estimators.geometry.FittedVehicle`).  A ValueError in one line when the record
    holds no vehicle or more than one, or the geometry fit fails."""
    from bwim.axle_detection import detect_axles
    from bwim.estimators.geometry import fit_geometry
    from bwim.influence import resolve
    from bwim.record import Record

    _check_columns(problem, record)
    x = tuple(float(p) for p in problem.sensor_positions)
    detection = detect_axles((record.t, record.measured_moments), problem.bridge.span,
                             axle_detectors=problem.axle_detectors, sensor_positions=x)
    vehicles = list(detection.vehicles)
    if len(vehicles) == 1:
        event = Record(t=np.asarray(record.t, dtype=float),
                       measured_moments=np.asarray(record.measured_moments, dtype=float), sensor_positions=x)
        fit = fit_geometry(event, detection, resolve(problem, None))
        if not fit.solver.success:
            raise ValueError(f"identify: the [vehicle] table gives no geometry, and the geometry fit of the "
                             f"record's vehicle failed ({fit.solver.status}): give speed, entry_time and "
                             f"axle_spacings")
        vehicles = list(fit.vehicles)
    if len(vehicles) != 1:
        what = "no vehicle" if not vehicles else f"{len(vehicles)} vehicles (entry times " + ", ".join(
            f"{v.entry_time_s:.3f}" for v in vehicles) + " s)"
        raise ValueError(f"identify: the [vehicle] table gives no geometry, and the record holds {what}, "
                         f"not one: weigh it with bwim weigh, or give speed, entry_time and axle_spacings")
    v = vehicles[0]
    t = np.asarray(record.t, dtype=float)
    # a crossing's record starts as the front axle enters: a detected entry up to a few samples
    # before the first sample is that sample (else the record would not cover the crossing)
    dt = float(t[1] - t[0]) if t.size > 1 else 0.0
    if t[0] - 10 * dt <= v.entry_time_s < t[0]:
        v = replace(v, entry_time_s=float(t[0]))
    return event_problem(problem, [v]), v
