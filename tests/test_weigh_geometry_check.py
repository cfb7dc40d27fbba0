"""The default weighing path's check of the detection's geometry (bwim.weighing.check_geometry).

Truth: a synthetic event built from the same influence lines (Eq. 3.57, the weighing problem's
FE lines), static axle loads plus white noise, weighed from a detection that is wrong in a known
way: an extra light axle, a speed 8 % low; and one that is right: a real light axle.
"""
from __future__ import annotations

import numpy as np
import pytest

from bwim.axle_detection import AxleDetection, DetectedVehicle
from bwim.influence import resolve
from bwim.problem import problem_from_dict
from bwim.record import Record
from bwim.trust import WEIGH_CODES, geometry_offset
from bwim.weighing import _geometry_step

SENSORS = (1.0, 7.5, 15.0, 22.5, 29.0)
PROBLEM = problem_from_dict({
    "bridge": {"span": 30.0, "flexural_rigidity": 1.274916e11, "mass_per_length": 12000.0,
               "damping_ratio": 0.02, "elements": 10},
    "sensors": {"positions": list(SENSORS), "axle_detectors": [1.0, 29.0]},
    "measurement": {"sampling_rate": 200.0}})
FS, T0 = 200.0, 1.0


def event(speed, spacings, weights, noise=0.01, seed=1):
    """A static crossing (front axle at x = 0 at T0) with white noise of ``noise`` x the peak."""
    il = resolve(PROBLEM, None)
    off = np.concatenate([[0.0], np.cumsum(spacings)])
    t = np.arange(0.0, T0 + (30.0 + off[-1]) / speed + 1.0, 1.0 / FS)
    x = speed * (t[:, None] - T0) - off[None, :]
    z = np.einsum("tnk,n->tk", il(x.ravel()).reshape(t.size, off.size, -1), np.asarray(weights, float))
    sigma = noise * np.max(np.abs(z), axis=0)
    z = z + np.random.default_rng(seed).standard_normal(z.shape) * sigma[None, :]
    return Record(t=t, measured_moments=z, sensor_positions=SENSORS), sigma


def detected(speed, entry, spacings, loads, sigma):
    times = entry + np.concatenate([[0.0], np.cumsum(spacings)]) / speed
    x = np.asarray(SENSORS)
    dv = DetectedVehicle(entry_time_s=float(entry), speed_m_s=float(speed), axles=len(loads),
                         spacings_m=tuple(spacings), axle_times_s=tuple(times),
                         passage_times_s=tuple(tuple(q + x / speed) for q in times),
                         fit_residual=float("nan"), axle_loads_N=tuple(loads))
    return AxleDetection((dv,), SENSORS, (0, 4), tuple(sigma))


def weigh(rec, det, sigma, check=True):
    rows, _, _ = _geometry_step(rec, det, None, {"noise_sigma": sigma, "check_geometry": check}, problem=PROBLEM)
    return rows[0]


def test_a_spurious_light_axle_between_two_is_dropped_by_the_information_criterion():
    w = (60e3, 90e3)
    rec, sigma = event(20.0, (4.26,), w)
    det = detected(20.0, T0, (2.0, 2.26), (50e3, 10e3, 80e3), sigma)       # an extra middle axle
    unchecked = weigh(rec, det, sigma, check=False)
    assert unchecked["axles"] == 3                                          # the failure
    row = weigh(rec, det, sigma)
    assert row["axles"] == 2 and row["warnings"] == ()
    assert row["spacings_m"] == pytest.approx((4.26,), abs=1e-9)
    assert row["axle_weights_N"] == pytest.approx(w, rel=0.01)


def test_a_real_light_axle_the_record_supports_is_kept_unflagged():
    w = (70e3, 100e3, 15e3)                    # an empty trailer's axle: 15 % of its neighbour
    rec, sigma = event(20.0, (3.5, 6.0), w)
    row = weigh(rec, detected(20.0, T0, (3.5, 6.0), (60e3, 90e3, 20e3), sigma), sigma)
    assert row["axles"] == 3 and row["warnings"] == ()
    assert row["axle_weights_N"] == pytest.approx(w, rel=0.02)


def test_a_speed_found_8_percent_low_is_refound_and_the_vehicle_flagged():
    w, v = (60e3, 90e3), 12.0
    rec, sigma = event(v, (4.26,), w)
    slow = 0.92 * v                            # the detection's speed, its axles' time gaps right
    det = detected(slow, T0 + 0.08, (4.26 * 0.92,), (50e3, 80e3), sigma)
    unchecked = weigh(rec, det, sigma, check=False)
    assert abs(unchecked["gross_weight_N"] / sum(w) - 1) > 0.03            # the failure: light, unflagged
    row = weigh(rec, det, sigma)
    assert row["speed_m_s"] == pytest.approx(v, rel=0.01)
    assert row["entry_time_s"] == pytest.approx(T0, abs=0.01)
    assert row["gross_weight_N"] == pytest.approx(sum(w), rel=0.01)
    assert "geometry_uncertain" in row["warnings"] and "geometry_uncertain" in WEIGH_CODES


def test_geometry_offset_leaves_the_true_geometry_where_it_is():
    rec, sigma = event(20.0, (4.26,), (60e3, 90e3))
    f, dT, best, given = geometry_offset(rec.t, rec.measured_moments, sigma, resolve(PROBLEM, None),
                                         [(T0, 20.0, np.array([0.0, 4.26]))], 0)
    assert best >= 0.99 * given and abs(f - 1) <= 0.01 and abs(dT) <= 0.01   # far above the 0.88 ratio
