"""Influence-line calibration from trucks of known weight: the matrix method.

On a real bridge EI, the support fixity and the load distribution are not known well enough to
trust a model's influence line, so a weigh-in-motion system first drives trucks of known axle
weights over the bridge and extracts each sensor's line from the measured response (the matrix
method of OBrien, Quilligan and Karoumi, 2006, "Calculating an influence line from direct
measurements", Proc. ICE Bridge Engineering 159(BE1), 31-34).  Method I (chapter section 3.4.1,
Eqs. 3.56-3.58) then weighs traffic with the calibrated line.

The static model
----------------
Each sensor's line is unknown at the nodes ``x_0 = 0 < x_1 < ... < x_G = L`` of a grid and linear
between them, ``IL(x) = sum_g phi_g(x) c_g`` with the hat functions ``phi_g``.  For run ``r`` with
known axle weights ``W_i`` [N], axle offsets ``a_i`` [m], speed ``v`` [m/s] and entry time
``t_0`` [s] (axle ``i`` at ``x_i(t) = v (t - t_0) - a_i``, as in
:meth:`bwim.problem.Problem.axle_positions`), the superposition of Eq. 3.57 is linear in the
ordinates::

    z(t_k) = sum_i W_i IL(x_i(t_k)) = sum_g [sum_i W_i phi_g(x_i(t_k))] c_g = (A c)_k.

The rows of every run are stacked (runs of several speeds and trucks combine in one system): the
matrix method.  Only samples with at least one axle on the span enter.

The bridge's vibration
----------------------
A measured crossing is not static: the bridge vibrates, mostly in its first mode, and that part
of the record is no function of the load position.  Fitted by the static model alone it leaks
into the line, amplified where the truck's axle pattern is nearly blind (for two axles of
similar weight ``S`` apart, at wavelengths near ``2 S / (2 m + 1)``): on the reference bridge the
plain matrix method is 3 % of the peak off from noise-free records.  So each run's model carries
a vibration at one or more frequencies ``f`` [Hz], each with a slowly varying amplitude (hats
in time every ``vibration_envelope`` periods, restarting where an axle enters or leaves the
span, since the modal forcing changes slope there and the amplitude jumps)::

    z(t) = A c + sum_f sum_q psi_q(t) (p_q cos 2 pi f t + s_q sin 2 pi f t),

with ``p_q, s_q`` unknowns of that run and sensor.  The frequencies are the record's: the peak
of the spectrum of the residual, refined by least squares, one mode after the other (the
coupled frequencies, which an FE model of a real bridge would not know).  The static part is
unchanged by it: noise-free static data are still fitted exactly.

Regularisation
--------------
The ordinates solve, one sensor at a time, the Tikhonov-regularised least-squares problem::

    min_{c, e} ||A c + N e - z||^2 + lambda tau ||D c||^2,      tau = ||R_c||_F^2 / ||D||_F^2,

with ``N e`` the vibration, ``D c`` the second divided difference (the line's curvature)
weighted so that ``||D c||^2 ~ int IL''(x)^2 dx``, and ``tau`` (``R_c`` below: ``A`` with the
vibration projected out) making ``lambda`` dimensionless.  ``lambda = 0`` is the plain matrix method.  ``lambda`` is chosen per sensor by
generalised cross-validation (GCV, Golub, Heath and Wahba 1979),
``GCV = n RSS / (n - m - trace H_c)^2`` (``m`` vibration unknowns), for any number of trial
values at the cost of one QR and one SVD: with ``[N A z] = Q R`` (``N`` eliminated first, leaving
``R_c`` and ``b`` for the ordinates), the SVD ``D R_c^-1 = U S W^T``, ``sigma = s^2`` and
``beta = W^T b``::

    RSS(lambda) = RSS(0) + sum_i (beta_i lambda tau sigma_i / (1 + lambda tau sigma_i))^2,
    trace H_c(lambda) = sum_i 1 / (1 + lambda tau sigma_i),
    c = R_c^-1 W diag(1 / (1 + lambda tau sigma)) beta.

Beam physics shapes the operator.  The moment influence line of a section has a kink at the
section itself whatever the supports (Mueller-Breslau: it is the deflected shape for a unit
relative rotation at the section), so the curvature is not penalised at the sensor's own node,
and the sensors are nodes of the grid.  A load standing on a bearing that does not settle goes
straight into it and bends nothing, so with vertically rigid supports (the default
``support_vertical_stiffness = inf``) the line is zero at ``x = 0`` and ``x = L`` whatever the
rotational fixity: that is imposed (``zero_at_supports="auto"``; so is the case of springs
without rotational restraint, where the load only moves the beam rigidly).  With vertical
springs and rotational restraint a load on a bearing tilts the beam against the restraint, the
end ordinates are not zero, and they are left free.

Strains instead of moments are fine: the calibrated line then has the unit of the measurement
per newton (it absorbs ``gamma / EI``, Eq. 3.53) and Method I weighs in newtons from records in
that unit.

Units: positions [m], times [s], weights [N], frequencies [Hz], moments [N m] (lines [m]) or
strain [-] (lines [1/N]).  Signs: :mod:`bwim.conventions`.

The runs file of ``bwim calibrate`` is read by :mod:`bwim.calibration_runs`; the figure is
:func:`bwim.plots.plot_calibration`.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
import math
from pathlib import Path

import numpy as np
import scipy.linalg
import scipy.optimize

from bwim.threads import single_threaded
from bwim.influence import InfluenceLines
from bwim.validation import check_finite, check_finite_array, check_positive, covers_interval

QUANTITIES = ("moment", "strain")
_LOG_LAMBDA_RANGE = (-10.0, 8.0)


# ------------------------------------------------------------------------------------ runs
@dataclass(frozen=True)
class CalibrationRun:
    """One crossing of a calibration truck of known axle weights.

    Parameters
    ----------
    t : (n_t,) array
        Sample times [s], strictly increasing, evenly spaced.
    measured : (n_t, k) array
        The response at the ``k`` sensors: sagging moment [N m] or strain [-].
    axle_weights : (n,) array
        Static axle weights W_i [N] of the truck, front first (a static scale's reading).
    axle_offsets : (n,) array
        Distance of each axle behind the front axle [m]: 0 then increasing.
    speed : float
        v [m/s], positive.
    entry_time : float
        t_0 [s]: the time at which the front axle is at x = 0.
    name : str
        Used in every message about this run.
    axle_count : int, optional
        The number of axles the axle detectors counted in this run; must equal ``n``.
    """

    t: np.ndarray
    measured: np.ndarray
    axle_weights: np.ndarray
    axle_offsets: np.ndarray
    speed: float
    entry_time: float = 0.0
    name: str = "run"
    axle_count: int | None = None

    def __post_init__(self):
        n = self.name
        t = check_finite_array(f"{n}: t", self.t)
        if t.ndim != 1 or t.size < 2:
            raise ValueError(f"{n}: t must be a 1-D array of at least 2 samples, got shape {t.shape}")
        bad = np.flatnonzero(np.diff(t) <= 0)
        if bad.size:
            raise ValueError(f"{n}: t must increase strictly, got t = {t[bad[0]]!r} then "
                             f"{t[bad[0] + 1]!r} s")
        z = check_finite_array(f"{n}: measured", self.measured)
        if z.ndim == 1:
            z = z[:, None]
        if z.ndim != 2 or z.shape[0] != t.size or z.shape[1] == 0:
            raise ValueError(f"{n}: measured must have shape ({t.size}, k) for {t.size} samples, "
                             f"got {z.shape}")
        w = check_finite_array(f"{n}: axle_weights", self.axle_weights)
        off = check_finite_array(f"{n}: axle_offsets", self.axle_offsets)
        if w.ndim != 1 or w.size == 0 or np.any(w <= 0):
            raise ValueError(f"{n}: axle_weights must be positive weights [N], got {w.tolist()}")
        if off.ndim != 1 or off.size == 0 or off[0] != 0 or np.any(np.diff(off) <= 0):
            raise ValueError(f"{n}: axle offsets must start at 0 and increase, got {off.tolist()}")
        if w.size != off.size:
            raise ValueError(f"{n}: {w.size} axle weight(s) for a truck of {off.size} axle(s) "
                             f"(axle offsets {off.tolist()} m)")
        if self.axle_count is not None:
            if isinstance(self.axle_count, bool) or not isinstance(self.axle_count, (int, np.integer)):
                raise ValueError(f"{n}: axle_count must be an integer, got {self.axle_count!r}")
            if self.axle_count != w.size:
                raise ValueError(f"{n}: axle_count = {self.axle_count} axles were counted but the "
                                 f"truck has {w.size} axle(s)")
        check_positive(f"{n}: speed", self.speed)
        check_finite(f"{n}: entry_time", self.entry_time)
        for key, arr in (("t", t), ("measured", z), ("axle_weights", w), ("axle_offsets", off)):
            arr.setflags(write=False)
            object.__setattr__(self, key, arr)
        object.__setattr__(self, "speed", float(self.speed))
        object.__setattr__(self, "entry_time", float(self.entry_time))

    @classmethod
    def from_problem(cls, problem, record, name: str = "run", measured=None,
                     axle_weights=None) -> "CalibrationRun":
        """A run from a single-vehicle problem and its record (e.g. ``bwim.simulate(problem)``).

        The truck's weights are the problem's static axle loads (Eq. 3.43) unless
        ``axle_weights`` [N] is given; ``measured`` replaces ``record.measured_moments``.
        """
        if len(problem.passages) != 1:
            raise ValueError(f"{name}: a calibration run has one truck, the problem's event has "
                             f"{len(problem.passages)} vehicles")
        (passage,) = problem.passages
        if axle_weights is None:
            axle_weights = problem.static_axle_loads
            if axle_weights is None:
                raise ValueError(f"{name}: the problem has no axle weights (geometry only): give "
                                 f"axle_weights")
        return cls(t=record.t, measured=record.measured_moments if measured is None else measured,
                   axle_weights=axle_weights, axle_offsets=passage.axle_offsets,
                   speed=passage.speed, entry_time=passage.entry_time, name=name)

    @property
    def n_axles(self) -> int:
        return int(self.axle_weights.size)

    @property
    def gross_weight(self) -> float:
        """Sum of the axle weights [N]."""
        return float(self.axle_weights.sum())

    def axle_positions(self, t=None) -> np.ndarray:
        """x_i(t) = v (t - t_0) - a_i [m], shape (n_t, n)."""
        t = self.t if t is None else np.asarray(t, dtype=float)
        return self.speed * (t[:, None] - self.entry_time) - self.axle_offsets[None, :]

    def crossing_times(self, span: float) -> tuple[float, float]:
        """(front axle at x = 0, rear axle leaving x = L) [s]."""
        return self.entry_time, self.entry_time + (span + float(self.axle_offsets[-1])) / self.speed

    def record(self, sensor_positions):
        """The run as a :class:`~bwim.record.Record` (for Method I)."""
        from bwim.record import Record

        return Record(t=np.array(self.t), measured_moments=np.array(self.measured),
                      sensor_positions=np.asarray(sensor_positions, dtype=float),
                      info={"source": self.name})


def check_run_fits(run: CalibrationRun, span: float, n_sensors: int) -> None:
    """The run's sensors are the problem's, every sensor measured a signal (a column zero
    throughout would calibrate an all-zero line) and its record covers the whole crossing."""
    k = run.measured.shape[1]
    if k != n_sensors:
        raise ValueError(f"{run.name}: {k} measured column(s) but the problem has {n_sensors} "
                         f"sensor(s)")
    dead = np.flatnonzero(~np.any(np.asarray(run.measured) != 0, axis=0))
    if dead.size:
        cols = ", ".join(f"M_{j + 1}" for j in dead)
        raise ValueError(f"{run.name}: {cols} zero throughout: no signal to calibrate from (a "
                         f"{run.gross_weight / 1e3:.1f} kN truck crossed; a dead gauge or an empty file?)")
    t_on, t_off = run.crossing_times(span)
    if not covers_interval(run.t, t_on, t_off):
        raise ValueError(
            f"{run.name}: the record covers t = {run.t[0]:g}..{run.t[-1]:g} s but the truck "
            f"crosses the {span:g} m span at t = {t_on:g}..{t_off:g} s (front axle at x = 0 to "
            f"the rear axle leaving at v = {run.speed:g} m/s): the truck never fully crosses "
            f"within the record")


# ------------------------------------------------------------------------------------ grid
def calibration_grid(span: float, sensor_positions, spacing: float) -> np.ndarray:
    """Grid nodes [m]: ``0..L`` at about ``spacing`` [m], with every sensor a node.

    A node within a quarter of the spacing of a sensor is moved onto the sensor (two nodes that
    close would make the system ill-conditioned); otherwise the sensor is inserted.
    """
    span = check_positive("bridge.span", span)
    spacing = check_positive("grid_spacing", spacing)
    if spacing >= span / 2:
        raise ValueError(f"grid_spacing = {spacing:g} m must be less than half the span ({span:g} m)")
    n = max(2, int(round(span / spacing)))
    x = np.linspace(0.0, span, n + 1)
    h = span / n
    for s in np.asarray(sensor_positions, dtype=float):
        i = int(np.argmin(np.abs(x - s)))
        if abs(x[i] - s) < 0.25 * h and 0 < i < x.size - 1:
            x[i] = s
        elif abs(x[i] - s) > 1e-12 * span:
            x = np.sort(np.append(x, s))
    return x


def hat_matrix(grid: np.ndarray, x: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """A[k, g] = sum_i W_i phi_g(x_i(t_k)) [N]: the matrix method's system for axle positions
    ``x`` (n_t, n) [m] and weights ``W`` (n,) [N]; axles off the grid contribute nothing."""
    n_t = x.shape[0]
    a = np.zeros((n_t, grid.size))
    on = (x >= grid[0]) & (x <= grid[-1])
    rows, axles = np.nonzero(on)
    xs = x[rows, axles]
    j = np.clip(np.searchsorted(grid, xs, side="right") - 1, 0, grid.size - 2)
    u = (xs - grid[j]) / (grid[j + 1] - grid[j])
    w = weights[axles]
    np.add.at(a, (rows, j), w * (1.0 - u))
    np.add.at(a, (rows, j + 1), w * u)
    return a


def second_difference(grid: np.ndarray, skip=()) -> np.ndarray:
    """Rows of D: the second divided difference at each interior node, times ``sqrt(h_mean)``,
    so that ``||D c||^2`` approximates ``int IL''(x)^2 dx`` [1/m for a moment line].

    Nodes whose indices are in ``skip`` (the sensor's own node, where the line has its kink)
    get no row.
    """
    rows = []
    skip = set(int(i) for i in skip)
    for i in range(1, grid.size - 1):
        if i in skip:
            continue
        h1, h2 = grid[i] - grid[i - 1], grid[i + 1] - grid[i]
        r = np.zeros(grid.size)
        r[i - 1], r[i], r[i + 1] = 2 / (h1 * (h1 + h2)), -2 / (h1 * h2), 2 / (h2 * (h1 + h2))
        rows.append(r * math.sqrt(0.5 * (h1 + h2)))
    return np.array(rows).reshape(len(rows), grid.size)


def vibration_columns(t: np.ndarray, frequency: float, envelope_periods: float,
                      events=()) -> np.ndarray:
    """N for one run: ``psi_q(t) cos(2 pi f t)`` and ``psi_q(t) sin(2 pi f t)`` [-].

    The amplitude hats ``psi_q`` are about ``envelope_periods / f`` seconds apart and restart at
    each of the ``events`` [s] (an axle entering or leaving the span, where the forcing of the
    modes changes slope and the vibration's amplitude jumps); an event less than half a period
    or 8 samples from the previous restart or from the end starts no segment of its own.
    Shape (n_t, 2 n_q).
    """
    t = np.asarray(t, dtype=float)
    gap = max(0.5 / frequency, 8 * float(np.median(np.diff(t)))) if t.size > 1 else 0.0
    kept = [t[0]]
    for e in np.sort(np.asarray(events, dtype=float)):
        if e - kept[-1] >= gap and t[-1] - e >= gap:
            kept.append(float(e))
    edges = np.append(kept, np.inf)
    hats = []
    for a, b in zip(edges[:-1], edges[1:]):
        sel = (t >= a) & (t < b)
        if sel.sum() < 2:
            continue
        ts = t[sel]
        nq = max(2, int(math.ceil((ts[-1] - ts[0]) * frequency / envelope_periods)) + 1)
        tq = np.linspace(ts[0], ts[-1], nq)
        h = np.zeros((t.size, nq))
        h[sel] = np.column_stack([np.interp(ts, tq, np.eye(nq)[q]) for q in range(nq)])
        hats.append(h)
    h = np.hstack(hats)
    w = 2.0 * np.pi * frequency * (t - t[0])
    return np.hstack([h * np.cos(w)[:, None], h * np.sin(w)[:, None]])


# ------------------------------------------------------------------------------------ result
@dataclass(frozen=True)
class RunReport:
    """How one calibration run fits, and its truck re-weighed with the calibrated line.

    Attributes
    ----------
    name : the run's name.
    samples : samples with an axle on the span (those in the system).
    residual_rms : (k,) RMS of the measured minus the fitted (static + vibration) response
        over those samples [unit of the measurement].
    relative_residual_percent : (k,) ``||residual|| / ||z|| * 100`` per sensor.
    vibration_rms : (k,) RMS of the fitted vibration [unit of the measurement].
    axle_weights : (n,) the known weights [N].
    estimated_axle_weights : (n,) Method I with the calibrated line [N] (None if not asked).
    weight_errors_percent : (n + 1,) Eq. 3.88, per axle then gross (None if not asked).
    solver_status : Method I's solver status (None if not asked).
    """

    name: str
    samples: int
    residual_rms: np.ndarray
    relative_residual_percent: np.ndarray
    vibration_rms: np.ndarray
    axle_weights: np.ndarray
    estimated_axle_weights: np.ndarray | None = None
    weight_errors_percent: np.ndarray | None = None
    solver_status: str | None = None


@dataclass(frozen=True)
class Calibration:
    """Calibrated influence lines and the quality report.

    Attributes
    ----------
    influence_lines : InfluenceLines
        ``positions`` (the grid, [m]) and ``values`` (n_x, k): the calibrated ordinates, [m]
        for moments, [1/N] for strains; use it as ``influence_lines=`` of Method I.
    quantity : "moment" or "strain".
    regularization : (k,) lambda per sensor (dimensionless, see the module docstring).
    regularization_method : "gcv" or "fixed".
    effective_parameters : (k,) trace of the ordinates' influence (hat) matrix: how many
        ordinates the data effectively determines.
    gcv : (k,) the GCV function at the chosen lambda [unit^2].
    zero_at_supports : whether the end ordinates were held at zero.
    vibration_frequencies : the frequencies of the vibration model [Hz] (empty without one).
    runs : one :class:`RunReport` a run.
    """

    influence_lines: InfluenceLines
    quantity: str
    regularization: np.ndarray
    regularization_method: str
    effective_parameters: np.ndarray
    gcv: np.ndarray
    zero_at_supports: bool
    vibration_frequencies: tuple[float, ...]
    runs: tuple[RunReport, ...]
    info: dict = field(default_factory=dict)

    @property
    def positions(self) -> np.ndarray:
        """The grid [m]."""
        return self.influence_lines.positions

    @property
    def values(self) -> np.ndarray:
        """(n_x, k) calibrated ordinates."""
        return self.influence_lines.values

    def write_csv(self, path) -> Path:
        """Write ``x, IL_1..IL_k`` (what ``bwim identify --influence-lines`` reads)."""
        from bwim.io import write_csv

        path = Path(path)
        cols = {"x": self.positions}
        cols.update({f"IL_{j + 1}": self.values[:, j] for j in range(self.values.shape[1])})
        write_csv(path, cols)
        return path

    def report(self) -> dict:
        """The quality report as plain JSON types."""
        def arr(a):
            return None if a is None else np.asarray(a, dtype=float).tolist()

        runs = []
        for r in self.runs:
            runs.append({
                "name": r.name, "samples": r.samples, "residual_rms": arr(r.residual_rms),
                "relative_residual_percent": arr(r.relative_residual_percent),
                "vibration_rms": arr(r.vibration_rms),
                "axle_weights_N": arr(r.axle_weights),
                "gross_weight_N": float(np.sum(r.axle_weights)),
                "estimated_axle_weights_N": arr(r.estimated_axle_weights),
                "estimated_gross_weight_N": (None if r.estimated_axle_weights is None
                                             else float(np.sum(r.estimated_axle_weights))),
                "weight_errors_percent": arr(r.weight_errors_percent),
                "solver_status": r.solver_status})
        return {
            "method": "matrix method (OBrien, Quilligan and Karoumi 2006) with a first-mode "
                      "vibration per run, Tikhonov on the second difference",
            "quantity": self.quantity,
            "unit_of_line": "m (N m per N)" if self.quantity == "moment" else "1/N (strain per N)",
            "grid_nodes": int(self.positions.size),
            "grid_spacing_m": float(np.median(np.diff(self.positions))),
            "zero_at_supports": self.zero_at_supports,
            "vibration_frequencies_Hz": list(self.vibration_frequencies),
            "regularization_method": self.regularization_method,
            "lambda": arr(self.regularization),
            "effective_parameters": arr(self.effective_parameters),
            "gcv": arr(self.gcv),
            "runs": runs,
            **self.info,
        }


# ------------------------------------------------------------------------------------ solve
def _regularization_arg(value):
    if value is None:
        return 0.0
    if isinstance(value, str):
        if value.lower() == "gcv":
            return "gcv"
        if value.lower() == "none":
            return 0.0
        raise ValueError(f"regularization must be 'gcv', 'none' or a number >= 0, got {value!r}")
    v = check_finite("regularization", value)
    if v < 0:
        raise ValueError(f"regularization must be 'gcv', 'none' or a number >= 0, got {value!r}")
    return v


def _vibration_arg(value):
    if value is None or (isinstance(value, str) and value.lower() == "none"):
        return ()
    if isinstance(value, str):
        if value.lower() == "auto":
            return "auto"
        raise ValueError(f"vibration must be 'auto', 'none' or frequencies [Hz], got {value!r}")
    values = value if isinstance(value, (list, tuple, np.ndarray)) else [value]
    return tuple(check_positive("vibration (frequency [Hz])", v) for v in values)


def _zero_at_supports_arg(value, bridge) -> bool:
    if value is None or (isinstance(value, str) and value == "auto"):
        # a load on a bearing that does not settle goes straight into it: IL(0) = IL(L) = 0;
        # on springs without rotational restraint it moves the beam rigidly: zero too
        return all(math.isinf(k) for k in bridge.support_vertical_stiffness) or \
            all(k == 0 for k in bridge.support_rotational_stiffness)
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    raise ValueError(f"zero_at_supports must be true, false or 'auto', got {value!r}")


def _gcv_terms(lam, tau, sigma, beta, rss0, n, m):
    f = 1.0 / (1.0 + lam * tau * sigma)
    rss = rss0 + float(np.sum((beta * (1.0 - f)) ** 2))
    tr = float(np.sum(f))
    return f, rss, tr, n * rss / max(n - m - tr, 1e-12) ** 2


def _solve_sensor(r, b, rss0, n, m, d, regularization):
    """Ordinates of one sensor's line from the reduced system ``R_c c = b`` (the vibration
    eliminated); returns (c, lambda, trace H_c, GCV)."""
    p = r.shape[0]
    tau = float(np.sum(r**2) / np.sum(d**2)) if d.size else 0.0
    if d.size:
        g_t = scipy.linalg.solve_triangular(r, d.T, trans="T")     # (D R^-1)^T = R^-T D^T
        _, s, wt = np.linalg.svd(g_t.T, full_matrices=True)
        sigma = np.zeros(p)
        sigma[: s.size] = s**2
    else:
        wt = np.eye(p)
        sigma = np.zeros(p)
    beta = wt @ b
    if regularization == "gcv":
        def gcv(g):
            return _gcv_terms(10.0**g, tau, sigma, beta, rss0, n, m)[3]

        grid = np.linspace(*_LOG_LAMBDA_RANGE, 181)
        vals = np.array([gcv(g) for g in grid])
        i = int(np.argmin(vals))
        lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)]
        res = scipy.optimize.minimize_scalar(gcv, bounds=(lo, hi), method="bounded",
                                             options={"xatol": 1e-4})
        lam = 10.0 ** float(res.x) if res.fun <= vals[i] else 10.0 ** grid[i]
    else:
        lam = float(regularization)
    f, rss, tr, g = _gcv_terms(lam, tau, sigma, beta, rss0, n, m)
    c = scipy.linalg.solve_triangular(r, wt.T @ (f * beta))
    return c, lam, tr, g


@dataclass
class _Blocks:
    """The stacked system: per run, the rows with an axle on the span."""

    t: list            # (n_r,) times of each run's rows
    a: np.ndarray      # (n, p) hat matrix, unknown ordinates only
    z: np.ndarray      # (n, k)
    rows: list         # n_r per run
    events: list       # times [s] at which an axle enters or leaves the span, per run


def _nuisance(blocks: _Blocks, frequencies, envelope_periods) -> np.ndarray:
    """N: every run's vibration columns at every frequency, block-diagonal over the runs."""
    if not len(frequencies):
        return np.zeros((blocks.a.shape[0], 0))
    return scipy.linalg.block_diag(*[
        np.hstack([vibration_columns(t, f, envelope_periods, ev) for f in frequencies])
        for t, ev in zip(blocks.t, blocks.events)])


def _reduce(blocks: _Blocks, nb: np.ndarray):
    """QR of [N A Z]: the ordinates' triangle R_c (p, p), Q^T z (p, k) and RSS(0) (k,)."""
    m, p, k = nb.shape[1], blocks.a.shape[1], blocks.z.shape[1]
    r_aug = np.linalg.qr(np.hstack([nb, blocks.a, blocks.z]), mode="r")
    diag = np.abs(np.diag(r_aug))
    if m and diag[:m].min() <= 1e-10 * diag[:m].max():
        raise ValueError("calibrate: the records do not determine the vibration terms (a record "
                         "too short for its hats); use a larger vibration_envelope or "
                         "vibration = 'none'")
    if diag[m:m + p].min() <= 1e-10 * diag[m:m + p].max():
        raise ValueError("calibrate: the runs do not determine every ordinate independently "
                         "(rank-deficient system); use a coarser grid_spacing or runs of other "
                         "speeds")
    rc = r_aug[m:m + p, m:m + p]
    b = r_aug[m:m + p, m + p:]
    rss0 = np.sum(r_aug[m + p:m + p + k, m + p:] ** 2, axis=0)
    return rc, b, rss0


def estimate_vibration_frequencies(blocks: _Blocks, envelope_periods: float, modes: int,
                                   f_min: float, f_max: float) -> tuple[float, ...]:
    """The frequencies [Hz] of the vibration the static model leaves in the records.

    One mode after the other: the residual of the least-squares fit with the modes found so far
    (the plain matrix method for the first), run by run, is vibration plus noise; the peak of
    the summed power spectra (each run normalised, Hann window, 8-fold zero padding) in
    ``[f_min, f_max]``, away (+-15 %) from the modes already found, starts a bounded search
    (+-10 %) for the frequency whose vibration model leaves the smallest residual (least squares
    in f, the other frequencies held).
    """
    freqs = np.linspace(f_min, f_max, max(200, int(100 * (f_max - f_min))))
    found: list[float] = []
    for _ in range(int(modes)):
        x = np.hstack([_nuisance(blocks, found, envelope_periods), blocks.a])
        res = blocks.z - x @ np.linalg.lstsq(x, blocks.z, rcond=None)[0]
        power = np.zeros_like(freqs)
        start = 0
        for t, rows in zip(blocks.t, blocks.rows):
            e = res[start:start + rows]
            start += rows
            e = (e - e.mean(axis=0)) * np.hanning(rows)[:, None]
            nfft = 8 * int(2 ** math.ceil(math.log2(rows)))
            spec = np.sum(np.abs(np.fft.rfft(e, nfft, axis=0)) ** 2, axis=1)
            sp = np.interp(freqs, np.fft.rfftfreq(nfft, float(np.median(np.diff(t)))), spec)
            power += sp / max(float(sp.max()), 1e-300)
        for f in found:
            power[np.abs(freqs - f) < 0.15 * f] = 0.0
        if not np.any(power > 0):
            break
        f0 = float(freqs[int(np.argmax(power))])

        def rss(f):
            return float(np.sum(_reduce(blocks, _nuisance(blocks, found + [f], envelope_periods))[2]))

        out = scipy.optimize.minimize_scalar(rss, bounds=(0.9 * f0, 1.1 * f0), method="bounded",
                                             options={"xatol": 1e-4 * f0})
        found.append(float(out.x) if out.fun <= rss(f0) else f0)
    return tuple(found)


@single_threaded
def calibrate(problem, runs, grid_spacing: float | None = None, grid=None,
              regularization="gcv", vibration="auto", vibration_modes: int = 1,
              vibration_envelope: float = 3.0, zero_at_supports=None, quantity: str = "moment",
              reestimate: bool = True) -> Calibration:
    """Calibrate every sensor's influence line from runs of known trucks (the matrix method).

    Parameters
    ----------
    problem : bwim.problem.Problem
        Gives the span L [m], the sensors' positions [m] and the supports (for
        ``zero_at_supports="auto"``); its vehicle is not used.
    runs : sequence of CalibrationRun
        One or more crossings; trucks, speeds and sampling rates may differ.
    grid_spacing : float, optional
        Spacing of the grid of ordinates [m].  Default ``L / 60``, but at least twice the
        largest distance a truck travels between two samples.
    grid : (n_x,) array, optional
        The grid itself [m], strictly increasing from 0 to L, the sensors among its nodes
        (overrides ``grid_spacing``).
    regularization : "gcv" (default), "none" or a number lambda >= 0
        Tikhonov weight on the second difference (dimensionless); "gcv" chooses it per sensor by
        generalised cross-validation; 0 or "none" is the plain least squares of OBrien et al.
    vibration : "auto" (default), "none", or a frequency or list of frequencies [Hz]
        The bridge vibration each run's model carries (see the module docstring): at the
        frequencies found in the records, at given ones, or none (the plain matrix method).
    vibration_modes : int
        How many frequencies "auto" looks for (default 1, the first mode; 2 also takes the
        second, antisymmetric mode, which the quarter-span sensors feel).
    vibration_envelope : float
        Periods between the hats of the vibration's amplitude (default 3).
    zero_at_supports : bool or "auto"
        Hold IL(0) = IL(L) = 0.  "auto" (default): when the supports are vertically rigid (or
        free to rotate), where beam theory gives zero (see the module docstring).
    quantity : "moment" or "strain"
        What the runs measured; only labels the report (the algebra is the same).
    reestimate : bool
        Re-weigh each calibration truck by Method I with the calibrated line (the self-check of
        a calibration report).

    Returns
    -------
    Calibration

    Raises
    ------
    ValueError
        Before any solve: no runs, a run with another number of sensors than the problem, a
        record on which the truck never fully crosses the span, bad settings, a grid with
        ordinates no axle ever loads, too few samples.
    """
    span = float(problem.bridge.span)
    sensors = np.asarray(problem.sensor_positions, dtype=float)
    k = sensors.size
    if quantity not in QUANTITIES:
        raise ValueError(f"quantity must be one of {', '.join(QUANTITIES)}, got {quantity!r}")
    runs = tuple(runs)
    if not runs:
        raise ValueError("calibrate: give at least one calibration run")
    for run in runs:
        if not isinstance(run, CalibrationRun):
            raise ValueError(f"calibrate: runs must be CalibrationRun objects, got {type(run).__name__}")
        check_run_fits(run, span, k)
    reg = _regularization_arg(regularization)
    vib = _vibration_arg(vibration)
    if isinstance(vibration_modes, bool) or not isinstance(vibration_modes, (int, np.integer)) \
            or vibration_modes < 1:
        raise ValueError(f"vibration_modes must be a positive integer, got {vibration_modes!r}")
    envelope = check_positive("vibration_envelope", vibration_envelope)
    zero = _zero_at_supports_arg(zero_at_supports, problem.bridge)

    if grid is None:
        step = max(run.speed * float(np.max(np.diff(run.t))) for run in runs)
        if grid_spacing is None:
            grid_spacing = max(span / 60.0, 2.0 * step)
        x = calibration_grid(span, sensors, grid_spacing)
    else:
        x = check_finite_array("grid", grid)
        if x.ndim != 1 or x.size < 3 or np.any(np.diff(x) <= 0):
            raise ValueError(f"grid must be a strictly increasing 1-D array of at least 3 "
                             f"positions, got {np.asarray(grid).tolist()}")
        if abs(x[0]) > 1e-9 * span or abs(x[-1] - span) > 1e-9 * span:
            raise ValueError(f"grid must run from 0 to the span {span:g} m, got {x[0]:g}..{x[-1]:g} m")
        x = x.copy()
        x[0], x[-1] = 0.0, span
    sensor_nodes = []
    for s in sensors:
        i = int(np.argmin(np.abs(x - s)))
        if abs(x[i] - s) > 1e-9 * span:
            raise ValueError(f"grid: the sensor at {s:g} m must be a node of the grid (its line "
                             f"has a kink there)")
        sensor_nodes.append(i)

    # the stacked system: rows with an axle on the span, every run
    cols = np.arange(1, x.size - 1) if zero else np.arange(x.size)
    ts, a_blocks, z_blocks, run_rows, events = [], [], [], [], []
    for run in runs:
        pos = run.axle_positions()
        on = ((pos >= 0) & (pos <= span)).any(axis=1)
        ts.append(run.t[on])
        events.append(run.entry_time + np.concatenate([run.axle_offsets, span + run.axle_offsets])
                      / run.speed)
        a_blocks.append(hat_matrix(x, pos[on], run.axle_weights)[:, cols])
        z_blocks.append(run.measured[on])
        run_rows.append(int(on.sum()))
    blocks = _Blocks(t=ts, a=np.vstack(a_blocks), z=np.vstack(z_blocks), rows=run_rows,
                     events=events)
    unseen = np.flatnonzero(np.linalg.norm(blocks.a, axis=0) == 0)
    if unseen.size:
        bad = x[cols[unseen]]
        raise ValueError(f"grid: no axle of any run loads the ordinate(s) at x = "
                         f"{', '.join(f'{v:g}' for v in bad[:5])} m: the grid is finer than the "
                         f"records resolve; use a larger grid_spacing (now "
                         f"{float(np.median(np.diff(x))):g} m)")

    frequencies = vib
    if vib == "auto":
        f_min = 2.0 * max(run.speed for run in runs) / span    # above the crossing's own content
        f_max = 0.4 * min(1.0 / float(np.median(np.diff(run.t))) for run in runs)
        if f_max <= 1.5 * f_min:
            raise ValueError(f"vibration = 'auto': the records are sampled too slowly to find the "
                             f"bridge's vibration above {f_min:g} Hz (the crossing's own content); "
                             f"sample faster, give the frequency [Hz] or vibration = 'none'")
        frequencies = estimate_vibration_frequencies(blocks, envelope, vibration_modes, f_min, f_max)
    nb = _nuisance(blocks, frequencies, envelope)
    n, p = blocks.a.shape
    m = nb.shape[1]
    if n <= p + m:
        raise ValueError(f"calibrate: {n} samples with a truck on the span for {p} unknown "
                         f"ordinates and {m} vibration terms; give longer records, more runs or "
                         f"a coarser grid")
    rc, qz, rss0 = _reduce(blocks, nb)

    values = np.zeros((x.size, k))
    lams, traces, gcvs = np.zeros(k), np.zeros(k), np.zeros(k)
    for j in range(k):
        d = second_difference(x, skip=[sensor_nodes[j]])[:, cols]
        c, lams[j], traces[j], gcvs[j] = _solve_sensor(rc, qz[:, j], float(rss0[j]), n, m, d, reg)
        values[cols, j] = c
    il = InfluenceLines(x, values, source="calibrated (matrix method)")

    static = blocks.a @ values[cols]
    vibr = np.zeros_like(static)
    if m:
        vibr = nb @ np.linalg.lstsq(nb, blocks.z - static, rcond=None)[0]
    reports = []
    start = 0
    for run, rows in zip(runs, run_rows):
        sl = slice(start, start + rows)
        start += rows
        zr = blocks.z[sl]
        res = zr - static[sl] - vibr[sl]
        norm_z = np.linalg.norm(zr, axis=0)
        reports.append(RunReport(
            name=run.name, samples=rows, residual_rms=np.sqrt(np.mean(res**2, axis=0)),
            relative_residual_percent=100.0 * np.linalg.norm(res, axis=0) / np.where(norm_z > 0, norm_z, 1.0),
            vibration_rms=np.sqrt(np.mean(vibr[sl] ** 2, axis=0)),
            axle_weights=np.array(run.axle_weights)))
    if reestimate:
        reports = [_reweigh(problem, run, rep, il) for run, rep in zip(runs, reports)]
    return Calibration(influence_lines=il, quantity=quantity, regularization=lams,
                       regularization_method="gcv" if reg == "gcv" else "fixed",
                       effective_parameters=traces, gcv=gcvs, zero_at_supports=zero,
                       vibration_frequencies=tuple(frequencies), runs=tuple(reports),
                       info={"samples": n, "unknowns_per_sensor": p, "vibration_terms": m})


def run_problem(problem, run: CalibrationRun):
    """The problem with ``run``'s truck geometry, speed and entry time (geometry only)."""
    from bwim.problem import Passage

    return replace(problem, passages=(Passage(run.speed, run.entry_time, axle_offsets=run.axle_offsets),))


def _reweigh(problem, run: CalibrationRun, rep: RunReport, il: InfluenceLines) -> RunReport:
    """Method I (Eq. 3.58) on the run with the calibrated line; errors by Eq. 3.88."""
    from bwim.estimators.static import identify_static
    from bwim.scoring import weight_error_percent

    est = identify_static(run_problem(problem, run), run.record(problem.sensor_positions), influence_lines=il)
    return replace(rep, estimated_axle_weights=np.asarray(est.axle_weights, dtype=float),
                   weight_errors_percent=weight_error_percent(est.axle_weights, run.axle_weights),
                   solver_status=est.solver_status)


def model_lines(problem):
    """The model's static lines at the problem's bridge: (FE beam, closed form Eq. 3.56)."""
    from bwim import influence

    return (influence.resolve(problem, "fe"), influence.resolve(problem, "closed-form"))


def line_error_percent(calibration: Calibration, reference: InfluenceLines) -> np.ndarray:
    """max_x |IL_cal(x) - IL_ref(x)| / max_x |IL_ref(x)| * 100 per sensor, over the reference's
    table and the calibration grid (both lines are piecewise linear between them)."""
    x = np.union1d(reference.positions, calibration.positions)
    ref = reference(x)
    return 100.0 * np.max(np.abs(calibration.influence_lines(x) - ref), axis=0) / np.max(np.abs(ref), axis=0)
