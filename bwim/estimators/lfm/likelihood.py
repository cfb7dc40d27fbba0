"""The prediction-error log-likelihood as a CasADi graph, and its maximisation by Ipopt.

The filter of :mod:`bwim.estimators.lfm.smoother`, written once per structure as an SX step
function (the update ``P - W^T W`` with ``W = L^-1 C P``, ``L`` the Cholesky factor of the
innovation covariance, then the prediction ``A P A^T + Q``; compiled to C with its adjoint and
kept on disk, :func:`compiled_step`) and folded over the record with
``mapaccum``; the load prior's exact discretisation (Van Loan, by a differentiable
scaling-and-squaring Taylor exponential, :func:`bwim.estimators.lfm.kernels.expm_taylor`) comes
before it in the same graph.  So the log-likelihood's gradient in the hyperparameters is exact
(reverse mode; checked against finite differences in the tests) and the hyperparameters are
fitted by maximum marginal likelihood (type-II maximum likelihood; Sarkka 2013, ch. 12) with
Ipopt over the log-parameters under bounds, limited-memory Hessian, from one start or a few.

The hyperparameters theta (all logs, internal units of :mod:`bwim.estimators.lfm.augmented`):
for each group (one shared by every axle, or one an axle) and each component its parameters
(:data:`bwim.estimators.lfm.kernels.PARAMETERS`; sigma / L0), then each sensor's noise standard
deviation / (g L0).  A coupled structure (:class:`~bwim.estimators.lfm.kernels.CoupledPrior`)
has per component its dynamics, axle 1's gain, the other axles' signed gains (not logs:
:meth:`LFMStructure.signed`) and every axle's own sigma; its process noise is full over the
axles' states.  Standard errors come from the curvature of the log-likelihood at the
maximum (the inverse of the Hessian of -log p in theta, by central differences of the exact
gradient), in log terms; ``se(value) = value * se(log value)``.
"""
from __future__ import annotations

from dataclasses import dataclass
import math

import casadi as ca
import numpy as np

from bwim.cache import StructureCache
from bwim.estimators.lfm.kernels import (PARAMETERS, component, coupled_blocks, expm_taylor, output_index,
                                         state_size)


DELAYED_GAIN_UNIT = 0.05
"""The unit of a delayed structure's signed gains in theta (:attr:`LFMStructure.signed_unit`)."""


@dataclass(frozen=True)
class LFMStructure:
    """What the likelihood graph is built for (a cache key with the record's length).

    kinds : component kinds of each axle's prior.  n_axles, n_sensors.  shared : one set of
    hyperparameters for all axles (else one an axle).
    """

    kinds: tuple
    n_axles: int
    n_sensors: int
    shared: bool = True
    coupled: bool = False
    delays: tuple | None = None
    road: tuple = ()
    cross: bool = False

    @property
    def delayed(self) -> bool:
        """A delayed-road prior (:class:`~bwim.estimators.lfm.kernels.DelayedPrior`): ``delays``
        [s] of the axles (0 for axle 1), ``road`` per component True where the delayed road drives
        it, False where each axle has its own; ``cross``: every axle takes every axle's road
        through its own gains (else each axle its own road only; :meth:`takes`)."""
        return self.delays is not None

    @property
    def groups(self) -> int:
        return 1 if (self.shared or self.coupled or self.delayed) else self.n_axles

    @property
    def per_group(self) -> int:
        if self.coupled:
            return len(self._coupled_names())
        if self.delayed:
            return len(self._delayed_names())
        return sum(len(PARAMETERS[k]) for k in self.kinds)

    def takes(self, j: int, i: int) -> bool:
        """Whether axle j's load takes axle i's road (a delayed structure's gain exists)."""
        return self.cross or i == j

    def _delayed_names(self) -> list[tuple[str, bool]]:
        """(name, signed) of the delayed-road prior's parameters: per road component its
        dynamics, the gains of every axle on every axle's road (axle 1 on its own road in phase only,
        positive: it fixes the latent road's sign; the rest signed) and every axle's residual
        sigma (its own part of the same dynamics, so the axles' loads are not fully coherent and
        the independent-axle prior is nested), per own component its dynamics and every axle's sigma."""
        out = []
        quad = ("gain_n", "quadrature_gain_n", "quadrature2_gain_n")
        a = self.n_axles
        for c, (k, rd) in enumerate(zip(self.kinds, self.road)):
            who = "road" if rd else "own"
            out += [(f"{who}: {k} {c + 1} {p}", False) for p in PARAMETERS[k][:-1]]
            if rd:
                for j in range(a):
                    for i in (i for i in range(a) if self.takes(j, i)):
                        for p in range(1 if (i == j == 0) else state_size(k)):
                            out.append((f"axle {j + 1} from road {i + 1}: {k} {c + 1} {quad[p]}", (i, j) != (0, 0)))
                out += [(f"axle {j + 1}: {k} {c + 1} residual_sigma_n", False) for j in range(a)]
            else:
                out += [(f"axle {j + 1}: {k} {c + 1} sigma_n", False) for j in range(a)]
        return out

    def split_delayed(self, values):
        """(road kinds, road dynamics, gains, own kinds, own dynamics, own sigmas, noise) of a
        delayed structure from theta's values, in the layout of
        :func:`~bwim.estimators.lfm.kernels.delayed_blocks`; a road component's residuals are
        an own component of its dynamics, so the own components are every component in order."""
        a = self.n_axles
        rk, rdyn, gains, ok, odyn, osig = [], [], [], [], [], []
        i = 0
        for k, rd in zip(self.kinds, self.road):
            nd = len(PARAMETERS[k]) - 1
            dyn = tuple(values[i + r] for r in range(nd))
            i += nd
            if rd:
                g = []
                for j in range(a):
                    row = []
                    for ii in range(a):
                        if not self.takes(j, ii):
                            row.append((0.0,))
                            continue
                        m = 1 if (ii == j == 0) else state_size(k)
                        row.append(tuple(values[i + r] for r in range(m)))
                        i += m
                    g.append(tuple(row))
                rk.append(k)
                rdyn.append(dyn)
                gains.append(tuple(g))
                ok.append(k)
                odyn.append(dyn)
                osig.append(tuple(values[i + r] for r in range(a)))
                i += a
            else:
                ok.append(k)
                odyn.append(dyn)
                osig.append(tuple(values[i + r] for r in range(a)))
                i += a
        noise = [values[i + s] for s in range(self.n_sensors)]
        return tuple(rk), tuple(rdyn), tuple(gains), tuple(ok), tuple(odyn), tuple(osig), noise

    def _coupled_names(self) -> list[tuple[str, bool]]:
        """(name, signed) of the coupled prior's parameters (:class:`~bwim.estimators.lfm.kernels.
        CoupledPrior`): per component its dynamics, axle 1's in-phase gain (positive: it fixes the
        latent force's sign and phase), every other axle's gain coefficients (signed), then every
        axle's own part's sigma."""
        out = []
        quad = ("gain_n", "quadrature_gain_n", "quadrature2_gain_n")
        for c, k in enumerate(self.kinds):
            out += [(f"coupled: {k} {c + 1} {p}", False) for p in PARAMETERS[k][:-1]]
            out.append((f"axle 1: {k} {c + 1} gain_n", False))
            for i in range(1, self.n_axles):
                out += [(f"axle {i + 1}: {k} {c + 1} {quad[p]}", True) for p in range(state_size(k))]
            out += [(f"axle {i + 1}: {k} {c + 1} sigma_n", False) for i in range(self.n_axles)]
        return out

    def signed(self) -> tuple:
        """Per parameter of theta: True where theta is the value itself (a signed gain), False
        where it is the log of the value."""
        if self.delayed:
            return tuple(sg for _, sg in self._delayed_names()) + (False,) * self.n_sensors
        if not self.coupled:
            return (False,) * self.n_theta
        return tuple(sg for _, sg in self._coupled_names()) + (False,) * self.n_sensors

    @property
    def signed_unit(self) -> float:
        """The unit of theta's signed entries (internal load units): a delayed structure's gains
        are ``signed_unit * theta``, of order one at a gain of a few per cent of the load scale
        (the logs' order), which keeps the limited-memory Hessian's scaling even."""
        return DELAYED_GAIN_UNIT if self.delayed else 1.0

    def values(self, theta):
        """The values from theta (exp of the logs, the signed gains times :attr:`signed_unit`;
        NumPy or CasADi)."""
        sg = self.signed()
        u = self.signed_unit
        if isinstance(theta, np.ndarray):
            return np.where(sg, u * theta, np.exp(np.where(sg, 0.0, theta)))
        return [u * theta[i] if sg[i] else ca.exp(theta[i]) for i in range(self.n_theta)]

    def split_coupled(self, values):
        """(dynamics, gains, residual, noise) of a coupled structure from theta's values, in the
        layout of :class:`~bwim.estimators.lfm.kernels.CoupledPrior`."""
        dyn, gains, resid = [], [], []
        i = 0
        for k in self.kinds:
            nd = len(PARAMETERS[k]) - 1
            m = state_size(k)
            dyn.append(tuple(values[i + r] for r in range(nd)))
            i += nd
            g = [tuple([values[i]] + [0.0] * (m - 1))]
            i += 1
            for _ in range(1, self.n_axles):
                g.append(tuple(values[i + r] for r in range(m)))
                i += m
            gains.append(tuple(g))
            resid.append(tuple(values[i + r] for r in range(self.n_axles)))
            i += self.n_axles
        noise = [values[i + s] for s in range(self.n_sensors)]
        return tuple(dyn), tuple(gains), tuple(resid), noise

    @property
    def n_theta(self) -> int:
        return self.groups * self.per_group + self.n_sensors

    @property
    def dyn_states(self) -> int:
        """Dynamic states of one axle."""
        return sum(state_size(k) for k in self.kinds)

    def names(self) -> list[str]:
        if self.delayed:
            return [nm for nm, _ in self._delayed_names()] + [f"sensor {s + 1} noise_std_Nm"
                                                               for s in range(self.n_sensors)]
        if self.coupled:
            return [nm for nm, _ in self._coupled_names()] + [f"sensor {s + 1} noise_std_Nm"
                                                               for s in range(self.n_sensors)]
        out = []
        for g in range(self.groups):
            who = "all axles" if self.shared else f"axle {g + 1}"
            for c, k in enumerate(self.kinds):
                out += [f"{who}: {k} {c + 1} {p}" for p in PARAMETERS[k]]
        out += [f"sensor {s + 1} noise_std_Nm" for s in range(self.n_sensors)]
        return out

    def split(self, values):
        """(per-axle list of per-component parameter tuples, noise list) from theta's values."""
        groups = []
        i = 0
        for _ in range(self.groups):
            comps = []
            for k in self.kinds:
                m = len(PARAMETERS[k])
                comps.append(tuple(values[i + r] for r in range(m)))
                i += m
            groups.append(tuple(comps))
        noise = [values[i + s] for s in range(self.n_sensors)]
        axles = [groups[0 if self.shared else a] for a in range(self.n_axles)]
        return axles, noise


def _hl(structure: LFMStructure) -> np.ndarray:
    a, m = structure.n_axles, structure.dyn_states
    Hl = np.zeros((a, a + a * m))
    for i in range(a):
        Hl[i, i] = 1.0
        j = a + i * m
        for k in structure.kinds:
            Hl[i, j + output_index(k)] = 1.0
            j += state_size(k)
    return Hl


def _step_inputs(n: int, nb: int, a: int, k: int, modal: bool, tri):
    """The filter step's common symbols: the state x (n), P's lower half Pv and the symmetric P, the
    bridge's G_j (nb, a), D_j (k, a), the moments z_j (k), the noise variances R (k), the
    transition's symbol and F (:func:`_bridge_transition`) and the output matrix Q (k, nb)."""
    x = ca.SX.sym("x", n)
    Pv = ca.SX.sym("P", len(tri))
    P = _symmetric({ij: Pv[t] for t, ij in enumerate(tri)}, n)
    G = ca.SX.sym("G", nb, a)
    D = ca.SX.sym("D", k, a)
    z = ca.SX.sym("z", k)
    R = ca.SX.sym("R", k)
    Fb, F = _bridge_transition(modal, nb)
    return x, Pv, P, G, D, z, R, Fb, F, ca.SX.sym("Q", k, nb)


def _time_update(A, Qp, xf, Pf, tri):
    """The prediction ``x+ = A x_f``, ``P+ = A P_f A^T + Qp`` (its lower half, ``tri``)."""
    M = ca.mtimes(Pf, A.T)
    return ca.mtimes(A, xf), ca.vertcat(*[ca.mtimes(A[i, :], M[:, j]) + Qp[i, j] for i, j in tri])


def _bridge_transition(modal: bool, nb: int):
    """The bridge's transition as an input of the step: (the symbol, F); modal F is four diagonal blocks."""
    if modal:
        Fb = ca.SX.sym("Fblocks", nb // 2, 4)
        return Fb, ca.blockcat([[ca.diag(Fb[:, 0]), ca.diag(Fb[:, 1])], [ca.diag(Fb[:, 2]), ca.diag(Fb[:, 3])]])
    Fb = ca.SX.sym("F", nb, nb)
    return Fb, Fb


def _measurement_update(x, P, C, z, R, tri, n):
    """One Kalman measurement update in SX: (log-likelihood of z, x_filtered, P_filtered).

    ``S = C P C^T + diag(R)`` by an unrolled Cholesky factor L, then forward substitution with L
    (``W = L^-1 C P``, ``y = L^-1 e``): ``ll = -sum log L_ii - y^T y / 2 - k log(2 pi) / 2``,
    ``x_f = x + W^T y``, ``P_f = P - W^T W`` (its lower half, ``tri``)."""
    k = C.shape[0]
    CP = ca.mtimes(C, P)
    S = ca.mtimes(CP, C.T) + ca.diag(R)
    L = _chol(S, k)
    e = z - ca.mtimes(C, x)
    Wr, yr = [], []
    for i in range(k):
        w_i = CP[i, :]
        y_i = e[i]
        for r in range(i):
            w_i = w_i - L[i][r] * Wr[r]
            y_i = y_i - L[i][r] * yr[r]
        Wr.append(w_i / L[i][i])
        yr.append(y_i / L[i][i])
    W = ca.vertcat(*Wr)
    y = ca.vertcat(*yr)
    ll = -sum(ca.log(L[i][i]) for i in range(k)) - 0.5 * ca.dot(y, y) - 0.5 * k * math.log(2 * math.pi)
    xf = x + ca.mtimes(W.T, y)
    Pf = _symmetric({(i, j): P[i, j] - ca.dot(W[:, i], W[:, j]) for i, j in tri}, n)
    return ll, xf, Pf


def _chol(S, k):
    L = [[0] * k for _ in range(k)]
    for i in range(k):
        for j in range(i + 1):
            s = S[i, j] - sum(L[i][r] * L[j][r] for r in range(j))
            L[i][j] = ca.sqrt(s) if i == j else s / L[j][j]
    return L


def _lower(n: int):
    """The (i, j), i >= j, of an n x n matrix, column by column: the stored half of a covariance."""
    return [(i, j) for j in range(n) for i in range(j, n)]


def _symmetric(entries: dict, n: int) -> ca.SX:
    """The symmetric SX matrix from its lower entries {(i, j): expression}."""
    M = ca.SX(n, n)
    for (i, j), v in entries.items():
        M[i, j] = v
        if i != j:
            M[j, i] = v
    return M


def _step_function(structure: LFMStructure, nb: int, modal: bool) -> ca.Function:
    """One filter step in SX: (x, P, G_j, D_j, z_j, Adyn, Qdyn, R, F, Q) -> (x+, P+, log p(z_j)).

    The covariances P, P+ are passed as their lower halves (:func:`_lower`), and only those are
    computed: P is symmetric by construction (no symmetrisation needed) and the step and its
    adjoint hold about half the instructions of the full matrices'.
    """
    a, k, m = structure.n_axles, structure.n_sensors, structure.dyn_states
    if structure.delayed:
        return _delayed_step_function(structure, nb, modal)
    Hl = ca.DM(_hl(structure))
    n = nb + Hl.shape[1]
    tri = _lower(n)
    x, Pv, P, G, D, z, R, Fb, F, Q = _step_inputs(n, nb, a, k, modal, tri)
    Ad = ca.SX.sym("Adyn", m, a * m)
    # coupled: the axles' process noises are correlated, so Qdyn is the whole (a m, a m) block
    Qd = ca.SX.sym("Qdyn", a * m, a * m) if structure.coupled else ca.SX.sym("Qdyn", m, a * m)
    ll, xf, Pf = _measurement_update(x, P, ca.horzcat(Q, ca.mtimes(D, Hl)), z, R, tri, n)
    # the transition: bridge [F, G Hl], weights constant, each axle's components block-diagonal
    blocks = [ca.SX.eye(a)]
    qblocks = [ca.SX.zeros(a, a)]
    for i in range(a):
        j = 0
        for kind in structure.kinds:
            s = state_size(kind)
            blocks.append(Ad[j:j + s, i * m + j:i * m + j + s])
            qblocks.append(Qd[j:j + s, i * m + j:i * m + j + s])
            j += s
    Al = ca.diagcat(*blocks)
    A = ca.blockcat([[F, ca.mtimes(G, Hl)], [ca.SX.zeros(Hl.shape[1], nb), Al]])
    Qp = ca.diagcat(ca.SX.zeros(nb + a, nb + a), Qd) if structure.coupled else \
        ca.diagcat(ca.SX.zeros(nb, nb), *qblocks)
    xn, Pn = _time_update(A, Qp, xf, Pf, tri)
    return ca.Function("lfm_filter_step", [x, Pv, G, D, z, Ad, Qd, R, Fb, Q], [xn, Pn, ll])


def delayed_patterns(structure: LFMStructure):
    """The sparsity of a delayed structure's (Adyn, Qdyn, Hd) (NumPy booleans), from the
    structure alone (a numerical evaluation's exact zeros may depend on the BLAS's summation order,
    and the compiled step is named by its code): the road block's transition is each Pade
    approximant's block, each copy's own block and, for a later axle's road, its approximant's
    columns; its noise is dense (one white input); the own components' blocks are diagonal; Hd
    holds the gains (axle 1 on its own road in phase only) and the own sigmas."""
    from bwim.estimators.lfm.kernels import PADE_ORDER

    a = structure.n_axles
    pades = [PADE_ORDER if t > 0 else 0 for t in structure.delays[1:]]
    npd = sum(pades)
    road = [k for k, r in zip(structure.kinds, structure.road) if r]
    own = list(structure.kinds)           # a road component's residuals, the own components (split_delayed)
    nr = npd + a * sum(state_size(k) for k in road)
    n = nr + a * sum(state_size(k) for k in own)
    mA = np.zeros((n, n), bool)
    mQ = np.zeros((n, n), bool)
    mH = np.zeros((a, n), bool)
    p0 = np.cumsum([0] + pades)
    for i in range(a - 1):
        mA[p0[i]:p0[i + 1], p0[i]:p0[i + 1]] = True
    mQ[:nr, :nr] = True
    r = npd
    for k in road:
        m = state_size(k)
        for i in range(a):
            mA[r:r + m, r:r + m] = True
            if i > 0:
                mA[r:r + m, p0[i - 1]:p0[i]] = True
            for j in (j for j in range(a) if structure.takes(j, i)):
                if i == j == 0:
                    mH[j, r + output_index(k)] = True
                else:
                    mH[j, r:r + m] = True
            r += m
    for k in own:
        m = state_size(k)
        for i in range(a):
            mA[r:r + m, r:r + m] = True
            mQ[r:r + m, r:r + m] = True
            mH[i, r + output_index(k)] = True
            r += m
    return mA, mQ, mH


def _sparse_sym(name, mask):
    r, c = np.nonzero(mask)
    sp = ca.Sparsity.triplet(mask.shape[0], mask.shape[1], r.tolist(), c.tolist())
    return ca.SX.sym(name, sp), sp


def _delayed_step_function(structure: LFMStructure, nb: int, modal: bool) -> ca.Function:
    """The filter step of a delayed-road structure: as :func:`_step_function`, with the dynamic
    block's transition, noise and load map (which holds the gains) full inputs of their sparsity:
    (x, P, G_j, D_j, z_j, Adyn, Qdyn, Hd, R, F, Q) -> (x+, P+, log p(z_j))."""
    a, k = structure.n_axles, structure.n_sensors
    mA, mQ, mH = delayed_patterns(structure)
    nd = mA.shape[0]
    Ad, _ = _sparse_sym("Adyn", mA)
    Qd, _ = _sparse_sym("Qdyn", mQ | mQ.T)
    Hd, _ = _sparse_sym("Hd", mH)
    Hl = ca.horzcat(ca.SX.eye(a), Hd)
    n = nb + a + nd
    tri = _lower(n)
    x, Pv, P, G, D, z, R, Fb, F, Q = _step_inputs(n, nb, a, k, modal, tri)
    ll, xf, Pf = _measurement_update(x, P, ca.horzcat(Q, ca.mtimes(D, Hl)), z, R, tri, n)
    A = ca.blockcat([[F, ca.mtimes(G, Hl)], [ca.SX.zeros(a + nd, nb), ca.diagcat(ca.SX.eye(a), Ad)]])
    xn, Pn = _time_update(A, ca.diagcat(ca.SX.zeros(nb + a, nb + a), Qd), xf, Pf, tri)
    return ca.Function("lfm_filter_step", [x, Pv, G, D, z, Ad, Qd, Hd, R, Fb, Q], [xn, Pn, ll])


COMPILER_FLAGS = ("-O2", "-fPIC", "-shared")


def compiled_step(step: ca.Function) -> ca.Function:
    """The filter step and its reverse derivative as C, compiled once into the disk cache.

    The step (~17k SX instructions on the reference crossing) and its adjoint (~44k) are
    generated by ``casadi.CodeGenerator`` into one C file and compiled with the machine's C
    compiler into a shared library in :func:`bwim.model.compiled.cache_folder`, named by a hash
    of the code: a later process, or another record length, loads it without compiling.  Loaded
    by ``casadi.external``, which finds the adjoint ``adj1_lfm_filter_step`` in the same library,
    so the likelihood's reverse gradient runs compiled code in both sweeps.  Without a C compiler
    (or if it fails) the SX step is returned unchanged: the same values, several times slower.
    """
    import hashlib
    import os
    from pathlib import Path
    import subprocess
    import tempfile

    from bwim.model.compiled import c_compiler, cache_folder

    try:
        cc = c_compiler()
    except RuntimeError:
        return step
    name = step.name()
    with tempfile.TemporaryDirectory() as tmp:
        cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        cg.add(step)
        cg.add(step.reverse(1))
        cg.generate(tmp + "/")
        source = Path(tmp, f"{name}.c")
        digest = hashlib.sha256(source.read_bytes() + " ".join(COMPILER_FLAGS).encode()).hexdigest()[:16]
        folder = cache_folder()
        lib = folder / f"{name}_{digest}.so"
        if not lib.exists():
            partial = folder / f"{lib.name}.{os.getpid()}.tmp"
            done = subprocess.run([cc, *COMPILER_FLAGS, str(source), "-o", str(partial), "-lm"],
                                  capture_output=True, text=True)
            if done.returncode != 0:
                partial.unlink(missing_ok=True)
                return step
            partial.replace(lib)   # atomic: parallel processes may compile the same library
    return ca.external(name, str(lib))


def load_blocks(structure: LFMStructure, axle_params, h: float, squarings: int):
    """(Adyn, Qdyn, Pinf blocks) of every axle, CasADi expressions (or NumPy) of the parameters."""
    Ads, Qds, Ps = [], [], []
    from bwim.estimators.lfm.kernels import van_loan

    for comps in axle_params:
        Aa, Qa, Pa = [], [], []
        for kind, par in zip(structure.kinds, comps):
            F, Lq, Pinf = component(kind, par)
            Ad, Qd = van_loan(F, Lq, h, squarings)
            Aa.append(Ad)
            Qa.append(Qd)
            Pa.append(Pinf)
        Ads.append(ca.diagcat(*Aa))
        Qds.append(ca.diagcat(*Qa))
        Ps.append(ca.diagcat(*Pa))
    return Ads, Qds, Ps


@dataclass(frozen=True)
class LikelihoodGraph:
    """The built graph: ``loglik(theta, p)`` and its gradient, and the Ipopt solver over theta.

    ``p`` = [vec F (or its blocks), vec Q, vec G (nb x a N), vec D (k x a N), vec Z (k x N), s_w].
    """

    structure: LFMStructure
    n_bridge: int
    n_stages: int
    modal: bool
    loglik: ca.Function       # (theta, p) -> log p(Z) (internal units)
    gradient: ca.Function     # (theta, p) -> d log p / d theta
    solver: ca.Function       # nlpsol over theta, objective -log p / (N k)
    n_params: int

    def pack(self, Fpart, Q, G, D, z, weight_std) -> np.ndarray:
        """The parameter vector p from the record's matrices (internal units)."""
        a = self.structure.n_axles
        Gm = np.asarray(G).transpose(1, 0, 2).reshape(self.n_bridge, self.n_stages * a)   # [G_0 G_1 ...]
        Dm = np.asarray(D).transpose(1, 0, 2).reshape(-1, self.n_stages * a)
        parts = [np.asarray(Fpart).ravel(order="F"), np.asarray(Q).ravel(order="F"), Gm.ravel(order="F"),
                 Dm.ravel(order="F"), np.asarray(z).T.ravel(order="F"), [float(weight_std)]]
        return np.concatenate([np.asarray(v, float).ravel() for v in parts])


def build_graph(structure: LFMStructure, n_bridge: int, n_stages: int, h: float, squarings: int,
                modal: bool) -> LikelihoodGraph:
    """Build the graph (prefer :func:`likelihood_graph`, which caches it per structure)."""
    a, k, nb, N = structure.n_axles, structure.n_sensors, n_bridge, n_stages
    m = structure.dyn_states
    step = compiled_step(_step_function(structure, nb, modal))
    fold = step.mapaccum("lfm_filter", N, 2)
    theta = ca.MX.sym("theta", structure.n_theta)
    fsize = (nb // 2) * 4 if modal else nb * nb
    sizes = [fsize, k * nb, nb * a * N, k * a * N, k * N, 1]
    p = ca.MX.sym("p", sum(sizes))
    parts = ca.vertsplit(p, list(np.cumsum([0] + sizes)))
    Fpart = ca.reshape(parts[0], nb // 2, 4) if modal else ca.reshape(parts[0], nb, nb)
    Q = ca.reshape(parts[1], k, nb)
    G = ca.reshape(parts[2], nb, a * N)
    D = ca.reshape(parts[3], k, a * N)
    Z = ca.reshape(parts[4], k, N)
    sw = parts[5]
    vals = structure.values(theta)
    if structure.delayed:
        from bwim.estimators.lfm.kernels import delayed_blocks

        rk, rdyn, gains, ok, odyn, osig, noise = structure.split_delayed(vals)
        Adyn, Qdyn, Pdyn, Hd = delayed_blocks(rk, rdyn, gains, ok, odyn, osig, structure.delays, h, squarings)
        Ps = [Pdyn]
        n_dyn = Pdyn.shape[0]
    elif structure.coupled:
        dyn, gains, resid, noise = structure.split_coupled(vals)
        Ad1, Qdyn, Pdyn = coupled_blocks(structure.kinds, dyn, gains, resid, h, squarings)
        Adyn = ca.repmat(Ad1, 1, a)
        Ps = [Pdyn]
    else:
        axle_params, noise = structure.split(vals)
        Ads, Qds, Ps = load_blocks(structure, axle_params, h, squarings)
        Adyn = ca.horzcat(*Ads)
        Qdyn = ca.horzcat(*Qds)
    R = ca.vertcat(*[s * s for s in noise])
    n_dyn = n_dyn if structure.delayed else a * m
    x0 = ca.MX.zeros(nb + a + n_dyn)
    P0 = ca.diagcat(ca.MX.zeros(nb, nb), sw * sw * ca.MX.eye(a), *Ps)
    n = nb + a + n_dyn
    P0 = ca.vertcat(*[P0[i, j] for i, j in _lower(n)])
    if structure.delayed:
        mA, mQ, mH = delayed_patterns(structure)
        _, _, lls = fold(x0, P0, G, D, Z, ca.project(Adyn, _sparse_sym("A", mA)[1]),
                         ca.project(Qdyn, _sparse_sym("Q", mQ | mQ.T)[1]), ca.project(Hd, _sparse_sym("H", mH)[1]),
                         R, Fpart, Q)
    else:
        _, _, lls = fold(x0, P0, G, D, Z, Adyn, Qdyn, R, Fpart, Q)
    ll = ca.sum2(lls)
    loglik = ca.Function("lfm_loglik", [theta, p], [ll])
    gradient = ca.Function("lfm_loglik_gradient", [theta, p], [ca.gradient(ll, theta)])
    nlp = {"x": theta, "p": p, "f": -ll / (N * k)}
    opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
            # a long L-BFGS memory (30 pairs in 9-20 parameters): on the reference crossing ~25
            # iterations and ~1.5 likelihoods an iteration, against ~40 and ~5 with the default 6
            "ipopt.hessian_approximation": "limited-memory", "ipopt.limited_memory_max_history": 30,
            "ipopt.tol": 1e-5, "ipopt.acceptable_tol": 1e-3, "ipopt.acceptable_iter": 5,
            # a coupled fit (about twice the parameters) often needs more than 100 iterations
            "ipopt.max_iter": 200 if (structure.coupled or structure.delayed) else 100}
    solver = ca.nlpsol("lfm_hyperparameters", "ipopt", nlp, opts)
    return LikelihoodGraph(structure, nb, N, modal, loglik, gradient, solver, sum(sizes))


GRAPH_CACHE = StructureCache("lfm_likelihood", maxsize=8)
"""Likelihood graphs by (structure, bridge states, record length, h, squarings, F's form): the
graph of one record length serves every record of that length."""


def likelihood_graph(structure: LFMStructure, n_bridge: int, n_stages: int, h: float, squarings: int,
                     modal: bool) -> LikelihoodGraph:
    key = (structure, int(n_bridge), int(n_stages), round(float(h), 15), int(squarings), bool(modal))
    return GRAPH_CACHE.get_or_build(key, lambda: build_graph(structure, n_bridge, n_stages, h, squarings, modal))


@dataclass(frozen=True)
class FitResult:
    """The maximum-likelihood fit: theta (logs), log p (internal units), per-start statuses, the
    covariance of theta from the curvature (None if the curvature is not positive definite)."""

    theta: np.ndarray
    loglik: float
    statuses: tuple
    success: bool
    covariance: np.ndarray | None
    at_bound: tuple
    iterations: int


AGREEMENT_NATS = 0.01
"""Two starts whose maxima differ by less than this in log p (nats) found the same maximum."""


def fit(graph: LikelihoodGraph, p, starts, lower, upper) -> FitResult:
    """Maximise log p over theta in [lower, upper] (logs) from the starts in turn; the best solve
    wins.  Once two successful starts agree on the maximum (within :data:`AGREEMENT_NATS`) the
    remaining starts are skipped: on the reference crossing every start reaches the same maximum,
    while on the two-force benchmark's nearly sinusoidal loads the likelihood has local maxima
    in the frequencies (5 % noise, seed 1: the middle start's is 18 nats below the best)."""
    iters = 0
    scale = graph.n_stages * graph.structure.n_sensors      # the objective is -log p / (N k)
    found = []
    best = None
    statuses = []
    for th0 in starts:
        sol = graph.solver(x0=np.clip(th0, lower, upper), p=p, lbx=lower, ubx=upper)
        st = graph.solver.stats()
        statuses.append(st["return_status"])
        iters += int(st.get("iter_count", 0))
        th = np.asarray(sol["x"]).ravel()
        f = float(sol["f"])
        ok = bool(st["success"]) or st["return_status"] in ("Solved_To_Acceptable_Level",)
        if np.isfinite(f) and (best is None or (ok, -f) > (best[2], -best[1])):
            best = (th, f, ok)
        if ok and np.isfinite(f):
            if any(abs(f - g) * scale < AGREEMENT_NATS for g in found):
                break
            found.append(f)
    if best is None:
        return FitResult(np.asarray(starts[0], float), -np.inf, tuple(statuses), False, None, (), iters)
    th = best[0]
    ll = float(graph.loglik(th, p))
    cov = curvature_covariance(graph, th, p)
    span = np.asarray(upper) - np.asarray(lower)
    at_bound = tuple(bool(min(t - lo, hi - t) < 1e-3 * max(s, 1e-12))
                     for t, lo, hi, s in zip(th, lower, upper, span))
    return FitResult(th, ll, tuple(statuses), best[2], cov, at_bound, iters)


def curvature_covariance(graph: LikelihoodGraph, theta, p, step: float = 1e-4):
    """(-Hessian of log p)^-1 in theta by forward differences of the exact gradient (n + 1
    gradients; the error O(step) is far below the standard errors' own); None when not positive
    definite (a flat direction or a maximum on a bound)."""
    n = theta.size
    H = np.empty((n, n))
    g0 = np.asarray(graph.gradient(theta, p)).ravel()
    for i in range(n):
        e = np.zeros(n)
        e[i] = step
        H[:, i] = (np.asarray(graph.gradient(theta + e, p)).ravel() - g0) / step
    H = -0.5 * (H + H.T)
    try:
        L = np.linalg.cholesky(H)
    except np.linalg.LinAlgError:
        return None
    Li = np.linalg.inv(L)
    return Li.T @ Li
