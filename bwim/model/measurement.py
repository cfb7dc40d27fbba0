"""Measurement: sampling the crossing and adding gauge noise.

The record keeps every ``substeps``-th Newmark step (the sampling interval is a whole number of
integration steps), and the measured moments are ::

    Z_noisy = Z + Ep * std(Z) * N(0, 1)

per sensor, with std over the record and the normal draws from
``numpy.random.default_rng(noise_seed)`` (deterministic for a seed).
"""
from __future__ import annotations

import numpy as np

from bwim.cache import StructureCache
from bwim.model.bridge import beam_for, element_shapes
from bwim.problem import Problem
from bwim.record import Record


def add_noise(moments: np.ndarray, level: float, seed: int) -> np.ndarray:
    """Z + Ep std(Z) N(0,1), column by column (one column a sensor)."""
    moments = np.asarray(moments, dtype=float)
    if level == 0:
        return moments.copy()
    rng = np.random.default_rng(seed)
    return moments + level * moments.std(axis=0)[None, :] * rng.standard_normal(moments.shape)


STATIC_ROWS_CACHE = StructureCache("static_moment_rows", maxsize=64)
"""``K_b^-1 Q^T`` of a beam and its sensors by element (:func:`static_moments`): the part of the
static moments that does not depend on where the loads are."""


STATIC_PEAK_CACHE = StructureCache("static_peak_moments", maxsize=32)
"""Static peak moments of a crossing by structure, static loads and axle positions
(:func:`static_peak_moments`)."""


def _static_rows(beam, sensor_positions) -> np.ndarray:
    """``K_b^-1 Q^T`` (the static sagging moment at the sensors per unit nodal load, Eq. 3.54)
    arranged by element, shape (elements, 4, k): entry ``[e, j]`` is the row of element ``e``'s
    DOF ``j`` (zero for a constrained DOF)."""
    def build():
        q = beam.moment_rows(sensor_positions)             # (k, n_dof)
        g = beam.static_displacements(q.T)                 # K^-1 Q^T, (n_dof, k); K symmetric
        full = np.zeros((2 * (beam.elements + 1), g.shape[1]))
        full[beam.free_dofs] = g
        return np.stack([full[2 * e: 2 * e + 4] for e in range(beam.elements)])

    key = (beam.params, tuple(np.atleast_1d(sensor_positions).tolist()))
    return STATIC_ROWS_CACHE.get_or_build(key, build)


def static_moments(beam, sensor_positions, x) -> np.ndarray:
    """Static sagging moment at the sensors per unit load at each ``x`` [m], (n_x, k): the values
    of :func:`bwim.influence.beam_values` (``Q K_b^-1 H(x) + D(x)``), with ``H(x)`` read on the
    four DOFs of the element under ``x`` (Eq. 3.37) instead of every DOF, and ``K_b^-1 Q^T``
    cached per beam and sensors."""
    x = np.atleast_1d(np.asarray(x, dtype=float))
    rows = _static_rows(beam, sensor_positions)
    l_e = beam.element_length
    e = np.clip(np.floor(x / l_e), 0, beam.elements - 1).astype(np.intp)
    shape, _ = element_shapes(x / l_e - e, l_e)                    # Eq. 3.17
    on = (x >= 0) & (x <= beam.span)
    picked = rows[e]                                               # (n_x, 4, k)
    total = sum(shape[j][:, None] * picked[:, j] for j in range(4)) * on[:, None]
    return total + beam.section_correction(sensor_positions, x)


def static_peak_moments(problem: Problem, axle_positions=None) -> np.ndarray:
    """Peak of the static moment at each sensor as the static axle loads cross [N m] (the
    denominator of the dynamic amplification), from the FE beam's influence lines
    (:func:`static_moments`).

    ``axle_positions`` (n_t, n_axles) [m]: the crossing's, if at hand (default: computed from the
    problem's time grid)."""
    from bwim.model.interaction import axle_positions as positions_of
    from bwim.model.interaction import crossing_grid

    beam = beam_for(problem.bridge)
    xs = positions_of(problem, crossing_grid(problem, beam)) if axle_positions is None \
        else np.asarray(axle_positions)
    static = problem.static_axle_loads

    def build():
        total = sum(static[i] * static_moments(beam, problem.sensor_positions, xs[:, i])
                    for i in range(xs.shape[1]))
        peak = total.max(axis=0)
        peak.setflags(write=False)
        return peak

    # the peak depends on the structure, the static loads and the positions alone: a warm
    # simulation of the same crossing reads it back (the key holds the positions' bytes)
    _static_rows(beam, problem.sensor_positions)          # K^-1 Q^T: built once per structure
    key = (beam.params, tuple(np.atleast_1d(problem.sensor_positions).tolist()),
           tuple(np.asarray(static, dtype=float).tolist()), xs.shape,
           np.ascontiguousarray(xs, dtype=float).tobytes())
    return STATIC_PEAK_CACHE.get_or_build(key, build).copy()


def measure(problem: Problem, crossing: dict) -> Record:
    """Turn a crossing (from :func:`bwim.model.interaction.simulate_crossing`) into a :class:`Record`."""
    grid = crossing["grid"]
    # copies in NumPy's row order whatever the backend's layout: the noise's std (a reduction)
    # and every later use then see the same array, so the record does not depend on the backend
    idx = np.arange(0, grid.n_steps + 1, grid.substeps)

    def sampled(a):
        # every step a sample: a C-order array is already in that order (no copy needed)
        return np.ascontiguousarray(a) if grid.substeps == 1 else a[idx]

    moments = sampled(crossing["moments"])
    meas = problem.measurement
    with np.errstate(over="ignore"):                # an overflow is refused just below
        measured = add_noise(moments, meas.noise_level, meas.noise_seed)
    if not np.all(np.isfinite(measured)):
        # refused before anything is written: inf in measurements.csv would be read back as a record
        raise ValueError(f"measurement.noise_level = {meas.noise_level!r} makes the measured moments "
                         f"overflow (Ep std(Z) N(0,1) beyond 1.8e308 N m): Ep is a fraction of the "
                         f"moments' standard deviation, e.g. 0.02 for 2 %")
    return Record(
        t=sampled(crossing["t"]),
        measured_moments=measured,
        sensor_positions=np.asarray(problem.sensor_positions),
        moments=moments,
        axle_positions=sampled(crossing["axle_positions"]),
        axle_forces=sampled(crossing["axle_forces"]),
        static_axle_loads=problem.static_axle_loads,
        bridge_displacements=sampled(crossing["R"]),
        bridge_velocities=sampled(crossing["Rdot"]),
        vehicle_dofs=sampled(crossing["Y"]),
        info={"time_step": grid.time_step, "substeps": grid.substeps,
              "build_time": crossing["build_time"], "run_time": crossing["run_time"],
              "backend": crossing.get("backend", "casadi"),
              "static_peak_moments": static_peak_moments(problem, crossing["axle_positions"])},
    )
