"""State-space models of the dynamic part of an axle load (the latent force's prior).

Each component is a stationary Gaussian process written as a linear stochastic differential
equation ``s' = F s + L w``, ``w`` white with spectral density ``Qc``, load ``u = H s``
(Hartikainen and Sarkka, 2010; Sarkka and Solin, *Applied SDEs*, ch. 12; the latent force models
of Alvarez, Luengo and Lawrence, 2009, written as states: REFERENCES.md):

* ``"resonant"``: a damped resonant mode (frequency f [Hz], damping ratio zeta, standard
  deviation sigma [N]) ``u'' + 2 zeta w u' + w^2 u = noise``, w = 2 pi f: a truck's body bounce
  and pitch (about 1-5 Hz) or axle hop (about 8-20 Hz) driven by the road;
* ``"matern32"``, ``"matern52"``: Matern kernels with length scale ell [s] and sigma [N]
  (lambda = sqrt(3) / ell, sqrt(5) / ell).

The states are scaled so that every component has ``P_inf`` of order sigma^2 and ``F h`` of
order ``w h`` (``s = [u, u'/w]`` resp. ``[u, u'/lam, u''/lam^2]``), which keeps the matrix
exponential well conditioned; ``H = [1, 0, ...]`` in every case.

Every builder works on floats (NumPy) and on CasADi SX/MX scalars alike (it only uses
arithmetic), so the likelihood graph (:mod:`bwim.estimators.lfm.likelihood`) differentiates the
same formulas the NumPy smoother uses.
"""
from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np

COMPONENT_KINDS = ("resonant", "matern32", "matern52")

PARAMETERS = {"resonant": ("frequency_hz", "damping", "sigma_n"),
              "matern32": ("length_s", "sigma_n"), "matern52": ("length_s", "sigma_n")}
"""The hyperparameters of each component kind, in order (units: Hz, -, s, N)."""


def state_size(kind: str) -> int:
    """States of one component."""
    return 3 if kind == "matern52" else 2


def _mat(rows):
    """A matrix from rows of scalars: NumPy for floats, CasADi for symbols."""
    flat = [v for r in rows for v in r]
    if all(isinstance(v, (int, float, np.floating, np.integer)) for v in flat):
        return np.array(rows, dtype=float)
    import casadi as ca

    return ca.vertcat(*[ca.horzcat(*r) for r in rows])


def component(kind: str, params):
    """(F, Lqc, P_inf) of one component in its scaled state.

    Parameters
    ----------
    kind : one of :data:`COMPONENT_KINDS`.
    params : its hyperparameters in the order of :data:`PARAMETERS` (physical values, not logs).

    Returns
    -------
    F : (m, m) drift.  Lqc : (m, m) ``L Qc L^T`` (the diffusion).  P_inf : (m, m) the stationary
    covariance, solving ``F P + P F^T + L Qc L^T = 0``.
    """
    if kind == "resonant":
        f, zeta, sigma = params
        w = 2 * math.pi * f
        s2 = sigma * sigma
        F = _mat([[0.0 * w, w], [-w, -2 * zeta * w]])
        Lq = _mat([[0.0 * w, 0.0 * w], [0.0 * w, 4 * zeta * w * s2]])
        P = _mat([[s2, 0.0 * s2], [0.0 * s2, s2]])
        return F, Lq, P
    if kind == "matern32":
        ell, sigma = params
        lam = math.sqrt(3.0) / ell
        s2 = sigma * sigma
        F = _mat([[0.0 * lam, lam], [-lam, -2 * lam]])
        Lq = _mat([[0.0 * lam, 0.0 * lam], [0.0 * lam, 4 * lam * s2]])
        P = _mat([[s2, 0.0 * s2], [0.0 * s2, s2]])
        return F, Lq, P
    if kind == "matern52":
        ell, sigma = params
        lam = math.sqrt(5.0) / ell
        s2 = sigma * sigma
        z = 0.0 * lam
        F = _mat([[z, lam, z], [z, z, lam], [-lam, -3 * lam, -3 * lam]])
        Lq = _mat([[z, z, z], [z, z, z], [z, z, 16.0 / 3.0 * lam * s2]])
        P = _mat([[s2, z, -s2 / 3], [z, s2 / 3, z], [-s2 / 3, z, s2]])
        return F, Lq, P
    raise ValueError(f"identification.lfm_components: unknown component {kind!r}; use one of "
                     f"{', '.join(COMPONENT_KINDS)}")


def drift_norm_bound(kind: str, upper) -> float:
    """An upper bound of ||F||_1 [1/s] over hyperparameters up to ``upper`` (for the squarings)."""
    if kind == "resonant":
        f, zeta, _ = upper
        return 2 * math.pi * f * (1 + 2 * zeta)
    lam = (math.sqrt(3.0) if kind == "matern32" else math.sqrt(5.0)) / upper[0]
    return 7.0 * lam


def expm_taylor(M, squarings: int, order: int = 12):
    """exp(M) by scaling and squaring with a Taylor polynomial (NumPy or CasADi, differentiable).

    With ``||M|| / 2^squarings <= 1/2`` the order-12 Taylor remainder is below 2e-14 relative;
    :func:`squarings_for` picks the count from a bound of the norm.
    """
    n = M.shape[0]
    A = M * (0.5 ** squarings)
    if isinstance(M, np.ndarray):
        eye = np.eye(n)
    else:
        import casadi as ca

        eye = ca.DM.eye(n)
    E = eye + A
    term = A
    for k in range(2, order + 1):
        term = _matmul(term, A) * (1.0 / k)
        E = E + term
    for _ in range(squarings):
        E = _matmul(E, E)
    return E


def _matmul(A, B):
    if isinstance(A, np.ndarray) and isinstance(B, np.ndarray):
        return A @ B
    import casadi as ca

    return ca.mtimes(A, B)


def squarings_for(norm_bound: float) -> int:
    """Squarings that bring a matrix of norm <= ``norm_bound`` to <= 1/2."""
    return max(0, int(math.ceil(math.log2(max(norm_bound, 1e-300) / 0.5))))


def van_loan(F, Lq, h: float, squarings: int | None = None):
    """Exact discretisation (Van Loan, 1978): ``Ad = exp(F h)``, ``Qd = int_0^h e^(F s) L Qc L^T
    e^(F^T s) ds`` from one exponential of ``[[-F, L Qc L^T], [0, F^T]] h``: its blocks are
    ``[[., C12], [0, C22]]`` with ``Ad = C22^T``, ``Qd = Ad C12``.  ``squarings`` None: SciPy's
    Pade exponential (NumPy input); a count: :func:`expm_taylor` (NumPy or CasADi)."""
    m = F.shape[0]
    if isinstance(F, np.ndarray) and isinstance(Lq, np.ndarray):
        M = np.block([[-F, Lq], [np.zeros((m, m)), F.T]]) * h
    else:
        import casadi as ca

        M = ca.blockcat([[-F, Lq], [ca.DM.zeros(m, m), F.T]]) * h
    if squarings is None:
        import scipy.linalg

        E = scipy.linalg.expm(M)
    else:
        E = expm_taylor(M, squarings)
    Ad = E[m:, m:].T
    Qd = _matmul(Ad, E[:m, m:])
    Qd = 0.5 * (Qd + Qd.T)
    return Ad, Qd


@dataclass(frozen=True)
class LoadPrior:
    """The prior of one axle's dynamic load: a sum of components, each with its hyperparameters.

    ``kinds`` (one per component, :data:`COMPONENT_KINDS`) and ``params`` (one tuple per
    component, physical values in the order of :data:`PARAMETERS`).
    """

    kinds: tuple
    params: tuple

    def __post_init__(self):
        if len(self.kinds) != len(self.params):
            raise ValueError("LoadPrior: one parameter tuple per component")
        for k, p in zip(self.kinds, self.params):
            if k not in COMPONENT_KINDS:
                raise ValueError(f"identification.lfm_components: unknown component {k!r}")
            if len(p) != len(PARAMETERS[k]):
                raise ValueError(f"LoadPrior: component {k!r} takes {PARAMETERS[k]}, got {p}")
            if not all(math.isfinite(v) and v > 0 for v in p):
                raise ValueError(f"LoadPrior: component {k!r} parameters must be positive, got {p}")

    @property
    def n_states(self) -> int:
        return sum(state_size(k) for k in self.kinds)

    def continuous(self):
        """(F, L Qc L^T, P_inf, H) of the sum (block diagonal; H sums the components' loads)."""
        blocks = [component(k, p) for k, p in zip(self.kinds, self.params)]
        F = _blkdiag([b[0] for b in blocks])
        Lq = _blkdiag([b[1] for b in blocks])
        P = _blkdiag([b[2] for b in blocks])
        H = np.concatenate([np.eye(1, state_size(k)).ravel() for k in self.kinds])
        return F, Lq, P, H

    def discrete(self, h: float):
        """(Ad, Qd, P_inf, H): the exact discrete model over a sample interval h [s]."""
        blocks = [component(k, p) for k, p in zip(self.kinds, self.params)]
        Ads, Qds = [], []
        for F, Lq, _ in blocks:
            Ad, Qd = van_loan(F, Lq, h)
            Ads.append(Ad)
            Qds.append(Qd)
        _, _, P, H = self.continuous()
        return _blkdiag(Ads), _blkdiag(Qds), P, H

    def covariance(self, lags) -> np.ndarray:
        """k(tau) = H exp(F tau) P_inf H^T [N^2] at lags tau >= 0 [s] (the kernel)."""
        F, _, P, H = self.continuous()
        import scipy.linalg

        return np.array([H @ scipy.linalg.expm(F * float(t)) @ P @ H for t in np.atleast_1d(lags)])


def _blkdiag(blocks):
    n = sum(b.shape[0] for b in blocks)
    out = np.zeros((n, n))
    i = 0
    for b in blocks:
        m = b.shape[0]
        out[i:i + m, i:i + m] = b
        i += m
    return out
