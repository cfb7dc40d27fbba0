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

Why not the second derivative alone.  The filtered ``-d^2 M_j/dt^2`` (Savitzky-Golay, a 1 m
window) was tried first: on the simulated records the bridge's vibration (modes 2 and up, ~20-50
Hz, amplified by omega^2) is several times the kinks' peaks at the quarter points, and even at
detectors at 1 m; the peaks did not give the axles.  The detector therefore uses the matched
filter in its least-squares form: the whole single-axle response, not its second derivative.

Method (per event, a :class:`~bwim.record.Record` with the baseline removed, e.g. from
:func:`bwim.events.event_records`):

1. **Deconvolution at a speed.**  For a trial speed ``v`` the event is modelled as a train of
   non-negative impulses ``p(T_m)`` at the times ``T_m`` at which an axle passes x = 0:
   ``M_j(t_n) ~ sum_m p_m IL_j(v (t_n - T_m))`` at every gauge at once, solved by non-negative
   least squares (Lawson & Hanson 1974).  The rows are means of a few samples (a fixed travel
   per mean at the trial speed), the impulses on the means' grid (a Toeplitz matrix per gauge),
   each row weighted by ``sqrt(step) / sigma_j`` (the gauge's white noise,
   :func:`bwim.trust.noise_sigma`, of a mean; Eq. 3.55's B).  The kinks make the train
   sparse: one tight cluster per axle.
2. **Speed**: the ``v`` of least residual.  A first speed from the gauges' centroids in time
   (:func:`_centroid_speed`: ``(L + x_j) / (3 v)`` apart) joins a coarse geometric scan of
   ``speeds`` points between ``min_speed`` and ``max_speed`` (means of at most 60 ms); then, on
   a grid of ``search_step`` metres, parabolas through 7 speeds between the best point's
   neighbours and through 5 within 2 % and 0.5 % (the residual near its minimum is flat and
   jittered by the grid: a fit over several points is steadier than a line search).
3. **Axles**: the train on a grid of ``grid_step`` metres; its impulses merged closest first
   while their centres of mass are less than ``min_spacing`` apart; clusters below
   ``relative_threshold`` of the heaviest of their group (axles less than ``max_spacing``
   apart) dropped (the bridge's vibration and the dynamic axle loads leave light clusters).  Each axle's time ``T_i`` is its cluster's centre, the mass its
   static-equivalent load.  **Vehicles**: axles more than ``max_spacing`` apart start a new
   vehicle, a group longer than ``max_length`` is split at its largest gap; a group of one axle
   is no vehicle.  With several vehicles each gets its own speed: the impulse times are split
   into windows halfway between vehicles, each window crossing at its vehicle's speed, found by
   coordinate descent (step 2 per vehicle, the others held, then the last two parabolas again
   for all but the last), the axles regrouped (up to 3 times).  The passage times over the gauges are ``T_i + x_j / v`` and the spacings
   ``v (T_{i+1} - T_i)``.
4. **Quality**: the weighted residual in noise units; an event whose smoothed moment stays below
   ``3 threshold`` sigma at every gauge has no vehicle.

Limits.  One constant speed per vehicle.  The static closed-form lines of a simply supported
span (supports with rotational stiffness or a calibrated line are not used here).  Axles closer
than ``min_spacing`` are one axle; with the quarter-point gauges alone the tandems and tridems
(1.2-1.4 m) are resolved only at low speed; axle detectors resolve them.  Strong dynamics (the
3S2's body modes on an ISO-A road) spread an axle's impulses over metres: a light front axle
lost or split, a tridem merged or split, the count off by one or more.  Vehicles closer than
``max_spacing`` are one vehicle.  Measured errors: ``scripts/axle_detection_errors.py`` (one
vehicle per record) and ``scripts/axle_detection_record.py`` (a traffic record).
Units: SI (s, m, m/s, N).
"""
from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np
from scipy.optimize import nnls

from bwim.influence import closed_form_values
from bwim.trust import noise_sigma
from bwim.validation import check_positive, shown


@dataclass(frozen=True)
class AxleDetectionSettings:
    """The detection's parameters (see the module docstring).

    min_speed, max_speed : the speed search's range [m/s].
    speeds : points of the geometric speed grid before the golden-section refinement.
    threshold : an event whose largest smoothed moment is below 3 threshold noise sigma at
        every gauge has no vehicle.
    relative_threshold : an axle's load (its cluster of impulses) must reach this fraction of
        the largest of its group (axles less than ``max_spacing`` apart).
    min_spacing : closest axles [m].
    max_spacing : larger gaps between axles separate vehicles [m].
    max_rows : means per gauge of a deconvolution (the event is averaged down to at most this).
    scan_rows : means per gauge of the coarse speed scan.
    search_step, grid_step : travel [m] per mean of the speed search's and of the final
        deconvolution (the impulses' grid).
    speed_tolerance : the speed search stops within this fraction of the speed.
    max_length : a longer group of axles [m] is split at its largest gap (several vehicles
        seen at a common speed).
    relative_gross : a group of axles lighter than this fraction of the event's heaviest is
        no vehicle (the light clusters of vibration between vehicles).
    """

    min_speed: float = 5.0
    max_speed: float = 50.0
    speeds: int = 16
    threshold: float = 6.0
    relative_threshold: float = 0.25
    min_spacing: float = 0.8
    max_spacing: float = 12.0
    max_rows: int = 400
    scan_rows: int = 48
    search_step: float = 1.0
    grid_step: float = 0.25
    speed_tolerance: float = 0.002
    max_length: float = 25.0
    relative_gross: float = 0.1

    def __post_init__(self):
        for name in ("min_speed", "max_speed", "threshold", "min_spacing", "max_spacing",
                     "search_step", "grid_step", "speed_tolerance", "max_length"):
            check_positive(f"axle_detection.{name}", getattr(self, name))
        if not self.max_speed > self.min_speed:
            raise ValueError(f"axle_detection.max_speed = {self.max_speed!r} must exceed "
                             f"axle_detection.min_speed = {self.min_speed!r}")
        for name, low in (("speeds", 3), ("max_rows", 16), ("scan_rows", 8)):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value < low:
                raise ValueError(f"axle_detection.{name} must be an integer >= {low}, got {shown(value)}")
        if not 0.0 <= self.relative_gross < 1.0:
            raise ValueError(f"axle_detection.relative_gross must be in [0, 1), got "
                             f"{shown(self.relative_gross)}")
        if not 0.0 <= self.relative_threshold < 1.0:
            raise ValueError(f"axle_detection.relative_threshold must be in [0, 1), got "
                             f"{shown(self.relative_threshold)}")
        if not self.max_spacing > self.min_spacing:
            raise ValueError(f"axle_detection.max_spacing = {self.max_spacing!r} must exceed "
                             f"axle_detection.min_spacing = {self.min_spacing!r}")


@dataclass(frozen=True)
class DetectedVehicle:
    """One vehicle found in an event's signals (the joint NLP's starting point).

    entry_time_s : time at which the front axle is at x = 0 [s], in the record's time.
    speed_m_s : constant speed [m/s].
    axles : axle count.
    spacings_m : gap from each axle to the next, front first [m] (axles - 1 values).
    axle_times_s : each axle's time at x = 0 [s].
    passage_times_s : (axles, sensors) time of each axle over each gauge [s]
        (``T_i + x_j / v``).
    fit_residual : RMS of the weighted residual of the event's deconvolution in units of the
        noise (1 for a perfect static fit of white noise; the bridge's vibration and the dynamic
        axle loads raise it).
    axle_loads_N : each axle's impulse mass, a static-equivalent load [N] (a starting value).
    """

    entry_time_s: float
    speed_m_s: float
    axles: int
    spacings_m: tuple[float, ...]
    axle_times_s: tuple[float, ...]
    passage_times_s: tuple[tuple[float, ...], ...]
    fit_residual: float
    axle_loads_N: tuple[float, ...]

    def __post_init__(self):
        if self.axles < 1 or len(self.spacings_m) != self.axles - 1 \
                or len(self.axle_times_s) != self.axles or len(self.passage_times_s) != self.axles \
                or len(self.axle_loads_N) != self.axles:
            raise ValueError(f"DetectedVehicle: {self.axles} axles need {self.axles - 1} spacings and "
                             f"{self.axles} axle times, passage rows and loads")
        check_positive("DetectedVehicle.speed_m_s", self.speed_m_s)

    @property
    def gross_weight_N(self) -> float:
        """Sum of :attr:`axle_loads_N` [N]."""
        return float(sum(self.axle_loads_N))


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


# --------------------------------------------------------------------------- the deconvolution
class _Deconvolution:
    """The event's moments as means of ``step`` samples and the non-negative impulse train of
    axle passages at x = 0 at a trial speed, on the means' time grid.

    A mean of ``step`` white-noise samples has sigma_j / sqrt(step): the rows are weighted by
    sqrt(step) / sigma_j (Eq. 3.55's B), so the residual is in noise units whatever ``step``.
    The impulses lie on the rows' grid, so the matrix is a convolution (Toeplitz in each gauge)
    built from one evaluation of the influence lines per lag.  An impulse may start up to
    ``0.2 L / v`` before the event and end its crossing up to ``0.2 L / v`` after it: the event
    holds every crossing (:mod:`bwim.events` pads it), and impulses off the ends, seen by a few
    rows only through small moments, would absorb the ends' baseline error."""

    def __init__(self, t, z, x, span, sigma, step: int):
        step = max(1, int(step))
        n = (t.size // step) * step
        self.t = t[:n].reshape(-1, step).mean(axis=1)
        zz = z[:n].reshape(-1, step, z.shape[1]).mean(axis=1)
        self.w = math.sqrt(step) / sigma
        self.b = (zz * self.w).T.ravel()
        self.dt = float(t[step] - t[0]) if t.size > step else float(t[-1] - t[0])
        self.x, self.span = x, span
        self.evaluations = 0

    def solve(self, v, bounds=()):
        """(impulse times [s], impulses [N], residual norm) at speed ``v``; or, with ``v`` one
        speed per vehicle, the impulse times split into windows at ``bounds`` [s] (increasing,
        one fewer than the speeds), each window's impulses crossing at its speed."""
        self.evaluations += 1
        speeds = np.atleast_1d(np.asarray(v, dtype=float))
        n, last = self.t.size, speeds.size - 1
        blocks, cols_all = [], []
        for g, vg in enumerate(speeds):
            per_step = vg * self.dt
            crossing = self.span / per_step                             # L / v in steps
            lo = -int(math.floor(0.2 * crossing))
            hi = max(lo + 1, int(math.ceil(n - 1 - 0.8 * crossing)))
            if g > 0:
                lo = max(lo, int(math.ceil((bounds[g - 1] - self.t[0]) / self.dt)))
            if g < last:
                hi = min(hi, int(math.ceil((bounds[g] - self.t[0]) / self.dt)) - 1)
            if hi < lo:
                continue
            cols = np.arange(lo, hi + 1)
            lags = np.arange(-(hi + 1), n - lo + 1)                     # row - column
            il = closed_form_values(lags * per_step, self.span, self.x)  # (lags, k)
            index = np.arange(n)[:, None] - cols[None, :] - lags[0]
            blocks.append((il[index] * self.w[None, None, :]).transpose(2, 0, 1).reshape(-1, cols.size))
            cols_all.append(cols)
        if not blocks:
            return np.zeros(0), np.zeros(0), float(np.linalg.norm(self.b))
        A = np.hstack(blocks)
        p, r = nnls(A, self.b, maxiter=20 * A.shape[1])
        return self.t[0] + np.concatenate(cols_all) * self.dt, p, float(r)

    def residual(self, v, bounds=()) -> float:
        return self.solve(v, bounds)[2]


def _centroid_speed(t, z, x, span):
    """A first speed from the centroids in time of the gauges' (positive) moments.

    Under one axle at speed v passing x = 0 at T the moment at x_j is the triangle IL_j(v (t -
    T)) over [0, L], whose centroid is at (L + x_j) / 3: the centroid time of gauge j is
    T_c + (L + x_j) / (3 v), with T_c the load-weighted mean of the axle times, for any axle
    loads.  v is the slope of a straight line through (x_j, t_j).  Dynamic loads, vibration and a
    baseline error move it by a few per cent; NaN when the gauges do not tell."""
    w = np.clip(z, 0.0, None)
    mass = w.sum(axis=0)
    if x.size < 2 or np.ptp(x) <= 0 or np.any(mass <= 0):
        return math.nan
    tc = (w * t[:, None]).sum(axis=0) / mass
    slope = np.polyfit(x, tc, 1)[0]
    return 1.0 / (3.0 * slope) if slope > 0 else math.nan


def _best_speed(t, z, x, span, sigma, settings, speeds=None, bounds=(), group=0, scan=True):
    """The speed of least residual.  A scan of ``speeds`` geometric points (and, for one
    vehicle, the centroid speed) on a coarse grid of about ``scan_rows`` means per gauge (means
    of at most 60 ms); then, on a grid of ``search_step`` metres at the best point's speed, 7
    even speeds between its neighbours and 5 within 2 % and 0.5 % of the last parabola's vertex,
    each fitted by a parabola (:func:`_parabola_scan`).  With ``speeds`` (one per vehicle) and
    ``bounds`` (:meth:`_Deconvolution.solve`), the speed of vehicle ``group``, the others held;
    ``scan=False``: only the two last parabolas, from its held speed.
    Returns (speed [m/s], NNLS solves)."""
    dt0 = float(t[1] - t[0])
    held = list(speeds) if speeds is not None else [math.nan]

    def objective(dec):
        return lambda u: dec.residual(held[:group] + [u] + held[group + 1:], bounds)

    if not scan:
        fine = _Deconvolution(t, z, x, span, sigma, _step(t.size, dt0, held[group],
                                                          settings.search_step, settings.max_rows))
        v, f = held[group], objective(fine)
        for h in (0.01, 0.0025):
            v = _parabola_scan(f, v * (1 - 2 * h), v * (1 + 2 * h), 5)
        return min(max(v, settings.min_speed), settings.max_speed), fine.evaluations
    coarse = _Deconvolution(t, z, x, span, sigma,
                            max(1, min(t.size // settings.scan_rows, int(round(0.06 / dt0)))))
    grid = list(np.geomspace(settings.min_speed, settings.max_speed, int(settings.speeds)))
    vc = _centroid_speed(t, z, x, span) if speeds is None else math.nan
    if settings.min_speed < vc < settings.max_speed:
        grid = sorted(grid + [vc])
    f = objective(coarse)
    res = [f(float(v)) for v in grid]
    i = int(np.argmin(res))
    a, b = float(grid[max(i - 1, 0)]), float(grid[min(i + 1, len(grid) - 1)])
    fine = _Deconvolution(t, z, x, span, sigma, _step(t.size, dt0, float(grid[i]),
                                                      settings.search_step, settings.max_rows))
    f = objective(fine)
    v = _parabola_scan(f, a, b, 7)
    for h in (0.01, 0.0025):
        v = _parabola_scan(f, v * (1 - 2 * h), v * (1 + 2 * h), 5)
    return min(max(v, settings.min_speed), settings.max_speed), coarse.evaluations + fine.evaluations


def _parabola_scan(f, a, b, n):
    """The vertex of the parabola through the least ``f`` of ``n`` even speeds in [a, b]
    and its two neighbours each side (least squares): the residual near its minimum is flat
    and jittered by the grid, so a fit over several points is steadier than a line search."""
    speeds = np.linspace(a, b, n)
    res = np.array([f(float(v)) for v in speeds])
    i = int(np.argmin(res))
    sl = slice(max(0, i - 2), min(n, i + 3))
    c = np.polyfit(speeds[sl] - speeds[i], res[sl], 2)
    if c[0] <= 0:
        return float(speeds[i])
    return float(np.clip(speeds[i] - c[1] / (2 * c[0]), speeds[sl][0], speeds[sl][-1]))


def _step(n, dt0, v, metres, max_rows):
    """Samples per mean: ``metres`` of travel at ``v``, at most ``max_rows`` means."""
    return max(1, int(round(metres / (v * dt0))), int(math.ceil(n / max_rows)))


def _axles(grid, p, speed, settings):
    """Axle times and loads from the impulse train: clusters of impulses merged closest first
    while their centres (of mass) are less than ``min_spacing`` apart, then those lighter than
    ``relative_threshold`` of the heaviest of their group (clusters less than ``max_spacing``
    apart) dropped.  Returns (times [s], loads [N])."""
    keep = np.flatnonzero(p > 0)
    mass = p[keep].astype(float)
    centre = grid[keep].astype(float)
    gap = settings.min_spacing / speed
    while mass.size > 1:
        d = np.diff(centre)
        i = int(np.argmin(d))
        if d[i] >= gap:
            break
        m = mass[i] + mass[i + 1]
        centre[i] = (mass[i] * centre[i] + mass[i + 1] * centre[i + 1]) / m
        mass[i] = m
        mass, centre = np.delete(mass, i + 1), np.delete(centre, i + 1)
    if mass.size == 0:
        return np.zeros(0), np.zeros(0)
    # the threshold is per group of axles (a light vehicle beside a heavy one keeps its axles)
    # above a floor of FLOOR of the event's heaviest
    keep = mass >= FLOOR * float(np.max(mass))
    mass, centre = mass[keep], centre[keep]
    big = np.zeros(mass.size, dtype=bool)
    for g in np.split(np.arange(mass.size),
                      np.flatnonzero(np.diff(centre) * speed > settings.max_spacing) + 1):
        big[g] = mass[g] >= settings.relative_threshold * float(np.max(mass[g]))
    return centre[big], mass[big]


FLOOR = 0.05
"""Clusters lighter than this fraction of an event's heaviest are no axle, whatever their
group (:func:`_axles`)."""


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
    # significance: the largest moment must stand out of the noise at some gauge
    snr = float(np.max(np.abs(_moving_mean(z, 9)) / sig[None, :]))
    if snr < settings.threshold * 3:
        return empty
    speed, _ = _best_speed(t, z, x, span, sig, settings)
    dt0 = float(t[1] - t[0])
    dec = _Deconvolution(t, z, x, span, sig, _step(t.size, dt0, speed, settings.grid_step,
                                                    settings.max_rows))
    grid, p, r = dec.solve(speed)
    times, loads = _axles(grid, p, speed, settings)
    if times.size == 0:
        return empty
    speeds, bounds = [speed], ()
    groups = _vehicles(times, speeds, bounds, settings, loads)
    for _ in range(3):
        # several vehicles: each its own speed, its impulses in its window of passage times
        # (split halfway between vehicles), by coordinate descent from the speeds so far
        multi = [g for g in groups if g.size >= 2]
        if len(multi) <= len(speeds):
            break
        old_bounds = bounds
        bounds = tuple(0.5 * (times[g[-1]] + times[h[0]]) for g, h in zip(multi[:-1], multi[1:]))
        speeds = [speeds[int(np.searchsorted(old_bounds, times[g[0]], side="right"))] for g in multi]
        for k in range(len(multi)):
            speeds[k], _ = _best_speed(t, z, x, span, sig, settings, speeds, bounds, k)
        for k in range(len(multi) - 1):          # the earlier ones again, the later ones found
            speeds[k], _ = _best_speed(t, z, x, span, sig, settings, speeds, bounds, k, scan=False)
        dec = _Deconvolution(t, z, x, span, sig, _step(t.size, dt0, min(speeds),
                                                        settings.grid_step, settings.max_rows))
        grid, p, r = dec.solve(speeds, bounds)
        times, loads = [], []
        edges = (-math.inf,) + bounds + (math.inf,)
        for k, v in enumerate(speeds):
            inside = (grid >= edges[k]) & (grid < edges[k + 1])
            tk, lk = _axles(grid[inside], p[inside], v, settings)
            times.append(tk)
            loads.append(lk)
        times, loads = np.concatenate(times), np.concatenate(loads)
        groups = _vehicles(times, speeds, bounds, settings, loads)
    vehicles, dropped = [], 0
    noise_rms = float(math.sqrt(dec.b.size))                        # residual of pure noise, w = 1/sigma
    for g in groups:
        if g.size < 2:
            dropped += int(g.size)
            continue
        Ti = times[g]
        v = speeds[int(np.searchsorted(bounds, Ti[0], side="right"))]
        pt = Ti[:, None] + x[None, :] / v
        vehicles.append(DetectedVehicle(
            entry_time_s=float(Ti[0]), speed_m_s=float(v), axles=int(g.size),
            spacings_m=tuple(float(d) for d in np.diff(Ti) * v),
            axle_times_s=tuple(float(q) for q in Ti),
            passage_times_s=tuple(tuple(float(q) for q in row) for row in pt),
            fit_residual=float(r / noise_rms),
            axle_loads_N=tuple(float(q) for q in loads[g])))
    return AxleDetection(tuple(vehicles), empty.sensor_positions, empty.detectors,
                         empty.noise_sigma, dropped_peaks=dropped)


def _vehicles(times, speeds, bounds, settings, loads=None):
    """Index groups of the axles (time order) of one vehicle each: a new vehicle at a window's
    bound or where the gap exceeds ``max_spacing`` at the window's speed; a group lighter than
    ``relative_gross`` of the heaviest (``loads`` given) is cut to its first axle (no vehicle)."""
    window = np.searchsorted(bounds, times, side="right")
    v = np.asarray(speeds, dtype=float)[window]
    gaps = np.diff(times) * v[:-1]
    cut = (gaps > settings.max_spacing) | (np.diff(window) != 0)
    groups = np.split(np.arange(times.size), np.flatnonzero(cut) + 1)
    if loads is not None and groups:        # far lighter than the event's heaviest: no vehicle
        gross = np.array([float(np.sum(loads[g])) for g in groups])
        groups = [g[:1] if w < settings.relative_gross * gross.max() else g
                  for g, w in zip(groups, gross)]
    out = []
    while groups:                   # longer than any vehicle: split at the largest gap
        g = groups.pop(0)
        if g.size > 2 and float(np.sum(gaps[g[:-1]])) > settings.max_length:
            k = int(np.argmax(gaps[g[:-1]])) + 1
            groups[:0] = [g[:k], g[k:]]
        else:
            out.append(g)
    return out


def _moving_mean(z, m):
    k = np.ones(m) / m
    return np.column_stack([np.convolve(z[:, j], k, mode="same") for j in range(z.shape[1])])


def detect_record(record, detection, span: float, sensor_positions, axle_detectors=(),
                  settings: AxleDetectionSettings | None = None):
    """:func:`detect_axles` on every event of ``detection`` (:func:`bwim.events.find_events`) in
    ``record`` (a Record or a measurements file): yields ``(event, AxleDetection)``."""
    from bwim.events import event_records

    for ev, rec in event_records(record, detection, sensor_positions=sensor_positions):
        yield ev, detect_axles(rec, span, axle_detectors=axle_detectors, settings=settings,
                               sigma=detection.noise_sigma)
