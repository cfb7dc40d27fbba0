"""The window problem of the moving-horizon estimator: its structure, its parameter layout, its
two formulations as classes on one base, and the cache of the built problems.

Chapter section 3.4.2 with the discrete model and time indexing of :mod:`bwim.model.statespace`:
``X_{j+1} = F X_j + G_j P_j``, ``Z_hat_j = Q X_j + D_j P_j`` (moments [N m], loads [N], the
model's scaled state), ``P_j`` the loads of sample j.  Every ``step`` samples, over the last
``W`` samples ``s .. s+W-1``::

    min_{e, c, P_s..P_{s+W-1}}   ||e||^2 + c^T A_s c - 2 b_s^T c                  (arrival cost)
                               + sum_j ||Z_j - Q X_j - D_j P_j||^2                  (Eq. 3.76)
                               + rho ||P_j - m_j c||^2                              (USC, Eq. 3.74)
                               + mu ||r_j (P_j - P_{j-1})||^2                       (optional rate)
    s.t.  X_s = xhat_s + Psi_s c + L_s e,   X_{j+1} = F X_j + G_j P_j,
          lower <= P_j[i] <= upper for the axles on the span (optional bounds)

with ``rho = lambda k g^2`` (:meth:`~bwim.model.statespace.StateSpaceModel.load_penalty`: the same
dimensionless lambda as DP), ``m_j[i] = 1`` while axle i is on the span (its load is an unknown;
inactive loads have no effect on the moments and come out zero), ``r_j[i] = 1`` when axle i is on
the span at j and j-1.  The prior ``(xhat_s, Psi_s, L_s, A_s, b_s)`` is the exact arrival cost
of the samples before the window (:mod:`bwim.estimators.mhe.arrival`).

*Static component (USC carried into the horizon).*  ``c`` (one number a axle, [N]) is a decision
variable: the window regularises the deviation of the loads from it, and ``c`` itself is not
regularised.  Minimised over ``c`` the penalty is ``rho ||(I - Pi) P||^2`` (Pi: each axle's time
average), the functional DP+USC's fixed point minimises (Figure 3.7), so the static part of the
loads is left to the data as in USC, and "the static component updated as the estimate grows" is
``c``'s estimate from every sample so far.  ``regularization="tikhonov"`` drops ``c``: plain
zeroth-order Tikhonov ``rho ||P_j||^2`` (Eq. 3.73).

**Structure.**  The window problem is built once per structure (:class:`WindowStructure`:
states, axles, sensors, W, pattern of F, regularisation, rate term, solver, formulation, options)
as a parametric CasADi problem, cached (:func:`window_qp`), and re-solved for each window: a
CasADi Function maps the parameters -- the window's moments, its G_j and D_j, the active and rate
masks, the prior (xhat, L, Psi, A, b), rho, mu, F and Q -- to the QP's data, which the solver
(:mod:`bwim.estimators.mhe.solvers`) solves, warm-started from the previous window's solution
shifted in time.  Nothing is built inside the window loop.

**Formulations.**  :class:`WindowQP` holds what they share (the parameter layout, the build, the
bounds, the solve, the warm start); each subclass states its variables and how the QP data are
formed from the parameters (:data:`WINDOW_CLASSES`):

* :class:`CondensedWindow` (``"condensed"``): the states and the prior's e eliminated in the
  CasADi graph, variables ``[c; P]`` (``a + a W``): the ``Q F^m G_l`` blocks of the moments'
  response, and the prior as the weight ``(I + O L (O L)^T)^-1`` on the window's residuals
  applied by Woodbury through an n x n solve (see :meth:`CondensedWindow._qp_data`).  The default
  for every solver that takes it: on the 120-state reference model a condensed window is several
  times cheaper than a banded one (scripts/compare_solvers_mhe.py measures them), because the
  states outnumber the loads 60 to 1 and the banded form's stage factorisations cost O(W n^3).
  Most of what remains is CasADi's evaluation of the condensing (dense products); JIT-compiling
  it did not help (same loops).
* :class:`DirectWindow` (solver ``"direct"``, the default): the condensed window's data formed in
  NumPy from the same parameters and the unconstrained QP solved by Cholesky (bounded windows
  whose solution leaves the bounds by OSQP).
* :class:`BandedWindow` (``"banded"``): states as variables with the gap constraints
  ``F X_j + G_j P_j - X_{j+1}`` in the stage order hpipm needs (``[x0 u0 x1 u1 ...]``, the static
  component and the previous load as extra states, a terminal state without control), and for
  the other solvers the moment residuals as variables so that the Hessian is diagonal.  Pays off
  for small state counts and long windows, where the stage factorisations are cheap and the
  condensed blocks large: with 10 modes (20 states) hpipm's banded window beats osqp's condensed
  one at W = 100, not at W = 50.
"""
from __future__ import annotations

from dataclasses import dataclass
import time

import numpy as np
import scipy.linalg

from bwim.cache import StructureCache
from bwim.estimators.mhe.solvers import (FORMULATIONS, build_qp_solver, call_solver,
                                         constraint_multipliers, iteration_count, solver_arguments,
                                         thaw_options, window_status)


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
    """The window problem of the module docstring, built once as a parametric CasADi solver: what
    both formulations share.  A subclass states its variables and QP data (:meth:`_qp_data`),
    where its loads sit in the primal vector (:meth:`_load_positions`), how a solution's stages
    move in time (:meth:`_shift`) and how the prior's e and c are read back (:meth:`_prior_parts`).

    Parameters (in the order of the parameter vector): F's non-zeros, Q (k, n), Z (k, W),
    G (n, W a) with column ``j a + i`` = G_j[:, i], D (k, W a), the active mask m (a, W),
    xhat (n), L (n, n), rho; with the static component Psi (n, a), A (a, a), b (a); with the rate
    penalty mu, the rate mask r (a, W) and the previous load (a).  All in internal units: moments
    / (g p), loads / p, states / p, with g the model's moment scale and p a load scale, so the
    variables are of order one.

    Use :func:`window_qp` (cached, the subclass of the structure's formulation) rather than a
    constructor.
    """

    formulation = None
    """The formulation's name in :data:`FORMULATIONS` (set by each subclass)."""

    def __init__(self, structure: WindowStructure):
        import casadi as ca

        if structure.formulation != self.formulation:
            raise ValueError(f"{type(self).__name__} builds the {self.formulation!r} formulation, "
                             f"the structure asks for {structure.formulation!r}")
        self.structure = st = structure
        n, a, k, W = st.n_states, st.n_axles, st.n_sensors, st.window
        self.n, self.a, self.k, self.W = n, a, k, W
        self.ac = a if st.static else 0
        self.ar = a if st.rate else 0
        self.ns = None                  # states a stage (the banded form's)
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
        H, grad, A, b, extra = self._qp_data(sym)
        self.n_x = int(H.size1())
        self.n_g = int(A.size1())
        # QP data of a window: conic's 1/2 x^T H x + g^T x, A x = b (and the formulation's extra
        # outputs, e.g. the condensed form's map back to the prior's e)
        outs = [H, grad, A, b] + list(extra)
        self.data = ca.Function("mhe_window_data", [p], outs,
                                ["p"], ["h", "g", "a", "b", "e_map"][:len(outs)])
        opts = dict(thaw_options(st.options))
        opts.update(self._stage_options())
        self.h_sparsity, self.a_sparsity = H.sparsity(), A.sparsity()
        self.solver = build_qp_solver(st.solver, self.h_sparsity, self.a_sparsity, opts)
        self.build_time = time.perf_counter() - t0
        self._shift_cache = {}
        self._load_idx = None
        self.calls = 0
        self.data_time = 0.0

    # -------------------------------------------------------------- what a formulation states
    def _qp_data(self, sym):
        """``(H, g, A, b, extra)``: the QP data as expressions of the parameters ``sym`` (the
        layout's blocks by name), ``extra`` further outputs of the data Function; sets
        :attr:`layout_x`, the named blocks of the primal vector."""
        raise NotImplementedError

    def _stage_options(self) -> dict:
        """Solver options that describe the formulation's structure (none by default)."""
        return {}

    def _load_positions(self) -> np.ndarray:
        """(W, a) positions of P_j[i] in the primal vector."""
        raise NotImplementedError

    def _shift(self, xmap: np.ndarray, gmap, delta: int) -> None:
        """Fill the index maps (primal, constraints; identities on entry) with stage j + delta
        moved to stage j."""
        raise NotImplementedError

    def _prior_parts(self, x: np.ndarray, out) -> tuple[np.ndarray, np.ndarray]:
        """``(e, c)``: the prior's whitened deviation and the static component of a solution ``x``
        (``out`` the data Function's outputs; c zeros without the static component)."""
        raise NotImplementedError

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
        if self._load_idx is None:
            self._load_idx = self._load_positions()
        return self._load_idx

    def solve(self, p, lbx, ubx, x0=None, lam_x0=None, lam_g0=None) -> WindowSolution:
        """Solve one window; the status is the solver's own (success is checked by the caller)."""
        solver = self.structure.solver
        t0 = time.perf_counter()
        out = self.data(p)
        H, g, A, b = out[:4]
        args = solver_arguments(solver, H, g, A, b, lbx, ubx, self.n_g, x0=x0, lam_x0=lam_x0, lam_g0=lam_g0)
        t1 = time.perf_counter()
        res = call_solver(self.solver, solver, args, first_call=self.calls == 0)
        dt = time.perf_counter() - t0
        self.data_time += t1 - t0
        self.calls += 1
        stats = self.solver.stats()
        xv = np.asarray(res["x"]).ravel()
        e, c = self._prior_parts(xv, out)
        loads = xv[self.load_indices()]
        lam_x = np.asarray(res["lam_x"]).ravel()
        lam_g = constraint_multipliers(res) if self.n_g else None
        status, success = window_status(solver, stats, xv, self.structure.options)
        return WindowSolution(x=xv, lam_x=lam_x, lam_g=lam_g, e=e, c=np.asarray(c),
                              loads=loads, status=status, success=success,
                              iterations=iteration_count(stats), solve_time=dt)

    def shift_map(self, delta: int):
        """Index maps (primal, constraints) moving stage j + delta of a solution to stage j."""
        got = self._shift_cache.get(delta)
        if got is not None:
            return got
        xmap = np.arange(self.n_x)
        gmap = np.arange(self.n_g) if self.n_g else None
        self._shift(xmap, gmap, delta)
        got = (xmap, gmap)
        self._shift_cache[delta] = got
        return got

    def warm_start(self, solution: WindowSolution, delta: int):
        """``(x0, lam_x0, lam_g0)`` for the window ``delta`` samples after ``solution``'s: its
        primal and dual vectors with every stage moved back by ``delta`` (the last repeated)."""
        xmap, gmap = self.shift_map(delta)
        x0 = solution.x[xmap]
        lam_x0 = solution.lam_x[xmap]
        lam_g0 = None
        if gmap is not None and solution.lam_g is not None:
            lam_g0 = solution.lam_g[gmap]
        return x0, lam_x0, lam_g0


class CondensedWindow(WindowQP):
    """The condensed window (module docstring): variables ``[c; P]`` (USC) or ``[P]``
    (Tikhonov), the states and the prior's e eliminated, no equality constraints."""

    formulation = "condensed"

    def _qp_data(self, sym):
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
        self._phi_index = (rr, cc, src)                              # for the numeric condensing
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
        # no equality constraints; the map back to e: e = KB[:, nv] - KB[:, :nv] v
        return H, grad, ca.MX(0, nv), ca.MX(0, 1), [KB]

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

    def _load_positions(self) -> np.ndarray:
        lo = self.layout_x["P"][0]
        return lo + np.arange(self.W * self.a).reshape(self.W, self.a)

    def _shift(self, xmap, gmap, delta):
        W, a = self.W, self.a
        lo = self.layout_x["P"][0]
        src = np.minimum(np.arange(W) + delta, W - 1)
        xmap[lo:] = (lo + (src[:, None] * a + np.arange(a)[None, :])).ravel()

    def _prior_parts(self, x, out):
        KB = np.asarray(out[4])
        e = KB[:, -1] - KB[:, :-1] @ x
        c = x[:self.ac] if self.ac else np.zeros(self.a)
        return e, c


class BandedWindow(WindowQP):
    """The banded window (module docstring): per stage the state, the static component, the
    previous load and the loads, the gap constraints between stages, and (all solvers but hpipm)
    the moment residuals as variables."""

    formulation = "banded"

    def _input_columns(self, sym):
        """G_i (n, W) and D_i (k, W): axle i's columns of the window's G_j and D_j."""
        import casadi as ca

        a, W = self.a, self.W
        G = [sym["G"][:, ca.Slice(i, W * a, a)] for i in range(a)]   # G_i: (n, W)
        D = [sym["D"][:, ca.Slice(i, W * a, a)] for i in range(a)]   # D_i: (k, W)
        return G, D

    def _banded(self, sym):
        """The primal vector x, the cost f and the constraints g of the banded window."""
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

    def _qp_data(self, sym):
        import casadi as ca

        x, f, g = self._banded(sym)
        # the QP data of the (quadratic, linear) expressions by AD: cheap on this graph
        H, grad = ca.hessian(f, x)
        A = ca.jacobian(g, x)
        zero = ca.DM.zeros(x.sparsity())
        grad, b = ca.substitute([grad, g], [x], [zero])
        return H, grad, A, -b, []

    def _stage_options(self) -> dict:
        if self.structure.solver != "hpipm":
            return {}
        # hpipm's OCP stages: [e; c] first, then W stages of ns states and a controls, a terminal state
        n, a, W = self.n, self.a, self.W
        return {"N": W + 1, "nx": [n + self.ac] + [self.ns] * (W + 1),
                "nu": [0] + [a] * W + [0], "ng": [0] * (W + 2)}

    def _load_positions(self) -> np.ndarray:
        W, a = self.W, self.a
        lo = self.layout_x["stages"][0]
        return lo + (self.ns + a) * np.arange(W)[:, None] + self.ns + np.arange(a)[None, :]

    def _shift(self, xmap, gmap, delta):
        W, a = self.W, self.a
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

    def _prior_parts(self, x, out):
        n, ac = self.n, self.ac
        return x[:n], (x[n:n + ac] if ac else np.zeros(self.a))

    def warm_start(self, solution, delta):
        x0, lam_x0, lam_g0 = super().warm_start(solution, delta)
        x0[:self.n] = 0.0                       # e: whitened, zero is its prior mean
        return x0, lam_x0, lam_g0


class DirectWindow(CondensedWindow):
    """The condensed window solved by a linear solve (solver ``"direct"``).

    Without bounds the window problem is an unconstrained QP, ``H v = -g`` with ``H`` positive
    definite: its solution is exact (to round-off), where an iterative QP solver stops at its
    tolerance.  The QP data are :class:`CondensedWindow`'s, formed here in NumPy (BLAS) from the
    same parameter vector rather than by evaluating the CasADi graph (whose dense products are
    plain loops): ``O = [Q; Q F; ...]`` is kept while F and Q do not change, the rest is
    products with it (:meth:`numeric_data`).  With bounds, a solution that keeps them is the
    bounded QP's solution too (the KKT conditions hold with zero multipliers); one that does not
    goes to OSQP (:func:`bwim.estimators.mhe.solvers.tuned_solver_options` of ``"direct"`` are
    OSQP's), warm-started from it.  The rate penalty's data come from the CasADi graph.
    """

    def __init__(self, structure: WindowStructure):
        super().__init__(structure)
        rows, cols = self.f_sparsity.get_triplet()
        self._f_rc = (np.asarray(rows, dtype=int), np.asarray(cols, dtype=int))
        self._o_key = None
        self._O = None
        ac, a, W = self.ac, self.a, self.W
        if ac:    # rho ||P - m c||^2 = rho ||R v||^2, R = [-mask | I] (rows j a + i)
            self._r_rows = np.tile(np.arange(W) * a, a) + np.repeat(np.arange(a), W)
            self._r_cols = np.repeat(np.arange(a), W)

    SAMPLE_BLOCKS = 5
    """Blocks of the window's samples in :meth:`numeric_data`'s products (fewer flops on the
    zeros of ``Phi`` with more blocks, one BLAS call more each)."""

    @property
    def _sample_blocks(self):
        """``(first sample, end sample)`` of each block of the window's samples."""
        if getattr(self, "_blocks", None) is None:
            W = self.W
            edges = np.unique(np.linspace(0, W, min(self.SAMPLE_BLOCKS, W) + 1).round().astype(int))
            self._blocks = list(zip(edges[:-1].tolist(), edges[1:].tolist()))
        return self._blocks

    def _phi(self, O, G, D, out):
        """Phi (W k, W a) from O, G and D (:meth:`CondensedWindow._qp_data`): column ``l a + i``
        is ``D_l[:, i]`` at rows ``l k .. l k + k - 1`` and column ``l a + i`` of ``M = O G``
        (``Q F^m G_l``) shifted down by ``(l + 1) k`` rows below it, zero above; so the load of
        sample l needs only the first ``(W - 1 - l) k`` rows of M, and M is formed by column
        blocks (:attr:`_sample_blocks`) with the rows they need.  Placed in a column-major buffer
        ``Z = [0; D; M]`` (rows ``W k - k`` and ``W k``), Phi is the strided view whose column
        ``l a + i`` starts ``(l + 1) k`` rows higher in column ``l a + i`` of Z.  Written into
        ``out`` (W k, W a), column-major, column by column."""
        k, a, W = self.k, self.a, self.W
        wk = W * k
        Z = np.zeros((2 * wk, W * a), order="F")
        Z[wk - k:wk] = D
        for lo, hi in self._sample_blocks:
            rows = (W - 1 - lo) * k                 # what the block's first load needs
            if rows > 0:
                Z[wk:wk + rows, lo * a:hi * a] = O[:rows] @ G[:, lo * a:hi * a]
        step, col = Z.strides
        view = np.lib.stride_tricks.as_strided(Z[wk - k:], shape=(wk, a, W),
                                               strides=(step, col, col * a - k * step), writeable=False)
        out.reshape((wk, a, W), order="F")[...] = view
        return out

    def _observability(self, f_values, Q):
        """O = [Q; Q F; ...; Q F^(W-1)] (W k, n) from F's nonzeros and Q, recomputed only when
        they change."""
        key = (f_values.tobytes(), Q.tobytes())
        if key != self._o_key:
            F = np.zeros((self.n, self.n))
            F[self._f_rc] = f_values.ravel()
            rows = [Q]
            for _ in range(self.W - 1):
                rows.append(rows[-1] @ F)
            self._O = np.vstack(rows)
            self._gram = self._O.T @ self._O
            self._o_key = key
        return self._O

    def numeric_data(self, p):
        """``(H, g, KB)`` of :meth:`CondensedWindow._qp_data` from the parameter vector ``p``
        (``KB`` as the pair ``(C, Y)``, ``K = C C^T``, ``KB = C^-T Y``: see :meth:`prior_map`)."""
        lay = self.layout
        n, a, k, W, ac = self.n, self.a, self.k, self.W, self.ac
        nv = ac + a * W

        def block(name):
            lo, hi, shape = lay.blocks[name]
            return p[lo:hi].reshape(shape, order="F")

        Q, G, D, L = block("Q"), block("G"), block("D"), block("L")
        O = self._observability(block("F"), Q)
        # E = [J | r0 | O] (J = [O Psi | Phi]), column-major
        wk = W * k
        E = np.empty((wk, nv + 1 + n), order="F")
        if ac:
            E[:, :ac] = O @ block("Psi")
        self._phi(O, G, D, out=E[:, ac:nv])                           # Q F^m G_l shifted, D_l
        E[:, nv] = block("z").ravel(order="F") - O @ block("xhat").ravel()        # r0
        E[:, nv + 1:] = O
        # P = E^T [J | r0] = [J^T J, J^T r0; r0^T J, r0^T r0; O^T J, O^T r0] by column blocks of
        # J: the loads of samples lo.. reach only the rows from lo k on (Phi is block lower
        # triangular), so each block's product runs over those rows alone, and J^T J is formed on
        # and below its diagonal blocks only (E's columns from the block's first on), then mirrored
        P = np.empty((nv + 1 + n, nv + 1), order="F")
        spans = [((0 if lo == 0 else ac + a * lo), ac + a * hi, lo * k) for lo, hi in self._sample_blocks]
        for c0, c1, r in spans:
            np.matmul(E[r:, c0:].T, E[r:, c0:c1], out=P[c0:, c0:c1])
        for c0, c1, _ in spans:
            P[c0:c1, c1:nv] = P[c1:nv, c0:c1].T
        np.matmul(E.T, E[:, nv], out=P[:, nv])
        # K = I + (O L)^T (O L) = I + L^T Gram L with the constant Gram = O^T O; with K = C C^T
        # and Y = C^-1 B: B^T K^-1 B = Y^T Y (a symmetric product) and KB = C^-T Y
        K = L.T @ (self._gram @ L)
        K[np.diag_indices(n)] += 1.0
        C = scipy.linalg.cholesky(K, lower=True, check_finite=False)
        B = L.T @ P[nv + 1:]                                          # (O L)^T [J | r0]
        Y = scipy.linalg.solve_triangular(C, B, lower=True, check_finite=False)
        Yv = Y[:, :nv]
        H = P[:nv, :nv] - Yv.T @ Yv
        grad = -(P[:nv, nv] - Yv.T @ Y[:, nv])
        rho = float(block("rho")[0, 0])
        idx = np.arange(ac, nv)
        H[idx, idx] += rho
        if ac:
            m = block("m")                                             # (a, W)
            Rc = np.zeros((a * W, a))
            Rc[self._r_rows, self._r_cols] = -m.ravel()
            # R^T R = [[Rc^T Rc, Rc^T], [Rc, I]]
            H[:a, :a] += rho * (Rc.T @ Rc) + block("A")
            H[ac:, :a] += rho * Rc
            H[:a, ac:] += rho * Rc.T
            grad[:a] -= block("b").ravel()
        return H + H.T, 2 * grad, (C, Y)

    @staticmethod
    def prior_map(CY) -> np.ndarray:
        """KB = K^-1 B (the condensed form's map back to e) from :meth:`numeric_data`'s ``(C, Y)``."""
        C, Y = CY
        return scipy.linalg.solve_triangular(C.T, Y, lower=False, check_finite=False)

    def _prior_parts(self, x, out):
        KB = out[4]
        if isinstance(KB, tuple):       # (C, Y): e = C^-T (Y_r - Y_v x), without forming K^-1 B
            C, Y = KB
            e = scipy.linalg.solve_triangular(C.T, Y[:, -1] - Y[:, :-1] @ x, lower=False, check_finite=False)
            return e, (x[:self.ac] if self.ac else np.zeros(self.a))
        return super()._prior_parts(x, out)

    def solve(self, p, lbx, ubx, x0=None, lam_x0=None, lam_g0=None) -> WindowSolution:
        """``H v = -g`` by Cholesky (the class doc); OSQP where ``v`` leaves the bounds."""
        t0 = time.perf_counter()
        if self.ar:
            out = self.data(p)
            H, g, KB = np.asarray(out[0]), np.asarray(out[1]).ravel(), np.asarray(out[4])
        else:
            H, g, KB = self.numeric_data(p)
        t1 = time.perf_counter()
        self.data_time += t1 - t0
        self.calls += 1
        status, success, iterations = "solved", True, 1
        try:
            xv = -scipy.linalg.cho_solve(scipy.linalg.cho_factor(H, lower=True, check_finite=False), g,
                                         check_finite=False)
        except np.linalg.LinAlgError:
            xv = None
            status, success = "not positive definite", False
        lam_x = np.zeros(self.n_x)
        if xv is not None and not (np.all(xv >= lbx) and np.all(xv <= ubx)):
            args = solver_arguments("osqp", H, g, np.zeros((0, self.n_x)), np.zeros(0), lbx, ubx, 0,
                                    x0=np.clip(xv, lbx, ubx), lam_x0=lam_x0)
            res = call_solver(self.solver, "osqp", args, first_call=False)
            xv = np.asarray(res["x"]).ravel()
            lam_x = np.asarray(res["lam_x"]).ravel()
            status, success = window_status("osqp", self.solver.stats(), xv, self.structure.options)
            iterations = iteration_count(self.solver.stats())
        if xv is None or not np.all(np.isfinite(xv)):
            xv = np.zeros(self.n_x) if xv is None else xv
            success = False
        e, c = self._prior_parts(xv, [H, g, None, None, KB])
        return WindowSolution(x=xv, lam_x=lam_x, lam_g=None, e=e, c=np.asarray(c),
                              loads=xv[self.load_indices()], status=status, success=success,
                              iterations=iterations, solve_time=time.perf_counter() - t0)


WINDOW_CLASSES = {cls.formulation: cls for cls in (CondensedWindow, BandedWindow)}
"""The window class of each formulation in :data:`~bwim.estimators.mhe.solvers.FORMULATIONS`."""


def window_class(formulation: str) -> type[WindowQP]:
    """The :class:`WindowQP` subclass that builds ``formulation``."""
    try:
        return WINDOW_CLASSES[formulation]
    except (KeyError, TypeError):
        raise ValueError(f"formulation must be one of {FORMULATIONS}, got {formulation!r}") from None


QP_CACHE = StructureCache("mhe_window_qp", maxsize=16)
"""Window problems by :class:`WindowStructure`: a study over windows, modes and solvers of a few
bridges stays within 16; a banded window QP holds a large sparse KKT pattern."""


def window_qp(structure: WindowStructure) -> tuple[WindowQP, bool]:
    """The built window problem for ``structure`` (the :class:`WindowQP` subclass of its
    formulation) and whether it came from the cache."""
    cls = DirectWindow if structure.solver == "direct" else window_class(structure.formulation)
    return QP_CACHE.lookup(structure, lambda: cls(structure))
