"""The latent force model as a moving-horizon estimator: one window's least-squares problem.

The window ``[s, e)`` of the augmented model (:mod:`bwim.estimators.lfm.augmented`) estimates its
states from the window's measurements, the load prior in the window cost and the exact arrival
cost: the filter's prediction ``x^-_s, P^-_s`` (:func:`bwim.estimators.lfm.smoother.kalman_filter`),
the Gaussian summary of every measurement before ``s`` (Rao, Rawlings & Lee 2001; Rawlings, Mayne
& Diehl 2017, Sec. 4.3: for a linear-Gaussian model the filter's covariance is the exact arrival
cost).  The unknowns are whitened so that singular covariances need no inverse (the bridge starts
at rest, the weights are constant, only the load states are driven)::

    x_s = x^-_s + S_a u,    x_(j+1) = A_j x_j + S_q v_j,    S_a S_a^T = P^-_s,  S_q S_q^T = Q

    min_(u, v)  |u|^2 + sum_j |v_j|^2 + sum_(j in [s, e)) |R^-1/2 (Z_j - C_j x_j)|^2

(the prior of ``w_j = S_q v_j`` is the load prior's process noise, Van Loan's ``Q``, Eq. 3.73's
process model with the dynamic loads as states).  The minimiser is the posterior mean of the
window's states given ``Z_0 .. Z_(e-1)``: over the whole record (``s = 0``, ``e = N``, the arrival
cost then the prior ``x_0, P_0``) the smoother's means, and over any window those of the smoother
of the record cut at ``e``; its last state is the filter's.  Dense least squares: a teaching and
checking form, for windows of a few hundred samples.
"""
from __future__ import annotations

import numpy as np

from bwim.estimators.lfm.smoother import FilterResult


def _sqrt_psd(M: np.ndarray, rtol: float = 1e-12) -> np.ndarray:
    """S with S S^T = M (the range of a symmetric positive semi-definite M; columns dropped where
    M has no variance)."""
    w, V = np.linalg.eigh(0.5 * (M + M.T))
    keep = w > rtol * max(float(w.max()), 0.0)
    return V[:, keep] * np.sqrt(w[keep])


def window_estimate(A, C, Qp, R, z, f: FilterResult, start: int, end: int) -> np.ndarray:
    """The window ``[start, end)``'s posterior means of the states (end - start, n) (module docstring).

    Parameters
    ----------
    A, C, Qp, R, z : the augmented model and the record (as :func:`~bwim.estimators.lfm.smoother.kalman_filter`).
    f : the filter's pass over the record (its ``x_pred[start]``, ``P_pred[start]`` are the arrival cost).
    start, end : the window, 0 <= start < end <= N.
    """
    A, C, z = np.asarray(A, float), np.asarray(C, float), np.asarray(z, float)
    N, k, n = C.shape
    if not 0 <= start < end <= N:
        raise ValueError(f"window_estimate: the window [{start}, {end}) must lie in [0, {N})")
    W = end - start
    Sa = _sqrt_psd(f.P_pred[start])
    Sq = _sqrt_psd(np.asarray(Qp, float))
    ra, rq = Sa.shape[1], Sq.shape[1]
    m = ra + rq * (W - 1)
    r_inv = 1.0 / np.sqrt(np.broadcast_to(np.asarray(R, float), (k,)))
    # x_j = c_j + Phi_j theta, theta = [u, v_start .. v_(end-2)]
    Phi = np.zeros((W, n, m))
    c = np.zeros((W, n))
    c[0] = f.x_pred[start]
    Phi[0, :, :ra] = Sa
    for i in range(1, W):
        j = start + i - 1
        c[i] = A[j] @ c[i - 1]
        Phi[i] = A[j] @ Phi[i - 1]
        Phi[i, :, ra + (i - 1) * rq: ra + i * rq] += Sq
    # the stacked whitened residuals: [theta; R^-1/2 (z_j - C_j c_j - C_j Phi_j theta)]
    J = np.vstack([np.eye(m)] + [r_inv[:, None] * (C[start + i] @ Phi[i]) for i in range(W)])
    b = np.concatenate([np.zeros(m)] + [r_inv * (z[start + i] - C[start + i] @ c[i]) for i in range(W)])
    theta, *_ = np.linalg.lstsq(J, b, rcond=None)
    return c + Phi @ theta
