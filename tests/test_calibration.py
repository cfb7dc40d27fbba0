"""Influence-line calibration from known trucks (issue 8, the matrix method of OBrien, Quilligan
and Karoumi 2006): the acceptance lines, the algebra against brute force, the physics of the
supports, strain records, the rejections and ``bwim calibrate``.

Truths are not computed by the code under test: the simply supported line is Eq. 3.56 evaluated
directly, the partly fixed one comes from slope-deflection theory below, weights are the
vehicles' static axle loads.  Records come from ``bwim.simulate`` at 250 Hz.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

import bwim
from bwim import cli
import bwim.cache
from bwim.calibration import (CalibrationRun, calibrate, calibration_grid, hat_matrix,
                              second_difference, vibration_columns)
from bwim.calibration_runs import load_runs
from bwim.influence import closed_form_values, from_csv, resolve
from bwim.io import write_csv
from bwim.scoring import weight_error_percent
from bwim.problem import problem_from_dict

PROBLEMS = Path(__file__).resolve().parents[1] / "problems"
REF = bwim.load_problem(PROBLEMS / "reference.toml")
L, EI = REF.bridge.span, REF.bridge.flexural_rigidity
SENSORS = REF.sensor_positions
RATE = 250.0
X_DENSE = np.linspace(0.0, L, 3001)          # 1 cm: "over the whole span"


# ---------------------------------------------------------------------------------- truths
def spring_supported_line(x, sensors, k, span=L, ei=EI):
    """Sagging moment at each sensor per unit load at x for equal rotational springs k [N m/rad]
    at both (vertically rigid) ends, by slope-deflection: the simply supported moment minus the
    hogging end moments M_A, M_B, which satisfy M = k theta with the end rotations
    theta_A = theta_A0 - M_A L/(3EI) - M_B L/(6EI) (and symmetrically), theta_A0 = a b (L + b) /
    (6 EI L) the simply supported rotation.  Returns (len(x), k) [m]."""
    x = np.asarray(x, dtype=float)
    a, b = x, span - x
    th_a = a * b * (span + b) / (6 * ei * span)
    th_b = a * b * (span + a) / (6 * ei * span)
    f = 1.0 / k + span / (3 * ei)
    g = span / (6 * ei)
    det = f * f - g * g
    m_a = (f * th_a - g * th_b) / det
    m_b = (f * th_b - g * th_a) / det
    s = np.asarray(sensors, dtype=float)[None, :]
    return (closed_form_values(x, span, sensors)
            - m_a[:, None] * (1 - s / span) - m_b[:, None] * s / span)


def line_error(cal, truth_values, x=X_DENSE):
    """max_x |IL_cal - IL_true| / max_x |IL_true| * 100 per sensor."""
    return 100 * np.max(np.abs(cal.influence_lines(x) - truth_values), axis=0) \
        / np.max(np.abs(truth_values), axis=0)


# ---------------------------------------------------------------------------------- records
def bridge_table(rotational=0.0, vertical=float("inf")):
    b = REF.bridge
    return {"span": L, "flexural_rigidity": EI, "mass_per_length": b.mass_per_length,
            "damping_ratio": b.damping_ratio, "elements": b.elements,
            "support_rotational_stiffness": rotational, "support_vertical_stiffness": vertical}


def truck_problem(truck, speed, noise=0.0, seed=1, rotational=0.0, vertical=float("inf")):
    """One truck of problems/vehicles/ at ``speed`` [m/s] on the reference span."""
    return problem_from_dict({
        "bridge": bridge_table(rotational, vertical),
        "vehicles": [{"file": f"vehicles/{truck}", "speed": speed}],
        "sensors": {"positions": list(SENSORS)},
        "measurement": {"sampling_rate": RATE, "noise_level": noise, "noise_seed": seed},
    }, source=PROBLEMS / "test_calibration.toml")


def simulate(problem):
    return bwim.simulate(problem)


def reference_truck_runs(noise, rotational=0.0, vertical=float("inf")):
    """The reference truck (problems/vehicles/two_axle.toml) at 10 and 20 m/s."""
    runs = []
    for speed in (10.0, 20.0):
        q = truck_problem("two_axle.toml", speed, noise, int(speed), rotational, vertical)
        runs.append(CalibrationRun.from_problem(q, simulate(q), name=f"2-axle at {speed:g} m/s"))
    return runs


@pytest.fixture(scope="module")
def noise_free_runs():
    return reference_truck_runs(0.0)


@pytest.fixture(scope="module")
def noisy_runs():
    return reference_truck_runs(0.05)


@pytest.fixture(scope="module")
def noisy_calibration(noisy_runs):
    return calibrate(REF, noisy_runs, regularization="gcv")


@pytest.fixture(scope="module")
def library_records():
    """The other trucks of the library at 15 and 25 m/s with 5 % noise, on the reference span."""
    out = {}
    for truck in ("three_axle_rigid.toml", "three_s_two.toml"):
        for speed in (15.0, 25.0):
            q = truck_problem(truck, speed, 0.05, 100 + int(speed))
            out[(truck, speed)] = (q, simulate(q))
    return out


# ---------------------------------------------------------------------------------- algebra
def test_static_data_are_fitted_exactly_by_the_matrix_method():
    # moments superposed from Eq. 3.56 directly: the matrix method must return the triangle to
    # round-off, with and without the vibration terms, free or zero end ordinates
    runs = []
    for truck, speed in (("two_axle.toml", 10.0), ("three_s_two.toml", 20.0)):
        q = truck_problem(truck, speed)
        t = np.arange(0.0, q.passages[0].crossing_duration(L) + 0.2, 1 / RATE)
        x = q.axle_positions(t)
        z = sum(w * closed_form_values(x[:, i], L, SENSORS) for i, w in enumerate(q.static_axle_loads))
        runs.append(CalibrationRun(t=t, measured=z, axle_weights=q.static_axle_loads,
                                   axle_offsets=q.passages[0].axle_offsets, speed=speed, name=truck))
    truth = closed_form_values(X_DENSE, L, SENSORS)
    for kw in ({"vibration": "none", "regularization": 0.0},
               {"vibration": 5.0, "regularization": 0.0},
               {"vibration": "none", "regularization": 0.0, "zero_at_supports": False}):
        cal = calibrate(REF, runs, reestimate=False, **kw)
        assert np.all(line_error(cal, truth) < 1e-7), kw
    cal = calibrate(REF, runs, reestimate=True)            # defaults: GCV, vibration "auto"
    assert np.all(line_error(cal, truth) < 1e-5)
    for rep in cal.runs:
        assert np.all(np.abs(rep.weight_errors_percent) < 1e-4)


def test_gcv_shortcut_equals_the_brute_force_regularised_solution():
    # the SVD route of the module (one QR, one SVD) against the normal equations solved
    # directly, with the vibration unknowns in the system and a fixed lambda
    rng = np.random.default_rng(5)
    q = truck_problem("three_axle_rigid.toml", 15.0)
    t = np.arange(0.0, q.passages[0].crossing_duration(L), 1 / RATE)
    x = q.axle_positions(t)
    w = q.static_axle_loads
    z = sum(wi * closed_form_values(x[:, i], L, SENSORS) for i, wi in enumerate(w))
    z = z + 0.03 * z.std(axis=0) * rng.standard_normal(z.shape)
    run = CalibrationRun(t=t, measured=z, axle_weights=w, axle_offsets=q.passages[0].axle_offsets,
                         speed=15.0)
    lam, freq = 3.0, 5.5
    cal = calibrate(REF, [run], grid_spacing=1.0, regularization=lam, vibration=freq,
                    reestimate=False)

    grid = calibration_grid(L, SENSORS, 1.0)
    on = ((x >= 0) & (x <= L)).any(axis=1)
    a = hat_matrix(grid, x[on], w)[:, 1:-1]                   # zero at the rigid supports
    events = np.concatenate([q.passages[0].axle_offsets, L + np.asarray(q.passages[0].axle_offsets)]) / 15.0
    nb = vibration_columns(t[on], freq, 3.0, events)
    xmat = np.hstack([nb, a])
    n, m = xmat.shape[0], nb.shape[1]
    proj = a - nb @ np.linalg.lstsq(nb, a, rcond=None)[0]
    for j, s in enumerate(SENSORS):
        d = second_difference(grid, skip=[int(np.argmin(np.abs(grid - s)))])[:, 1:-1]
        tau = np.sum(proj**2) / np.sum(d**2)
        pen = np.zeros((xmat.shape[1],) * 2)
        pen[m:, m:] = lam * tau * d.T @ d
        lhs = xmat.T @ xmat + pen
        theta = np.linalg.solve(lhs, xmat.T @ z[on, j])
        np.testing.assert_allclose(cal.values[1:-1, j], theta[m:], rtol=1e-7,
                                   atol=1e-9 * np.abs(theta[m:]).max())
        hat_trace = np.trace(np.linalg.solve(lhs, xmat.T @ xmat))
        rss = np.sum((z[on, j] - xmat @ theta) ** 2)
        assert cal.effective_parameters[j] + m == pytest.approx(hat_trace, rel=1e-8)
        assert cal.gcv[j] == pytest.approx(n * rss / (n - hat_trace) ** 2, rel=1e-7)


def test_gcv_lambda_minimises_the_gcv_function(noisy_runs, noisy_calibration):
    lam = noisy_calibration.regularization
    assert noisy_calibration.regularization_method == "gcv"
    assert np.all(lam > 0)
    interior = [j for j in range(3) if lam[j] < 1e7]      # not at the top of the search range
    assert interior
    for j in interior:
        for factor in (0.3, 3.0):
            other = calibrate(REF, noisy_runs, regularization=float(lam[j] * factor),
                              reestimate=False)
            assert other.gcv[j] >= noisy_calibration.gcv[j] * (1 - 1e-9)


def test_grid_has_every_sensor_as_a_node():
    grid = calibration_grid(30.0, [7.3, 15.0, 22.45], 0.5)
    for s in (7.3, 15.0, 22.45):
        assert np.min(np.abs(grid - s)) < 1e-12
    assert np.all(np.diff(grid) > 0.2)          # 22.45 moved the 22.5 node, no near-duplicates
    assert grid[0] == 0.0 and grid[-1] == 30.0


# ---------------------------------------------------------------------------------- supports
def test_fe_line_follows_rotational_springs_as_slope_deflection_theory():
    # the FE influence line of bwim.influence with partly fixed supports (issue 8, item 4)
    for fixity in (0.5, 1.0, 2.0):
        k = fixity * EI / L
        problem = dataclasses.replace(REF, bridge=dataclasses.replace(
            REF.bridge, support_rotational_stiffness=k))
        fe = resolve(problem, "fe")
        truth = spring_supported_line(fe.positions, SENSORS, k)
        assert np.max(np.abs(fe.values - truth)) < 1e-9 * np.max(truth)
        # and the closed form (Eq. 3.56) is clearly wrong there
        assert np.max(closed_form_values(fe.positions, L, SENSORS)[:, 1]) > 1.1 * np.max(truth[:, 1])


def test_end_ordinates_are_free_only_on_springs_with_rotational_restraint():
    # a load on a rigid bearing bends nothing; on vertical springs with rotational restraint it
    # tilts the beam against the springs and the line is not zero at the ends
    kv, kr = 1e8, EI / L
    on_springs = dataclasses.replace(REF, bridge=dataclasses.replace(
        REF.bridge, support_rotational_stiffness=kr, support_vertical_stiffness=kv))
    fe = resolve(on_springs, "fe")
    assert abs(fe.values[0, 0]) > 0.05 * fe.values[:, 0].max()
    q = truck_problem("two_axle.toml", 10.0)
    t = np.arange(0.0, q.passages[0].crossing_duration(L), 1 / RATE)
    x = q.axle_positions(t)
    z = sum(w * fe(x[:, i]) for i, w in enumerate(q.static_axle_loads))
    run = CalibrationRun(t=t, measured=z, axle_weights=q.static_axle_loads,
                         axle_offsets=q.passages[0].axle_offsets, speed=10.0)
    free = calibrate(on_springs, [run], vibration="none", regularization=0.0, reestimate=False)
    held = calibrate(on_springs, [run], vibration="none", regularization=0.0, reestimate=False,
                     zero_at_supports=True)
    assert not free.zero_at_supports and held.zero_at_supports
    x_tab = np.union1d(fe.positions, free.positions)
    err_free = np.max(np.abs(free.influence_lines(x_tab) - fe(x_tab))) / fe.values.max()
    err_held = np.max(np.abs(held.influence_lines(x_tab) - fe(x_tab))) / fe.values.max()
    assert err_free < 1e-3 and err_held > 0.05
    # the rule itself
    rigid = dataclasses.replace(REF, bridge=dataclasses.replace(REF.bridge, support_rotational_stiffness=kr))
    pinned_on_springs = dataclasses.replace(REF, bridge=dataclasses.replace(
        REF.bridge, support_vertical_stiffness=kv))
    assert calibrate(rigid, [run], vibration="none", reestimate=False).zero_at_supports
    assert calibrate(pinned_on_springs, [run], vibration="none", reestimate=False).zero_at_supports


def test_simulation_follows_the_supports_after_another_support_condition():
    pinned = truck_problem("two_axle.toml", 20.0)
    fixed = truck_problem("two_axle.toml", 20.0, rotational=EI / L)
    bwim.cache.clear()
    try:
        bwim.simulate(pinned)
        after_pinned = bwim.simulate(fixed).moments
        bwim.cache.clear()
        fresh = bwim.simulate(fixed).moments
    finally:
        bwim.cache.clear()
    np.testing.assert_allclose(after_pinned, fresh, rtol=1e-9, atol=1e-6 * np.abs(fresh).max())


# ---------------------------------------------------------------------------------- acceptance
def test_noise_free_runs_give_the_midspan_line_within_1_percent_of_the_static_line(noise_free_runs):
    cal = calibrate(REF, noise_free_runs)
    err = line_error(cal, closed_form_values(X_DENSE, L, SENSORS))
    assert err[1] < 1.0, err                         # the mid-span sensor (acceptance)
    assert np.all(err < 1.0), err
    assert len(cal.vibration_frequencies) == 1
    f1 = bwim.model.bridge.Beam(REF.bridge).natural_frequencies[0]
    assert 0.9 * f1 < cal.vibration_frequencies[0] < 1.05 * f1   # the truck's mass lowers it
    for rep in cal.runs:                             # the self-check of the report
        assert abs(rep.weight_errors_percent[-1]) < 0.5
        assert rep.solver_status == "Solve_Succeeded"


def test_without_the_vibration_model_the_bridge_dynamics_leak_into_the_line(noise_free_runs):
    # why each run's model carries the vibration: the plain matrix method of OBrien et al.
    # (lambda = 0) on the same noise-free records is off by more than twice the acceptance
    plain = calibrate(REF, noise_free_runs, vibration="none", regularization=0.0, reestimate=False)
    err = line_error(plain, closed_form_values(X_DENSE, L, SENSORS))
    assert err[1] > 2.0, err


def test_noisy_runs_with_gcv_give_the_midspan_line_within_3_percent(noisy_calibration):
    err = line_error(noisy_calibration, closed_form_values(X_DENSE, L, SENSORS))
    assert err[1] < 3.0, err
    assert np.all(err < 3.0), err
    assert np.all(np.isfinite(noisy_calibration.regularization))
    for rep in noisy_calibration.runs:
        # the residual is the noise: 5 % of std(Z), i.e. a few % of ||z||
        assert np.all(rep.relative_residual_percent < 5.0)
        assert abs(rep.weight_errors_percent[-1]) < 1.0


def test_library_trucks_weighed_with_the_calibrated_line_within_1_5_percent(
        noisy_calibration, library_records):
    for (truck, speed), (problem, record) in library_records.items():
        est = bwim.identify(problem, record, method="static",
                            influence_lines=noisy_calibration.influence_lines)
        err = weight_error_percent(est.axle_weights, problem.static_axle_loads)[-1]
        assert abs(err) < 1.5, (truck, speed, err)


def test_partly_fixed_bridge_calibrated_line_weighs_twice_as_accurately_as_the_closed_form():
    k = EI / L                                      # rotational springs of EI/L at both bearings
    runs = reference_truck_runs(0.05, rotational=k)
    problem = dataclasses.replace(REF, bridge=dataclasses.replace(
        REF.bridge, support_rotational_stiffness=k))
    cal = calibrate(problem, runs)
    assert cal.zero_at_supports                      # rigid bearings
    err_line = line_error(cal, spring_supported_line(X_DENSE, SENSORS, k))
    assert np.all(err_line < 3.0), err_line
    errors = {"calibrated": [], "closed form": []}
    for truck in ("three_axle_rigid.toml", "three_s_two.toml", "two_axle.toml"):
        q = truck_problem(truck, 15.0, 0.05, 7, rotational=k)
        rec = simulate(q)
        for label, il in (("calibrated", cal.influence_lines), ("closed form", "closed-form")):
            est = bwim.identify(q, rec, method="static", influence_lines=il)
            errors[label].append(weight_error_percent(est.axle_weights, q.static_axle_loads)[-1])
    cal_err, cf_err = np.abs(errors["calibrated"]), np.abs(errors["closed form"])
    assert np.all(cf_err > 10.0), cf_err             # the simulation did see the springs
    assert np.all(2.0 * cal_err <= cf_err), errors
    assert np.all(cal_err < 1.5), errors


def test_second_vibration_mode_on_soft_bearings():
    # vertical springs of 2e9 N/m with rotational restraint EI/L: the bridge also pitches (its
    # antisymmetric mode is large at the quarter points); one vibration mode leaves several %,
    # two bring every sensor within 2.5 % of the FE line (end ordinates free)
    runs = reference_truck_runs(0.0, rotational=EI / L, vertical=2e9)
    problem = dataclasses.replace(REF, bridge=dataclasses.replace(
        REF.bridge, support_rotational_stiffness=EI / L, support_vertical_stiffness=2e9))
    fe = resolve(problem, "fe")
    x = np.union1d(fe.positions, calibration_grid(L, SENSORS, L / 60))
    one = calibrate(problem, runs, reestimate=False)
    two = calibrate(problem, runs, vibration_modes=2, reestimate=False)
    assert not two.zero_at_supports
    err_one = line_error(one, fe(x), x)
    err_two = line_error(two, fe(x), x)
    assert np.max(err_one) > 5.0 and np.all(err_two < 2.5), (err_one, err_two)
    assert len(two.vibration_frequencies) == 2


def test_strain_records_give_a_line_per_newton_that_weighs_in_newtons(noise_free_runs, library_records):
    # epsilon = M gamma / EI (Eq. 3.53) with gamma = 0.6 m: the line absorbs gamma / EI
    gamma = 0.6
    runs = [dataclasses.replace(r, measured=np.asarray(r.measured) * gamma / EI) for r in noise_free_runs]
    cal = calibrate(REF, runs, quantity="strain")
    truth = closed_form_values(X_DENSE, L, SENSORS) * gamma / EI
    assert np.all(line_error(cal, truth) < 1.0)
    assert cal.report()["unit_of_line"].startswith("1/N")
    problem, record = library_records[("three_s_two.toml", 15.0)]
    strain = dataclasses.replace(record, measured_moments=record.measured_moments * gamma / EI)
    est = bwim.identify(problem, strain, method="static", influence_lines=cal.influence_lines)
    assert abs(weight_error_percent(est.axle_weights, problem.static_axle_loads)[-1]) < 1.5


# ---------------------------------------------------------------------------------- rejections
def _run(base: CalibrationRun, **changes):
    fields = {f: getattr(base, f) for f in ("t", "measured", "axle_weights", "axle_offsets",
                                            "speed", "entry_time", "name", "axle_count")}
    fields.update(changes)
    return CalibrationRun(**fields)


def test_run_whose_truck_never_fully_crosses_is_rejected(noise_free_runs):
    run = noise_free_runs[1]                         # 20 m/s: crossing 0..1.713 s
    half = run.t.size // 2
    short = _run(run, t=run.t[:half], measured=run.measured[:half], name="short run")
    with pytest.raises(ValueError, match="short run: .*never fully crosses"):
        calibrate(REF, [noise_free_runs[0], short])
    late = _run(run, t=run.t[20:], measured=run.measured[20:], name="late start")
    with pytest.raises(ValueError, match="late start: .*never fully crosses"):
        calibrate(REF, [late])


def test_run_whose_axle_count_does_not_match_its_truck_is_rejected(noise_free_runs):
    run = noise_free_runs[0]
    with pytest.raises(ValueError, match="axle_count = 3 axles were counted but the truck has 2"):
        _run(run, axle_count=3)
    with pytest.raises(ValueError, match="3 axle weight.* 2 axle"):
        _run(run, axle_weights=[5e4, 5e4, 5e4])


def test_bad_runs_are_rejected_naming_the_field(noise_free_runs):
    run = noise_free_runs[0]
    with pytest.raises(ValueError, match="2 measured column.*3 sensor"):
        calibrate(REF, [_run(run, measured=run.measured[:, :2])])
    bad = np.array(run.measured)
    bad[10, 1] = np.nan
    with pytest.raises(ValueError, match="measured must be finite"):
        _run(run, measured=bad)
    with pytest.raises(ValueError, match="axle_weights must be finite"):
        _run(run, axle_weights=[np.nan, 9e4])
    with pytest.raises(ValueError, match="axle_weights must be positive"):
        _run(run, axle_weights=[-1.0, 9e4])
    with pytest.raises(ValueError, match="speed must be positive"):
        _run(run, speed=0.0)
    with pytest.raises(ValueError, match="t must increase strictly"):
        _run(run, t=run.t[::-1].copy())
    with pytest.raises(ValueError, match="at least one calibration run"):
        calibrate(REF, [])
    for kw, match in (({"regularization": -1.0}, "regularization must be"),
                      ({"regularization": "lcurve"}, "regularization must be"),
                      ({"vibration": "fft"}, "vibration must be"),
                      ({"vibration": -3.0}, "vibration .*positive"),
                      ({"vibration_modes": 0}, "vibration_modes"),
                      ({"quantity": "stress"}, "quantity must be"),
                      ({"zero_at_supports": "yes"}, "zero_at_supports"),
                      ({"grid_spacing": 20.0}, "grid_spacing"),
                      ({"grid": [0.0, 10.0, 20.0, 30.0]}, "sensor at 7.5 m must be a node")):
        with pytest.raises(ValueError, match=match):
            calibrate(REF, [run], **kw)


# ---------------------------------------------------------------------------------- files, CLI
def _write_runs(tmp_path, runs, extra_second=""):
    paths = []
    for r in runs:
        p = tmp_path / f"{r.name.replace(' ', '_').replace('/', '')}.csv"
        write_csv(p, {"t": r.t, **{f"M_{j + 1}": r.measured[:, j] for j in range(r.measured.shape[1])}})
        paths.append(p)
    truck = (PROBLEMS / "vehicles" / "two_axle.toml").as_posix()
    w = runs[1].axle_weights
    text = f'''[calibration]
regularization = "gcv"

[[runs]]
name = "10 m/s"
measurements = "{paths[0].name}"
truck = "{truck}"
axle_count = 2
speed = 10.0

[[runs]]
name = "20 m/s"
measurements = "{paths[1].name}"
axle_weights = [{float(w[0])!r}, {float(w[1])!r}]
axle_spacings = [4.26]
speed = 20.0
entry_time = 0.0
{extra_second}'''
    runs_path = tmp_path / "runs.toml"
    runs_path.write_text(text)
    return runs_path


def test_cli_calibrate_writes_a_line_identify_reads(tmp_path, noisy_runs, library_records):
    runs_path = _write_runs(tmp_path, noisy_runs)
    out = tmp_path / "cal" / "IL.csv"
    assert cli.main(["calibrate", str(PROBLEMS / "reference.toml"), "--runs", str(runs_path),
                     "--out", str(out.parent), "--plot"]) == 0
    il = from_csv(out, n_sensors=3)
    truth = closed_form_values(X_DENSE, L, SENSORS)
    assert np.all(100 * np.max(np.abs(il(X_DENSE) - truth), axis=0) / truth.max(axis=0) < 3.0)
    report = json.loads(out.with_suffix(".json").read_text())
    assert len(report["lambda"]) == 3 and report["regularization_method"] == "gcv"
    assert [r["name"] for r in report["runs"]] == ["10 m/s", "20 m/s"]
    for r in report["runs"]:
        assert len(r["residual_rms"]) == 3
        assert abs(r["weight_errors_percent"][-1]) < 1.0
    assert max(report["difference_from_fe_line_percent_of_peak"]) < 3.0
    assert out.with_suffix(".png").stat().st_size > 10_000

    # bwim identify --influence-lines reads it: weigh the 3S2 of the library
    problem, record = library_records[("three_s_two.toml", 15.0)]
    meas = tmp_path / "3s2.csv"
    write_csv(meas, {"t": record.t, **{f"M_{j + 1}": record.measured_moments[:, j]
                                                     for j in range(3)}})
    problem_path = tmp_path / "weigh.toml"
    problem_path.write_text(f'''[bridge]
span = 30.0
flexural_rigidity = {float(EI)!r}
mass_per_length = 12000.0
[[vehicles]]
file = "{(PROBLEMS / 'vehicles' / 'three_s_two.toml').as_posix()}"
speed = 15.0
[sensors]
positions = [7.5, 15.0, 22.5]
''')
    assert cli.main(["identify", str(problem_path), "--measurements", str(meas),
                     "--influence-lines", str(out), "--out", str(tmp_path / "weigh")]) == 0
    summary = json.loads((tmp_path / "weigh" / "summary.json").read_text())
    gross_true = float(np.sum(problem.static_axle_loads))
    assert abs(summary["gross_weight_N"] - gross_true) / gross_true < 0.015


def test_runs_file_errors_name_the_file_run_and_key(tmp_path, noise_free_runs, capsys):
    runs_path = _write_runs(tmp_path, noise_free_runs)
    text = runs_path.read_text()
    cases = (
        (text.replace("axle_count = 2", "axle_count = 3"), r"runs\[0\].*axle_count = 3"),
        (text.replace("truck = ", "axle_weights = [1.0, 2.0, 3.0]\ntruck = "),
         r"runs\[0\]: axle_weights has 3 value\(s\) but the truck two_axle.toml has 2 axles"),
        (text.replace("axle_spacings = [4.26]", "axle_spacings = [4.26, 1.3]"),
         r"runs\[1\]: 2 axle_weights but 2 axle_spacings"),
        (text.replace("speed = 20.0", "speed = 20.0\ncolour = 'red'"), r"runs\[1\]: unknown key\(s\) colour"),
        (text.replace('regularization = "gcv"', 'regularisation = "gcv"'), r"unknown key\(s\) in \[calibration\]"),
        (text.replace('measurements = "', 'measurements = "missing_', 1), r"runs\[0\]: .*does not exist"),
    )
    for bad, match in cases:
        runs_path.write_text(bad)
        with pytest.raises((ValueError, FileNotFoundError), match=match):
            load_runs(runs_path, REF)
    # the command line reports the same message and exits with 2
    runs_path.write_text(cases[0][0])
    assert cli.main(["calibrate", str(PROBLEMS / "reference.toml"), "--runs", str(runs_path),
                     "--out", str(tmp_path / "cal")]) == 2
    assert "axle_count = 3" in capsys.readouterr().err


def test_example_calibrates_the_partly_fixed_line(tmp_path):
    # problems/calibration: the committed records of runs.toml on partly_fixed.toml
    problem_path = PROBLEMS / "calibration" / "partly_fixed.toml"
    problem = bwim.load_problem(problem_path)
    k = problem.bridge.support_rotational_stiffness[0]
    assert 0.5 * EI / L <= k <= 2 * EI / L
    out = tmp_path / "IL.csv"
    assert cli.main(["calibrate", str(problem_path), "--runs",
                     str(PROBLEMS / "calibration" / "runs.toml"), "--out", str(tmp_path)]) == 0
    il = from_csv(out, n_sensors=3)
    truth = spring_supported_line(X_DENSE, problem.sensor_positions, k)
    err = 100 * np.max(np.abs(il(X_DENSE) - truth), axis=0) / truth.max(axis=0)
    assert np.all(err < 2.0), err
    report = json.loads(out.with_suffix(".json").read_text())
    assert min(report["difference_from_closed_form_percent_of_peak"]) > 15.0
