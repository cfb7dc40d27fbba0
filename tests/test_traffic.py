"""Continuous traffic records (bwim.traffic, the [traffic] problem table, bwim simulate).

Truths: the ordinary one-vehicle crossing, one coupled crossing of every vehicle of the record
(the bridge state carried between events must reproduce it), the sum of separate crossings for
vehicles far apart, and the vehicles' static loads from gravity and equilibrium.
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path
import subprocess
import sys

import numpy as np
import pytest

from bwim.model.interaction import simulate_crossing
from bwim.problem import problem_from_dict
from bwim.traffic import (read_vehicles, simulate_traffic, traffic_events, traffic_vehicles,
                          write_traffic_record)

ROOT = Path(__file__).resolve().parent.parent
SOURCE = ROOT / "problems" / "traffic_test.toml"     # not a file: relative paths from problems/
G = 9.81


def traffic_dict(vehicles, duration=14.0, road="smooth", noise=0.0, approach=0.0, elements=10):
    return {"bridge": {"span": 30.0, "flexural_rigidity": 1.274916e11, "mass_per_length": 12000.0,
                       "damping_ratio": 0.02, "elements": elements},
            "traffic": {"duration": duration, "approach": approach, "vehicles": vehicles},
            "road": {"profile": road, "seed": 4},
            "sensors": {"positions": [7.5, 15.0, 22.5]},
            "measurement": {"sampling_rate": 200.0, "noise_level": noise, "noise_seed": 2}}


def traffic(vehicles, **kw):
    return problem_from_dict(traffic_dict(vehicles, **kw), source=SOURCE)


def veh(name, speed, **timing):
    return {"file": f"vehicles/{name}.toml", "speed": speed, **timing}


def one_crossing(problem, passages, tail=0.0):
    """The ordinary coupled crossing of ``passages`` (no traffic), sampled: (t, moments)."""
    p = replace(problem, passages=tuple(passages), traffic_record=None,
                simulation=replace(problem.simulation, tail=tail))
    c = simulate_crossing(p)
    idx = np.arange(0, c["grid"].n_steps + 1, c["grid"].substeps)
    return c["t"][idx], c["moments"][idx]


def at_samples(record, t):
    i0 = int(round(t[0] * 200.0))
    return record.moments[i0:i0 + t.size]


@pytest.fixture(scope="module")
def mixed():
    """A two-axle truck, then a 3S2 with a two-axle truck right behind it (both on the bridge at
    once), then a three-axle rigid; smooth road, entries on the sample grid."""
    return traffic([veh("two_axle", 20.0, entry_time=0.5), veh("three_s_two", 22.0, entry_time=4.0),
                    veh("two_axle", 20.0, entry_time=5.2), veh("three_axle_rigid", 15.0, entry_time=10.0)])


def test_vehicles_on_the_bridge_at_once_are_one_event(mixed):
    events = traffic_events(mixed)
    assert [e.passages for e in events] == [(0,), (1, 2), (3,)]
    # every window starts at or before its entries and ends after the last exit
    for e in events:
        for j in e.passages:
            p = mixed.passages[j]
            assert e.start_sample / 200.0 <= p.entry_time
            assert e.end_sample / 200.0 >= p.entry_time + p.crossing_duration(30.0)


def test_traffic_record_equals_one_coupled_crossing_of_all_vehicles(mixed):
    # the bridge state is carried through the free vibration between events: exact on a
    # smooth road (the vehicles not yet on the bridge stay in equilibrium in the one crossing)
    record = simulate_traffic(mixed)
    t, m = one_crossing(mixed, mixed.passages)
    assert np.max(np.abs(at_samples(record, t) - m)) < 1e-10 * np.max(np.abs(m))
    assert np.all(record.moments[:int(0.5 * 200)] == 0)          # at rest before the first


def test_a_single_vehicle_in_traffic_gives_the_ordinary_crossing_and_its_free_vibration():
    # ISO-A road: the record's one road is the ordinary crossing's (same stretch, same seed)
    problem = traffic([veh("three_axle_rigid", 18.0, entry_time=1.0)], duration=6.0, road="ISO-A")
    record = simulate_traffic(problem)
    t, m = one_crossing(problem, problem.passages)
    assert np.max(np.abs(at_samples(record, t) - m)) < 1e-10 * np.max(np.abs(m))
    # after the crossing: the Newmark recursion of the free bridge, as a crossing with a tail
    # (whose road stretch is longer: compare on a smooth road)
    smooth = replace(problem, road=replace(problem.road, profile="smooth"))
    t2, m2 = one_crossing(smooth, smooth.passages, tail=3.0)
    rec2 = simulate_traffic(smooth)
    assert np.max(np.abs(at_samples(rec2, t2) - m2)) < 1e-10 * np.max(np.abs(m2))


def test_vehicles_far_apart_give_the_sum_of_their_separate_crossings():
    a, b = veh("two_axle", 20.0, entry_time=0.5), veh("three_s_two", 25.0, entry_time=12.0)
    problem = traffic([a, b], duration=16.0)
    record = simulate_traffic(problem)
    t_a, m_a = one_crossing(problem, problem.passages[:1], tail=15.0)
    t_b, m_b = one_crossing(problem, problem.passages[1:], tail=3.0)
    total = np.zeros_like(record.moments)
    for t, m in ((t_a, m_a), (t_b, m_b)):
        i = int(round(t[0] * 200))
        total[i:i + t.size] += m[:total.shape[0] - i]
    # the second crossing meets the first's residual vibration (11.5 s of 2 % damping later:
    # ~1e-4 of its amplitude); superposition holds to that
    rel = np.max(np.abs(record.moments - total)) / np.max(np.abs(record.moments))
    assert rel < 1e-5


def test_vehicles_table_has_the_models_static_loads(mixed, tmp_path):
    write_traffic_record(mixed, tmp_path)
    rows = read_vehicles(tmp_path / "vehicles.csv")
    assert [r.vehicle for r in rows] == [1, 2, 3, 4] and [r.event for r in rows] == [1, 2, 2, 3]
    assert [r.entry_time for r in rows] == [0.5, 4.0, 5.2, 10.0]
    # two-axle half-car: gravity on body and axles, body shared by lever arms (a1 S behind front)
    car = mixed.passages[0].vehicle
    s, a = car.axle_spacing, car.cg_from_front_axle
    rear = G * (car.body_mass * a / s + car.axle_masses[1])
    front = G * (car.body_mass * (s - a) / s + car.axle_masses[0])
    np.testing.assert_allclose(rows[0].axle_weights, [front, rear], rtol=1e-12)
    assert rows[0].spacings == (s,)
    # 3S2: the static solution its file states (N), and gravity on its 27 900 kg
    np.testing.assert_allclose(rows[1].axle_weights, [39090, 78750, 65113, 51953, 38793], atol=1.0)
    assert rows[1].gross_weight == pytest.approx(G * 27900.0, rel=1e-12)
    assert rows[1].spacings == (4.5, 6.5, 1.2, 1.2) and rows[1].axles == 5
    header = (tmp_path / "vehicles.csv").read_text().splitlines()[0].split(",")
    assert header[:5] == ["vehicle", "entry_time_s", "speed_m_s", "axles", "gross_weight_N"]
    assert "axle_weight_5_N" in header and "spacing_4_m" in header
    first = (tmp_path / "vehicles.csv").read_text().splitlines()[1].split(",")
    assert first[header.index("axle_weight_3_N")] == ""            # fewer axles: empty cells


def test_a_record_streamed_to_disk_equals_the_one_in_memory(mixed, tmp_path):
    noisy = replace(mixed, measurement=replace(mixed.measurement, noise_level=0.03))
    summary = write_traffic_record(noisy, tmp_path, chunk_rows=333)
    rec = simulate_traffic(noisy)
    meas = np.loadtxt(tmp_path / "measurements.csv", delimiter=",", skiprows=1)
    truth = np.loadtxt(tmp_path / "truth.csv", delimiter=",", skiprows=1)
    np.testing.assert_array_equal(meas[:, 0], rec.t)
    scale = np.max(np.abs(rec.moments))
    assert np.max(np.abs(truth[:, 1:] - rec.moments)) < 1e-12 * scale
    assert np.max(np.abs(meas[:, 1:] - rec.measured_moments)) < 1e-12 * scale
    # the noise is Ep std(Z) N(0,1) with std over the whole record
    np.testing.assert_allclose(summary["noise_std_basis_Nm"], rec.moments.std(axis=0), rtol=1e-10)
    assert summary["events"] == 3 and summary["vehicles"] == 4


def test_headway_and_gap_place_the_vehicles():
    p = traffic([veh("two_axle", 20.0, headway=1.0), veh("two_axle", 20.0, headway=6.0),
                 veh("three_s_two", 10.0, gap=2.0), veh("two_axle", 20.0, gap=3.0)], duration=30.0)
    e = [q.entry_time for q in p.passages]
    assert e[:3] == [1.0, 7.0, 7.0 + 4.26 / 20.0 + 2.0]
    assert e[3] == pytest.approx(e[2] + 13.4 / 10.0 + 3.0)


def test_a_drawn_population_is_a_function_of_its_seed_and_fits_the_record():
    data = traffic_dict([], duration=120.0)
    data["traffic"] = {"duration": 120.0, "population": {
        "seed": 5, "speed": {"distribution": "uniform", "low": 10.0, "high": 30.0},
        "headway": {"distribution": "exponential", "mean": 8.0, "minimum": 2.0},
        "vehicles": [{"file": "vehicles/two_axle.toml", "share": 3.0},
                     {"file": "vehicles/three_s_two.toml", "share": 1.0}]}}
    p1, p2 = problem_from_dict(data, source=SOURCE), problem_from_dict(data, source=SOURCE)
    assert p1.passages == p2.passages and len(p1.passages) > 5
    assert p1.traffic_record.population == "population seed 5"
    gaps = np.diff([q.entry_time for q in p1.passages])
    assert np.all(gaps >= 2.0) and all(10 <= q.speed <= 30 for q in p1.passages)
    assert max(q.entry_time + q.crossing_duration(30.0) for q in p1.passages) <= 120.0
    data["traffic"]["population"]["count"] = 3
    assert len(problem_from_dict(data, source=SOURCE).passages) == 3
    rows = traffic_vehicles(p1)
    assert {r.axles for r in rows} <= {2, 5}


@pytest.mark.parametrize("change, message", [
    (lambda d: d["traffic"].pop("duration"), "traffic.duration"),
    (lambda d: d["traffic"].update(duration=-1.0), "traffic.duration"),
    (lambda d: d["traffic"]["vehicles"][0].update(headway=2.0), "traffic.vehicles[0]: give exactly one"),
    (lambda d: d["traffic"]["vehicles"][1].update(entry_time=13.5), "traffic.vehicles[1]: leaves the bridge"),
    (lambda d: d["traffic"]["vehicles"][1].update(entry_time=0.1), "list the vehicles in order of entry"),
    (lambda d: d["traffic"]["vehicles"][1].pop("speed"), "traffic.vehicles[1].speed"),
    (lambda d: d["traffic"]["vehicles"][1].update(gap=-1.0, entry_time=None) or
     d["traffic"]["vehicles"][1].pop("entry_time"), "traffic.vehicles[1].gap"),
    (lambda d: d["traffic"].update(colour="red"), "unknown key(s) in [traffic]: colour"),
    (lambda d: d.update(vehicle={"speed": 1.0}), "[traffic] replaces [vehicle]"),
    (lambda d: d["traffic"].update(population={}), "either [[traffic.vehicles]] or [traffic.population]"),
])
def test_traffic_tables_are_validated_with_one_line_errors(change, message):
    data = traffic_dict([veh("two_axle", 20.0, entry_time=0.5), veh("two_axle", 20.0, entry_time=5.0)])
    change(data)
    with pytest.raises(ValueError) as err:
        problem_from_dict(data, source=SOURCE)
    assert message in str(err.value) and "\n" not in str(err.value)


def test_bwim_simulate_writes_a_traffic_record(tmp_path):
    problem = tmp_path / "t.toml"
    problem.write_text(f"""[bridge]
span = 30.0
flexural_rigidity = 1.274916e11
mass_per_length = 12000.0
elements = 10
[traffic]
duration = 8.0
[[traffic.vehicles]]
file = "{ROOT / 'problems/vehicles/two_axle.toml'}"
speed = 20.0
entry_time = 1.0
[[traffic.vehicles]]
file = "{ROOT / 'problems/vehicles/two_axle.toml'}"
speed = 20.0
headway = 4.0
[sensors]
positions = [15.0]
[measurement]
sampling_rate = 200.0
noise_level = 0.02
""")
    out = tmp_path / "out"
    res = subprocess.run([sys.executable, "-m", "bwim", "simulate", str(problem), "--out", str(out)],
                         capture_output=True, text=True, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    assert sorted(p.name for p in out.iterdir()) == ["measurements.csv", "summary.json", "truth.csv",
                                                     "vehicles.csv"]
    assert "2 vehicles in 2 events" in res.stdout
    assert len(read_vehicles(out / "vehicles.csv")) == 2
    assert len((out / "measurements.csv").read_text().splitlines()) == 1 + 1601


def test_identify_refuses_a_traffic_problem(mixed):
    import bwim

    record = simulate_traffic(replace(mixed, traffic_record=replace(mixed.traffic_record, duration=5.0),
                                      passages=mixed.passages[:1]))
    with pytest.raises(ValueError, match=r"identify: a \[traffic\] problem"):
        bwim.identify(replace(mixed, traffic_record=replace(mixed.traffic_record, duration=5.0),
                              passages=mixed.passages[:1]), record)


@pytest.mark.parametrize("entry, windows", [(2.215, [(100, 443), (443, 802)]),    # touching
                                            (2.22, [(100, 443), (444, 803)]),     # next sample
                                            (2.21, [(100, 801)])])                # overlapping
def test_events_that_touch_or_follow_at_once_carry_the_bridge_exactly(entry, windows):
    p = traffic([veh("two_axle", 20.0, entry_time=0.5), veh("three_axle_rigid", 20.0, entry_time=entry)],
                duration=6.0)
    assert [(e.start_sample, e.end_sample) for e in traffic_events(p)] == windows
    t, m = one_crossing(p, p.passages)
    assert np.max(np.abs(at_samples(simulate_traffic(p), t) - m)) < 1e-10 * np.max(np.abs(m))
