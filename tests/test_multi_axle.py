"""Vehicles from a description (rigid bodies, axles, articulations) and events of several
vehicles (issue 7): static solution, equivalence with the half-car, smooth-road means, events."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

import bwim
from bwim.model.interaction import simulate_crossing
from bwim.problem import load_vehicle, problem_from_dict
from bwim.model.vehicle import half_car_as_rigid_bodies
from factories import with_passage

PROBLEMS = Path(__file__).resolve().parents[1] / "problems"

# an independent simulator's static solution of the 3S2 (issue 7), g = 9.81
THREE_S_TWO_STATIC = np.array([39090.0, 78750.0, 65113.0, 51953.0, 38793.0])


def _event(vehicles, sampling_rate=500.0, road="smooth", tail=0.0):
    return problem_from_dict({
        "bridge": {"span": 30.0, "flexural_rigidity": 1.274916e11, "mass_per_length": 12000.0,
                   "damping_ratio": 0.02, "elements": 30},
        "vehicles": vehicles,
        "road": {"profile": road, "seed": 3},
        "sensors": {"positions": [7.5, 15.0, 22.5]},
        "measurement": {"sampling_rate": sampling_rate},
        "simulation": {"tail": tail},
    }, source=PROBLEMS / "event.toml")


def test_three_s_two_static_axle_loads_match_independent_solution():
    truck = load_vehicle(PROBLEMS / "vehicles" / "three_s_two.toml")
    loads = truck.static_axle_loads
    np.testing.assert_allclose(loads, THREE_S_TWO_STATIC, rtol=1e-3)
    assert loads.sum() == pytest.approx(273699.0, rel=1e-6)
    # the static solution is in equilibrium: tyre forces carry the whole weight
    total_mass = 3100.0 + 20000.0 + 750.0 * 2 + 1100.0 * 3
    assert loads.sum() == pytest.approx(total_mass * 9.81, rel=1e-12)


def test_articulated_vehicle_matrices_are_symmetric_and_positive_definite_on_tyres():
    truck = load_vehicle(PROBLEMS / "vehicles" / "three_s_two.toml")
    m, c, k, kt, _, _ = truck.numeric_matrices()
    for mat in (m, c, k):
        np.testing.assert_allclose(mat, mat.T, atol=1e-9 * np.abs(mat).max())
    k_tyres = k.copy()
    for d, kti in zip(truck.axle_dofs, kt):
        k_tyres[d, d] += kti
    assert np.all(np.linalg.eigvalsh(k_tyres) > 0)
    assert np.all(np.linalg.eigvalsh(m) > 0)
    assert truck.n_dof == 8     # 2 bodies x 2 + 5 axles - 1 hinge


def test_half_car_in_the_general_description_gives_the_same_record():
    problem = bwim.load_problem(PROBLEMS / "reference.toml")
    problem = dataclasses.replace(problem, road=dataclasses.replace(problem.road, profile="ISO-B"))
    general = with_passage(problem, vehicle=half_car_as_rigid_bodies(problem.passages[0].vehicle))
    a = simulate_crossing(problem)
    b = simulate_crossing(general)
    for key in ("axle_forces", "moments", "R"):
        scale = np.abs(a[key]).max()
        assert np.abs(a[key] - b[key]).max() <= 1e-10 * scale, key


def test_three_s_two_mean_axle_forces_on_smooth_road_equal_static_loads():
    problem = _event([{"file": "vehicles/three_s_two.toml", "speed": 20.0}])
    rec = simulate_crossing(problem)
    static = problem.static_axle_loads
    for i in range(problem.n_axles):
        on = (rec["axle_positions"][:, i] >= 0) & (rec["axle_positions"][:, i] <= 30.0)
        mean = rec["axle_forces"][on, i].mean()
        assert abs(mean - static[i]) / static[i] < 5e-3, (i, mean, static[i])


def test_second_vehicle_on_the_approach_does_not_change_the_first_vehicles_record():
    first = {"file": "vehicles/three_s_two.toml", "speed": 20.0}
    second = {"file": "vehicles/two_axle.toml", "speed": 20.0, "entry_time": (13.4 + 20.0) / 20.0}
    alone = simulate_crossing(_event([first], tail=1.5))     # long enough to compare below
    both = simulate_crossing(_event([first, second]))
    # until the second vehicle's front axle reaches the bridge the records are the same
    n = int(np.searchsorted(both["t"], second["entry_time"]))
    assert n > 100
    for key in ("moments", "R"):
        a, b = alone[key][:n], both[key][:n]
        assert np.abs(a - b).max() <= 1e-10 * np.abs(a).max(), key
    np.testing.assert_allclose(both["axle_forces"][:n, :5], alone["axle_forces"][:n], rtol=1e-10)
    # with the 2-axle truck's front axle at mid-span, it adds about its static moment there
    k = int(np.searchsorted(both["t"], second["entry_time"] + 15.0 / 20.0))
    added = both["moments"][k, 1] - alone["moments"][k, 1]
    static = 110281.67 * 7.5 + 93128.68 * (15.0 - 4.26) / 2.0   # Eq. 3.56 at mid-span
    assert abs(added - static) / static < 0.1


def test_event_axles_are_numbered_across_vehicles_front_vehicle_first():
    problem = _event([{"file": "vehicles/three_s_two.toml", "speed": 20.0},
                      {"file": "vehicles/two_axle.toml", "speed": 15.0, "entry_time": 2.0}])
    assert problem.n_axles == 7
    x = problem.axle_positions(np.array([2.0]))[0]
    np.testing.assert_allclose(x[:5], 40.0 - np.array([0, 4.5, 11.0, 12.2, 13.4]))
    np.testing.assert_allclose(x[5:], [0.0, -4.26])
    start, end = problem.time_on_bridge
    assert start == 0.0 and end == pytest.approx(2.0 + (30.0 + 4.26) / 15.0)


def test_vehicle_description_errors_name_the_field(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('model = "rigid-bodies"\n[[bodies]]\nmass = -1.0\npitch_inertia = 1.0\ncg = 0.0\n')
    with pytest.raises(ValueError, match="bodies.mass"):
        load_vehicle(bad)
    bad.write_text('model = "tank"\n')
    with pytest.raises(ValueError, match="model"):
        load_vehicle(bad)
    with pytest.raises(ValueError, match="vehicles\\[0\\].speed"):
        _event([{"file": "vehicles/two_axle.toml", "speed": 0.0}])


def test_method_one_weighs_each_vehicle_of_an_event_and_reports_the_tridem_as_a_group(tmp_path):
    import json

    from bwim.cli import main

    problem_file = PROBLEMS / "event_two_trucks.toml"
    assert main(["simulate", str(problem_file), "--out", str(tmp_path)]) == 0
    assert main(["identify", str(problem_file), "--measurements", str(tmp_path / "measurements.csv"),
                 "--truth", str(tmp_path / "truth.csv"), "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    # gross weight of each vehicle within 1 % on a noise-free record
    assert len(summary["vehicle_gross_errors_percent"]) == 2
    assert max(abs(e) for e in summary["vehicle_gross_errors_percent"]) < 1.0
    # the 3S2's tridem: axles 3-5, group weight within 2 %, single axles reported not separable
    groups = summary["axle_groups"]
    tridem = groups.index([3, 4, 5])
    assert abs(summary["group_errors_percent"][tridem]) < 2.0
    assert summary["group_axles_separable"][tridem] is False
    # the well spaced axles of the 2-axle truck are separable
    assert summary["group_axles_separable"][groups.index([6])] is True


def test_axle_groups_follow_the_spacing_rule():
    from bwim.axle_groups import axle_groups

    problem = _event([{"file": "vehicles/three_axle_rigid.toml", "speed": 20.0},
                      {"file": "vehicles/three_s_two.toml", "speed": 20.0, "entry_time": 3.0}])
    # tandem 1.3 m apart, then the 3S2: steer, drive, tridem (1.2 m); vehicles never merge
    assert axle_groups(problem) == [(0,), (1, 2), (3,), (4,), (5, 6, 7)]


def test_graph_cache_keeps_a_bounded_number_of_structures(monkeypatch):
    from bwim.model import interaction

    monkeypatch.setattr(interaction.GRAPH_CACHE, "maxsize", 2)
    interaction.GRAPH_CACHE.clear()
    base = bwim.load_problem(PROBLEMS / "reference.toml")
    graphs = []
    for sensors in ((10.0,), (12.0,), (14.0,)):
        p = dataclasses.replace(base, sensor_positions=sensors)
        grid = interaction.crossing_grid(p, interaction.beam_for(p.bridge))
        graphs.append(interaction.crossing_graph(p, grid))
    assert interaction.GRAPH_CACHE.info().size == 2
    # the first structure was dropped; the most recent ones are kept and reused
    p = dataclasses.replace(base, sensor_positions=(14.0,))
    grid = interaction.crossing_grid(p, interaction.beam_for(p.bridge))
    assert interaction.crossing_graph(p, grid) is graphs[-1]
    interaction.GRAPH_CACHE.clear()
