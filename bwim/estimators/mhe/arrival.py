"""The arrival cost of the moving-horizon window: the exact prior of its first state and of the
static component, carried from window to window by a square-root Kalman filter.

**What it replaces.**  The window (:mod:`bwim.estimators.mhe.window`) sees the samples
``s .. s+W-1``; the samples before it enter only through the arrival cost, a function of the
window's first state ``X_s`` and of the static component ``c``.  In internal units (moments /
(g p), loads / p, so ``rho`` is the internal load weight) the samples ``j < s`` contribute::

    sum_{j<s} ||z_j - Q X_j - D_j P_j||^2 + rho ||P_j - m_j c||^2          (Eqs. 3.76, 3.74)

with ``X_{j+1} = F X_j + G_j P_j`` (Eqs. 3.60-3.71) and ``X_0 = 0`` (the bridge at rest at the
first sample).  The exact arrival cost is this sum minimised over ``P_0 .. P_{s-1}`` with
``X_s`` and ``c`` given (Rao, Rawlings and Lee 2001, section 3).

**Derivation.**  The sum is twice the negative log-likelihood of the linear-Gaussian model::

    P_j ~ N(m_j c, I / rho),    z_j = Q X_j + D_j P_j + v_j,    v_j ~ N(0, I),

so the loads act as process noise with mean ``m_j c`` and the moment misfit as unit measurement
noise.  Minimising a joint Gaussian exponent over some of its variables leaves (the Schur
complement) the exponent of the marginal density of the others, and the density of ``X_s`` and
``z_0 .. z_{s-1}`` factors into the Kalman filter's prior on ``X_s`` and the densities of the
past innovations (the prediction-error decomposition), so the exact arrival cost is::

    ||X_s - xhat_s(c)||^2_{Sigma_s^-1} + sum_{j<s} ||S_j^-1/2 (z_j - zhat_j(c))||^2

(``xhat_s``, ``Sigma_s`` the predicted mean and covariance of ``X_s`` given ``z_0 .. z_{s-1}``,
``S_j`` the innovation covariance).  The covariances do not depend on ``c`` and the means are
affine in it, so the filter carries ``xhat_s(c) = xhat_s + Psi_s c`` and the innovations sum to
``c^T A_s c - 2 b_s^T c`` (plus a constant): the prior is exact in ``(X_s, c)`` jointly.

The bridge at rest makes ``Sigma_0 = 0``: the information of the state is *infinite* in every
direction the past loads have not excited (at the first sample in all of them), which no finite
information matrix represents.  The prior is therefore carried as the filter's square-root
covariance ``L_s`` (``Sigma_s = L_s L_s^T``) and imposed as ``X_s = xhat_s + Psi_s c + L_s e``
with cost ``||e||^2``, which is ``||X_s - xhat_s(c)||^2_{Sigma^-1}`` where Sigma is invertible
and pins ``X_s`` to ``xhat_s(c) + range(Sigma)`` where it is not.  :class:`ArrivalCost` updates
``L`` by the array (QR) form of the square-root filter (Kailath, Sayed and Hassibi 2000, chapter
12), which never forms an inverse of a covariance.

**Consequences.**  Without bounds and rate penalty the last window equals the whole-record DP
(or DP+USC) solution over its samples, and the load of sample j as the window starting at j
estimates it equals the whole-record solution of the record cut at ``j + W - 1`` (fixed-lag
smoothing; tests/test_mhe.py checks both).  With bounds or a rate penalty the prior is the
unconstrained filter's (the usual MHE approximation): the past's loads enter it unbounded.

References: C. V. Rao, J. B. Rawlings, J. H. Lee, "Constrained linear state estimation -- a
moving horizon approach", Automatica 37 (2001) 1619-1628.  T. Kailath, A. H. Sayed, B. Hassibi,
*Linear Estimation*, Prentice Hall, 2000.
"""
from __future__ import annotations

import math

import numpy as np
import scipy.linalg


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
        self._powers = {}
        self.last_block = None      # (O_T, Phi, samples, axles) of the last advance

    def _f(self, X):
        """F X for X (n, m), in O(n m) with the modal model's four diagonal blocks."""
        if self.F_blocks is None:
            return self.F @ X
        a, b, c, d = self.F_blocks
        m = a.shape[0]
        return np.vstack([a * X[:m] + b * X[m:], c * X[:m] + d * X[m:]])

    def step(self, z, G, D, active):
        """Condition on sample j (z (k,), G (n, a), D (k, a), active (a,)) and move to j + 1."""
        self.last_block = None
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

    def block_moments(self, X, loads) -> np.ndarray:
        """The moments ``O_T X + Phi P`` (T, k) of the samples of the last :meth:`advance`, from
        their first state ``X`` (n,) and loads ``loads`` (T, a) (the inactive ones are not read):
        what T steps of ``Z_j = Q X_j + D_j P_j``, ``X_{j+1} = F X_j + G_j P_j`` give."""
        O, Phi, ls, axes = self.last_block
        return (O @ X + Phi @ np.asarray(loads)[ls, axes]).reshape(-1, self.Q.shape[0])

    def _block_matrices(self, T: int):
        """``O_T = [Q; Q F; ...; Q F^(T-1)]`` (T k, n), ``F^(T-1-l)`` for l = 0..T-1 stacked
        (T, n, n) and ``F^T`` (kept per T)."""
        got = self._powers.get(T)
        if got is None:
            pw = [np.eye(self.F.shape[0])]
            for _ in range(T):
                pw.append(self.F @ pw[-1])
            got = (np.vstack([self.Q @ pw[m] for m in range(T)]), np.stack(pw[T - 1::-1]), pw[T])
            self._powers = {T: got}                        # one step size at a time (the last may differ)
        return got

    def advance(self, z, G, D, active):
        """:meth:`step` over T samples at once: z (T, k), G (T, n, a), D (T, k, a), active (T, a).

        The T samples are one measurement of ``[X_j; P_j .. P_{j+T-1}]``:
        ``Z = O_T X_j + Phi P + v`` and ``X_{j+T} = F^T X_j + C P`` (``Phi`` block lower
        triangular with ``Q F^(i-l-1) G_l`` below the diagonal and ``D_l`` on it, ``C`` the blocks
        ``F^(T-1-l) G_l``), so one QR of the array ``[[I, O_T L, Phi C_P^1/2], [0, F^T L, C
        C_P^1/2]]`` gives the same ``L L^T``, mean, ``Psi``, ``A`` and ``b`` as T calls of
        :meth:`step` (the prediction-error decomposition does not depend on how the innovations
        are grouped), with one factorisation instead of T.
        """
        z = np.asarray(z, dtype=float)
        active = np.asarray(active, dtype=bool)
        T, k = z.shape
        n = self.F.shape[0]
        O, powers, FT = self._block_matrices(T)
        L = self.L
        ls, axes = np.nonzero(active)                       # the active loads, sample-major
        na = ls.size
        kT = k * T
        pre = np.zeros((kT + n, kT + n + na))
        pre[:kT, :kT] = np.eye(kT)
        pre[:kT, kT:kT + n] = O @ L
        pre[kT:, kT:kT + n] = FT @ L
        G = np.asarray(G, dtype=float)
        Gq = G[ls, :, axes].T                                # (n, na): G_l[:, i] of each active load
        # Phi: row block i > l of load q (sample l) is Q F^(i-l-1) G_l[:, i] = row i - l - 1 of O G_q,
        # the block i = l is D_l[:, i], the blocks above are zero
        # read from Z = [0; D; O G_q] (rows kT - k and kT), each column shifted up by its sample's
        # (l + 1) k rows: zero above the block l, D_l on it, O G_q below
        Z = np.zeros((2 * kT, na))
        Z[kT:] = O @ Gq
        Z[kT - k:kT] = np.asarray(D)[ls, :, axes].T
        rows = np.arange(kT)[:, None] + kT - (ls[None, :] + 1) * k
        Phi = Z[rows, np.arange(na)[None, :]]
        Cm = (powers @ G)[ls, :, axes].T                     # F^(T-1-l) G_l[:, i]
        self.last_block = (O, Phi, ls, axes)
        pre[:kT, kT + n:] = Phi * self.sigma
        pre[kT:, kT + n:] = Cm * self.sigma
        post = np.linalg.qr(pre.T, mode="r").T               # lower triangular (kT + n, kT + n)
        s_half = post[:kT, :kT]
        kbar = post[kT:, :kT]
        self.L = post[kT:, kT:].copy()
        nu0 = scipy.linalg.solve_triangular(s_half, z.ravel() - O @ self.xhat, lower=True, check_finite=False)
        self.xhat = FT @ self.xhat + kbar @ nu0
        if self.static:
            a = self.Psi.shape[1]
            mask = np.zeros((na, a))                         # each active load's axle
            mask[np.arange(na), axes] = 1.0
            hc = O @ self.Psi + Phi @ mask
            Nc = scipy.linalg.solve_triangular(s_half, hc, lower=True, check_finite=False)
            self.A += Nc.T @ Nc
            self.b += Nc.T @ nu0
            self.Psi = FT @ self.Psi + Cm @ mask - kbar @ Nc
        self.seen |= active.any(axis=0)
        self.steps += T
