"""Problem files: reading and validating the TOML that describes an estimation problem.

This is the only module that knows the TOML keys.  A problem file has the sections

``[bridge]``        span, flexural_rigidity, mass_per_length, damping_ratio, elements
``[vehicle]``       the half-car (body_mass, ... , speed) or, for identification only,
                    ``axle_spacings`` (gaps from each axle to the next, front first) and ``speed``;
                    ``entry_time`` (default 0): time at which the front axle is at x = 0
``[[forces]]``      with a ``[vehicle]`` table of speed and entry_time only: prescribed moving
                    forces in place of the half-car (offset, static, harmonics or values)
``[[vehicles]]``    in place of ``[vehicle]``: an event of several vehicles, each with speed,
                    entry_time and a vehicle description (``file`` or inline)
``[traffic]``       in place of both: a continuous record of traffic (see below)
(none of them)      a weighing problem: bridge, sensors and measurement only; the vehicles
                    are found in a record by :func:`bwim.weigh` (:attr:`Problem.weighing_only`);
                    an empty ``[vehicle]`` table: one vehicle whose geometry (speed, entry
                    time, axles, spacings) ``bwim identify`` finds in the record
                    (:attr:`Problem.geometry_from_record`)
``[road]``          profile ("smooth", "ISO-A".."ISO-H" or a CSV path), seed
``[sensors]``       positions [m from the left support]; optional ``axle_detectors``: those of
                    the positions that serve as axle detectors (:mod:`bwim.axle_detection`)
``[measurement]``   sampling_rate [Hz], noise_level (Ep), noise_seed
``[simulation]``    optional: time_step [s], tail [s] of free vibration, modes_resolved
``[identification]`` optional estimator settings (see :class:`IdentificationSettings`)

Relative paths in a problem file are taken from the file's folder.  Every error names the key.
The vehicle tables become :attr:`Problem.passages`, what crosses the bridge, whose kind
:attr:`Problem.crosses` states: "vehicle", "forces" or "geometry".

Traffic
-------
``[traffic]`` makes the problem a continuous record of ``duration`` [s] from t = 0 (simulated by
:mod:`bwim.traffic`: vehicles on the bridge at once coupled in one event, the bridge vibrating
freely between events).  Keys: ``duration`` [s]; ``approach`` [s] (default 0): each event starts
this long before its first vehicle's front axle reaches x = 0, every vehicle of it on the
approach road.  The vehicles are either listed, ``[[traffic.vehicles]]`` with ``file`` (or the
description inline), ``speed`` [m/s] and one of ``entry_time`` [s] (front axle at x = 0),
``headway`` [s] (front axle at x = 0 this long after the previous vehicle's; the first's after
t = 0) or ``gap`` [s] (after the previous vehicle's rear axle passed x = 0); or drawn,
``[traffic.population]`` with ``seed``, ``speed`` and ``headway`` (a number or a distribution
table as in a study's ``[random]``: uniform, loguniform, normal, integers, choice, or
``{distribution = "exponential", mean, minimum}``: minimum + an exponential of mean - minimum),
``first_entry`` [s] (default 1), optional ``count`` (at most this many), and
``[[traffic.population.vehicles]]`` with ``file`` and ``share`` (relative frequency).  Drawn
vehicles arrive until the next would not leave the bridge before the record ends.  Every
vehicle must have left the bridge by ``duration``.  The passages are every vehicle of the
record in order of entry; :attr:`Problem.traffic_record` holds the rest.
"""
from __future__ import annotations

from dataclasses import dataclass, fields, replace
from pathlib import Path
import math
import tomllib

import numpy as np

from bwim.model.bridge import BridgeParameters
from bwim.model.vehicle import (Articulation, Axle, HalfCar, MovingForce, RigidBody,
                      RigidBodyVehicle)
from bwim.validation import (check_finite, check_input_file, check_finite_array, check_nonnegative,
                         check_positive, shorten, shown)


def _is_int(value) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def _check_seed(name: str, value) -> None:
    # numpy.random.default_rng takes non-negative integers only
    if not _is_int(value) or value < 0:
        raise ValueError(f"{name} must be a non-negative integer, got {shown(value)}")


@dataclass(frozen=True)
class RoadSettings:
    """``[road]``: profile is "smooth", "ISO-A".."ISO-H", or a CSV path (columns x, r)."""

    profile: str = "smooth"
    seed: int = 1

    def __post_init__(self):
        from bwim.model.road import ISO8608_CLASSES

        _check_seed("road.seed", self.seed)
        p = str(self.profile)
        if p.lower() == "smooth":
            return
        if p.upper().startswith("ISO"):
            # the spelling bwim.model.road accepts: "ISO-A".."ISO-H" (any case); "ISOA" would pass here
            # and fail later in iso8608_road
            key = p.upper().removeprefix("ISO-")
            if key not in ISO8608_CLASSES:
                raise ValueError(f"road.profile: unknown ISO 8608 class {shown(p)}; use smooth, "
                                 f"ISO-A..ISO-H or a CSV path")
            return
        if not p.lower().endswith(".csv"):
            raise ValueError(f"road.profile: {shown(p)} is neither 'smooth', an ISO 8608 class "
                             f"(ISO-A..ISO-H) nor a .csv file")


@dataclass(frozen=True)
class MeasurementSettings:
    """``[measurement]``: sampling_rate [Hz], noise_level Ep (Z + Ep std(Z) N(0,1)), noise_seed."""

    sampling_rate: float = 1000.0
    noise_level: float = 0.0
    noise_seed: int = 1

    def __post_init__(self):
        check_positive("measurement.sampling_rate", self.sampling_rate)
        check_nonnegative("measurement.noise_level", self.noise_level)
        _check_seed("measurement.noise_seed", self.noise_seed)


@dataclass(frozen=True)
class SimulationSettings:
    """``[simulation]``: integration and extent of the crossing.

    time_step : Newmark step h [s]; default the largest h <= 1 ms that divides the sampling
        interval.  Must resolve (>= 10 steps a period) the vehicle's modes and the first
        ``modes_resolved`` bridge modes.
    tail : free vibration after the rear axle has left [s].
    modes_resolved : bridge modes the time step must resolve.
    backend : "auto" (default: "compiled" when a C compiler is on PATH, the first crossing of a
        new structure through the MX graph while its library compiles; else "casadi" with a
        one-line note), "casadi" (the MX graph) or "compiled" (the same graph generated as C,
        compiled once per structure with the machine's C compiler and kept on disk; see
        :mod:`bwim.model.compiled`).  The record is the same to round-off.
    """

    time_step: float | None = None
    tail: float = 0.0
    modes_resolved: int = 3
    backend: str = "auto"

    def __post_init__(self):
        if self.time_step is not None:
            check_positive("simulation.time_step", self.time_step)
        check_nonnegative("simulation.tail", self.tail)
        if int(self.modes_resolved) != self.modes_resolved or self.modes_resolved < 1:
            raise ValueError(f"simulation.modes_resolved must be a positive integer, got "
                             f"{shown(self.modes_resolved)}")
        if self.backend not in ("auto", "casadi", "compiled"):
            raise ValueError(f"simulation.backend must be 'auto', 'casadi' or 'compiled', got "
                             f"{shown(self.backend)}")


@dataclass(frozen=True, init=False)
class IdentificationSettings:
    """``[identification]``: the estimator settings the problem file gives, every key optional.

    The keys are those of the methods' settings (:mod:`bwim.estimators.settings`:
    :class:`~bwim.estimators.settings.StaticSettings`, ``DPSettings``, ``MHESettings``, where each
    key's default, unit and meaning are written once); on construction an unknown key is a
    ValueError naming it and listing the valid keys, and every value is checked as its method's
    settings check it.  ``IdentificationSettings(weight_cap=3e5)`` or
    ``IdentificationSettings({"weight_cap": 3e5})``; ``dataclasses.replace(ident, solver="sqpmethod")``
    changes a key.  ``values``: the keys given; ``ident.<key>``: the value in effect (the given one,
    else the default); :meth:`settings`: the settings of a method.  The settings an estimator runs
    with, options included: :func:`bwim.estimators.settings.settings_for`.
    """

    values: dict

    def __init__(self, values: dict | None = None, **keys):
        from types import MappingProxyType

        from bwim.estimators.settings import check_table

        given = {**dict(values or {}), **keys}
        object.__setattr__(self, "values", MappingProxyType(given))
        object.__setattr__(self, "_by_class", check_table(given))

    def settings(self, method: str):
        """The settings of ``method`` ("static", "dp", "dp-usc", "mhe") the table gives."""
        from bwim.estimators.settings import settings_class

        return self._by_class[settings_class(method)]

    def __getattr__(self, name):
        # only the settings keys; everything else (and the dunders pickle asks for) is absent
        by_class = self.__dict__.get("_by_class")
        if by_class is not None and not name.startswith("_"):
            from bwim.estimators.settings import toml_keys

            for cls, settings in by_class.items():
                field_name = toml_keys(cls).get(name)
                if field_name is not None:
                    return getattr(settings, field_name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def __repr__(self) -> str:
        return f"IdentificationSettings({dict(self.values)!r})"

    def __reduce__(self):
        return (type(self), (dict(self.values),))


@dataclass(frozen=True)
class TrafficSettings:
    """``[traffic]``: a continuous record of ``duration`` [s] from t = 0; each simulated event
    starts ``approach`` [s] before its first vehicle's front axle is at x = 0.  ``population``:
    how the vehicles were given ("list", or "population seed N")."""

    duration: float
    approach: float = 0.0
    population: str = "list"

    def __post_init__(self):
        check_positive("traffic.duration", self.duration)
        check_nonnegative("traffic.approach", self.approach)
        object.__setattr__(self, "duration", float(self.duration))
        object.__setattr__(self, "approach", float(self.approach))

    def check(self, passages, span: float) -> None:
        """Every passage a vehicle model entering at t >= 0 (an event that would start before
        t = 0 starts at 0, with a shorter approach) and off the bridge by ``duration``; a
        ValueError naming the vehicle otherwise."""
        for j, p in enumerate(passages):
            if p.kind != "vehicle":
                raise ValueError(f"traffic.vehicles[{j}]: traffic is of vehicle models, got {p.kind}")
            if p.entry_time < 0:
                raise ValueError(f"traffic.vehicles[{j}].entry_time = {p.entry_time:g} s: the "
                                 f"record starts at t = 0")
            exit_ = p.entry_time + p.crossing_duration(span)
            if exit_ > self.duration:
                raise ValueError(f"traffic.vehicles[{j}]: leaves the bridge at {exit_:g} s, after "
                                 f"traffic.duration = {self.duration:g} s")


PASSAGE_KINDS = ("vehicle", "forces", "geometry")
"""What a :class:`Passage` is: a vehicle model, prescribed moving forces, or axle geometry only."""


@dataclass(frozen=True)
class Passage:
    """One crossing of the bridge: its speed, its entry time, its axles, and what it is.

    Axle i of the passage is at ``x_i(t) = v (t - entry_time) - offset_i`` (the positions of
    Eq. 3.57).  What crosses is stated by :attr:`kind`: a vehicle model (``vehicle``, simulated
    with the bridge, Sections 3.2.4-3.2.5), prescribed moving forces (``forces``, one per axle), or,
    for identification only, the axle geometry alone (neither).

    Parameters
    ----------
    speed : v [m/s], positive.
    entry_time : time at which the front axle is at x = 0 [s].
    axle_offsets : distance of each axle behind the front axle [m], starting at 0 and increasing.
        Taken from the vehicle's axles or the forces' offsets when not given (and checked against
        them when given); required for geometry only.
    vehicle : the vehicle model, or None.
    forces : the prescribed forces, one per axle, or None.
    """

    speed: float
    entry_time: float = 0.0
    axle_offsets: tuple[float, ...] | None = None
    vehicle: HalfCar | RigidBodyVehicle | None = None
    forces: tuple[MovingForce, ...] | None = None

    def __post_init__(self):
        check_positive("passage.speed", self.speed)
        check_finite("passage.entry_time", self.entry_time)
        object.__setattr__(self, "speed", float(self.speed))
        object.__setattr__(self, "entry_time", float(self.entry_time))
        if self.vehicle is not None and self.forces is not None:
            raise ValueError("passage: give either a vehicle model or prescribed forces, not both")
        own = None
        if self.vehicle is not None:
            if not isinstance(self.vehicle, (HalfCar, RigidBodyVehicle)):
                raise ValueError(f"passage.vehicle must be a HalfCar or a RigidBodyVehicle, got "
                                 f"{type(self.vehicle).__name__}")
            own = self.vehicle.axle_offsets
        elif self.forces is not None:
            forces = tuple(self.forces)
            if not forces or not all(isinstance(f, MovingForce) for f in forces):
                raise ValueError(f"passage.forces must be a non-empty sequence of MovingForce, got "
                                 f"{shown(self.forces)}")
            object.__setattr__(self, "forces", forces)
            own = [f.offset for f in forces]
        if self.axle_offsets is None:
            if own is None:
                raise ValueError("passage.axle_offsets: a passage of axle geometry only (no vehicle "
                                 "model, no forces) needs its axle offsets")
            offsets = own
        else:
            offsets = self.axle_offsets
        off = check_finite_array("passage.axle_offsets", offsets)
        if off.ndim != 1 or off.size == 0 or off[0] != 0 or np.any(np.diff(off) <= 0):
            raise ValueError(f"passage: axle offsets must start at 0 and increase, got {shown(off.tolist())}")
        if own is not None and not np.array_equal(off, np.asarray(own, dtype=float)):
            raise ValueError(f"passage.axle_offsets {shown(off.tolist())} differ from the "
                             f"{self.kind}'s {shown(np.asarray(own, dtype=float).tolist())}")
        object.__setattr__(self, "axle_offsets", tuple(float(o) for o in off))

    @property
    def kind(self) -> str:
        """"vehicle" (a vehicle model), "forces" (prescribed forces) or "geometry" (axles only)."""
        if self.vehicle is not None:
            return "vehicle"
        if self.forces is not None:
            return "forces"
        return "geometry"

    @property
    def n_axles(self) -> int:
        return len(self.axle_offsets)

    @property
    def static_axle_loads(self) -> np.ndarray | None:
        """N_i [N]: the vehicle's (Eq. 3.43, or its static solution), the forces' static values,
        or None for geometry only."""
        if self.vehicle is not None:
            return self.vehicle.static_axle_loads
        if self.forces is not None:
            return np.array([f.static for f in self.forces])
        return None

    def axle_positions(self, t) -> np.ndarray:
        """x_i(t) = v (t - entry_time) - offset_i [m], shape (len(t), n_axles)."""
        t = np.asarray(t, dtype=float)
        return self.speed * (t[:, None] - self.entry_time) - np.asarray(self.axle_offsets)[None, :]

    def crossing_duration(self, span: float) -> float:
        """Time from this passage's front axle at x = 0 to its rear axle at x = ``span`` [s]."""
        return (span + self.axle_offsets[-1]) / self.speed


@dataclass(frozen=True)
class Problem:
    """A validated estimation problem (see the module docstring for the file layout).

    What crosses the bridge is ``passages``, front (first to enter) first: one passage for a
    ``[vehicle]`` table (a half-car, axle spacings only, or, with ``[[forces]]``, the prescribed
    forces), one per ``[[vehicles]]`` entry.  :attr:`crosses` states once what they are; the
    axles are numbered across the event, front passage first.

    Rule (checked on construction): every passage is of one kind; prescribed forces cross as
    one passage (their values are timed from its entry, and the problem file gives one set).
    """

    bridge: BridgeParameters
    sensor_positions: tuple[float, ...]
    passages: tuple[Passage, ...]
    road: RoadSettings = RoadSettings()
    measurement: MeasurementSettings = MeasurementSettings()
    simulation: SimulationSettings = SimulationSettings()
    identification: IdentificationSettings = IdentificationSettings()
    source: Path | None = None
    traffic_record: TrafficSettings | None = None
    axle_detectors: tuple[float, ...] = ()
    weighing_only: bool = False
    """True for a problem file without a vehicle table: ``passages`` is ``()`` (the vehicles are
    found in the record by :func:`bwim.weigh`); simulate and identify refuse it
    (:meth:`require_passages`)."""
    geometry_from_record: bool = False
    """True for an empty ``[vehicle]`` table (weighing-only as well): one vehicle, whose geometry
    ``bwim identify`` finds in the record (:func:`bwim.weighing.found_vehicle_problem`)."""

    def __post_init__(self):
        pos = check_finite_array("sensors.positions", self.sensor_positions)
        if pos.ndim != 1 or pos.size == 0:
            raise ValueError(f"sensors.positions must be a non-empty list, got {shown(self.sensor_positions)}")
        for p in pos:
            if not 0.0 < p < self.bridge.span:
                raise ValueError(f"sensors.positions: {p} m is outside the span (0, {self.bridge.span}) m")
        object.__setattr__(self, "sensor_positions", tuple(float(p) for p in pos))
        object.__setattr__(self, "axle_detectors", _axle_detectors(self.axle_detectors, pos))
        passages = self.passages
        if self.geometry_from_record and not self.weighing_only:
            raise ValueError("geometry_from_record: a problem whose geometry is found in the record "
                             "is weighing-only (no passages)")
        if self.weighing_only:
            if passages not in ((), []) or self.traffic_record is not None:
                raise ValueError("a weighing-only problem has no passages and no [traffic]")
            object.__setattr__(self, "passages", ())
            return
        if not isinstance(passages, (tuple, list)) or not passages \
                or not all(isinstance(p, Passage) for p in passages):
            raise ValueError(f"passages must be a non-empty sequence of Passage, got {shown(passages)}")
        object.__setattr__(self, "passages", tuple(passages))
        kinds = [k for k in PASSAGE_KINDS if any(p.kind == k for p in passages)]
        if len(kinds) > 1:
            raise ValueError(f"passages: every passage of an event must be of one kind, got "
                             f"{' and '.join(kinds)} ({[p.kind for p in passages]})")
        if kinds == ["forces"] and len(passages) > 1:
            raise ValueError(f"passages: prescribed forces cross as one passage, got {len(passages)}")
        if self.traffic_record is not None:
            self.traffic_record.check(self.passages, self.bridge.span)

    @property
    def crosses(self) -> str:
        """What crosses the bridge, the kind of every passage (:data:`PASSAGE_KINDS`):
        "vehicle" (vehicle models: the crossing can be simulated), "forces" (prescribed moving
        forces: it can be simulated) or "geometry" (axles only: identification only); None for a weighing-only problem."""
        return self.passages[0].kind if self.passages else None

    def require_passages(self, what: str) -> None:
        """Refuse a weighing-only problem (no vehicle table) for ``what`` in one line."""
        if self.weighing_only:
            name = f" {self.source.name}" if self.source is not None else ""
            if self.geometry_from_record:
                raise ValueError(f"{what}: the problem{name}'s [vehicle] table gives no geometry (speed, "
                                 f"entry_time, axle_spacings) nor a vehicle model: its geometry is found "
                                 f"in a record by bwim identify (the command), not by {what}")
            raise ValueError(f"{what}: the problem{name} has no vehicle table ([vehicle], [[vehicles]] "
                             f"or [traffic]): it is a weighing problem; weigh a record with it "
                             f"(bwim weigh PROBLEM --measurements REC.csv, or bwim.weigh)")

    @property
    def static_axle_loads(self) -> np.ndarray | None:
        """N_i [N] of every axle of the event: the vehicles' (Eq. 3.43, or their static solution)
        or the prescribed forces' static values; None for geometry only."""
        if self.crosses in ("geometry", None):
            return None
        return np.concatenate([p.static_axle_loads for p in self.passages])

    def axle_positions(self, t) -> np.ndarray:
        """Positions of every axle of the event at times ``t`` [m], (len(t), n_axles); axles
        numbered across the event, front vehicle first."""
        return np.hstack([p.axle_positions(t) for p in self.passages])

    @property
    def n_axles(self) -> int:
        """Axles of the whole event."""
        return sum(p.n_axles for p in self.passages)

    @property
    def time_on_bridge(self) -> tuple[float, float]:
        """(first entry of a front axle at x = 0, last exit of a rear axle at x = L) [s]."""
        start = min(p.entry_time for p in self.passages)
        end = max(p.entry_time + p.crossing_duration(self.bridge.span) for p in self.passages)
        return start, end

    def resolve_path(self, value: str) -> Path:
        p = Path(value)
        if not p.is_absolute() and self.source is not None:
            p = self.source.parent / p
        return p


_HALF_CAR_KEYS = {f.name for f in fields(HalfCar)}


def _section(data: dict, name: str, required: bool = True) -> dict:
    if name not in data:
        if required:
            raise ValueError(f"problem: missing section [{name}]")
        return {}
    sec = data.pop(name)
    if not isinstance(sec, dict):
        raise ValueError(f"problem: [{name}] must be a table")
    return dict(sec)


def _take(section: dict, sec_name: str, key: str, default=..., kind=None):
    if key not in section:
        if default is ...:
            raise ValueError(f"problem: missing key {sec_name}.{key}")
        return default
    value = section.pop(key)
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{sec_name}.{key} must be a number, got {shown(value)}")
        if not math.isfinite(value):
            raise ValueError(f"{sec_name}.{key} must be finite, got {shown(value)}")
        return float(value)
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{sec_name}.{key} must be an integer, got {shown(value)}")
        return value
    return value


def _no_leftovers(section: dict, sec_name: str):
    if section:
        raise ValueError(f"problem: unknown key(s) in [{sec_name}]: {shorten(', '.join(sorted(section)))}")


def problem_from_dict(data: dict, source: Path | None = None) -> Problem:
    """Validate a parsed problem file (a dict as ``tomllib`` returns it)."""
    data = dict(data)
    b = _section(data, "bridge")
    bridge = BridgeParameters(
        span=_take(b, "bridge", "span", kind=float),
        flexural_rigidity=_take(b, "bridge", "flexural_rigidity", kind=float),
        mass_per_length=_take(b, "bridge", "mass_per_length", kind=float),
        damping_ratio=_take(b, "bridge", "damping_ratio", 0.02),
        elements=_take(b, "bridge", "elements", 30, kind=int),
        support_rotational_stiffness=_take(b, "bridge", "support_rotational_stiffness", 0.0),
        support_vertical_stiffness=_take(b, "bridge", "support_vertical_stiffness", math.inf),
    )
    _no_leftovers(b, "bridge")

    traffic = None
    found_geometry = False
    if "traffic" in data:
        if "vehicle" in data or "vehicles" in data or "forces" in data:
            raise ValueError("problem: [traffic] replaces [vehicle], [[vehicles]] and [[forces]]; "
                             "give only [traffic]")
        traffic, passages = _traffic(_section(data, "traffic"), source, bridge.span)
    elif "vehicles" in data:
        if "vehicle" in data:
            raise ValueError("problem: give either [vehicle] or [[vehicles]], not both")
        if "forces" in data:
            raise ValueError("problem: [[forces]] replace the vehicle model of a [vehicle] table; "
                             "give either [[vehicles]] or [[forces]], not both")
        passages = _vehicles(data.pop("vehicles"), source)
    elif "vehicle" in data and data["vehicle"] == {} and "forces" not in data:
        data.pop("vehicle")
        passages, found_geometry = (), True    # one vehicle, its geometry found in the record
    elif "vehicle" in data or "forces" in data:
        passages = (_vehicle_table(_section(data, "vehicle"), data, source),)
    else:
        passages = ()                          # a weighing problem: bwim.weigh finds the vehicles

    r = _section(data, "road", required=False)
    road = RoadSettings(profile=_take(r, "road", "profile", "smooth"),
                        seed=_take(r, "road", "seed", 1, kind=int))
    _no_leftovers(r, "road")

    s = _section(data, "sensors")
    sensors = _take(s, "sensors", "positions")
    detectors = _take(s, "sensors", "axle_detectors", ())
    _no_leftovers(s, "sensors")

    m = _section(data, "measurement", required=False)
    measurement = MeasurementSettings(
        sampling_rate=_take(m, "measurement", "sampling_rate", 1000.0, kind=float),
        noise_level=_take(m, "measurement", "noise_level", 0.0, kind=float),
        noise_seed=_take(m, "measurement", "noise_seed", 1, kind=int))
    _no_leftovers(m, "measurement")

    sim = _section(data, "simulation", required=False)
    simulation = SimulationSettings(
        time_step=_take(sim, "simulation", "time_step", None),
        tail=_take(sim, "simulation", "tail", 0.0, kind=float),
        modes_resolved=_take(sim, "simulation", "modes_resolved", 3, kind=int),
        backend=_take(sim, "simulation", "backend", "auto"))
    _no_leftovers(sim, "simulation")

    ident = _section(data, "identification", required=False)
    identification = IdentificationSettings(ident)

    _no_leftovers(data, "problem file top level")
    return Problem(bridge=bridge, sensor_positions=sensors, passages=passages, road=road,
                   measurement=measurement, simulation=simulation, identification=identification,
                   source=source, traffic_record=traffic, axle_detectors=detectors,
                   weighing_only=not passages, geometry_from_record=found_geometry)


def _axle_detectors(value, positions) -> tuple[float, ...]:
    """``[sensors] axle_detectors``: a list of distinct sensor positions [m] (each one of
    ``positions``), in the order given."""
    if not isinstance(value, (list, tuple)):
        raise ValueError(f"sensors.axle_detectors must be a list of sensor positions [m], got {shown(value)}")
    out = []
    for d in value:
        if isinstance(d, bool) or not isinstance(d, (int, float, np.integer, np.floating)) \
                or not math.isfinite(d):
            raise ValueError(f"sensors.axle_detectors: {shown(d)} is not a finite number [m]")
        match = np.flatnonzero(np.abs(np.asarray(positions) - d) <= 1e-9 * max(1.0, abs(d)))
        if match.size == 0:
            raise ValueError(f"sensors.axle_detectors: {d} m is not one of sensors.positions "
                             f"{[float(p) for p in positions]}")
        if float(positions[match[0]]) in out:
            raise ValueError(f"sensors.axle_detectors: {d} m is given twice")
        out.append(float(positions[match[0]]))
    return tuple(out)


def _vehicle_table(v: dict, data: dict, source: Path | None) -> Passage:
    """The one passage of a ``[vehicle]`` table: ``speed``, ``entry_time`` and the half-car, or
    ``axle_spacings`` (geometry only), or nothing more when ``[[forces]]`` (taken from ``data``)
    replace the vehicle."""
    speed = _take(v, "vehicle", "speed", kind=float)
    check_positive("vehicle.speed", speed)
    entry_time = _take(v, "vehicle", "entry_time", 0.0, kind=float)
    if "forces" in data:
        forces = _moving_forces(data.pop("forces"), source)
        if v:
            raise ValueError("vehicle: with [[forces]] the [vehicle] table takes only speed and "
                             f"entry_time, got {', '.join(sorted(v))}")
        return Passage(speed, entry_time, forces=forces)
    if "axle_spacings" in v:
        spacings = check_finite_array("vehicle.axle_spacings", _take(v, "vehicle", "axle_spacings"))
        if spacings.ndim != 1 or np.any(spacings <= 0):
            raise ValueError(f"vehicle.axle_spacings must be positive gaps, got {shown(spacings.tolist())}")
        if any(k in v for k in _HALF_CAR_KEYS):
            raise ValueError("vehicle: give either the half-car parameters or axle_spacings, not both")
        _no_leftovers(v, "vehicle")
        return Passage(speed, entry_time, axle_offsets=tuple(np.concatenate([[0.0], np.cumsum(spacings)])))
    kwargs = {}
    for key in _HALF_CAR_KEYS:
        default = (0.0, 0.0) if key == "tyre_damping" else ...
        kwargs[key] = _take(v, "vehicle", key, default)
    vehicle = HalfCar(**kwargs)
    _no_leftovers(v, "vehicle")
    return Passage(speed, entry_time, vehicle=vehicle)


VEHICLE_MODELS = ("half-car", "rigid-bodies")


def vehicle_from_dict(table: dict, name: str):
    """A vehicle model from a table: ``model = "half-car"`` with the half-car keys, or
    ``model = "rigid-bodies"`` with ``[[bodies]]`` (mass, pitch_inertia, cg), ``[[axles]]``
    (position, mass, suspension_stiffness, suspension_damping, tyre_stiffness, tyre_damping,
    body) and optional ``[[articulations]]`` (position, front_body, rear_body); positions and
    cg in metres behind the front axle."""
    t = dict(table)
    model = _take(t, name, "model", "half-car")
    label = _take(t, name, "name", name)
    if model == "half-car":
        kwargs = {k: _take(t, name, k, (0.0, 0.0) if k == "tyre_damping" else ...)
                  for k in _HALF_CAR_KEYS}
        _no_leftovers(t, name)
        return HalfCar(**kwargs)
    if model != "rigid-bodies":
        raise ValueError(f"{name}.model must be one of {', '.join(VEHICLE_MODELS)}, got {shown(model)}")

    def rows(key, cls, fields_, required=True):
        entries = _take(t, name, key, ... if required else [])
        out = []
        for j, entry in enumerate(entries):
            e = dict(entry)
            sec = f"{name}.{key}[{j}]"
            kw = {}
            for f_, default, kind in fields_:
                kw[f_] = _take(e, sec, f_, default, kind=kind)
            _no_leftovers(e, sec)
            out.append(cls(**kw))
        return tuple(out)

    bodies = rows("bodies", RigidBody, [("mass", ..., float), ("pitch_inertia", ..., float),
                                         ("cg", ..., float)])
    axles = rows("axles", Axle, [("position", ..., float), ("mass", ..., float),
                                 ("suspension_stiffness", ..., float),
                                 ("suspension_damping", 0.0, float),
                                 ("tyre_stiffness", ..., float), ("tyre_damping", 0.0, float),
                                 ("body", 0, int)])
    arts = rows("articulations", Articulation, [("position", ..., float), ("front_body", 0, int),
                                                ("rear_body", 1, int)], required=False)
    _no_leftovers(t, name)
    return RigidBodyVehicle(bodies, axles, arts, name=str(label))


def load_vehicle(path) -> object:
    """A vehicle description file (TOML, see :func:`vehicle_from_dict`)."""
    try:
        data, path = read_toml(path, "vehicle file")
    except FileNotFoundError as exc:  # inside a problem file: a bad value, like any other key
        raise ValueError(str(exc)) from None
    return vehicle_from_dict(data, path.stem)


def _vehicles(entries, source: Path | None) -> tuple[Passage, ...]:
    """``[[vehicles]]``: each with ``speed``, ``entry_time`` and either ``file`` (a vehicle
    description, relative to the problem file) or the description inline."""
    if not isinstance(entries, list) or not entries:
        raise ValueError("vehicles: must be an array of tables [[vehicles]]")
    out = []
    for j, entry in enumerate(entries):
        e = dict(entry)
        name = f"vehicles[{j}]"
        speed = _take(e, name, "speed", kind=float)
        check_positive(f"{name}.speed", speed)
        entry_time = _take(e, name, "entry_time", 0.0, kind=float)
        if "file" in e:
            path = _vehicle_file(e, name, source)
            _no_leftovers(e, name)
            vehicle = load_vehicle(path)
        else:
            vehicle = vehicle_from_dict(e, name)
        out.append(Passage(speed, entry_time, vehicle=vehicle))
    return tuple(out)


_POPULATION_KEYS = ("seed", "speed", "headway", "first_entry", "count", "vehicles")


def _vehicle_file(e: dict, name: str, source: Path | None) -> Path:
    """An entry's ``file``, relative to the problem file."""
    path = Path(_take(e, name, "file"))
    if not path.is_absolute() and source is not None:
        path = source.parent / path
    return path


def _vehicle_at(e: dict, name: str, source: Path | None):
    """The vehicle model of a traffic entry: ``file`` (relative to the problem file) or inline."""
    if "file" in e:
        return load_vehicle(_vehicle_file(e, name, source))
    return vehicle_from_dict(e, name)


def _traffic(t: dict, source: Path | None, span: float) -> tuple[TrafficSettings, tuple[Passage, ...]]:
    """``[traffic]``: duration, approach and either ``[[traffic.vehicles]]`` or
    ``[traffic.population]`` (see the module docstring); the settings and every passage."""
    duration = _take(t, "traffic", "duration", kind=float)
    approach = _take(t, "traffic", "approach", 0.0, kind=float)
    settings = TrafficSettings(duration, approach)          # checks both before the vehicles
    has_list, has_pop = "vehicles" in t, "population" in t
    if has_list == has_pop:
        raise ValueError("traffic: give either [[traffic.vehicles]] or [traffic.population]")
    if has_list:
        entries = _take(t, "traffic", "vehicles")
        _no_leftovers(t, "traffic")
        if not isinstance(entries, list) or not entries:
            raise ValueError("traffic.vehicles: must be an array of tables [[traffic.vehicles]]")
        passages = []
        for j, entry in enumerate(entries):
            e = dict(entry)
            name = f"traffic.vehicles[{j}]"
            speed = _take(e, name, "speed", kind=float)
            check_positive(f"{name}.speed", speed)
            timing = [k for k in ("entry_time", "headway", "gap") if k in e]
            if len(timing) != 1:
                raise ValueError(f"{name}: give exactly one of entry_time, headway or gap, got "
                                 f"{', '.join(timing) or 'none'}")
            value = _take(e, name, timing[0], kind=float)
            if timing[0] != "entry_time":
                check_positive(f"{name}.{timing[0]}", value)
            vehicle = _vehicle_at(e, name, source)
            _no_leftovers(e, name)
            prev = passages[-1] if passages else None
            if timing[0] == "entry_time":
                entry_time = value
            elif timing[0] == "headway":
                entry_time = (prev.entry_time if prev else 0.0) + value
            else:
                entry_time = (prev.entry_time + prev.axle_offsets[-1] / prev.speed if prev else 0.0) + value
            if prev is not None and entry_time < prev.entry_time:
                raise ValueError(f"{name}.entry_time = {entry_time:g} s is before the previous "
                                 f"vehicle's ({prev.entry_time:g} s): list the vehicles in order of entry")
            passages.append(Passage(speed, entry_time, vehicle=vehicle))
        return settings, tuple(passages)
    pop = _take(t, "traffic", "population")
    _no_leftovers(t, "traffic")
    if not isinstance(pop, dict):
        raise ValueError("traffic.population must be a table")
    pop = dict(pop)
    name = "traffic.population"
    seed = _take(pop, name, "seed", kind=int)
    _check_seed(f"{name}.seed", seed)
    speed = _distribution(pop, name, "speed")
    headway = _distribution(pop, name, "headway")
    first = _take(pop, name, "first_entry", 1.0, kind=float)
    check_nonnegative(f"{name}.first_entry", first)
    count = _take(pop, name, "count", None, kind=int)
    if count is not None:
        check_positive(f"{name}.count", count)
    entries = _take(pop, name, "vehicles")
    _no_leftovers(pop, name)
    if not isinstance(entries, list) or not entries:
        raise ValueError(f"{name}.vehicles: must be an array of tables [[{name}.vehicles]]")
    models, shares = [], []
    for j, entry in enumerate(entries):
        e = dict(entry)
        vname = f"{name}.vehicles[{j}]"
        share = _take(e, vname, "share", 1.0, kind=float)
        check_positive(f"{vname}.share", share)
        models.append(_vehicle_at(e, vname, source))
        _no_leftovers(e, vname)
        shares.append(share)
    passages = draw_traffic(models, shares, speed, headway, seed, settings, first, count, span)
    if not passages:
        raise ValueError(f"{name}: no vehicle fits in traffic.duration = {duration:g} s")
    return replace(settings, population=f"population seed {seed}"), passages


def _distribution(table: dict, sec: str, key: str):
    """A number or a distribution table (a study's, or exponential with mean and minimum)."""
    spec = _take(table, sec, key)
    where = f"{sec}.{key}"
    if isinstance(spec, dict):
        spec = dict(spec)
        if spec.get("distribution") == "exponential":
            mean = _take(dict(spec), where, "mean", kind=float)
            minimum = _take(dict(spec), where, "minimum", 0.0, kind=float)
            extra = sorted(set(spec) - {"distribution", "mean", "minimum"})
            if extra:
                raise ValueError(f"{where}: unknown key(s) {', '.join(extra)} for an exponential distribution")
            check_nonnegative(f"{where}.minimum", minimum)
            if not mean > minimum:
                raise ValueError(f"{where}.mean must exceed its minimum {minimum:g}, got {mean:g}")
            return spec
        from bwim.studies.study import _check_distribution

        _check_distribution(where, spec)
        return spec
    if isinstance(spec, bool) or not isinstance(spec, (int, float)):
        raise ValueError(f"{where} must be a number or a distribution table, got {shown(spec)}")
    check_positive(where, spec)
    return float(spec)


def _draw_value(spec, rng) -> float:
    if not isinstance(spec, dict):
        return float(spec)
    if spec["distribution"] == "exponential":
        lo = float(spec.get("minimum", 0.0))
        return lo + float(rng.exponential(float(spec["mean"]) - lo))
    from bwim.studies.study import _draw

    return float(_draw(spec, rng))


def draw_traffic(models, shares, speed, headway, seed: int, settings: TrafficSettings,
                 first_entry: float = 1.0, count: int | None = None, span: float | None = None
                 ) -> tuple[Passage, ...]:
    """Vehicles drawn from ``models`` with relative frequencies ``shares``, speeds and headways
    (numbers or distribution tables, see the module docstring) from
    ``numpy.random.default_rng(seed)``: the first front axle at x = 0 at ``first_entry`` [s],
    each next one a headway after the previous; drawn until ``count`` or until a vehicle would
    not leave a bridge of ``span`` [m] (default 0: its rear axle passes x = 0) before
    ``settings.duration``.  A function of its arguments only."""
    rng = np.random.default_rng(seed)
    p = np.asarray(shares, dtype=float)
    p = p / p.sum()
    out, entry = [], max(float(first_entry), settings.approach)
    while count is None or len(out) < count:
        model = models[int(rng.choice(len(models), p=p))]
        v = _draw_value(speed, rng)
        if not v > 0:
            raise ValueError(f"traffic.population.speed: drew {v:g} m/s; speeds must be positive")
        passage = Passage(v, entry, vehicle=model)
        if entry + passage.crossing_duration(span or 0.0) > settings.duration:
            break
        out.append(passage)
        h = _draw_value(headway, rng)
        if not h > 0:
            raise ValueError(f"traffic.population.headway: drew {h:g} s; headways must be positive")
        entry += h
    return tuple(out)


def _moving_forces(entries, source: Path | None) -> tuple[MovingForce, ...]:
    """``[[forces]]``: offset, static, harmonics = [{amplitude, frequency, phase}] or
    values = "file.csv" (columns t, F_1..F_n; force j takes column F_j)."""
    if not isinstance(entries, list) or not entries:
        raise ValueError("forces: must be an array of tables [[forces]]")
    out = []
    for j, entry in enumerate(entries):
        e = dict(entry)
        name = f"forces[{j}]"
        offset = _take(e, name, "offset", 0.0 if j == 0 else ..., kind=float)
        static = _take(e, name, "static", kind=float)
        harmonics = []
        for k, hmn in enumerate(_take(e, name, "harmonics", [])):
            hmn = dict(hmn)
            harmonics.append((_take(hmn, f"{name}.harmonics[{k}]", "amplitude", kind=float),
                              _take(hmn, f"{name}.harmonics[{k}]", "frequency", kind=float),
                              _take(hmn, f"{name}.harmonics[{k}]", "phase", 0.0, kind=float)))
            _no_leftovers(hmn, f"{name}.harmonics[{k}]")
        values_t = values = None
        if "values" in e:
            path = Path(_take(e, name, "values"))
            if not path.is_absolute() and source is not None:
                path = source.parent / path
            if not path.exists():
                raise ValueError(f"{name}.values: file {shown(str(path))} does not exist")
            try:
                table = np.genfromtxt(path, delimiter=",", names=True, encoding="utf-8-sig")
            except (ValueError, OSError) as exc:     # not text, a folder, ...
                raise ValueError(f"{name}.values: {shown(str(path))} is not a readable CSV file "
                                 f"({shorten(str(exc))})") from None
            if table.dtype.names is None:
                raise ValueError(f"{name}.values: {shown(str(path))} needs a header line and "
                                 f"columns t and F_{j + 1}")
            col = f"F_{j + 1}"
            if "t" not in table.dtype.names or col not in table.dtype.names:
                raise ValueError(f"{name}.values: {path} needs columns t and {col}")
            values_t = tuple(check_finite_array(f"{name}.values t", table["t"]))
            values = tuple(check_finite_array(f"{name}.values {col}", table[col]))
        _no_leftovers(e, name)
        out.append(MovingForce(offset=offset, static=static, harmonics=tuple(harmonics),
                               values_t=values_t, values=values))
    offsets = [f.offset for f in out]
    if offsets[0] != 0 or np.any(np.diff(offsets) <= 0):
        raise ValueError(f"forces: the offsets must start at 0 (forces[0]) and increase, got {offsets}")
    return tuple(out)


def read_toml(path, kind: str) -> tuple[dict, Path]:
    """The tables of a TOML file of the given kind ("problem file", "study file", ...) and its
    path; FileNotFoundError or a ValueError naming the file when it is missing, a folder, not
    UTF-8 text (a leading byte-order mark is accepted) or not TOML."""
    path = Path(path)
    label = f"{kind} {shown(str(path))}"
    check_input_file(path, label)
    try:
        text = path.read_bytes().decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{label} is not UTF-8 text (byte {exc.object[exc.start]:#04x} at "
                         f"offset {exc.start}): is it the right file?") from None
    try:
        return tomllib.loads(text), path
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{label}: not valid TOML: {exc}") from None


def load_problem(path) -> Problem:
    """Read and validate a problem file; errors name the file and the key."""
    data, path = read_toml(path, "problem file")
    try:
        return problem_from_dict(data, source=path.resolve())
    except ValueError as exc:
        raise ValueError(f"{shorten(str(path))}: {exc}") from None
