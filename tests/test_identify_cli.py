"""``bwim identify`` and the measurement files it reads."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import bwim
from bwim import api, cli, io
from bwim.estimate import Estimate, SolverReport
from bwim.influence import closed_form_values

PROBLEMS = Path(__file__).resolve().parent.parent / "problems"
REF_PATH = PROBLEMS / "reference.toml"
P5_PATH = PROBLEMS / "static_5axle.toml"
REF = bwim.load_problem(REF_PATH)
P5 = bwim.load_problem(P5_PATH)


def crossing(problem, weights, rate):
    """t, axle positions and moments of constant weights from the printed Eq. 3.56."""
    (v,) = problem.passages
    t = v.entry_time + np.arange(-0.02, v.crossing_duration(problem.bridge.span) + 0.1, 1.0 / rate)
    x = v.speed * (t[:, None] - v.entry_time) - np.asarray(v.axle_offsets)[None, :]
    m = sum(w * closed_form_values(x[:, i], problem.bridge.span, problem.sensor_positions)
            for i, w in enumerate(weights))
    return t, x, m


def write(path, columns: dict):
    io.write_csv(path, columns)
    return path


def write_measurements(path, t, m):
    return write(path, {"t": t, **{f"M_{j + 1}": m[:, j] for j in range(m.shape[1])}})


def write_truth(path, t, x, p, m):
    cols = {"t": t}
    cols.update({f"x_{i + 1}": x[:, i] for i in range(x.shape[1])})
    cols.update({f"P_{i + 1}": p[:, i] for i in range(p.shape[1])})
    cols.update({f"M_{j + 1}": m[:, j] for j in range(m.shape[1])})
    return write(path, cols)


def read_fit(path):
    header = path.read_text().splitlines()[0].split(",")
    return header, np.loadtxt(path, delimiter=",", skiprows=1)


def test_identify_writes_summary_and_fit(tmp_path):
    weights = 1.02 * REF.static_axle_loads
    t, x, m = crossing(REF, weights, rate=400.0)              # not the problem's 1 kHz
    meas = write_measurements(tmp_path / "m.csv", t, m)
    assert cli.main(["identify", str(REF_PATH), "--measurements", str(meas), "--out", str(tmp_path / "o")]) == 0
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    for key in ("method", "solver", "solver_status", "iterations", "time_s", "axle_weights_N", "gross_weight_N"):
        assert key in s
    assert (s["method"], s["solver"], s["solver_status"]) == ("static", "ipopt", "Solve_Succeeded")
    np.testing.assert_allclose(s["axle_weights_N"], weights, rtol=1e-6)
    assert s["gross_weight_N"] == pytest.approx(weights.sum(), rel=1e-6)
    assert "weight_errors_percent" not in s
    header, fit = read_fit(tmp_path / "o" / "fit.csv")
    assert header == ["t", "M_1", "M_2", "M_3", "Mfit_1", "Mfit_2", "Mfit_3"]
    np.testing.assert_allclose(fit[:, 0], t)
    np.testing.assert_allclose(fit[:, 1:4], m)
    np.testing.assert_allclose(fit[:, 4:], m, atol=1e-6 * np.abs(m).max())
    assert not (tmp_path / "o" / "loads.csv").exists()


def test_truth_gives_weight_errors_per_axle_and_gross(tmp_path):
    weights = 1.02 * REF.static_axle_loads                   # 2 % heavier than the half-car's
    t, x, m = crossing(REF, weights, rate=250.0)
    meas = write_measurements(tmp_path / "m.csv", t, m)
    truth = write_truth(tmp_path / "truth.csv", t, x, np.tile(REF.static_axle_loads, (t.size, 1)), m)
    out = tmp_path / "o"
    assert cli.main(["identify", str(REF_PATH), "--measurements", str(meas), "--truth", str(truth),
                     "--solver", "sqpmethod", "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["solver"] == "sqpmethod"
    np.testing.assert_allclose(s["weight_errors_percent"], [2.0, 2.0, 2.0], atol=1e-4)
    np.testing.assert_allclose(s["true_axle_weights_N"], REF.static_axle_loads)


def test_truth_of_a_geometry_only_problem_averages_the_forces_on_the_span(tmp_path):
    true = np.array([50e3, 75e3, 75e3, 70e3, 70e3])
    t, x, m = crossing(P5, 0.99 * true, rate=300.0)
    on = (x >= 0) & (x <= 30.0)
    p = np.where(on, true[None, :], 3 * true[None, :])          # off the span: left out of the mean
    meas = write_measurements(tmp_path / "m.csv", t, m)
    truth = write_truth(tmp_path / "truth.csv", t, x, p, m)
    assert cli.main(["identify", str(P5_PATH), "--measurements", str(meas), "--truth", str(truth),
                     "--out", str(tmp_path / "o")]) == 0
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    np.testing.assert_allclose(s["true_axle_weights_N"], true, rtol=1e-12)
    np.testing.assert_allclose(s["weight_errors_percent"], [-1.0] * 6, atol=1e-4)


def test_influence_line_file_is_used(tmp_path):
    t, x, m = crossing(REF, [100e3, 90e3], rate=500.0)
    xs = np.linspace(0.0, 30.0, 13)                          # holds the sensors 7.5, 15, 22.5
    il = closed_form_values(xs, 30.0, REF.sensor_positions)
    il_path = write(tmp_path / "il.csv", {"x": xs, **{f"IL_{j + 1}": il[:, j] for j in range(3)}})
    meas = write_measurements(tmp_path / "m.csv", t, m)
    assert cli.main(["identify", str(REF_PATH), "--measurements", str(meas), "--influence-lines",
                     str(il_path), "--plot", "--out", str(tmp_path / "o")]) == 0
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["influence_lines"] == str(il_path)
    assert (tmp_path / "o" / "fit.png").stat().st_size > 0
    np.testing.assert_allclose(s["axle_weights_N"], [100e3, 90e3], rtol=1e-6)


def test_simulate_then_identify_on_the_command_line(tmp_path):
    sim = tmp_path / "sim"
    assert cli.main(["simulate", str(REF_PATH), "--out", str(sim)]) == 0
    out = tmp_path / "id"
    assert cli.main(["identify", str(REF_PATH), "--measurements", str(sim / "measurements.csv"),
                     "--truth", str(sim / "truth.csv"), "--out", str(out)]) == 0
    err = json.loads((out / "summary.json").read_text())["weight_errors_percent"]
    assert max(abs(e) for e in err[:-1]) < 2.0 and abs(err[-1]) < 1.0


# ------------------------------------------------------------------- options and other methods
class _Args:
    def __init__(self, **kw):
        self.__dict__.update(kw)


def test_only_given_options_reach_the_estimator():
    from bwim.cli.identify import estimator_options

    none = _Args(solver=None, influence_lines=None, regularization=None, modes=None, window=None)
    assert estimator_options(none) == {}
    given = _Args(solver="osqp", influence_lines=None, regularization="1e-8", modes=0, window=40)
    assert estimator_options(given) == {"solver": "osqp", "regularization": 1e-8, "modes": 0, "window": 40}
    assert estimator_options(_Args(regularization="gcv")) == {"regularization": "gcv"}


def test_loads_and_info_of_a_load_method_are_written(tmp_path, monkeypatch):
    t, x, m = crossing(REF, REF.static_axle_loads, rate=200.0)
    loads = np.tile(REF.static_axle_loads, (t.size, 1)) * 1.01
    seen = {}

    def fake_identify(problem, record, method="static", **options):
        seen.update(method=method, options=options)
        return Estimate(method=method, axle_weights=loads.mean(axis=0),
                        solver_report=SolverReport("riccati", "ok", True, 3, 0.01), time_s=0.01,
                        t=record.t, loads=loads, fitted_moments=record.measured_moments,
                        details={"lambda": np.float64(3e-9), "usc_iterations": 4, "curve": np.arange(3),
                                 "solver": "not this one", "model": object()})

    monkeypatch.setattr(api, "identify", fake_identify)
    meas = write_measurements(tmp_path / "m.csv", t, m)
    truth = write_truth(tmp_path / "truth.csv", t, x, np.tile(REF.static_axle_loads, (t.size, 1)), m)
    out = tmp_path / "o"
    assert cli.main(["identify", str(REF_PATH), "--measurements", str(meas), "--method", "dp-usc",
                     "--lambda", "gcv", "--modes", "6", "--truth", str(truth), "--out", str(out)]) == 0
    assert seen == {"method": "dp-usc", "options": {"regularization": "gcv", "modes": 6}}
    s = json.loads((out / "summary.json").read_text())
    assert s["lambda"] == 3e-9 and s["usc_iterations"] == 4 and s["curve"] == [0, 1, 2]
    assert s["solver"] == "riccati" and "model" not in s
    np.testing.assert_allclose(s["load_errors_percent"], [1.0, 1.0], rtol=1e-9)
    header, data = read_fit(out / "loads.csv")
    assert header == ["t", "P_1", "P_2"]
    np.testing.assert_allclose(data[:, 1:], loads)


# ------------------------------------------------------------------- measurement files
def test_read_measurements_is_part_of_the_package(tmp_path):
    t, _, m = crossing(REF, [1e5, 1e5], rate=500.0)
    rec = bwim.read_measurements(write_measurements(tmp_path / "m.csv", t, m), REF)
    assert rec.measured_moments.shape == (t.size, 3)
    np.testing.assert_allclose(rec.t, t)
    np.testing.assert_allclose(rec.sensor_positions, REF.sensor_positions)
    assert np.all(np.isnan(bwim.read_measurements(tmp_path / "m.csv").sensor_positions))


def _bad_files():
    t, _, m = crossing(REF, [1e5, 1e5], rate=100.0)
    full = {"t": t, "M_1": m[:, 0], "M_2": m[:, 1], "M_3": m[:, 2]}
    nan = dict(full, M_2=np.where(np.arange(t.size) == 10, np.nan, m[:, 1]))
    back = dict(full, t=np.where(np.arange(t.size) == 20, t[18], t))
    return [
        ({k: v for k, v in full.items() if k != "t"}, "missing column 't'"),
        ({k: v for k, v in full.items() if k != "M_2"}, "missing column.*M_2"),
        ({"t": t, "A": m[:, 0]}, "missing columns M_1..M_k"),
        (nan, "column 'M_2', line 12: value nan is not finite"),
        (back, "column 't' must increase strictly, but line 22"),
        ({"t": t, "M_1": m[:, 0], "M_2": m[:, 1]}, "2 moment column.*problem has 3 sensor"),
        ({k: v[t < 1.0] for k, v in full.items()}, "shorter than the crossing"),
        ({k: v[t > 0.2] for k, v in full.items()}, "shorter than the crossing"),
    ]


@pytest.mark.parametrize("columns, message", _bad_files())
def test_bad_measurement_file_raises_naming_the_problem(tmp_path, columns, message):
    path = write(tmp_path / "bad.csv", columns)
    with pytest.raises(ValueError, match=message) as err:
        bwim.read_measurements(path, REF)
    assert str(path) in str(err.value)


def test_bad_measurement_file_on_the_command_line_exits_2_with_the_message(tmp_path, capsys):
    path = tmp_path / "bad.csv"
    path.write_text("t,M_1,M_2,M_3\n0,1,2,oops\n")
    code = cli.main(["identify", str(REF_PATH), "--measurements", str(path), "--out", str(tmp_path / "o")])
    assert code == 2
    err = capsys.readouterr().err
    assert "bad.csv" in err and "'oops' is not a number" in err
    assert not (tmp_path / "o" / "summary.json").exists()
