"""Event detection (bwim.events) on bwim's own simulated traffic records."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from bwim.events import EventSettings, find_events
from bwim.io import iter_measurements, read_measurements, write_csv
from bwim.problem import problem_from_dict
from bwim.record import Record
from bwim.traffic import simulate_traffic, traffic_events

ROOT = Path(__file__).resolve().parent.parent
SOURCE = ROOT / "problems" / "events_test.toml"     # not a file: relative paths from problems/


def veh(name, speed, **timing):
    return {"file": f"vehicles/{name}.toml", "speed": speed, **timing}


VEHICLES = [veh("two_axle", 20.0, entry_time=2.0),
            veh("three_s_two", 22.0, entry_time=14.0), veh("two_axle", 22.0, gap=0.8),
            veh("three_axle_rigid", 15.0, entry_time=30.0),
            veh("two_axle", 12.0, entry_time=45.0),
            veh("three_s_two", 27.0, entry_time=62.0)]


@pytest.fixture(scope="module")
def problem():
    return problem_from_dict({
        "bridge": {"span": 30.0, "flexural_rigidity": 1.274916e11, "mass_per_length": 12000.0,
                   "damping_ratio": 0.02, "elements": 10},
        "traffic": {"duration": 80.0, "approach": 0.5, "vehicles": VEHICLES},
        "road": {"profile": "ISO-A", "seed": 11},
        "sensors": {"positions": [7.5, 15.0, 22.5]},
        "measurement": {"sampling_rate": 200.0, "noise_level": 0.02, "noise_seed": 5}}, source=SOURCE)


@pytest.fixture(scope="module")
def record(problem):
    return simulate_traffic(problem)


@pytest.fixture(scope="module")
def found(record):
    return find_events(record)


def on_bridge(problem):
    return [(p.entry_time, p.entry_time + p.crossing_duration(problem.bridge.span)) for p in problem.passages]


def test_the_events_cover_every_vehicle_on_the_bridge(problem, found):
    for j, (enter, leave) in enumerate(on_bridge(problem)):
        covering = [e for e in found if e.start <= enter and leave <= e.end]
        assert len(covering) == 1, f"vehicle {j + 1} on the bridge {enter:.2f}..{leave:.2f} s"


def test_one_event_a_group_and_two_vehicles_at_once_are_one(problem, found):
    groups = traffic_events(problem)
    assert len(groups) == 5 and len(found) == 5
    (pair,) = [e for e in found if e.start <= 14.0 <= e.end]
    second = problem.passages[2]
    assert pair.end >= second.entry_time + second.crossing_duration(30.0)
    assert all(e.sensors == (0, 1, 2) for e in found)
    # the peaks are the vehicles' (the baseline is ~0 here), not noise
    assert all(max(e.peak) > 5e5 for e in found)
    assert [e.index for e in found] == [1, 2, 3, 4, 5]


def test_the_noise_level_is_the_records(record, found):
    expected = 0.02 * record.moments.std(axis=0)          # Ep std(Z), the simulated noise
    np.testing.assert_allclose(found.noise_sigma, expected, rtol=0.05)


def test_a_noise_only_record_has_no_event(record):
    rng = np.random.default_rng(3)
    noise = 5e3 * rng.standard_normal(record.measured_moments.shape)
    quiet = Record(t=record.t, measured_moments=noise + 2e4, sensor_positions=record.sensor_positions)
    found = find_events(quiet)
    assert len(found) == 0
    np.testing.assert_allclose(found.noise_sigma, 5e3, rtol=0.05)


def test_an_offset_and_a_linear_drift_do_not_change_the_events(record, found):
    t = record.t[:, None]
    drift = np.array([3e5, -2e5, 1e6]) + np.array([4e3, -1e4, 2.5e4]) * t    # N m, N m/s
    moved = replace(record, measured_moments=record.measured_moments + drift)
    again = find_events(moved)
    assert [(e.start_sample, e.end_sample, e.sensors) for e in again] == \
        [(e.start_sample, e.end_sample, e.sensors) for e in found]
    np.testing.assert_allclose([e.peak for e in again], [e.peak for e in found], rtol=1e-8)
    np.testing.assert_allclose(again.baseline(record.t) - found.baseline(record.t), drift, atol=1e-4)


def test_chunked_and_whole_record_detection_agree_exactly(record, found, tmp_path):
    path = tmp_path / "measurements.csv"
    write_csv(path, {"t": record.t, **{f"M_{j + 1}": record.measured_moments[:, j] for j in range(3)}})
    for rows in (777, 4000, 10 ** 6):
        assert find_events(path, chunk_rows=rows).events == found.events, rows
    for rows in (31, 997):                      # fewer rows than the smoothing's half-width too
        assert find_events(record, chunk_rows=rows).events == found.events, rows


def test_the_chunked_reader_gives_the_whole_file(record, tmp_path):
    path = tmp_path / "m.csv"
    write_csv(path, {"t": record.t[:1000], "M_1": record.measured_moments[:1000, 0],
                     "other": np.zeros(1000), "M_2": record.measured_moments[:1000, 1]})
    chunks = list(iter_measurements(path, chunk_rows=300))
    assert [c[0].size for c in chunks] == [300, 300, 300, 100]
    whole = read_measurements(path)
    np.testing.assert_array_equal(np.concatenate([c[0] for c in chunks]), whole.t)
    np.testing.assert_array_equal(np.vstack([c[1] for c in chunks]), whole.measured_moments)


def test_a_gap_or_a_change_of_step_is_refused_naming_the_time(record):
    t = record.t.copy()
    t[5000:] += 0.5                                          # a gap of 0.5 s
    with pytest.raises(ValueError, match=r"sample interval changes at t = 24\.995 s.*split the record"):
        find_events(replace(record, t=t))


def test_a_bad_file_is_refused_naming_the_line(tmp_path):
    path = tmp_path / "m.csv"
    path.write_text("t,M_1\n0,1\n0.005,2\n0.01,x\n")
    with pytest.raises(ValueError, match="measurements file .*m.csv: lines 2..4"):
        list(iter_measurements(path))
    path.write_text("t,M_1\n0,1\n0.005,2\n0.005,2\n")
    with pytest.raises(ValueError, match="column 't' must increase strictly, but line 4"):
        list(iter_measurements(path))


@pytest.mark.parametrize("kw, message", [({"on": 2.0, "off": 3.0}, "events.on"),
                                         ({"block": 0.0}, "events.block"),
                                         ({"neighbours": 1.5}, "events.neighbours")])
def test_settings_are_validated(kw, message):
    with pytest.raises(ValueError, match=message):
        EventSettings(**kw)


def test_event_records_are_the_events_samples_less_the_baseline(record, found, tmp_path):
    from bwim.events import event_records

    path = tmp_path / "m.csv"
    write_csv(path, {"t": record.t, **{f"M_{j + 1}": record.measured_moments[:, j] for j in range(3)}})
    got = list(event_records(path, found, chunk_rows=1234, sensor_positions=[7.5, 15.0, 22.5]))
    assert [e for e, _ in got] == list(found.events)
    for e, r in got:
        sl = slice(e.start_sample, e.end_sample + 1)
        np.testing.assert_array_equal(r.t, record.t[sl])
        np.testing.assert_allclose(r.measured_moments,
                                   record.measured_moments[sl] - found.baseline(record.t[sl]), rtol=0, atol=1e-6)
        assert tuple(r.sensor_positions) == (7.5, 15.0, 22.5)
