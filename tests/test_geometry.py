"""The joint geometry-and-weight NLP (bwim.estimators.geometry, issue 13 items 4-5).

Truths not computed by the NLP: a static-load record built here from the closed-form lines
(Eq. 3.56, numpy), the spread of the estimates over noise seeds, the simulator's vehicles.
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from bwim.axle_detection import AxleDetection, DetectedVehicle, detect_axles
from bwim.estimators.geometry import CODES, fit_geometry
from bwim.estimators.settings import GeometrySettings
from bwim.events import event_records, find_events
from bwim.influence import closed_form
from bwim.problem import load_problem, problem_from_dict
from bwim.record import Record
from bwim.traffic import simulate_traffic, traffic_vehicles

ROOT = Path(__file__).resolve().parent.parent
SPAN = 30.0
GAUGES = (7.5, 15.0, 22.5)
FS = 200.0


def static_record(speed, entry, spacings, weights, fs=FS, sigma=0.0, seed=0, gauges=GAUGES):
    """Moments of constant axle loads on the closed-form lines, sampled at ``fs``, white noise."""
    il = closed_form(SPAN, gauges)
    off = np.r_[0.0, np.cumsum(spacings)]
    t = np.arange(0.0, entry + (SPAN + off[-1]) / speed + 0.4, 1.0 / fs)
    x = speed * (t[:, None] - entry) - off[None, :]
    z = np.einsum("tia,i->ta", il(x), np.asarray(weights, dtype=float))
    z = z + sigma * np.random.default_rng(seed).standard_normal(z.shape)
    return Record(t=t, measured_moments=z, sensor_positions=np.array(gauges))


def detection(speed, entry, spacings, loads, sigma, gauges=GAUGES):
    """An AxleDetection holding the given starting geometry."""
    off = np.r_[0.0, np.cumsum(spacings)]
    times = tuple(float(entry + o / speed) for o in off)
    x = np.array(gauges)
    v = DetectedVehicle(entry_time_s=float(entry), speed_m_s=float(speed), axles=len(loads),
                        spacings_m=tuple(float(d) for d in spacings), axle_times_s=times,
                        passage_times_s=tuple(tuple(float(q) for q in tq + x / speed) for tq in times),
                        fit_residual=1.0, axle_loads_N=tuple(float(w) for w in loads))
    return AxleDetection((v,), tuple(gauges), (), tuple(float(s) for s in np.broadcast_to(sigma, len(gauges))))


def traffic_problem(vehicles, road="smooth", detectors=False, noise=0.02, duration=7.0):
    pos = list(GAUGES) + ([1.0, SPAN - 1.0] if detectors else [])
    return problem_from_dict({
        "bridge": {"span": SPAN, "flexural_rigidity": 1.274916e11, "mass_per_length": 12000.0,
                   "damping_ratio": 0.02, "elements": 10},
        "traffic": {"duration": duration, "approach": 0.5, "vehicles": vehicles},
        "road": {"profile": road, "seed": 4},
        "sensors": {"positions": pos, "axle_detectors": [1.0, SPAN - 1.0] if detectors else []},
        "measurement": {"sampling_rate": FS, "noise_level": noise, "noise_seed": 2}},
        source=ROOT / "problems" / "geometry_test.toml")


def fits(p, **options):
    rec = simulate_traffic(p)
    evs = find_events(rec)
    il = closed_form(SPAN, p.sensor_positions)
    out = []
    for _, er in event_records(rec, evs, sensor_positions=p.sensor_positions):
        a = detect_axles(er, SPAN, axle_detectors=p.axle_detectors, sigma=evs.noise_sigma)
        out.append((er, a, fit_geometry(er, a, il, **options)))
    return out


TRUCK = dict(speed=18.0, entry=0.6, spacings=(3.6, 1.3), weights=(60e3, 80e3, 75e3))


def test_a_noise_free_static_record_is_recovered_exactly():
    rec = static_record(**TRUCK)
    start = detection(TRUCK["speed"] * 1.02, TRUCK["entry"] + 0.01, (3.4, 1.5), (50e3, 90e3, 70e3), 1.0)
    fit = fit_geometry(rec, start, SPAN, kink_samples=0.0, count_candidates=False, starts=1, whitening="none")
    assert fit.solver.success
    (v,) = fit.vehicles
    assert v.speed_m_s == pytest.approx(TRUCK["speed"], rel=1e-6)
    assert v.entry_time_s == pytest.approx(TRUCK["entry"], abs=1e-6)
    np.testing.assert_allclose(v.spacings_m, TRUCK["spacings"], rtol=1e-6)
    np.testing.assert_allclose(v.axle_weights_N, TRUCK["weights"], rtol=1e-6)
    assert v.gross_weight_N == pytest.approx(sum(TRUCK["weights"]), rel=1e-6)


def test_gauss_newton_standard_errors_match_the_spread_over_noise_seeds():
    sigma = 2e3                                                   # ~1 % of the peak moment
    est, std = [], []
    for seed in range(24):
        rec = static_record(**TRUCK, sigma=sigma, seed=seed, fs=100.0)
        start = detection(TRUCK["speed"], TRUCK["entry"], TRUCK["spacings"], TRUCK["weights"], sigma)
        (v,) = fit_geometry(rec, start, SPAN, count_candidates=False, starts=1, whitening="none").vehicles
        est.append([v.entry_time_s, v.speed_m_s, *v.spacings_m, *v.axle_weights_N, v.gross_weight_N])
        std.append([v.std_entry_time_s, v.std_speed_m_s, *v.std_spacings_m, *v.std_axle_weights_N,
                    v.std_gross_weight_N])
    spread = np.std(est, axis=0, ddof=1)
    predicted = np.mean(std, axis=0)
    # 24 seeds: the sample std is within ~30 % of the true one (2 sigma of its chi distribution)
    np.testing.assert_allclose(spread, predicted, rtol=0.4)
    assert np.all(np.abs(np.mean(est, axis=0) - [TRUCK["entry"], TRUCK["speed"], *TRUCK["spacings"],
                                                 *TRUCK["weights"], sum(TRUCK["weights"])])
                  < 4 * predicted / np.sqrt(24) + 1e-9)


@pytest.fixture(scope="module")
def three_axle_fit():
    p = traffic_problem([{"file": "vehicles/three_axle_rigid.toml", "speed": 20.0, "entry_time": 2.0}],
                        detectors=True)
    ((er, a, fit),) = fits(p)
    return p, er, a, fit


def test_from_a_start_5_percent_and_50_ms_off_the_same_geometry(three_axle_fit):
    p, er, a, fit = three_axle_fit
    d = a.vehicles[0]
    off = replace(d, speed_m_s=d.speed_m_s * 1.05, entry_time_s=d.entry_time_s + 0.05)
    fit2 = fit_geometry(er, replace(a, vehicles=(off,)), closed_form(SPAN, p.sensor_positions))
    (v1,), (v2,) = fit.vehicles, fit2.vehicles
    assert fit.solver.success and fit2.solver.success
    assert v2.axles == v1.axles
    assert v2.speed_m_s == pytest.approx(v1.speed_m_s, rel=1e-6)
    assert v2.entry_time_s == pytest.approx(v1.entry_time_s, rel=1e-6)
    np.testing.assert_allclose(v2.spacings_m, v1.spacings_m, rtol=1e-6)
    np.testing.assert_allclose(v2.axle_weights_N, v1.axle_weights_N, rtol=1e-6)


def test_a_clean_simulated_record_is_found_and_not_flagged(three_axle_fit):
    p, er, a, fit = three_axle_fit
    truth = traffic_vehicles(p)[0]
    (v,) = fit.vehicles
    assert v.axles == truth.axles
    assert v.warnings == () and not fit.flagged
    assert abs(v.speed_m_s / truth.speed - 1) < 0.01
    assert abs(v.entry_time_s - truth.entry_time) < 0.01
    np.testing.assert_allclose(v.spacings_m, truth.spacings, atol=0.1)
    assert v.gross_weight_N == pytest.approx(truth.gross_weight, rel=0.03)
    assert set(v.criterion) >= {2, 3, 4} and min(v.criterion, key=v.criterion.get) == 3
    d = fit.to_dict()
    assert d["vehicles"][0]["axles"] == 3 and d["solver"]["success"] is True


def test_bic_chooses_the_true_count_when_the_detection_has_one_axle_too_many_or_too_few():
    w = TRUCK["weights"]
    rec = static_record(**TRUCK, sigma=1e3, seed=3, fs=100.0)
    v, T = TRUCK["speed"], TRUCK["entry"]
    too_many = detection(v, T, (3.6, 1.3, 4.0), (*w, 20e3), 1e3)        # a spurious fourth axle
    too_few = detection(v, T, (4.25,), (w[0], w[1] + w[2]), 1e3)         # the tandem merged
    for start in (too_many, too_few):
        (fv,) = fit_geometry(rec, start, SPAN).vehicles
        assert fv.axles == 3, fv.criterion
        np.testing.assert_allclose(fv.spacings_m, TRUCK["spacings"], atol=0.02)
        assert fv.warnings == ()


def test_two_trucks_on_the_bridge_at_once_are_both_found_and_weighed():
    from bwim import api

    p = load_problem(ROOT / "problems" / "event_two_trucks.toml")
    rec = api.simulate(p)
    il = closed_form(p.bridge.span, p.sensor_positions)
    a = detect_axles(rec, p.bridge.span)
    fit = fit_geometry(rec, a, il, max_samples=400, starts=1)       # decimated 500 -> ~125 Hz
    assert len(fit.vehicles) == 2, [v.axles for v in a.vehicles]
    truth = [np.sum(rec.static_axle_loads[:5]), np.sum(rec.static_axle_loads[5:])]
    for fv, g, tp in zip(fit.vehicles, truth, p.passages):
        assert fv.gross_weight_N == pytest.approx(g, rel=0.03)
        assert fv.speed_m_s == pytest.approx(tp.speed, rel=0.02)
        assert fv.entry_time_s == pytest.approx(tp.entry_time, abs=0.05)
    assert fit.vehicles[1].axles == 2 and fit.vehicles[1].spacings_m[0] == pytest.approx(4.26, abs=0.1)


def test_a_bad_fit_is_flagged():
    rec = static_record(**TRUCK, sigma=1e3, seed=1)
    z = rec.measured_moments.copy()
    z[:, 1] *= -1.0                                       # a gauge wired the wrong way round
    bad = replace(rec, measured_moments=z)
    start = detection(TRUCK["speed"], TRUCK["entry"], TRUCK["spacings"], TRUCK["weights"], 1e3)
    fit = fit_geometry(bad, start, SPAN)
    codes = {w.code for v in fit.vehicles for w in v.warnings}
    assert "fit_residual" in codes
    assert codes <= set(CODES)
    # an axle the record does not have, the count held: its load goes to zero and is flagged
    ahead = detection(TRUCK["speed"], TRUCK["entry"] - 0.4, (7.2, *TRUCK["spacings"]), (30e3, *TRUCK["weights"]), 1e3)
    fit = fit_geometry(rec, ahead, SPAN, count_candidates=False, starts=1)
    (fv,) = fit.vehicles
    assert any(w.code in ("weight_not_positive", "spacing_at_bound") for w in fv.warnings), fv


def test_an_event_without_vehicles_says_so():
    rec = static_record(**TRUCK)
    empty = AxleDetection((), GAUGES, (), (1.0, 1.0, 1.0))
    fit = fit_geometry(rec, empty, SPAN)
    assert fit.vehicles == () and [w.code for w in fit.warnings] == ["no_vehicle_found"]


@pytest.mark.parametrize("field,value", [("min_spacing", -1.0), ("weighting", "bogus"), ("starts", 0),
                                         ("max_spacing", 0.5), ("kink_samples", -0.1)])
def test_geometry_settings_refuse_bad_values_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        GeometrySettings(**{field: value})


def test_explain_prints_the_geometry_nlp_with_its_sizes():
    from bwim.explanation import explain, format_text
    from bwim.model.bridge import BridgeParameters
    from tests.factories import geometry_problem

    bridge = BridgeParameters(span=SPAN, flexural_rigidity=1.274916e11, mass_per_length=12000.0,
                              damping_ratio=0.02, elements=10)
    problem = geometry_problem(bridge, GAUGES, TRUCK["spacings"], TRUCK["speed"], sampling_rate=FS)
    rec = static_record(**TRUCK, sigma=1e3)
    ex = explain(problem, rec, "geometry", "a static record")
    assert ex.method == "geometry"
    # one 3-axle vehicle: T, v, 2 spacings, 3 weights; 2 AR coefficients a gauge
    assert ex.sizes() == {"vehicles": 7, "AR(2)": 6}
    text = format_text(ex)
    assert "Hessian of the Lagrangian: 13 x 13" in text and "BIC" in text


def test_the_objective_is_the_weighted_residual_sum_of_squares_at_the_converged_point():
    sigma = 2e3
    rec = static_record(**TRUCK, sigma=sigma, seed=3)
    start = detection(TRUCK["speed"] * 1.02, TRUCK["entry"] + 0.01, (3.4, 1.5), (50e3, 90e3, 70e3), sigma)
    fit = fit_geometry(rec, start, closed_form(SPAN, GAUGES), whitening="none", count_candidates=False,
                       starts=1, kink_samples=0)
    assert rec.t.size <= GeometrySettings().max_samples            # no decimation: every sample counts
    r = (np.asarray(rec.measured_moments) - fit.fitted_moments)[2:] / sigma   # E's sum starts at the third
    assert fit.objective == pytest.approx(float(np.sum(r ** 2)), rel=1e-8)
    assert fit.to_dict()["objective"] == fit.objective
