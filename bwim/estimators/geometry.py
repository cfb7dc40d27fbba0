"""The joint geometry-and-weight NLP: each vehicle's entry time, speed, axle spacings and axle
weights fitted to one event's moments (Method I with the geometry unknown).

Model.  Axle ``i`` of a vehicle that enters (front axle at x = 0) at ``T`` with speed ``v`` and a
constant acceleration ``a`` (a setting, default 0) is at

    x_i(t) = v (t - T) + a/2 (t - T)^2 - (d_1 + .. + d_{i-1})                       [m]

and the predicted moment at gauge ``j`` is the superposition of the influence lines (Eq. 3.57)
over every axle of every vehicle of the event (two trucks on the bridge at once are fitted
together)::

    M_hat_j(t) = sum_i w_i IL_j(x_i(t)).

The unknowns ``T, v, (a), d_1..d_{K-1}, w_1..w_K`` of every vehicle minimise the weighted misfit

    E = sum_{t, j} ((Z_j(t) - M_hat_j(t)) / sigma_j)^2,

``sigma_j`` the gauge's white-noise level (:attr:`~bwim.axle_detection.AxleDetection.noise_sigma`,
estimated from the record): the maximum-likelihood weighting, Eq. 3.55's ``B = diag(1/sigma_j^2)``
(``weighting = "none"`` gives ``B = I``).  Bounds: ``min_spacing <= d <= max_spacing``,
``0 <= w <= weight_cap``, the speed within ``speed_range`` of the start, ``T`` within
``entry_range`` s of it.  The problem is nonlinear and nonconvex in the geometry (the influence
line evaluated at unknown positions) and bilinear in (geometry, weights).

Influence lines.  A tabulated line (closed form Eq. 3.56, FE or calibrated CSV,
:class:`~bwim.influence.InfluenceLines`) is piecewise linear between its points, so it is written
exactly as a sum of hinges, ``IL_j(x) = sum_m c_mj max(0, x - p_m)`` (``c`` the slope changes at
the table's points, knots without a slope change dropped: a simply supported span's closed-form or
FE table keeps its supports and sensors only).  Knots and slopes are parameters of the NLP, so the
source of the lines never rebuilds it.  Ipopt copes with the kinks: every sample is a smooth
function of the unknowns except on the measure-zero set where an axle is exactly at a knot, and
the objective sums hundreds of samples (measured: a noise-free closed-form record is recovered to
the solver's tolerance; ``tests/test_geometry.py``).

Weights: solved jointly with the geometry (not eliminated by variable projection): the weights'
bounds (``w >= 0``, the trust flag of a load at zero) are plain Ipopt bounds jointly, while the
projected problem would need a non-negative least squares inside every function evaluation, and
its derivatives at an active bound are not smooth; the joint problem has only ``K`` more
variables, and its Hessian is dense and small either way.

Structure and reuse.  The NLP is built once per structure, ``(axle counts of the event's
vehicles, sample bucket, gauges, knots, acceleration on/off, weighting, options)``, and cached in a
:class:`~bwim.cache.StructureCache`; the event's samples, moments, gauge weights and the lines'
knots and slopes are parameters.  An event's samples are decimated to at most ``max_samples``
and padded (weight 0) to a multiple of ``sample_bucket``, so events of different lengths share a
solver.  The graph is a CasADi MX graph of whole-vector operations (its size does not grow with
the samples).

Starts and the axle count.  Ipopt runs from the detection's estimate and from ``starts`` - 1
perturbed starts (speed +-``start_speed_step``, entry +-1 sample), keeping the least objective.
The axle count of each vehicle is chosen among ``K - 1, K, K + 1`` around the detection's by the
Bayesian information criterion on the weighted residual (Schwarz 1978), with the noise level
unknown (the bridge's vibration and the dynamic loads raise the residual above the white noise):

    BIC = m ln(E / m) + c q ln(m),

``m`` the weighted residuals (samples x gauges), ``q`` the unknowns of the event and ``c`` the
``criterion_penalty`` (default 3, not Schwarz's 1: the residual of a rough road's crossing is
correlated beyond what the AR(2) whitening removes, so fewer independent residuals than ``m``;
measured with c = 1, ``scripts/weigh_accuracy.py`` with axle detectors: a third axle of 20 kN
in a two-axle truck at 30 m/s on ISO-A, and other spurious axles on ISO-A/B).  ``K + 1``
splits the heaviest axle into two ``split_spacing`` apart and, separately, puts a light axle in
the middle of the largest gap; ``K - 1`` merges the closest pair.

Standard errors from the Gauss-Newton curvature: ``Cov = s^2 (J^T J)^-1`` with ``J`` the Jacobian
of the weighted residuals and ``s^2 = E / (m - q)`` the residual variance (in noise units), so a
fit whose residual is above the noise (vibration) has correspondingly larger errors.  A vehicle's
``condition`` is the largest |correlation| between two of its axle weights under that covariance
(near 1: only their sum is determined, e.g. a tandem at the quarter points alone).

Trust: :data:`CODES`, each vehicle's :class:`~bwim.trust.ResultWarning` s with
the thresholds below.  Units: SI (s, m, m/s, N, N m).
"""
from __future__ import annotations

from dataclasses import dataclass, field
import math
import time

import numpy as np

from bwim.cache import StructureCache
from bwim.estimate import SolverReport
from bwim.estimators.options import freeze_options, merge_options
from bwim.estimators.settings import GeometrySettings
from bwim.trust import AXLE_WEIGHT_RANGE_N, ResultWarning

__all__ = ["CODES", "FittedVehicle", "GeometryFit", "fit_geometry", "build_solver", "hinge_lines"]

# ====================================================================== trust thresholds
MAX_FIT_RESIDUAL = 50.0
"""Weighted RMS residual of a vehicle [noise sigmas] above which its fit is flagged
``fit_residual``, when its relative residual also exceeds :data:`MAX_RELATIVE_RESIDUAL` (a
noise-free record has a tiny sigma, so the bridge's vibration alone is thousands of sigmas there;
a very noisy one has a large relative residual of pure noise).  Measured
(``scripts/geometry_trust.py``): clean bundled records with noise 1.5-20 sigma (``speed_30ms``),
noise-free ones 288-4877 sigma; a gauge with its sign flipped 46000 sigma."""

MAX_RELATIVE_RESIDUAL = 0.4
"""||Z - Z_fit|| / ||Z|| over a vehicle's samples above which (with :data:`MAX_FIT_RESIDUAL`) its
fit is flagged; Method I's limit (:data:`bwim.trust.MAX_RELATIVE_RESIDUAL`).  Measured: clean
bundled records 0.011-0.225 (``rough_road_iso_c``), a gauge with its sign flipped 1.17."""

MAX_WEIGHT_CORRELATION = 0.99
"""|correlation| of two axle weights of a vehicle above which its axles count as not separable.
Measured: clean bundled records 0.63-0.98 (``static_3axle``'s tandem at the quarter points
alone, 0.979)."""

MIN_AXLE_WEIGHT_N = AXLE_WEIGHT_RANGE_N[0]
"""An axle weight below this (1 kN, :data:`bwim.trust.AXLE_WEIGHT_RANGE_N`: no road vehicle's axle)
is flagged ``weight_not_positive``: at or near the bound 0, where a spurious axle's load goes."""

BOUND_TOLERANCE = 1e-6
"""A value within this fraction of its bound's range sits at the bound."""

CODES = ("geometry_solve_failed", "weight_not_positive", "weight_at_bound", "spacing_at_bound",
         "speed_at_bound", "fit_residual", "axles_not_separable", "no_vehicle_found")
"""The joint NLP's warning codes (besides :data:`bwim.trust.CODES`)."""

_IPOPT_OPTIONS = {
    "print_time": False,
    "error_on_fail": False,
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    "ipopt.tol": 1e-12,
    "ipopt.acceptable_tol": 1e-9,
    "ipopt.acceptable_iter": 5,
    "ipopt.max_iter": 200,
    "ipopt.honor_original_bounds": "yes",
}


# ====================================================================== results
@dataclass(frozen=True)
class FittedVehicle:
    """One vehicle as the joint NLP found it.

    Attributes
    ----------
    entry_time_s : time the front axle is at x = 0 [s], the record's time.
    speed_m_s : speed at the entry [m/s]; acceleration_m_s2 : constant acceleration [m/s^2]
        (0 unless ``GeometrySettings.acceleration``).
    axles : K; spacings_m : d_1..d_{K-1} [m]; axle_weights_N : w_1..w_K [N], front first.
    std_* : Gauss-Newton standard errors of those [s, m/s, m, N] (NaN where singular).
    fit_residual : weighted RMS residual over the samples the vehicle is on the span, in noise
        sigmas (about 1 for a perfect static fit of white noise).
    relative_residual : ||Z - Z_fit|| / ||Z|| over those samples.
    condition : largest |correlation| between two of the vehicle's axle weights (0 for one axle).
    active_bounds : names of the unknowns at a bound, e.g. ``("axle_weight_3:lower",)``.
    criterion : {axle count: BIC of the event with this vehicle at that count} for the counts tried.
    warnings : :class:`~bwim.trust.ResultWarning` s (empty when clean).
    """

    entry_time_s: float
    speed_m_s: float
    acceleration_m_s2: float
    axles: int
    spacings_m: tuple[float, ...]
    axle_weights_N: tuple[float, ...]
    std_entry_time_s: float
    std_speed_m_s: float
    std_spacings_m: tuple[float, ...]
    std_axle_weights_N: tuple[float, ...]
    std_gross_weight_N: float
    fit_residual: float
    relative_residual: float
    condition: float
    active_bounds: tuple[str, ...] = ()
    criterion: dict = field(default_factory=dict)
    warnings: tuple = ()

    def __post_init__(self):
        if self.axles < 1 or len(self.spacings_m) != self.axles - 1 or len(self.axle_weights_N) != self.axles:
            raise ValueError(f"FittedVehicle: {self.axles} axles need {self.axles - 1} spacings and "
                             f"{self.axles} weights")

    @property
    def gross_weight_N(self) -> float:
        """Sum of the axle weights [N]."""
        return float(sum(self.axle_weights_N))

    @property
    def flagged(self) -> bool:
        return bool(self.warnings)

    def to_dict(self) -> dict:
        return {"entry_time_s": self.entry_time_s, "speed_m_s": self.speed_m_s,
                "acceleration_m_s2": self.acceleration_m_s2, "axles": self.axles,
                "spacings_m": list(self.spacings_m), "axle_weights_N": list(self.axle_weights_N),
                "gross_weight_N": self.gross_weight_N, "std_entry_time_s": self.std_entry_time_s,
                "std_speed_m_s": self.std_speed_m_s, "std_spacings_m": list(self.std_spacings_m),
                "std_axle_weights_N": list(self.std_axle_weights_N),
                "std_gross_weight_N": self.std_gross_weight_N, "fit_residual": self.fit_residual,
                "relative_residual": self.relative_residual, "condition": self.condition,
                "active_bounds": list(self.active_bounds),
                "criterion": {str(k): v for k, v in self.criterion.items()},
                "warnings": [w.to_dict() for w in self.warnings]}


@dataclass(frozen=True)
class GeometryFit:
    """What :func:`fit_geometry` found in one event.

    vehicles : the :class:`FittedVehicle` s in order of entry.
    solver : the chosen solve's :class:`~bwim.estimate.SolverReport` (``success`` False: every
        start failed; the vehicles then carry ``geometry_solve_failed``).
    fit_residual : weighted RMS residual of the event [noise sigmas].
    starts : Ipopt runs made (every start of every axle-count candidate).
    criterion : "bic"; time_s : wall time of the fit [s]; fitted_moments : (n_t, k) the model's
        moments at the record's samples [N m].
    warnings : event-level warnings (e.g. ``no_vehicle_found``).
    objective : the chosen solve's objective at its converged point, ``E`` of the module
        docstring (the weighted, AR(2)-whitened residual sum of squares over the decimated
        samples, in noise units; NaN when no solve ran): fits of one event from different
        starts compare by it.
    """

    vehicles: tuple[FittedVehicle, ...]
    solver: SolverReport
    fit_residual: float
    starts: int
    criterion: str = "bic"
    time_s: float = 0.0
    fitted_moments: np.ndarray | None = field(default=None, repr=False)
    warnings: tuple = ()
    objective: float = float("nan")

    def __len__(self) -> int:
        return len(self.vehicles)

    def __iter__(self):
        return iter(self.vehicles)

    def __getitem__(self, i) -> FittedVehicle:
        return self.vehicles[i]

    @property
    def flagged(self) -> bool:
        return bool(self.warnings) or any(v.warnings for v in self.vehicles)

    def to_dict(self) -> dict:
        """For summary.json."""
        s = self.solver
        return {"vehicles": [v.to_dict() for v in self.vehicles],
                "solver": {"name": s.name, "status": s.status, "success": s.success,
                           "iterations": s.iterations, "time_s": s.time_s},
                "fit_residual": self.fit_residual, "starts": self.starts, "criterion": self.criterion,
                "time_s": self.time_s, "warnings": [w.to_dict() for w in self.warnings],
                "objective": self.objective}


# ====================================================================== influence lines as hinges
def hinge_lines(influence_lines, relative_tol: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    """The table's lines as ``IL_j(x) = sum_m c[m, j] max(0, x - p[m])``: knots ``p`` (M,) [m] and
    slope changes ``c`` (M, k) [-]; exact between the table's ends and zero before it (beyond it
    the line keeps its last value, zero for a line that vanishes at the support).  Knots whose
    slope change is below ``relative_tol`` of the largest at every gauge are dropped."""
    x = np.asarray(influence_lines.positions, dtype=float)
    v = np.asarray(influence_lines.values, dtype=float)
    s = np.diff(v, axis=0) / np.diff(x)[:, None]
    c = np.vstack([s[:1], np.diff(s, axis=0), -s[-1:]])
    keep = np.any(np.abs(c) > relative_tol * np.max(np.abs(c)), axis=1)
    keep[0] = True
    return x[keep], c[keep]


# ====================================================================== the solver
SOLVER_CACHE = StructureCache("geometry_solver", maxsize=32)
"""Joint NLPs by (axle counts, sample bucket, gauges, knots, acceleration, options)."""


def _vehicle_sizes(counts, accel):
    """Unknowns per vehicle: T, v, (a), d (K-1), y (K)."""
    return [2 + int(accel) + (k - 1) + k for k in counts]


def build_solver(counts: tuple, n_samples: int, n_sensors: int, n_knots: int, acceleration: bool = False,
                 options: dict | None = None):
    """The joint NLP of one structure, built once and cached: ``(nlpsol, residual function,
    residual Jacobian function, cached)``.

    Decision variables, per vehicle front first: ``T`` [s, from the event's first sample], ``v``
    [m/s], ``a`` [m/s^2] (with ``acceleration``), ``d_1..d_{K-1}`` [m], ``y_1..y_K = w / s``.
    Parameters: ``t`` (n,) [s], ``Z`` (n*k, gauge-major) [N m], ``W`` (n*k) the residuals'
    weights [1/(N m)], ``p`` (M) knots [m], ``c`` (M*k) slope changes, ``s`` [N], objective scale.
    Objective ``sum (W (Z - M_hat))^2 / scale``; the residual function gives ``W (Z - M_hat)``.
    """
    opts = merge_options(dict(_IPOPT_OPTIONS), options)
    key = (tuple(int(c) for c in counts), int(n_samples), int(n_sensors), int(n_knots), bool(acceleration),
           freeze_options(opts))
    value, cached = SOLVER_CACHE.lookup(key, lambda: _build(key[0], n_samples, n_sensors, n_knots,
                                                            acceleration, opts))
    return (*value, cached)


def _hinge(u, width):
    """max(0, u) averaged over a window of ``width`` (C1: quadratic within width/2 of the kink)."""
    import casadi as ca

    return ca.fmin(ca.fmax(u + 0.5 * width, 0), width) ** 2 / (2 * width) + ca.fmax(u - 0.5 * width, 0)


def _predicted(xvars, counts, t, P, C, s, accel, tw, wmin):
    """M_hat (n, k) as an MX expression of the unknowns (Eq. 3.57 with x_i(t) of the module)."""
    import casadi as ca

    n, m = t.size1(), P.size2()
    pred = 0
    pos = 0
    Pn = ca.repmat(P, n, 1)
    for K in counts:
        T, v = xvars[pos], xvars[pos + 1]
        pos += 2
        tau = t - T
        base = v * tau
        width = v * tw + wmin          # the distance the vehicle covers in tw, at least wmin [m]
        if accel:
            base = base + 0.5 * xvars[pos] * tau ** 2
            pos += 1
        d = xvars[pos:pos + K - 1]
        pos += K - 1
        y = xvars[pos:pos + K]
        pos += K
        offset = 0
        for i in range(K):
            if i:
                offset = offset + d[i - 1]
            h = _hinge(ca.repmat(base - offset, 1, m) - Pn, width)
            pred = pred + (s * y[i]) * ca.mtimes(h, C)
    return pred


def _build(counts, n, k, m, accel, opts):
    import casadi as ca

    nx = sum(_vehicle_sizes(counts, accel))
    x = ca.MX.sym("x", nx + 2 * k)             # the vehicles' unknowns, then AR(2) of each gauge
    npar = n + 2 * n * k + m + m * k + k + 4
    p = ca.MX.sym("p", npar)
    t = p[0:n]
    z = ca.reshape(p[n:n + n * k], n, k)
    w = ca.reshape(p[n + n * k:n + 2 * n * k], n, k)
    o = n + 2 * n * k
    P = ca.reshape(p[o:o + m], 1, m)
    C = ca.reshape(p[o + m:o + m + m * k], m, k)
    o += m + m * k
    a1 = ca.reshape(x[nx:nx + k], 1, k)
    a2 = ca.reshape(x[nx + k:nx + 2 * k], 1, k)
    g = ca.reshape(p[o:o + k], 1, k)
    s, scale, tw, wmin = p[npar - 4], p[npar - 3], p[npar - 2], p[npar - 1]
    e = w * (z - _predicted(x, counts, t, P, C, s, accel, tw, wmin))
    # AR(2) prewhitening of each gauge's residual (a1 = a2 = 0, g = 1: plain weighted LS)
    e = (e[2:, :] - ca.repmat(a1, n - 2, 1) * e[1:n - 1, :] - ca.repmat(a2, n - 2, 1) * e[0:n - 2, :])
    r = ca.vec(ca.repmat(g, n - 2, 1) * e)
    f = ca.sumsqr(r) / scale
    name = "bwim_geometry_" + "_".join(map(str, counts))
    J = ca.jacobian(r, x)
    opts = dict(opts)
    if opts.pop("gauss_newton", False):
        # the Gauss-Newton Hessian 2 J^T J / scale (positive semi-definite; exact at a zero residual):
        # one Jacobian of the residuals instead of a forward-over-reverse sweep a variable
        lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", 0)
        hess = ca.Function(name + "_hess", [x, p, lam_f, lam_g], [ca.triu(2 * lam_f * ca.mtimes(J.T, J) / scale)],
                           ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"])
        opts["hess_lag"] = hess
    solver = ca.nlpsol(name, "ipopt", {"x": x, "p": p, "f": f}, opts)
    res = ca.Function(name + "_r", [x, p], [r])
    jac = ca.Function(name + "_J", [x, p], [J])
    return solver, res, jac


# ====================================================================== one event's data
@dataclass
class _Event:
    t_rel: np.ndarray          # (n_b,) padded sample times from t0 [s]
    t0: float
    n: int                     # used samples
    step: int                  # decimation
    z: np.ndarray              # (n_b, k)
    w: np.ndarray              # (n_b, k) residual weights (0 on padding)
    knots: np.ndarray
    slopes: np.ndarray
    s: float
    scale: float
    span: float
    dt: float
    tw: float                  # the hinges' smoothing: over the distance covered in tw [s],
    wmin: float                # at least wmin [m]
    ar1: np.ndarray = None     # (k,) AR(2) coefficients of the residual (the start), and
    ar2: np.ndarray = None     # each gauge's innovations' weight (1)
    gain: np.ndarray = None

    def __post_init__(self):
        k = self.z.shape[1]
        self.ar1 = np.zeros(k) if self.ar1 is None else self.ar1
        self.ar2 = np.zeros(k) if self.ar2 is None else self.ar2
        self.gain = np.ones(k) if self.gain is None else self.gain

    def params(self) -> np.ndarray:
        return np.concatenate([self.t_rel, self.z.ravel(order="F"), self.w.ravel(order="F"),
                               self.knots, self.slopes.ravel(order="F"), self.gain,
                               [self.s, self.scale, self.tw, self.wmin]])


def _event_data(record, detection, influence_lines, settings) -> _Event:
    t = np.asarray(record.t, dtype=float)
    z = np.asarray(record.measured_moments, dtype=float)
    if z.ndim == 1:
        z = z[:, None]
    k = z.shape[1]
    if t.ndim != 1 or t.size < 8 or z.shape[0] != t.size:
        raise ValueError(f"fit_geometry: the record needs at least 8 samples of t and (n_t, k) moments, "
                         f"got t {t.shape} and moments {z.shape}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(z))):
        raise ValueError("fit_geometry: the record's t and measured_moments must be finite")
    if influence_lines.n_sensors != k:
        raise ValueError(f"fit_geometry: the influence lines have {influence_lines.n_sensors} column(s), "
                         f"the record {k} gauge(s)")
    step = max(1, int(math.ceil(t.size / settings.max_samples)))
    ts, zs = t[::step], z[::step]
    n = ts.size
    nb = int(math.ceil(n / settings.sample_bucket) * settings.sample_bucket)
    sig = np.asarray(detection.noise_sigma, dtype=float)
    if sig.shape != (k,):
        raise ValueError(f"fit_geometry: detection.noise_sigma has {sig.size} value(s), the record {k} gauge(s)")
    floor = 1e-12 * max(float(np.max(np.abs(zs))), 1e-300)
    sig = np.maximum(np.where(np.isfinite(sig), sig, floor), floor)
    wj = 1.0 / sig if settings.weighting == "noise" else np.ones(k) / float(np.median(sig))
    tr = np.full(nb, ts[-1] - ts[0])
    tr[:n] = ts - ts[0]
    zb = np.zeros((nb, k))
    zb[:n] = zs
    wb = np.zeros((nb, k))
    wb[:n] = wj[None, :]
    knots, slopes = hinge_lines(influence_lines)
    il_max = float(np.max(np.abs(influence_lines.values)))
    z_max = float(np.max(np.abs(zs)))
    s = z_max / il_max if z_max > 0 and il_max > 0 else 1.0
    scale = float(np.sum((zb * wb) ** 2)) or 1.0
    dt = float(ts[1] - ts[0])
    return _Event(tr, float(ts[0]), n, step, zb, wb, knots, slopes, s, scale,
                  float(influence_lines.extent[1]), dt, settings.kink_samples * dt,
                  1e-9 * float(influence_lines.extent[1]))


# ====================================================================== vehicle vectors
@dataclass
class _Start:
    """A vehicle's unknowns in physical units."""
    T: float
    v: float
    a: float
    d: np.ndarray
    w: np.ndarray

    @property
    def K(self) -> int:
        return int(self.w.size)


def _pack(vehicles, ev, accel) -> np.ndarray:
    out = []
    for q in vehicles:
        out += [q.T - ev.t0, q.v] + ([q.a] if accel else []) + list(q.d) + list(q.w / ev.s)
    return np.concatenate([out, ev.ar1, ev.ar2])


def _unpack(x, counts, ev, accel):
    k = ev.z.shape[1]
    ev.ar1, ev.ar2 = np.array(x[x.size - 2 * k:x.size - k]), np.array(x[x.size - k:])   # warm start
    out, pos = [], 0
    for K in counts:
        T, v = x[pos] + ev.t0, x[pos + 1]
        pos += 2
        a = 0.0
        if accel:
            a = x[pos]
            pos += 1
        d = np.array(x[pos:pos + K - 1])
        pos += K - 1
        w = np.array(x[pos:pos + K]) * ev.s
        pos += K
        out.append(_Start(float(T), float(v), float(a), d, w))
    return out


def _bounds(starts, ev, settings):
    """(lbx, ubx) in the solver's variables, and the names of the unknowns."""
    lo, hi, names = [], [], []
    for vi, q in enumerate(starts, 1):
        dT = settings.entry_range
        T0 = q.T - ev.t0
        lo += [T0 - dT, max(settings.min_speed, q.v * (1 - settings.speed_range))]
        hi += [T0 + dT, min(settings.max_speed, q.v * (1 + settings.speed_range))]
        names += [f"vehicle_{vi}.entry_time", f"vehicle_{vi}.speed"]
        if settings.acceleration:
            lo.append(-settings.max_acceleration)
            hi.append(settings.max_acceleration)
            names.append(f"vehicle_{vi}.acceleration")
        lo += [settings.min_spacing] * (q.K - 1)
        hi += [settings.max_spacing] * (q.K - 1)
        names += [f"vehicle_{vi}.spacing_{i}" for i in range(1, q.K)]
        lo += [0.0] * q.K
        hi += [settings.weight_cap / ev.s] * q.K
        names += [f"vehicle_{vi}.axle_weight_{i}" for i in range(1, q.K + 1)]
    k = ev.z.shape[1]
    on = settings.whitening == "ar2"
    lo += [-1.99 * on] * k + [-0.99 * on] * k
    hi += [1.99 * on] * k + [0.99 * on] * k
    names += [f"ar1_{j}" for j in range(1, k + 1)] + [f"ar2_{j}" for j in range(1, k + 1)]
    return np.array(lo), np.array(hi), names


def _from_detection(dv, settings) -> _Start:
    d = np.clip(np.asarray(dv.spacings_m, dtype=float), settings.min_spacing, settings.max_spacing)
    w = np.clip(np.asarray(dv.axle_loads_N, dtype=float), 0.0, settings.weight_cap)
    return _Start(float(dv.entry_time_s), float(dv.speed_m_s), 0.0, d, w)


def _candidates(q: _Start, settings):
    """{K: start} for K - 1, K, K + 1 around the start's count (module docstring); K + 1 has two
    variants (split the heaviest axle; a light axle in the largest gap)."""
    out = {q.K: [q]}
    pos = np.concatenate([[0.0], np.cumsum(q.d)])
    if q.K >= 3:                                         # merge the closest pair (a vehicle keeps 2 axles)
        i = int(np.argmin(q.d))
        wsum = q.w[i] + q.w[i + 1]
        c = (pos[i] * q.w[i] + pos[i + 1] * q.w[i + 1]) / wsum if wsum > 0 else 0.5 * (pos[i] + pos[i + 1])
        npos = np.concatenate([pos[:i], [c], pos[i + 2:]])
        nw = np.concatenate([q.w[:i], [wsum], q.w[i + 2:]])
        shift = npos[0]
        out[q.K - 1] = [_Start(q.T + shift / q.v, q.v, q.a, np.diff(npos), nw)]
    if q.K < settings.max_axles:
        half = 0.5 * settings.split_spacing
        i = int(np.argmax(q.w))
        npos = np.concatenate([pos[:i], [pos[i] - half, pos[i] + half], pos[i + 1:]])
        nw = np.concatenate([q.w[:i], [0.5 * q.w[i]] * 2, q.w[i + 1:]])
        shift = npos[0]
        npos = npos - shift
        split = _Start(q.T + shift / q.v, q.v, q.a, np.maximum(np.diff(npos), settings.min_spacing), nw)
        out[q.K + 1] = [split]
        if q.K >= 2:
            g = int(np.argmax(q.d))
            npos = np.concatenate([pos[:g + 1], [0.5 * (pos[g] + pos[g + 1])], pos[g + 1:]])
            nw = np.concatenate([q.w[:g + 1], [0.1 * float(np.mean(q.w))], q.w[g + 1:]])
            out[q.K + 1].append(_Start(q.T, q.v, q.a, np.diff(npos), nw))
    return out


# ====================================================================== the fit
def _solve(starts, ev, settings, extra_starts: bool, skip_first: bool = False):
    """Ipopt from ``starts`` (a list of vehicles) and its perturbations: the best result."""
    counts = tuple(q.K for q in starts)
    fn, res, jac, _ = build_solver(counts, ev.t_rel.size, ev.z.shape[1], ev.knots.size,
                                   settings.acceleration, settings.solver_options)
    p = ev.params()
    lbx, ubx, names = _bounds(starts, ev, settings)
    inits = [starts]
    if extra_starts and settings.starts > 1:
        dv, dT = settings.start_speed_step, ev.dt
        moves = [(1 + dv, 0.0), (1 - dv, 0.0), (1.0, dT), (1.0, -dT)]
        for f_v, d_T in moves[:settings.starts - 1]:
            inits.append([_Start(q.T + d_T, q.v * f_v, q.a, q.d, q.w) for q in starts])
    best, n_runs, t_solve, iters = None, 0, 0.0, 0
    for init in inits[int(skip_first):]:
        x0 = np.clip(_pack(init, ev, settings.acceleration), lbx, ubx)
        t0 = time.perf_counter()
        sol = fn(x0=x0, p=p, lbx=lbx, ubx=ubx)
        t_solve += time.perf_counter() - t0
        st = fn.stats()
        n_runs += 1
        iters += int(st.get("iter_count", 0))
        f = float(sol["f"])
        ok = bool(st.get("success", False))
        cand = (not ok, f, np.asarray(sol["x"], dtype=float).ravel(), str(st.get("return_status", "unknown")), ok)
        if best is None or (cand[0], cand[1]) < (best[0], best[1]):
            best = cand
    _, f, x, status, ok = best
    report = SolverReport(name="ipopt", status=status, success=ok, iterations=iters, time_s=t_solve)
    return {"x": x, "f": f, "counts": counts, "report": report, "runs": n_runs, "lbx": lbx, "ubx": ubx,
            "names": names, "res": res, "jac": jac, "p": p}


def _residual(sol, ev):
    k = ev.z.shape[1]
    return np.asarray(sol["res"](sol["x"], sol["p"]), dtype=float).reshape(ev.t_rel.size - 2, k, order="F")[:ev.n - 2]


def _bic(sol, ev, penalty: float = 1.0) -> float:
    m = (ev.n - 2) * ev.z.shape[1]
    e = max(sol["f"] * ev.scale, 1e-300)
    q = int(np.sum(sol["ubx"] > sol["lbx"]))            # free unknowns (AR fixed at 0 without whitening)
    return float(m * math.log(e / m) + penalty * q * math.log(m))


def _plausible(sol, vi, ev, settings) -> bool:
    """Vehicle ``vi`` of a candidate solution has no axle lighter than ``min_axle_fraction`` of its
    gross (nor below :data:`MIN_AXLE_WEIGHT_N`) and no spacing at its lower bound: a spurious axle
    fitted to the dynamics."""
    q = _unpack(sol["x"], sol["counts"], ev, settings.acceleration)[vi]
    floor = max(MIN_AXLE_WEIGHT_N, settings.min_axle_fraction * float(np.sum(q.w)))
    return bool(np.all(q.w >= floor) and np.all(q.d > settings.min_spacing * (1 + 1e-6)))


def fit_geometry(record, detection, influence_lines, settings: GeometrySettings | None = None,
                 **options) -> GeometryFit:
    """Fit every vehicle of one event: entry time, speed, spacings and axle weights (module
    docstring).

    Parameters
    ----------
    record : the event's :class:`~bwim.record.Record` (``t`` [s], ``measured_moments`` (n_t, k)
        [N m] with the baseline removed, e.g. from :func:`bwim.events.event_records`).
    detection : the event's :class:`~bwim.axle_detection.AxleDetection`: its vehicles are the
        starting points, its ``noise_sigma`` the gauges' sigma_j [N m].
    influence_lines : an :class:`~bwim.influence.InfluenceLines` (k columns, the record's gauges)
        or the span L [m] for the closed-form lines (Eq. 3.56) at ``detection.sensor_positions``.
    settings : :class:`~bwim.estimators.settings.GeometrySettings` (default: its defaults);
        ``options`` are its fields in place of their values.

    Returns
    -------
    GeometryFit
        The vehicles (with standard errors, residual, condition, active bounds, criterion values
        and warnings), the chosen solve's report, the starts tried.  A failed solve is returned
        with ``solver.success`` False and every vehicle flagged ``geometry_solve_failed``.
    """
    from dataclasses import replace

    from bwim.influence import InfluenceLines, closed_form

    t_start = time.perf_counter()
    settings = settings or GeometrySettings()
    if options:
        settings = replace(settings, **options)
    if not isinstance(influence_lines, InfluenceLines):
        influence_lines = closed_form(float(influence_lines), detection.sensor_positions)
    ev = _event_data(record, detection, influence_lines, settings)
    if not len(detection.vehicles):
        rep = SolverReport(name="ipopt", status="not run", success=True, iterations=0, time_s=0.0)
        warn = ResultWarning("no_vehicle_found", f"event at t = {ev.t0:.3f} s: the detection found no "
                                                 f"vehicle (dropped peaks: {detection.dropped_peaks})")
        return GeometryFit((), rep, float("nan"), 0, time_s=time.perf_counter() - t_start, warnings=(warn,))

    current = [_from_detection(dv, settings) for dv in detection.vehicles]
    # the detection's counts from its estimate, then each vehicle's K - 1 and K + 1 (BIC), then the
    # perturbed starts at the chosen counts
    sol = _solve(current, ev, settings, extra_starts=False)
    runs = sol["runs"]
    current = _unpack(sol["x"], sol["counts"], ev, settings.acceleration)
    best_bic = _bic(sol, ev, settings.criterion_penalty) if sol["report"].success else math.inf
    criteria = [{q.K: best_bic} for q in current]
    if settings.count_candidates:
        for vi in range(len(current)):
            # greedy: K - 1 and K + 1 of the current count, again from an accepted one; at most
            # one axle more than the detection's, and a candidate with an implausible axle loses
            tried = {current[vi].K: best_bic}
            most = detection.vehicles[vi].axles + 1
            improved = True
            while improved:
                improved = False
                for K, variants in _candidates(current[vi], settings).items():
                    if K in tried or K > most:
                        continue
                    for var in variants:
                        trial = list(current)
                        trial[vi] = var
                        s2 = _solve(trial, ev, settings, extra_starts=False)
                        runs += s2["runs"]
                        b = (_bic(s2, ev, settings.criterion_penalty)
                             if s2["report"].success and _plausible(s2, vi, ev, settings) else math.inf)
                        tried[K] = min(tried.get(K, math.inf), b)
                        if b < best_bic or not sol["report"].success and s2["report"].success:
                            best_bic, sol, improved = b, s2, True
                            current = _unpack(s2["x"], s2["counts"], ev, settings.acceleration)
            criteria[vi] = tried
    if settings.starts > 1:
        s2 = _solve(current, ev, settings, extra_starts=True, skip_first=True)
        runs += s2["runs"]
        if (not s2["report"].success, s2["f"]) < (not sol["report"].success, sol["f"]):
            sol = s2
            current = _unpack(s2["x"], s2["counts"], ev, settings.acceleration)
    vehicles, fitted, event_res = _report(sol, current, criteria, ev, record, settings)
    return GeometryFit(tuple(vehicles), sol["report"], event_res, runs, "bic",
                       time.perf_counter() - t_start, fitted, objective=float(sol["f"] * ev.scale))


# ====================================================================== reporting
def _report(sol, vehicles, criteria, ev, record, settings):
    x, p, counts = sol["x"], sol["p"], sol["counts"]
    k = ev.z.shape[1]
    nb = ev.t_rel.size
    r = _residual(sol, ev)
    J = np.asarray(sol["jac"](x, p), dtype=float)
    # Jacobian in physical units: the weights' columns are per y = w / s
    sizes = _vehicle_sizes(counts, settings.acceleration)
    col_scale = np.ones(x.size)
    pos = 0
    for K, size in zip(counts, sizes):
        col_scale[pos + size - K:pos + size] = ev.s
        pos += size
    Jp = J / col_scale[None, :]
    free = np.flatnonzero(sol["ubx"] > sol["lbx"])
    m, q = (ev.n - 2) * k, free.size
    rss = float(np.sum(r ** 2))
    s2 = rss / max(m - q, 1)
    info = Jp[:, free].T @ Jp[:, free]
    cov = np.zeros((x.size, x.size))
    try:
        cf = np.linalg.inv(info) * s2
        if not np.all(np.isfinite(cf)):
            raise np.linalg.LinAlgError
    except np.linalg.LinAlgError:
        cf = np.full((q, q), np.nan)
    cov[np.ix_(free, free)] = cf
    std = np.sqrt(np.clip(np.diag(cov), 0, None))
    # model moments at every sample of the record (for plots and summaries)
    t_all = np.asarray(record.t, dtype=float)
    fitted = _moments_numpy(vehicles, t_all, ev, settings.acceleration)
    zr = np.asarray(record.measured_moments, dtype=float).reshape(t_all.size, -1)
    w_all = ev.w[0]
    lbx, ubx, names = sol["lbx"], sol["ubx"], sol["names"]
    span_tol = BOUND_TOLERANCE * np.maximum(ubx - lbx, 1e-12)
    out = []
    pos = 0
    success = sol["report"].success
    for vi, (veh, size) in enumerate(zip(vehicles, sizes)):
        K = veh.K
        sl = slice(pos, pos + size)
        cv, sd = cov[sl, sl], std[sl]
        iw = slice(size - K, size)
        cw = cv[iw, iw]
        dw = np.sqrt(np.clip(np.diag(cw), 1e-300, None))
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):   # a singular group: cond 1
            corr = cw / np.outer(dw, dw)
        cond = float(np.max(np.abs(corr - np.diag(np.diag(corr))))) if K > 1 else 0.0
        if not np.isfinite(cond):
            cond = 1.0
        std_gross = float(math.sqrt(max(float(np.sum(cw)), 0.0))) if np.all(np.isfinite(cw)) else float("nan")
        nd = 2 + int(settings.acceleration)
        active = []
        for i in range(pos, pos + size):
            if x[i] - lbx[i] <= span_tol[i]:
                active.append(names[i].split(".", 1)[1] + ":lower")
            elif ubx[i] - x[i] <= span_tol[i]:
                active.append(names[i].split(".", 1)[1] + ":upper")
        # the vehicle's own samples: any axle on the span
        xs = _axle_positions(veh, t_all, settings.acceleration)
        on = np.any((xs >= 0) & (xs <= ev.span), axis=1)
        rv = (zr - fitted)[on]
        fit_res = float(np.sqrt(np.mean((rv * w_all[None, :]) ** 2))) if on.any() else float("nan")
        zn = float(np.linalg.norm(zr[on])) if on.any() else 0.0
        rel = float(np.linalg.norm(rv) / zn) if zn > 0 else float("nan")
        fv = FittedVehicle(
            entry_time_s=veh.T, speed_m_s=veh.v, acceleration_m_s2=veh.a, axles=K,
            spacings_m=tuple(float(d) for d in veh.d), axle_weights_N=tuple(float(w) for w in veh.w),
            std_entry_time_s=float(sd[0]), std_speed_m_s=float(sd[1]),
            std_spacings_m=tuple(float(v) for v in sd[nd:nd + K - 1]),
            std_axle_weights_N=tuple(float(v) for v in sd[iw]), std_gross_weight_N=std_gross,
            fit_residual=fit_res, relative_residual=rel, condition=cond, active_bounds=tuple(active),
            criterion=dict(sorted(criteria[vi].items())) if vi < len(criteria) else {})
        out.append(_with_warnings(fv, vi + 1, success, sol["report"].status, settings))
        pos += size
    event_res = float(np.sqrt(np.mean(r ** 2)))
    return out, fitted, event_res


def _axle_positions(veh: _Start, t, accel):
    tau = t - veh.T
    base = veh.v * tau + (0.5 * veh.a * tau ** 2 if accel else 0.0)
    off = np.concatenate([[0.0], np.cumsum(veh.d)])
    return base[:, None] - off[None, :]


def _moments_numpy(vehicles, t, ev, accel):
    """M_hat at times ``t`` (numpy, the same hinge form as the NLP)."""
    out = np.zeros((t.size, ev.slopes.shape[1]))
    for veh in vehicles:
        xs = _axle_positions(veh, t, accel)
        for i in range(veh.K):
            u = xs[:, i:i + 1] - ev.knots[None, :]
            width = veh.v * ev.tw + ev.wmin
            h = (np.minimum(np.maximum(u + 0.5 * width, 0.0), width) ** 2 / (2 * width)
                 + np.maximum(u - 0.5 * width, 0.0))
            out += veh.w[i] * (h @ ev.slopes)
    return out


def _with_warnings(fv: FittedVehicle, number: int, success: bool, status: str, settings) -> FittedVehicle:
    from dataclasses import replace

    name = f"vehicle {number} (t = {fv.entry_time_s:.3f} s, {fv.axles} axles)"
    ws = []
    if not success:
        ws.append(ResultWarning("geometry_solve_failed", f"{name}: Ipopt did not solve the joint NLP "
                                                         f"(status {status}); the values are its last iterate"))
    low = [f"axle_weight_{i}" for i, w in enumerate(fv.axle_weights_N, 1) if not w >= MIN_AXLE_WEIGHT_N]
    if low:
        ws.append(ResultWarning("weight_not_positive", f"{name}: {', '.join(low)} below "
                                                       f"{MIN_AXLE_WEIGHT_N / 1e3:g} kN (at the bound 0: the fit "
                                                       f"wants a negative load; a spurious axle or a wrong geometry)"))
    high = [b.split(":")[0] for b in fv.active_bounds if b.startswith("axle_weight") and b.endswith(":upper")]
    if high:
        ws.append(ResultWarning("weight_at_bound", f"{name}: {', '.join(high)} at the cap "
                                                   f"{settings.weight_cap / 1e3:g} kN"))
    sp = [b for b in fv.active_bounds if b.startswith("spacing")]
    if sp:
        ws.append(ResultWarning("spacing_at_bound", f"{name}: {', '.join(sp)} (bounds "
                                                    f"{settings.min_spacing:g}..{settings.max_spacing:g} m)"))
    sv = [b for b in fv.active_bounds if b.startswith(("speed", "entry_time"))]
    if sv:
        ws.append(ResultWarning("speed_at_bound", f"{name}: {', '.join(sv)} at the search range's end "
                                                  f"(speed {fv.speed_m_s:.2f} m/s)"))
    if (not (fv.fit_residual <= MAX_FIT_RESIDUAL) and not (fv.relative_residual <= MAX_RELATIVE_RESIDUAL)):
        ws.append(ResultWarning("fit_residual", f"{name}: residual {fv.fit_residual:.1f} noise sigmas, "
                                                f"{100 * fv.relative_residual:.0f} % of the signal (limits "
                                                f"{MAX_FIT_RESIDUAL:g} sigma and {100 * MAX_RELATIVE_RESIDUAL:.0f} %): "
                                                f"no model of this count fits"))
    if fv.condition > MAX_WEIGHT_CORRELATION:
        ws.append(ResultWarning("axles_not_separable", f"{name}: two axle weights correlate at "
                                                       f"{fv.condition:.3f} (> {MAX_WEIGHT_CORRELATION}): only "
                                                       f"their sum is determined"))
    return replace(fv, warnings=tuple(ws))
