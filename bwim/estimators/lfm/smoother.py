"""Kalman filter, smoother and prediction-error log-likelihood of the augmented model.

The filter (Sarkka, *Bayesian Filtering and Smoothing*, 2013, ch. 4; Eqs. 4.20-4.21) with the
covariance update in Joseph form ``P = (I - K C) P^- (I - K C)^T + K R K^T`` and every covariance
symmetrised, so it stays symmetric and positive semi-definite over long records; the innovation
covariance ``S_j = C_j P^-_j C_j^T + R`` (k x k) is the only matrix factorised (Cholesky).

The log-likelihood is the prediction-error decomposition (Sarkka 2013, Eq. 12.8)::

    log p(Z) = -1/2 sum_j [ log det(2 pi S_j) + e_j^T S_j^-1 e_j ],   e_j = Z_j - C_j x^-_j

The smoother is the Rauch-Tung-Striebel smoother in its modified Bryson-Frazier form (Bierman,
1977): the same smoothed means and covariances, computed from the filter's innovations by a
backward adjoint recursion ``lam_j = -C_j^T S_j^-1 e_j + (I - K_j C_j)^T A_j^T lam_{j+1}``,
``x^s_j = x^-_j - P^-_j lam_j`` (and likewise Lambda for the covariances), without inverting the
predicted covariance.  That matters here: the bridge starts at rest (no uncertainty) and its
state is a deterministic function of the loads, so ``P^-_j`` is singular and the textbook RTS
gain ``P A^T (P^-)^-1`` does not exist.
"""
from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np
import scipy.linalg

from bwim.estimate import SolveError

_potrf = scipy.linalg.lapack.dpotrf
_trtri = scipy.linalg.lapack.dtrtri


@dataclass(frozen=True)
class FilterResult:
    """The filter's pass: predicted means/covariances, innovations, gains, the log-likelihood."""

    x_pred: np.ndarray      # (N, n)
    P_pred: np.ndarray      # (N, n, n)
    x_filt: np.ndarray      # (N, n)
    P_filt: np.ndarray      # (N, n, n)
    innovations: np.ndarray  # (N, k)
    S_chol: np.ndarray      # (N, k, k) lower Cholesky factors of S_j
    gains: np.ndarray       # (N, n, k)
    loglik: float


def kalman_filter(A, C, Qp, R, z, x0, P0) -> FilterResult:
    """The Kalman filter over the record (module docstring).

    Parameters
    ----------
    A : (N, n, n) x_{j+1} = A_j x_j + w_j.  C : (N, k, n) z_j = C_j x_j + v_j.
    Qp : (n, n) Cov w_j.  R : (k,) or (k, k) Cov v_j.  z : (N, k).  x0, P0 : prior of x_0.
    """
    A, C, z = np.asarray(A, float), np.asarray(C, float), np.asarray(z, float)
    N, k, n = C.shape
    Rm = np.diag(R) if np.ndim(R) == 1 else np.asarray(R, float)
    xp = np.empty((N, n))
    Pp = np.empty((N, n, n))
    xf = np.empty((N, n))
    Pf = np.empty((N, n, n))
    E = np.empty((N, k))
    Ls = np.empty((N, k, k))
    Ks = np.empty((N, n, k))
    x, P = np.asarray(x0, float).copy(), np.asarray(P0, float).copy()
    I = np.eye(n)
    ll = -0.5 * N * k * math.log(2 * math.pi)
    for j in range(N):
        xp[j], Pp[j] = x, P
        Cj = C[j]
        e = z[j] - Cj @ x
        PCt = P @ Cj.T
        S = Cj @ PCt + Rm
        S = 0.5 * (S + S.T)
        L, info = _potrf(S, lower=1, clean=1)
        if info != 0:
            raise SolveError(f"LFM: innovation covariance not positive definite at sample {j}", "not_pd")
        Li = _trtri(L, lower=1)[0]           # L^-1 of a k x k factor: cheaper than k-column solves
        K = (PCt @ Li.T) @ Li
        x = x + K @ e
        IKC = I - K @ Cj
        P = IKC @ P @ IKC.T + K @ Rm @ K.T
        P = 0.5 * (P + P.T)
        y = Li @ e
        ll -= float(np.log(np.diag(L)).sum() + 0.5 * y @ y)
        xf[j], Pf[j], E[j], Ls[j], Ks[j] = x, P, e, L, K
        x = A[j] @ x
        P = A[j] @ P @ A[j].T + Qp
        P = 0.5 * (P + P.T)
    return FilterResult(xp, Pp, xf, Pf, E, Ls, Ks, ll)


def smoother(A, C, f: FilterResult, covariances: bool = True):
    """Smoothed means (N, n) and covariances (N, n, n) (or None) from the filter's pass
    (modified Bryson-Frazier, module docstring)."""
    N, k, n = C.shape
    lam = np.zeros(n)
    Lam = np.zeros((n, n))
    xs = np.empty((N, n))
    Ps = np.empty((N, n, n)) if covariances else None
    I = np.eye(n)
    for j in range(N - 1, -1, -1):
        Cj, L, K = C[j], f.S_chol[j], f.gains[j]
        if j < N - 1:
            lam_hat = A[j].T @ lam
            Lam_hat = A[j].T @ Lam @ A[j] if covariances else None
        else:
            lam_hat = np.zeros(n)
            Lam_hat = np.zeros((n, n))
        IKC = I - K @ Cj
        Li = _trtri(L, lower=1)[0]
        W = Li @ Cj                                                   # L^-1 C: C^T S^-1 C = W^T W
        Sie = Li.T @ (Li @ f.innovations[j])
        lam = -Cj.T @ Sie + IKC.T @ lam_hat
        xs[j] = f.x_pred[j] - f.P_pred[j] @ lam
        if covariances:
            Lam = W.T @ W + IKC.T @ Lam_hat @ IKC
            Lam = 0.5 * (Lam + Lam.T)
            Pj = f.P_pred[j]
            Ps[j] = Pj - Pj @ Lam @ Pj
            Ps[j] = 0.5 * (Ps[j] + Ps[j].T)
    return xs, Ps


def smoothed_means(A, C, f: FilterResult, Z) -> np.ndarray:
    """Smoothed means (N, n, S) of S other records ``Z`` (N, k, S) of the same model.

    The gains, innovation covariances and predicted covariances of a linear-Gaussian filter do not
    depend on the data, so the filter's pass ``f`` of one record serves every record of the same
    model and prior: only the innovations are recomputed (a batch of records in one sweep; the
    prior mean ``f.x_pred[0]`` is the same for all).  Equal to :func:`smoother` record by record.
    """
    A, C, Z = np.asarray(A, float), np.asarray(C, float), np.asarray(Z, float)
    N, k, n = C.shape
    S = Z.shape[2]
    x = np.repeat(f.x_pred[0][:, None], S, axis=1)
    E = np.empty((N, k, S))
    xp = np.empty((N, n, S))
    for j in range(N):
        xp[j] = x
        E[j] = Z[j] - C[j] @ x
        x = x + f.gains[j] @ E[j]
        if j < N - 1:
            x = A[j] @ x
    xs = np.empty((N, n, S))
    lam = np.zeros((n, S))
    I = np.eye(n)
    for j in range(N - 1, -1, -1):
        Cj, L, K = C[j], f.S_chol[j], f.gains[j]
        lam_hat = A[j].T @ lam if j < N - 1 else np.zeros((n, S))
        lam = -Cj.T @ scipy.linalg.cho_solve((L, True), E[j]) + (I - K @ Cj).T @ lam_hat
        xs[j] = xp[j] - f.P_pred[j] @ lam
    return xs
