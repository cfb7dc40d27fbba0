"""Method II as moving-horizon estimation (MHE): time-varying axle loads from a stream.

Chapter section 3.4.2 (Eqs. 3.60-3.88) with the discrete model and time indexing of
:mod:`bwim.model.statespace`: ``X_{j+1} = F X_j + G_j P_j``, ``Z_hat_j = Q X_j + D_j P_j`` (moments
[N m], loads [N], the model's scaled state), ``P_j`` the loads of sample j, the bridge at rest at
the first sample.  DP+USC (:mod:`bwim.estimators.dp`) needs the whole record; the MHE answers as
the samples arrive, can bound the loads, and keeps up with the sampling rate.

**The window problem.**  Every ``step`` samples, over the last ``W`` samples ``s .. s+W-1``::

    min_{e, c, P_s..P_{s+W-1}}   ||e||^2 + c^T A_s c - 2 b_s^T c                  (arrival cost)
                               + sum_j ||Z_j - Q X_j - D_j P_j||^2                  (Eq. 3.76)
                               + rho ||P_j - m_j c||^2                              (USC, Eq. 3.74)
                               + mu ||r_j (P_j - P_{j-1})||^2                       (optional rate)
    s.t.  X_s = xhat_s + Psi_s c + L_s e,   X_{j+1} = F X_j + G_j P_j,
          lower <= P_j[i] <= upper for the axles on the span (optional bounds)

with ``rho = lambda k g^2`` (:meth:`~bwim.model.statespace.StateSpaceModel.load_penalty`: the same
dimensionless lambda as DP), ``m_j[i] = 1`` while axle i is on the span (its load is an unknown;
inactive loads have no effect on the moments and come out zero), ``r_j[i] = 1`` when axle i is on
the span at j and j-1.

*Static component (USC carried into the horizon).*  ``c`` (one number a axle, [N]) is a decision
variable: the window regularises the deviation of the loads from it, and ``c`` itself is not
regularised.  Minimised over ``c`` the penalty is ``rho ||(I - Pi) P||^2`` (Pi: each axle's time
average), the functional DP+USC's fixed point minimises (Figure 3.7), so the static part of the
loads is left to the data as in USC, and "the static component updated as the estimate grows" is
``c``'s estimate from every sample so far.  ``regularization="tikhonov"`` drops ``c``: plain
zeroth-order Tikhonov ``rho ||P_j||^2`` (Eq. 3.73).

*Exact arrival cost.*  For the linear model with quadratic cost, the cost of the samples before
the window, minimised over their loads with ``X_s`` given, is the information-form Kalman prior:
the loads act as process noise ``N(m_j c, I / rho)``, the moment misfit as unit measurement noise
(moments divided by g), and the information of the state propagates through F and the load weight
from window to window.  The bridge at rest makes that information *infinite* in every direction
the past loads have not excited (at the first sample in all of them), which no finite matrix
represents; the prior is therefore carried as the Kalman filter's square-root covariance ``L_s``
(``Sigma_s = L_s L_s^T``, :class:`ArrivalCost`, an array (QR) square-root filter that never forms
an inverse): ``X_s = xhat_s + L_s e`` with cost ``||e||^2`` is ``||X_s - xhat_s||^2_{Sigma^-1}``
where Sigma is invertible and pins ``X_s`` to ``xhat_s + range(Sigma)`` where it is not.  Because
the prior on the past loads depends on ``c``, the filter's mean is carried affinely in ``c``
(``xhat_s + Psi_s c``) and the past innovations leave the quadratic ``c^T A_s c - 2 b_s^T c``:
the prior is exact in ``(X_s, c)`` jointly, so without bounds and rate penalty the last window
equals the whole-record DP (or DP+USC) solution over its samples, and the load of sample j as
the window starting at j estimates it equals the whole-record solution of the record cut at
``j + W - 1`` (fixed-lag smoothing).  With bounds or a rate penalty the prior is the unconstrained
filter's (the usual MHE approximation).

**Outputs.**  Each window finalises the loads of the samples that leave the horizon before the
next window (its first ``step`` samples; the last window all of its samples), so the reported
load of sample j has seen at least ``W - step`` samples after it.  Loads are NaN while an axle is
off the span.  Axle weights (Eq. 3.87): with the static component, ``c`` of the last window --
the time average of every load as estimated from all the samples (at the optimum ``c`` is the
mean of the loads it regularises; with the exact prior and no bounds it equals DP+USC's weights to
round-off); the average of the emitted, lagged loads is ``details["emitted_load_means_N"]``.  Plain
Tikhonov has no ``c``: its weights are the average of the emitted loads.  Why not the emitted
loads for USC too: they are lagged estimates, early ones made before most of the crossing was
seen, and with bounds their average is biased upward (negative excursions clipped, none of the
positive ones); measured on a 5 kN front axle with 5 % noise, clipping moved that average from
-1 % to +27 % while ``c`` did not move.

**Solvers and structure.**  The window problem is built once per structure (states, axles,
sensors, W, pattern of F, regularisation, rate term, solver, formulation, options) as a
parametric CasADi problem, cached (:func:`window_qp`), and re-solved for each window: a CasADi
Function maps the parameters -- the window's moments, its G_j and D_j, the active and rate masks,
the prior (xhat, L, Psi, A, b), rho, mu, F and Q -- to the QP's data, which a CasADi ``conic``
(the QP layer under ``qpsol``) or an ``nlpsol`` built with it solves, warm-started from the
previous window's solution shifted in time.  Nothing is built inside the window loop.

* ``"condensed"``: the states and the prior's e eliminated in the CasADi graph, variables
  ``[c; P]`` (``a + a W``): the ``Q F^m G_l`` blocks of the moments' response, and the prior as
  the weight ``(I + O L (O L)^T)^-1`` on the window's residuals applied by Woodbury through an
  n x n solve (see :meth:`WindowQP._condensed`).  The default for every solver that takes it:
  on the 120-state reference model a condensed window is several times cheaper than a banded
  one (scripts/compare_solvers_mhe.py measures them), because the states outnumber the loads
  60 to 1 and the banded form's stage factorisations cost O(W n^3).  Most of what remains is
  CasADi's evaluation of the condensing (dense products); JIT-compiling it did not help (same
  loops).
* ``"banded"``: states as variables with the gap constraints ``F X_j + G_j P_j - X_{j+1}`` in the
  stage order hpipm needs (``[x0 u0 x1 u1 ...]``, the static component and the previous load as
  extra states, a terminal state without control), and for the other solvers the moment
  residuals as variables so that the Hessian is diagonal.  Pays off for small state counts and
  long windows, where the stage factorisations are cheap and the condensed blocks large: with
  10 modes (20 states) hpipm's banded window beats osqp's condensed one at W = 100, not at
  W = 50.

Supported solvers (:data:`SUPPORTED_SOLVERS`, each checked against a dense least-squares (BVLS
with bounds) solution of the same window to 1e-6 and against each other window after window in
tests/test_mhe.py): ``osqp`` (condensed; eps 1e-10 with polishing -- at its default tolerance
it is percent-level wrong), ``qpoases`` (condensed: a dense active-set method), ``hpipm``
(banded: its plugin needs the stage structure) and ``ipopt`` (both; ``hessian_constant``,
``jac_c_constant``: one iteration without bounds).  Their tuned options and why:
:func:`tuned_solver_options`.  A window whose solver does not report success raises
:class:`~bwim.estimate.SolveError`, naming the window, its samples and the solver's status.
"""
from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass, field, replace
import math
import os
import sys
import time

import numpy as np
import scipy.linalg

from bwim.cache import StructureCache
from bwim.estimate import Estimate, HorizonReport, SolveError, SolverReport
from bwim.model.statespace import Stages, loads_at_samples, uniform_record
from bwim.threads import single_threaded_blas
from bwim.estimators.dp import axle_means, select_lambda
from bwim.estimators.method_two import record_model
from bwim.estimators.options import freeze_options, merge_options
from bwim.estimators import settings as _settings
from bwim.estimators.settings import MHESettings, resolve

SUPPORTED_SOLVERS = _settings.MHE_SOLVERS
"""Solvers whose window solutions agree with a dense least-squares solve to 1e-6 (tested)."""

FORMULATIONS = _settings.MHE_FORMULATIONS
REGULARIZATIONS = _settings.MHE_REGULARIZATIONS

_SOLVER_FORMULATIONS = _settings.MHE_SOLVER_FORMULATIONS
"""Formulations each solver supports (verified to 1e-6).  Not listed: osqp on the banded form
(with active bounds it hit 100000 ADMM iterations without reaching eps 1e-10, and unbounded it
was only 5e-10-close), hpipm on the condensed form (its plugin needs the OCP stage structure),
qpoases on the banded form (a dense active-set method on thousands of variables)."""
DEFAULT_FORMULATION = _settings.MHE_DEFAULT_FORMULATION
"""Formulation used when none is given (measured fastest on the reference record, see module doc)."""

DEFAULT_SOLVER = _settings.MHE_DEFAULT_SOLVER
"""MHE solver when neither ``solver=`` nor ``identification.mhe_solver`` names one: the fastest
on the 120-state reference record at 200 Hz with the default window and step
(scripts/compare_solvers_mhe.py measures a window's QP data and solve): osqp, ahead of Ipopt and
qpOASES, all condensed, and of the banded hpipm and Ipopt.  With few states the banded form
gains (module doc): with 10 modes (20 states) the banded hpipm is the fastest at W = 100 and
osqp at W = 50."""

HPIPM_INF = 1e3
"""hpipm's stand-in for infinite bounds (internal units; see :func:`tuned_solver_options`)."""

DEFAULT_WINDOW_S = 0.5
"""Window length [s] when neither ``window=`` nor ``identification.window`` gives one (rounded
to samples, at least 10 and at most :data:`DEFAULT_WINDOW_MAX` samples).  With the exact arrival
cost the window only sets how many later samples an emitted load has seen (its lag); the weights
do not depend on it.  Measured at 10 m/s on ISO-B with 5 % noise (200 Hz), the rear axle's load
error (Eq. 3.86) was 21.8, 15.2, 10.8 and 9.5 % with W = 25, 50, 100, 200 samples against
DP+USC's 9.5 %."""

DEFAULT_WINDOW_MAX = 100
"""Cap of the default window [samples]: a window's cost grows faster than W (the condensed
window's response blocks ``Q F^m G_l`` grow as W^2)."""

DEFAULT_STEP_FRACTION = 5
"""Without ``step``, a window is solved every W / 5 samples (at least 1): at 200 Hz with the
default window, every 20 samples (0.1 s), so that an emitted load has seen at least 80 later
samples.  A record costs one window solve every ``step`` samples and one update of the prior a
sample, so a smaller step gives each emitted load more later samples at the price of more
window solves (scripts/compare_solvers_mhe.py measures both)."""


# ====================================================================== solver options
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
    if solver == "osqp":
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


@contextmanager
def _quiet_stdout():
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


# ====================================================================== the window problem
@dataclass(frozen=True)
class WindowStructure:
    """What the built CasADi problem depends on (the cache key): never data.

    Attributes
    ----------
    n_states, n_axles, n_sensors : model sizes (n, a, k).
    window : W, samples in the horizon.
    f_pattern : (rows, cols) of F's non-zeros (tuples); F's values are parameters.
    static : True with the static component c (USC), False for plain Tikhonov.
    rate : True with the rate penalty (previous load as an extra state).
    formulation : "condensed" or "banded".
    solver : CasADi plugin name.
    options : frozen solver options.
    """

    n_states: int
    n_axles: int
    n_sensors: int
    window: int
    f_pattern: tuple
    static: bool
    rate: bool
    formulation: str
    solver: str
    options: tuple


class _Layout:
    """Named blocks of one parameter vector (column-major, as CasADi reshapes)."""

    def __init__(self, entries):
        self.blocks = {}
        off = 0
        for name, shape in entries:
            size = shape[0] * shape[1]
            self.blocks[name] = (off, off + size, shape)
            off += size
        self.size = off

    def symbols(self, p):
        import casadi as ca

        out = {}
        for name, (lo, hi, shape) in self.blocks.items():
            out[name] = ca.reshape(p[lo:hi], shape[0], shape[1])
        return out

    def put(self, vec, name, value):
        lo, hi, shape = self.blocks[name]
        vec[lo:hi] = np.asarray(value, dtype=float).reshape(shape, order="F").ravel(order="F") \
            if np.ndim(value) else value


@dataclass
class WindowSolution:
    """One window's solution in internal units (loads / load scale, states / load scale)."""

    x: np.ndarray            # the solver's primal vector (for the warm start)
    lam_x: np.ndarray
    lam_g: np.ndarray | None
    e: np.ndarray            # (n,) whitened prior deviation
    c: np.ndarray            # (a,) static component (zeros for Tikhonov)
    loads: np.ndarray        # (W, a)
    status: str
    success: bool
    iterations: int
    solve_time: float


class WindowQP:
    """The window problem of the module docstring, built once as a parametric CasADi solver.

    Parameters (in the order of the parameter vector): F's non-zeros, Q (k, n), Z (k, W),
    G (n, W a) with column ``j a + i`` = G_j[:, i], D (k, W a), the active mask m (a, W),
    xhat (n), L (n, n), rho; with the static component Psi (n, a), A (a, a), b (a); with the rate
    penalty mu, the rate mask r (a, W) and the previous load (a).  All in internal units: moments
    / (g p), loads / p, states / p, with g the model's moment scale and p a load scale, so the
    variables are of order one.

    Use :func:`window_qp` (cached) rather than the constructor.
    """

    def __init__(self, structure: WindowStructure):
        import casadi as ca

        self.structure = st = structure
        n, a, k, W = st.n_states, st.n_axles, st.n_sensors, st.window
        self.n, self.a, self.k, self.W = n, a, k, W
        self.ac = a if st.static else 0
        self.ar = a if st.rate else 0
        rows, cols = st.f_pattern
        self.f_rows = np.asarray(rows, dtype=int)
        self.f_cols = np.asarray(cols, dtype=int)
        self.f_sparsity = ca.Sparsity.triplet(n, n, list(map(int, rows)), list(map(int, cols)))
        entries = [("F", (self.f_sparsity.nnz(), 1)), ("Q", (k, n)), ("z", (k, W)), ("G", (n, W * a)),
                   ("D", (k, W * a)), ("m", (a, W)), ("xhat", (n, 1)), ("L", (n, n)), ("rho", (1, 1))]
        if st.static:
            entries += [("Psi", (n, a)), ("A", (a, a)), ("b", (a, 1))]
        if st.rate:
            entries += [("mu", (1, 1)), ("r", (a, W)), ("p_prev", (a, 1))]
        self.layout = _Layout(entries)
        # map our (rows, cols) order -> CasADi's column-major nz order
        sp_rows = np.array(self.f_sparsity.get_triplet()[0])
        sp_cols = np.array(self.f_sparsity.get_triplet()[1])
        key = {(r, c): i for i, (r, c) in enumerate(zip(sp_rows.tolist(), sp_cols.tolist()))}
        self._f_order = np.array([key[(int(r), int(c))] for r, c in zip(rows, cols)])
        t0 = time.perf_counter()
        p = ca.MX.sym("p", self.layout.size)
        sym = self.layout.symbols(p)
        sym["F"] = ca.MX(self.f_sparsity, p[self.layout.blocks["F"][0]:self.layout.blocks["F"][1]])
        if st.formulation == "condensed":
            H, grad, A, b = self._condensed(sym)
        elif st.formulation == "banded":
            x, f, g = self._banded(sym)
            # the QP data of the (quadratic, linear) expressions by AD: cheap on this graph
            H, grad = ca.hessian(f, x)
            A = ca.jacobian(g, x)
            zero = ca.DM.zeros(x.sparsity())
            grad, b = ca.substitute([grad, g], [x], [zero])
            b = -b
        else:
            raise ValueError(f"formulation must be one of {FORMULATIONS}, got {st.formulation!r}")
        self.n_x = int(H.size1())
        self.n_g = int(A.size1())
        # QP data of a window: conic's 1/2 x^T H x + g^T x, A x = b
        outs = [H, grad, A, b]
        if st.formulation == "condensed":
            outs += self.e_parts
        self.data = ca.Function("mhe_window_data", [p], outs,
                                ["p"], ["h", "g", "a", "b", "e_map"][:len(outs)])
        opts = dict(_thaw(st.options))
        if st.solver == "hpipm":
            opts.update({"N": W + 1, "nx": [n + self.ac] + [self.ns] * (W + 1),
                         "nu": [0] + [a] * W + [0], "ng": [0] * (W + 2)})
        self.h_sparsity, self.a_sparsity = H.sparsity(), A.sparsity()
        if st.solver == "ipopt":
            # the same QP for Ipopt: H and A non-zeros as parameters (constant Hessian and
            # Jacobians, so one Newton step without bounds)
            nh, na = self.h_sparsity.nnz(), self.a_sparsity.nnz()
            xs = ca.MX.sym("x", self.n_x)
            q = ca.MX.sym("q", nh + self.n_x + na)
            Hm = ca.MX(self.h_sparsity, q[:nh])
            gm = q[nh:nh + self.n_x]
            fq = 0.5 * ca.bilin(Hm, xs, xs) + ca.dot(gm, xs)
            nlp = {"x": xs, "p": q, "f": fq}
            if self.n_g:
                Am = ca.MX(self.a_sparsity, q[nh + self.n_x:])
                nlp["g"] = ca.mtimes(Am, xs)
            self.solver = ca.nlpsol("mhe_window", "ipopt", nlp, opts)
        else:
            with _quiet_stdout() if st.solver == "qpoases" else _nullcontext():
                self.solver = ca.conic("mhe_window", st.solver,
                                       {"h": self.h_sparsity, "a": self.a_sparsity}, opts)
        self.build_time = time.perf_counter() - t0
        self._shift_cache = {}
        self.calls = 0
        self.data_time = 0.0

    # -------------------------------------------------------------- formulations
    def _input_columns(self, sym):
        """G_i (n, W) and D_i (k, W): axle i's columns of the window's G_j and D_j."""
        import casadi as ca

        a, W = self.a, self.W
        G = [sym["G"][:, ca.Slice(i, W * a, a)] for i in range(a)]   # G_i: (n, W)
        D = [sym["D"][:, ca.Slice(i, W * a, a)] for i in range(a)]   # D_i: (k, W)
        return G, D

    def _condensed(self, sym):
        """States and the prior's e eliminated: variables [c; P] (USC) or [P] (Tikhonov).

        ``Z_hat = O (xhat + Psi c + L e) + Phi P`` with ``O = [Q; Q F; ...; Q F^(W-1)]`` and
        ``Phi`` block lower triangular (``Q F^(j-l-1) G_l`` below the diagonal, ``D_j`` on it).
        Minimising ``||e||^2 + ||r - O L e||^2`` over e leaves ``r^T S^-1 r`` with
        ``S = I + (O L)(O L)^T``; by Woodbury ``S^-1 = I - O L K^-1 (O L)^T`` with the n x n
        ``K = I + (O L)^T (O L)`` (>= I, so no inverse of the covariance and a well-posed solve),
        which keeps the cost linear in W k where S would be cubic.
        ``e = K^-1 (O L)^T (r0 - J v)``.
        """
        import casadi as ca

        n, a, k, W, ac = self.n, self.a, self.k, self.W, self.ac
        nv = ac + a * W
        self.layout_x = {"c": (0, ac), "P": (ac, nv)}
        F, Q, z, L, xhat, m, rho = (sym[q] for q in ("F", "Q", "z", "L", "xhat", "m", "rho"))
        # observability rows O_m = Q F^m, m = 0..W-1
        rows = [Q]
        for _ in range(W - 1):
            rows.append(ca.mtimes(rows[-1], F))
        O = ca.vertcat(*rows)                                        # (W k, n)
        M = ca.mtimes(O, sym["G"])                                   # (W k, W a): Q F^m G_l
        # Phi: block (j, l) = M block (j - l - 1, l) for j > l, D_j for j = l, 0 above
        nM = W * k * W * a
        l, i, j, r = np.meshgrid(np.arange(W), np.arange(a), np.arange(W), np.arange(k), indexing="ij")
        keep = j >= l
        l, i, j, r = l[keep], i[keep], j[keep], r[keep]
        col = l * a + i
        rr, cc = j * k + r, col
        src = np.where(j == l, nM + r + k * col, (j - l - 1) * k + r + W * k * col)
        sp = ca.Sparsity.triplet(W * k, W * a, rr.tolist(), cc.tolist())
        order = np.lexsort((rr, cc))                                 # triplets -> column-major nz
        V = ca.vertcat(ca.vec(M), ca.vec(sym["D"]))
        Phi = ca.MX(sp, V[src[order].tolist()])
        J = ca.horzcat(ca.mtimes(O, sym["Psi"]), Phi) if ac else Phi  # (W k, nv)
        r0 = ca.vec(z) - ca.mtimes(O, xhat)
        OL = ca.mtimes(O, L)                                         # (W k, n)
        K = ca.MX.eye(n) + ca.mtimes(OL.T, OL)
        B = ca.mtimes(OL.T, ca.horzcat(J, r0))                       # (n, nv + 1)
        # K is SPD and >= I, so well conditioned: LAPACK's QR, the fastest of CasADi's dense
        # linear solvers on such sizes (its LU and LDL were slower)
        KB = ca.solve(K, ca.densify(B), "lapackqr")
        H = ca.mtimes(J.T, J) - ca.mtimes(B[:, :nv].T, KB[:, :nv])
        grad = -(ca.mtimes(J.T, r0) - ca.mtimes(B[:, :nv].T, KB[:, nv]))
        self.e_parts = [KB]                                          # e = KB[:, nv] - KB[:, :nv] v
        # rho ||P - m c||^2 (rows j a + i)
        if ac:
            rr = np.concatenate([np.tile(np.arange(W) * a, a) + np.repeat(np.arange(a), W), np.arange(a * W)])
            cc = np.concatenate([np.repeat(np.arange(a), W), ac + np.arange(a * W)])
        else:
            rr, cc = np.arange(a * W), np.arange(a * W)
        spR = ca.Sparsity.triplet(a * W, nv, rr.tolist(), cc.tolist())
        order = np.lexsort((rr, cc))
        nzR = ca.vertcat(-ca.vec(m.T), ca.DM.ones(a * W)) if ac else ca.DM.ones(a * W)
        Rg = ca.MX(spR, nzR[order.tolist()])
        H = H + rho * ca.mtimes(Rg.T, Rg)
        if ac:
            H = H + ca.diagcat(sym["A"], ca.MX(a * W, a * W))
            grad = grad - ca.vertcat(sym["b"], ca.MX(a * W, 1))
        if self.ar:
            T, t0 = self._rate_matrix(sym, nv, ac)
            H = H + sym["mu"] * ca.mtimes(T.T, T)
            grad = grad - sym["mu"] * ca.mtimes(T.T, t0)
        H = ca.densify(H + H.T)          # conic's 1/2 x^T H x: H_c = 2 H (symmetrised)
        grad = 2 * grad
        self.ns = None
        return H, grad, ca.MX(0, nv), ca.MX(0, 1)

    def _rate_matrix(self, sym, nv, p_off):
        """T with (T v - t0)_{j a + i} = r_j[i] (P_j[i] - P_{j-1}[i]), P_{-1} = previous load."""
        import casadi as ca

        a, W = self.a, self.W
        rr, cc, src, sign = [], [], [], []
        for j in range(W):
            for i in range(a):
                rr.append(j * a + i); cc.append(p_off + j * a + i); src.append(i + a * j); sign.append(1.0)
                if j > 0:
                    rr.append(j * a + i); cc.append(p_off + (j - 1) * a + i); src.append(i + a * j); sign.append(-1.0)
        sp = ca.Sparsity.triplet(a * W, nv, rr, cc)
        order = np.lexsort((np.array(rr), np.array(cc)))
        rv = ca.vec(sym["r"])
        nz = rv[np.array(src)[order].tolist()] * ca.DM(np.array(sign)[order])
        T = ca.MX(sp, nz)
        t0 = ca.vertcat(sym["r"][:, 0] * sym["p_prev"], ca.MX(a * (W - 1), 1))
        return T, t0

    def _banded(self, sym):
        import casadi as ca

        n, a, k, W, ac, ar = self.n, self.a, self.k, self.W, self.ac, self.ar
        ns = n + ac + ar
        self.ns = ns
        residuals = self.structure.solver != "hpipm"
        nv = n + ac + (ns + a) * W + ns + (k * W if residuals else 0)
        x = ca.MX.sym("x", nv)
        off = n + ac
        self.layout_x = {"e": (0, n), "c": (n, n + ac), "stages": (off, off + (ns + a) * W),
                         "terminal": (off + (ns + a) * W, off + (ns + a) * W + ns)}
        e, c0 = x[:n], x[n:n + ac]
        blk = ca.reshape(x[off:off + (ns + a) * W], ns + a, W)
        term = x[off + (ns + a) * W: off + (ns + a) * W + ns]
        X, C, PP, P = blk[:n, :], blk[n:n + ac, :], blk[n + ac:ns, :], blk[ns:, :]
        G, D = self._input_columns(sym)
        F, Q, z, L, xhat, m, rho = (sym[q] for q in ("F", "Q", "z", "L", "xhat", "m", "rho"))
        Gp = G[0] * ca.repmat(P[0, :], n, 1)
        Dp = D[0] * ca.repmat(P[0, :], k, 1)
        for i in range(1, a):
            Gp = Gp + G[i] * ca.repmat(P[i, :], n, 1)
            Dp = Dp + D[i] * ca.repmat(P[i, :], k, 1)
        first = ca.mtimes(L, e) + xhat
        if ac:
            first = first + ca.mtimes(sym["Psi"], c0)
        g0 = [first - X[:, 0]]
        if ac:
            g0.append(c0 - C[:, 0])
        if ar:
            g0.append(sym["p_prev"] - PP[:, 0])
        Xn = ca.horzcat(X[:, 1:], term[:n])
        gk = [ca.mtimes(F, X) + Gp - Xn]
        if ac:
            gk.append(C - ca.horzcat(C[:, 1:], term[n:n + ac]))
        if ar:
            gk.append(P - ca.horzcat(PP[:, 1:], term[n + ac:ns]))
        g = [ca.vertcat(*g0), ca.vec(ca.vertcat(*gk))]
        res = z - ca.mtimes(Q, X) - Dp
        if residuals:
            R = ca.reshape(x[nv - k * W:], k, W)
            self.layout_x["residuals"] = (nv - k * W, nv)
            g.append(ca.vec(R - res))
            misfit = ca.sumsqr(R)
        else:
            misfit = ca.sumsqr(res)
        f = misfit + ca.sumsqr(e) + rho * ca.sumsqr(P - m * C if ac else P)
        if ac:
            f = f + ca.bilin(sym["A"], c0, c0) - 2 * ca.dot(sym["b"], c0)
        if ar:
            f = f + sym["mu"] * ca.sumsqr(sym["r"] * (P - PP))
        return x, f, ca.vertcat(*g)

    # -------------------------------------------------------------- data in, solution out
    def pack(self, F_values, Q, z, G, D, active, xhat, L, rho, Psi=None, A=None, b=None,
             mu=None, rate_mask=None, p_prev=None, out=None) -> np.ndarray:
        """The parameter vector for one window (internal units; shapes as the class doc, with
        z (W, k), G (W, n, a), D (W, k, a), active (W, a) as :class:`~bwim.model.statespace.Stages`)."""
        lay = self.layout
        vec = np.empty(lay.size) if out is None else out
        lo, hi, _ = lay.blocks["F"]
        fv = np.empty(hi - lo)
        fv[self._f_order] = F_values
        vec[lo:hi] = fv
        lay.put(vec, "Q", Q)
        lay.put(vec, "z", np.asarray(z).T)
        lay.put(vec, "G", np.asarray(G).transpose(1, 0, 2).reshape(self.n, -1))
        lay.put(vec, "D", np.asarray(D).transpose(1, 0, 2).reshape(self.k, -1))
        lay.put(vec, "m", np.asarray(active, dtype=float).T)
        lay.put(vec, "xhat", np.asarray(xhat).reshape(-1, 1))
        lay.put(vec, "L", L)
        lay.put(vec, "rho", np.array([[rho]]))
        if self.ac:
            lay.put(vec, "Psi", Psi)
            lay.put(vec, "A", A)
            lay.put(vec, "b", np.asarray(b).reshape(-1, 1))
        if self.ar:
            lay.put(vec, "mu", np.array([[mu]]))
            lay.put(vec, "r", np.asarray(rate_mask, dtype=float).T)
            lay.put(vec, "p_prev", np.asarray(p_prev).reshape(-1, 1))
        return vec

    def bounds(self, active, lower, upper):
        """lbx, ubx: ``lower <= P <= upper`` for active loads, free otherwise (inactive loads
        are zero at the optimum; bounding them at 0 would make the bound degenerate)."""
        lbx = np.full(self.n_x, -np.inf)
        ubx = np.full(self.n_x, np.inf)
        idx = self.load_indices()
        act = np.asarray(active, dtype=bool)
        lo = np.where(act, lower, -np.inf)
        hi = np.where(act, upper, np.inf)
        lbx[idx.ravel()] = lo.ravel()
        ubx[idx.ravel()] = hi.ravel()
        return lbx, ubx

    def load_indices(self) -> np.ndarray:
        """(W, a) positions of P_j[i] in the primal vector."""
        if getattr(self, "_load_idx", None) is None:
            W, a = self.W, self.a
            if self.structure.formulation == "condensed":
                lo = self.layout_x["P"][0]
                self._load_idx = lo + np.arange(W * a).reshape(W, a)
            else:
                lo = self.layout_x["stages"][0]
                self._load_idx = lo + (self.ns + a) * np.arange(W)[:, None] + self.ns + np.arange(a)[None, :]
        return self._load_idx

    def solve(self, p, lbx, ubx, x0=None, lam_x0=None, lam_g0=None) -> WindowSolution:
        """Solve one window; the status is the solver's own (success is checked by the caller)."""
        t0 = time.perf_counter()
        out = self.data(p)
        H, g, A, b = out[:4]
        if self.structure.solver == "ipopt":
            args = {"p": np.concatenate([np.asarray(H.nonzeros()), np.asarray(g).ravel(),
                                         np.asarray(A.nonzeros())]),
                    "lbx": lbx, "ubx": ubx}
            if self.n_g:
                args["lbg"] = b
                args["ubg"] = b
            if lam_g0 is not None and self.n_g:
                args["lam_g0"] = lam_g0
        else:
            args = {"h": H, "g": g, "a": A, "lba": b, "uba": b, "lbx": lbx, "ubx": ubx}
            if lam_g0 is not None and self.n_g:
                args["lam_a0"] = lam_g0
        if x0 is not None:
            args["x0"] = x0
        if lam_x0 is not None:
            args["lam_x0"] = lam_x0
        t1 = time.perf_counter()
        if self.structure.solver == "osqp" or (self.structure.solver == "qpoases" and self.calls == 0):
            with _quiet_stdout():      # osqp prints "Polishing not needed" whatever verbose says
                res = self.solver(**args)
        else:
            res = self.solver(**args)
        dt = time.perf_counter() - t0
        self.data_time += t1 - t0
        self.calls += 1
        stats = self.solver.stats()
        status, success = _status(self.structure.solver, stats)
        it = stats.get("iter_count", stats.get("iterations", -1))
        if isinstance(it, dict):
            it = it.get("iter_count", -1)
        xv = np.asarray(res["x"]).ravel()
        n, ac = self.n, self.ac
        if self.structure.formulation == "condensed":
            KB = np.asarray(out[4])
            e = KB[:, -1] - KB[:, :-1] @ xv
            c = xv[:ac] if ac else np.zeros(self.a)
        else:
            e = xv[:n]
            c = xv[n:n + ac] if ac else np.zeros(self.a)
        loads = xv[self.load_indices()]
        lam_x = np.asarray(res["lam_x"]).ravel()
        lam_g = None
        if self.n_g:
            lam_g = np.asarray(res["lam_g"] if "lam_g" in res else res["lam_a"]).ravel()
        if not np.all(np.isfinite(xv)):
            success = False
            status = f"{status} (non-finite solution)"
        elif self.structure.solver == "hpipm":
            inf = float(dict(self.structure.options).get("inf", 1e8))
            if np.max(np.abs(xv)) > 0.1 * inf:
                success = False
                status = f"{status} (a variable reached {np.max(np.abs(xv)):.3g}, near hpipm's inf = {inf:g})"
        return WindowSolution(x=xv, lam_x=lam_x, lam_g=lam_g, e=e, c=np.asarray(c),
                              loads=loads, status=status, success=success,
                              iterations=int(it) if it is not None else -1, solve_time=dt)

    def shift_map(self, delta: int):
        """Index maps (primal, constraints) moving stage j + delta of a solution to stage j."""
        got = self._shift_cache.get(delta)
        if got is not None:
            return got
        W, a = self.W, self.a
        xmap = np.arange(self.n_x)
        gmap = np.arange(self.n_g) if self.n_g else None
        if self.structure.formulation == "condensed":
            lo = self.layout_x["P"][0]
            src = np.minimum(np.arange(W) + delta, W - 1)
            xmap[lo:] = (lo + (src[:, None] * a + np.arange(a)[None, :])).ravel()
        else:
            lo, hi = self.layout_x["stages"]
            width = self.ns + a
            src = np.minimum(np.arange(W) + delta, W - 1)
            xmap[lo:hi] = (lo + src[:, None] * width + np.arange(width)[None, :]).ravel()
            if "residuals" in self.layout_x:
                rlo, rhi = self.layout_x["residuals"]
                k = self.k
                xmap[rlo:rhi] = (rlo + src[:, None] * k + np.arange(k)[None, :]).ravel()
            g0 = self.n + self.ac + self.ar  # rows of the prior gap
            ns = self.ns
            # gap rows: g0 then W blocks of ns (stage j -> j+1), then residual rows (k per stage)
            gsrc = np.minimum(np.arange(W) + delta, W - 1)
            gmap[g0:g0 + W * ns] = (g0 + gsrc[:, None] * ns + np.arange(ns)[None, :]).ravel()
            if "residuals" in self.layout_x:
                base = g0 + W * ns
                gmap[base:] = (base + gsrc[:, None] * self.k + np.arange(self.k)[None, :]).ravel()
        got = (xmap, gmap)
        self._shift_cache[delta] = got
        return got


@contextmanager
def _nullcontext():
    yield


def _thaw(frozen):
    out = {}
    for k, v in frozen:
        if isinstance(v, tuple) and v and all(isinstance(t, tuple) and len(t) == 2 and isinstance(t[0], str) for t in v):
            out[k] = _thaw(v)
        else:
            out[k] = list(v) if isinstance(v, tuple) else v
    return out


def _status(solver: str, stats: dict) -> tuple[str, bool]:
    status = stats.get("return_status", stats.get("unified_return_status", "unknown"))
    success = bool(stats.get("success", False))
    if solver == "osqp":
        success = success and str(status) == "solved"
    elif solver == "ipopt":
        success = success and str(status) == "Solve_Succeeded"
    elif solver == "hpipm":
        success = success and str(status) in ("0", "SUCCESS")
    return str(status), success


QP_CACHE = StructureCache("mhe_window_qp", maxsize=16)
"""Window problems by :class:`WindowStructure`: a study over windows, modes and solvers of a few
bridges stays within 16; a banded window QP holds a large sparse KKT pattern."""


def window_qp(structure: WindowStructure) -> tuple[WindowQP, bool]:
    """The built :class:`WindowQP` for ``structure`` and whether it came from the cache."""
    return QP_CACHE.lookup(structure, lambda: WindowQP(structure))


# ====================================================================== the arrival cost
class ArrivalCost:
    """Exact prior of the window's first state (and static component): a square-root Kalman filter.

    The loads are process noise ``N(m_j c, I / rho)`` (``m_j`` the active mask; without the
    static component ``N(0, I / rho)``), the moment misfit unit measurement noise, in internal
    units.  For each sample leaving the horizon, :meth:`step` conditions ``[X_j; P_j]`` on
    ``Z_j`` and propagates through ``[F, G_j]`` with the array algorithm::

        [[I_k, H C^1/2], [0, M C^1/2]]  =  [[S^1/2, 0], [Kbar, L']] U   (U orthogonal, by QR)

    ``H = [Q, D_j]``, ``M = [F, G_j]``, ``C^1/2 = blkdiag(L, I / sqrt(rho))`` over the active
    axles.  The mean is kept affine in c (``xhat + Psi c``) and the normalised innovation
    ``S^-1/2 (Z_j - H m(c)) = nu0 - N c`` adds ``N^T N`` to A and ``N^T nu0`` to b.

    Attributes
    ----------
    xhat : (n,) state mean for c = 0.  Psi : (n, a).  L : (n, n) square-root covariance.
    A : (a, a), b : (a,) the past's quadratic in c.  seen : (a,) bool, axle on the span so far.
    """

    def __init__(self, F, Q, rho_internal: float, n_axles: int, static: bool, F_blocks=None):
        self.F = np.asarray(F, dtype=float)
        self.F_blocks = None if F_blocks is None else tuple(np.asarray(v, dtype=float)[:, None]
                                                            for v in F_blocks)
        self.Q = np.asarray(Q, dtype=float)
        n = self.F.shape[0]
        self.sigma = 1.0 / math.sqrt(rho_internal)
        self.static = bool(static)
        self.xhat = np.zeros(n)
        self.L = np.zeros((n, n))
        a = n_axles
        self.Psi = np.zeros((n, a))
        self.A = np.zeros((a, a))
        self.b = np.zeros(a)
        self.seen = np.zeros(a, dtype=bool)
        self.steps = 0

    def _f(self, X):
        """F X for X (n, m), in O(n m) with the modal model's four diagonal blocks."""
        if self.F_blocks is None:
            return self.F @ X
        a, b, c, d = self.F_blocks
        m = a.shape[0]
        return np.vstack([a * X[:m] + b * X[m:], c * X[:m] + d * X[m:]])

    def step(self, z, G, D, active):
        """Condition on sample j (z (k,), G (n, a), D (k, a), active (a,)) and move to j + 1."""
        F, Q, L = self.F, self.Q, self.L
        n, k = F.shape[0], Q.shape[0]
        act = np.flatnonzero(active)
        na = act.size
        pre = np.zeros((k + n, k + n + na))
        pre[:k, :k] = np.eye(k)
        pre[:k, k:k + n] = Q @ L
        pre[k:, k:k + n] = self._f(L)
        if na:
            pre[:k, k + n:] = D[:, act] * self.sigma
            pre[k:, k + n:] = G[:, act] * self.sigma
        r = np.linalg.qr(pre.T, mode="r")
        post = r.T                                          # lower triangular (k + n, k + n)
        s_half = post[:k, :k]
        kbar = post[k:, :k]
        self.L = post[k:, k:].copy()
        nu0 = np.asarray(z, dtype=float) - Q @ self.xhat
        nu0 = scipy.linalg.solve_triangular(s_half, nu0, lower=True, check_finite=False)
        self.xhat = self._f(self.xhat[:, None])[:, 0] + kbar @ nu0
        if self.static:
            hc = Q @ self.Psi + D * active[None, :]             # d innovation / d c (with minus)
            Nc = scipy.linalg.solve_triangular(s_half, hc, lower=True, check_finite=False)
            self.A += Nc.T @ Nc
            self.b += Nc.T @ nu0
            self.Psi = self._f(self.Psi) + G * active[None, :] - kbar @ Nc
        self.seen |= np.asarray(active, dtype=bool)
        self.steps += 1


# ====================================================================== the estimator
@dataclass
class MHEResult:
    """What :meth:`MovingHorizonEstimator.run` returns (loads in N, moments in N m)."""

    loads: np.ndarray                 # (N, a), NaN for inactive axles
    fitted: np.ndarray                # (N, k)
    static_component: np.ndarray      # (a,) c of the last window [N]
    window_starts: np.ndarray
    statuses: list
    iterations: list
    solve_times: np.ndarray           # per window: the CasADi call [s]
    window_times: np.ndarray          # per window: prior update + data + solve [s]
    build_time: float
    cache_hit: bool
    structure: WindowStructure
    window_qp: "WindowQP"             # the window problem solved, built once per structure
    last_window_loads: np.ndarray     # (W, a) [N], the last window's whole solution
    info: dict = field(default_factory=dict)


class MovingHorizonEstimator:
    """Moving-horizon Method II on one record's :class:`~bwim.model.statespace.Stages`.

    Parameters
    ----------
    stages : Stages
        The discrete model over the record (time-varying G_j, D_j, active mask).
    rho : float
        Weight of ``||P_j - m_j c||^2`` [m^2] (:meth:`StateSpaceModel.load_penalty`).
    moment_scale : float
        g [m] (:attr:`StateSpaceModel.moment_scale`).
    window : int
        W, samples in the horizon (2 <= W <= N).
    step : int
        Samples between window solves (1 <= step <= W).
    regularization : "usc" or "tikhonov"
        Static component as a decision variable (default) or plain zeroth-order Tikhonov.
    arrival : bool
        Exact arrival cost (default).  False drops it: each window starts from the previous
        window's estimate of its first state, held fixed, and the static component forgets the
        samples before the window.
    lower, upper : float
        Bounds on the loads of the axles on the span [N] (default -inf, inf).
    rate_penalty : float
        mu' >= 0: weight of ``||P_j - P_{j-1}||^2`` relative to rho (``mu = rate_penalty rho``).
    solver : str
        One of :data:`SUPPORTED_SOLVERS` (others CasADi has may be tried, unsupported).
    formulation : "condensed" or "banded" (default per solver, :data:`DEFAULT_FORMULATION`).
    solver_overrides : dict
        Merged into :func:`tuned_solver_options`.
    load_scale : float
        p [N]: loads are divided by it inside the solver (default from the moments' size).
    """

    def __init__(self, stages: Stages, rho: float, moment_scale: float, window: int, step: int = 1,
                 regularization: str = "usc", arrival: bool = True, lower: float = -np.inf,
                 upper: float = np.inf, rate_penalty: float = 0.0, solver: str = DEFAULT_SOLVER,
                 formulation: str | None = None, solver_overrides: dict | None = None,
                 load_scale: float | None = None):
        N = stages.n_stages
        self.stages = stages
        self.window = _check_window(window, N)
        self.step = _check_step(step, self.window)
        if regularization not in REGULARIZATIONS:
            raise ValueError(f"identification.mhe_regularization must be one of {REGULARIZATIONS}, "
                             f"got {regularization!r}")
        self.static = regularization == "usc"
        if not (isinstance(rho, (int, float, np.floating)) and math.isfinite(rho) and rho > 0):
            raise ValueError(f"rho (the load penalty) must be a positive number, got {rho!r}")
        self.rho = float(rho)
        self.g = float(moment_scale)
        self.arrival = bool(arrival)
        self.lower, self.upper = _check_bounds(lower, upper)
        rp = float(rate_penalty)
        if not (math.isfinite(rp) and rp >= 0):
            raise ValueError(f"identification.rate_penalty must be a non-negative number, got {rate_penalty!r}")
        self.rate_penalty = rp
        self.solver = _check_solver(solver)
        self.formulation = _check_formulation(self.solver, formulation)
        self.options = tuned_solver_options(self.solver, solver_overrides)
        self.load_scale = load_scale
        F = stages.F
        rows, cols = np.nonzero(F)
        self.structure = WindowStructure(
            n_states=stages.n_states, n_axles=stages.n_axles, n_sensors=stages.n_outputs,
            window=self.window, f_pattern=(tuple(rows.tolist()), tuple(cols.tolist())),
            static=self.static, rate=rp > 0, formulation=self.formulation, solver=self.solver,
            options=freeze_options(self.options))
        self._f_values = F[rows, cols]

    def window_starts(self) -> np.ndarray:
        """First samples of the windows: 0, step, 2 step, ..., and N - W last."""
        N, W, s = self.stages.n_stages, self.window, self.step
        starts = list(range(0, N - W + 1, s))
        if starts[-1] != N - W:
            starts.append(N - W)
        return np.array(starts)

    def run(self, moments) -> MHEResult:
        """Estimate the loads of the record's moments (N, k) [N m] window by window.

        Raises
        ------
        SolveError
            A window's solver did not report success (window index, start time and status in
            the message).
        """
        st = self.stages
        z = np.asarray(moments, dtype=float)
        N, a, k, n = st.n_stages, st.n_axles, st.n_outputs, st.n_states
        if z.shape != (N, k):
            raise ValueError(f"moments must have shape {(N, k)}, got {z.shape}")
        if not np.all(np.isfinite(z)):
            raise ValueError("moments must be finite")
        qp, hit = window_qp(self.structure)
        W = self.window
        g = self.g
        ps = self.load_scale
        if ps is None:
            ps = max(float(np.max(np.abs(z))) / g, 1e-300)
        scale = g * ps
        zi = z / scale
        Qi = st.Q / g
        Di = st.D / g
        rho_i = self.rho / g**2
        mu_i = self.rate_penalty * rho_i
        lower = self.lower / ps
        upper = self.upper / ps
        prior = ArrivalCost(st.F, Qi, rho_i, a, self.static, F_blocks=getattr(st, "F_blocks", None))
        starts = self.window_starts()
        loads = np.full((N, a), np.nan)
        fitted = np.full((N, k), np.nan)
        final_int = np.zeros((N, a))
        statuses, iters = [], []
        solve_times = np.zeros(starts.size)
        window_times = np.zeros(starts.size)
        p = np.empty(qp.layout.size)
        active = st.active
        rate_mask = np.zeros((N, a), dtype=bool)
        rate_mask[1:] = active[1:] & active[:-1]
        zero_L = np.zeros((n, n))
        x_next = np.zeros(n)
        warm = None
        last_c = np.zeros(a)
        last_loads = None
        with single_threaded_blas():
            for w, s in enumerate(starts):
                t0 = time.perf_counter()
                nxt = starts[w + 1] if w + 1 < starts.size else N
                sl = slice(s, s + W)
                act_w = active[sl]
                if self.arrival:
                    xhat, L = prior.xhat, prior.L
                    A_eff, b_eff, Psi = prior.A, prior.b, prior.Psi
                else:
                    # no arrival cost: the first state is the previous window's estimate, held
                    # fixed (L = 0), and the static component has no memory of the past
                    xhat, L = x_next, zero_L
                    A_eff, b_eff, Psi = np.zeros((a, a)), np.zeros(a), np.zeros((n, a))
                kw = {}
                if self.static:
                    A_eff = A_eff.copy()
                    # an axle the data have not seen has an undetermined c: pin it (c = 0, it
                    # touches nothing else).  Seen = before the window or on the span at a sample
                    # before the window's last: the last sample's load reaches no moment of the
                    # window but through D_j, zero away from the sensors' elements, and an axle on
                    # the span there only made the window's Hessian exactly singular (qpOASES:
                    # "unboundedness", osqp: "dual infeasible").
                    seen = (prior.seen if self.arrival else np.zeros(a, bool)) | act_w[:-1].any(axis=0)
                    A_eff[np.diag_indices(a)] += np.where(seen, 0.0, 1.0)
                    kw.update(Psi=Psi, A=A_eff, b=b_eff)
                if self.rate_penalty > 0:
                    p_prev = final_int[s - 1] if s > 0 else np.zeros(a)
                    rm = rate_mask[sl].copy()
                    if s == 0:
                        rm[0] = False
                    kw.update(mu=mu_i, rate_mask=rm, p_prev=p_prev)
                qp.pack(self._f_values, Qi, zi[sl], st.G[sl], Di[sl], act_w, xhat, L, rho_i,
                        out=p, **kw)
                lbx, ubx = qp.bounds(act_w, lower, upper)
                x0 = lam_x0 = lam_g0 = None
                if warm is not None:
                    xmap, gmap = qp.shift_map(int(s - warm[0]))
                    x0 = warm[1].x[xmap]
                    if self.formulation == "banded":
                        x0[:n] = 0.0                       # e: whitened, zero is its prior mean
                    lam_x0 = warm[1].lam_x[xmap]
                    if gmap is not None and warm[1].lam_g is not None:
                        lam_g0 = warm[1].lam_g[gmap]
                sol = qp.solve(p, lbx, ubx, x0=x0, lam_x0=lam_x0, lam_g0=lam_g0)
                solve_times[w] = sol.solve_time
                statuses.append(sol.status)
                iters.append(sol.iterations)
                if not sol.success:
                    raise SolveError(f"MHE window {w} (samples {s}..{s + W - 1}, solver "
                                     f"{self.solver}, {self.formulation})", sol.status)
                warm = (s, sol)
                # the first state and the finalised samples' states, loads and moments
                X = xhat + L @ sol.e
                if self.static:
                    X = X + Psi @ sol.c
                P_w = np.where(act_w, sol.loads, 0.0)
                last = nxt if w + 1 < starts.size else s + W
                for j in range(s, last):
                    q = j - s
                    final_int[j] = P_w[q]
                    fitted[j] = (Qi @ X + Di[j] @ P_w[q]) * scale
                    X = st.F @ X + st.G[j] @ P_w[q]
                x_next = X
                last_c = sol.c
                last_loads = P_w
                # move the prior to the next window's first sample
                if self.arrival and w + 1 < starts.size:
                    for j in range(s, nxt):
                        prior.step(zi[j], st.G[j], Di[j], active[j])
                window_times[w] = time.perf_counter() - t0
        loads = np.where(active, final_int * ps, np.nan)
        last_window = np.where(active[N - W:], last_loads * ps, np.nan)
        return MHEResult(loads=loads, fitted=fitted, static_component=np.asarray(last_c) * ps,
                         window_starts=starts, statuses=statuses, iterations=iters,
                         solve_times=solve_times, window_times=window_times,
                         build_time=qp.build_time, cache_hit=hit, structure=self.structure, window_qp=qp,
                         last_window_loads=last_window, info={"load_scale_N": ps})


# ====================================================================== checks
def _check_window(window, N: int) -> int:
    if isinstance(window, bool) or not isinstance(window, (int, np.integer)) and not (
            isinstance(window, float) and window.is_integer()):
        raise ValueError(f"identification.window must be an integer number of samples, got {window!r}")
    W = int(window)
    if W < 2:
        raise ValueError(f"identification.window must be at least 2 samples, got {W}")
    if W > N:
        raise ValueError(f"identification.window = {W} samples is longer than the record ({N} samples)")
    return W


def _check_step(step, W: int) -> int:
    if isinstance(step, bool) or not isinstance(step, (int, np.integer)) and not (
            isinstance(step, float) and step.is_integer()):
        raise ValueError(f"identification.mhe_step must be an integer number of samples, got {step!r}")
    s = int(step)
    if not 1 <= s <= W:
        raise ValueError(f"identification.mhe_step must be between 1 and the window ({W}) samples, got {s}")
    return s


def _check_bounds(lower, upper):
    try:
        lo = -np.inf if lower is None else float(lower)
        hi = np.inf if upper is None else float(upper)
    except (TypeError, ValueError):
        raise ValueError(f"identification.load_bounds must be numbers [N], got {lower!r}, {upper!r}") from None
    if math.isnan(lo) or math.isnan(hi) or lo >= hi or lo == np.inf or hi == -np.inf:
        raise ValueError(f"identification.load_bounds must satisfy lower < upper [N], got {lower!r}, {upper!r}")
    return lo, hi


def _check_solver(solver) -> str:
    if not isinstance(solver, str):
        raise ValueError(f"identification.mhe_solver must be a string, got {solver!r}")
    name = solver.strip().lower()
    if name not in SUPPORTED_SOLVERS:
        raise ValueError(f"identification.mhe_solver: unknown MHE solver {solver!r}; use one of "
                         f"{', '.join(SUPPORTED_SOLVERS)}")
    import casadi as ca

    available = ca.has_nlpsol(name) if name == "ipopt" else ca.has_conic(name)
    if not available:
        raise ValueError(f"identification.mhe_solver: {name!r} is not available in this CasADi build")
    return name


def _check_formulation(solver: str, formulation) -> str:
    if formulation is None:
        return DEFAULT_FORMULATION[solver]
    if formulation not in FORMULATIONS:
        raise ValueError(f"identification.mhe_formulation must be one of {FORMULATIONS}, got {formulation!r}")
    if formulation not in _SOLVER_FORMULATIONS[solver]:
        raise ValueError(f"identification.mhe_formulation = {formulation!r} does not suit {solver} "
                         f"(use {', '.join(_SOLVER_FORMULATIONS[solver])})")
    return formulation


def _samples(name: str, value, h: float, minimum: int) -> int:
    """A number of samples from an int, or from seconds given as a string like "0.25 s"."""
    if isinstance(value, str):
        v = value.strip().lower()
        if v.endswith("s"):
            try:
                sec = float(v[:-1])
            except ValueError:
                raise ValueError(f"identification.{name} must be samples or seconds like '0.25 s', "
                                 f"got {value!r}") from None
            if not (math.isfinite(sec) and sec > 0):
                raise ValueError(f"identification.{name} must be positive, got {value!r}")
            return max(minimum, int(round(sec / h)))
        raise ValueError(f"identification.{name} must be samples or seconds like '0.25 s', got {value!r}")
    return value


# ====================================================================== public entry point
def identify_mhe(problem, record, settings: MHESettings | None = None, **options) -> Estimate:
    """Identify time-varying axle loads by moving-horizon estimation (module docstring).

    The settings (:class:`~bwim.estimators.settings.MHESettings`) are ``settings``, else the
    problem's ``[identification]`` table's, with ``options`` (field names) in place of their
    values (:func:`bwim.estimators.settings.settings_for`).

    Parameters
    ----------
    problem : Problem
        Bridge, sensors and axle geometry (positions ``x_i(t)`` from the problem).
    record : Record
        ``t`` [s] (uniform) and ``measured_moments`` (N, k) [N m].
    settings : MHESettings, optional
        Default: the problem's.  The fields, also as ``options``:
    regularization : float, "gcv" or "lcurve"
        Dimensionless lambda, the same semantics as DP (``rho = lambda k g^2``).  "gcv" and
        "lcurve" choose it as DP does, by :func:`bwim.estimators.dp.evaluate_lambda` over the lambda
        grid on the whole record (USC fixed point for ``mhe_regularization = "usc"``): an offline
        calibration, not part of the streaming cost (its time is ``lambda_selection_time_s``).
    window : int or str
        W, samples in the horizon, or seconds as "0.25 s" (default :data:`DEFAULT_WINDOW_S`,
        at most :data:`DEFAULT_WINDOW_MAX` samples).  The cost grows with the window's samples
        and the model's states: at high sampling rates on the full model a truncated model
        (``modes=10``) or a longer step keeps the estimator up with the samples.
    solver : str
        :data:`SUPPORTED_SOLVERS`; default ``identification.mhe_solver`` or :data:`DEFAULT_SOLVER`.
        (``identification.solver`` is Method I's and is not used here.)
    step : int or str
        Samples (or seconds) between window solves (default W / :data:`DEFAULT_STEP_FRACTION`).
    modes : int
        Modes of the state-space model (0: all FE DOFs in modal coordinates, as DP's default).
    mhe_regularization : "usc" (default) or "tikhonov".
    arrival_cost : bool
        Exact arrival cost (default True).
    nonnegative : bool
        Bound the loads on the span below by 0 (default False: DP's problem exactly).
    load_cap : float
        Upper bound of each load on the span [N] (default none).
    rate_penalty : float
        Weight of ``||P_j - P_{j-1}||^2`` relative to the load penalty (default 0: none).
    formulation : "condensed" or "banded" (default :data:`DEFAULT_FORMULATION`).
    solver_options : dict
        Merged into the tuned solver options (:func:`tuned_solver_options`).

    Returns
    -------
    Estimate
        ``method="mhe"``, ``loads`` (N, a) [N] (NaN off the span), ``axle_weights`` [N] by
        Eq. 3.87 (with USC: ``c`` of the last window, module docstring "Outputs"),
        ``fitted_moments`` [N m], ``solver_status`` ("solved" when every window succeeded),
        ``horizon`` (:class:`~bwim.estimate.HorizonReport`: the window, the step, each window's
        status in the solver's words, its solve time (the CasADi call: QP data and solve) and
        iterations (-1 where the solver does not say; ``iterations`` then counts window
        solves), the real-time factor (processing time of all windows / record duration; the
        one-time build is ``build_time_s``) and the structure of the window problem),
        ``lambda_selection``, and ``details`` with ``solver``, ``formulation``,
        ``static_component_N``, ``emitted_load_means_N``, ...

    Raises
    ------
    ValueError
        Bad settings or record, before anything is built or solved.
    SolveError
        A window's solver failed.
    """
    t_start = time.perf_counter()
    settings = resolve("mhe", problem, settings, options)
    solver = _check_solver(settings.solver)                  # available in this CasADi build
    formulation = settings.formulation_used
    mhe_regularization = settings.mhe_regularization
    lower = 0.0 if settings.nonnegative else -np.inf
    upper = np.inf if settings.load_cap is None else settings.load_cap

    t, z, h = uniform_record(problem, record)
    N = t.size
    window = settings.window
    if window is None:
        window = min(_samples("window", f"{DEFAULT_WINDOW_S} s", h, 10), DEFAULT_WINDOW_MAX, N)
    W = _check_window(_samples("window", window, h, 2), N)
    step = settings.step if settings.step is not None else max(1, W // DEFAULT_STEP_FRACTION)
    s = _check_step(_samples("mhe_step", step, h, 1), W)

    rm = record_model(problem, record, settings, samples=(t, z, h))
    model, stages = rm.model, rm.stages
    details = rm.info(settings)
    usc = mhe_regularization == "usc"
    selection = select_lambda(model, stages, z, settings, usc_fixed_point=usc)
    if selection.rule != "given":
        selection = replace(selection, note="DP's, on the whole record")
    lam = selection.chosen
    rho = model.load_penalty(lam)

    est = MovingHorizonEstimator(stages, rho, model.moment_scale, W, step=s,
                                 regularization=mhe_regularization, arrival=settings.arrival_cost,
                                 lower=lower, upper=upper, rate_penalty=settings.rate_penalty,
                                 solver=solver, formulation=formulation,
                                 solver_overrides=settings.solver_options)
    res = est.run(z)
    emitted = axle_means(np.where(stages.active, res.loads, 0.0), stages.active)
    # Eq. 3.87: USC's static component is the time average of the loads as estimated from every
    # sample (the fixed-point property c = mean P); the average of the emitted, lagged loads is
    # in the details.  Plain Tikhonov has no c: the emitted loads' average.
    weights = res.static_component if usc else emitted
    horizon = HorizonReport(
        window=W, window_s=W * h, step=s, starts=tuple(int(v) for v in res.window_starts),
        statuses=tuple(res.statuses), iterations=tuple(int(i) for i in res.iterations),
        solve_times_s=tuple(res.solve_times.tolist()), window_times_s=tuple(res.window_times.tolist()),
        record_duration_s=N * h, build_time_s=res.build_time, build_cached=res.cache_hit,
        structure=res.structure)
    details.update({
        "rho_m2": float(rho), "mhe_regularization": mhe_regularization,
        "solver": solver, "formulation": formulation, "arrival_cost": bool(settings.arrival_cost),
        "load_bounds_N": [None if not math.isfinite(lower) else lower,
                          None if not math.isfinite(upper) else upper],
        "rate_penalty": float(settings.rate_penalty),
        "static_component_N": res.static_component.tolist(),
        "weights_from": "static component c of the last window (Eq. 3.87 of the whole-record "
                        "estimate)" if usc else "Eq. 3.87 of the emitted loads",
        "emitted_load_means_N": emitted.tolist(),
        "samples_on_span": stages.active.sum(axis=0).tolist(),
        "load_scale_N": res.info["load_scale_N"],
    })
    its = horizon.iterations
    report = SolverReport(name=solver, status="solved", success=True,
                          iterations=int(np.sum(its)) if horizon.iterations_known else len(its),
                          time_s=float(np.sum(res.solve_times)))
    return Estimate(method="mhe", axle_weights=weights, solver_report=report,
                    time_s=time.perf_counter() - t_start, t=t,
                    loads=loads_at_samples(res.loads, stages.active), interval_loads=res.loads,
                    fitted_moments=res.fitted, lambda_selection=selection, horizon=horizon,
                    details=details)
