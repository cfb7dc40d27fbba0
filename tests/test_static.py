"""Method I (Eqs. 3.56-3.59): constant axle weights by Ipopt and sqpmethod.

Truths not computed by the estimator: moments superposed here from the printed Eq. 3.56,
numpy.linalg.lstsq of the same least-squares problem, and bounds made active on purpose.
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import bwim
from bwim import SolveError
from bwim.estimators import static
from bwim.estimators.static import identify_static
from bwim.influence import closed_form_values
from bwim.scoring import weight_error_percent
from bwim.record import Record
from factories import with_passage

PROBLEMS = Path(__file__).resolve().parent.parent / "problems"
REF = bwim.load_problem(PROBLEMS / "reference.toml")
P3 = bwim.load_problem(PROBLEMS / "static_3axle.toml")
P5 = bwim.load_problem(PROBLEMS / "static_5axle.toml")
CASES = {
    "2-axle": (REF, np.array([110.0e3, 93.0e3])),
    "3-axle": (P3, np.array([60.0e3, 95.0e3, 95.0e3])),
    "5-axle": (P5, np.array([55.0e3, 80.0e3, 80.0e3, 72.0e3, 72.0e3])),
}
SOLVERS = ["ipopt", "sqpmethod"]


def influence_rows(problem, t):
    """(NT, k, n): IL_j(x_i(t)) from the printed Eq. 3.56, axle i at v (t - t_entry) - offset_i."""
    (v,) = problem.passages
    off = np.asarray(v.axle_offsets)
    x = v.speed * (np.asarray(t)[:, None] - v.entry_time) - off[None, :]
    return np.stack([closed_form_values(x[:, i], problem.bridge.span, problem.sensor_positions)
                     for i in range(off.size)], axis=-1)


def synthetic(problem, weights, rate=500.0, noise=0.0, seed=0):
    """A record of the crossing with constant weights (Eq. 3.57), optional white noise [N m]."""
    (v,) = problem.passages
    t = v.entry_time - 0.05 + np.arange(0.0, v.crossing_duration(problem.bridge.span) + 0.15, 1.0 / rate)
    a = influence_rows(problem, t)
    z = a @ np.asarray(weights, dtype=float)
    if noise:
        z = z + noise * np.std(z, axis=0) * np.random.default_rng(seed).standard_normal(z.shape)
    return Record(t=t, measured_moments=z, sensor_positions=np.array(problem.sensor_positions)), a


def lstsq(a, z, b=None):
    """min sum_t (z_t - A_t N)^T B (z_t - A_t N) by numpy.linalg.lstsq on the whitened rows."""
    nt, k, n = a.shape
    w = np.eye(k) if b is None else np.linalg.cholesky(b).T      # B = W^T W
    rows = np.einsum("jl,tln->tjn", w, a).reshape(nt * k, n)
    rhs = np.einsum("jl,tl->tj", w, z).ravel()
    return np.linalg.lstsq(rows, rhs, rcond=None)[0]


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("case", list(CASES))
def test_noise_free_weights_are_recovered_to_1e_6(case, solver):
    problem, weights = CASES[case]
    record, _ = synthetic(problem, weights)
    est = identify_static(problem, record, solver=solver)
    assert est.solver_status == "Solve_Succeeded"
    np.testing.assert_allclose(est.axle_weights, weights, rtol=1e-6)
    assert est.gross_weight == pytest.approx(weights.sum(), rel=1e-6)
    assert est.iterations >= 1 and est.time_s > 0


@pytest.mark.parametrize("solver", SOLVERS)
def test_solution_equals_lstsq_when_no_bound_is_active(solver):
    problem, weights = CASES["3-axle"]
    record, a = synthetic(problem, weights, noise=0.05, seed=3)
    m = np.random.default_rng(4).standard_normal((3, 3))
    b = m @ m.T + 3 * np.eye(3)                                  # a non-diagonal SPD weight B
    for bw in (None, b):
        expected = lstsq(a, record.measured_moments, bw)
        assert np.all(expected > 0) and np.all(expected < problem.identification.weight_cap)
        est = identify_static(problem, record, solver=solver, weights=bw)
        np.testing.assert_allclose(est.axle_weights, expected, rtol=1e-6)
        assert est.info["active_bounds"] == [None, None, None]
    # the weighting matters: B changes the answer of a noisy record
    assert not np.allclose(lstsq(a, record.measured_moments, b), lstsq(a, record.measured_moments), rtol=1e-6)


@pytest.mark.parametrize("solver", SOLVERS)
def test_weight_sits_on_the_lower_bound_when_the_free_optimum_is_negative(solver):
    record, a = synthetic(REF, [90.0e3, -20.0e3], noise=0.02, seed=5)
    z = record.measured_moments
    assert lstsq(a, z)[1] < 0                                    # the unbounded answer is infeasible
    expected_front = lstsq(a[:, :, :1], z)[0]                     # optimum with N_2 fixed at 0
    est = identify_static(REF, record, solver=solver)
    assert est.axle_weights[1] == pytest.approx(0.0, abs=1e-6 * expected_front)
    assert est.axle_weights[1] >= 0.0
    assert est.axle_weights[0] == pytest.approx(expected_front, rel=1e-6)
    assert est.info["active_bounds"] == [None, "lower"]


@pytest.mark.parametrize("solver", SOLVERS)
def test_weight_sits_on_a_given_upper_bound(solver):
    cap = 80.0e3
    record, a = synthetic(REF, [110.0e3, 60.0e3], noise=0.02, seed=6)
    z = record.measured_moments
    expected_rear = lstsq(a[:, :, 1:], z - a[:, :, 0] * cap)[0]  # optimum with N_1 fixed at the cap
    # KKT: at (cap, expected_rear) the misfit still falls as N_1 grows, so the bound is active
    grad_front = -2 * np.sum(a[:, :, 0] * (z - a[:, :, 0] * cap - a[:, :, 1] * expected_rear))
    assert grad_front < 0 and 0 < expected_rear < 2e5
    est = identify_static(REF, record, solver=solver, bounds=(0.0, [cap, 2e5]))
    assert est.axle_weights[0] == pytest.approx(cap, rel=1e-9)
    assert est.axle_weights[1] == pytest.approx(expected_rear, rel=1e-6)
    assert est.info["active_bounds"] == ["upper", None]


def test_user_influence_line_file_gives_the_weights_of_its_closed_form(tmp_path):
    problem, weights = CASES["2-axle"]
    record, _ = synthetic(problem, weights, noise=0.05, seed=7)
    x = np.unique(np.concatenate([np.linspace(0, 30, 31), problem.sensor_positions]))
    il = closed_form_values(x, 30.0, problem.sensor_positions)
    header = "x," + ",".join(f"IL_{j + 1}" for j in range(3))
    np.savetxt(tmp_path / "il.csv", np.column_stack([x, il]), delimiter=",", header=header,
               comments="", fmt="%.17g")
    from_file = identify_static(problem, record, influence_lines=str(tmp_path / "il.csv"))
    closed = identify_static(problem, record, influence_lines="closed-form")
    fe = identify_static(problem, record)
    np.testing.assert_allclose(from_file.axle_weights, closed.axle_weights, rtol=1e-9)
    np.testing.assert_allclose(fe.axle_weights, closed.axle_weights, rtol=1e-7)
    assert from_file.info["influence_lines"] == str(tmp_path / "il.csv")


def test_one_built_solver_serves_many_records_of_the_same_length():
    static.SOLVER_CACHE.clear()
    problem, weights = CASES["2-axle"]
    first = identify_static(problem, synthetic(problem, weights)[0])
    assert first.info["solver_cached"] is False
    # other weights, sensors and entry time (same counts, same length): data only, no rebuild
    other = replace(with_passage(problem, entry_time=0.4), sensor_positions=(5.0, 12.0, 25.0))
    rec = synthetic(other, [70.0e3, 120.0e3])[0]
    assert rec.n_samples == first.t.size
    again = identify_static(other, rec)
    assert again.info["solver_cached"] is True
    np.testing.assert_allclose(again.axle_weights, [70.0e3, 120.0e3], rtol=1e-6)
    longer = identify_static(problem, synthetic(problem, weights, rate=600.0)[0])
    assert longer.info["solver_cached"] is False


def test_record_at_another_sampling_rate_and_entry_time():
    problem = with_passage(REF, entry_time=0.37)
    record, _ = synthetic(problem, [100.0e3, 80.0e3], rate=137.0)
    est = identify_static(problem, record)
    np.testing.assert_allclose(est.axle_weights, [100.0e3, 80.0e3], rtol=1e-6)
    np.testing.assert_allclose(est.fitted_moments, record.measured_moments, rtol=0,
                               atol=1e-6 * np.abs(record.measured_moments).max())


def test_api_identify_dispatches_to_method_one():
    problem, weights = CASES["5-axle"]
    est = bwim.identify(problem, synthetic(problem, weights)[0], method="static", solver="sqpmethod")
    assert est.method == "static" and est.solver == "sqpmethod" and est.loads is None
    np.testing.assert_allclose(est.axle_weights, weights, rtol=1e-6)


@pytest.mark.parametrize("solver, options", [("ipopt", {"ipopt.max_iter": 1}),
                                             ("sqpmethod", {"max_iter": 0})])
def test_failed_solve_raises_solve_error_with_the_solver_status(solver, options):
    record, _ = synthetic(REF, [100.0e3, 80.0e3])
    with pytest.raises(SolveError, match="Maximum_Iterations_Exceeded") as err:
        identify_static(REF, record, solver=solver, solver_options=options)
    assert err.value.status == "Maximum_Iterations_Exceeded"


def _bad_inputs():
    ok, _ = synthetic(REF, [100.0e3, 80.0e3])
    two = Record(t=ok.t, measured_moments=ok.measured_moments[:, :2], sensor_positions=ok.sensor_positions[:2])
    early = Record(t=np.linspace(-2.0, -1.0, 50), measured_moments=np.zeros((50, 3)),
                   sensor_positions=ok.sensor_positions)
    nan = Record(t=ok.t, measured_moments=np.where(ok.t[:, None] > 1, np.nan, ok.measured_moments),
                 sensor_positions=ok.sensor_positions)
    return [
        ({"solver": "fmincon"}, ok, "solver must be one of ipopt, sqpmethod"),
        ({"weights": [[1, 2], [2, 1]]}, ok, r"weights \(B\) must be a \(3, 3\)"),
        ({"weights": [[1, 0.5, 0], [0, 1, 0], [0, 0, 1]]}, ok, "symmetric"),
        ({"weights": np.diag([1.0, -1.0, 1.0])}, ok, "positive definite"),
        ({"bounds": (1e5, 0.0)}, ok, "axle 1 has lower"),
        ({"bounds": (0.0, [1e5, 1e5, 1e5])}, ok, "upper must be a number or 2 values"),
        ({"bounds": 5.0}, ok, "pair"),
        ({"influence_lines": 42}, ok, "influence_lines must be"),
        ({}, two, r"shape \(\d+, 3\)"),
        ({}, early, "axle 1 is never on the span"),
        ({}, nan, "record.measured_moments must be finite"),
    ]


def test_problem_solver_that_is_not_a_method_one_solver_is_named():
    # refused as the [identification] table is read, before any identification
    with pytest.raises(ValueError, match="identification.solver = 'hpipm' is not a Method I solver"):
        replace(REF, identification=replace(REF.identification, solver="hpipm"))
    est = identify_static(replace(REF, identification=replace(REF.identification, solver="sqpmethod")),
                          synthetic(REF, [1e5, 1e5])[0])
    assert est.solver == "sqpmethod"


@pytest.mark.parametrize("kwargs, record, message", _bad_inputs())
def test_bad_input_raises_value_error_before_any_solve(monkeypatch, kwargs, record, message):
    def no_build(*a, **k):
        raise AssertionError("a solver was built for bad input")

    monkeypatch.setattr(static, "build_solver", no_build)
    with pytest.raises(ValueError, match=message):
        identify_static(REF, record, **kwargs)


# ---------------------------------------------------------------- on the forward model's records
@pytest.fixture(scope="module")
def reference_record():
    return bwim.simulate(REF)


@pytest.mark.parametrize("solver", SOLVERS)
def test_reference_crossing_gross_within_1_percent_axles_within_2_percent(reference_record, solver):
    est = identify_static(REF, reference_record, solver=solver)
    err = weight_error_percent(est.axle_weights, reference_record.static_axle_loads)
    assert np.all(np.abs(err[:-1]) < 2.0), err
    assert abs(err[-1]) < 1.0, err


def test_noisy_reference_mean_gross_error_below_1_percent_over_20_seeds(reference_record):
    from bwim.model.measurement import add_noise

    truth = reference_record.static_axle_loads
    errors = []
    for seed in range(1, 21):
        noisy = replace(reference_record, measured_moments=add_noise(reference_record.moments, 0.05, seed))
        errors.append(weight_error_percent(identify_static(REF, noisy).axle_weights, truth)[-1])
    errors = np.array(errors)
    assert np.ptp(errors) > 0                                   # the seeds do differ
    assert np.mean(np.abs(errors)) < 1.0, errors


def test_three_axle_forces_crossing_gross_within_1_percent():
    record = bwim.simulate(P3)
    est = identify_static(P3, record)
    assert abs(weight_error_percent(est.axle_weights, P3.static_axle_loads)[-1]) < 1.0


@pytest.mark.parametrize("solver", SOLVERS)
def test_every_axle_of_a_two_vehicle_event_is_an_unknown(solver):
    event = bwim.load_problem(PROBLEMS / "event_two_trucks.toml")
    weights = event.static_axle_loads                            # 5 + 2 axles
    t0, t1 = event.time_on_bridge
    t = np.arange(t0 - 0.05, t1 + 0.1, 1.0 / 500.0)
    z = np.zeros((t.size, 3))
    i = 0
    for p in event.passages:                                     # Eq. 3.57, vehicle by vehicle
        for off in p.axle_offsets:
            x = p.speed * (t - p.entry_time) - off
            z += weights[i] * closed_form_values(x, event.bridge.span, event.sensor_positions)
            i += 1
    assert i == event.n_axles == 7
    record = Record(t=t, measured_moments=z, sensor_positions=np.array(event.sensor_positions))
    est = identify_static(event, record, solver=solver)
    np.testing.assert_allclose(est.axle_weights, weights, rtol=1e-6)
