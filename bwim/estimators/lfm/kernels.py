"""State-space models of the dynamic part of an axle load (the latent force's prior).

Each component is a stationary Gaussian process written as a linear stochastic differential
equation ``s' = F s + L w``, ``w`` white with spectral density ``Qc``, load ``u = H s``
(Hartikainen and Sarkka, 2010; Sarkka and Solin, *Applied SDEs*, ch. 12; the latent force models
of Alvarez, Luengo and Lawrence, 2009, written as states: REFERENCES.md):

* ``"resonant"``: a damped resonant mode (frequency f [Hz], damping ratio zeta, standard
  deviation sigma [N]) ``u'' + 2 zeta w u' + w^2 u = noise``, w = 2 pi f: a truck's body bounce
  and pitch (about 1-5 Hz) or axle hop (about 8-20 Hz) driven by the road;
* ``"bandpass"``: the same mode seen through its rate, ``u = x'/w`` with ``x'' + 2 zeta w x' +
  w^2 x = noise``: the spectrum vanishes at 0 Hz (as ``f^2``).  A dynamic axle load is an
  inertial force (the masses above the tyre times their accelerations: for a quarter car
  ``F_dyn = m_s y_s'' + m_u y_u''``), so its spectrum vanishes at 0 Hz and its time average over a
  crossing is small (Cebon, *Handbook of Vehicle-Road Interaction*, 1999, ch. 5); a prior with
  power at 0 Hz (``"resonant"``) lets the dynamic part take up part of the static weight;
* ``"matern32"``, ``"matern52"``: Matern kernels with length scale ell [s] and sigma [N]
  (lambda = sqrt(3) / ell, sqrt(5) / ell).

The states are scaled so that every component has ``P_inf`` of order sigma^2 and ``F h`` of
order ``w h`` (``s = [u, u'/w]`` resp. ``[u, u'/lam, u''/lam^2]``), which keeps the matrix
exponential well conditioned; ``H = [1, 0, ...]`` (:func:`output_index`: the load is the first
state), except ``"bandpass"`` whose load is the second state ``u'/w`` (also of variance sigma^2).

Every builder works on floats (NumPy) and on CasADi SX/MX scalars alike (it only uses
arithmetic), so the likelihood graph (:mod:`bwim.estimators.lfm.likelihood`) differentiates the
same formulas the NumPy smoother uses.
"""
from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np

COMPONENT_KINDS = ("resonant", "bandpass", "matern32", "matern52")

RESONANT_KINDS = ("resonant", "bandpass")
"""The kinds parameterised by a frequency, a damping ratio and a sigma."""

PARAMETERS = {"resonant": ("frequency_hz", "damping", "sigma_n"),
              "bandpass": ("frequency_hz", "damping", "sigma_n"),
              "matern32": ("length_s", "sigma_n"), "matern52": ("length_s", "sigma_n")}
"""The hyperparameters of each component kind, in order (units: Hz, -, s, N)."""


def state_size(kind: str) -> int:
    """States of one component."""
    return 3 if kind == "matern52" else 2


def output_index(kind: str) -> int:
    """The state of a component that is its load (``H = e_i``)."""
    return 1 if kind == "bandpass" else 0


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
    if kind in RESONANT_KINDS:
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
    if kind in RESONANT_KINDS:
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
        H = np.concatenate([np.eye(1, state_size(k), output_index(k)).ravel() for k in self.kinds])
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


def drift_scale(kind: str, params):
    """The frequency w [rad/s] (resonant) or lambda [1/s] (Matern) that scales a component's drift."""
    if kind in RESONANT_KINDS:
        return 2 * math.pi * params[0]
    return (math.sqrt(3.0) if kind == "matern32" else math.sqrt(5.0)) / params[0]


def commuting_gain(F, scale, coeffs):
    """T = sum_p c_p (F / scale)^p, p = 0..m-1: a matrix that commutes with F (and so with exp(F h)).

    The load ``H T s`` of a component's state s is then ``sum_p c_p H (F/scale)^p s``: for a
    resonant mode ``c_0 u + c_1 u'/w`` (an in-phase and a quadrature gain: a phase shift at the
    mode's frequency), and ``T s`` is again a state of the same dynamics, with covariance ``T P T^T``
    (Alvarez et al. 2009's sharing of latent forces by several outputs, with the outputs' filters
    restricted to the commutant of F so that they need no states of their own)."""
    m = F.shape[0]
    Fn = F * (1.0 / scale)
    if isinstance(F, np.ndarray):
        eye = np.eye(m)
    else:
        import casadi as ca

        eye = ca.DM.eye(m)
    T = coeffs[0] * eye
    Pw = eye
    for c in coeffs[1:]:
        Pw = _matmul(Pw, Fn)
        T = T + c * Pw
    return T


def coupled_blocks(kinds, dynamics, gains, residual, h: float, squarings: int | None = None):
    """(Ad, Qd, P_inf) of every axle's dynamic states under a coupled prior (:class:`CoupledPrior`),
    NumPy or CasADi (the likelihood graph differentiates the same formulas).

    The states are axle-major (axle i: its copy of every component).  Component c has one set of
    dynamics; axle i's copy is ``s_ic = T_ic s_c + r_ic`` with ``s_c`` the shared latent force of
    unit standard deviation, ``T_ic`` = :func:`commuting_gain` of axle i's coefficients and ``r_ic``
    axle i's own part (standard deviation ``residual[c][i]``).  Both evolve by ``exp(F_c h)``, so

        Cov(s_ic, s_jc) = T_ic X_c T_jc^T + delta_ij r_ic^2 X_c,   X_c = Qd_c (noise) or P_c (stationary)

    with ``Qd_c``, ``P_c`` the component's at unit sigma; different components are independent.
    Returns ``Ad`` (m, m) block diagonal over the components (the same for every axle), and ``Qd``,
    ``P_inf`` (a m, a m).
    """
    a = len(gains[0])
    unit = []
    for kind, dyn in zip(kinds, dynamics):
        F, Lq, P = component(kind, (*dyn, 1.0))
        Ad, Qd = van_loan(F, Lq, h, squarings)
        unit.append((F, Ad, Qd, P, drift_scale(kind, dyn)))
    sizes = [state_size(k) for k in kinds]
    Ts = [[commuting_gain(u[0], u[4], gains[c][i]) for i in range(a)] for c, u in enumerate(unit)]

    def full(which):
        rows = []
        for i in range(a):
            row = []
            for j in range(a):
                blocks = []
                for c, u in enumerate(unit):
                    X = u[which]
                    B = _matmul(_matmul(Ts[c][i], X), _transpose(Ts[c][j]))
                    if i == j:
                        B = B + (residual[c][i] * residual[c][i]) * X
                    blocks.append(B)
                row.append(_diagcat(blocks, sizes))
            rows.append(row)
        return _blockcat(rows)

    Ad = _diagcat([u[1] for u in unit], sizes)
    Qd = full(2)
    Qd = 0.5 * (Qd + _transpose(Qd))
    return Ad, Qd, full(3)


def _transpose(M):
    return M.T


def _diagcat(blocks, sizes):
    if all(isinstance(b, np.ndarray) for b in blocks):
        return _blkdiag(blocks)
    import casadi as ca

    return ca.diagcat(*blocks)


def _blockcat(rows):
    if all(isinstance(b, np.ndarray) for r in rows for b in r):
        return np.block(rows)
    import casadi as ca

    return ca.blockcat(rows)


@dataclass(frozen=True)
class CoupledPrior:
    """A coupled prior of all axles' dynamic loads: shared latent forces with per-axle gains.

    Each component kind c (:data:`COMPONENT_KINDS`) is a latent force ``s_c`` of unit standard
    deviation with dynamics ``dynamics[c]`` ((f, zeta) for a resonant mode, (ell,) for a Matern
    kernel), shared by every axle; axle i's load is ``d_i = sum_c [sum_p g_icp H (F_c/w_c)^p s_c +
    H r_ic]`` with its gain coefficients ``gains[c][i]`` (one per state of the component: in-phase,
    quadrature, ... [N]) and its own part ``r_ic`` of the same dynamics with standard deviation
    ``residual[c][i]`` [N] (:func:`coupled_blocks`).  So the axles' loads are correlated, with a
    phase between them: a truck's body bounce and pitch load both axles together (in phase and in
    antiphase), and the rear axle meets the front's road later (a phase at each mode's frequency).
    """

    kinds: tuple
    dynamics: tuple
    gains: tuple
    residual: tuple

    def __post_init__(self):
        if not (len(self.kinds) == len(self.dynamics) == len(self.gains) == len(self.residual)):
            raise ValueError("CoupledPrior: one dynamics, gains and residual entry per component")
        a = len(self.gains[0])
        for k, dyn, g, r in zip(self.kinds, self.dynamics, self.gains, self.residual):
            if k not in COMPONENT_KINDS:
                raise ValueError(f"identification.lfm_components: unknown component {k!r}")
            if len(dyn) != len(PARAMETERS[k]) - 1 or not all(math.isfinite(v) and v > 0 for v in dyn):
                raise ValueError(f"CoupledPrior: component {k!r} dynamics {PARAMETERS[k][:-1]}, positive, got {dyn}")
            if len(g) != a or len(r) != a or any(len(gi) != state_size(k) for gi in g):
                raise ValueError(f"CoupledPrior: component {k!r} needs {a} gain rows of {state_size(k)} "
                                 f"and {a} residuals")
            if not all(math.isfinite(v) for gi in g for v in gi) or not all(math.isfinite(v) and v >= 0 for v in r):
                raise ValueError(f"CoupledPrior: component {k!r} gains must be finite, residuals >= 0")

    @property
    def n_axles(self) -> int:
        return len(self.gains[0])

    @property
    def states_per_axle(self) -> int:
        return sum(state_size(k) for k in self.kinds)

    @property
    def n_states(self) -> int:
        return self.n_axles * self.states_per_axle

    def scaled(self, L0: float) -> "CoupledPrior":
        """The same prior with gains and residuals divided by L0 (internal units)."""
        return CoupledPrior(self.kinds, self.dynamics,
                            tuple(tuple(tuple(v / L0 for v in gi) for gi in g) for g in self.gains),
                            tuple(tuple(v / L0 for v in r) for r in self.residual))

    def load_map(self) -> np.ndarray:
        """(a, a m): each axle's load from its copy of the components (the sum of their first states)."""
        a, m = self.n_axles, self.states_per_axle
        H = np.zeros((a, a * m))
        for i in range(a):
            j = i * m
            for k in self.kinds:
                H[i, j + output_index(k)] = 1.0
                j += state_size(k)
        return H

    def discrete(self, h: float):
        """(Ad (a m, a m), Qd, P_inf, H (a, a m)): the exact discrete model of all axles' loads."""
        Ad1, Qd, P = coupled_blocks(self.kinds, self.dynamics, self.gains, self.residual, h)
        return np.kron(np.eye(self.n_axles), Ad1), Qd, P, self.load_map()

    def covariance(self, lags) -> np.ndarray:
        """k_ij(tau) = Cov(d_i(t + tau), d_j(t)) [N^2] at lags tau >= 0 [s]: (len(lags), a, a)."""
        import scipy.linalg

        _, _, P = coupled_blocks(self.kinds, self.dynamics, self.gains, self.residual, 1.0)
        F = np.kron(np.eye(self.n_axles), _blkdiag([component(k, (*d, 1.0))[0]
                                                     for k, d in zip(self.kinds, self.dynamics)]))
        H = self.load_map()
        return np.array([H @ scipy.linalg.expm(F * float(t)) @ P @ H.T for t in np.atleast_1d(lags)])
