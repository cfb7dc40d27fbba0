"""The result model: typed, frozen parts; plain values only; summary.json's keys; a short repr."""
from __future__ import annotations

import dataclasses
from functools import lru_cache
import json

import numpy as np
import pytest

import bwim
from bwim.estimate import SUMMARY_KEYS, HorizonReport, LambdaSelection, SolverReport, USCReport
from bwim.model.bridge import BridgeParameters
from bwim.model.statespace import model_for_problem, record_stages
from bwim.record import Record

from factories import geometry_problem

SMALL = BridgeParameters(span=20.0, flexural_rigidity=1.274916e11, mass_per_length=12000.0,
                         damping_ratio=0.02, elements=8)
SENSORS = [5.0, 10.0, 14.0]
GRID = [1e-5, 1e-4, 1e-3, 1e-2, 1e-1]

# summary.json's keys before the typed results (the method-specific part), which must all remain
TODAY = {
    "static": {"objective", "build_time_s", "solver_cached", "active_bounds", "influence_lines",
               "weight_correlation"},
    "dp-usc": {"modes", "coordinates", "n_states", "moment_scale_m", "load_position", "static_correction",
               "model_build_time_s", "lambda_selection", "lambda_grid", "gcv", "residual_norms_Nm",
               "solution_norms_N", "influence_traces", "lambda_selection_time_s", "usc_iterations",
               "usc_delta", "usc_converged", "usc_tolerance", "usc_acceleration", "lambda", "rho_m2",
               "solve_time_s", "samples_on_span"},
    "mhe": {"modes", "coordinates", "n_states", "moment_scale_m", "load_position", "static_correction",
            "model_build_time_s", "lambda_selection", "lambda_grid", "gcv", "residual_norms_Nm",
            "solution_norms_N", "influence_traces", "lambda_selection_time_s", "lambda", "rho_m2",
            "mhe_regularization", "window", "window_s", "step", "windows", "formulation", "arrival_cost",
            "load_bounds_N", "rate_penalty", "window_statuses", "window_status_counts",
            "window_solve_time_median_s", "window_solve_time_max_s", "window_time_median_s",
            "processing_time_s", "record_duration_s", "real_time_factor", "build_time_s", "build_cached",
            "static_component_N", "weights_from", "emitted_load_means_N", "window_solve_times_s",
            "samples_on_span", "load_scale_N", "window_iterations", "iterations_counted"},
}
CORE = {"method", "solver", "solver_status", "iterations", "time_s", "axle_weights_N", "gross_weight_N"}


@lru_cache(maxsize=None)
def estimates():
    """Each method on one small record (two axles, 8-element bridge, 100 Hz), lambda by GCV."""
    h, n = 0.01, 155                  # the whole crossing (1.53 s), as bwim.identify requires
    prob = geometry_problem(SMALL, SENSORS, [3.0], 15.0, sampling_rate=1 / h)
    t = np.arange(n) * h
    st = record_stages(prob, Record(t=t, measured_moments=np.zeros((n, 3)), sensor_positions=np.array(SENSORS)),
                       model_for_problem(prob, h))
    z, _ = st.simulate(1e5 * np.column_stack([1 + 0.1 * np.sin(15 * t), 1.4 - 0.1 * np.sin(19 * t)]))
    rec = Record(t=t, measured_moments=z, sensor_positions=np.array(SENSORS))
    return {"static": bwim.identify(prob, rec, method="static"),
            "dp-usc": bwim.identify(prob, rec, method="dp-usc", regularization="gcv", lambda_grid=GRID),
            "mhe": bwim.identify(prob, rec, method="mhe", regularization="gcv", lambda_grid=GRID, window=30)}


PLAIN = (type(None), bool, int, float, str, np.generic)


def walk(value, where="estimate"):
    """Every leaf of ``value`` is a plain value or a numeric array; every dataclass is frozen."""
    if isinstance(value, PLAIN):
        return
    if isinstance(value, np.ndarray):
        assert value.dtype.kind in "biuf", f"{where}: array of {value.dtype}"
        return
    if dataclasses.is_dataclass(value):
        assert type(value).__dataclass_params__.frozen, f"{where}: {type(value).__name__} is not frozen"
        for f in dataclasses.fields(value):
            walk(getattr(value, f.name), f"{where}.{f.name}")
        return
    if isinstance(value, (tuple, list)):
        for i, v in enumerate(value):
            walk(v, f"{where}[{i}]")
        return
    if isinstance(value, dict):
        for k, v in value.items():
            assert isinstance(k, str), f"{where}: key {k!r}"
            walk(v, f"{where}[{k!r}]")
        return
    raise AssertionError(f"{where} holds a {type(value).__module__}.{type(value).__name__}, not a plain value")


@pytest.mark.parametrize("method", sorted(TODAY))
def test_an_estimate_holds_plain_values_in_frozen_parts_only(method):
    walk(estimates()[method])


@pytest.mark.parametrize("method", sorted(TODAY))
def test_to_dict_is_json_with_todays_summary_keys(method):
    est = estimates()[method]
    d = est.to_dict()
    json.dumps(d, allow_nan=False)
    assert tuple(d)[:len(SUMMARY_KEYS)] == SUMMARY_KEYS
    assert set(d) >= CORE | TODAY[method]
    assert set(d) - CORE - TODAY[method] == {"solver_success", "warnings"}   # the keys added
    assert d["solver_success"] is True and d["gross_weight_N"] == pytest.approx(est.gross_weight)


def test_the_typed_parts_are_those_of_each_method():
    est = estimates()
    static, usc, mhe = est["static"], est["dp-usc"], est["mhe"]
    assert isinstance(static.solver_report, SolverReport) and static.solver_report.success
    assert static.solver_status == "Solve_Succeeded"                   # Ipopt's own word
    assert static.lambda_selection is None and static.usc is None and static.horizon is None
    assert isinstance(usc.lambda_selection, LambdaSelection) and isinstance(usc.usc, USCReport)
    assert usc.lambda_selection.rule == "gcv" and usc.lambda_selection.grid == tuple(GRID)
    assert usc.lambda_selection.chosen == GRID[int(np.argmin(usc.lambda_selection.gcv))]
    assert usc.usc.converged and usc.solver_status == "converged" and usc.solver_report.success
    assert isinstance(mhe.horizon, HorizonReport) and mhe.usc is None
    assert mhe.horizon.window == 30 and mhe.horizon.step == 6 and mhe.horizon.count == len(mhe.horizon.statuses)
    assert set(mhe.horizon.statuses) == {"solved"} and mhe.horizon.status_counts == {"solved": mhe.horizon.count}
    assert mhe.lambda_selection.rule == "gcv" and mhe.info["lambda_selection"] == "gcv (DP's, on the whole record)"
    assert mhe.info["lambda"] == mhe.lambda_selection.chosen == usc.lambda_selection.chosen


def test_the_repr_is_short_and_says_method_weights_gross_and_status():
    for method, est in estimates().items():
        text = repr(est)
        assert len(text) < 200, text
        weights = ", ".join(f"{w / 1e3:.2f}" for w in est.axle_weights)
        assert text == (f"Estimate({method}: axle weights [{weights}] kN, gross {est.gross_weight / 1e3:.2f} kN, "
                        f"{est.solver} {est.solver_status})")
