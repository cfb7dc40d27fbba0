"""The QP solvers of the moving-horizon window: which are supported, their tuned options, how each
is built and called, and its status in one vocabulary.

Supported solvers (:data:`SUPPORTED_SOLVERS`, each checked against a dense least-squares (BVLS
with bounds) solution of the same window to 1e-6 and against each other window after window in
tests/test_mhe.py): ``osqp`` (condensed; eps 1e-10 with polishing -- at its default tolerance
it is percent-level wrong), ``direct`` (condensed: the unconstrained window's linear solve in
NumPy, :class:`bwim.estimators.mhe.window.DirectWindow`; windows whose solution leaves the bounds go
to OSQP with OSQP's options), ``qpoases`` (condensed: a dense active-set method), ``hpipm``
(banded: its plugin needs the stage structure) and ``ipopt`` (both; ``hessian_constant``,
``jac_c_constant``: one iteration without bounds).  Their tuned options and why:
:func:`tuned_solver_options`.  The formulations themselves are :mod:`bwim.estimators.mhe.window`'s.

A CasADi ``conic`` (the QP layer under ``qpsol``) solves the window's QP data ``1/2 x^T H x +
g^T x``, ``A x = b``, ``lbx <= x <= ubx`` directly; Ipopt gets the same QP as an ``nlpsol`` with
H's, g's and A's non-zeros as parameters (:func:`build_qp_solver`).  Each plugin reports its own
status words; :func:`window_status` turns them, with checks of the solution itself, into the
``(status, success)`` pair the estimator reports and raises on.
"""
from __future__ import annotations

from contextlib import contextmanager, nullcontext
import os
import sys

import numpy as np

from bwim.estimators import settings as _settings
from bwim.estimators.options import merge_options

SUPPORTED_SOLVERS = _settings.MHE_SOLVERS
"""Solvers whose window solutions agree with a dense least-squares solve to 1e-6 (tested)."""

FORMULATIONS = _settings.MHE_FORMULATIONS
"""The window formulations (:data:`bwim.estimators.mhe.window.WINDOW_CLASSES`)."""

SOLVER_FORMULATIONS = _settings.MHE_SOLVER_FORMULATIONS
"""Formulations each solver supports (verified to 1e-6).  Not listed: osqp on the banded form
(with active bounds it hit 100000 ADMM iterations without reaching eps 1e-10, and unbounded it
was only 5e-10-close), hpipm on the condensed form (its plugin needs the OCP stage structure),
qpoases on the banded form (a dense active-set method on thousands of variables)."""

DEFAULT_FORMULATION = _settings.MHE_DEFAULT_FORMULATION
"""Formulation used when none is given (measured fastest on the reference record, see
:mod:`bwim.estimators.mhe.window`)."""

DEFAULT_SOLVER = _settings.MHE_DEFAULT_SOLVER
"""MHE solver when neither ``solver=`` nor ``identification.mhe_solver`` names one: ``direct``,
the fastest on the 120-state reference record with the default window and step
(scripts/benchmark_mhe.py, scripts/compare_solvers_mhe.py): a window's QP data are dense products
that BLAS forms several times faster than CasADi's evaluation of the condensing graph, and
without bounds the QP is a linear solve, exact where OSQP stops at its tolerance (the default was
osqp before; the emitted loads moved by 6e-10 of the largest load on the reference record at
200 Hz, where direct's agree with the fixed-lag DP+USC solution to 5e-14 and osqp's to 1.6e-10).
Of the iterative solvers osqp is ahead of Ipopt and qpOASES, all condensed, and of
the banded hpipm and Ipopt.  With few states the banded form
gains (:mod:`bwim.estimators.mhe.window`): with 10 modes (20 states) the banded hpipm is the
fastest at W = 100 and osqp at W = 50."""

HPIPM_INF = 1e3
"""hpipm's stand-in for infinite bounds (internal units; see :func:`tuned_solver_options`)."""


# ====================================================================== options
def tuned_solver_options(solver: str, overrides: dict | None = None) -> dict:
    """CasADi options for ``solver`` tuned so that windows agree to 1e-6 (see module doc).

    osqp: eps_abs = eps_rel = 1e-10, polishing, warm start of primal and dual, and infeasibility
    detection effectively off (eps_prim_inf = eps_dual_inf = 1e-14): a window is always feasible and
    bounded, but when an axle has just entered the span the data hardly see its static component
    (smallest Hessian eigenvalue 1e-7 of 4), and at the default 1e-4 osqp called such a window
    "dual infeasible" (10 m/s, W = 25).  hpipm: its plugin
    bounds every variable and replaces infinity by ``inf``; the internal variables are of order
    one (at most ~12 measured, lambda = 1e-6), and the complementarity it averages over all those
    fake bounds hides the real ones: with inf = 1e6 (and tolerances 1e-10) it stopped at its
    iteration limit, with 1e5 it converged but a bounded window was 3e-6 off; inf = 1e3 with
    res_m_max = 1e-12 agrees to 1e-9 (a solution within inf / 10 of it raises SolveError).
    qpoases: dense, silent.  ipopt: tol 1e-12, constant Hessian and Jacobians, MUMPS, no bound
    relaxation (its default 1e-8 let bounded loads reach -2e-3 N).  ``overrides`` are merged in
    (nested dicts of plugin options merged, :func:`bwim.estimators.options.merge_options`).
    """
    base = {"error_on_fail": False, "print_time": False}
    if solver in ("osqp", "direct"):     # direct: OSQP's, for the windows its bounds cut
        base.update({"osqp": {"eps_abs": 1e-10, "eps_rel": 1e-10, "polish": True,
                              "polish_refine_iter": 5, "max_iter": 20000, "verbose": False,
                              "eps_prim_inf": 1e-14, "eps_dual_inf": 1e-14},
                     "warm_start_primal": True, "warm_start_dual": True})
    elif solver == "hpipm":
        base.update({"inf": HPIPM_INF, "hpipm": {"mode": "balance", "iter_max": 300, "res_g_max": 1e-10,
                                                 "res_b_max": 1e-10, "res_d_max": 1e-10,
                                                 "res_m_max": 1e-12}})
    elif solver == "qpoases":
        base.update({"printLevel": "none", "sparse": False})
    elif solver == "ipopt":
        base = {"print_time": False, "error_on_fail": False,
                "ipopt": {"print_level": 0, "sb": "yes", "tol": 1e-12, "hessian_constant": "yes",
                          "jac_c_constant": "yes", "jac_d_constant": "yes", "linear_solver": "mumps",
                          "bound_relax_factor": 0.0, "max_iter": 500}}
    return merge_options(base, overrides)


def thaw_options(frozen) -> dict:
    """The options dict of a frozen (hashable) copy (:func:`bwim.estimators.options.freeze_options`)."""
    out = {}
    for k, v in frozen:
        if isinstance(v, tuple) and v and all(isinstance(t, tuple) and len(t) == 2 and isinstance(t[0], str) for t in v):
            out[k] = thaw_options(v)
        else:
            out[k] = list(v) if isinstance(v, tuple) else v
    return out


# ====================================================================== checks
def check_solver(solver) -> str:
    """The solver's plugin name, checked to be supported and present in this CasADi build."""
    if not isinstance(solver, str):
        raise ValueError(f"identification.mhe_solver must be a string, got {solver!r}")
    name = solver.strip().lower()
    if name not in SUPPORTED_SOLVERS:
        raise ValueError(f"identification.mhe_solver: unknown MHE solver {solver!r}; use one of "
                         f"{', '.join(SUPPORTED_SOLVERS)}")
    import casadi as ca

    available = ca.has_nlpsol(name) if name == "ipopt" else ca.has_conic("osqp" if name == "direct" else name)
    if not available:
        raise ValueError(f"identification.mhe_solver: {name!r} is not available in this CasADi build")
    return name


def check_formulation(solver: str, formulation) -> str:
    """``formulation``, or the solver's default for None, checked to suit the solver."""
    if formulation is None:
        return DEFAULT_FORMULATION[solver]
    if formulation not in FORMULATIONS:
        raise ValueError(f"identification.mhe_formulation must be one of {FORMULATIONS}, got {formulation!r}")
    if formulation not in SOLVER_FORMULATIONS[solver]:
        raise ValueError(f"identification.mhe_formulation = {formulation!r} does not suit {solver} "
                         f"(use {', '.join(SOLVER_FORMULATIONS[solver])})")
    return formulation


# ====================================================================== build and call
@contextmanager
def quiet_stdout():
    """Silence C-level stdout (qpOASES prints its banner on first use whatever printLevel says)."""
    try:
        sys.stdout.flush()
        fd = os.dup(1)
    except (OSError, ValueError, AttributeError):
        yield
        return
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            try:
                yield
            finally:
                os.dup2(fd, 1)
    finally:
        os.close(fd)


def build_qp_solver(solver: str, h_sparsity, a_sparsity, options: dict):
    """The CasADi Function solving ``1/2 x^T H x + g^T x`` s.t. ``A x = b`` and bounds on x, for
    H and A of the given sparsity: a ``conic``, or for Ipopt an ``nlpsol`` with H's, g's and A's
    non-zeros as parameters (constant Hessian and Jacobians, so one Newton step without bounds)."""
    import casadi as ca

    if solver == "direct":      # its bounded windows go to OSQP (window.DirectWindow)
        solver = "osqp"
    if solver == "ipopt":
        n_x = int(h_sparsity.size1())
        nh, na = h_sparsity.nnz(), a_sparsity.nnz()
        xs = ca.MX.sym("x", n_x)
        q = ca.MX.sym("q", nh + n_x + na)
        Hm = ca.MX(h_sparsity, q[:nh])
        gm = q[nh:nh + n_x]
        fq = 0.5 * ca.bilin(Hm, xs, xs) + ca.dot(gm, xs)
        nlp = {"x": xs, "p": q, "f": fq}
        if a_sparsity.size1():
            Am = ca.MX(a_sparsity, q[nh + n_x:])
            nlp["g"] = ca.mtimes(Am, xs)
        return ca.nlpsol("mhe_window", "ipopt", nlp, options)
    with quiet_stdout() if solver == "qpoases" else nullcontext():
        return ca.conic("mhe_window", solver, {"h": h_sparsity, "a": a_sparsity}, options)


def solver_arguments(solver: str, H, g, A, b, lbx, ubx, n_g: int, x0=None, lam_x0=None,
                     lam_g0=None) -> dict:
    """The call arguments of :func:`build_qp_solver`'s Function for one window's QP data."""
    if solver == "ipopt":
        args = {"p": np.concatenate([np.asarray(H.nonzeros()), np.asarray(g).ravel(),
                                     np.asarray(A.nonzeros())]),
                "lbx": lbx, "ubx": ubx}
        if n_g:
            args["lbg"] = b
            args["ubg"] = b
        if lam_g0 is not None and n_g:
            args["lam_g0"] = lam_g0
    else:
        args = {"h": H, "g": g, "a": A, "lba": b, "uba": b, "lbx": lbx, "ubx": ubx}
        if lam_g0 is not None and n_g:
            args["lam_a0"] = lam_g0
    if x0 is not None:
        args["x0"] = x0
    if lam_x0 is not None:
        args["lam_x0"] = lam_x0
    return args


def call_solver(function, solver: str, args: dict, first_call: bool):
    """``function(**args)``, with C-level stdout silenced where the plugin prints regardless."""
    if solver == "osqp" or (solver == "qpoases" and first_call):
        with quiet_stdout():      # osqp prints "Polishing not needed" whatever verbose says
            return function(**args)
    return function(**args)


def constraint_multipliers(result: dict):
    """The multipliers of ``A x = b`` from a call's result (``lam_g`` of nlpsol, ``lam_a`` of conic)."""
    return np.asarray(result["lam_g"] if "lam_g" in result else result["lam_a"]).ravel()


# ====================================================================== status
def solver_status(solver: str, stats: dict) -> tuple[str, bool]:
    """The plugin's own status word and whether it means success (``stats["success"]`` and, for
    osqp, Ipopt and hpipm, the status that says solved)."""
    status = stats.get("return_status", stats.get("unified_return_status", "unknown"))
    success = bool(stats.get("success", False))
    if solver == "osqp":
        success = success and str(status) == "solved"
    elif solver == "ipopt":
        success = success and str(status) == "Solve_Succeeded"
    elif solver == "hpipm":
        success = success and str(status) in ("0", "SUCCESS")
    return str(status), success


def window_status(solver: str, stats: dict, x: np.ndarray, frozen_options) -> tuple[str, bool]:
    """:func:`solver_status`, and a failure whatever the solver says when the solution ``x`` is
    not finite or (hpipm) reaches a tenth of its stand-in for infinity (:data:`HPIPM_INF`)."""
    status, success = solver_status(solver, stats)
    if not np.all(np.isfinite(x)):
        success = False
        status = f"{status} (non-finite solution)"
    elif solver == "hpipm":
        inf = float(dict(frozen_options).get("inf", 1e8))
        if np.max(np.abs(x)) > 0.1 * inf:
            success = False
            status = f"{status} (a variable reached {np.max(np.abs(x)):.3g}, near hpipm's inf = {inf:g})"
    return status, success


def iteration_count(stats: dict) -> int:
    """The solver's iteration count, -1 where it does not say."""
    it = stats.get("iter_count", stats.get("iterations", -1))
    if isinstance(it, dict):
        it = it.get("iter_count", -1)
    return int(it) if it is not None else -1
