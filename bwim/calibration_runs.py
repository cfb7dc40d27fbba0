"""The runs file of ``bwim calibrate`` (RUNS.toml): calibration runs and their settings.

Each ``[[runs]]`` table names a measurement file and the truck that crossed (a vehicle file, or
its axle weights and spacings), read into a :class:`bwim.calibration.CalibrationRun`; the optional
``[calibration]`` table holds the keyword settings of :func:`bwim.calibration.calibrate`.
:func:`calibrate_runs_file` reads both and calibrates.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from bwim.calibration import QUANTITIES, Calibration, CalibrationRun, calibrate, check_run_fits
from bwim.validation import check_finite_array, check_positive

_RUN_KEYS = {"name", "measurements", "truck", "axle_weights", "axle_spacings", "axle_count",
             "speed", "entry_time"}
_SETTINGS_KEYS = {"quantity", "grid_spacing", "regularization", "vibration", "vibration_modes",
                  "vibration_envelope", "zero_at_supports"}


def load_runs(path, problem) -> tuple[tuple[CalibrationRun, ...], dict]:
    """Read a RUNS.toml file: the calibration runs and the ``[calibration]`` settings.

    Layout (paths relative to the file)::

        [calibration]                 # optional
        quantity = "moment"           # or "strain": what the M_j columns of the files hold
        grid_spacing = 0.5            # [m]
        regularization = "gcv"        # "gcv", "none" or a number >= 0
        vibration = "auto"            # "auto", "none" or the bridge's frequencies [Hz]
        vibration_modes = 1           # how many frequencies "auto" looks for
        vibration_envelope = 3.0      # periods between the vibration amplitude's hats
        zero_at_supports = "auto"     # true, false or "auto"

        [[runs]]
        name = "2-axle at 10 m/s"     # optional
        measurements = "run1.csv"     # t, M_1..M_k
        truck = "../vehicles/two_axle.toml"   # a vehicle file: axle offsets and static weights,
        axle_weights = [...]          #   and/or the weights [N] from a static scale
        axle_spacings = [4.26]        #   with the gaps [m] between axles when no truck file
        axle_count = 2                # optional: axles the axle detectors counted
        speed = 10.0                  # [m/s]
        entry_time = 0.0              # [s], front axle at x = 0

    Every error names the file, the run and the key.
    """
    from bwim.io import read_measurements
    from bwim.problem import load_vehicle, read_toml

    data, path = read_toml(path, "runs file")
    label = f"runs file {path}"
    data = dict(data)
    settings = data.pop("calibration", {})
    if not isinstance(settings, dict):
        raise ValueError(f"{label}: [calibration] must be a table")
    settings = dict(settings)
    unknown = sorted(set(settings) - _SETTINGS_KEYS)
    if unknown:
        raise ValueError(f"{label}: unknown key(s) in [calibration]: {', '.join(unknown)}")
    entries = data.pop("runs", None)
    if data:
        raise ValueError(f"{label}: unknown top-level key(s): {', '.join(sorted(data))}")
    if not isinstance(entries, list) or not entries:
        raise ValueError(f"{label}: needs at least one [[runs]] table")
    runs = []
    for j, entry in enumerate(entries):
        where = f"{label}, runs[{j}]"
        if not isinstance(entry, dict):
            raise ValueError(f"{where}: must be a table [[runs]]")
        e = dict(entry)
        unknown = sorted(set(e) - _RUN_KEYS)
        if unknown:
            raise ValueError(f"{where}: unknown key(s) {', '.join(unknown)}")
        for key in ("measurements", "speed"):
            if key not in e:
                raise ValueError(f"{where}: missing key {key}")
        name = str(e.get("name", Path(str(e["measurements"])).stem))
        weights = e.get("axle_weights")
        if "truck" in e:
            if "axle_spacings" in e:
                raise ValueError(f"{where}: give either truck or axle_spacings, not both")
            truck_path = Path(e["truck"])
            if not truck_path.is_absolute():
                truck_path = path.parent / truck_path
            try:
                truck = load_vehicle(truck_path)
            except ValueError as exc:
                raise ValueError(f"{where}: truck: {exc}") from None
            offsets = np.asarray(truck.axle_offsets, dtype=float)
            if weights is None:
                weights = truck.static_axle_loads
            elif np.size(weights) != offsets.size:
                raise ValueError(f"{where}: axle_weights has {np.size(weights)} value(s) but the "
                                 f"truck {truck_path.name} has {offsets.size} axles")
        else:
            if weights is None or "axle_spacings" not in e:
                raise ValueError(f"{where}: give truck (a vehicle file) or both axle_weights and "
                                 f"axle_spacings")
            spacings = check_finite_array(f"{where}: axle_spacings", e["axle_spacings"])
            if spacings.ndim != 1 or np.any(spacings <= 0):
                raise ValueError(f"{where}: axle_spacings must be positive gaps [m], got "
                                 f"{spacings.tolist()}")
            if np.size(weights) != spacings.size + 1:
                raise ValueError(f"{where}: {np.size(weights)} axle_weights but "
                                 f"{spacings.size} axle_spacings: a truck of n axles has n - 1 "
                                 f"spacings")
            offsets = np.concatenate([[0.0], np.cumsum(spacings)])
        meas_path = Path(e["measurements"])
        if not meas_path.is_absolute():
            meas_path = path.parent / meas_path
        try:
            rec = read_measurements(meas_path)
        except (ValueError, FileNotFoundError) as exc:
            raise type(exc)(f"{where}: {exc}") from None
        try:
            run = CalibrationRun(t=rec.t, measured=rec.measured_moments, axle_weights=weights,
                                 axle_offsets=offsets, speed=e["speed"],
                                 entry_time=e.get("entry_time", 0.0), name=name,
                                 axle_count=e.get("axle_count"))
            check_run_fits(run, problem.bridge.span, len(problem.sensor_positions))
        except ValueError as exc:
            raise ValueError(f"{where} (measurements {meas_path.name}): {exc}") from None
        if len({r.name for r in runs} | {run.name}) == len(runs):
            raise ValueError(f"{where}: another run is already named {run.name!r}")
        runs.append(run)
    return tuple(runs), settings


def calibrate_runs_file(problem, path) -> tuple[Calibration, tuple[CalibrationRun, ...]]:
    """Calibrate ``problem``'s influence lines from the runs of a RUNS.toml file (:func:`load_runs`)
    with its ``[calibration]`` settings (each absent one takes :func:`bwim.calibration.calibrate`'s
    default); returns the calibration and the runs.  Every error names the file."""
    runs, settings = load_runs(path, problem)
    runs_label = f"runs file {path}"
    quantity = settings.get("quantity", "moment")
    if quantity not in QUANTITIES:
        raise ValueError(f"{runs_label}: calibration.quantity must be one of {', '.join(QUANTITIES)}, got {quantity!r}")
    spacing = settings.get("grid_spacing")
    if spacing is not None:
        check_positive(f"{runs_label}: calibration.grid_spacing", spacing)
    zero = settings.get("zero_at_supports", "auto")
    try:
        cal = calibrate(problem, runs, grid_spacing=spacing,
                        regularization=settings.get("regularization", "gcv"),
                        vibration=settings.get("vibration", "auto"),
                        vibration_modes=settings.get("vibration_modes", 1),
                        vibration_envelope=settings.get("vibration_envelope", 3.0),
                        zero_at_supports=zero, quantity=quantity)
    except ValueError as exc:
        raise ValueError(f"{runs_label}: {exc}") from None
    return cal, runs
