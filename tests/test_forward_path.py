"""bwim.simulate end to end: structure-only work done once, the same record every call."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

import bwim
import bwim.cache
from bwim.influence import beam_values
from bwim.model.bridge import beam_for
from bwim.model.measurement import static_moments, static_peak_moments

ROOT = Path(__file__).resolve().parents[1]


def test_static_moments_by_element_equal_the_dense_influence_values():
    """The four-DOF gather against Q K^-1 H(x) + D(x) over every DOF, on and off the span, at the
    nodes and the sensors, for pinned and partly fixed supports."""
    for name in ("reference", "calibration/partly_fixed"):
        problem = bwim.load_problem(ROOT / "problems" / f"{name}.toml")
        beam = beam_for(problem.bridge)
        x = np.concatenate([np.linspace(-2.0, problem.bridge.span + 2.0, 801), beam.node_positions,
                            np.asarray(problem.sensor_positions)])
        dense = beam_values(beam, problem.sensor_positions, x)
        assert np.abs(static_moments(beam, problem.sensor_positions, x) - dense).max() \
            <= 1e-12 * np.abs(dense).max(), name


def test_static_peak_from_the_crossings_positions_equals_the_one_from_the_problem():
    problem = bwim.load_problem(ROOT / "problems" / "reference.toml")
    record = bwim.simulate(problem)
    assert np.array_equal(record.info["static_peak_moments"], static_peak_moments(problem))
    # the closed form of a simply supported span: the peak of a two-axle static load at midspan
    # lies between the heavier axle alone (N L / 4) and the gross weight there
    n = problem.static_axle_loads
    mid = record.info["static_peak_moments"][1]
    assert n.max() * problem.bridge.span / 4 < mid < n.sum() * problem.bridge.span / 4


def test_a_second_simulate_of_the_same_structure_builds_nothing():
    problem = bwim.load_problem(ROOT / "problems" / "reference.toml")
    problem = dataclasses.replace(problem, simulation=dataclasses.replace(problem.simulation,
                                                                          backend="casadi"))
    first = bwim.simulate(problem)
    before = bwim.cache.info()
    second = bwim.simulate(problem)
    after = bwim.cache.info()
    for name in ("beam", "crossing_graph", "static_moment_rows"):
        assert after[name].misses == before[name].misses, name
        assert after[name].hits > before[name].hits, name
    assert second.info["build_time"] < first.info["build_time"] or first.info["build_time"] < 0.01
    for field in ("t", "measured_moments", "moments", "axle_forces", "bridge_displacements",
                  "vehicle_dofs"):
        assert np.array_equal(getattr(first, field), getattr(second, field)), field


def test_the_measured_record_does_not_depend_on_the_memory_layout_of_the_crossing():
    """The compiled backend returns its arrays in another memory order than the MX graph; the
    noise's std is a reduction whose last bits depend on that order unless the record copies."""
    from bwim.model.interaction import simulate_crossing
    from bwim.model.measurement import measure

    problem = bwim.load_problem(ROOT / "problems" / "noise_5pct.toml")
    crossing = simulate_crossing(problem)
    def flipped(v):
        """``v`` in the other memory order (rows contiguous <-> columns contiguous)."""
        if not isinstance(v, np.ndarray) or v.ndim != 2:
            return v
        return np.asfortranarray(v) if v.flags.c_contiguous else np.ascontiguousarray(v)

    other = {k: flipped(v) for k, v in crossing.items()}
    assert crossing["moments"].flags.c_contiguous != other["moments"].flags.c_contiguous
    a, b = measure(problem, crossing), measure(problem, other)
    assert np.array_equal(a.measured_moments, b.measured_moments)
    assert np.array_equal(a.moments, b.moments)
