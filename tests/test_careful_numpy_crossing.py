"""The benchmark's careful NumPy loop (scripts/careful_numpy_crossing.py) is the same model and the
same time integration as bwim's crossing: they agree to round-off, so a ratio of their times
compares implementations, not models."""
from __future__ import annotations

import dataclasses
import importlib.util
from pathlib import Path

import numpy as np

import bwim
from bwim.model import interaction
from factories import with_passage

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("careful_numpy_crossing",
                                              ROOT / "scripts" / "careful_numpy_crossing.py")
careful = importlib.util.module_from_spec(spec)
spec.loader.exec_module(careful)


def _bwim_crossing(problem, careful_run):
    inputs = careful_run.inputs
    graph = interaction.crossing_graph(problem, careful_run.grid)
    return graph.run(inputs.p, inputs.X, inputs.road, inputs.speed)


def _relative(a, b):
    return float(np.abs(a - b).max() / np.abs(b).max())


def test_careful_loop_agrees_with_bwims_crossing_on_a_rough_road_to_1e_10():
    problem = bwim.load_problem(ROOT / "problems" / "reference.toml")
    problem = with_passage(dataclasses.replace(
        problem, road=dataclasses.replace(problem.road, profile="ISO-B", seed=3)), speed=27.0)
    run = careful.CarefulCrossing(problem)
    states, forces, moments = run.run()
    ref_states, ref_forces, ref_moments = _bwim_crossing(problem, run)
    n = run.n
    assert _relative(forces, ref_forces.T) <= careful.TOLERANCE
    assert _relative(moments, ref_moments.T) <= careful.TOLERANCE
    for block in range(3):                       # displacements, velocities, accelerations
        rows = slice(block * n, (block + 1) * n)
        assert _relative(states[:, rows], ref_states[rows].T) <= careful.TOLERANCE, block
    # and it is a crossing: the axle forces sum to about the static weight while both are on
    on = (run.inputs.X >= 0).all(axis=0) & (run.inputs.X <= problem.bridge.span).all(axis=0)
    assert abs(forces[on].sum(axis=1).mean() / problem.static_axle_loads.sum() - 1) < 0.02


def test_careful_loop_agrees_for_two_vehicles_on_the_bridge():
    problem = bwim.load_problem(ROOT / "problems" / "event_two_trucks.toml")
    run = careful.CarefulCrossing(problem)
    _, forces, moments = run.run()
    _, ref_forces, ref_moments = _bwim_crossing(problem, run)
    assert _relative(forces, ref_forces.T) <= careful.TOLERANCE
    assert _relative(moments, ref_moments.T) <= careful.TOLERANCE
