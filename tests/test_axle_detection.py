"""Axles and speed from the signals (bwim.axle_detection) on bwim's own simulated records.

Truth: the simulator's vehicles (vehicles.csv: entry time, speed, spacings), not the detector.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bwim.axle_detection import AxleDetectionSettings, detect_axles, detect_record
from bwim.events import find_events
from bwim.problem import problem_from_dict
from bwim.record import Record
from bwim.traffic import simulate_traffic, traffic_vehicles

ROOT = Path(__file__).resolve().parent.parent
SOURCE = ROOT / "problems" / "axle_detection_test.toml"   # not a file: paths from problems/
SPAN = 30.0


def problem(vehicles, road="smooth", detectors=True, duration=None, noise=0.02):
    positions = [7.5, 15.0, 22.5] + ([1.0, 29.0] if detectors else [])
    return problem_from_dict({
        "bridge": {"span": SPAN, "flexural_rigidity": 1.274916e11, "mass_per_length": 12000.0,
                   "damping_ratio": 0.02, "elements": 10},
        "traffic": {"duration": duration or 7.0, "approach": 0.5, "vehicles": vehicles},
        "road": {"profile": road, "seed": 4},
        "sensors": {"positions": positions, "axle_detectors": [1.0, 29.0] if detectors else []},
        "measurement": {"sampling_rate": 200.0, "noise_level": noise, "noise_seed": 2}}, source=SOURCE)


def detected(p):
    rec = simulate_traffic(p)
    found = find_events(rec)
    return [v for _, a in detect_record(rec, found, SPAN, p.sensor_positions, p.axle_detectors)
            for v in a.vehicles]


def veh(name, speed, **timing):
    return {"file": f"vehicles/{name}.toml", "speed": speed, **(timing or {"entry_time": 2.0})}


@pytest.mark.parametrize("name,speed,road", [("two_axle", 20.0, "smooth"),
                                             ("three_axle_rigid", 20.0, "ISO-A"),
                                             ("three_s_two", 20.0, "smooth")])
def test_with_axle_detectors_the_geometry_is_found(name, speed, road):
    p = problem([veh(name, speed)], road=road)
    truth = traffic_vehicles(p)[0]
    found = detected(p)
    assert len(found) == 1
    v = found[0]
    assert v.axles == truth.axles
    assert abs(v.speed_m_s / speed - 1) < 0.02
    assert abs(v.entry_time_s - truth.entry_time) < 0.02
    err = np.abs(np.array(v.spacings_m) - np.array(truth.spacings))
    assert np.all(err < 0.3), err
    assert np.all(err[np.array(truth.spacings) >= 2.5] < 0.2)
    assert np.shape(v.passage_times_s) == (truth.axles, 5)


def test_the_quarter_points_alone_find_a_two_axle_truck_at_10_m_s():
    p = problem([veh("two_axle", 10.0)], detectors=False, duration=9.0)
    truth = traffic_vehicles(p)[0]
    (v,) = detected(p)
    assert v.axles == 2
    assert abs(v.speed_m_s / 10.0 - 1) < 0.01
    assert abs(v.spacings_m[0] - truth.spacings[0]) < 0.1


def test_two_vehicles_on_the_bridge_at_once_are_separated():
    p = problem([veh("two_axle", 20.0), veh("three_axle_rigid", 20.0, gap=1.0)], duration=9.0)
    truth = traffic_vehicles(p)
    found = detected(p)
    assert [v.axles for v in found] == [t.axles for t in truth]
    for v, t in zip(found, truth):
        assert abs(v.entry_time_s - t.entry_time) < 0.03
        assert abs(v.speed_m_s / 20.0 - 1) < 0.02


def test_a_noise_only_event_gives_no_vehicle():
    rng = np.random.default_rng(3)
    t = np.arange(0, 4.0, 1 / 200.0)
    rec = Record(t=t, measured_moments=1e3 * rng.standard_normal((t.size, 3)),
                 sensor_positions=np.array([7.5, 15.0, 22.5]))
    assert len(detect_axles(rec, SPAN)) == 0


def test_detectors_must_be_sensors():
    with pytest.raises(ValueError, match="axle_detectors"):
        detect_axles((np.arange(100) / 200.0, np.zeros((100, 3))), SPAN, axle_detectors=[1.0],
                     sensor_positions=[7.5, 15.0, 22.5])


@pytest.mark.parametrize("value,match", [([1.5], "1.5 m is not one of sensors.positions"),
                                         (1.0, "must be a list"),
                                         (["a"], "is not a finite number"),
                                         ([1.0, 1.0], "given twice")])
def test_the_axle_detectors_key_is_validated(value, match):
    d = {"bridge": {"span": SPAN, "flexural_rigidity": 1e11, "mass_per_length": 1e4},
         "vehicle": {"speed": 20.0, "axle_spacings": [4.0]},
         "sensors": {"positions": [1.0, 15.0], "axle_detectors": value}}
    with pytest.raises(ValueError, match=match) as e:
        problem_from_dict(d)
    assert "\n" not in str(e.value)


def test_the_axle_detectors_key_is_read():
    d = {"bridge": {"span": SPAN, "flexural_rigidity": 1e11, "mass_per_length": 1e4},
         "vehicle": {"speed": 20.0, "axle_spacings": [4.0]},
         "sensors": {"positions": [1.0, 15.0, 29.0], "axle_detectors": [29, 1.0]}}
    assert problem_from_dict(d).axle_detectors == (29.0, 1.0)


def test_settings_are_validated():
    with pytest.raises(ValueError, match="max_speed"):
        AxleDetectionSettings(min_speed=30.0, max_speed=20.0)


@pytest.fixture(scope="module")
def slow_3s2():
    p = problem([veh("three_s_two", 10.0)], duration=8.5)
    return p, simulate_traffic(p)


def test_a_3s2_at_10_m_s_on_a_smooth_road_is_found(slow_3s2):
    # its 4.3 s crossing fills the middle half of the 8.5 s record: the events' baseline once
    # took a drift of -2.8e5 N m/s from pairs half a record apart, none of them quiet
    p, rec = slow_3s2
    truth = traffic_vehicles(p)[0]
    (v,) = [v for _, a in detect_record(rec, find_events(rec), SPAN, p.sensor_positions,
                                        p.axle_detectors) for v in a.vehicles]
    assert v.axles == 5
    assert abs(v.speed_m_s / 10.0 - 1) < 0.01
    assert abs(v.entry_time_s - truth.entry_time) < 0.01
    assert np.all(np.abs(np.array(v.spacings_m) - truth.spacings) < 0.1)


def test_a_short_record_with_one_vehicle_in_its_middle_has_the_baseline_of_its_quiet_ends(slow_3s2):
    # truth: the simulated record has no offset or drift, so the baseline is the added line
    p, rec = slow_3s2
    drift = 2e4 + 3e3 * rec.t[:, None]                              # N m, N m/s
    moved = Record(t=rec.t, measured_moments=rec.measured_moments + drift,
                   sensor_positions=rec.sensor_positions)
    found = find_events(moved)
    sigma = np.array(found.noise_sigma)
    assert np.all(np.abs(found.baseline(rec.t) - drift) < 3 * sigma)
    (ev,) = found.events
    assert ev.start <= 2.0 and ev.end >= 2.0 + (SPAN + 13.4) / 10.0


def test_impulses_are_kept_off_the_event_ends():
    # an impulse just before the event reaches only its first samples with a tiny moment: it
    # took 3e17 N on this record and the threshold then left no axle
    p = problem([veh("two_axle", 10.0)], duration=8.5)
    (v,) = detected(p)
    assert v.axles == 2
    assert max(v.axle_loads_N) < 2e5


@pytest.mark.parametrize("name,off", [("two_axle", 0), ("three_axle_rigid", 1)])
def test_at_30_m_s_on_iso_a_with_detectors_light_clusters_are_no_axles(name, off):
    # dynamic loads and vibration leave light clusters (they gave 4/2 and 6/3): merged or dropped
    p = problem([veh(name, 30.0)], road="ISO-A", duration=5.5)
    truth = traffic_vehicles(p)[0]
    (v,) = detected(p)
    assert abs(v.axles - truth.axles) <= off
    assert abs(v.speed_m_s / 30.0 - 1) < 0.02
    assert abs(v.entry_time_s - truth.entry_time) < 0.02


def test_the_centroid_speed_is_exact_for_static_triangles():
    # closed form: every gauge's moment a sum of static triangles (Eq. 3.56) of two axles
    from bwim.axle_detection import _centroid_speed
    from bwim.influence import closed_form_values

    x = np.array([1.0, 7.5, 15.0, 22.5, 29.0])
    t = np.arange(0.0, 6.0, 1e-4)
    v = 17.0
    z = sum(P * closed_form_values(v * (t - T), SPAN, x) for P, T in ((9e4, 1.0), (6e4, 1.3)))
    assert abs(_centroid_speed(t, z, x, SPAN) / v - 1) < 1e-6


def test_settings_of_the_search_are_validated():
    for kw in ({"grid_step": 0.0}, {"search_step": -1.0}, {"scan_rows": 4}):
        with pytest.raises(ValueError, match="axle_detection." + next(iter(kw))):
            AxleDetectionSettings(**kw)


def test_two_vehicles_of_one_event_at_different_speeds_get_their_own():
    # a two-axle truck at 12 m/s overtaken on the bridge by a three-axle rigid at 25 m/s: one
    # event; a common speed (about 22 m/s) put 8 axles on the first
    p = problem([veh("two_axle", 12.0), veh("three_axle_rigid", 25.0, gap=0.6)], duration=8.0)
    truth = traffic_vehicles(p)
    assert len(find_events(simulate_traffic(p))) == 1
    found = detected(p)
    assert [v.axles for v in found] == [t.axles for t in truth]
    for v, t in zip(found, truth):
        assert abs(v.speed_m_s / t.speed - 1) < 0.02
        assert abs(v.entry_time_s - t.entry_time) < 0.02
