"""A plain NumPy implementation of the coupled crossing, for checking and benchmarking.

The same equations as :mod:`bwim.model.interaction` (Eq. 3.50 as corrected in ERRATA.md, Newmark
average acceleration), written the direct way: the coupled matrices are assembled in FE nodal
coordinates at every step and the effective stiffness is solved densely.  It shares no step code
with the CasADi graph (different coordinates, no Woodbury), so agreement between the two is a
real check of both.
"""
from __future__ import annotations

import time

import numpy as np
import scipy.linalg

from bwim.model.bridge import Beam, beam_for
from bwim.model.interaction import (NEWMARK_GAMMA, axle_speeds, crossing_grid, crossing_inputs,
                          newmark_coefficients)
from bwim.problem import Problem


class _NumericEvent:
    """The vehicles of an event as one block-diagonal numeric system."""

    def __init__(self, vehicles):
        mats = [v.numeric_matrices() for v in vehicles]
        self.m = scipy.linalg.block_diag(*[m[0] for m in mats])
        self.c = scipy.linalg.block_diag(*[m[1] for m in mats])
        self.k = scipy.linalg.block_diag(*[m[2] for m in mats])
        self.kt = np.concatenate([m[3] for m in mats])
        self.ct = np.concatenate([m[4] for m in mats])
        self.static = np.concatenate([m[5] for m in mats])
        dofs, base = [], 0
        for v in vehicles:
            dofs += [base + d for d in v.axle_dofs]
            base += v.n_dof
        self.axle_dofs = tuple(dofs)
        self.n_dof = base

    def numeric_matrices(self):
        return self.m, self.c, self.k, self.kt, self.ct, self.static


def coupled_matrices(beam: Beam, vehicle, x, speed):
    """M, C(t), K(t) and the coupling rows of the coupled system at axle positions ``x``
    (``speed`` per axle [m/s]).

    Returns ``(M, C, K, H, dH)`` with ``H``, ``dH`` of shape (n_axles, n_dof).
    """
    n_b = beam.n_dof
    mb, cb, kb = beam.mass_matrix, beam.damping_matrix, beam.stiffness_matrix
    H = np.atleast_2d(beam.load_vector(np.asarray(x)))
    dH = np.atleast_2d(beam.load_vector_slope(np.asarray(x)))
    if vehicle is None:
        return mb, cb, kb, H, dH
    mv, cv, kv, kt, ct, _ = vehicle.numeric_matrices()
    n_v = mv.shape[0]
    n = n_b + n_v
    M = np.zeros((n, n))
    C = np.zeros((n, n))
    K = np.zeros((n, n))
    M[:n_b, :n_b], M[n_b:, n_b:] = mb, mv
    C[:n_b, :n_b], C[n_b:, n_b:] = cb, cv
    K[:n_b, :n_b], K[n_b:, n_b:] = kb, kv
    for i, a in enumerate(vehicle.axle_dofs):
        h, dh = H[i], dH[i]
        j = n_b + a
        # bridge rows (Eq. 3.49 with ERRATA): C_b + H C_t H^T, K_b + H K_t H^T + v H C_t dH^T
        C[:n_b, :n_b] += ct[i] * np.outer(h, h)
        K[:n_b, :n_b] += kt[i] * np.outer(h, h) + speed[i] * ct[i] * np.outer(h, dh)
        C[:n_b, j] -= ct[i] * h
        K[:n_b, j] -= kt[i] * h
        # vehicle rows (Eq. 3.48): -C_t H^T, -K_t H^T - v C_t dH^T, and the tyres on the axle DOF
        C[j, :n_b] -= ct[i] * h
        K[j, :n_b] -= kt[i] * h + speed[i] * ct[i] * dh
        C[j, j] += ct[i]
        K[j, j] += kt[i]
    return M, C, K, H, dH


def simulate_crossing_numpy(problem: Problem) -> dict:
    """The crossing of ``problem`` by dense nodal Newmark; same outputs as
    :func:`bwim.model.interaction.simulate_crossing` (``R``, ``Y``, ``axle_forces``, ``moments``, ...)."""
    beam = beam_for(problem.bridge)
    grid = crossing_grid(problem, beam)
    inputs = crossing_inputs(problem, grid)
    veh = None if problem.crosses != "vehicle" else _NumericEvent([p.vehicle for p in problem.passages])
    v = axle_speeds(problem)
    h = grid.time_step
    n_b = beam.n_dof
    n_v = 0 if veh is None else veh.n_dof
    n = n_b + n_v
    n_a = problem.n_axles
    Q = beam.moment_rows(problem.sensor_positions)
    a0, a1, a2, a3, a4, a5 = newmark_coefficients(h)
    if veh is not None:
        _, _, kv, kt, ct, static = veh.numeric_matrices()
    n_t = grid.n_steps + 1
    X = inputs.X
    # road forcing k r + c r' under each axle [N], or the prescribed forces
    G = inputs.elevation if veh is None else (kt[:, None] * inputs.elevation
                                              + ct[:, None] * inputs.elevation_rate)

    def force_vector(k, H):
        f = np.zeros(n)
        if veh is None:
            f[:n_b] = H.T @ G[:, k]
            return f
        for i, a in enumerate(veh.axle_dofs):
            # tyre forcing k r + c r' pushes bridge and axle apart; the static load acts on the bridge
            f[:n_b] += H[i] * (static[i] + G[i, k])
            f[n_b + a] -= G[i, k]
        return f

    def axle_forces(u, ud, H, dH, k):
        if veh is None:
            return G[:, k].copy()
        R, Rd = u[:n_b], ud[:n_b]
        out = np.empty(n_a)
        for i, a in enumerate(veh.axle_dofs):
            y, yd = u[n_b + a], ud[n_b + a]
            out[i] = (static[i] + G[i, k] + kt[i] * (y - H[i] @ R)
                      + ct[i] * (yd - v[i] * dH[i] @ R - H[i] @ Rd))   # Eq. 3.47
        return out

    def moments(u, P, x):
        return Q @ u[:n_b] + beam.section_correction(problem.sensor_positions, x).T @ P

    t_run = time.perf_counter()
    u = np.zeros(n)
    ud = np.zeros(n)
    M, C, K, H, dH = coupled_matrices(beam, veh, X[:, 0], v)
    if veh is not None:
        # vehicle in static equilibrium on the road under its wheels, bridge at rest
        k_full = kv.copy()
        rhs = np.zeros(n_v)
        for i, a in enumerate(veh.axle_dofs):
            k_full[a, a] += kt[i]
            rhs[a] -= kt[i] * inputs.elevation[i, 0]
        u[n_b:] = np.linalg.solve(k_full, rhs)
    # G[:,0] already holds k r0 + c r0' for the first step's force vector
    ua = np.linalg.solve(M, force_vector(0, H) - C @ ud - K @ u)
    out_u = np.empty((n_t, n))
    out_ud = np.empty((n_t, n))
    out_p = np.empty((n_t, n_a))
    out_m = np.empty((n_t, Q.shape[0]))
    out_u[0], out_ud[0] = u, ud
    out_p[0] = axle_forces(u, ud, H, dH, 0)
    out_m[0] = moments(u, out_p[0], X[:, 0])
    for k in range(1, n_t):
        M, C, K, H, dH = coupled_matrices(beam, veh, X[:, k], v)
        k_eff = K + a1 * C + a0 * M
        b = force_vector(k, H) + M @ (a0 * u + a2 * ud + a3 * ua) + C @ (a1 * u + a4 * ud + a5 * ua)
        u_new = np.linalg.solve(k_eff, b)
        ua_new = a0 * (u_new - u) - a2 * ud - a3 * ua
        ud = ud + h * ((1 - NEWMARK_GAMMA) * ua + NEWMARK_GAMMA * ua_new)
        u, ua = u_new, ua_new
        out_u[k], out_ud[k] = u, ud
        out_p[k] = axle_forces(u, ud, H, dH, k)
        out_m[k] = moments(u, out_p[k], X[:, k])
    run_time = time.perf_counter() - t_run
    return {"t": grid.times, "axle_positions": X.T, "axle_forces": out_p, "R": out_u[:, :n_b],
            "Rdot": out_ud[:, :n_b], "Y": out_u[:, n_b:], "Ydot": out_ud[:, n_b:], "moments": out_m,
            "grid": grid, "build_time": 0.0, "run_time": run_time}
