"""Method II: time-varying axle loads by dynamic programming, with the updated static component.

Chapter section 3.4.2, Eqs. 3.72-3.88 and Figure 3.7.  The discrete bridge model and the time
indexing are those of :mod:`bwim.model.statespace`: ``X_{j+1} = F X_j + G_j P_j``,
``Z_hat_j = Q X_j + D_j P_j``, ``P_j`` the loads held over ``[t_j, t_{j+1})`` (the loads *of
sample j*), ``X_0`` given (the bridge at rest by default).

**Objective** (Eqs. 3.74, 3.76 with the feedthrough of this project's moment model)::

    E(P) = sum_j ||Z_j - Q X_j - D_j P_j||^2 + rho ||P_j - Pref_j||^2,   rho = lambda k g^2

over the loads of the axles on the span only (inactive loads are not unknowns; they are NaN in
the result).  ``lambda`` is dimensionless (see :meth:`bwim.model.statespace.StateSpaceModel.load_penalty`:
``g`` [m] is the RMS peak of the sensors' influence lines, ``k`` the number of sensors); ``Pref``
is zero for plain Tikhonov (Eq. 3.73) and the static component inside USC.

**Dynamic programming** (Eqs. 3.77-3.85, in the standard LQ form with the state-input cross term
that the feedthrough brings).  With the cost-to-go ``g_j(X) = X^T R_j X + X^T S_j + q_j`` (the
chapter's R, S; here ``S_j = 2 s_j``) and ``R_N = 0``::

    H_j   = D_j^T D_j + rho I + G_j^T R_{j+1} G_j                        (H_n of Eq. 3.82)
    N_j   = D_j^T Q + G_j^T R_{j+1} F                                    (cross term)
    K_j   = -H_j^-1 N_j ,    k_j = -H_j^-1 (G_j^T s_{j+1} - D_j^T Z_j - rho Pref_j)
    R_j   = (Q + D_j K_j)^T (Q + D_j K_j) + rho K_j^T K_j + (F + G_j K_j)^T R_{j+1} (F + G_j K_j)
    s_j   = -Q^T Z_j + F^T s_{j+1} + K_j^T (G_j^T s_{j+1} - D_j^T Z_j - rho Pref_j)

and the forward sweep ``P_j = K_j X_j + k_j`` (Eq. 3.83), ``X_{j+1} = F X_j + G_j P_j``.  R_j is
written as a sum of positive semi-definite terms (Joseph form) and symmetrised, H_j is factorised
by Cholesky and only ever solved with; no inverse is formed.  Internally moments are divided by g
(so the residuals are in N) and the state is the scaled one of the model.

**USC** (Figure 3.7, steps 1-8): (1) plain DP; (2) static component ``P_s`` by time averaging each
axle's load over its samples on the span; (3) static moments ``Z_s`` = the model's response to
``P_s``; (4) ``Z_d = Z - Z_s``; (5) DP on ``Z_d`` gives ``P_d``; (6) ``P = P_s + P_d``; (7) new
``P_s``; (8) stop when ``delta = ||P - P_prev|| / ||P|| < tol``.  The fixed point minimises
``E`` with ``rho ||(I - Pi) P||^2`` (Pi the time average): the static part is not regularised.

**Choosing lambda**: generalized cross-validation ``GCV = n_z ||Z - Z_hat||^2 / (n_z - tr A)^2``
with the trace of the influence matrix ``A`` from one forward covariance pass (the posterior
covariance of the loads given the state is ``H_j^-1``; no dense matrix is formed), and the
L-curve's corner (maximum curvature of ``(log ||Z - Z_hat||, log ||P||)``, with ``||(I - Pi) P||``
for USC) over a lambda grid.  For USC both use the converged fixed point, obtained in closed form
from ``n_axles`` extra sweeps (Woodbury), not by iterating at every grid point.  The whole grid is
evaluated at once from one tridiagonal reduction of the stacked system's Gram matrix
(:class:`GramTikhonov`: the same numbers to ~1e-10), the DP per lambda only where that does not fit
in memory.
"""
from __future__ import annotations

from dataclasses import dataclass
import math
import time

import numpy as np
import scipy.linalg
from scipy.interpolate import CubicSpline

from bwim.estimate import Estimate, LambdaSelection, SolveError, SolverReport, USCReport
from bwim.progress import report
from bwim.model.statespace import Stages, StateSpaceModel, loads_at_samples
from bwim.threads import single_threaded
from bwim.estimators.method_two import record_model
from bwim.estimators.settings import USC_ACCELERATIONS, DPSettings, MethodTwoSettings, resolve



# ====================================================================== the recursion
# LAPACK directly: H_j is tiny (n_axles square) and scipy.linalg's wrappers (argument checks,
# copies) cost more than its factorisation.
_potrf, _potrs, _trtrs = scipy.linalg.lapack.dpotrf, scipy.linalg.lapack.dpotrs, scipy.linalg.lapack.dtrtrs
_ormqr = scipy.linalg.lapack.dormqr


def _cholesky(H, stage):
    L, info = _potrf(H, lower=1, clean=1)
    if info != 0:
        raise SolveError(f"DP: H_j is not positive definite at stage {stage}", "not_pd")
    return L


def _cho_solve(L, b):
    x, info = _potrs(L, b, lower=1)
    if info != 0:
        raise SolveError(f"DP: Cholesky solve failed (LAPACK info {info})", "lapack")
    return x


class _Transition:
    """Products with F: dense, or O(n^2) for F = [[diag a, diag b], [diag c, diag d]] (modal)."""

    def __init__(self, F, blocks):
        self.F = F
        self.blocks = blocks
        if blocks is not None:
            self.m = blocks[0].size

    def left(self, X):
        """F @ X."""
        if self.blocks is None:
            return self.F @ X
        return self._blocks_times(self.blocks, X)

    def left_t(self, X):
        """F^T @ X: the blocks' product with b and c swapped."""
        if self.blocks is None:
            return self.F.T @ X
        a, b, c, d = self.blocks
        return self._blocks_times((a, c, b, d), X)

    def _blocks_times(self, blocks, X):
        """[[diag a, diag b], [diag c, diag d]] @ X for X (n,) or (n, r)."""
        a, b, c, d = blocks
        m = self.m
        if X.ndim == 1:
            return np.concatenate([a * X[:m] + b * X[m:], c * X[:m] + d * X[m:]])
        return np.vstack([a[:, None] * X[:m] + b[:, None] * X[m:], c[:, None] * X[:m] + d[:, None] * X[m:]])

    def congruence_t(self, R):
        """F^T R F (R symmetric)."""
        if self.blocks is None:
            return self.F.T @ R @ self.F
        return self.left_t(self.left_t(R).T)  # (F^T (F^T R)^T) = F^T R^T F = F^T R F

    def congruence(self, S):
        """F S F^T (S symmetric)."""
        if self.blocks is None:
            return self.F @ S @ self.F.T
        return self.left(self.left(S).T)


def _lower_solve(L, b):
    x, info = _trtrs(L, b, lower=1)
    if info != 0:
        raise SolveError(f"DP: triangular solve failed (LAPACK info {info})", "lapack")
    return x


class TikhonovDP:
    """The data-independent part of the DP for one model and one lambda (Eqs. 3.82, 3.85).

    The backward Riccati recursion (R_j, the Cholesky factors of H_j and the gains K_j) depends on
    the model and rho only, so it is computed once here and :meth:`solve` runs the cheap linear
    recursion (S_j) and the forward sweep for any moments and reference loads.

    Parameters
    ----------
    stages : Stages
        The discrete model over the record (:meth:`StateSpaceModel.stages`).
    rho : float
        Weight of ``||P_j||^2`` [m^2] (:meth:`StateSpaceModel.load_penalty`).
    moment_scale : float
        g [m]: moments are divided by it internally (residuals in N).
    """

    @single_threaded
    def __init__(self, stages: Stages, rho: float, moment_scale: float = 1.0):
        if not (math.isfinite(rho) and rho > 0):
            raise ValueError(f"rho (the load penalty) must be a positive number, got {rho!r}")
        self.stages = stages
        self.g = float(moment_scale)
        self.rho = float(rho)
        self._rho = self.rho / self.g**2  # in the internal units (moments / g)
        F = stages.F
        Qs = stages.Q / self.g
        self._Qs = Qs
        n = stages.n_states
        N = stages.n_stages
        self._idx = [np.flatnonzero(stages.active[j]) for j in range(N)]
        self._G = [None] * N
        self._D = [None] * N
        self._chol = [None] * N
        self._K = [None] * N
        QtQ = Qs.T @ Qs
        T = self._T = _Transition(F, stages.F_blocks)
        R = np.zeros((n, n))
        for j in range(N - 1, -1, -1):
            idx = self._idx[j]
            if idx.size == 0:
                R = QtQ + T.congruence_t(R)
            else:
                Gj = stages.G[j][:, idx]
                Dj = stages.D[j][:, idx] / self.g
                RG = R @ Gj
                GtRG = Gj.T @ RG
                H = Dj.T @ Dj + GtRG
                H[np.diag_indices_from(H)] += self._rho
                FtRG = T.left_t(RG)                     # F^T R G  (n x a)
                Ncross = Dj.T @ Qs + FtRG.T
                c = _cholesky(H, j)
                K = -_cho_solve(c, Ncross)
                Ccl = Qs + Dj @ K
                # R_j = Ccl^T Ccl + rho K^T K + (F + G K)^T R (F + G K), with the last term expanded
                # so that only F^T R F is n x n x n (or n^2 for modal F); the low-rank rest is one
                # product [Ccl^T, K^T, F^T R G] [Ccl; rho K + G^T R F + G^T R G K; K]
                left = np.hstack([Ccl.T, K.T, FtRG])
                right = np.vstack([Ccl, self._rho * K + FtRG.T + GtRG @ K, K])
                R = T.congruence_t(R) + left @ right
                self._G[j], self._D[j], self._chol[j], self._K[j] = Gj, Dj, c, K
            R = 0.5 * (R + R.T)
        self.R0 = R
        if not np.all(np.isfinite(R)):
            raise SolveError("DP: the Riccati recursion overflowed", "not_finite")

    @property
    def n_unknowns(self) -> int:
        return int(self.stages.active.sum())

    @single_threaded
    def solve(self, moments, reference=None, x0=None):
        """Loads minimising E for measured moments (Eqs. 3.83, 3.85), and the fit.

        Parameters
        ----------
        moments : (N, k) Z_j [N m].
        reference : (N, a) Pref_j [N] or None (zero).
        x0 : (n,) scaled initial state, default zero.

        Returns
        -------
        loads : (N, a) P_j [N], NaN for inactive axles.
        fitted : (N, k) Z_hat_j [N m].
        states : (N + 1, n) scaled X_j.
        """
        st = self.stages
        z = np.asarray(moments, dtype=float) / self.g
        N, n, Qs, F = st.n_stages, st.n_states, self._Qs, st.F
        ref = None if reference is None else np.asarray(reference, dtype=float)
        T = self._T
        s = np.zeros(n)
        kff = [None] * N
        for j in range(N - 1, -1, -1):
            qx = T.left_t(s) - Qs.T @ z[j]
            idx = self._idx[j]
            if idx.size:
                qu = self._G[j].T @ s - self._D[j].T @ z[j]
                if ref is not None:
                    qu = qu - self._rho * ref[j, idx]
                kff[j] = -_cho_solve(self._chol[j], qu)
                s = qx + self._K[j].T @ qu
            else:
                s = qx
        x = np.zeros(n) if x0 is None else np.asarray(x0, dtype=float).copy()
        loads = np.full((N, st.n_axles), np.nan)
        states = np.empty((N + 1, n))
        fitted = np.empty_like(z)
        states[0] = x
        for j in range(N):
            idx = self._idx[j]
            if idx.size:
                u = self._K[j] @ x + kff[j]
                loads[j, idx] = u
                fitted[j] = Qs @ x + self._D[j] @ u
                x = T.left(x) + self._G[j] @ u
            else:
                fitted[j] = Qs @ x
                x = T.left(x)
            states[j + 1] = x
        return loads, fitted * self.g, states

    @single_threaded
    def influence_trace(self) -> float:
        """tr A, A the influence matrix of the fit (Z_hat = A Z for X_0 = 0).

        The posterior of P_j given X_j is N(K_j X_j + k_j, H_j^-1); propagating the state
        covariance ``Sigma_{j+1} = (F + G K) Sigma (F + G K)^T + G H^-1 G^T`` from Sigma_0 = 0 gives
        ``tr A = sum_j tr[(Q + D K) Sigma_j (Q + D K)^T + D H^-1 D^T]`` (moments / g).
        Triangular solves with the Cholesky factors only.
        """
        st = self.stages
        Qs, T = self._Qs, self._T
        Sigma = np.zeros((st.n_states, st.n_states))
        tr = 0.0
        for j in range(st.n_stages):
            idx = self._idx[j]
            if idx.size:
                L = self._chol[j]
                K, Gj, Dj = self._K[j], self._G[j], self._D[j]
                C = Qs + Dj @ K
                # H^-1 = L^-T L^-1: W_D = L^-1 D^T gives tr(D H^-1 D^T) = ||W_D||_F^2
                WD = _lower_solve(L, Dj.T)
                tr += float(np.sum((C @ Sigma) * C)) + float(np.sum(WD * WD))
                # (F + G K) Sigma (F + G K)^T + G H^-1 G^T: F Sigma F^T plus one low-rank product
                # [U, G] [G^T; U^T + (K Sigma K^T + H^-1) G^T],  U = F Sigma K^T
                SKt = Sigma @ K.T
                U = T.left(SKt)
                Sigma = T.congruence(Sigma) + np.hstack([U, Gj]) @ np.vstack(
                    [Gj.T, U.T + (K @ SKt) @ Gj.T + _cho_solve(L, Gj.T)])
            else:
                tr += float(np.sum((Qs @ Sigma) * Qs))
                Sigma = T.congruence(Sigma)
            Sigma = 0.5 * (Sigma + Sigma.T)
        return tr


# ====================================================================== the static component
def static_component(loads, active) -> np.ndarray:
    """P_s: each axle's load averaged over its samples on the span (Eq. 3.87), (N, a), NaN off."""
    loads = np.asarray(loads, dtype=float)
    means = axle_means(loads, active)
    return np.where(active, means[None, :], np.nan)


def axle_means(loads, active) -> np.ndarray:
    """N_i = (1/NT_i) sum_j P_j[i] over the samples with axle i on the span (Eq. 3.87)."""
    active = np.asarray(active, dtype=bool)
    count = active.sum(axis=0)
    if np.any(count == 0):
        raise ValueError(f"axle(s) {np.flatnonzero(count == 0) + 1} are never on the span in the record")
    return np.where(active, loads, 0.0).sum(axis=0) / count


def _flat(loads, active):
    return np.asarray(loads)[np.asarray(active)]


@single_threaded
def updated_static_component(dp: TikhonovDP, moments, x0=None, tolerance: float = DPSettings.usc_tolerance,
        max_iterations: int = DPSettings.usc_max_iterations, initial=None,
        acceleration: str = DPSettings.usc_acceleration):
    """Regularisation with the updated static component (Figure 3.7, steps 1-8).

    Parameters
    ----------
    dp : TikhonovDP
        The recursion for the model and lambda.
    moments : (N, k) Z [N m].
    x0 : scaled initial state (default zero).
    tolerance : convergence on delta = ||P_k - P_{k-1}|| / ||P_k|| (step 8); defaults:
        :class:`~bwim.estimators.settings.DPSettings`.
    max_iterations : iterations of steps 3-8 before giving up.
    initial : (N, a) loads of step 1, if already computed (plain DP with the same lambda).
    acceleration : "anderson" or "none".
        Steps 3-7 map the static component (one number per axle) affinely to the next one; the
        plain iteration (``"none"``, Figure 3.7 as drawn) contracts by the largest eigenvalue of
        ``rho B^T (Phi^T Phi + rho I)^-1 B`` (B: constant loads), which approaches 1 for large
        lambda (hundreds of iterations).  ``"anderson"`` replaces step 7's average by Anderson
        mixing of the past averages (memory n_axles + 1); for an affine map of n_axles unknowns
        it lands on the same fixed point in about n_axles + 2 iterations.

    Returns
    -------
    loads, fitted : as :meth:`TikhonovDP.solve`.
    report : dict with ``iterations``, ``delta`` (final), ``deltas`` (history), ``converged``.
    """
    if acceleration not in USC_ACCELERATIONS:
        raise ValueError(f"usc acceleration must be 'anderson' or 'none', got {acceleration!r}")
    if isinstance(max_iterations, bool) or int(max_iterations) != max_iterations or max_iterations < 1:
        raise ValueError(f"usc_max_iterations must be a positive integer, got {max_iterations!r}")
    st = dp.stages
    z = np.asarray(moments, dtype=float)
    act = st.active
    # Steps 3-5 are affine in c: Z_s = Z_0 + sum_i c_i Z_i (Z_i the response to axle i's unit
    # load on its samples, Z_0 to X_0) and the DP is linear in the moments, so one simulation
    # and one solve per axle (and one of Z - Z_0) give every iteration's P_d and fit exactly.
    unit = [np.where(act & (np.arange(act.shape[1]) == i)[None, :], 1.0, 0.0) for i in range(act.shape[1])]
    z_unit = [st.simulate(u)[0] for u in unit]
    z_0 = st.simulate(np.zeros(act.shape), x0=x0)[0] if x0 is not None else np.zeros_like(z)
    if hasattr(dp, "solve_many"):                                 # one pass for every right-hand side
        *solved_unit, (p_0, f_0) = [sol[:2] for sol in dp.solve_many(z_unit + [z - z_0])]
    else:
        solved_unit = [dp.solve(zi)[:2] for zi in z_unit]
        p_0, f_0, _ = dp.solve(z - z_0)
    if initial is not None:
        loads = np.asarray(initial, dtype=float)
    elif x0 is None:
        loads = p_0                                               # step 1: the solve of Z itself
    else:
        loads, _, _ = dp.solve(z, x0=x0)                          # step 1
    c = axle_means(loads, act)                                    # step 2
    memory = act.shape[1] + 1
    hist_c, hist_f = [], []
    deltas = []
    converged = False
    it = 0
    fitted = None
    for it in range(1, int(max_iterations) + 1):
        p_s = np.where(act, c[None, :], np.nan)
        z_s = z_0 + sum(ci * zi for ci, zi in zip(c, z_unit))     # step 3 (X_0 response included)
        # steps 4-5: P_d, fit of the DP on Z_d = Z - Z_s (zero initial state)
        p_d = p_0 - sum(ci * pi for ci, (pi, _) in zip(c, solved_unit))
        fit_d = f_0 - sum(ci * fi for ci, (_, fi) in zip(c, solved_unit))
        new = p_s + p_d                                           # step 6
        delta = float(np.linalg.norm(_flat(new, act) - _flat(loads, act))
                      / max(np.linalg.norm(_flat(new, act)), 1e-300))
        deltas.append(delta)
        loads = new
        fitted = z_s + fit_d
        if delta < tolerance:                                     # step 8
            converged = True
            break
        tc = axle_means(loads, act)                               # step 7
        if acceleration == "anderson":
            f = tc - c
            hist_c.append(c.copy())
            hist_f.append(f)
            hist_c, hist_f = hist_c[-memory:], hist_f[-memory:]
            if len(hist_c) >= 2:
                dC = np.diff(np.array(hist_c), axis=0).T
                dF = np.diff(np.array(hist_f), axis=0).T
                gamma, *_ = np.linalg.lstsq(dF, f, rcond=None)
                c = c + f - (dC + dF) @ gamma
            else:
                c = tc
        else:
            c = tc
    report = {"iterations": it, "delta": deltas[-1], "deltas": deltas, "converged": converged,
              "acceleration": acceleration}
    return loads, fitted, report


def _constant_basis(active) -> np.ndarray:
    """Orthonormal basis of 'each axle's load constant over its samples' (N, a, a)."""
    active = np.asarray(active, dtype=bool)
    N, a = active.shape
    B = np.zeros((N, a, a))
    for i in range(a):
        c = active[:, i].sum()
        B[active[:, i], i, i] = 1.0 / math.sqrt(c)
    return B


@dataclass
class LambdaPoint:
    """One lambda of the grid: residual norm [N m], solution (semi)norm [N], tr A, GCV."""

    lam: float
    residual_norm: float
    solution_norm: float
    trace: float
    gcv: float


@single_threaded
def evaluate_lambda(model: StateSpaceModel, stages: Stages, moments, lam: float,
                    usc_fixed_point: bool, x0=None) -> LambdaPoint:
    """Residual, solution norm, influence trace and GCV for one lambda (plain or converged USC).

    ``model`` gives the lambda semantics (:meth:`StateSpaceModel.load_penalty`) and g, ``stages``
    the record's matrices, ``moments`` Z (N, k) [N m].

    For USC the converged fixed point ``P = (Phi^T Phi + rho (I - Pi))^-1 Phi^T Z`` comes in closed
    form from the plain solution and ``a`` sweeps for the constant loads (Woodbury); its influence
    trace is ``tr A + rho tr(W^-1 Y_Z^T Y_Z)`` with ``Y = (Phi^T Phi + rho I)^-1 B``,
    ``W = I - rho B^T Y``, ``Y_Z = Phi Y``.
    """
    g = model.moment_scale
    rho = model.load_penalty(lam)
    dp = TikhonovDP(stages, rho, g)
    z = np.asarray(moments, dtype=float)
    loads, fitted, _ = dp.solve(z, x0=x0)
    trace = dp.influence_trace()
    act = stages.active
    rho_i = dp._rho
    if usc_fixed_point:
        basis = _constant_basis(act)
        a = act.shape[1]
        Y = np.empty((dp.n_unknowns, a))
        YZ = np.empty((z.size, a))
        for i in range(a):
            yi, fi, _ = dp.solve(np.zeros_like(z), reference=basis[:, :, i] / rho_i)
            Y[:, i] = _flat(yi, act)
            YZ[:, i] = (fi / g).reshape(-1)
        Bf = np.stack([_flat(basis[:, :, i], act) for i in range(a)], axis=1)
        W = np.eye(a) - rho_i * (Bf.T @ Y)
        W = 0.5 * (W + W.T)
        if x0 is not None:
            z_free, _ = stages.simulate(np.zeros(act.shape), x0=x0)
            zz = (z - z_free) / g
        else:
            zz = z / g
        coef = np.linalg.solve(W, YZ.T @ zz.reshape(-1))
        loads_f = _flat(loads, act) + rho_i * (Y @ coef)
        fit_f = fitted / g + (rho_i * (YZ @ coef)).reshape(z.shape)
        trace = trace + rho_i * float(np.trace(np.linalg.solve(W, YZ.T @ YZ)))
        res = np.linalg.norm(z / g - fit_f) * g
        # seminorm ||(I - Pi) P||
        full = np.full(act.shape, np.nan)
        full[act] = loads_f
        dev = full - static_component(full, act)
        sol = float(np.linalg.norm(dev[act]))
    else:
        res = float(np.linalg.norm(z - fitted))
        sol = float(np.linalg.norm(_flat(loads, act)))
    n_z = z.size
    gcv = n_z * (res / g) ** 2 / (n_z - trace) ** 2
    return LambdaPoint(float(lam), float(res), sol, float(trace), float(gcv))


@single_threaded
def evaluate_lambda_grid(model: StateSpaceModel, stages: Stages, moments, lams, usc_fixed_point: bool,
                         x0=None, progress: str | None = None) -> list[LambdaPoint]:
    """:func:`evaluate_lambda` at every lambda of ``lams``, sharing what does not depend on lambda.

    While the stacked system ``Phi`` (:func:`stacked_system`, moments / g) and its Gram matrix fit
    in :data:`GRAM_GRID_MAX_BYTES`: one tridiagonal reduction of ``Phi^T Phi``
    (:class:`GramTikhonov`, which gives the formulas) makes every lambda an O(n_u) solve, the
    same numbers as :func:`evaluate_lambda` to ~1e-10 (``tests/test_dp.py``).  Larger problems:
    one :func:`evaluate_lambda` (the DP) per lambda.

    ``progress``: the message of :func:`bwim.progress.report` (None: silent).
    """
    lams = [float(v) for v in lams]
    factors = grid_factorisation(stages, model.moment_scale, usc_fixed_point)
    if factors is None:
        points = []
        for lam in lams:
            points.append(evaluate_lambda(model, stages, moments, lam, usc_fixed_point=usc_fixed_point, x0=x0))
            if progress:
                report(len(points), len(lams), progress)
        return points
    return factors.points(model, moments, lams, x0=x0, progress=progress)


def grid_factorisation(stages: Stages, moment_scale: float, usc: bool):
    """The factorisation that evaluates a lambda grid for this record: :class:`GramTikhonov` while
    it fits in :data:`GRAM_GRID_MAX_BYTES`, else None (the DP per lambda)."""
    if _gram_bytes(stages) <= GRAM_GRID_MAX_BYTES:
        return GramTikhonov(stages, moment_scale, usc)
    return None


GRAM_GRID_MAX_BYTES = 6e8
""":func:`evaluate_lambda_grid` takes the Gram path (:class:`GramTikhonov`) while the stacked
system and its Gram matrix fit in this many bytes (``8 (n_z n_u + n_u^2)``; the reference record
at 1 kHz, 5142 x 3000, needs 0.2 GB), and the DP per lambda beyond."""


def _gram_bytes(stages: Stages) -> float:
    n_u = float(stages.active.sum())
    return 8.0 * (stages.n_stages * stages.n_outputs * n_u + n_u * n_u)


def _causal_gram(Phi, stages: Stages, blocks: int = 8) -> np.ndarray:
    """``Phi^T Phi`` (lower triangle, Fortran order) using that a load acts only after it is applied.

    The columns of sample ``l`` are zero in the rows of samples before ``l`` (causality), so with
    the columns cut into ``blocks`` runs of samples, the block ``(a, b)`` (``a`` no later than
    ``b``) needs only the rows from ``b``'s first sample on: about half the flops of one ``dsyrk``
    over the whole system on the reference records.
    """
    k = stages.n_outputs
    ls = np.nonzero(stages.active)[0]                           # sample of each column (sample-major)
    n_u = ls.size
    cuts = np.unique(np.linspace(0, n_u, blocks + 1).astype(int))
    # a cut inside one sample's columns would put that sample in two blocks; move it to the sample's start
    cuts = np.unique([0] + [int(np.searchsorted(ls, ls[c], side="left")) for c in cuts[1:-1]] + [n_u])
    gram = np.zeros((n_u, n_u), order="F")
    for bi in range(len(cuts) - 1):
        b0, b1 = cuts[bi], cuts[bi + 1]
        r0 = int(ls[b0]) * k                                    # first row where block b can be nonzero
        Pb = Phi[r0:, b0:b1]
        # Phi.T is Fortran-ordered: dsyrk forms the diagonal block without a copy
        gram[b0:b1, b0:b1] = scipy.linalg.blas.dsyrk(1.0, np.asfortranarray(Pb.T), lower=1)
        if b0 > 0:
            gram[b0:b1, :b0] = Pb.T @ Phi[r0:, :b0]
    return gram


class GramTikhonov:
    """The lambda grid from one tridiagonal reduction of the Gram matrix ``Phi^T Phi``.

    ``Phi^T Phi = Q T Q^T`` (LAPACK's ``dsytrd``; ``T`` tridiagonal, ``Q`` kept as its
    reflectors) turns every lambda's solve ``(Phi^T Phi + rho I)^-1`` into a tridiagonal solve
    (``dptsv``, O(n_u)) in the basis of ``Q`` (Eq. 3.74's minimiser ``P = Q (T + rho I)^-1 Q^T
    Phi^T Z``), and the trace ``tr A = sum mu_i / (mu_i + rho)`` comes from the eigenvalues
    ``mu`` of ``T``.  USC's fixed point ``P_f = (Phi^T Phi + rho (I - B B^T))^-1 Phi^T Z`` (``B``
    the orthonormal constant loads, ``C = Q^T B``) by Woodbury: ``Y = (T + rho I)^-1 C``,
    ``W = I - rho C^T Y``; its trace ``tr A + rho tr(W^-1 Y^T T Y)``, as in
    :func:`evaluate_lambda`.

    Forming the Gram matrix squares the conditioning (its rounding is ``eps ||Phi||^2``), so each
    minimiser gets one step of iterative refinement against the system applied through ``Phi``
    (:meth:`refined`), and the residual is computed as ``Z - Phi P``, not from the normal
    equations (which cancel); the grid's numbers then agree with the DP's to ~1e-10 at every
    lambda of the default grid (``tests/test_dp.py``).  The cost is forming ``Phi^T Phi`` (by
    causal blocks, :func:`_causal_gram`) and reducing it, ~``n_z n_u^2 / 2 + 4/3 n_u^3`` flop
    once, against the DP's Riccati and trace passes (``O(N n^2)`` each) for every lambda of the
    grid.  :meth:`solver` solves at one rho from the same factors.
    """

    @single_threaded
    def __init__(self, stages: Stages, moment_scale: float, usc: bool):
        self.stages = stages
        self.g = float(moment_scale)
        self.usc = bool(usc)
        act = stages.active
        self.Phi = _stacked_by_impulse_responses(stages) / self.g
        n_u = self.Phi.shape[1]
        gram = _causal_gram(self.Phi, stages)
        lwork = int(scipy.linalg.lapack.dsytrd_lwork(n_u, lower=1)[0])
        c, d, e, tau, info = scipy.linalg.lapack.dsytrd(gram, lower=1, lwork=max(lwork, 1), overwrite_a=1)
        if info != 0:
            raise SolveError(f"Gram grid: the tridiagonal reduction failed (LAPACK info {info})", "lapack")
        # Q = diag(1, Q') with Q' the QR-style reflectors stored below the subdiagonal (as dormtr uses them)
        self._h, self._tau = c[1:, :-1], tau
        self.d, self.e = d, e
        self.mu = scipy.linalg.eigvalsh_tridiagonal(d, e)
        self.n_static = 0
        if usc:
            self.n_static = a = act.shape[1]
            basis = _constant_basis(act)
            self.C = self._qt(np.stack([_flat(basis[:, :, i], act) for i in range(a)], axis=1))

    def _apply(self, trans, X):
        X = np.array(X, dtype=float, order="F")
        if self._h.shape[0] == 0:
            return X
        sub = X[1:]
        work = _ormqr("L", trans, self._h, self._tau, sub, -1)[1]
        out, _, info = _ormqr("L", trans, self._h, self._tau, sub, max(int(work[0]), 1))
        if info != 0:
            raise SolveError(f"Gram grid: applying the reflectors failed (LAPACK info {info})", "lapack")
        X[1:] = out
        return X

    def _qt(self, X):
        """Q^T X."""
        return self._apply("T", X)

    def _q(self, X):
        """Q X."""
        return self._apply("N", X)

    def _tri_solve(self, rho, B):
        """(T + rho I)^-1 B."""
        _, _, x, info = scipy.linalg.lapack.dptsv(self.d + rho, self.e, B)
        if info != 0:
            raise SolveError(f"Gram grid: T + rho I is not positive definite at rho = {rho:g} "
                             f"(LAPACK info {info})", "not_pd")
        return x

    def _solve_q(self, rho, X):
        """``(T + rho I)^-1 X``, or for USC ``(T + rho (I - C C^T))^-1 X`` by Woodbury (the basis of Q)."""
        Y0 = self._tri_solve(rho, X)
        if not self.usc:
            return Y0
        Y = self._tri_solve(rho, self.C)
        W = np.eye(self.n_static) - rho * (self.C.T @ Y)
        return Y0 + rho * (Y @ np.linalg.solve(0.5 * (W + W.T), self.C.T @ Y0))

    def _dev_q(self, Xq):
        """``(I - C C^T) X`` in the basis of Q (C has orthonormal columns)."""
        return Xq - self.C @ (self.C.T @ Xq)

    def refined(self, rhos, B):
        """The minimisers (n_u x r) for the normal equations' right-hand sides ``B = Phi^T Z``, one
        rho a column, by the factors and one step of iterative refinement against the system
        applied through ``Phi`` (not the Gram matrix, whose rounding is ``eps ||Phi||^2``), so
        that the residuals and seminorms have the DP's accuracy.  Returns ``P`` and ``Q^T P``."""
        Bq = self._qt(B)
        Pq = np.column_stack([self._solve_q(r, Bq[:, i]) for i, r in enumerate(rhos)])
        P = self._q(Pq)
        penalty_q = (self._dev_q(Pq) if self.usc else Pq) * rhos[None, :]
        Gq = self._qt(B - self.Phi.T @ (self.Phi @ P)) - penalty_q
        Pq = Pq + np.column_stack([self._solve_q(r, Gq[:, i]) for i, r in enumerate(rhos)])
        return self._q(Pq), Pq

    def plain(self, rho, B):
        """``(Phi^T Phi + rho I)^-1 B`` (n_u x r), refined once like :meth:`refined` (the plain
        Tikhonov solve, also for USC's steps)."""
        P = self._q(self._tri_solve(rho, self._qt(B)))
        G = B - self.Phi.T @ (self.Phi @ P) - rho * P
        return P + self._q(self._tri_solve(rho, self._qt(G)))

    def points(self, model: StateSpaceModel, moments, lams, x0=None, progress: str | None = None):
        """:class:`LambdaPoint` at every lambda: the traces from the eigenvalues of T, the norms from
        the refined minimisers (:meth:`refined`), the residuals computed as ``Z - Phi P``."""
        g, st = self.g, self.stages
        z = np.asarray(moments, dtype=float)
        if x0 is not None:
            z = z - st.simulate(np.zeros(st.active.shape), x0=x0)[0]
        z = z.reshape(-1) / g
        n_z = z.size
        rhos = np.array([model.load_penalty(lam) / g**2 for lam in lams])
        b = self.Phi.T @ z
        P, Pq = self.refined(rhos, np.repeat(b[:, None], rhos.size, axis=1))
        R = z[:, None] - self.Phi @ P
        dev = self._dev_q(Pq) if self.usc else P
        points = []
        for i, (lam, rho) in enumerate(zip(lams, rhos)):
            trace = float(np.sum(self.mu / (self.mu + rho)))
            if self.usc:
                # tr A + rho tr(W^-1 Y^T T Y), Y = (T + rho I)^-1 C (evaluate_lambda's Woodbury term)
                Y = self._tri_solve(rho, self.C)
                W = np.eye(self.n_static) - rho * (self.C.T @ Y)
                YtTY = self.C.T @ Y - rho * (Y.T @ Y)       # Y^T T Y, as (T + rho I) Y = C
                trace += rho * float(np.trace(np.linalg.solve(0.5 * (W + W.T), 0.5 * (YtTY + YtTY.T))))
            res = float(np.linalg.norm(R[:, i])) * g
            sol = float(np.linalg.norm(dev[:, i]))
            gcv = n_z * (res / g) ** 2 / (n_z - trace) ** 2
            points.append(LambdaPoint(float(lam), res, sol, trace, float(gcv)))
            if progress:
                report(len(points), len(lams), progress)
        return points

    def solver(self, rho: float) -> "_GramSolve":
        """The plain Tikhonov solve at ``rho`` [m^2] from the same factors, with
        :meth:`TikhonovDP.solve`'s signature (for a zero initial state)."""
        return _GramSolve(self, rho)


class _GramSolve:
    """``(Phi^T Phi + rho I)^-1 Phi^T Z`` from :class:`GramTikhonov`'s factors (one rho)."""

    def __init__(self, gram: GramTikhonov, rho: float):
        if not (math.isfinite(rho) and rho > 0):
            raise ValueError(f"rho (the load penalty) must be a positive number, got {rho!r}")
        self.gram = gram
        self.stages = gram.stages
        self.g = gram.g
        self.rho = float(rho)
        self._rho = self.rho / self.g**2

    @single_threaded
    def solve(self, moments, reference=None, x0=None):
        """As :meth:`TikhonovDP.solve` (``reference`` and ``x0`` not supported; states None)."""
        if reference is not None or x0 is not None:
            raise ValueError("the Gram solve takes no reference loads or initial state")
        return self.solve_many([moments])[0]

    @single_threaded
    def solve_many(self, moments_list):
        """:meth:`solve` for several moments (N, k) at once: a list of (loads, fitted, None)."""
        gr, st = self.gram, self.stages
        Y = np.stack([np.asarray(m, dtype=float).reshape(-1) for m in moments_list], axis=1) / self.g
        P = gr.plain(self._rho, gr.Phi.T @ Y)
        fitted = (gr.Phi @ P) * self.g
        out = []
        for i in range(P.shape[1]):
            loads = np.full(st.active.shape, np.nan)
            loads[st.active] = P[:, i]
            out.append((loads, fitted[:, i].reshape(st.n_stages, st.n_outputs), None))
        return out


def _stacked_by_impulse_responses(stages: Stages) -> np.ndarray:
    """:func:`stacked_system` from the impulse responses ``Q F^tau`` and one product with all G_l."""
    N, k, n = stages.n_stages, stages.n_outputs, stages.n_states
    act = stages.active
    T = _Transition(stages.F, stages.F_blocks)
    Y = np.empty((N, k, n))                                  # Y[tau] = Q F^tau
    Y[0] = stages.Q
    if T.blocks is None:
        for tau in range(1, N):
            Y[tau] = Y[tau - 1] @ stages.F
    else:                                                    # [Y1, Y2] F = [Y1 A + Y2 C, Y1 B + Y2 D]
        a, b, c, d = T.blocks
        m = T.m
        for tau in range(1, N):
            y1, y2 = Y[tau - 1, :, :m], Y[tau - 1, :, m:]
            Y[tau, :, :m] = a * y1 + c * y2
            Y[tau, :, m:] = b * y1 + d * y2
    # Y_tau G_c for every lag and unknown c in one product, then each sample's columns shifted
    # down to start below it: Phi[j, :, c] = Y[j - l_c - 1] G_c (zero for j < l_c, D at j = l_c)
    ls, axles = np.nonzero(act)                             # sample-major, the columns' order
    n_u = ls.size
    Gall = np.empty((n, n_u))
    for l in np.unique(ls):
        sel = ls == l
        Gall[:, sel] = stages.G[l][:, axles[sel]]
    YG = (Y.reshape(N * k, n) @ Gall).reshape(N, k, n_u)
    Phi = np.zeros((N, k, n_u))
    for l in np.unique(ls):
        sel = np.flatnonzero(ls == l)
        cols = slice(sel[0], sel[-1] + 1)                    # one sample's columns are adjacent
        Phi[l + 1:, :, cols] = YG[:N - l - 1, :, cols]
        Phi[l, :, cols] = stages.D[l][:, axles[sel]]
    return Phi.reshape(N * k, -1)


def lcurve_corner(lams, residual_norms, solution_norms) -> tuple[float, np.ndarray]:
    """Lambda at the L-curve's corner: maximum curvature of (log ||r||, log ||P||) vs log lambda.

    The curve is interpolated by cubic splines in t = log10(lambda) and the signed curvature
    ``(x' y'' - x'' y') / (x'^2 + y'^2)^1.5`` (positive where the curve turns from falling to
    flat as lambda grows) is maximised on a fine grid of the interior.  Returns the lambda and
    the curvature at the grid points.
    """
    t = np.log10(np.asarray(lams, dtype=float))
    x = np.log10(np.asarray(residual_norms, dtype=float))
    y = np.log10(np.asarray(solution_norms, dtype=float))
    if t.size < 5:
        raise ValueError(f"lambda grid: the L-curve needs at least 5 values, got {t.size}")
    sx, sy = CubicSpline(t, x), CubicSpline(t, y)

    def kappa(tt):
        x1, x2, y1, y2 = sx(tt, 1), sx(tt, 2), sy(tt, 1), sy(tt, 2)
        return (x1 * y2 - x2 * y1) / np.maximum((x1**2 + y1**2) ** 1.5, 1e-300)

    fine = np.linspace(t[1], t[-2], 20 * t.size)
    k = kappa(fine)
    return float(10 ** fine[int(np.argmax(k))]), kappa(t)


# ====================================================================== dense reference
@single_threaded
def stacked_system(stages: Stages):
    """Phi with Z_stacked = Phi P_stacked for X_0 = 0: the whole record as one dense system.

    Rows are (sample j, sensor) in C order, columns the active loads in the order of
    ``stages.active`` flattened (sample-major).  Block (j, l) is Q F^(j-1-l) G_l for l < j and
    D_j for l = j.  For checks and benchmarks: O(N^2 n^2) to build.
    """
    N, k, n = stages.n_stages, stages.n_outputs, stages.n_states
    act = stages.active
    col_of = -np.ones(act.shape, dtype=int)
    col_of[act] = np.arange(int(act.sum()))
    Phi = np.zeros((N * k, int(act.sum())))
    for l in range(N):
        idx = np.flatnonzero(act[l])
        if idx.size == 0:
            continue
        cols = col_of[l, idx]
        Phi[l * k:(l + 1) * k, cols] = stages.D[l][:, idx]
        X = stages.G[l][:, idx]
        for j in range(l + 1, N):
            Phi[j * k:(j + 1) * k, cols] = stages.Q @ X
            X = stages.F @ X
    return Phi


def solve_dense(Phi, moments, rho: float, moment_scale: float = 1.0):
    """min ||Z - Phi P||^2 + rho ||P||^2 by least squares on [Phi; sqrt(rho) I] (moments / g)."""
    g = moment_scale
    z = np.asarray(moments, dtype=float).reshape(-1) / g
    A = np.vstack([Phi / g, math.sqrt(rho) / g * np.eye(Phi.shape[1])])
    b = np.concatenate([z, np.zeros(Phi.shape[1])])
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    return sol


def gaussian_prior_loads(Phi, moments, noise_variance, prior_covariance, static_basis):
    """Posterior mean of the loads for a Gaussian prior on their dynamic part (dense; for bounds).

    The model ``Z = Phi P + e``, ``e ~ N(0, diag(noise_variance))`` (one variance per stacked
    row [N^2 m^2]), ``P = B c + P_d`` with the static part ``c`` unpenalised (a flat prior; ``B``
    = ``static_basis``, (n_unknowns, n_c), e.g. one column of ones per axle) and the dynamic part
    ``P_d ~ N(0, C)`` (``prior_covariance`` [N^2]).  With ``S = Phi C Phi^T + diag(noise)``::

        c   = (B^T Phi^T S^-1 Phi B)^-1 B^T Phi^T S^-1 Z     (generalised least squares)
        P_d = C Phi^T S^-1 (Z - Phi B c),    P = B c + P_d

    For ``C = sigma^2 I`` and equal noise ``s^2`` this is DP+USC's fixed point with
    ``rho = s^2 / sigma^2``: the USC penalty ``rho ||(I - Pi) P||^2`` is ``rho ||P_d||^2``
    minimised over c.  Other C show what a different regularisation (a smoothness or spectral
    prior) could extract from the same record; ``scripts/two_forces_bound.py`` uses it so.
    O(n_z^3): for checks and studies, not for long records.
    """
    Phi = np.asarray(Phi, dtype=float)
    z = np.asarray(moments, dtype=float).reshape(-1)
    noise = np.broadcast_to(np.asarray(noise_variance, dtype=float), z.shape)
    C = np.asarray(prior_covariance, dtype=float)
    B = np.asarray(static_basis, dtype=float)
    n = Phi.shape[1]
    if Phi.shape[0] != z.size:
        raise ValueError(f"gaussian_prior_loads: Phi has {Phi.shape[0]} rows, moments {z.size} values")
    if C.shape != (n, n) or B.ndim != 2 or B.shape[0] != n:
        raise ValueError(f"gaussian_prior_loads: prior_covariance must be ({n}, {n}) and static_basis "
                         f"({n}, n_c); got {C.shape} and {B.shape}")
    if not np.all(noise > 0):
        raise ValueError("gaussian_prior_loads: noise_variance must be positive")
    S = Phi @ C @ Phi.T + np.diag(noise)
    cho = scipy.linalg.cho_factor(S)
    PB = Phi @ B
    SiPB = scipy.linalg.cho_solve(cho, PB)
    c = np.linalg.solve(PB.T @ SiPB, SiPB.T @ z)
    p_d = C @ (Phi.T @ scipy.linalg.cho_solve(cho, z - PB @ c))
    return B @ c + p_d


def harmonic_prior_covariance(forces, times, axle) -> np.ndarray:
    """Covariance [N^2] of prescribed forces' harmonic parts, for :func:`gaussian_prior_loads`.

    ``forces``: :class:`bwim.model.vehicle.MovingForce` (their ``harmonics``: amplitude A [N],
    frequency f [Hz], phase phi [rad]); ``times`` [s] and ``axle`` (index into ``forces``) of
    each unknown.  Each frequency gets a random phase shared by all forces (their phase
    *differences* kept), so ``Cov(f_a(t), f_b(s)) = sum_f A_af A_bf / 2 cos(2 pi f (t - s) +
    phi_af - phi_bf)``: the prior of someone who knows the loads' spectrum but not their timing.
    An oracle, to bound what a record allows (``scripts/two_forces_bound.py``).
    """
    times = np.asarray(times, dtype=float)
    axle = np.asarray(axle, dtype=int)
    if times.ndim != 1 or axle.shape != times.shape:
        raise ValueError(f"harmonic_prior_covariance: times and axle must be 1-D of one length, got "
                         f"{times.shape} and {axle.shape}")
    if axle.size and (axle.min() < 0 or axle.max() >= len(forces)):
        raise ValueError(f"harmonic_prior_covariance: axle indices must lie in 0..{len(forces) - 1}, "
                         f"got {axle.min()}..{axle.max()}")
    dt = times[:, None] - times[None, :]
    C = np.zeros(dt.shape)
    for a, fa in enumerate(forces):
        for b, fb in enumerate(forces):
            block = (axle[:, None] == a) & (axle[None, :] == b)
            for amp_a, freq_a, ph_a in fa.harmonics:
                for amp_b, freq_b, ph_b in fb.harmonics:
                    if freq_a == freq_b:
                        C += block * (0.5 * amp_a * amp_b * np.cos(2 * np.pi * freq_a * dt + ph_a - ph_b))
    return C


# ====================================================================== the estimator
def select_lambda(model: StateSpaceModel, stages: Stages, moments, settings: MethodTwoSettings,
                  usc_fixed_point: bool) -> LambdaSelection:
    """The lambda of ``settings.regularization``: as given, or chosen over ``settings.lambda_grid``
    by GCV (its minimum) or the L-curve (its corner), each lambda's numbers those of
    :func:`evaluate_lambda` on the whole record (USC's fixed point when ``usc_fixed_point``), the
    whole grid at once by :func:`evaluate_lambda_grid`, with the report of the choice (grid, GCV
    values, norms, traces, time)."""
    return _select_lambda(model, stages, moments, settings, usc_fixed_point)[0]


def _select_lambda(model, stages, moments, settings, usc_fixed_point):
    """:func:`select_lambda` and the factorisation it used (:func:`grid_factorisation`; None: the
    DP per lambda)."""
    t0 = time.perf_counter()
    rule = settings.regularization
    if not isinstance(rule, str):
        return LambdaSelection(rule="given", chosen=float(rule), time_s=0.0), None
    grid = np.asarray(settings.lambda_grid, dtype=float)
    progress = f"{rule} over the lambda grid"
    factors = grid_factorisation(stages, model.moment_scale, usc_fixed_point)
    if factors is None:
        points = evaluate_lambda_grid(model, stages, moments, grid, usc_fixed_point, progress=progress)
    else:
        points = factors.points(model, moments, grid, progress=progress)
    if rule == "gcv":
        lam = points[int(np.argmin([p.gcv for p in points]))].lam
    else:
        lam, _ = lcurve_corner(grid, [p.residual_norm for p in points], [p.solution_norm for p in points])
    return LambdaSelection(rule=rule, chosen=float(lam), grid=tuple(grid.tolist()),
                           gcv=tuple(p.gcv for p in points),
                           residual_norms=tuple(p.residual_norm for p in points),
                           solution_norms=tuple(p.solution_norm for p in points),
                           traces=tuple(p.trace for p in points), time_s=time.perf_counter() - t0), factors


@single_threaded
def identify_dp(problem, record, usc: bool = True, settings: DPSettings | None = None, **options) -> Estimate:
    """Identify time-varying axle loads by DP (and USC) from a record's measured moments.

    When lambda is chosen over a grid by a factorisation (:func:`evaluate_lambda_grid`), the
    solves at the chosen lambda use it too (:class:`GramTikhonov`; the same minimiser), otherwise
    the Riccati recursion (:class:`TikhonovDP`).

    Parameters
    ----------
    problem : Problem
        Bridge, sensors, axle geometry, speed and entry time (axle positions
        ``x_i(t) = v (t - entry_time) - offset_i``), and its ``[identification]`` settings.
    record : Record
        ``t`` [s] (uniformly sampled) and ``measured_moments`` (N, k) [N m].
    usc : bool
        True: DP+USC (Figure 3.7); False: plain Tikhonov DP (Eqs. 3.76-3.85).
    settings : DPSettings, optional
        Default: the problem's (:func:`bwim.estimators.settings.settings_for`).
    **options
        Fields of :class:`~bwim.estimators.settings.DPSettings` in place of the settings' values:

        * ``regularization``: the dimensionless lambda (:meth:`StateSpaceModel.load_penalty`), or
          "gcv" / "lcurve" over ``lambda_grid``;
        * ``modes``: 0, all FE DOFs; m, the first m modes;
        * ``coordinates``: with ``modes = 0``, all FE DOFs as all n_dof modes ("modal": an exact
          change of basis; F is four diagonal blocks and the DP's products cost O(n^2) instead
          of O(n^3)) or as the nodal ``[R; R']``; same answers to round-off;
        * ``usc_tolerance``, ``usc_max_iterations``, ``usc_acceleration``: step 8's tolerance on
          delta, the iteration cap, and "anderson" or "none" (the plain iteration of Figure 3.7),
          see :func:`updated_static_component`;
        * ``static_correction``: modal model, static flexibility of the discarded modes in the
          feedthrough;
        * ``load_position``: where the load held over [t_j, t_{j+1}) acts: at the axle positions
          at t_j + h/2 ("midpoint") or at t_j ("start").  Measured on
          ``problems/two_moving_forces.toml`` at 200 Hz, "start" puts the load v h/2 behind where
          it is (0.1 m at 40 m/s): the model's moments are then 1.1 % off the forward model's
          instead of 0.23 %, and the front/rear split of the static weights ~5 % off instead of
          < 0.5 %.  Either way ``P_j`` stands for the load over [t_j, t_{j+1}); ``loads`` gives
          the force at t_j from it (:func:`loads_at_samples`).

    Returns
    -------
    Estimate
        ``loads`` (N, a) [N] at the record's sample times (:func:`bwim.model.statespace.loads_at_samples`
        of the interval loads P_j; NaN while axle i is off the span), ``axle_weights`` by
        Eq. 3.87 of the P_j, ``fitted_moments``, the ``lambda_selection`` and (DP+USC) ``usc``
        reports, and ``details`` with ``rho_m2``, ``modes``, ``n_states``, ...

    Raises
    ------
    ValueError
        Bad settings or record (before any solve).
    SolveError
        USC did not converge within ``usc_max_iterations``.
    """
    t_start = time.perf_counter()
    settings = resolve("dp-usc" if usc else "dp", problem, settings, options)
    tol, max_it = settings.usc_tolerance, settings.usc_max_iterations

    rm = record_model(problem, record, settings)
    model, stages, t, z = rm.model, rm.stages, rm.t, rm.z
    details = rm.info(settings)
    selection, factors = _select_lambda(model, stages, z, settings, usc_fixed_point=usc)
    lam = selection.chosen

    t_solve = time.perf_counter()
    rho = model.load_penalty(lam)
    # the grid's factorisation solves at the chosen lambda too (the same minimiser as the DP's)
    dp = TikhonovDP(stages, rho, model.moment_scale) if factors is None else factors.solver(rho)
    if not usc:
        loads, fitted, _ = dp.solve(z)
    iterations = 1
    status = "solved"
    report = None
    if usc:
        loads, fitted, rep = updated_static_component(dp, z, tolerance=tol, max_iterations=max_it,
                                                      acceleration=settings.usc_acceleration)
        iterations = rep["iterations"]
        report = USCReport(iterations=rep["iterations"], delta=rep["delta"], converged=rep["converged"],
                           tolerance=tol, acceleration=settings.usc_acceleration, deltas=tuple(rep["deltas"]))
        if not rep["converged"]:
            raise SolveError(f"DP+USC: delta = {rep['delta']:.3g} after {iterations} iterations "
                             f"(tolerance {tol:g}) at lambda = {lam:g}", "max_iterations")
        status = "converged"
    solve_time = time.perf_counter() - t_solve
    weights = axle_means(loads, stages.active)
    details.update({"rho_m2": float(rho), "solve_time_s": solve_time,
                    "samples_on_span": stages.active.sum(axis=0).tolist()})
    return Estimate(method="dp-usc" if usc else "dp", axle_weights=weights,
                    solver_report=SolverReport(name="dp-riccati", status=status, success=True,
                                               iterations=iterations, time_s=solve_time),
                    time_s=time.perf_counter() - t_start, t=t,
                    loads=loads_at_samples(loads, stages.active), interval_loads=loads,
                    fitted_moments=fitted, lambda_selection=selection, usc=report, details=details)
