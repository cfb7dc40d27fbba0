"""The coupled crossing as a careful NumPy loop: the fair baseline of scripts/benchmark_forward.py.

Not part of the package.  The same model and the same time integration as bwim's default path
(:mod:`bwim.model.interaction`): Eq. 3.50 as corrected in ERRATA.md, Newmark average acceleration
(gamma = 1/2, beta = 1/4) in displacement form, the bridge in its mass-normalised modal
coordinates with every FE mode kept (an exact change of basis), the 4-DOF vehicle(s) in their own
coordinates.  Written as an engineer who cares about speed would write it in NumPy:

* everything that does not depend on the state is computed before the loop: the constant part of
  the effective stiffness is diagonal for the bridge and factorised once (its inverse, 4x4) for
  the vehicle; the element under each axle, its local coordinate and the Hermite shapes and
  slopes (Eq. 3.17) are computed for every step at once; the road forcing ``k r + c r'`` and the
  local moment terms ``D(x)`` likewise;
* the moving part of the effective stiffness (one rank-one term per axle) is solved by the
  Woodbury identity with an ``n_axles x n_axles`` system, never a dense ``n x n`` solve;
* ``V^T H(x)`` reads only the four DOFs of the element under the axle (a 60 x 4 product);
* the loop allocates nothing: every product writes into a buffer made before it (``out=``).

It follows the step of :class:`bwim.model.interaction.CrossingGraph` term by term, so the two agree
to round-off; ``tests/test_careful_numpy_crossing.py`` holds them to 1e-10 relative (states, axle
forces, moments), and the benchmark prints the deviation it measures.  Vehicle events only (the
benchmark's crossing); prescribed moving forces are not written here.
"""
from __future__ import annotations

import numpy as np
import scipy.linalg

from bwim.model.bridge import beam_for
from bwim.model.interaction import (NEWMARK_GAMMA, crossing_grid, crossing_inputs,
                                    newmark_coefficients)
from bwim.problem import Problem

TOLERANCE = 1e-10
"""Largest deviation from bwim's crossing (relative to each output's largest |value|) allowed."""


class CarefulCrossing:
    """The set-up of one crossing (everything that is not the time loop); :meth:`run` loops."""

    def __init__(self, problem: Problem):
        if problem.crosses != "vehicle":
            raise ValueError("careful_numpy_crossing: vehicle events only")
        beam = beam_for(problem.bridge)
        grid = crossing_grid(problem, beam)
        inputs = crossing_inputs(problem, grid)
        self.grid, self.inputs = grid, inputs
        mats = [p.vehicle.numeric_matrices() for p in problem.passages]
        mv = scipy.linalg.block_diag(*[m[0] for m in mats])
        cv = scipy.linalg.block_diag(*[m[1] for m in mats])
        kv = scipy.linalg.block_diag(*[m[2] for m in mats])
        self.kt = np.concatenate([m[3] for m in mats])
        self.ct = np.concatenate([m[4] for m in mats])
        self.static = np.concatenate([m[5] for m in mats])
        dofs, base = [], 0
        for p in problem.passages:
            dofs += [base + d for d in p.vehicle.axle_dofs]
            base += p.vehicle.n_dof
        self.axle_dofs = np.array(dofs)
        self.mv, self.cv, self.kv = mv, cv, kv
        n_b, n_v, n_a = beam.n_dof, mv.shape[0], problem.n_axles
        self.n_b, self.n_v, self.n_a, self.n = n_b, n_v, n_a, n_b + n_v
        h = grid.time_step
        self.h = h
        self.a = newmark_coefficients(h)
        a0, a1 = self.a[0], self.a[1]
        ei, rho_a = problem.bridge.flexural_rigidity, problem.bridge.mass_per_length

        # bridge, modal: q'' + 2 xi w q' + w^2 q = V^T f, V = phi_u / sqrt(rhoA)
        lam = beam.unit_eigenvalues
        self.omega2 = ei / rho_a * lam
        self.two_xi_omega = np.sqrt(ei / rho_a) * 2 * beam.modal_damping_ratios * np.sqrt(lam)
        self.bridge_inv = 1.0 / (self.omega2 + a1 * self.two_xi_omega + a0)
        self.vehicle_inv = np.linalg.inv(kv + a1 * cv + a0 * mv)   # factorised once, 4x4
        inv_s = 1.0 / np.sqrt(rho_a)
        # moments from modal coordinates: Q V (Eq. 3.54)
        self.q_modal = ei * inv_s * (beam.moment_rows_unit(problem.sensor_positions) @ beam.unit_mode_shapes)

        # modal values at the four DOFs of each element: table[e] is (n_b, 4)
        phi_full = np.zeros((2 * (beam.elements + 1), n_b))
        phi_full[beam.free_dofs] = beam.unit_mode_shapes
        self.table = np.ascontiguousarray(np.stack(
            [phi_full[2 * e: 2 * e + 4].T for e in range(beam.elements)]))

        # per step and axle, computed for every step at once (Eq. 3.17)
        X = inputs.X                                      # (n_a, n_t)
        l_e = beam.element_length
        e = np.clip(np.floor(X / l_e), 0, beam.elements - 1)
        s = X / l_e - e
        on = ((X >= 0) & (X <= beam.span)) * inv_s
        shape = np.stack([1 - 3 * s**2 + 2 * s**3, l_e * s * (1 - s)**2, 3 * s**2 - 2 * s**3,
                          l_e * s**2 * (s - 1)], axis=-1) * on[..., None]
        slope = np.stack([6 * s * (s - 1) / l_e, (1 - s) * (1 - 3 * s), 6 * s * (1 - s) / l_e,
                          s * (3 * s - 2)], axis=-1) * on[..., None]
        self.element = e.astype(np.intp).T.copy()         # (n_t, n_a)
        self.shape = np.ascontiguousarray(shape.transpose(1, 0, 2))   # (n_t, n_a, 4)
        self.slope = np.ascontiguousarray(slope.transpose(1, 0, 2))
        road = inputs.road
        self.g = (self.kt[:, None] * road[:n_a] + self.ct[:, None] * road[n_a:]).T.copy()  # (n_t, n_a)
        self.r0, self.rd0 = road[:n_a, 0], road[n_a:, 0]
        self.dcorr = np.stack([beam.section_correction(problem.sensor_positions, X[i])
                               for i in range(n_a)], axis=1)          # (n_t, n_a, k)
        self.speed = inputs.speed
        self.x0 = X[:, 0]

    def run(self):
        """The crossing: ``(states (n_t, 3 n), P (n_t, n_a), M (n_t, k))``, state = [u, u', u'']
        with u = [q (modal), y (vehicle)]."""
        n_b, n_v, n_a, n = self.n_b, self.n_v, self.n_a, self.n
        a0, a1, a2, a3, a4, a5 = self.a
        h, g_new = self.h, NEWMARK_GAMMA
        kt, ct, nst, v = self.kt, self.ct, self.static, self.speed
        dofs, table, element, shape, slope = self.axle_dofs, self.table, self.element, self.shape, self.slope
        G, dcorr, qm = self.g, self.dcorr, self.q_modal
        bridge_inv, vehicle_inv, two_xi_omega = self.bridge_inv, self.vehicle_inv, self.two_xi_omega
        mv, cv = self.mv, self.cv
        n_t = element.shape[0]
        k = qm.shape[0]
        states = np.empty((n_t, 3 * n))
        P = np.empty((n_t, n_a))
        M = np.empty((n_t, k))

        # buffers, made once
        U = np.zeros((n_a, n))          # rows u_i = [V^T H_i; -e_a]
        Wd = np.zeros((n_a, n))         # rows w_i = [V^T dH_i; 0]
        Z = np.empty((n_a, n))          # rows z_i = (k_i + a1 c_i) u_i + c_i v_i w_i
        Wd_scaled = np.empty((n_a, n))
        A0U = np.empty((n_a, n))        # rows A0^-1 u_i
        S = np.empty((n_a, n_a))
        pred_m, pred_c, rhs, y, tmp, tmp2 = (np.empty(n) for _ in range(6))
        tmp_v = np.empty(n_v)
        zy, coef, uc, na1, na2 = (np.empty(n_a) for _ in range(5))
        tmp_k = np.empty(k)
        kz = kt + a1 * ct
        cvv = ct * v
        for i, a in enumerate(dofs):
            U[i, n_b + a] = -1.0
        A0U[:, n_b:] = U[:, n_b:] @ vehicle_inv.T       # the vehicle part of u_i is constant
        # Newmark combinations of [u, u', u''] (and u_new) as one product each
        c_pred_m = np.array([a0, a2, a3])
        c_pred_c = np.array([a1, a4, a5])
        c_acc = np.array([-a0, -a2, -a3, a0])           # u'' = a0 (u_new - u) - a2 u' - a3 u''
        c_vel = np.array([1.0, h * (1 - g_new)])

        def couple(step):
            for i in range(n_a):
                rows = table[element[step, i]]
                np.dot(rows, shape[step, i], out=U[i, :n_b])
                np.dot(rows, slope[step, i], out=Wd[i, :n_b])

        # initial state: bridge at rest, vehicle in static equilibrium on the road
        couple(0)
        u, ud, ua = states[0, :n], states[0, n:2 * n], states[0, 2 * n:]
        u[:n_b] = 0.0
        ud[:] = 0.0
        k_full = self.kv.copy()
        rhs_v = np.zeros(n_v)
        for i, a in enumerate(dofs):
            k_full[a, a] += kt[i]
            rhs_v[a] -= kt[i] * self.r0[i]
        u[n_b:] = np.linalg.solve(k_full, rhs_v)
        P[0] = nst + kt * (u[n_b + dofs] + self.r0) + ct * self.rd0
        ua[:n_b] = U[:, :n_b].T @ P[0]
        fv = -self.kv @ u[n_b:]
        np.subtract.at(fv, dofs, P[0] - nst)
        ua[n_b:] = np.linalg.solve(mv, fv)
        M[0] = dcorr[0].T @ P[0]

        blocks = states.reshape(n_t, 3, n)
        for step in range(1, n_t):
            prev = blocks[step - 1]                     # rows u, u', u''
            pair = states[step - 1: step + 1].reshape(6, n)   # u, u', u'', u_new, u'_new, u''_new
            u = prev[0]
            un, udn, uan = pair[3], pair[4], pair[5]
            couple(step)
            # predictors and the constant part of the right-hand side
            np.dot(c_pred_m, prev, out=pred_m)
            np.dot(c_pred_c, prev, out=pred_c)
            np.multiply(two_xi_omega, pred_c[:n_b], out=rhs[:n_b])
            rhs[:n_b] += pred_m[:n_b]
            np.dot(mv, pred_m[n_b:], out=rhs[n_b:])
            np.dot(cv, pred_c[n_b:], out=tmp_v)
            rhs[n_b:] += tmp_v
            # road forcing, static loads and the tyre damping on the predictor
            np.dot(U, pred_c, out=uc)
            np.multiply(ct, uc, out=coef)
            coef += G[step]
            np.dot(coef, U, out=tmp)
            rhs += tmp
            np.dot(nst, U[:, :n_b], out=tmp[:n_b])
            rhs[:n_b] += tmp[:n_b]
            # Woodbury: (A0 + U^T Z) u = rhs, A0 = diag(bridge) (+) vehicle, factorised once
            np.multiply(U, kz[:, None], out=Z)
            np.multiply(Wd, cvv[:, None], out=Wd_scaled)
            Z += Wd_scaled
            np.multiply(U[:, :n_b], bridge_inv, out=A0U[:, :n_b])
            np.multiply(rhs[:n_b], bridge_inv, out=y[:n_b])
            np.dot(vehicle_inv, rhs[n_b:], out=y[n_b:])
            np.dot(Z, A0U.T, out=S)
            S.flat[::n_a + 1] += 1.0
            np.dot(Z, y, out=zy)
            np.dot(np.linalg.solve(S, zy), A0U, out=tmp)   # the only allocation: n_a values
            np.subtract(y, tmp, out=un)
            # Newmark update of acceleration and velocity
            np.dot(c_acc, pair[:4], out=uan)
            np.dot(c_vel, prev[1:], out=udn)
            np.multiply(uan, h * g_new, out=tmp2)
            udn += tmp2
            # axle forces (Eq. 3.47) and moments (Eq. 3.54 plus the local moment)
            Pk = P[step]
            np.dot(U, udn, out=Pk)
            Pk *= -ct
            np.dot(Wd, un, out=na1)
            na1 *= cvv
            Pk -= na1
            np.dot(U, un, out=na2)
            na2 *= kt
            Pk -= na2
            Pk += nst
            Pk += G[step]
            np.dot(qm, un[:n_b], out=M[step])
            np.dot(Pk, dcorr[step], out=tmp_k)
            M[step] += tmp_k
        return states, P, M


def simulate(problem: Problem):
    """Set up and run the crossing of ``problem``: ``(states, P, M)``, one row a Newmark step."""
    return CarefulCrossing(problem).run()
