"""The discrete state-space bridge model of Method II (chapter section 3.4.2, Eqs. 3.60-3.71).

The bridge under moving loads (Eq. 3.60, 3.61)::

    M_b R'' + C_b R' + K_b R = H_c(x(t)) P(t),     H_c = [H(x_1)^T ... H(x_n)^T]

with ``H(x)`` from :meth:`bwim.model.bridge.Beam.load_vector` and P positive downward (so the
chapter's ``-M_b^{-1} H_c`` of Eq. 3.63 becomes ``+M_b^{-1} H_c`` in this project's signs,
:mod:`bwim.conventions`).  As a first-order system (Eqs. 3.62, 3.63)::

    X' = K* X + B f(t),   X = [R; R'],   K* = [[0, I], [-M_b^-1 K_b, -M_b^-1 C_b]],
    B = [0; M_b^-1],      f(t) = H_c(x(t)) P(t)   (nodal forces [N, N m])

or, keeping the first ``m`` mass-normalised modes ``R = V_m q`` (Eqs. 3.25-3.33)::

    X = [q; q'],   K* = [[0, I], [-diag(omega^2), -diag(2 xi omega)]],   B = [0; V_m^T].

**Discretisation** (Eqs. 3.64-3.68).  With the sample interval h and the nodal force held over
each interval (zero-order hold), the exact discrete system is::

    X_{j+1} = F X_j + G_j P_j,    F = exp(K* h),    G_j = Gamma H_c(x_j),
    Gamma = int_0^h exp(K* s) ds B        (the chapter's G-bar of Eq. 3.66 times B).

F and Gamma come together from one matrix exponential of the augmented matrix
``[[K*, B], [0, 0]] h`` (Van Loan), so K* is never inverted (ERRATA.md, Eq. 3.66).

**Time indexing.**  ``X_j`` is the state at the sample time ``t_j`` (``X_0`` at the first
sample, the bridge at rest unless told otherwise).  ``P_j`` is the load *held over the interval
[t_j, t_{j+1})*, applied at the axle positions given for stage ``j``; it drives ``X_{j+1}``
(Eq. 3.67 writes the same matrix as ``G_{j+1}``) and enters the moment at ``t_j`` through the
feedthrough below, so ``P_j`` is the load *of sample j*.  Which positions stand for the interval
is the caller's choice: :func:`record_stages` takes the axle positions at the
interval's centre ``t_j + h/2`` by default (second-order in h; the positions at ``t_j``, as the
chapter writes ``H(x_i(t_j))``, leave the load ``v h / 2`` behind, which measured 1.1 % moment error
against the forward model at 200 Hz and 40 m/s instead of 0.23 %).  Being the mean load over
the interval, ``P_j`` is closest to the true force at ``t_j + h/2``; the estimators report the
force at ``t_j`` as ``(P_{j-1} + P_j) / 2`` (:func:`loads_at_samples`) and keep the ``P_j`` as
``Estimate.interval_loads``.

**Output** (Eqs. 3.54, 3.75).  The sagging moment at the sensors at ``t_j``::

    Z_j = Q X_j + D_j P_j      [N m]

where ``Q`` holds the moment rows of the FE nodal displacements (:meth:`Beam.moment_rows`, zero on
velocities) and the feedthrough ``D_j`` the exact local moment of an axle inside a sensor's element
(:meth:`Beam.section_correction`), so that the static moment is exact beam theory.  In the modal
model the static flexibility of the discarded modes is added to ``D_j`` (mode-acceleration or
static correction, ``static_correction=True``)::

    D_j += Q (K_b^-1 - V_m diag(omega^-2) V_m^T) H_c(x_j),

which keeps the modal model's static moments exact as well.

**Scaling.**  Displacements are ~1e-3 m and rotations ~1e-4: the model works with a scaled state
``X = T Xs``, ``T = diag(state_scale)``, chosen so that a unit load anywhere on the span gives
``Xs`` of order one.  Every matrix the model exposes (``F``, ``Gamma``, ``Q``, the ``G_j`` of
:class:`Stages`) is in the scaled state; :meth:`StateSpaceModel.physical_state` undoes it.  The
loads stay in N and the moments in N m.

**Regularisation semantics** (shared by DP and MHE): :meth:`StateSpaceModel.load_penalty` turns
the dimensionless lambda into the weight of ``||P||^2`` in N^-2 N^2 m^2 units (see there).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
import math

import numpy as np
import scipy.linalg

from bwim.cache import StructureCache
from bwim.model.bridge import Beam, BridgeParameters, beam_for
from bwim.validation import check_count, check_finite_array, check_positive


@dataclass(frozen=True)
class Stages:
    """The discrete model over one record: what DP and MHE need, stage by stage.

    Attributes
    ----------
    F : (n, n) state transition exp(K* h) in the scaled state (constant).
    Q : (k, n) moment rows [N m per unit scaled state].
    G : (N, n, a) input matrices G_j [scaled state per N]; column i is zero while axle i is not
        active at stage j.
    D : (N, k, a) feedthrough D_j [N m per N = m]; zero columns for inactive axles.
    active : (N, a) bool, axle i on the span at stage j (its load ``P_j[i]`` is estimated).
    positions : (N, a) axle positions used for stage j [m].
    F_blocks : (a, b, c, d) or None
        Modal models: the diagonals of F = [[diag a, diag b], [diag c, diag d]], for O(n^2)
        products (F^T R F in the DP); None when F is dense.
    """

    F: np.ndarray
    Q: np.ndarray
    G: np.ndarray
    D: np.ndarray
    active: np.ndarray
    positions: np.ndarray
    F_blocks: tuple | None = None

    @property
    def n_stages(self) -> int:
        return int(self.G.shape[0])

    @property
    def n_states(self) -> int:
        return int(self.F.shape[0])

    @property
    def n_axles(self) -> int:
        return int(self.G.shape[2])

    @property
    def n_outputs(self) -> int:
        return int(self.Q.shape[0])

    def window(self, start: int, stop: int) -> "Stages":
        """Stages ``start .. stop - 1`` (a moving-horizon window); F, Q are shared."""
        if not (0 <= start < stop <= self.n_stages):
            raise ValueError(f"window: need 0 <= start < stop <= {self.n_stages}, got {start}, {stop}")
        return Stages(F=self.F, Q=self.Q, G=self.G[start:stop], D=self.D[start:stop],
                      active=self.active[start:stop], positions=self.positions[start:stop],
                      F_blocks=self.F_blocks)

    def simulate(self, loads, x0=None):
        """Run the discrete model: moments Z_j and scaled states X_j for loads P_j.

        Parameters
        ----------
        loads : (N, a) P_j [N]; entries of inactive axles are ignored (NaN allowed there).
        x0 : (n,) scaled initial state X_0, default zero (bridge at rest).

        Returns
        -------
        moments : (N, k) Z_j = Q X_j + D_j P_j [N m].
        states : (N + 1, n) X_0 .. X_N (scaled).
        """
        loads = np.asarray(loads, dtype=float)
        if loads.shape != (self.n_stages, self.n_axles):
            raise ValueError(f"Stages.simulate: loads must have shape {(self.n_stages, self.n_axles)}, "
                             f"got {loads.shape}")
        p = np.where(self.active, loads, 0.0)
        if not np.all(np.isfinite(p)):
            raise ValueError("Stages.simulate: loads of active axles must be finite")
        x = np.zeros(self.n_states) if x0 is None else np.asarray(x0, dtype=float).copy()
        states = np.empty((self.n_stages + 1, self.n_states))
        states[0] = x
        for j in range(self.n_stages):
            x = self.F @ x + self.G[j] @ p[j]
            states[j + 1] = x
        moments = states[:-1] @ self.Q.T + np.einsum("jka,ja->jk", self.D, p)
        return moments, states


class StateSpaceModel:
    """Discrete state-space model of the FE beam with sensors (Eqs. 3.62-3.68, 3.75).

    Built once per bridge, sensor set, sample interval and ``modes``; :meth:`stages` then gives the
    time-varying input and feedthrough matrices for any axle positions (any number of axles).

    Parameters
    ----------
    beam : Beam or BridgeParameters
        The FE bridge model.
    sensor_positions : sequence of float
        Sensor sections [m from the left support].
    sample_interval : float
        h [s], the time between samples.
    modes : int
        0 keeps every FE DOF (state of size 2 n_dof); m > 0 keeps the first m modes
        (state [q; q'] of size 2m).
    static_correction : bool
        Modal model only: add the static flexibility of the discarded modes to the feedthrough.
    coordinates : "nodal" or "modal"
        For ``modes = 0``: the state is ``[R; R']`` ("nodal", F dense) or ``[q; q']`` with all
        n_dof modes ("modal": an exact change of basis, not a truncation; F is then made of four
        diagonal blocks, which :attr:`F_blocks` exposes and the DP exploits).
    """

    def __init__(self, beam, sensor_positions, sample_interval: float, modes: int = 0,
                 static_correction: bool = True, coordinates: str = "nodal"):
        if isinstance(beam, BridgeParameters):
            beam = beam_for(beam)
        if not isinstance(beam, Beam):
            raise ValueError(f"StateSpaceModel: beam must be a Beam or BridgeParameters, got {type(beam).__name__}")
        self.beam = beam
        self.h = check_positive("sample_interval", sample_interval)
        modes = check_count("identification.modes", modes)
        if modes > beam.n_dof:
            raise ValueError(f"identification.modes = {modes} exceeds the {beam.n_dof} DOFs of the "
                             f"{beam.elements}-element beam")
        if coordinates not in ("nodal", "modal"):
            raise ValueError(f"identification.coordinates must be 'nodal' or 'modal', got {coordinates!r}")
        self.coordinates = "modal" if modes > 0 else coordinates
        self.requested_modes = modes
        if modes == 0 and self.coordinates == "modal":
            modes = beam.n_dof
            static_correction = False
        self.modes = modes
        pos = check_finite_array("sensors.positions", sensor_positions)
        self.sensor_positions = np.atleast_1d(pos).astype(float)
        self.static_correction = bool(static_correction) and modes > 0
        self._q_phys = beam.moment_rows(self.sensor_positions)  # validates the positions
        self._build()

    # ------------------------------------------------------------------ construction
    def _build(self):
        beam = self.beam
        n_dof = beam.n_dof
        M, K, C = beam.mass_matrix, beam.stiffness_matrix, beam.damping_matrix
        if self.coordinates == "nodal":
            cm = scipy.linalg.cho_factor(M)
            minv_k = scipy.linalg.cho_solve(cm, K)
            minv_c = scipy.linalg.cho_solve(cm, C)
            n = 2 * n_dof
            A = np.zeros((n, n))
            A[:n_dof, n_dof:] = np.eye(n_dof)
            A[n_dof:, :n_dof] = -minv_k
            A[n_dof:, n_dof:] = -minv_c
            B = np.zeros((n, n_dof))
            B[n_dof:] = scipy.linalg.cho_solve(cm, np.eye(n_dof))  # M_b^-1 applied to unit nodal forces
            out = np.hstack([self._q_phys, np.zeros_like(self._q_phys)])
            # static response per unit nodal force pattern: R = K^-1 H^T
            flex = scipy.linalg.solve(K, self._probe_loads().T, assume_a="pos")  # (n_dof, n_probe)
            s_r = np.max(np.abs(flex), axis=1)
            omega1 = beam.angular_frequencies[0]
            scale = np.concatenate([s_r, omega1 * s_r])
        else:
            m = self.modes
            V = beam.mode_shapes[:, :m]
            w = beam.angular_frequencies[:m]
            xi = beam.modal_damping_ratios[:m]
            n = 2 * m
            A = np.zeros((n, n))
            A[:m, m:] = np.eye(m)
            A[m:, :m] = -np.diag(w**2)
            A[m:, m:] = -np.diag(2 * xi * w)
            B = np.zeros((n, n_dof))
            B[m:] = V.T
            out = np.hstack([self._q_phys @ V, np.zeros((self._q_phys.shape[0], m))])
            gen = np.abs(V.T @ self._probe_loads().T).max(axis=1)  # (m,) modal force per unit load
            gen = np.maximum(gen, 1e-6 * gen.max())  # modes a load hardly excites
            s_q = gen / w**2
            scale = np.concatenate([s_q, w * s_q])
        scale = np.where(scale > 0, scale, 1.0)
        self.continuous_matrix = A      # K* (physical state)
        self.continuous_input = B       # B (physical state per nodal force)
        F, Gamma = zoh_discretise(A, B, self.h)
        self.state_scale = scale
        F = F * (1.0 / scale)[:, None] * scale[None, :]
        self.F_blocks = None
        if self.modes > 0:
            # uncoupled modes: F = [[diag a, diag b], [diag c, diag d]] exactly (expm leaves only
            # round-off elsewhere, which is dropped so that dense and structured products agree)
            m = self.modes
            i = np.arange(m)
            a, b, c, d = F[i, i], F[i, m + i], F[m + i, i], F[m + i, m + i]
            self.F_blocks = (a, b, c, d)
            F = np.zeros_like(F)
            F[i, i], F[i, m + i], F[m + i, i], F[m + i, m + i] = a, b, c, d
        self.F = F
        self.Gamma = Gamma / scale[:, None]
        self.Q = out * scale[None, :]
        if self.static_correction:
            V = beam.mode_shapes[:, :self.modes]
            w = beam.angular_frequencies[:self.modes]
            static_rows = scipy.linalg.solve(K, self._q_phys.T, assume_a="pos").T  # Q K^-1
            self._residual_rows = static_rows - (self._q_phys @ V) / w**2 @ V.T
        else:
            self._residual_rows = None

    def _probe_loads(self) -> np.ndarray:
        """H(x) at every node and element quarter point inside the span (rows)."""
        b = self.beam
        x = np.linspace(0.0, b.span, 4 * b.elements + 1)[1:-1]
        return b.load_vector(x)

    # ------------------------------------------------------------------ properties
    @property
    def n_states(self) -> int:
        return int(self.F.shape[0])

    @property
    def n_sensors(self) -> int:
        return int(self.Q.shape[0])

    @cached_property
    def moment_scale(self) -> float:
        """g [m]: RMS over the sensors of the static moment at a sensor per unit load on it.

        ``g_s`` = moment at sensor s from a unit static load at x_s (the peak of its influence
        line, ``x_s (L - x_s) / L`` on a simply supported span); ``g = sqrt(mean g_s^2)``.
        """
        g = np.array([self.static_moments(np.array([x]))[0, s] for s, x in enumerate(self.sensor_positions)])
        return float(np.sqrt(np.mean(g**2)))

    def load_penalty(self, lam: float) -> float:
        """rho = lambda k g^2 [m^2]: the weight of ||P_j||^2 against ||Z_j - Z_hat_j||^2 (Eq. 3.74).

        The objective of Method II is, per sample, ``||Z_j - Z_hat_j||^2 + rho ||P_j||^2`` with
        moments in N m and loads in N, i.e. ``(1/(k g^2)) ||Z_j - Z_hat_j||^2 + lambda ||P_j||^2``:
        lambda is dimensionless, independent of the vehicle's weight, of the number of sensors k
        and of the bridge's size; lambda = 1 weighs a load P as much as the squared misfit a static
        load P standing on a sensor would leave at each of the k sensors.
        """
        lam = float(lam)
        if not (math.isfinite(lam) and lam > 0):
            raise ValueError(f"regularization (lambda) must be a positive number, got {lam!r}")
        return lam * self.n_sensors * self.moment_scale**2

    def physical_state(self, scaled) -> np.ndarray:
        """X = T Xs: [R; R'] (full FE) or [q; q'] (modal) from the scaled state (..., n)."""
        return np.asarray(scaled) * self.state_scale

    def physical_displacements(self, scaled) -> np.ndarray:
        """Nodal displacements R (..., n_dof) from scaled states (modal: R = V_m q)."""
        x = self.physical_state(scaled)
        if self.coordinates == "nodal":
            return x[..., : self.beam.n_dof]
        return x[..., : self.modes] @ self.beam.mode_shapes[:, : self.modes].T

    # ------------------------------------------------------------------ time-varying matrices
    def input_matrix(self, positions) -> np.ndarray:
        """G(x) = Gamma H_c(x) for loads at ``positions`` (a,) -> (n, a) (Eq. 3.68)."""
        x = np.atleast_1d(np.asarray(positions, dtype=float))
        return self.Gamma @ self.beam.load_vector(x).T

    def feedthrough(self, positions) -> np.ndarray:
        """D(x) [m] for loads at ``positions`` (a,) -> (k, a): Z = Q X + D P."""
        x = np.atleast_1d(np.asarray(positions, dtype=float))
        d = self.beam.section_correction(self.sensor_positions, x).T
        if self._residual_rows is not None:
            d = d + self._residual_rows @ self.beam.load_vector(x).T
        return d

    def static_moments(self, positions) -> np.ndarray:
        """Moments at the sensors [N m per N] of unit static loads at ``positions`` -> (a, k).

        The steady state of the discrete model under a constant load: ``Q (I - F)^-1 G + D``.
        """
        x = np.atleast_1d(np.asarray(positions, dtype=float))
        xs = np.linalg.solve(np.eye(self.n_states) - self.F, self.input_matrix(x))
        return (self.Q @ xs + self.feedthrough(x)).T

    def stages(self, positions, active=None) -> Stages:
        """The model over a record with axle positions ``positions`` (N, a) [m].

        Row j holds the positions at which the loads P_j act over [t_j, t_{j+1}).  ``active``
        (N, a) bool defaults to the axles strictly inside the span, 0 < x < L; inactive axles get
        zero columns in G_j and D_j.
        """
        pos = np.asarray(positions, dtype=float)
        if pos.ndim == 1:
            pos = pos[:, None]
        if pos.ndim != 2 or pos.shape[0] == 0 or pos.shape[1] == 0:
            raise ValueError(f"axle positions must be an (N, n_axles) array, got shape {pos.shape}")
        if not np.all(np.isfinite(pos)):
            raise ValueError("axle positions must be finite")
        if active is None:
            active = (pos > 0.0) & (pos < self.beam.span)
        active = np.asarray(active, dtype=bool)
        if active.shape != pos.shape:
            raise ValueError(f"active must have the shape of positions {pos.shape}, got {active.shape}")
        N, a = pos.shape
        flat = pos.reshape(-1)
        G = (self.Gamma @ self.beam.load_vector(flat).T).T.reshape(N, a, self.n_states).transpose(0, 2, 1)
        D = self.feedthrough(flat).T.reshape(N, a, self.n_sensors).transpose(0, 2, 1)
        mask = active[:, None, :]
        G = np.where(mask, G, 0.0)
        D = np.where(mask, D, 0.0)
        return Stages(F=self.F, Q=self.Q, G=np.ascontiguousarray(G), D=np.ascontiguousarray(D),
                      active=active, positions=pos, F_blocks=self.F_blocks)


def zoh_discretise(A, B, h: float):
    """F = exp(A h) and Gamma = int_0^h exp(A s) ds B by one augmented exponential (Van Loan).

    ``expm([[A, B], [0, 0]] h) = [[F, Gamma], [0, I]]``: the exact discretisation of
    ``x' = A x + B u`` with u held over the step (Eqs. 3.64-3.66, without A^-1).
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    n, m = B.shape
    aug = np.zeros((n + m, n + m))
    aug[:n, :n] = A
    aug[:n, n:] = B
    E = scipy.linalg.expm(aug * h)
    return E[:n, :n], E[:n, n:]


def axle_positions(problem, t) -> np.ndarray:
    """x_i(t) = v (t - entry_time) - offset_i [m] for every axle (N, a), front axle first
    (:meth:`bwim.problem.Problem.axle_positions`: every passage of the event)."""
    return np.asarray(problem.axle_positions(np.asarray(t, dtype=float)), dtype=float)


def model_for_problem(problem, sample_interval: float, modes: int | None = None,
                      static_correction: bool = True, coordinates: str = "nodal") -> StateSpaceModel:
    """The :class:`StateSpaceModel` of a problem's bridge and sensors (cached per structure)."""
    if modes is None:
        modes = problem.identification.modes
    bridge_key = problem.bridge
    try:
        hash(bridge_key)
    except TypeError:  # a bridge description with unhashable fields: key on its text
        bridge_key = repr(problem.bridge)
    key = (bridge_key, tuple(problem.sensor_positions), round(float(sample_interval), 15),
           int(modes), bool(static_correction), coordinates)
    # an unhashable bridge cannot key the beam cache either: its beam is assembled afresh
    beam = beam_for(problem.bridge) if bridge_key is problem.bridge else Beam(problem.bridge)
    return MODEL_CACHE.get_or_build(key, lambda: StateSpaceModel(
        beam, problem.sensor_positions, sample_interval, modes=modes,
        static_correction=static_correction, coordinates=coordinates))


MODEL_CACHE = StructureCache("statespace_model", maxsize=16)
"""State-space models by (bridge, sensors, h, modes, options): a study over modes or sampling
rates of a few bridges stays within 16, and a model holds dense n_states^2 matrices."""


LOAD_POSITIONS = ("midpoint", "start")


def record_stages(problem, record, model: "StateSpaceModel", load_position: str = "midpoint") -> Stages:
    """The model's stages over a record: axle positions from the problem's geometry at ``t_j``
    ("start") or at ``t_j + h/2`` ("midpoint", the centre of the interval the load is held over)."""
    if load_position not in LOAD_POSITIONS:
        raise ValueError(f"load_position must be one of {LOAD_POSITIONS}, got {load_position!r}")
    t = np.asarray(record.t, dtype=float)
    shift = 0.5 * model.h if load_position == "midpoint" else 0.0
    pos = axle_positions(problem, t + shift)
    active = (pos > 0.0) & (pos < problem.bridge.span)
    return model.stages(pos, active=active)


def loads_at_samples(interval_loads, active=None) -> np.ndarray:
    """Axle loads at the sample times t_j from the loads held over the intervals [N].

    ``P_j`` (the unknown of DP and MHE) is the mean load over ``[t_j, t_{j+1})``, i.e. the force
    at ``t_j + h/2`` to O(h^2).  Reported at ``t_j`` as it stands it lags by half a sample, which
    is 0.39 rad of phase for a 25 Hz load at 200 Hz (1.2-1.5 % load error, Eq. 3.86, on
    ``problems/two_moving_forces.toml`` before any noise).  The force at ``t_j`` is, to O(h^2),
    the mean of the two intervals that meet there::

        P(t_j) = (P_{j-1} + P_j) / 2,

    and ``P_j`` itself at an axle's first sample on the span (``P_{j-1}`` does not exist).
    NaN (axle off the span) stays NaN.  ``active`` (N, a) marks the intervals whose loads are
    unknowns; by default the finite entries.
    """
    P = np.asarray(interval_loads, dtype=float)
    if P.ndim != 2:
        raise ValueError(f"interval loads must be an (N, n_axles) array, got shape {P.shape}")
    ok = np.isfinite(P) if active is None else np.asarray(active, dtype=bool)
    if ok.shape != P.shape:
        raise ValueError(f"active must have the shape of the loads {P.shape}, got {ok.shape}")
    out = np.where(ok, P, np.nan)
    both = ok[1:] & ok[:-1]
    out[1:][both] = 0.5 * (P[1:][both] + P[:-1][both])
    return out


def uniform_record(problem, record):
    """``(t, Z, h)`` of a record for Method II, checked: at least 3 samples, moments (samples,
    sensors) and finite, uniform sampling (interval h [s]); errors name the field."""
    t = np.asarray(record.t, dtype=float)
    z = np.asarray(record.measured_moments, dtype=float)
    if t.ndim != 1 or t.size < 3:
        raise ValueError(f"record.t must have at least 3 samples, got shape {t.shape}")
    if z.shape != (t.size, len(problem.sensor_positions)):
        raise ValueError(f"record.measured_moments must have shape {(t.size, len(problem.sensor_positions))} "
                         f"(samples, sensors), got {z.shape}")
    if not np.all(np.isfinite(z)):
        raise ValueError("record.measured_moments must be finite")
    dt = np.diff(t)
    h = float(np.median(dt))
    if not np.all(np.abs(dt - h) <= 1e-6 * h):
        raise ValueError(f"record.t must be uniformly sampled for Method II (intervals from "
                         f"{dt.min()} to {dt.max()} s)")
    return t, z, h
