"""Method I: constant axle weights from influence lines (chapter section 3.4.1).

The vehicle is replaced by constant axle weights ``N = (N_1..N_n)`` [N], axle ``i`` at
``x_i(t) = v (t - t_entry) - offset_i`` [m] (:meth:`bwim.problem.Problem.axle_positions`; an
event of several vehicles has every axle of the event as an unknown, front vehicle first).  The predicted moments at the ``k`` sensors are the
superposition of the influence lines (Eq. 3.57)::

    Z_hat(t) = sum_i N_i IL(x_i(t)) = A(t) N,     A(t)[j, i] = IL_j(x_i(t)),

and the weights minimise the weighted squared misfit over the ``NT`` samples (Eq. 3.58)::

    E(N) = sum_t (Z_t - A(t) N)^T B (Z_t - A(t) N),    lb_i <= N_i <= ub_i,

by default ``0 <= N_i <= identification.weight_cap``.  This is a bound-constrained convex QP; it
is posed as a CasADi NLP and solved by Ipopt (``nlpsol('ipopt')``) or by CasADi's SQP
(``nlpsol('sqpmethod')``, the counterpart of the chapter's fmincon, Eq. 3.59) with a QP solver of
the casadi wheel inside (``qrqp`` by default: an active-set method, exact on this small dense QP).

The solver is built once per structure, i.e. per (samples ``NT``, sensors ``k``, axles ``n``,
solver, QP solver, options), and cached.  Everything else is a parameter: the measured moments
``Z``, the influence-line matrix ``A`` (so the bridge, the sensors' positions, the axle geometry,
the speed and the source of the influence lines never cause a rebuild), the weight matrix ``B``
and the two scale factors.  Many records of one length reuse one solver.

Scaling: the variables are ``N / s`` with ``s = max|Z| / max|A|`` (the size of a load that
explains the peak moment) and the objective is divided by ``sum_t Z_t^T B Z_t``, so both are of
order one whatever the units of the data.

Units: moments [N m], influence lines [m], weights [N].  Signs: :mod:`bwim.conventions`.
"""
from __future__ import annotations

from dataclasses import dataclass
import time

import numpy as np

from bwim.cache import StructureCache
from bwim.estimate import Estimate, SolveError, SolverReport
from bwim.validation import check_finite_array
from bwim.estimators.options import freeze_options, merge_options
from bwim.estimators.settings import STATIC_SOLVERS as SOLVERS, StaticSettings, resolve

_IPOPT_OPTIONS = {
    "print_time": False,
    "error_on_fail": False,
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    # a QP: the Hessian and the (absent) constraint Jacobians never change
    "ipopt.hessian_constant": "yes",
    "ipopt.jac_c_constant": "yes",
    "ipopt.jac_d_constant": "yes",
    "ipopt.tol": 1e-12,
    "ipopt.max_iter": 200,
    "ipopt.honor_original_bounds": "yes",  # return a point inside the bounds, not the relaxed ones
}

_SQP_OPTIONS = {
    "print_time": False,
    "error_on_fail": False,
    "print_header": False,
    "print_iteration": False,
    "print_status": False,
    "tol_pr": 1e-12,
    "tol_du": 1e-12,
    "max_iter": 100,
}

_QPSOL_OPTIONS = {
    "qrqp": {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False},
    "osqp": {"osqp": {"verbose": False}, "error_on_fail": False},
}


@dataclass(frozen=True)
class StaticProblemData:
    """The numbers of one Method I solve (what the cached solver takes as parameters).

    Attributes
    ----------
    t : (NT,) sample times [s].
    axle_positions : (NT, n) x_i(t) [m].
    influence_matrix : (NT, k, n) A(t)[j, i] = IL_j(x_i(t)) [m] (Eq. 3.57).
    measured : (NT, k) Z [N m].
    weights : (k, k) B, symmetric positive definite.
    lower, upper : (n,) bounds on N_i [N].
    influence_source : where the influence lines came from.
    """

    t: np.ndarray
    axle_positions: np.ndarray
    influence_matrix: np.ndarray
    measured: np.ndarray
    weights: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    influence_source: str = ""


def _weight_matrix(weights, k: int) -> np.ndarray:
    if weights is None:
        return np.eye(k)
    b = check_finite_array("weights (B)", weights)
    if b.ndim == 1 and b.size == k:
        b = np.diag(b)
    if b.shape != (k, k):
        raise ValueError(f"weights (B) must be a ({k}, {k}) matrix for {k} sensors (or {k} diagonal "
                         f"entries), got shape {b.shape}")
    if not np.allclose(b, b.T, rtol=1e-12, atol=0.0):
        raise ValueError(f"weights (B) must be symmetric, got {b.tolist()}")
    try:
        np.linalg.cholesky(b)
    except np.linalg.LinAlgError:
        raise ValueError(f"weights (B) must be positive definite (Eq. 3.55), got {b.tolist()}") from None
    return b


def _bounds(bounds, n: int, cap: float) -> tuple[np.ndarray, np.ndarray]:
    """The (lower, upper) weight bounds [N] of each of the ``n`` axles: ``0 <= N_i <= cap`` by
    default.  ``bounds`` is :attr:`StaticSettings.bounds`, already checked as a pair of numbers or
    of number sequences; what needs ``n`` (one value an axle, lower <= upper) is checked here."""
    if bounds is None:
        return np.zeros(n), np.full(n, float(cap))
    out = []
    for name, b in zip(("lower", "upper"), bounds):
        arr = np.full(n, float(b)) if np.ndim(b) == 0 else np.array(b, dtype=float)
        if arr.shape != (n,):
            raise ValueError(f"bounds: {name} must be a number or {n} values (one an axle), got {b!r}")
        out.append(arr)
    lo, hi = out
    if np.any(lo > hi):
        i = int(np.argmax(lo > hi))
        raise ValueError(f"bounds: axle {i + 1} has lower {lo[i]} N above upper {hi[i]} N")
    return lo, hi


def prepare(problem, record, settings: StaticSettings | None = None) -> StaticProblemData:
    """Check the record against the problem and ``settings`` (default: the problem's), and assemble
    the data of Eq. 3.58; raises ValueError before any solve.

    ``settings.influence_lines``: see :func:`bwim.influence.resolve` (default: from the FE beam).
    """
    from bwim import influence

    if settings is None:
        settings = resolve("static", problem)
    t = check_finite_array("record.t", record.t)
    z = check_finite_array("record.measured_moments", record.measured_moments)
    k = len(problem.sensor_positions)
    if t.ndim != 1 or t.size < 2:
        raise ValueError(f"record.t must be a 1-D array of at least 2 samples, got shape {t.shape}")
    if z.ndim != 2 or z.shape != (t.size, k):
        raise ValueError(f"record.measured_moments must have shape ({t.size}, {k}) for {t.size} "
                         f"samples and the problem's {k} sensors, got {z.shape}")
    if np.any(np.diff(t) <= 0):
        raise ValueError("record.t must increase strictly")
    il = influence.resolve(problem, settings.influence_lines)
    x = problem.axle_positions(t)            # every axle of the event, x_i(t) = v (t - t_entry) - offset_i
    on_span = (x >= 0) & (x <= problem.bridge.span)
    never = np.flatnonzero(~on_span.any(axis=0))
    if never.size:
        raise ValueError(f"record: axle {never[0] + 1} is never on the span during t = {t[0]:g}..{t[-1]:g} s "
                         f"(the event is on the bridge at t = {problem.time_on_bridge[0]:g}.."
                         f"{problem.time_on_bridge[1]:g} s), so its weight cannot be identified")
    a = il(x).transpose(0, 2, 1)  # (NT, k, n)
    lo, hi = _bounds(settings.bounds, problem.n_axles, settings.weight_cap)
    return StaticProblemData(t=t, axle_positions=x, influence_matrix=a, measured=z,
                             weights=_weight_matrix(settings.weights, k), lower=lo, upper=hi,
                             influence_source=il.source)


def check_settings(problem, settings: StaticSettings) -> None:
    """What :func:`prepare` checks of ``settings`` without a record (B against the problem's
    sensors, the bounds against its axles, a file of influence lines), so that a study can refuse a
    bad method before its first scenario."""
    from bwim import influence

    _weight_matrix(settings.weights, len(problem.sensor_positions))
    _bounds(settings.bounds, problem.n_axles, settings.weight_cap)
    if settings.influence_lines not in (None, "fe"):        # the FE beam's are built by every solve
        influence.resolve(problem, settings.influence_lines)


# ---------------------------------------------------------------------------------------- solver
SOLVER_CACHE = StructureCache("static_solver", maxsize=16)
"""Method I solvers by (samples, sensors, axles, solver, options): the record length is in the
key, so a study of several speeds (record lengths) and solvers of a few vehicles stays within 16."""




def solver_options(solver: str, qpsol: str = "qrqp", options: dict | None = None) -> dict:
    """The nlpsol options used for ``solver`` (quiet, tight tolerances), updated by ``options``."""
    if solver == "ipopt":
        base = dict(_IPOPT_OPTIONS)
    else:
        base = dict(_SQP_OPTIONS, qpsol=qpsol, qpsol_options=_QPSOL_OPTIONS.get(qpsol, {}))
    return merge_options(base, options)


def build_solver(n_samples: int, n_sensors: int, n_axles: int, solver: str = "ipopt",
                 qpsol: str = "qrqp", options: dict | None = None):
    """The CasADi solver of Eq. 3.58 for one structure, built once and cached.

    Decision variables: the scaled weights ``y = N / s`` (n,).  Parameters, in this order:
    ``Z`` (NT*k, sample-major), ``A`` (NT*k x n, column-major), ``B`` (k x k, column-major),
    ``s`` and the objective scale ``c``.  Objective: ``E(s y) / c``.

    Returns ``(solver_function, build_time_s, cached)``.
    """
    import casadi as ca

    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
    if solver == "sqpmethod" and not ca.has_conic(qpsol):
        raise ValueError(f"qpsol {qpsol!r} is not available in this casadi build")
    opts = solver_options(solver, qpsol, options)
    key = (int(n_samples), int(n_sensors), int(n_axles), solver, qpsol if solver == "sqpmethod" else None,
           freeze_options(opts))
    t0 = time.perf_counter()
    fn, cached = SOLVER_CACHE.lookup(key, lambda: _build_solver(n_samples, n_sensors, n_axles, solver, opts))
    return fn, (0.0 if cached else time.perf_counter() - t0), cached


def _build_solver(n_samples, n_sensors, n_axles, solver, opts):
    """The nlpsol of :func:`build_solver` (uncached)."""
    import casadi as ca

    m = n_samples * n_sensors
    n_p = m + m * n_axles + n_sensors**2 + 2
    p = ca.MX.sym("p", n_p)
    z = p[0:m]
    a = ca.reshape(p[m:m + m * n_axles], m, n_axles)
    b = ca.reshape(p[m + m * n_axles:n_p - 2], n_sensors, n_sensors)
    s = p[n_p - 2]
    c = p[n_p - 1]
    y = ca.MX.sym("y", n_axles)
    r = ca.reshape(z - ca.mtimes(a, y * s), n_sensors, n_samples)  # column t = Z_t - A(t) N
    f = ca.sum1(ca.sum2(r * ca.mtimes(b, r))) / c
    return ca.nlpsol(f"bwim_static_{solver}", solver, {"x": y, "p": p, "f": f}, opts)


def weight_correlation(influence_matrix, weights) -> np.ndarray:
    """Correlation matrix of the weight estimates' errors under white measurement noise,
    from the covariance (A^T B A)^-1 of the least-squares problem (Eq. 3.58); near -1 between
    two axles means only their sum is determined (a tandem or tridem)."""
    nt, k, n = influence_matrix.shape
    info = np.einsum("tji,jl,tlm->im", influence_matrix, weights, influence_matrix)
    cov = np.linalg.pinv(info)
    d = np.sqrt(np.clip(np.diag(cov), 1e-300, None))
    return cov / np.outer(d, d)


def identify_static(problem, record, settings: StaticSettings | None = None, **options) -> Estimate:
    """Identify constant axle weights by Method I (Eqs. 3.56-3.59).

    Parameters
    ----------
    problem : bwim.problem.Problem
        Bridge, sensors and ``passages`` (speed, entry time, axle offsets), and its
        ``[identification]`` settings.
    record : bwim.record.Record
        ``t`` [s] and ``measured_moments`` (NT, k) [N m]; any sampling rate.
    settings : StaticSettings, optional
        Default: the problem's (:func:`bwim.estimators.settings.settings_for`).
    **options
        Fields of :class:`~bwim.estimators.settings.StaticSettings` in place of the settings'
        values: ``solver`` ("ipopt" or "sqpmethod"), ``influence_lines`` (InfluenceLines, "fe",
        "closed-form" or a CSV path; default from the FE beam, equal to Eq. 3.56 for a simply
        supported span), ``weights`` (B of Eq. 3.58, (k, k) or its diagonal; identity by
        default), ``bounds`` ((lower, upper), each a number or one value an axle [N]; default
        ``(0, weight_cap)``), ``weight_cap`` [N], ``qpsol`` (the QP solver inside sqpmethod:
        "qrqp", active set, exact in one SQP step, or "osqp", inexact QP answers corrected by
        more SQP iterations), ``solver_options`` (nlpsol options over the quiet defaults).

    Returns
    -------
    Estimate
        ``method="static"``, ``axle_weights`` [N] front first, the solver's report (status,
        iterations, solve time [s]), ``fitted_moments`` = A(t) N [N m]; ``details`` holds the
        objective value ``E`` [N^2 m^2], the build time, whether the solver came from the cache,
        the active bounds, the influence lines' source and the weights' error correlation.

    Raises
    ------
    ValueError
        Bad settings or input, before any solve.
    SolveError
        The solver did not succeed; carries its return status.
    """
    settings = resolve("static", problem, settings, options)
    solver, qpsol = settings.solver, settings.qpsol
    data = prepare(problem, record, settings)
    nt, k, n = data.influence_matrix.shape
    fn, build_time, cached = build_solver(nt, k, n, solver, qpsol, settings.solver_options)

    z = data.measured.ravel()                                  # sample-major: Z_t stacked
    a = data.influence_matrix.reshape(nt * k, n)               # rows (t, j)
    a_max = float(np.max(np.abs(a)))
    z_max = float(np.max(np.abs(z)))
    if not a_max > 0:
        raise ValueError(f"influence lines ({data.influence_source}) are zero at every axle position of "
                         f"the record (t = {data.t[0]:g}..{data.t[-1]:g} s): no weight can be identified")
    s = z_max / a_max if z_max > 0 else 1.0
    c = float(np.einsum("tj,jl,tl->", data.measured, data.weights, data.measured))
    c = c if c > 0 else 1.0
    p = np.concatenate([z, a.ravel(order="F"), data.weights.ravel(order="F"), [s, c]])
    y0 = np.clip(np.full(n, 1.0 / n), data.lower / s, data.upper / s)  # N_i ~ s / n

    t0 = time.perf_counter()
    sol = fn(x0=y0, p=p, lbx=data.lower / s, ubx=data.upper / s)
    solve_time = time.perf_counter() - t0
    stats = fn.stats()
    status = str(stats.get("return_status", "unknown"))
    iterations = int(stats.get("iter_count", -1))
    if not stats.get("success", False):
        raise SolveError(f"Method I ({solver}) did not solve: {iterations} iterations", status)

    weights_n = np.asarray(sol["x"], dtype=float).ravel() * s
    fitted = (a @ weights_n).reshape(nt, k)
    correlation = weight_correlation(data.influence_matrix, data.weights)
    tol = 1e-9 * max(1.0, float(np.max(np.abs(weights_n))))
    active = [("lower" if w - lo <= tol else "upper" if hi - w <= tol else None)
              for w, lo, hi in zip(weights_n, data.lower, data.upper)]
    return Estimate(
        method="static", axle_weights=weights_n,
        solver_report=SolverReport(name=solver, status=status, success=True, iterations=iterations,
                                   time_s=solve_time),
        time_s=solve_time,
        t=data.t, loads=None, fitted_moments=fitted,
        details={"objective": float(sol["f"]) * c, "build_time_s": build_time, "solver_cached": cached,
                 "active_bounds": active, "influence_lines": data.influence_source,
                 "weight_correlation": correlation,
                 **({"qpsol": qpsol} if solver == "sqpmethod" else {})})
