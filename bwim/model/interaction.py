"""The coupled vehicle-bridge crossing (chapter section 3.2.5) as a CasADi graph.

Equations
---------
Bridge DOFs ``R`` (FE nodal), vehicle DOFs ``Y``; axle ``i`` at ``x_i(t)`` with tyre stiffness
``k_i``, damping ``c_i``, static load ``N_i`` and attached to vehicle DOF ``y_{a_i}``.  With the
road elevation ``r`` (positive up, :mod:`bwim.conventions`) the contact point moves down by
``w - r``, and the axle force on the bridge (Eq. 3.47, ERRATA.md) is ::

    P_i = N_i + k_i (y_a - H_i^T R + r_i) + c_i (y_a' - v dH_i^T R - H_i^T R' + r_i'),

with ``H_i = H(x_i)``, ``dH_i = dH/dx(x_i)`` and ``r_i' = v dr/dx``.  Written with the coupling
vectors ``u_i = [H_i; -e_{a_i}]`` and ``w_i = [dH_i; 0]`` the coupled system (Eq. 3.50 as
corrected in ERRATA.md) is ::

    M u'' + (C_0 + sum c_i u_i u_i^T) u' + (K_0 + sum u_i (k_i u_i + c_i v w_i)^T) u
        = sum u_i (k_i r_i + c_i r_i') + sum [H_i N_i; 0],

``M, C_0, K_0`` block-diagonal (bridge, vehicle suspension).  The moving part is a sum of one
rank-one term per axle.

Solution
--------
Newmark average acceleration (gamma = 1/2, beta = 1/4), displacement form, no iteration.  The
bridge is written in its mass-normalised modal coordinates ``R = V q`` with **all** FE modes
kept (an exact change of basis, not a truncation), so the constant part of the effective
stiffness is diagonal for the bridge and 4x4 for the vehicle; the moving rank-``n_axles`` part is
handled by the Woodbury identity with an ``n_axles x n_axles`` system.  ``V^T H(x)`` reads only
the four DOFs of the element under the axle, and every inner product the Woodbury solve and the
axle forces need is formed once as a scalar (:func:`_modal_step`), so one step costs
O(n_b n_axles^2 + n_axles^3) instead of the O(n_dof^3) of a dense solve.

The step is a CasADi Function of the state, the axle positions and the road inputs, and of a
vector of constants derived from the parameters; the crossing is one CasADi Function over time
(``mapaccum``) of the parameters ``p = [EI, rhoA, vehicle parameters]`` and the road inputs, so
the record is differentiable in the bridge and vehicle parameters.  Built once per structure and
cached (:func:`crossing_function`).

Moment output: ``M_s = Q R + sum_i D_s(x_i) P_i`` (Eq. 3.54 plus the local moment of a load
inside the sensor's element, :meth:`bwim.model.bridge.Beam.section_correction`).
"""
from __future__ import annotations

from dataclasses import dataclass
import math
import time

import casadi as ca
import numpy as np

from bwim.cache import StructureCache
from bwim.model.bridge import Beam, beam_for, element_shapes
from bwim.problem import Problem
from bwim.model.road import RoadProfile, iso8608_road, read_road_csv, smooth_road
from bwim.sizes import check_simulation

NEWMARK_GAMMA = 0.5
NEWMARK_BETA = 0.25
MAX_TIME_STEP = 1.0e-3
"""Default upper bound of the Newmark step h [s]."""
STEPS_PER_PERIOD = 10
"""The time step must give at least this many steps per period of every resolved mode."""
ROAD_START = -200.0
"""Generated ISO profiles start here [m], so a seed gives the same road whatever the crossing."""
ROAD_MIN_POINTS = 8192
CHUNK_STEPS = 250
"""Steps per call of the mapaccum'd chunk Function."""


def newmark_coefficients(h: float) -> tuple[float, ...]:
    """(a0..a5) of Newmark's method in displacement form for step h [s] (Bathe's notation):
    K_eff = K + a1 C + a0 M; rhs = F + M (a0 u + a2 u' + a3 u'') + C (a1 u + a4 u' + a5 u'')."""
    b, g = NEWMARK_BETA, NEWMARK_GAMMA
    return (1.0 / (b * h**2), g / (b * h), 1.0 / (b * h), 1.0 / (2 * b) - 1.0, g / b - 1.0,
            h / 2.0 * (g / b - 2.0))


def run_in_chunks(chunk, first, X, W, chunk_steps: int, join=np.hstack, progress=None):
    """A crossing of ``n_steps = X.shape[1] - 1`` Newmark steps as a sequence of chunks.

    Parameters
    ----------
    chunk : callable
        ``chunk(state, X_c, W_c) -> (states, P, M)``: ``chunk_steps`` steps from ``state`` with
        the per-step inputs ``X_c``, ``W_c`` (``chunk_steps`` columns); outputs one column a step.
    first : (state0, P0, M0)
        The columns at t0.
    X, W : arrays or CasADi expressions
        Axle positions and road inputs, ``n_steps + 1`` columns, t0 first.
    join : callable
        Joins a list of column blocks (``np.hstack``, or ``lambda b: casadi.horzcat(*b)``).
    progress : callable, optional
        ``progress(done, total)`` after each chunk.

    The last chunk is filled up by repeating the last step's inputs, so that one chunk Function
    serves every record length; the padded steps are computed and dropped.  Returns
    ``(states, P, M)`` with ``n_steps + 1`` columns.
    """
    n_steps = X.shape[1] - 1
    n_chunks = max(1, math.ceil(n_steps / chunk_steps))
    parts = [[column] for column in first]
    state = first[0]
    for c in range(n_chunks):
        cols = [min(k, n_steps) for k in range(1 + c * chunk_steps, 1 + (c + 1) * chunk_steps)]
        outs = chunk(state, X[:, cols], W[:, cols])
        for part, out in zip(parts, outs):
            part.append(out)
        state = outs[0][:, -1]
        if progress is not None:
            progress(c + 1, n_chunks)
    return tuple(join(part)[:, :n_steps + 1] for part in parts)


@dataclass(frozen=True)
class CrossingGrid:
    """Time grid of a crossing: ``n_steps`` Newmark steps of ``time_step`` [s] from ``t0``,
    sampled every ``substeps`` steps."""

    time_step: float
    n_steps: int
    substeps: int
    t0: float

    @property
    def times(self) -> np.ndarray:
        return self.t0 + self.time_step * np.arange(self.n_steps + 1)


# --------------------------------------------------------------------------- set-up checks
class CompositeVehicle:
    """The vehicles of an event side by side: block-diagonal matrices, axles numbered across the
    event (front vehicle first), parameter vector the vehicles' parameters one after another."""

    def __init__(self, vehicles):
        self.vehicles = tuple(vehicles)
        self.n_dof = sum(v.n_dof for v in self.vehicles)
        dofs, base = [], 0
        for v in self.vehicles:
            dofs += [base + d for d in v.axle_dofs]
            base += v.n_dof
        self.axle_dofs = tuple(dofs)
        self.parameter_names = tuple(f"vehicle{k}.{n}" for k, v in enumerate(self.vehicles)
                                     for n in v.parameter_names)
        self.parameter_values = np.concatenate([v.parameter_values for v in self.vehicles])

    def matrices(self, p):
        blocks = ([], [], [])
        kt, ct, static = [], [], []
        start = 0
        for v in self.vehicles:
            n_p = len(v.parameter_names)
            m, c, k, kt_v, ct_v, n_v = v.matrices(p[start:start + n_p])
            start += n_p
            for b, mat in zip(blocks, (m, c, k)):
                b.append(ca.blockcat(mat) if isinstance(mat, list) else mat)
            kt += list(kt_v)
            ct += list(ct_v)
            static += list(n_v)
        return (ca.diagcat(*blocks[0]), ca.diagcat(*blocks[1]), ca.diagcat(*blocks[2]),
                kt, ct, static)


def structure_key(vehicle) -> tuple:
    """What of a vehicle model fixes the graph: its type and geometry (not its parameters)."""
    if hasattr(vehicle, "axle_spacing"):
        return ("HalfCar", vehicle.axle_spacing)
    return (type(vehicle).__name__, tuple(a.position for a in vehicle.axles),
            tuple(a.body for a in vehicle.axles), tuple(b.cg for b in vehicle.bodies),
            tuple((a.position, a.front_body, a.rear_body) for a in vehicle.articulations))


VEHICLE_FREQUENCY_CACHE = StructureCache("vehicle_frequencies", maxsize=64)
"""Natural frequencies of a vehicle by its structure and parameters (:func:`vehicle_frequencies`):
every crossing checks its step against them, and a warm crossing of the same vehicle reads them
back instead of solving the eigenproblem again."""


def vehicle_frequencies(vehicle) -> np.ndarray:
    """Undamped natural frequencies [Hz] of the vehicle on rigid ground (tyres included)."""
    def build():
        m, _, k, kt, _, _ = vehicle.numeric_matrices()
        k = k.copy()
        for dof, kti in zip(vehicle.axle_dofs, kt):
            k[dof, dof] += kti
        lam = np.linalg.eigvals(np.linalg.solve(m, k)).real
        out = np.sqrt(np.sort(np.abs(lam))) / (2 * np.pi)
        out.setflags(write=False)
        return out

    key = (type(vehicle).__name__, structure_key(vehicle),
           np.asarray(vehicle.parameter_values, dtype=float).tobytes())
    return VEHICLE_FREQUENCY_CACHE.get_or_build(key, build).copy()


def time_grid(problem: Problem) -> CrossingGrid:
    """The Newmark step and the number of steps of the crossing, from the problem alone.

    The crossing starts with the front axle at x = 0 (t = ``entry_time``) and runs until the
    rear axle has left the span, rounded up to a whole sample, plus ``simulation.tail``.  The
    step is not checked against the modes here (:func:`crossing_grid` does, with the beam).
    """
    fs = problem.measurement.sampling_rate
    sample = 1.0 / fs
    h = problem.simulation.time_step
    if h is None:
        substeps = max(1, math.ceil(sample / MAX_TIME_STEP - 1e-9))
        h = sample / substeps
    else:
        ratio = sample / h
        substeps = round(ratio)
        if substeps < 1 or abs(ratio - substeps) > 1e-6 * ratio:
            raise ValueError(f"simulation.time_step = {h} s must divide the sampling interval "
                             f"1/sampling_rate = {sample} s into a whole number of steps")
        h = sample / substeps
    t_start, t_end = problem.time_on_bridge
    n_cross = math.ceil((t_end - t_start) / h - 1e-9)
    n_cross = math.ceil(n_cross / substeps) * substeps
    n_tail = round(problem.simulation.tail * fs) * substeps
    return CrossingGrid(h, n_cross + n_tail, substeps, t_start)


def crossing_grid(problem: Problem, beam: Beam) -> CrossingGrid:
    """Choose and check the Newmark step, and the number of steps of the crossing
    (:func:`time_grid`): the step must resolve the bridge's and the vehicles' modes."""
    grid = time_grid(problem)
    h = grid.time_step
    freqs = list(beam.natural_frequencies[: problem.simulation.modes_resolved])
    names = [f"bridge mode {i + 1}" for i in range(len(freqs))]
    for k, passage in enumerate(problem.passages):
        if passage.kind == "vehicle":
            vf = vehicle_frequencies(passage.vehicle)
            freqs += list(vf)
            label = "vehicle" if len(problem.passages) == 1 else f"vehicle {k + 1}"
            names += [f"{label} mode {i + 1}" for i in range(len(vf))]
    worst = int(np.argmax(freqs))
    if h > 1.0 / (STEPS_PER_PERIOD * freqs[worst]):
        raise ValueError(
            f"simulation.time_step = {h:.4g} s is too coarse for {names[worst]} "
            f"({freqs[worst]:.1f} Hz): it needs h <= {1.0 / (STEPS_PER_PERIOD * freqs[worst]):.4g} s "
            f"({STEPS_PER_PERIOD} steps a period); raise measurement.sampling_rate or set "
            f"simulation.time_step")
    return grid


def road_profile(problem: Problem, x_min: float, x_max: float) -> RoadProfile:
    """The problem's road over the stretch [x_min, x_max] the axles visit."""
    spec = problem.road.profile
    if spec.lower() == "smooth":
        return smooth_road(x_min, x_max)
    if spec.upper().startswith("ISO"):
        start = min(ROAD_START, x_min - 10.0)
        length = max(x_max - start, ROAD_MIN_POINTS * 0.05 * (1 - 1e-9))
        road = iso8608_road(spec, problem.road.seed, start, start + length)
    else:
        road = read_road_csv(problem.resolve_path(spec))
    road.check_covers(x_min, x_max)
    return road


# --------------------------------------------------------------------------- the graph
@dataclass(frozen=True)
class _Structure:
    """What fixes the shape of the graph (the cache key); parameters are inputs."""

    span: float
    elements: int
    damping_ratio: object
    sensor_positions: tuple
    support_fixity: tuple          # support springs / EI: they shape the (constant) mode shapes
    n_axles: int
    vehicles: tuple | None         # structure keys; None: prescribed moving forces, no vehicle
    time_step: float


GRAPH_CACHE = StructureCache("crossing_graph", maxsize=16)
"""Built graphs by :class:`_Structure` (least recently used dropped first): a study that varies
the structure (axle spacing, sensors) must not keep one graph per scenario, and a graph holds
n_dof^2 constants per step."""

START_CACHE = StructureCache("crossing_start", maxsize=64)
"""Constants and initial state of a crossing by structure and the numbers they are computed from
(:meth:`CrossingGraph.start`); a few hundred values an entry."""

CROSSING_CACHE = StructureCache("crossing_function", maxsize=16)
"""Whole-crossing Functions by (structure, n_steps): one per record length, so a calibration
over a few runs (speeds) of one structure keeps them all; each is a short chain of chunk calls."""


def _event_vehicle(problem: Problem):
    if problem.crosses != "vehicle":
        return None
    return CompositeVehicle([p.vehicle for p in problem.passages])


def _structure(problem: Problem, grid: CrossingGrid) -> _Structure:
    keys = tuple(structure_key(p.vehicle) for p in problem.passages) \
        if problem.crosses == "vehicle" else None
    b = problem.bridge
    fixity = tuple(k / b.flexural_rigidity for k in (*b.support_rotational_stiffness,
                                                    *b.support_vertical_stiffness))
    return _Structure(b.span, b.elements, b.damping_ratio, problem.sensor_positions, fixity,
                      problem.n_axles, keys, grid.time_step)


class CrossingGraph:
    """The built CasADi graph of one crossing structure.

    Attributes
    ----------
    step : casadi.Function
        ``(state, x, g, consts, v) -> (state_next, P, M)``: one Newmark step to the axle positions
        ``x`` [m] and road forcing ``g_i = k_i r_i + c_i r_i'`` [N] (vehicle), or the prescribed
        forces (moving-force problems), at the new time.
    constants : casadi.Function
        ``p -> consts``: what a step needs from ``p = [EI, rhoA, vehicle parameters]``.
    initial : casadi.Function
        the state at t0 (bridge at rest, vehicle in static equilibrium on the road).
    chunk : casadi.Function
        ``CHUNK_STEPS`` steps (``step.mapaccum``); see :meth:`crossing_function` and :meth:`run`.
    """

    def __init__(self, structure: _Structure, beam: Beam, vehicle=None):
        t_build = time.perf_counter()
        self.structure = structure
        self.beam = beam
        self.has_vehicle = vehicle is not None
        n_b = beam.n_dof
        n_a = structure.n_axles
        n_v = vehicle.n_dof if vehicle is not None else 0
        n = n_b + n_v
        self.n_b, self.n_v, self.n_a, self.n = n_b, n_v, n_a, n
        h = structure.time_step
        a0, a1, a2, a3, a4, a5 = newmark_coefficients(h)

        phi_u = ca.DM(beam.unit_mode_shapes)             # V = phi_u / sqrt(rhoA)
        lam = ca.DM(beam.unit_eigenvalues)
        two_xi_sqrt_lam = ca.DM(2 * beam.modal_damping_ratios * np.sqrt(beam.unit_eigenvalues))
        q_unit = ca.DM(beam.moment_rows_unit(structure.sensor_positions))   # Q / EI
        qphi_u = ca.DM(beam.moment_rows_unit(structure.sensor_positions) @ beam.unit_mode_shapes)

        # ---- constants of one crossing, as expressions in p = [EI, rhoA, vehicle params]
        n_p = 2 + (len(vehicle.parameter_names) if vehicle is not None else 0)
        p = ca.MX.sym("p", n_p)
        ei, rho_a = p[0], p[1]
        s = ca.sqrt(rho_a)
        omega2 = ei / rho_a * lam
        two_xi_omega = ca.sqrt(ei / rho_a) * two_xi_sqrt_lam
        bridge_inv = 1.0 / (omega2 + a1 * two_xi_omega + a0)
        parts = [1.0 / s, omega2, two_xi_omega, bridge_inv, ei]
        if vehicle is not None:
            mv, cv, kv, kt, ct, nst = vehicle.matrices(p[2:])
            kt, ct, nst = ca.vertcat(*kt), ca.vertcat(*ct), ca.vertcat(*nst)
            veh_inv = ca.inv(kv + a1 * cv + a0 * mv)
            parts += [ca.vec(mv), ca.vec(cv), ca.vec(kv), kt, ct, nst, ca.vec(veh_inv),
                      ca.vec(ca.inv(mv))]
        # the step's state-independent factors: the bridge's constant solve folded into the
        # Newmark predictors (diagonal), the vehicle's into A_v^-1 M_v and A_v^-1 C_v
        parts += [bridge_inv * (a0 + a1 * two_xi_omega), bridge_inv * (a2 + a4 * two_xi_omega),
                  bridge_inv * (a3 + a5 * two_xi_omega)]
        if vehicle is not None:
            parts += [ca.vec(ca.mtimes(veh_inv, mv)), ca.vec(ca.mtimes(veh_inv, cv))]
        consts_expr = ca.vertcat(*parts)
        self.constants = ca.Function("constants", [p], [consts_expr], ["p"], ["consts"])
        n_c = consts_expr.numel()

        # ---- one step
        c = ca.MX.sym("consts", n_c)
        offs = [0]
        for part in parts:
            offs.append(offs[-1] + part.numel())
        unpack = [c[offs[i]:offs[i + 1]] for i in range(len(parts))]
        inv_s, om2, txo, binv, ei_c = unpack[:5]
        if vehicle is not None:
            mv_c = ca.reshape(unpack[5], n_v, n_v)
            cv_c = ca.reshape(unpack[6], n_v, n_v)
            kv_c = ca.reshape(unpack[7], n_v, n_v)
            kt_c, ct_c, n_c_static = unpack[8], unpack[9], unpack[10]
            vinv_c = ca.reshape(unpack[11], n_v, n_v)
            minv_c = ca.reshape(unpack[12], n_v, n_v)

        state = ca.MX.sym("state", 3 * n)
        x = ca.MX.sym("x", n_a)
        # road under each axle [r; r'] (vehicle: elevation [m] and its rate v dr/dx [m/s]), or
        # the prescribed forces [f; 0] [N]; the road forcing k r + c r' is formed here so that the
        # record's derivative in the tyre parameters includes it
        w = ca.MX.sym("road", 2 * n_a)
        v = ca.MX.sym("v", n_a)        # speed of each axle [m/s]
        if vehicle is not None:
            g = kt_c * w[:n_a] + ct_c * w[n_a:]
        else:
            g = w[:n_a]
        u, ud, ua = state[:n], state[n:2 * n], state[2 * n:]

        # V^T H(x) needs only the four DOFs of the element under the axle: read the modes'
        # values there (a column of a constant table at a symbolic column index) instead of a
        # dense V^T H product
        phi_full = np.zeros((2 * (beam.elements + 1), n_b))
        phi_full[beam.free_dofs] = beam.unit_mode_shapes
        modal_table = ca.MX(ca.DM(phi_full.T))      # column d: every mode's value at DOF d

        def coupling(xi):
            """V^T H(x) and V^T dH/dx(x) (Eqs. 3.36, 3.37, 3.45) for an axle at symbolic ``xi``:
            the four DOF columns of the element, each read as one contiguous column (the
            generated code offsets a pointer: no per-value index), combined with the shape
            values as scalars (elementwise vector operations, no strided product)."""
            l_e = beam.element_length
            e = ca.fmin(ca.fmax(ca.floor(xi / l_e), 0), beam.elements - 1)
            s = xi / l_e - e
            on = (xi >= 0) * (xi <= beam.span) * inv_s
            shape, slope = element_shapes(s, l_e)                              # Eqs. 3.17, 3.36
            vh = vdh = 0
            for k in range(4):
                col = modal_table.get(False, ca.Slice(), 2 * e + k)
                vh = vh + col * (shape[k] * on)
                vdh = vdh + col * (slope[k] * on)
            return vh, vdh

        def solve_a0(b):
            out = [b[:n_b] * binv]
            if vehicle is not None:
                out.append(ca.mtimes(vinv_c, b[n_b:]))
            return ca.vertcat(*out)

        def c0_times(vec):
            out = [txo * vec[:n_b]]
            if vehicle is not None:
                out.append(ca.mtimes(cv_c, vec[n_b:]))
            return ca.vertcat(*out)

        fold = unpack[13:18] if vehicle is not None else unpack[5:8]
        outputs = _modal_step(
            u, ud, ua, x, g, v, coupling, fold, binv, ei_c, inv_s, qphi_u, n_b, n_a, h,
            (a0, a1, a2, a3, a4, a5),
            None if vehicle is None else (vehicle.axle_dofs, kt_c, ct_c, n_c_static, vinv_c),
            [beam.section_correction_symbolic(structure.sensor_positions, x[i]) for i in range(n_a)])
        self.step = ca.Function("newmark_step", [state, x, w, c, v], list(outputs),
                                ["state", "x", "road", "consts", "v"], ["state_next", "P", "M"],
                                {"cse": True})

        # ---- initial state (bridge at rest, vehicle in static equilibrium on the road)
        x0 = ca.MX.sym("x0", n_a)
        w0 = ca.MX.sym("road0", 2 * n_a)
        v = ca.MX.sym("v", n_a)
        init_out = self._initial_state(c, x0, w0[:n_a], w0[:n_a], w0[n_a:], v, unpack, vehicle, beam,
                                       phi_u, n_b, n_v, n_a, structure, coupling, ei_c, inv_s, qphi_u)
        self.initial = ca.Function("initial_state", [c, x0, w0, v], list(init_out),
                                   ["consts", "x0", "road0", "v"], ["state0", "P0", "M0"])

        # ---- a chunk of CHUNK_STEPS steps (mapaccum); a crossing is a sequence of chunks, so one
        # built graph serves every record length (every speed) of the same structure
        self.chunk = self.step.mapaccum("crossing_chunk", CHUNK_STEPS)
        self._compiled = None
        self.build_time = time.perf_counter() - t_build

    def crossing_function(self, n_steps: int) -> ca.Function:
        """The whole crossing as one CasADi Function ``(p, X, road, v) -> (states, P, M)``.

        ``X`` (n_axles, n_steps+1) axle positions [m]; ``road`` (2 n_axles, n_steps+1) the road
        under each axle, elevation r [m] over its rate r' = v dr/dx [m/s] (or the prescribed
        forces [N] over zeros); ``v`` (n_axles,) speeds [m/s].  The outputs have n_steps+1
        columns, t0 first.  Differentiable in ``p = [EI, rhoA, vehicle parameters]``, the tyre
        parameters' share of the road forcing included.  Cached per structure and ``n_steps``
        (:data:`CROSSING_CACHE`).
        """
        return CROSSING_CACHE.get_or_build((self.structure, n_steps),
                                           lambda: self._crossing_function(n_steps))

    def _crossing_function(self, n_steps: int) -> ca.Function:
        n_a = self.n_a
        p = ca.MX.sym("p", self.constants.size1_in(0))
        X = ca.MX.sym("X", n_a, n_steps + 1)
        W = ca.MX.sym("road", 2 * n_a, n_steps + 1)
        v = ca.MX.sym("v", n_a)
        consts = self.constants(p)
        cmat = ca.repmat(consts, 1, CHUNK_STEPS)
        outputs = run_in_chunks(lambda s, Xc, Wc: self.chunk(s, Xc, Wc, cmat, v),
                                self.initial(consts, X[:, 0], W[:, 0], v), X, W, CHUNK_STEPS,
                                join=lambda blocks: ca.horzcat(*blocks))
        return ca.Function("crossing", [p, X, W, v], list(outputs),
                           ["p", "X", "road", "v"], ["states", "P", "M"])

    def start(self, p, x0, w0, v) -> tuple:
        """``(consts, state0, P0, M0)`` as read-only NumPy columns: :attr:`constants` at ``p`` and
        :attr:`initial` at the first axle positions ``x0``, road ``w0`` and speeds ``v``.  Cached
        by those numbers (:data:`START_CACHE`): a warm crossing of the same vehicle and speed
        makes no CasADi call outside its chunks."""
        args = [np.ascontiguousarray(np.asarray(a, dtype=float).ravel()) for a in (p, x0, w0, v)]

        def build():
            consts = self.constants(args[0])
            out = [np.asarray(consts, dtype=float)]
            out += [np.asarray(o, dtype=float) for o in self.initial(consts, *args[1:])]
            for o in out:
                o.setflags(write=False)
            return tuple(out)

        key = (self.structure, *(a.tobytes() for a in args))
        return START_CACHE.get_or_build(key, build)

    def compiled(self, wait: bool = True):
        """The chunk as compiled C (:mod:`bwim.model.compiled`), built on first use; with
        ``wait=False`` the compiler runs in the background (the runner's ``ready`` says when it
        has finished)."""
        if self._compiled is None:
            from bwim.model.compiled import CompiledCrossing

            self._compiled = CompiledCrossing(self, CHUNK_STEPS, wait=wait)
        if wait:
            self._compiled.function.wait()
        return self._compiled

    def run(self, p, X, W, v, progress=None):
        """Evaluate the crossing numerically chunk by chunk (``progress(done, total)`` after
        each); returns NumPy ``(states, P, M)`` with n_steps+1 columns."""
        consts, *first = self.start(p, X[:, 0], W[:, 0], v)
        cmat = ca.repmat(ca.DM(consts), 1, CHUNK_STEPS)

        def chunk(s, Xc, Wc):
            return tuple(np.asarray(out) for out in self.chunk(s, Xc, Wc, cmat, v))

        return run_in_chunks(chunk, first, X, W, CHUNK_STEPS, progress=progress)

    @staticmethod
    def _initial_state(c, x0, g0, r0, rd0, v, unpack, vehicle, beam, phi_u, n_b, n_v, n_a,
                       structure, coupling, ei_c, inv_s, qphi_u):
        zeros_b = ca.DM.zeros(n_b, 1)
        if vehicle is None:
            forces = g0
            # M q'' = V^T sum H_i f_i at rest
            qa = zeros_b
            for i in range(n_a):
                qa = qa + coupling(x0[i])[0] * g0[i]
            state = ca.vertcat(zeros_b, zeros_b, qa)
            moments = ca.DM.zeros(len(structure.sensor_positions), 1)
            for i in range(n_a):
                moments = moments + beam.section_correction_symbolic(structure.sensor_positions, x0[i]).T * forces[i]
            return state, forces, moments
        mv_c = ca.reshape(unpack[5], n_v, n_v)
        kv_c = ca.reshape(unpack[7], n_v, n_v)
        kt_c, ct_c, nst = unpack[8], unpack[9], unpack[10]
        minv_c = ca.reshape(unpack[12], n_v, n_v)
        # static equilibrium on the road under the wheels: (K_v + sum k e e^T) Y0 = -sum e k r
        k_full = kv_c
        rhs = ca.MX.zeros(n_v, 1)
        for i in range(n_a):
            a = vehicle.axle_dofs[i]
            e = ca.DM.zeros(n_v, 1)
            e[a] = 1.0
            k_full = k_full + kt_c[i] * ca.mtimes(e, e.T)
            rhs = rhs - e * kt_c[i] * r0[i]
        y0 = ca.solve(k_full, rhs)
        # the bridge is at rest; its DOFs take the first acceleration from the axle loads
        qa = zeros_b
        force_list = []
        for i in range(n_a):
            a = vehicle.axle_dofs[i]
            vh, _ = coupling(x0[i])
            p_i = nst[i] + kt_c[i] * (y0[a] + r0[i]) + ct_c[i] * rd0[i]
            force_list.append(p_i)
            qa = qa + vh * p_i
        forces = ca.vertcat(*force_list)
        # M_v Y0'' = -K_v Y0 - sum e (P_i - N_i)
        fv = -ca.mtimes(kv_c, y0)
        for i in range(n_a):
            e = ca.DM.zeros(n_v, 1)
            e[vehicle.axle_dofs[i]] = 1.0
            fv = fv - e * (forces[i] - nst[i])
        ya = ca.mtimes(minv_c, fv)
        state = ca.vertcat(zeros_b, y0, zeros_b, ca.DM.zeros(n_v, 1), qa, ya)
        moments = ca.DM.zeros(len(structure.sensor_positions), 1)
        for i in range(n_a):
            moments = moments + beam.section_correction_symbolic(structure.sensor_positions, x0[i]).T * forces[i]
        return state, forces, moments



def _combination(*terms):
    """sum c x over ``(c, x)`` terms, the ones with c == 0 left out (a5 = 0 for the average
    acceleration rule)."""
    out = 0
    for c, x in terms:
        if c != 0:
            out = out + c * x
    return out


def _newmark_update(du, ud, ua, a):
    """u''_new = a0 du - a2 u' - a3 u'', u'_new = a1 du - a4 u' - a5 u'' with du = u_new - u
    (Newmark in displacement form, Bathe's a0..a5)."""
    a0, a1, a2, a3, a4, a5 = a
    return (a0 * du - _combination((a2, ud), (a3, ua)),
            a1 * du - _combination((a4, ud), (a5, ua)))


def _modal_step(q_all, qd_all, qa_all, x, g, v, coupling, fold, binv, ei_c, inv_s, qphi_u, n_b, n_a,
                h, a, axles, dcorr):
    """One Newmark step of Eq. 3.50 at its structural cost: O(n_b n_axles + n_axles^3).

    The bridge is in mass-normalised modal coordinates with every mode kept, so its constant
    effective stiffness ``A_b = diag(w^2 + a1 2 xi w + a0)`` is diagonal; the vehicle's ``A_v`` is
    inverted once (in the constants).  The moving part ``sum_i u_i z_i^T`` (one rank-one term per
    axle, ``u_i = [V^T H_i; -e_{a_i}]``, ``z_i = (k_i + a1 c_i) u_i + c_i v_i [V^T dH_i; 0]``)
    is solved by the Woodbury identity, ``u = y - W S^-1 Z^T y`` with ``W = A^-1 U`` and the
    ``n_axles x n_axles`` matrix ``S = I + Z^T W``.  Every n_b-long operation is one of: the
    predictor solve ``y_b0 = A_b^-1 (M pred_m + C pred_c)`` (three folded diagonal factors
    ``fold``), the four DOF columns read and combined into ``V^T H_i``, ``V^T dH_i``
    (:func:`coupling`), dot products of those with the state, and the updates of q, q', q''; the
    inner products the Woodbury solve and the axle forces need are combined from these dots as
    scalars.

    ``axles`` is None for prescribed moving forces (``g`` the forces), else ``(axle_dofs, k, c,
    N, A_v^-1)``.  Returns ``(state_next, P, M)``.
    """
    a0, a1, a2, a3, a4, a5 = a
    q, qd, qa = q_all[:n_b], qd_all[:n_b], qa_all[:n_b]
    cq, cqd, cqa = fold[0], fold[1], fold[2]
    yb0 = cq * q + cqd * qd + cqa * qa                    # A_b^-1 (M pred_m + C_0 pred_c), bridge
    vh, vdh = zip(*[coupling(x[i]) for i in range(n_a)])
    bvh = [binv * vh[j] for j in range(n_a)]             # A_b^-1 V^T H_j
    if axles is None:
        q_new = yb0
        for j in range(n_a):
            q_new = q_new + bvh[j] * g[j]
        forces = g
        extra = ()
    else:
        dofs, kt, ct, nst, vinv = axles
        n_v = q_all.shape[0] - n_b
        vm, vc = ca.reshape(fold[3], n_v, n_v), ca.reshape(fold[4], n_v, n_v)
        y, yd, ya = q_all[n_b:], qd_all[n_b:], qa_all[n_b:]
        pc_v = _combination((a1, y), (a4, yd), (a5, ya))
        yv0 = ca.mtimes(vm, a0 * y + a2 * yd + a3 * ya) + ca.mtimes(vc, pc_v)
        # scalars: the axles' coupling vectors against the state and each other
        pc_b = _combination((a1, q), (a4, qd), (a5, qa))   # the damping predictor, bridge
        hpc = [ca.dot(vh[i], pc_b) for i in range(n_a)]
        hy = [ca.dot(vh[i], yb0) for i in range(n_a)]
        dy = [ca.dot(vdh[i], yb0) for i in range(n_a)]
        hb = [[None] * n_a for _ in range(n_a)]
        for i in range(n_a):
            for j in range(i, n_a):                         # H_i^T V A_b^-1 V^T H_j: symmetric
                hb[i][j] = hb[j][i] = ca.dot(vh[i], bvh[j])
        db = [[ca.dot(vdh[i], bvh[j]) for j in range(n_a)] for i in range(n_a)]
        kz = [kt[i] + a1 * ct[i] for i in range(n_a)]
        cvv = [ct[i] * v[i] for i in range(n_a)]
        # right-hand side: u_i (g_i + c_i u_i^T pred_c) + [H_i N_i; 0]
        coef = [g[i] + ct[i] * (hpc[i] - pc_v[dofs[i]]) for i in range(n_a)]
        fb = [coef[j] + nst[j] for j in range(n_a)]        # bridge weights of A_b^-1 V^T H_j
        yv = yv0
        for j in range(n_a):
            yv = yv - vinv[:, dofs[j]] * coef[j]
        # Woodbury: S = I + Z^T A^-1 U, r = Z^T y (y = A^-1 rhs)
        S, r = [], []
        for i in range(n_a):
            hy_i = hy[i] + sum(hb[i][j] * fb[j] for j in range(n_a))
            dy_i = dy[i] + sum(db[i][j] * fb[j] for j in range(n_a))
            r.append(kz[i] * (hy_i - yv[dofs[i]]) + cvv[i] * dy_i)
            S.append([(1.0 if i == j else 0.0) + kz[i] * (hb[i][j] + vinv[dofs[i], dofs[j]])
                      + cvv[i] * db[i][j] for j in range(n_a)])
        t = ca.solve(ca.blockcat(S), ca.vertcat(*r)) if n_a > 1 else ca.vertcat(r[0] / S[0][0])
        wts = [fb[j] - t[j] for j in range(n_a)]
        q_new = yb0
        for j in range(n_a):
            q_new = q_new + bvh[j] * wts[j]
        y_new = yv
        for j in range(n_a):
            y_new = y_new + vinv[:, dofs[j]] * t[j]
        ya_new, yd_new = _newmark_update(y_new - y, yd, ya, a)
        # axle forces (Eq. 3.47) from the same scalars: u_i^T u_new, u_i^T u'_new, w_i^T u_new
        force_list = []
        for i in range(n_a):
            hq_new = hy[i] + sum(hb[i][j] * wts[j] for j in range(n_a))
            dq_new = dy[i] + sum(db[i][j] * wts[j] for j in range(n_a))
            hqd_new = a1 * hq_new - hpc[i]      # u'_new = a1 (u_new - u) - a4 u' - a5 u''
            a_i = dofs[i]
            force_list.append(nst[i] + g[i] - kt[i] * (hq_new - y_new[a_i])
                              - ct[i] * (hqd_new - yd_new[a_i] + v[i] * dq_new))
        forces = ca.vertcat(*force_list)
        extra = (y_new, yd_new, ya_new)
    qa_new, qd_new = _newmark_update(q_new - q, qd, qa, a)
    # (Q V) q_new as one dot a sensor: the sums of the dense product in the same order, with the
    # running sum in a register rather than in the product's output
    qphi = np.asarray(qphi_u)
    moments = ei_c * inv_s * ca.vertcat(*[ca.dot(q_new, ca.DM(row)) for row in qphi])
    for i in range(n_a):
        moments = moments + dcorr[i].T * forces[i]
    if extra:
        state_next = ca.vertcat(q_new, extra[0], qd_new, extra[1], qa_new, extra[2])
    else:
        state_next = ca.vertcat(q_new, qd_new, qa_new)
    return state_next, forces, moments


def crossing_graph(problem: Problem, grid: CrossingGrid) -> CrossingGraph:
    """The cached :class:`CrossingGraph` for the problem's structure (built on first use)."""
    key = _structure(problem, grid)
    return GRAPH_CACHE.get_or_build(
        key, lambda: CrossingGraph(key, beam_for(problem.bridge), _event_vehicle(problem)))


# --------------------------------------------------------------------------- inputs and run
@dataclass(frozen=True)
class CrossingInputs:
    """Numeric inputs of one crossing: parameters, axle positions and the road per time.

    ``road`` stacks the elevation r [m] under each axle over its rate r' = v dr/dx [m/s]
    (vehicles), or the prescribed forces [N] over zeros (moving-force problems).
    """

    p: np.ndarray
    X: np.ndarray           # (n_axles, n_steps+1) axle positions [m]
    road: np.ndarray        # (2 n_axles, n_steps+1)
    speed: np.ndarray       # (n_axles,) speed of each axle [m/s]

    @property
    def elevation(self) -> np.ndarray:
        return self.road[: self.X.shape[0]]

    @property
    def elevation_rate(self) -> np.ndarray:
        return self.road[self.X.shape[0]:]


def axle_positions(problem: Problem, grid: CrossingGrid) -> np.ndarray:
    """x_i(t_k) = v (t_k - entry_time) - offset_i [m] for every axle of the event,
    shape (n_steps+1, n_axles)."""
    return problem.axle_positions(grid.times)


def axle_speeds(problem: Problem) -> np.ndarray:
    return np.concatenate([np.full(len(p.axle_offsets), p.speed) for p in problem.passages])


def check_simulable(problem: Problem) -> None:
    """A ValueError unless something with loads crosses (a vehicle model or prescribed forces)."""
    if problem.crosses == "geometry":
        raise ValueError("simulate: the problem gives the axle geometry only ([vehicle] "
                         "axle_spacings): no vehicle model or prescribed forces to simulate")


def crossing_inputs(problem: Problem, grid: CrossingGrid) -> CrossingInputs:
    check_simulable(problem)
    xs = axle_positions(problem, grid)
    v = axle_speeds(problem)
    if problem.crosses == "forces":
        from bwim.model.vehicle import moving_force_values

        forces = moving_force_values(problem, grid.times - grid.t0)
        p = np.array([problem.bridge.flexural_rigidity, problem.bridge.mass_per_length])
        return CrossingInputs(p, xs.T.copy(), np.vstack([forces.T, np.zeros_like(forces.T)]), v)
    if problem.road.profile.lower() == "smooth":    # r = r' = 0: no profile to interpolate
        r = rd = np.zeros_like(xs)
    else:
        road = road_profile(problem, float(xs.min()), float(xs.max()))
        r = road.elevation(xs)
        rd = v[None, :] * road.slope(xs)
    veh = _event_vehicle(problem)
    p = np.concatenate([[problem.bridge.flexural_rigidity, problem.bridge.mass_per_length],
                        veh.parameter_values])
    return CrossingInputs(p, xs.T.copy(), np.vstack([r.T, rd.T]), v)


def simulate_crossing(problem: Problem, progress=None) -> dict:
    """Run the crossing through the cached CasADi graph.

    Returns a dict of arrays at every Newmark step: ``t``, ``axle_positions`` (n_t, n_axles),
    ``axle_forces`` (contact force of each axle [N]; it acts on the bridge while
    0 <= x_i <= L), ``R``, ``Rdot`` (FE nodal), ``Y`` (vehicle DOFs), ``moments`` (n_t, k), plus
    ``grid``, ``build_time`` (0 when the graph came from the cache) and ``run_time``, and
    ``backend``: what ran the crossing ("compiled" or "casadi", :func:`_runner`).
    """
    check_simulable(problem)
    steps = time_grid(problem)
    check_simulation(problem, steps.time_step, steps.n_steps)   # before anything is built
    beam = beam_for(problem.bridge)
    grid = crossing_grid(problem, beam)
    inputs = crossing_inputs(problem, grid)
    cached = _structure(problem, grid) in GRAPH_CACHE
    graph = crossing_graph(problem, grid)
    build_time = 0.0 if cached else graph.build_time
    t_backend = time.perf_counter()
    runner, backend = _runner(graph, problem.simulation.backend)
    build_time += time.perf_counter() - t_backend
    t_run = time.perf_counter()
    states, forces, moments = runner.run(inputs.p, inputs.X, inputs.road, inputs.speed,
                                         progress=progress)
    run_time = time.perf_counter() - t_run
    out = _package(problem, beam, graph, grid, inputs, states, forces, moments,
                   build_time=build_time, run_time=run_time)
    out["backend"] = backend
    return out


class BackendNote(UserWarning):
    """Why a crossing ran through the MX graph although ``simulation.backend = "auto"``."""


_NOTE_REGISTRY: dict = {}
"""The warnings registry of the notes (Python's default filter shows each text once a process)."""


def _note_once(note: str) -> None:
    """A :class:`BackendNote` printed on one line (``bwim.simulate:0: BackendNote: ...``; no
    source line to quote)."""
    import warnings

    warnings.warn_explicit(note, BackendNote, "bwim.simulate", 0, module="bwim.simulate",
                           registry=_NOTE_REGISTRY)


def _runner(graph: CrossingGraph, backend: str):
    """What runs the crossing, and its name ("compiled" or "casadi").

    ``"auto"`` (the default) runs the compiled chunk when a C compiler is on PATH: the first
    crossing of a structure whose library is not yet on disk runs through the MX graph while the
    library compiles in the background, later ones run compiled.  Without a compiler (or when
    it failed) the MX graph runs, with a one-line :class:`BackendNote` once a process.  Both give
    the same numbers to round-off (``tests/test_compiled.py``).
    """
    if backend == "casadi":
        return graph, "casadi"
    if backend == "compiled":
        return graph.compiled(), "compiled"
    from bwim.model.compiled import find_c_compiler

    if graph._compiled is None and find_c_compiler() is None:
        _note_once("no C compiler (cc, gcc or clang) on PATH: the crossing runs through the "
                   "CasADi MX graph, several times slower; install one for the compiled backend")
        return graph, "casadi"
    try:
        runner = graph.compiled(wait=False)
    except RuntimeError as exc:                    # e.g. no writable cache folder
        _note_once(f"the compiled backend is unavailable ({str(exc).splitlines()[0]}): "
                   f"the crossing runs through the CasADi MX graph")
        return graph, "casadi"
    if runner.ready:
        return runner, "compiled"
    if runner.error is not None:
        _note_once(f"{str(runner.error).splitlines()[0]}: the crossing runs through the "
                   f"CasADi MX graph")
    return graph, "casadi"


def _package(problem, beam, graph, grid, inputs, states, forces, moments, build_time, run_time):
    n, n_b = graph.n, graph.n_b
    phi_t = beam.mode_shapes.T
    rows = states.T                 # one row a step (C order from the compiled backend)
    out = {
        "t": grid.times,
        "axle_positions": inputs.X.T,
        "axle_forces": forces.T,
        "R": rows[:, :n_b] @ phi_t,
        "Rdot": rows[:, n:n + n_b] @ phi_t,
        "Y": states[n_b:n].T,
        "Ydot": states[n + n_b:2 * n].T,
        "moments": moments.T,
        "grid": grid,
        "build_time": build_time,
        "run_time": run_time,
    }
    return out
