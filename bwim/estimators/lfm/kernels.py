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


# ====================================================================== the delayed-road prior
PADE_ORDER = 8
"""The order of the all-pass Pade approximant of the rear axles' road delay (even).  Its phase is
within 1e-3 rad of the delay's for omega tau <= 8.9, 1e-2 rad for omega tau <= 10.6 and 0.1 rad
for omega tau <= 12.9 (its magnitude is exact at every frequency: it is all-pass)."""


def pade_delay(tau: float, order: int = PADE_ORDER):
    """A state-space all-pass Pade approximant [n/n] of the delay ``e^(-s tau)``: (A, B, C, D).

    The denominator's roots (all complex for an even order) give a cascade of second-order
    all-pass sections ``(s^2 - 2 a s + b) / (s^2 + 2 a s + b) = 1 - 4 a s / (s^2 + 2 a s + b)``,
    each with the scaled states of a resonant mode (w0 = sqrt(b)): ``x' = [[0, w0], [-w0, -2a]] x
    + [0, 1] u_k``, ``y_k = u_k - 4 a x_2``, ``u_{k+1} = y_k``.  NumPy (tau is known from the
    geometry, not a hyperparameter).  tau = 0: the identity (no states).
    """
    if order % 2 or order < 2:
        raise ValueError(f"pade_delay: an even order >= 2, got {order}")
    if tau <= 0:
        return np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), np.ones((1, 1))
    n = order
    c = [math.factorial(2 * n - k) * math.factorial(n) / (math.factorial(2 * n) * math.factorial(k)
                                                          * math.factorial(n - k)) for k in range(n + 1)]
    roots = np.roots(c[::-1]) / tau
    roots = roots[roots.imag > 0]
    roots = roots[np.argsort(np.abs(roots))]
    A = np.zeros((n, n))
    B = np.zeros((n, 1))
    C = np.zeros((1, n))
    for k, r in enumerate(roots):
        a, w0 = -r.real, abs(r)
        i = 2 * k
        A[i:i + 2, i:i + 2] = [[0.0, w0], [-w0, -2 * a]]
        B[i + 1, 0] = 1.0
        for j in range(k + 1, len(roots)):      # later sections' input carries this one's -4 a x_2
            A[2 * j + 1, i + 1] = -4 * a
        C[0, i + 1] = -4 * a
    return A, B, C, np.ones((1, 1))


def _road_unit(kind, dyn):
    """(F, L) of a component at unit standard deviation: ``s' = F s + L w``, w unit white noise."""
    F, Lq, _ = component(kind, (*dyn, 1.0))
    m = state_size(kind)
    L = _mat([[0.0 * dyn[0]]] * (m - 1) + [[_sqrt(Lq[m - 1, m - 1])]])
    return F, L


def _sqrt(v):
    if isinstance(v, (int, float, np.floating)):
        return math.sqrt(v)
    import casadi as ca

    return ca.sqrt(v)


def delayed_continuous(road_kinds, road_dyn, delays, order: int = PADE_ORDER):
    """(Fr, Br): the road block's drift and its one white input's column (NumPy or CasADi).

    States: the Pade approximants of axles 2..a's delays (:func:`pade_delay`), then per road
    component c its copies driven by each axle's input ``u_i`` (u_1 = w, u_i = w delayed by
    ``delays[i]``).  The delay commutes with the components' filters, so one approximant an axle
    serves every component."""
    pades = [pade_delay(t, order) for t in delays[1:]]
    npd = sum(p[0].shape[0] for p in pades)
    a = len(delays)
    units = [_road_unit(k, d) for k, d in zip(road_kinds, road_dyn)]
    sizes = [npd] + [state_size(k) for k in road_kinds for _ in range(a)]
    n = sum(sizes)
    symbolic = not all(isinstance(v, (int, float, np.floating)) for d in road_dyn for v in d)
    if symbolic:
        import casadi as ca

        Fr, Br = ca.MX.zeros(n, n), ca.MX.zeros(n, 1)
    else:
        Fr, Br = np.zeros((n, n)), np.zeros((n, 1))
    i = 0
    offs = []
    for A, B, C, D in pades:
        m = A.shape[0]
        Fr[i:i + m, i:i + m] = A
        Br[i:i + m, 0] = B[:, 0]
        offs.append((i, m, C))
        i += m
    for (F, L), kind in zip(units, road_kinds):
        m = state_size(kind)
        for ax in range(a):
            Fr[i:i + m, i:i + m] = F
            if ax == 0:
                Br[i:i + m, 0:1] = L
            else:
                j, mp, C = offs[ax - 1]
                Br[i:i + m, 0:1] = L        # D = 1: the approximant's feedthrough
                Fr[i:i + m, j:j + mp] = _matmul(L, C) if symbolic else L @ C
            i += m
    return Fr, Br


def delayed_blocks(road_kinds, road_dyn, gains, own_kinds, own_dyn, own_sigma, delays, h: float,
                   squarings: int | None = None, order: int = PADE_ORDER):
    """(Ad, Qd, P_inf, Hd) of every axle's dynamic states under a delayed-road prior
    (:class:`DelayedPrior`), NumPy or CasADi.

    The state is [the road block (:func:`delayed_continuous`); each own component's copy per
    axle, axle-major within the component].  The road block is discretised as one system (Van
    Loan: its input is one white noise) and its stationary covariance solves the continuous
    Lyapunov equation ``F P + P F^T + B B^T = 0`` (a Kronecker solve, differentiable); the own
    components are each axle's independent processes.  ``Hd`` (a, n) maps the states to the axles'
    dynamic loads: axle j's load is ``sum_c sum_i gains[c][j][i] . s_ci`` + its own components'
    first states scaled by ``own_sigma[c][j]``.
    """
    a = len(delays)
    Fr, Br = delayed_continuous(road_kinds, road_dyn, delays, order)
    nr = Fr.shape[0]
    symbolic = not isinstance(Fr, np.ndarray)
    if symbolic:
        import casadi as ca

        Lq = ca.mtimes(Br, Br.T)
        K = ca.kron(ca.MX.eye(nr), Fr) + ca.kron(Fr, ca.MX.eye(nr))
        Pr = ca.reshape(ca.solve(K, -ca.vec(Lq)), nr, nr)
        Pr = 0.5 * (Pr + Pr.T)
    else:
        import scipy.linalg

        Lq = Br @ Br.T
        Pr = scipy.linalg.solve_continuous_lyapunov(Fr, -Lq)
        Pr = 0.5 * (Pr + Pr.T)
    Adr, Qdr = van_loan(Fr, Lq, h, squarings)
    npd = nr - sum(state_size(k) for k in road_kinds) * a
    Ads, Qds, Ps = [Adr], [Qdr], [Pr]
    rows = [[] for _ in range(a)]
    # the road block's load rows: the gains on the first two states of each copy
    for j in range(a):
        rows[j].append(_gain_row(road_kinds, gains, j, a, npd, symbolic))
    for kind, dyn, sig in zip(own_kinds, own_dyn, own_sigma):
        F, Lq1, P1 = component(kind, (*dyn, 1.0))
        Ad1, Qd1 = van_loan(F, Lq1, h, squarings)
        m = state_size(kind)
        for i in range(a):
            Ads.append(Ad1)
            Qds.append(Qd1)
            Ps.append(P1)
            for j in range(a):
                rows[j].append(_first_row(kind, sig[i] if i == j else 0.0, symbolic))
    Ad = _diagcat(Ads, None)
    Qd = _diagcat(Qds, None)
    P = _diagcat(Ps, None)
    if symbolic:
        import casadi as ca

        Hd = ca.vertcat(*[ca.horzcat(*r) for r in rows])
    else:
        Hd = np.vstack([np.concatenate(r, axis=1) for r in rows])
    return Ad, 0.5 * (Qd + Qd.T), P, Hd


def _gain_row(road_kinds, gains, j, a, npd, symbolic):
    vals = [0.0] * npd
    for c, kind in enumerate(road_kinds):
        m = state_size(kind)
        for i in range(a):
            g = gains[c][j][i]
            if len(g) == 1:         # one gain: on the component's load state (output_index)
                row = [0.0] * m
                row[output_index(kind)] = g[0]
                vals += row
            else:                   # in-phase, quadrature, ...: on the states in order
                vals += list(g) + [0.0] * (m - len(g))
    if symbolic:
        import casadi as ca

        return ca.horzcat(*[ca.MX(v) if isinstance(v, float) else v for v in vals])
    return np.array([vals], float)


def _first_row(kind, v, symbolic):
    """The load row of an own component: sigma v on its load state (output_index)."""
    m, o = state_size(kind), output_index(kind)
    if symbolic:
        import casadi as ca

        return ca.horzcat(ca.MX.zeros(1, o), v if not isinstance(v, float) else ca.MX(v), ca.MX.zeros(1, m - 1 - o))
    row = np.zeros((1, m))
    row[0, o] = v
    return row


@dataclass(frozen=True)
class DelayedPrior:
    """A delayed-road prior of all axles' dynamic loads: one latent road input, delayed per axle.

    One white noise w (the road met by axle 1) and its copies ``u_i = w(t - delays[i])`` (the
    road axle i meets ``delays[i] = (offset_i - offset_1) / speed`` later, an all-pass Pade
    approximant, :func:`pade_delay`) drive each road component (kind, dynamics ``road_dyn[c]``,
    unit standard deviation); axle j's load takes every axle's input through its own gains
    ``gains[c][j][i]`` (in-phase, quadrature, ... [N]: the vehicle couples both wheels' road
    into both axle loads), plus its own components (``own_kinds``, dynamics ``own_dyn``, its own
    standard deviation ``own_sigma[c][j]`` [N]), independent of the road's (the axle hop, whose
    band lies beyond the approximant's; and each road component's residual, an own component of
    its dynamics: :meth:`bwim.estimators.lfm.likelihood.LFMStructure.split_delayed`).  The cross-spectrum of the loads then turns its phase
    with frequency as the delay does, which a constant gain per mode (:class:`CoupledPrior`)
    matches only near each mode's peak.
    """

    road_kinds: tuple
    road_dyn: tuple
    gains: tuple
    own_kinds: tuple
    own_dyn: tuple
    own_sigma: tuple
    delays: tuple
    order: int = PADE_ORDER

    def __post_init__(self):
        a = len(self.delays)
        if a < 1 or self.delays[0] != 0 or not all(math.isfinite(t) and t >= 0 for t in self.delays):
            raise ValueError(f"DelayedPrior: delays start at 0 (axle 1) and are >= 0, got {self.delays}")
        if not (len(self.road_kinds) == len(self.road_dyn) == len(self.gains)) or \
                not (len(self.own_kinds) == len(self.own_dyn) == len(self.own_sigma)):
            raise ValueError("DelayedPrior: one dynamics and gains (sigma) entry per component")
        for k, dyn in zip(self.road_kinds + self.own_kinds, self.road_dyn + self.own_dyn):
            if k not in COMPONENT_KINDS:
                raise ValueError(f"identification.lfm_components: unknown component {k!r}")
            if len(dyn) != len(PARAMETERS[k]) - 1 or not all(math.isfinite(v) and v > 0 for v in dyn):
                raise ValueError(f"DelayedPrior: component {k!r} dynamics {PARAMETERS[k][:-1]}, positive, got {dyn}")
        for k, g in zip(self.road_kinds, self.gains):
            if len(g) != a or any(len(gj) != a or any(not 1 <= len(gi) <= state_size(k) for gi in gj) for gj in g):
                raise ValueError(f"DelayedPrior: road component {k!r} needs {a} x {a} gain rows of 1..{state_size(k)}")
            if not all(math.isfinite(v) for gj in g for gi in gj for v in gi):
                raise ValueError(f"DelayedPrior: road component {k!r} gains must be finite")
        for k, s in zip(self.own_kinds, self.own_sigma):
            if len(s) != a or not all(math.isfinite(v) and v >= 0 for v in s):
                raise ValueError(f"DelayedPrior: own component {k!r} needs {a} sigmas >= 0")

    @property
    def n_axles(self) -> int:
        return len(self.delays)

    @property
    def n_states(self) -> int:
        a = self.n_axles
        npd = sum(self.order for t in self.delays[1:] if t > 0)
        return npd + a * sum(state_size(k) for k in self.road_kinds + self.own_kinds)

    def scaled(self, L0: float) -> "DelayedPrior":
        """The same prior with gains and own sigmas divided by L0 (internal units)."""
        return DelayedPrior(self.road_kinds, self.road_dyn,
                            tuple(tuple(tuple(tuple(v / L0 for v in gi) for gi in gj) for gj in g) for g in self.gains),
                            self.own_kinds, self.own_dyn, tuple(tuple(v / L0 for v in s) for s in self.own_sigma),
                            self.delays, self.order)

    def _blocks(self, h):
        return delayed_blocks(self.road_kinds, self.road_dyn, self.gains, self.own_kinds, self.own_dyn,
                              self.own_sigma, self.delays, h, None, self.order)

    def load_map(self) -> np.ndarray:
        """(a, n): each axle's dynamic load from the states (the gains)."""
        return self._blocks(1.0)[3]

    def discrete(self, h: float):
        """(Ad, Qd, P_inf, Hd): the exact discrete model of the Pade system over h [s]."""
        return self._blocks(h)

    def continuous(self):
        """(F, B B^T, P_inf, Hd) of the whole dynamic state (block diagonal road and own parts)."""
        _, _, P, Hd = self._blocks(1.0)
        Fr, Br = delayed_continuous(self.road_kinds, self.road_dyn, self.delays, self.order)
        Fs, Ls = [Fr], [Br @ Br.T]
        for kind, dyn in zip(self.own_kinds, self.own_dyn):
            F, Lq, _ = component(kind, (*dyn, 1.0))
            Fs += [F] * self.n_axles
            Ls += [Lq] * self.n_axles
        return _blkdiag(Fs), _blkdiag(Ls), P, Hd

    def covariance(self, lags) -> np.ndarray:
        """k_ij(tau) = Cov(d_i(t + tau), d_j(t)) [N^2] at lags tau >= 0 [s]: (len(lags), a, a)."""
        import scipy.linalg

        F, _, P, H = self.continuous()
        return np.array([H @ scipy.linalg.expm(F * float(t)) @ P @ H.T for t in np.atleast_1d(lags)])
