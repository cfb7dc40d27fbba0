"""Results the record contradicts are flagged, bad records refused, on the API and the CLI alike.

The faults of issue 16 on the two-axle reference problem (reduced to 10 elements at 200 Hz with
2 % noise, so every method takes about a second): each comes back flagged (or refused) by every
method, and the clean record by none.  Method II runs with a given lambda here (GCV's grid is
tested on its own), which is what keeps the file fast.
"""
from __future__ import annotations

import dataclasses
from functools import lru_cache
import json
from pathlib import Path
import re

import numpy as np
import pytest

import bwim
from bwim import cli, trust
from bwim.estimate import Estimate, LambdaSelection, SolverReport
from bwim.io import read_measurements, write_csv
from bwim.record import Record

ROOT = Path(__file__).resolve().parent.parent
METHODS = ("static", "dp", "dp-usc", "mhe")
OPTIONS = {"static": {}, "dp": {"regularization": 0.01}, "dp-usc": {"regularization": 0.01},
           "mhe": {"regularization": 0.01}}


def small_reference_toml(rate=200.0, noise=0.02) -> str:
    text = (ROOT / "problems" / "reference.toml").read_text()
    text = re.sub(r"(?m)^elements = \d+", "elements = 10", text)
    text = re.sub(r"(?m)^sampling_rate = [\d.]+", f"sampling_rate = {rate}", text)
    return re.sub(r"(?m)^noise_level = [\d.]+", f"noise_level = {noise}", text)


@lru_cache(maxsize=None)
def problem(rate=200.0):
    p = bwim.load_problem(ROOT / "problems" / "reference.toml")
    return dataclasses.replace(p, bridge=dataclasses.replace(p.bridge, elements=10),
                               measurement=dataclasses.replace(p.measurement, sampling_rate=rate,
                                                               noise_level=0.02))


@lru_cache(maxsize=None)
def record(rate=200.0):
    return bwim.simulate(problem(rate))


def variant(moments=None, t=None):
    rec = record()
    return Record(t=rec.t if t is None else t, measured_moments=rec.measured_moments if moments is None else moments,
                  sensor_positions=rec.sensor_positions)


def identify(rec, method, prob=None, **options):
    return bwim.identify(problem() if prob is None else prob, rec, method=method, **{**OPTIONS[method], **options})


def codes(estimate):
    return {w.code for w in estimate.warnings}


# ------------------------------------------------------------------ clean: no false alarm
@pytest.mark.parametrize("method", METHODS)
def test_clean_record_is_not_flagged(method):
    est = identify(record(), method)
    assert est.warnings == ()
    assert est.to_dict()["warnings"] == []
    assert "flagged" not in repr(est)


# ------------------------------------------------------------------ the faults, every method
def test_sign_flipped_record_is_flagged_by_every_method():
    rec = variant(-record().measured_moments)
    for method in METHODS:
        est = identify(rec, method)
        assert "weight_not_positive" in codes(est), method
        assert "wrong sign" in str(est.warnings), method
    assert {"weight_at_bound", "fit_residual"} <= codes(identify(rec, "static"))   # 0 kN at the bound


def test_record_shifted_by_half_a_second_is_refused_by_every_method():
    rec = variant(t=record().t + 0.5)
    for method in METHODS:
        with pytest.raises(ValueError, match=r"record covers t = 0.5\.\..*starts after the front axle"):
            identify(rec, method)


def test_signal_delayed_by_half_a_second_is_flagged_by_every_method():
    z = record().measured_moments
    delayed = np.vstack([np.zeros((100, z.shape[1])), z[:-100]])      # 0.5 s at 200 Hz, same times
    for method in METHODS:
        est = identify(variant(delayed), method)
        assert {"weight_not_positive", "fit_residual"} <= codes(est), method


@pytest.mark.parametrize("samples", [-20, -10, 10, 20])
def test_signal_delayed_by_a_tenth_of_a_second_is_flagged_with_the_delay_by_every_method(samples):
    z = record().measured_moments
    pad = np.zeros((abs(samples), z.shape[1]))
    moved = np.vstack([pad, z[:-samples]]) if samples > 0 else np.vstack([z[-samples:], pad])
    for method in METHODS:
        est = identify(variant(moved), method)
        assert "entry_time_mismatch" in codes(est), (method, [str(w) for w in est.warnings])
    offset, best, given = trust.arrival_offset(problem(), variant(moved))
    assert abs(offset - samples / 200.0) <= 2 / 200.0          # found within 2 samples (10 ms)
    assert best < trust.ENTRY_TIME_RESIDUAL_RATIO * given
    when = "later" if samples > 0 else "earlier"
    assert f"ms {when} than the problem's entry_time" in str(est.warnings)


def test_arrival_offset_of_the_clean_record_is_within_two_samples():
    offset, best, given = trust.arrival_offset(problem(), record())
    assert abs(offset) <= 2 / 200.0
    assert best <= given and best > 0.95 * given


def test_all_zero_record_is_flagged_by_every_method():
    rec = variant(np.zeros_like(record().measured_moments))
    for method in METHODS:
        est = identify(rec, method)
        assert "no_signal" in codes(est), method
        assert "zero throughout" in str(est.warnings), method


def test_noise_only_record_is_flagged_by_every_method():
    rng = np.random.default_rng(1)
    rec = variant(rng.normal(0.0, 1e4, record().measured_moments.shape))
    for method in METHODS:
        est = identify(rec, method)
        assert {"no_signal", "fit_residual"} <= codes(est), method
        assert "indistinguishable from noise" in str(est.warnings), method


def test_five_axle_record_on_the_two_axle_problem_is_flagged_by_every_method():
    five = read_measurements(ROOT / "problems" / "data" / "five_axle_record.csv")
    rec = variant(five.measured_moments[::2], five.t[::2])           # 400 Hz -> 200 Hz, uniform
    for method in METHODS:
        est = identify(rec, method)
        assert {"weight_not_positive", "weight_implausible", "fit_residual"} <= codes(est), method


def test_moments_in_kn_m_give_implausible_weights_that_name_the_unit():
    rec = variant(record().measured_moments / 1e3)
    for method in ("static", "dp-usc"):
        est = identify(rec, method)
        assert codes(est) == {"weight_implausible"}
        assert "kN m" in est.warnings[0].message and "below 1 kN" in est.warnings[0].message


def test_lambda_1e300_is_flagged_for_dp_and_refused_by_the_mhe():
    for method in ("dp", "dp-usc"):
        est = identify(record(), method, regularization=1e300)
        assert {"weight_implausible", "fit_residual"} <= codes(est), method
    with pytest.raises(ValueError, match=r"regularization \(lambda\) = 1e\+300 is above 1e\+15"):
        identify(record(), "mhe", regularization=1e300)


def test_record_of_seven_samples_at_3_hz_is_flagged_as_too_sparse_by_every_method():
    prob = problem(3.0)
    rec = record(3.0)
    assert rec.n_samples == 7
    for method in METHODS:
        est = identify(rec, method, prob=prob)
        assert "sparse_record" in codes(est), method
        assert "fewer than 10" in str(est.warnings)
    est = identify(rec, "dp-usc", prob=prob)
    assert "first natural frequency" in str(est.warnings)                # Method II: f_1 unresolved


# ------------------------------------------------------------------ refused before any solve
@pytest.fixture
def no_solve(monkeypatch):
    """Fail the test if an estimator is reached."""
    from bwim.estimators import dp, mhe, static

    def boom(*a, **k):
        raise AssertionError("an estimator ran on a record that should have been refused")

    for mod, name in ((static, "identify_static"), (dp, "identify_dp"), (mhe, "identify_mhe")):
        monkeypatch.setattr(mod, name, boom)


def test_moments_near_1e300_are_refused_before_any_solve(no_solve):
    # every GCV value would be infinite and lambda silently the grid's first point: refused
    rec = variant(record().measured_moments * 1e295)
    for method in METHODS:
        with pytest.raises(ValueError, match=r"beyond 1e\+100 N m.*overflow"):
            identify(rec, method)


def test_api_refuses_a_record_cut_short_as_the_cli_does(no_solve):
    rec = record()
    cut = variant(rec.measured_moments[rec.t <= 0.245], rec.t[rec.t <= 0.245])
    for method in ("static", "dp-usc"):
        with pytest.raises(ValueError, match=r"record covers t = 0\.\.0\.245 s but the crossing lasts"):
            identify(cut, method)


@pytest.mark.parametrize("method", METHODS)
def test_api_refuses_non_finite_moments_and_a_wrong_sensor_count(no_solve, method):
    z = record().measured_moments.copy()
    z[40, 1] = np.nan
    with pytest.raises(ValueError, match=r"record: M_2 at t = 0\.2 s is nan"):
        identify(variant(z), method)
    with pytest.raises(ValueError, match=r"2 moment column\(s\).*problem has 3 sensor"):
        identify(variant(record().measured_moments[:, :2]), method)


def test_api_refuses_a_non_uniform_record_for_method_two_only(no_solve, monkeypatch):
    t = record().t.copy()
    t[100:] += 0.002
    with pytest.raises(ValueError, match="Method II needs a uniformly sampled record"):
        identify(variant(t=t), "dp-usc")
    from bwim.record_checks import check_record

    check_record(problem(), variant(t=t), "static")                  # Method I takes any sampling


def test_the_cli_checks_the_record_once_with_the_apis_function(tmp_path, monkeypatch):
    import bwim.api
    import bwim.io

    calls = []
    real = bwim.api.check_record

    def counting(*a, **k):
        calls.append(a)
        return real(*a, **k)

    monkeypatch.setattr(bwim.api, "check_record", counting)
    monkeypatch.setattr(bwim.io, "check_record", counting)
    prob, meas = write_small_case(tmp_path)
    assert cli.main(["identify", str(prob), "--measurements", str(meas), "--out", str(tmp_path / "o")]) == 0
    assert len(calls) == 1


# ------------------------------------------------------------------ the flags' own logic
def fake_estimate(weights, method="dp-usc", selection=None, details=None):
    return Estimate(method=method, axle_weights=np.asarray(weights, dtype=float),
                    solver_report=SolverReport("fake", "fake", True, 1, 0.0), time_s=0.0,
                    lambda_selection=selection, details=details or {})


def selection(chosen, gcv=None):
    grid = (1e-4, 1e-3, 1e-2, 1e-1, 1.0)
    return LambdaSelection(rule="gcv", chosen=chosen, grid=grid, gcv=gcv or (5.0, 4.0, 3.0, 2.0, 1.0),
                           residual_norms=(1.0,) * 5, solution_norms=(1.0,) * 5, traces=(1.0,) * 5)


def test_lambda_at_either_end_of_its_grid_is_flagged_on_a_noisy_record():
    rec = record()
    for chosen, end in ((1.0, "upper"), (1e-4, "lower")):
        found = trust.result_warnings(problem(), rec, fake_estimate([1.1e5, 0.9e5], selection=selection(chosen)))
        assert [w.code for w in found] == ["lambda_at_grid_end"]
        assert f"the {end} end of its grid 0.0001..1" in found[0].message
    inside = trust.result_warnings(problem(), rec, fake_estimate([1.1e5, 0.9e5], selection=selection(1e-2)))
    assert inside == ()


def test_the_grids_lower_end_on_a_noise_free_record_is_not_flagged():
    # problems/reference.toml (noise free): GCV rightly picks the least regularisation
    rec = record()
    clean = variant(rec.moments)
    assert np.all(trust.signal_to_noise(clean.measured_moments) > trust.NOISE_FREE_SIGNAL_TO_NOISE)
    assert trust.result_warnings(problem(), clean, fake_estimate([1.1e5, 0.9e5], selection=selection(1e-4))) == ()


def test_a_criterion_that_is_not_finite_is_flagged():
    sel = selection(1e-2, gcv=(np.inf, np.inf, 3.0, np.nan, 1.0))
    found = trust.result_warnings(problem(), record(), fake_estimate([1.1e5, 0.9e5], selection=sel))
    assert [w.code for w in found] == ["criterion_not_finite"]
    assert "not finite at 3 of 5 lambdas" in found[0].message


def test_a_weight_at_the_mhes_load_bound_is_flagged():
    est = fake_estimate([0.0, 0.9e5], method="mhe", details={"load_bounds_N": [0.0, None]})
    found = trust.result_warnings(problem(), record(), est)
    assert "weight_at_bound" in [w.code for w in found]
    assert "axle 1 0.00 kN at its lower bound" in str(found[0])
    capped = fake_estimate([1.0, 1.0], method="mhe", details={"load_bounds_N": [None, 1.0]})
    assert "at its upper bound" in str(trust.result_warnings(problem(), record(), capped))


def test_the_mhes_bounded_weights_on_a_sign_flipped_record_are_flagged_at_the_bound():
    flipped = variant(-record().measured_moments)
    est = identify(flipped, "mhe", nonnegative=True)
    assert np.all(est.axle_weights >= 0)
    assert "weight_at_bound" in codes(est) and "at its lower bound" in str(est.warnings)
    capped = identify(record(), "mhe", load_cap=1.0)
    assert "weight_at_bound" in codes(capped) and "at its upper bound" in str(capped.warnings)


def test_a_weight_at_method_ones_cap_is_flagged():
    est = identify(record(), "static", weight_cap=5e4)        # below the true 110 and 94 kN
    assert "weight_at_bound" in codes(est)
    assert "axle 1 50.00 kN at its upper bound" in str(est.warnings)


def test_every_threshold_is_a_named_constant_with_its_measurement():
    for name in ("MAX_RELATIVE_RESIDUAL", "MAX_RELATIVE_RESIDUAL_METHOD_TWO", "MIN_SIGNAL_TO_NOISE",
                 "NOISE_FREE_SIGNAL_TO_NOISE", "AXLE_WEIGHT_RANGE_N", "GROSS_WEIGHT_RANGE_N",
                 "MIN_SAMPLES_ON_SPAN", "NYQUIST_FACTOR", "ENTRY_TIME_RESIDUAL_RATIO"):
        assert hasattr(trust, name)
    source = (ROOT / "bwim" / "trust.py").read_text()
    for name in ("MAX_RELATIVE_RESIDUAL", "MIN_SIGNAL_TO_NOISE", "AXLE_WEIGHT_RANGE_N",
                 "ENTRY_TIME_RESIDUAL_RATIO"):
        doc = source.split(f"\n{name} = ", 1)[1].split('"""')[1]
        assert "Measured" in doc or "measured" in doc or "Bundled" in doc, name


# ------------------------------------------------------------------ the command line
def write_small_case(tmp_path, noise=0.02):
    prob = tmp_path / "small.toml"
    prob.write_text(small_reference_toml(noise=noise))
    rec = record()
    meas = tmp_path / "m.csv"
    write_csv(meas, {"t": rec.t, **{f"M_{j + 1}": rec.measured_moments[:, j] for j in range(3)}})
    return prob, meas


def test_cli_writes_an_empty_warnings_list_for_a_clean_result(tmp_path, capsys):
    prob, meas = write_small_case(tmp_path)
    out = tmp_path / "o"
    assert cli.main(["identify", str(prob), "--measurements", str(meas), "--out", str(out), "--strict"]) == 0
    assert json.loads((out / "summary.json").read_text())["warnings"] == []
    assert "flagged" not in capsys.readouterr().out


def test_cli_prints_flagged_and_strict_exits_3_on_a_flagged_result(tmp_path, capsys):
    prob, meas = write_small_case(tmp_path)
    rec = record()
    flipped = tmp_path / "flipped.csv"
    write_csv(flipped, {"t": rec.t, **{f"M_{j + 1}": -rec.measured_moments[:, j] for j in range(3)}})
    argv = ["identify", str(prob), "--measurements", str(flipped), "--out", str(tmp_path / "o")]
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    assert "; flagged: weight_at_bound, weight_not_positive, fit_residual; wrote" in out
    assert "warning: weight_not_positive:" in out
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert [w["code"] for w in summary["warnings"]] == ["weight_at_bound", "weight_not_positive", "fit_residual"]
    assert all(w["message"] for w in summary["warnings"])
    assert cli.main(argv + ["--strict"]) == 3
    assert (tmp_path / "o" / "summary.json").exists()                  # written all the same


def test_strict_is_documented_with_its_exit_code(capsys):
    with pytest.raises(SystemExit):
        cli.main(["identify", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--strict" in text and "exit with code 3" in text


def test_truth_covering_part_of_the_record_is_refused_naming_the_file_and_ranges(tmp_path, capsys, no_solve):
    prob, meas = write_small_case(tmp_path)
    rec = record()
    keep = rec.t <= 0.3
    truth = tmp_path / "truth.csv"
    cols = {"t": rec.t[keep]}
    cols.update({f"x_{i + 1}": rec.axle_positions[keep, i] for i in range(2)})
    cols.update({f"P_{i + 1}": rec.axle_forces[keep, i] for i in range(2)})
    cols.update({f"M_{j + 1}": rec.moments[keep, j] for j in range(3)})
    write_csv(truth, cols)
    argv = ["identify", str(prob), "--measurements", str(meas), "--truth", str(truth), "--method", "dp-usc",
            "--out", str(tmp_path / "o")]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert f"truth file {truth} covers t = 0..0.3 s but the record to score covers t = 0..1.715 s" in err


def test_scoring_refuses_a_truth_that_does_not_cover_the_estimate():
    from bwim.scoring import estimate_load_errors

    rec = record()
    est = identify(rec, "dp-usc")
    short = dataclasses.replace(rec, t=rec.t[:61], axle_forces=rec.axle_forces[:61])
    with pytest.raises(ValueError, match=r"truth record covers t = 0\.\.0\.3 s"):
        estimate_load_errors(est, short)
    assert estimate_load_errors(est, rec).shape == (2,)


def test_simulate_refuses_an_overflowing_noise_level_before_writing(tmp_path, capsys):
    prob = tmp_path / "noisy.toml"
    prob.write_text(small_reference_toml(noise=1e305))
    out = tmp_path / "sim"
    assert cli.main(["simulate", str(prob), "--out", str(out)]) == 2
    assert "measurement.noise_level = 1e+305 makes the measured moments overflow" in capsys.readouterr().err
    assert not (out / "measurements.csv").exists()


# ------------------------------------------------------------------ influence lines and calibration
def write_lines(path, x, values):
    write_csv(path, {"x": x, **{f"IL_{j + 1}": values[:, j] for j in range(values.shape[1])}})
    return path


def test_influence_lines_with_x_in_mm_are_refused_naming_the_file_and_range(tmp_path):
    from bwim.model.bridge import beam_for

    fe = bwim.fe_influence_lines(beam_for(problem().bridge), problem().sensor_positions)
    path = write_lines(tmp_path / "il_mm.csv", fe.positions * 1000, fe.values)
    with pytest.raises(ValueError, match=rf"\({re.escape(str(path))}\) have x = 0\.\.30000 m, beyond the "
                                         r"span 0\.\.30 m \(x in mm\?"):
        identify(record(), "static", influence_lines=str(path))


def test_an_all_zero_influence_line_is_refused_with_a_clear_error(tmp_path):
    x = np.linspace(0.0, 30.0, 61)
    path = write_lines(tmp_path / "zero.csv", x, np.zeros((61, 3)))
    with pytest.raises(ValueError, match=r"IL_1 is zero at every position"):
        identify(record(), "static", influence_lines=str(path))
    lines = bwim.InfluenceLines(x, np.column_stack([x * 0.1, np.zeros(61), x * 0.1]), source="table")
    with pytest.raises(ValueError, match=r"IL_2 is zero at every position"):
        identify(record(), "static", influence_lines=lines)


def test_calibrate_refuses_a_zero_signal_run_naming_the_run_file(tmp_path, capsys):
    import shutil

    src = ROOT / "problems" / "calibration"
    shutil.copytree(src, tmp_path / "calibration")
    shutil.copytree(ROOT / "problems" / "vehicles", tmp_path / "vehicles")
    run = tmp_path / "calibration" / "run_2axle_10ms.csv"
    lines = run.read_text().splitlines()
    header, rows = lines[0], lines[1:]
    run.write_text("\n".join([header] + [r.split(",")[0] + ",0,0,0" for r in rows]) + "\n")
    out = tmp_path / "cal"                                          # the output folder
    code = cli.main(["calibrate", str(tmp_path / "calibration" / "partly_fixed.toml"), "--runs",
                     str(tmp_path / "calibration" / "runs.toml"), "--out", str(out)])
    assert code == 2
    err = capsys.readouterr().err
    assert "run_2axle_10ms.csv" in err and "M_1, M_2, M_3 zero throughout" in err
    assert not (out / "IL.csv").exists()


# ------------------------------------------------------------------ solver options, every path
def test_a_users_nested_solver_option_replaces_the_default_it_names():
    from bwim.estimate import SolveError
    from bwim.estimators.options import merge_options, nested

    assert nested({"ipopt.max_iter": 200, "ipopt": {"tol": 1e-8}, "x": 1}) == \
        {"ipopt": {"max_iter": 200, "tol": 1e-8}, "x": 1}
    assert merge_options({"ipopt.max_iter": 200}, {"ipopt": {"max_iter": 1}}) == {"ipopt": {"max_iter": 1}}
    with pytest.raises(SolveError, match="Maximum_Iterations_Exceeded"):
        identify(record(), "static", solver_options={"ipopt": {"max_iter": 1}})


@pytest.mark.parametrize("options", [{"usc_max_iterations": 1}, {"ipopt": {"nosuch": 1}}])
def test_an_unknown_solver_option_is_refused_in_one_line_before_the_record_is_read(options, tmp_path, capsys):
    with pytest.raises(ValueError, match=r"^identification.solver_options = .* \(ipopt\): .*nosuch|"
                                         r"^identification.solver_options = .*Unknown option: usc_max"):
        identify(None, "static", solver_options=options)         # no record needed to refuse it
    prob, meas = write_small_case(tmp_path)
    key, value = next(iter(options.items()))
    inline = f"{{ {key} = 1 }}" if not isinstance(value, dict) else "{ ipopt = { nosuch = 1 } }"
    assert "[identification]" not in prob.read_text()
    prob.write_text(prob.read_text() + f"\n[identification]\nsolver_options = {inline}\n")
    assert cli.main(["identify", str(prob), "--measurements", str(meas), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("bwim identify: error: identification.solver_options")
