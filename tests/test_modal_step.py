"""The Newmark step of the crossing graph (modal bridge, Woodbury from scalar products,
:func:`bwim.model.interaction._modal_step`) against the dense nodal formulation
(:mod:`bwim.model.interaction_numpy`: coupled matrices assembled in FE nodal coordinates and solved
densely every step, no shared step code), and the per-call caches of the forward path."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

import bwim
from bwim.model import interaction, measurement
from bwim.model.interaction_numpy import simulate_crossing_numpy

ROOT = Path(__file__).resolve().parents[1]
PEAK_TOLERANCE = 1e-10


def _small(name, elements, road=None, **bridge):
    """A bundled problem on a coarse mesh, sampled at 250 Hz with a 2 ms step (a few hundred
    steps: the dense nodal loop is slow)."""
    problem = bwim.load_problem(ROOT / "problems" / name)
    problem = dataclasses.replace(
        problem, bridge=dataclasses.replace(problem.bridge, elements=elements, **bridge),
        measurement=dataclasses.replace(problem.measurement, sampling_rate=250.0),
        simulation=dataclasses.replace(problem.simulation, backend="casadi", time_step=0.002,
                                       modes_resolved=2))
    if road is not None:
        problem = dataclasses.replace(problem, road=dataclasses.replace(problem.road, **road))
    return problem


CASES = {
    "half-car on an ISO-B road": lambda: _small("reference.toml", 8, {"profile": "ISO-B", "seed": 2}),
    "prescribed moving forces": lambda: _small("two_moving_forces.toml", 10),
    "partly fixed supports": lambda: _small(
        "reference.toml", 8, {"profile": "ISO-B", "seed": 5},
        support_rotational_stiffness=(4.0e9, 1.0e9)),
}


@pytest.mark.parametrize("case", list(CASES))
def test_modal_step_equals_the_dense_nodal_crossing_to_1e_10_of_each_peak(case):
    problem = CASES[case]()
    ours = interaction.simulate_crossing(problem)
    dense = simulate_crossing_numpy(problem)
    np.testing.assert_array_equal(ours["t"], dense["t"])
    for key in ("axle_forces", "moments", "R", "Rdot", "Y"):
        a, b = np.asarray(ours[key]), np.asarray(dense[key])
        assert a.shape == b.shape, key
        if b.size:
            assert np.abs(a - b).max() <= PEAK_TOLERANCE * np.abs(b).max(), key
    # the crossing is not trivial: the deck moves and the moments are those of a loaded span
    assert np.abs(dense["moments"]).max() > 1e4


def test_partly_fixed_supports_change_the_crossing():
    """The fixity case above is a different structure (its modes differ), not the pinned one."""
    pinned = interaction.simulate_crossing(_small("reference.toml", 8, {"profile": "ISO-B", "seed": 5}))
    fixed = interaction.simulate_crossing(CASES["partly fixed supports"]())
    assert np.abs(fixed["moments"] - pinned["moments"]).max() > 1e-3 * np.abs(pinned["moments"]).max()


def test_a_warm_simulate_reads_the_static_peak_back_and_a_new_load_does_not():
    problem = _small("reference.toml", 8)
    first = bwim.simulate(problem)
    before = bwim.cache.info()["static_peak_moments"]
    second = bwim.simulate(problem)
    after = bwim.cache.info()["static_peak_moments"]
    assert after.hits == before.hits + 1 and after.misses == before.misses
    np.testing.assert_array_equal(second.info["static_peak_moments"],
                                  first.info["static_peak_moments"])
    # the cached value is the computed one, and a caller cannot change it through the record
    fresh = measurement.static_peak_moments(problem)
    second.info["static_peak_moments"][:] = 0.0
    np.testing.assert_array_equal(measurement.static_peak_moments(problem), fresh)
    heavier = dataclasses.replace(problem, passages=tuple(
        dataclasses.replace(p, vehicle=dataclasses.replace(p.vehicle, body_mass=2 * p.vehicle.body_mass))
        for p in problem.passages))
    assert not np.allclose(measurement.static_peak_moments(heavier), fresh)
