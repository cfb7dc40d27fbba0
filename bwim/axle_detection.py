"""Axles and speed from the signals (free-of-axle-detector, FAD): per event, each vehicle's
entry time, speed, axle count and spacings, found in the bridge's own moments.

Physics.  The static moment at section ``x_j`` under an axle load ``P`` at ``x`` is ``P IL_j(x)``
with the simply supported influence line (Eq. 3.54's static part) piecewise linear: its slope
jumps by ``+(L - x_j)/L`` at the entry ``x = 0``, by ``-1`` at the section and by ``+x_j/L`` at
the exit ``x = L``.  An axle at constant speed ``v`` passing ``x = 0`` at ``T`` therefore gives

    d^2 M_j / dt^2 = P v [ (L - x_j)/L delta(t - T) - delta(t - T - x_j/v) + x_j/L delta(t - T - L/v) ]

plus the smooth part (bridge vibration, dynamic axle loads).  The section's kink, the same
``-P v`` at every section, is the feature; gauges near the supports (axle detectors, e.g. 1 m
and L - 1 m) have small moments, hence small noise (Ep std(M_j)) and sharp kinks.

Method (per event, a :class:`~bwim.record.Record` with the baseline removed, e.g. from
:func:`bwim.events.event_records`):

1. ``h_j = -d^2 M_j / dt^2`` by a Savitzky-Golay filter (quadratic; Savitzky & Golay 1964) whose
   window spans ``window`` metres of travel (``detector_window`` for axle detectors) at the
   current speed; its white-noise level ``sigma_hj = sigma_j ||c||`` from the gauge's noise
   :func:`bwim.trust.noise_sigma` and the filter's coefficients ``c``.
2. **Speed** by delay-and-sum (a matched filter over the gauges): with slowness ``s = 1/v``, the
   stack ``S(T) = sum_j w_j [h_j(T + x_j s) - (L - x_j)/L h_j(T) - x_j/L h_j(T + L s)]`` with
   ``w_j = 1/sigma_hj^2``, normalised to unit noise, peaks at each axle's ``T``; ``s`` maximises
   the energy of its positive part on a grid of speeds (``min_speed`` .. ``max_speed``), refined
   by a parabola.  The filters are rebuilt at the found speed and the search repeated once.
3. **Axles**: the peaks of ``S`` above ``threshold`` (noise units) and above
   ``relative_threshold`` of the highest, at least ``min_spacing`` apart.  **Vehicles**: axles
   more than ``max_spacing`` metres apart start a new vehicle; each vehicle's speed is searched
   again over its own window (vehicles of one event may drive at different speeds); a group of
   one axle is no vehicle.
4. **Passage times**: per axle and gauge the peak of ``h_j`` nearest ``T_i + x_j s`` (within half a
   window), refined by a parabola through three samples; then per vehicle the weighted
   least-squares line ``t_ij = T_i + s x_j`` (one slowness, one ``T_i`` per axle, weights
   ``1/sigma_hj^2``) gives the speed, the entry time ``T_1`` and the spacings
   ``(T_{i+1} - T_i) / s``; the weighted RMS of its residual [s] is the fit's quality.

Limits.  The speed is one constant speed per vehicle (no acceleration).  Two kinks closer than
about one filter window (``window`` metres; ``detector_window`` at detectors, but at least
five samples: ``5 v / fs`` metres) merge: with the quarter-point gauges alone tandem and tridem
axles (1.2-1.4 m) are resolved only at low speeds or high sampling rates, and a merged group
comes back as one axle at its centre (fewer axles, wrong spacings); axle detectors resolve
them.  An axle lighter than ``relative_threshold`` of the heaviest, or whose kink is below
``threshold`` times the stack's noise, is missed.  Vehicles closer than ``max_spacing`` are one
vehicle; a vehicle with a spacing above it is split.  Two vehicles on the bridge at once are
found when their kinks do not coincide at every gauge.  Units: SI (s, m, m/s).
"""
from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np
from scipy.signal import find_peaks, savgol_coeffs

from bwim.trust import noise_sigma
from bwim.validation import check_positive, shown


@dataclass(frozen=True)
class AxleDetectionSettings:
    """The detection's parameters (see the module docstring).

    window : Savitzky-Golay window of the ordinary gauges [m of travel].
    detector_window : the same for the axle detectors [m]; below the 1 m between a detector
        at 1 m and its support's kink.
    min_speed, max_speed : the speed search's range [m/s].
    speeds : points of the speed grid (geometric between the bounds).
    threshold : smallest stack peak [noise sigma].
    relative_threshold : smallest stack peak as a fraction of the event's highest.
    min_spacing : closest axles [m].
    max_spacing : larger gaps between axles separate vehicles [m].
    """

    window: float = 1.0
    detector_window: float = 0.5
    min_speed: float = 5.0
    max_speed: float = 50.0
    speeds: int = 241
    threshold: float = 6.0
    relative_threshold: float = 0.2
    min_spacing: float = 0.8
    max_spacing: float = 12.0

    def __post_init__(self):
        for name in ("window", "detector_window", "min_speed", "max_speed", "threshold",
                     "min_spacing", "max_spacing"):
            check_positive(f"axle_detection.{name}", getattr(self, name))
        if not self.max_speed > self.min_speed:
            raise ValueError(f"axle_detection.max_speed = {self.max_speed!r} must exceed "
                             f"axle_detection.min_speed = {self.min_speed!r}")
        if int(self.speeds) != self.speeds or self.speeds < 3:
            raise ValueError(f"axle_detection.speeds must be an integer >= 3, got {shown(self.speeds)}")
        if not 0.0 <= self.relative_threshold < 1.0:
            raise ValueError(f"axle_detection.relative_threshold must be in [0, 1), got "
                             f"{shown(self.relative_threshold)}")
        if not self.max_spacing > self.min_spacing:
            raise ValueError(f"axle_detection.max_spacing = {self.max_spacing!r} must exceed "
                             f"axle_detection.min_spacing = {self.min_spacing!r}")


@dataclass(frozen=True)
class DetectedVehicle:
    """One vehicle found in an event's signals.

    entry_time_s : time at which the front axle is at x = 0 [s], in the record's time.
    speed_m_s : constant speed [m/s].
    axles : axle count.
    spacings_m : gap from each axle to the next, front first [m] (axles - 1 values).
    axle_times_s : each axle's time at x = 0 [s] (the fitted T_i).
    passage_times_s : (axles, sensors) measured passage time of each axle over each gauge [s],
        NaN where no peak was found.
    fit_residual_s : weighted RMS residual of the passage times about the fitted lines [s].
    prominence : each axle's stack peak in units of the stack's white noise.
    """

    entry_time_s: float
    speed_m_s: float
    axles: int
    spacings_m: tuple[float, ...]
    axle_times_s: tuple[float, ...]
    passage_times_s: tuple[tuple[float, ...], ...]
    fit_residual_s: float
    prominence: tuple[float, ...]

    def __post_init__(self):
        if self.axles < 1 or len(self.spacings_m) != self.axles - 1 \
                or len(self.axle_times_s) != self.axles or len(self.passage_times_s) != self.axles \
                or len(self.prominence) != self.axles:
            raise ValueError(f"DetectedVehicle: {self.axles} axles need {self.axles - 1} spacings and "
                             f"{self.axles} axle times, passage rows and prominences")
        check_positive("DetectedVehicle.speed_m_s", self.speed_m_s)

    @property
    def min_prominence(self) -> float:
        """The weakest axle's stack peak [noise sigma]."""
        return float(min(self.prominence))


@dataclass(frozen=True)
class AxleDetection:
    """What :func:`detect_axles` found in one event.

    vehicles : the :class:`DetectedVehicle` s, in order of entry.
    sensor_positions : the gauges [m]; detectors : indices of those used as axle detectors.
    noise_sigma : each gauge's white-noise level [N m].
    dropped_peaks : stack peaks that formed no vehicle (single axles).
    """

    vehicles: tuple[DetectedVehicle, ...]
    sensor_positions: tuple[float, ...]
    detectors: tuple[int, ...]
    noise_sigma: tuple[float, ...]
    dropped_peaks: int = 0

    def __len__(self) -> int:
        return len(self.vehicles)

    def __iter__(self):
        return iter(self.vehicles)

    def __getitem__(self, i) -> DetectedVehicle:
        return self.vehicles[i]


# --------------------------------------------------------------------------- the filters
def _odd_window(metres: float, speed: float, fs: float) -> int:
    n = int(round(metres / speed * fs))
    n = max(n, 5)
    return n if n % 2 else n + 1


class _Filtered:
    """h_j = -d^2 M_j/dt^2 (Savitzky-Golay) at a speed, and each gauge's white-noise level."""

    def __init__(self, z, sigma, fs, windows_m, speed):
        n = z.shape[0]
        self.h = np.zeros_like(z)
        self.sigma_h = np.zeros(z.shape[1])
        for j in range(z.shape[1]):
            w = _odd_window(windows_m[j], speed, fs)
            w = min(w, n if n % 2 else n - 1)
            c = savgol_coeffs(w, 2, deriv=2, delta=1.0 / fs, use="conv")
            self.h[:, j] = -np.convolve(z[:, j], c, mode="same")
            half = w // 2
            self.h[:half, j] = 0.0                                 # edges: no full window
            self.h[n - half:, j] = 0.0
            self.sigma_h[j] = sigma[j] * float(np.linalg.norm(c))


def _stack(filt: _Filtered, t, x, span, s, weights, grid):
    """The normalised matched-filter stack S(T) on ``grid`` for slowness ``s`` (module doc, 2)."""
    out = np.zeros(grid.size)
    norm = 0.0
    for j, xj in enumerate(x):
        wj = weights[j]
        if wj == 0:
            continue
        hj = filt.h[:, j]
        a, b = (span - xj) / span, xj / span
        out += wj * (np.interp(grid + xj * s, t, hj, left=0.0, right=0.0)
                     - a * np.interp(grid, t, hj, left=0.0, right=0.0)
                     - b * np.interp(grid + span * s, t, hj, left=0.0, right=0.0))
        norm += wj ** 2 * filt.sigma_h[j] ** 2 * (1.0 + a * a + b * b)
    return out / math.sqrt(norm) if norm > 0 else out


def _best_slowness(filt, t, x, span, weights, grid, slownesses):
    energy = np.array([np.sum(np.maximum(_stack(filt, t, x, span, s, weights, grid), 0.0) ** 2)
                       for s in slownesses])
    i = int(np.argmax(energy))
    if 0 < i < len(slownesses) - 1:                                # parabola through three
        y0, y1, y2 = energy[i - 1:i + 2]
        den = y0 - 2 * y1 + y2
        if den < 0:
            d = 0.5 * (y0 - y2) / den
            return float(slownesses[i] + d * (slownesses[i + 1] - slownesses[i]))
    return float(slownesses[i])


def _peak_time(t, h, i):
    """Parabolic refinement of the sample peak ``i`` of ``h``."""
    if 0 < i < h.size - 1:
        y0, y1, y2 = h[i - 1:i + 2]
        den = y0 - 2 * y1 + y2
        if den < 0:
            d = float(np.clip(0.5 * (y0 - y2) / den, -0.5, 0.5))
            return float(t[i] + d * (t[1] - t[0]))
    return float(t[i])


# --------------------------------------------------------------------------- the detection
def detect_axles(record, span: float, axle_detectors=(), settings: AxleDetectionSettings | None = None,
                 sensor_positions=None, sigma=None) -> AxleDetection:
    """The vehicles, speeds, axles and spacings of one event (module docstring).

    Parameters
    ----------
    record : a :class:`~bwim.record.Record` (``t``, ``measured_moments`` with the baseline
        removed, ``sensor_positions`` [m] unless given) or a pair ``(t, moments)``.
    span : L [m].
    axle_detectors : positions [m] (each one of the sensor positions) that serve as axle
        detectors (``Problem.axle_detectors``).
    sensor_positions : [m], overriding the record's (a file's record has NaN).
    sigma : each gauge's white-noise level [N m] (default :func:`bwim.trust.noise_sigma` of
        the event, e.g. ``Detection.noise_sigma`` of :func:`bwim.events.find_events`).
    """
    settings = settings or AxleDetectionSettings()
    check_positive("span", span)
    if isinstance(record, tuple):
        t, z = record
    else:
        t, z = record.t, record.measured_moments
        if sensor_positions is None:
            sensor_positions = record.sensor_positions
    t = np.asarray(t, dtype=float)
    z = np.asarray(z, dtype=float)
    if z.ndim == 1:
        z = z[:, None]
    x = np.asarray(sensor_positions, dtype=float)
    if x.shape != (z.shape[1],) or not np.all(np.isfinite(x)):
        raise ValueError(f"sensor_positions must give the {z.shape[1]} gauges' positions [m], "
                         f"got {shown(sensor_positions)}")
    detectors = []
    for d in axle_detectors:
        m = np.flatnonzero(np.abs(x - float(d)) <= 1e-9 * max(1.0, abs(float(d))))
        if m.size == 0:
            raise ValueError(f"axle_detectors: {d} m is not one of the sensor positions {x.tolist()}")
        detectors.append(int(m[0]))
    sig = noise_sigma(z) if sigma is None else np.asarray(sigma, dtype=float)
    sig = np.maximum(sig, 1e-12 * max(float(np.max(np.abs(z))) if z.size else 0.0, 1e-300))
    empty = AxleDetection((), tuple(float(v) for v in x), tuple(detectors), tuple(float(v) for v in sig))
    if t.size < 16:
        return empty
    fs = 1.0 / float(np.median(np.diff(t)))
    windows = np.array([settings.detector_window if j in detectors else settings.window
                        for j in range(x.size)])
    slownesses = 1.0 / np.geomspace(settings.max_speed, settings.min_speed, int(settings.speeds))

    def search(filt, grid):
        w = 1.0 / filt.sigma_h ** 2
        return _best_slowness(filt, t, x, span, w, grid, slownesses)

    # speed of the whole event: first at a mid speed, then with the filters at the found one
    speed = math.sqrt(settings.min_speed * settings.max_speed)
    for _ in range(2):
        filt = _Filtered(z, sig, fs, windows, speed)
        speed = 1.0 / search(filt, t)
    weights = 1.0 / filt.sigma_h ** 2
    S = _stack(filt, t, x, span, 1.0 / speed, weights, t)
    peaks = _peaks(S, fs, speed, settings)
    if peaks.size == 0:
        return empty
    # vehicles: split where axles are further apart than max_spacing
    groups = np.split(peaks, np.flatnonzero(np.diff(t[peaks]) * speed > settings.max_spacing) + 1)
    vehicles, dropped = [], 0
    for g in groups:
        lo, hi = t[g[0]] - settings.max_spacing / speed / 2, t[g[-1]] + settings.max_spacing / speed / 2
        inside = (t >= lo) & (t <= hi)
        v = speed
        for _ in range(2):
            fv = _Filtered(z, sig, fs, windows, v)
            v = 1.0 / search(fv, t[inside])
        wv = 1.0 / fv.sigma_h ** 2
        Sv = _stack(fv, t, x, span, 1.0 / v, wv, t)
        pv = _peaks(Sv, fs, v, settings, mask=inside, reference=float(np.max(S[g])))
        if pv.size < 2:
            dropped += int(pv.size)
            continue
        vehicles.append(_fit_vehicle(t, x, fv, wv, Sv, pv, v, windows, settings))
    return AxleDetection(tuple(sorted(vehicles, key=lambda q: q.entry_time_s)), empty.sensor_positions,
                         empty.detectors, empty.noise_sigma, dropped_peaks=dropped)


def _peaks(S, fs, speed, settings, mask=None, reference=None):
    top = float(np.max(S)) if reference is None else reference
    height = max(settings.threshold, settings.relative_threshold * top)
    distance = max(1, int(settings.min_spacing / speed * fs))
    p, _ = find_peaks(S, height=height, distance=distance)
    if mask is not None:
        p = p[mask[p]]
    return p


def _fit_vehicle(t, x, filt, weights, S, peaks, speed, windows, settings) -> DetectedVehicle:
    """Passage times near the stack's axle times, then the weighted line fit (module doc, 4)."""
    s = 1.0 / speed
    fs = 1.0 / (t[1] - t[0])
    n_ax, k = peaks.size, x.size
    T0 = np.array([_peak_time(t, S, int(i)) for i in peaks])
    times = np.full((n_ax, k), np.nan)
    for i in range(n_ax):
        for j in range(k):
            h = filt.h[:, j]
            c = T0[i] + x[j] * s
            half = max(0.5 * windows[j] * s, 1.5 / fs)
            sel = np.flatnonzero(np.abs(t - c) <= half)
            if sel.size < 3:
                continue
            m = int(sel[np.argmax(h[sel])])
            if m in (sel[0], sel[-1]) or h[m] < 3.0 * filt.sigma_h[j]:
                continue                                           # no local peak here
            times[i, j] = _peak_time(t, h, m)
    ok = np.isfinite(times)
    # unknowns: T_1..T_n, s; rows t_ij = T_i + s x_j with weight sqrt(w_j)
    rows, rhs, wts = [], [], []
    for i, j in zip(*np.nonzero(ok)):
        r = np.zeros(n_ax + 1)
        r[i], r[-1] = 1.0, x[j]
        rows.append(r)
        rhs.append(times[i, j])
        wts.append(math.sqrt(weights[j]))
    A, b, w = np.array(rows), np.array(rhs), np.array(wts)
    enough = A.shape[0] > n_ax + 1 and np.all(ok.sum(axis=1) >= 1) \
        and np.linalg.matrix_rank(A) == n_ax + 1
    if enough:
        sol, *_ = np.linalg.lstsq(A * w[:, None], b * w, rcond=None)
        if sol[-1] > 0:
            Ti, s = sol[:-1], float(sol[-1])
            res = (A @ sol - b) * w
            rms = float(math.sqrt(np.sum(res ** 2) / np.sum(w ** 2)))
        else:
            enough = False
    if not enough:                                                 # the stack's own times
        Ti, rms = T0, float("nan")
    order = np.argsort(Ti)
    Ti, times = Ti[order], times[order]
    prom = S[peaks][order] if S is not None else np.full(n_ax, np.nan)
    v = 1.0 / s
    return DetectedVehicle(entry_time_s=float(Ti[0]), speed_m_s=float(v), axles=int(n_ax),
                           spacings_m=tuple(float(d) for d in np.diff(Ti) * v),
                           axle_times_s=tuple(float(q) for q in Ti),
                           passage_times_s=tuple(tuple(float(q) for q in row) for row in times),
                           fit_residual_s=rms, prominence=tuple(float(q) for q in prom))


def detect_record(record, detection, span: float, sensor_positions, axle_detectors=(),
                  settings: AxleDetectionSettings | None = None):
    """:func:`detect_axles` on every event of ``detection`` (:func:`bwim.events.find_events`) in
    ``record`` (a Record or a measurements file): yields ``(event, AxleDetection)``."""
    from bwim.events import event_records

    for ev, rec in event_records(record, detection, sensor_positions=sensor_positions):
        yield ev, detect_axles(rec, span, axle_detectors=axle_detectors, settings=settings,
                               sigma=detection.noise_sigma)
