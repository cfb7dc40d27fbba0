"""Measurement: sampling the crossing and adding gauge noise.

The record keeps every ``substeps``-th Newmark step (the sampling interval is a whole number of
integration steps), and the measured moments are ::

    Z_noisy = Z + Ep * std(Z) * N(0, 1)

per sensor, with std over the record and the normal draws from
``numpy.random.default_rng(noise_seed)`` (deterministic for a seed).
"""
from __future__ import annotations

import numpy as np

from bwim.model.bridge import beam_for
from bwim.problem import Problem
from bwim.record import Record


def add_noise(moments: np.ndarray, level: float, seed: int) -> np.ndarray:
    """Z + Ep std(Z) N(0,1), column by column (one column a sensor)."""
    moments = np.asarray(moments, dtype=float)
    if level == 0:
        return moments.copy()
    rng = np.random.default_rng(seed)
    return moments + level * moments.std(axis=0)[None, :] * rng.standard_normal(moments.shape)


def static_peak_moments(problem: Problem, axle_positions=None) -> np.ndarray:
    """Peak of the static moment at each sensor as the static axle loads cross [N m] (the
    denominator of the dynamic amplification), from the FE beam's influence lines.

    ``axle_positions`` (n_t, n_axles) [m]: the crossing's, if at hand (default: computed from the
    problem's time grid)."""
    from bwim.influence import beam_values
    from bwim.model.interaction import crossing_grid
    from bwim.model.interaction import axle_positions as positions_of

    beam = beam_for(problem.bridge)
    xs = positions_of(problem, crossing_grid(problem, beam)) if axle_positions is None \
        else np.asarray(axle_positions)
    static = problem.static_axle_loads
    total = sum(static[i] * beam_values(beam, problem.sensor_positions, xs[:, i])
                for i in range(xs.shape[1]))
    return total.max(axis=0)


def measure(problem: Problem, crossing: dict) -> Record:
    """Turn a crossing (from :func:`bwim.model.interaction.simulate_crossing`) into a :class:`Record`."""
    grid = crossing["grid"]
    idx = slice(0, grid.n_steps + 1, grid.substeps)   # views of the crossing's arrays, no copies
    moments = crossing["moments"][idx]
    meas = problem.measurement
    with np.errstate(over="ignore"):                # an overflow is refused just below
        measured = add_noise(moments, meas.noise_level, meas.noise_seed)
    if not np.all(np.isfinite(measured)):
        # refused before anything is written: inf in measurements.csv would be read back as a record
        raise ValueError(f"measurement.noise_level = {meas.noise_level!r} makes the measured moments "
                         f"overflow (Ep std(Z) N(0,1) beyond 1.8e308 N m): Ep is a fraction of the "
                         f"moments' standard deviation, e.g. 0.02 for 2 %")
    return Record(
        t=crossing["t"][idx],
        measured_moments=measured,
        sensor_positions=np.asarray(problem.sensor_positions),
        moments=moments,
        axle_positions=crossing["axle_positions"][idx],
        axle_forces=crossing["axle_forces"][idx],
        static_axle_loads=problem.static_axle_loads,
        bridge_displacements=crossing["R"][idx],
        bridge_velocities=crossing["Rdot"][idx],
        vehicle_dofs=crossing["Y"][idx],
        info={"time_step": grid.time_step, "substeps": grid.substeps,
              "build_time": crossing["build_time"], "run_time": crossing["run_time"],
              "backend": crossing.get("backend", "casadi"),
              "static_peak_moments": static_peak_moments(problem, crossing["axle_positions"])},
    )
