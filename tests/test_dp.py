"""Method II: Tikhonov DP, USC and the choice of lambda (bwim.estimators.dp, Eqs. 3.72-3.88)."""
from functools import lru_cache
from pathlib import Path
import json
import math
import tomllib

import numpy as np
import pytest

from bwim.model.bridge import BridgeParameters
from bwim.estimate import SolveError
from bwim.estimators import dp as D
from bwim.scoring import load_error_percent
from bwim.problem import problem_from_dict
from bwim.record import Record
from bwim.model.statespace import StateSpaceModel, loads_at_samples, model_for_problem, record_stages

from factories import geometry_problem

ROOT = Path(__file__).resolve().parent.parent
SMALL = BridgeParameters(span=20.0, flexural_rigidity=1.274916e11, mass_per_length=12000.0,
                         damping_ratio=0.02, elements=8)
SENSORS = [5.0, 10.0, 14.0]


def small_case(offsets, n=100, h=0.01, speed=15.0, noise=0.02, seed=0, modes=0, coordinates="nodal"):
    model = StateSpaceModel(SMALL, SENSORS, h, modes=modes, coordinates=coordinates)
    t = np.arange(n) * h
    st = model.stages(speed * t[:, None] - np.asarray(offsets)[None, :])
    loads = 1e5 * (1 + 0.2 * np.sin(2 * np.pi * 3 * t))[:, None] * np.linspace(1.0, 1.5, len(offsets))
    z, _ = st.simulate(loads)
    rng = np.random.default_rng(seed)
    z = z + noise * z.std(axis=0) * rng.standard_normal(z.shape)
    return model, st, z


_PHI = {}


def impulse_response_matrix(st):
    """Phi by simulating a unit load at each (sample, active axle): independent of the DP and of
    D.stacked_system.  Cached per case (the cases are rebuilt identically)."""
    key = (st.positions.tobytes(), st.F.tobytes())
    if key in _PHI:
        return _PHI[key]
    cols = []
    for j, i in np.argwhere(st.active):
        p = np.zeros(st.active.shape)
        p[j, i] = 1.0
        z, _ = st.simulate(p)
        cols.append(z.reshape(-1))
    _PHI[key] = np.array(cols).T
    return _PHI[key]


def dense_tikhonov(Phi, z, rho, g, penalty=None):
    """argmin ||z - Phi p||^2 + rho p^T W p (W = I or a given matrix), normal equations."""
    A = Phi / g
    W = np.eye(Phi.shape[1]) if penalty is None else penalty
    M = A.T @ A + rho / g**2 * W
    return np.linalg.solve(M, A.T @ (z.reshape(-1) / g)), A, M


def time_average_projection(active):
    cols = np.argwhere(active)
    Pi = np.zeros((len(cols), len(cols)))
    for i in range(active.shape[1]):
        sel = cols[:, 1] == i
        Pi[np.ix_(sel, sel)] = 1.0 / sel.sum()
    return Pi


# ------------------------------------------------------------------ the recursion is exact
CASES = [((0.0, 3.0), 0, "nodal"), ((0.0, 3.0, 5.5), 0, "nodal"),
         ((0.0, 3.0, 5.5), 0, "modal"), ((0.0, 3.0), 5, "modal")]


@pytest.mark.parametrize("offsets, modes, coordinates", CASES,
                         ids=["2 axles", "3 axles", "3 axles all modes", "2 axles 5 modes"])
@pytest.mark.parametrize("lam", [1e-3, 1e-1, 10.0])
def test_dp_equals_the_dense_stacked_least_squares_solution(offsets, modes, coordinates, lam):
    model, st, z = small_case(offsets, modes=modes, coordinates=coordinates)
    Phi = impulse_response_matrix(st)
    np.testing.assert_allclose(D.stacked_system(st), Phi, rtol=1e-10, atol=1e-12 * np.abs(Phi).max())
    rho = model.load_penalty(lam)
    dense, *_ = dense_tikhonov(Phi, z, rho, model.moment_scale)
    loads, fitted, _ = D.TikhonovDP(st, rho, model.moment_scale).solve(z)
    assert np.all(np.isnan(loads[~st.active]))
    got = loads[st.active]
    assert np.linalg.norm(got - dense) <= 1e-8 * np.linalg.norm(dense)
    np.testing.assert_allclose(fitted.reshape(-1), Phi @ dense, rtol=0, atol=1e-8 * np.abs(z).max())
    lstsq = D.solve_dense(Phi, z, rho, model.moment_scale)
    assert np.linalg.norm(lstsq - dense) <= 1e-8 * np.linalg.norm(dense)


@pytest.mark.parametrize("lam, coordinates", [(1e-3, "nodal"), (1.0, "nodal"), (1e-2, "modal")])
def test_influence_trace_matches_the_dense_hat_matrix(lam, coordinates):
    model, st, z = small_case((0.0, 3.0, 5.5), coordinates=coordinates)
    Phi = impulse_response_matrix(st)
    rho = model.load_penalty(lam)
    _, A, M = dense_tikhonov(Phi, z, rho, model.moment_scale)
    dp = D.TikhonovDP(st, rho, model.moment_scale)
    assert dp.influence_trace() == pytest.approx(np.trace(A @ np.linalg.solve(M, A.T)), rel=1e-9)
    # converged USC: the penalty acts on (I - Pi) P only
    W = np.eye(Phi.shape[1]) - time_average_projection(st.active)
    p_usc, A, M_usc = dense_tikhonov(Phi, z, rho, model.moment_scale, penalty=W)
    point = D.evaluate_lambda(model, st, z, lam, usc_fixed_point=True)
    assert point.trace == pytest.approx(np.trace(A @ np.linalg.solve(M_usc, A.T)), rel=1e-9)
    resid = np.linalg.norm(z.reshape(-1) - Phi @ p_usc)
    assert point.residual_norm == pytest.approx(resid, rel=1e-9)
    assert point.solution_norm == pytest.approx(np.linalg.norm(W @ p_usc), rel=1e-8)


@pytest.mark.parametrize("lam", [1e-3, 1e-1, 10.0])
def test_usc_converges_to_the_dense_fixed_point(lam):
    """Figure 3.7's fixed point minimises ||Z - Phi P||^2 + rho ||(I - Pi) P||^2."""
    model, st, z = small_case((0.0, 3.0, 5.5))
    Phi = impulse_response_matrix(st)
    rho = model.load_penalty(lam)
    W = np.eye(Phi.shape[1]) - time_average_projection(st.active)
    p_fixed, *_ = dense_tikhonov(Phi, z, rho, model.moment_scale, penalty=W)
    dp = D.TikhonovDP(st, rho, model.moment_scale)
    loads, _, rep = D.updated_static_component(dp, z, tolerance=1e-12, acceleration="anderson")
    assert rep["converged"] and rep["iterations"] <= 8
    assert np.linalg.norm(loads[st.active] - p_fixed) <= 1e-8 * np.linalg.norm(p_fixed)
    plain, _, rep_plain = D.updated_static_component(dp, z, tolerance=1e-10, max_iterations=50,
                                                     acceleration="none")
    # the plain iteration heads for the same point, more slowly
    assert rep_plain["iterations"] > rep["iterations"]
    assert rep_plain["deltas"][-1] < rep_plain["deltas"][0]


def test_usc_that_does_not_converge_raises_solve_error():
    model, st, z = small_case((0.0, 3.0))
    prob = geometry_problem(SMALL, SENSORS, [3.0], 15.0)
    rec = Record(t=np.arange(100) * 0.01, measured_moments=z, sensor_positions=np.array(SENSORS))
    with pytest.raises(SolveError, match="USC"):
        D.identify_dp(prob, rec, usc=True, regularization=10.0, usc_max_iterations=2,
                      usc_acceleration="none", usc_tolerance=1e-14)


# ------------------------------------------------------------------ same-model recovery
def test_loads_from_the_same_discrete_model_come_back_within_one_percent():
    bridge = BridgeParameters(30.0, 1.274916e11, 12000.0, 0.02, 12)
    prob = geometry_problem(bridge, [7.5, 15.0, 22.5], [4.26], 20.0, sampling_rate=200.0)
    h = 0.005
    t = np.arange(int(2.2 / h)) * h   # the rear axle leaves at 1.71 s: a free-vibration tail
    model = model_for_problem(prob, h)
    st = record_stages(prob, Record(t=t, measured_moments=np.zeros((t.size, 3)),
                                      sensor_positions=np.array(prob.sensor_positions)), model)
    truth = np.column_stack([80e3 * (1 + 0.08 * np.sin(2 * np.pi * 2.5 * t) + 0.04 * np.sin(2 * np.pi * 11 * t)),
                             120e3 * (1 - 0.06 * np.sin(2 * np.pi * 3.1 * t + 1.0))])
    z, _ = st.simulate(truth)
    rec = Record(t=t, measured_moments=z, sensor_positions=np.array(prob.sensor_positions))
    est = D.identify_dp(prob, rec, usc=True, regularization=1e-9)
    truth_on = np.where(st.active, truth, np.nan)
    assert np.all(load_error_percent(est.loads, truth_on) < 1.0)
    assert np.all(np.isnan(est.loads[~st.active]))
    np.testing.assert_allclose(est.axle_weights, D.axle_means(truth, st.active), rtol=1e-3)
    assert est.method == "dp-usc" and est.info["usc_converged"]


def test_loads_are_nan_off_the_span_and_weights_are_time_averages():
    model, st, z = small_case((0.0, 3.0))
    prob = geometry_problem(SMALL, SENSORS, [3.0], 15.0)
    rec = Record(t=np.arange(100) * 0.01, measured_moments=z, sensor_positions=np.array(SENSORS))
    est = D.identify_dp(prob, rec, usc=False, regularization=1e-2, load_position="start")
    pos = 15.0 * rec.t[:, None] - np.array([0.0, 3.0])[None, :]
    on = (pos > 0) & (pos < 20.0)
    np.testing.assert_array_equal(np.isfinite(est.loads), on)
    # Eq. 3.87 averages the interval loads P_j; the loads reported at the samples differ from them
    # by the interpolation only (half an end value in the sum)
    np.testing.assert_allclose(est.axle_weights, np.nanmean(est.loads, axis=0), rtol=1e-3)
    assert est.info["lambda"] == 1e-2 and est.info["lambda_selection"] == "given"


def test_lambda_is_scale_free_in_the_load_magnitude():
    model, st, z = small_case((0.0, 3.0))
    a = D.TikhonovDP(st, model.load_penalty(0.01), model.moment_scale).solve(z)[0]
    b = D.TikhonovDP(st, model.load_penalty(0.01), model.moment_scale).solve(1000 * z)[0]
    np.testing.assert_allclose(b[st.active], 1000 * a[st.active], rtol=1e-10)


# ------------------------------------------------------------------ choosing lambda
def test_lcurve_corner_is_found_at_the_maximum_curvature():
    t = np.linspace(-4, 4, 33)
    lams = 10.0**t
    # a smooth L: residual grows past lambda = 10^0.5, the solution norm falls before it
    res = 10 ** (0.5 * np.log10(1 + 10 ** (2 * (t - 0.5))))
    sol = 10 ** (0.5 * np.log10(1 + 10 ** (-2 * (t - 0.5))))
    corner, kappa = D.lcurve_corner(lams, res, sol)
    assert math.log10(corner) == pytest.approx(0.5, abs=0.05)
    assert np.argmax(kappa) in (np.argmin(np.abs(t - 0.5)) - 1, np.argmin(np.abs(t - 0.5)),
                                np.argmin(np.abs(t - 0.5)) + 1)


def two_axle_lambda_case():
    """A two-axle crossing of 160 samples with 2 % noise, its stages and a 15-point lambda grid."""
    bridge = BridgeParameters(20.0, 1.274916e11, 12000.0, 0.02, 8)
    prob = geometry_problem(bridge, SENSORS, [3.0], 15.0)
    h = 0.01
    t = np.arange(160) * h
    model = model_for_problem(prob, h)
    st = record_stages(prob, Record(t=t, measured_moments=np.zeros((t.size, 3)),
                                      sensor_positions=np.array(SENSORS)), model)
    truth = 1e5 * np.column_stack([1 + 0.1 * np.sin(2 * np.pi * 2 * t), 1.4 - 0.1 * np.sin(2 * np.pi * 2 * t)])
    z, _ = st.simulate(truth)
    z = z + 0.02 * z.std(axis=0) * np.random.default_rng(3).standard_normal(z.shape)
    rec = Record(t=t, measured_moments=z, sensor_positions=np.array(SENSORS))
    return prob, rec, model, st, z, truth, np.logspace(-6, 1, 15)


def test_gcv_lambda_is_close_to_the_best_lambda_of_the_grid():
    prob, rec, model, st, z, truth, grid = two_axle_lambda_case()
    truth_on = np.where(st.active, truth, np.nan)
    errs = [load_error_percent(D.identify_dp(prob, rec, usc=True, regularization=lam).loads,
                               truth_on).mean() for lam in grid]
    est = D.identify_dp(prob, rec, usc=True, regularization="gcv", lambda_grid=grid)
    assert est.info["lambda"] in grid and est.info["lambda_selection"] == "gcv"
    assert load_error_percent(est.loads, truth_on).mean() <= 1.5 * min(errs)


def test_lcurve_lambda_is_the_corner_of_the_dense_usc_l_curve():
    # the L-curve computed independently of the DP: the USC fixed point of every lambda from the
    # dense system (impulse responses, normal equations with the seminorm ||(I - Pi) P||), and
    # its maximum curvature by finite differences on the grid (not lcurve_corner's splines)
    prob, rec, model, st, z, truth, grid = two_axle_lambda_case()
    Phi = impulse_response_matrix(st)
    dev = np.eye(Phi.shape[1]) - time_average_projection(st.active)
    res, sol = [], []
    for lam in grid:
        p, *_ = dense_tikhonov(Phi, z, model.load_penalty(lam), model.moment_scale, penalty=dev)
        res.append(np.linalg.norm(z.reshape(-1) - Phi @ p))
        sol.append(np.linalg.norm(dev @ p))
    t, x, y = np.log10(grid), np.log10(res), np.log10(sol)
    x1, y1 = np.gradient(x, t), np.gradient(y, t)
    x2, y2 = np.gradient(x1, t), np.gradient(y1, t)
    curvature = (x1 * y2 - x2 * y1) / (x1**2 + y1**2) ** 1.5
    corner = t[np.argmax(curvature)]
    assert 0 < np.argmax(curvature) < grid.size - 1          # a corner inside the grid

    lc = D.identify_dp(prob, rec, usc=True, regularization="lcurve", lambda_grid=grid)
    assert lc.info["lambda_selection"] == "lcurve"
    np.testing.assert_allclose(lc.info["residual_norms_Nm"], res, rtol=1e-8)
    np.testing.assert_allclose(lc.info["solution_norms_N"], sol, rtol=1e-8)
    assert abs(math.log10(lc.info["lambda"]) - corner) <= t[1] - t[0]   # within one grid step


# ------------------------------------------------------------------ bad input
@pytest.mark.parametrize("kwargs, match", [
    ({"regularization": "best"}, "regularization"),
    ({"regularization": -1.0}, "regularization"),
    ({"modes": -2}, "modes"),
    ({"lambda_grid": [1e-3, 1e-2]}, "lambda_grid"),
    ({"usc_max_iterations": 0}, "usc_max_iterations"),
    ({"load_position": "end"}, "load_position"),
])
def test_bad_settings_raise_value_errors_naming_the_field(kwargs, match):
    _, _, z = small_case((0.0, 3.0))
    prob = geometry_problem(SMALL, SENSORS, [3.0], 15.0)
    rec = Record(t=np.arange(100) * 0.01, measured_moments=z, sensor_positions=np.array(SENSORS))
    with pytest.raises(ValueError, match=match):
        D.identify_dp(prob, rec, **kwargs)


def test_bad_records_raise_value_errors():
    _, _, z = small_case((0.0, 3.0))
    prob = geometry_problem(SMALL, SENSORS, [3.0], 15.0)
    t = np.arange(100) * 0.01
    t_bad = t.copy()
    t_bad[50:] += 0.003
    with pytest.raises(ValueError, match="uniformly sampled"):
        D.identify_dp(prob, Record(t=t_bad, measured_moments=z, sensor_positions=np.array(SENSORS)))
    with pytest.raises(ValueError, match="measured_moments"):
        D.identify_dp(prob, Record(t=t, measured_moments=z[:, :2], sensor_positions=np.array(SENSORS[:2])))
    late = geometry_problem(SMALL, SENSORS, [3.0], 15.0)
    with pytest.raises(ValueError, match="never on the span"):
        D.identify_dp(late, Record(t=t - 10.0, measured_moments=z, sensor_positions=np.array(SENSORS)))


# ------------------------------------------------------------------ the forward model's records
def problem_variant(path, **changes):
    """A problem file with some keys changed: changes = {"section.key": value}."""
    path = ROOT / path
    data = tomllib.loads(path.read_text())
    for dotted, value in changes.items():
        sec, key = dotted.split(".")
        data.setdefault(sec, {})[key] = value
    return problem_from_dict(data, source=path)


@lru_cache(maxsize=None)
def simulated(path, **changes):
    import bwim.api as api

    problem = problem_variant(path, **changes)
    return problem, api.simulate(problem)


def constant_baseline(record, loads):
    held = np.where(np.isfinite(loads), record.static_axle_loads[None, :], np.nan)
    return load_error_percent(held, record.axle_forces)


def weight_errors(est, record):
    return 100 * (est.axle_weights / record.static_axle_loads - 1)


def test_two_moving_forces_usc_beats_plain_dp_and_the_constant_baseline(capsys):
    """Issue 4's 40 m benchmark: load errors (Eq. 3.86) at 0, 1 and 5 % noise at the GCV lambda."""
    rows = {}
    for noise in (0.0, 0.01, 0.05):
        problem, record = simulated("problems/two_moving_forces.toml", **{"measurement.noise_level": noise})
        usc = D.identify_dp(problem, record, usc=True, regularization="gcv", modes=10)
        plain = D.identify_dp(problem, record, usc=False, regularization="gcv", modes=10)
        rows[noise] = (load_error_percent(usc.loads, record.axle_forces),
                       load_error_percent(plain.loads, record.axle_forces),
                       constant_baseline(record, usc.loads), usc.info["lambda"])
    with capsys.disabled():
        for noise, (u, p, b, lam) in rows.items():
            print(f"\n  two forces, noise {noise:.0%}: DP+USC {np.round(u, 2)} (lambda {lam:.3g}), "
                  f"DP {np.round(p, 2)}, constant {np.round(b, 2)} [%]")
    u, p, b, _ = rows[0.05]
    assert np.all(u < 0.5 * p)          # USC far better than plain DP
    assert np.all(u < 0.97 * b)         # and better than holding the static values
    u1, _, b1, _ = rows[0.01]
    assert np.all(u1 < 0.8 * b1)        # with 1 % noise by a clear margin


def test_two_forces_at_5_percent_noise_no_lambda_gives_usc_a_clear_margin_though_the_record_allows_one():
    """Why the benchmark's 5 % line holds only narrowly (scripts/two_forces_bound.py, 6 seeds).

    Zero-order Tikhonov on the dynamic part is the Bayes estimate under a white prior: neither
    DP+USC at any lambda nor the dense white-prior posterior with each sensor's true noise variance
    gets below ~0.85 of the constant baseline, while a prior that knows the loads' spectrum gets
    below 0.3 of it from the same record."""
    problem, record = simulated("problems/two_moving_forces.toml", **{"measurement.noise_level": 0.05})
    truth = record.axle_forces
    base = constant_baseline(record, truth)
    usc = [load_error_percent(D.identify_dp(problem, record, usc=True, regularization=lam, modes=10).loads, truth)
           for lam in np.logspace(-3, 0, 10)]
    assert min(np.mean(e / base) for e in usc) > 0.85

    model = model_for_problem(problem, record.t[1] - record.t[0], modes=10)
    st = record_stages(problem, record, model)
    Phi = D.stacked_system(st)
    cells = np.argwhere(st.active)
    axle, t_mid = cells[:, 1], record.t[cells[:, 0]] + model.h / 2
    B = (axle[:, None] == np.arange(2)[None, :]).astype(float)
    noise_var = np.tile((record.measured_moments - record.moments).var(axis=0), record.t.size)

    def posterior_error(C):
        P = np.full(st.active.shape, np.nan)
        P[st.active] = D.gaussian_prior_loads(Phi, record.measured_moments, noise_var, C, B)
        return load_error_percent(loads_at_samples(P, st.active), truth)

    white = [posterior_error(v * np.eye(len(cells))) for v in (3e5, 1e6, 3e6, 1e7)]
    assert min(np.mean(e / base) for e in white) > 0.85
    spectral = posterior_error(D.harmonic_prior_covariance(problem.passages[0].forces, t_mid, axle) + 1e-6 * np.eye(len(cells)))
    assert np.all(spectral < 0.3 * base)


def test_gaussian_prior_loads_with_a_white_prior_is_the_usc_fixed_point():
    # the Bayes form of USC: flat prior on the static part, N(0, s^2/rho I) on the rest, equal
    # noise s^2; the same loads as the DP's USC fixed point (an independent formulation)
    model, st, z = small_case((0.0, 3.0))
    Phi = D.stacked_system(st)
    rho = model.load_penalty(1e-2)
    dp = D.TikhonovDP(st, rho, model.moment_scale)
    loads, _, rep = D.updated_static_component(dp, z, tolerance=1e-13)
    cells = np.argwhere(st.active)
    B = (cells[:, 1][:, None] == np.arange(2)[None, :]).astype(float)
    s2 = 7.0e6
    p = D.gaussian_prior_loads(Phi, z, s2, s2 / rho * np.eye(len(cells)), B)
    assert rep["converged"]
    np.testing.assert_allclose(p, loads[st.active], rtol=1e-8, atol=1e-8 * np.abs(p).max())


def test_reference_iso_a_usc_weights_hold_over_a_wide_lambda_band_and_gcv_beats_the_baseline():
    problem, record = simulated("problems/reference.toml", **{
        "road.profile": "ISO-A", "vehicle.speed": 20.0, "measurement.noise_level": 0.05,
        "measurement.sampling_rate": 200.0})
    band = [1e-4, 1e-3, 1e-2, 1e-1, 1.0]   # four decades
    for lam in band:
        usc = D.identify_dp(problem, record, usc=True, regularization=lam, modes=10)
        plain = D.identify_dp(problem, record, usc=False, regularization=lam, modes=10)
        assert np.all(np.abs(weight_errors(usc, record)) < 3.0), lam
        assert np.abs(weight_errors(plain, record)).max() > np.abs(weight_errors(usc, record)).max() + 2.0
    est = D.identify_dp(problem, record, usc=True, regularization="gcv", modes=10)
    assert np.all(load_error_percent(est.loads, record.axle_forces) < constant_baseline(record, est.loads))


def test_reference_iso_c_slow_gcv_load_error_is_at_most_three_quarters_of_the_baseline():
    problem, record = simulated("problems/reference.toml", **{
        "road.profile": "ISO-C", "vehicle.speed": 10.0, "measurement.noise_level": 0.05,
        "measurement.sampling_rate": 200.0})
    est = D.identify_dp(problem, record, usc=True, regularization="gcv", modes=10)
    err = load_error_percent(est.loads, record.axle_forces)
    assert np.all(err <= 0.75 * constant_baseline(record, est.loads))


def test_full_fe_and_modal_models_agree_on_a_simulated_record():
    problem, record = simulated("problems/reference.toml", **{
        "road.profile": "ISO-A", "vehicle.speed": 20.0, "measurement.noise_level": 0.05,
        "measurement.sampling_rate": 200.0})
    full = D.identify_dp(problem, record, usc=True, regularization=0.05, modes=0)
    nodal = D.identify_dp(problem, record, usc=True, regularization=0.05, modes=0, coordinates="nodal")
    np.testing.assert_allclose(full.loads, nodal.loads, rtol=1e-7, atol=1e-7 * np.nanmax(nodal.loads))
    modal = D.identify_dp(problem, record, usc=True, regularization=0.05, modes=10)
    assert full.info["n_states"] == 120 and modal.info["n_states"] == 20
    np.testing.assert_allclose(modal.axle_weights, full.axle_weights, rtol=2e-3)
    assert np.all(np.abs(load_error_percent(modal.loads, record.axle_forces)
                         - load_error_percent(full.loads, record.axle_forces)) < 0.5)


def test_identify_cli_writes_lambda_usc_iterations_and_load_errors(tmp_path):
    from bwim.cli import main

    problem_file = ROOT / "problems" / "two_moving_forces.toml"
    assert main(["simulate", str(problem_file), "--out", str(tmp_path)]) == 0
    assert main(["identify", str(problem_file), "--measurements", str(tmp_path / "measurements.csv"),
                 "--truth", str(tmp_path / "truth.csv"), "--method", "dp-usc", "--lambda", "0.05",
                 "--modes", "8", "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["method"] == "dp-usc" and summary["lambda"] == 0.05
    assert summary["usc_iterations"] >= 1 and summary["modes"] == 8
    assert len(summary["load_errors_percent"]) == 2 and all(e < 10 for e in summary["load_errors_percent"])
    header = (tmp_path / "loads.csv").read_text().splitlines()[0]
    assert header == "t,P_1,P_2"


def test_dense_prior_helpers_reject_mismatched_inputs():
    from bwim.model.vehicle import MovingForce

    forces = (MovingForce(offset=0.0, static=1e4, harmonics=((1e3, 5.0, 0.0),)),)
    with pytest.raises(ValueError, match="axle indices"):
        D.harmonic_prior_covariance(forces, [0.0, 0.1], [0, 1])
    with pytest.raises(ValueError, match="one length"):
        D.harmonic_prior_covariance(forces, [0.0, 0.1], [0])
    Phi = np.ones((4, 2))
    with pytest.raises(ValueError, match="rows"):
        D.gaussian_prior_loads(Phi, np.ones(3), 1.0, np.eye(2), np.ones((2, 1)))
    with pytest.raises(ValueError, match="noise_variance must be positive"):
        D.gaussian_prior_loads(Phi, np.ones(4), 0.0, np.eye(2), np.ones((2, 1)))


def test_harmonic_prior_covariance_matches_random_phase_draws():
    # f_a(t) = sum_k A_ak sin(w_k t + phi_ak + theta_k), theta_k uniform and shared by the forces:
    # the sample covariance of many draws tends to the closed form
    from bwim.model.vehicle import MovingForce

    forces = (MovingForce(offset=0.0, static=2e4, harmonics=((2e3, 5.0, 0.0), (1e3, 20.0, 0.3))),
              MovingForce(offset=4.0, static=2e4, harmonics=((-2e3, 5.0, 0.0), (1e3, 25.0, 0.0))))
    times = np.tile(np.linspace(0.0, 0.3, 7), 2)
    axle = np.repeat([0, 1], 7)
    C = D.harmonic_prior_covariance(forces, times, axle)
    rng = np.random.default_rng(3)
    freqs = sorted({f for force in forces for _, f, _ in force.harmonics})
    theta = dict(zip(freqs, rng.uniform(0, 2 * np.pi, (len(freqs), 40000))))
    draws = np.zeros((times.size, 40000))
    for j, (t, a) in enumerate(zip(times, axle)):
        for amp, f, ph in forces[a].harmonics:
            draws[j] += amp * np.sin(2 * np.pi * f * t + ph + theta[f])
    np.testing.assert_allclose(draws @ draws.T / draws.shape[1], C, atol=0.03 * np.abs(C).max())


# ------------------------------------------------------------------ the grid at once
def test_lambda_grid_with_an_initial_state_equals_the_dp():
    model, st, z = small_case((0.0, 3.0))
    x0 = 1e-3 * np.random.default_rng(3).standard_normal(st.n_states)
    grid = np.logspace(-4, 1, 5)
    fast = D.evaluate_lambda_grid(model, st, z, grid, usc_fixed_point=True, x0=x0)
    ref = [D.evaluate_lambda(model, st, z, lam, usc_fixed_point=True, x0=x0) for lam in grid]
    np.testing.assert_allclose([p.gcv for p in fast], [p.gcv for p in ref], rtol=1e-9)


def _usc_by_iteration(dp, z, tolerance, max_iterations):
    """Figure 3.7 as drawn, steps 3-5 recomputed every iteration (the previous formulation, kept as the reference)."""
    st, act = dp.stages, dp.stages.active
    loads, _, _ = dp.solve(z)
    c = D.axle_means(loads, act)
    for it in range(1, max_iterations + 1):
        p_s = np.where(act, c[None, :], np.nan)
        z_s, _ = st.simulate(p_s)
        p_d, fit_d, _ = dp.solve(z - z_s)
        new = p_s + p_d
        delta = np.linalg.norm(new[act] - loads[act]) / np.linalg.norm(new[act])
        loads = new
        if delta < tolerance:
            return loads, z_s + fit_d, it
        c = D.axle_means(loads, act)
    return loads, z_s + fit_d, it


def test_usc_from_unit_responses_equals_the_iteration_as_drawn():
    """The USC iterations from one solve per axle (the map is affine in c) give the loads, fit and
    iteration count of recomputing steps 3-5 at every iteration."""
    model, st, z = small_case((0.0, 3.0, 5.5))
    dp = D.TikhonovDP(st, model.load_penalty(0.3), model.moment_scale)
    loads, fitted, rep = D.updated_static_component(dp, z, tolerance=1e-10, max_iterations=400, acceleration="none")
    ref_loads, ref_fit, ref_it = _usc_by_iteration(dp, z, 1e-10, 400)
    assert rep["iterations"] == ref_it > 5
    np.testing.assert_allclose(loads[st.active], ref_loads[st.active], rtol=1e-11)
    np.testing.assert_allclose(fitted, ref_fit, rtol=1e-11, atol=1e-11 * np.abs(z).max())




# ------------------------------------------------------------------ the grid from the Gram matrix
@pytest.mark.parametrize("usc", [False, True], ids=["plain", "usc"])
@pytest.mark.parametrize("offsets, coordinates", [((0.0, 3.0), "nodal"), ((0.0, 3.0, 5.5), "modal")])
def test_lambda_grid_by_the_gram_tridiagonal_equals_the_dp_at_each_lambda(usc, offsets, coordinates):
    """GramTikhonov (one tridiagonal reduction of Phi^T Phi) gives evaluate_lambda's numbers (the DP,
    one lambda at a time) over 1e-6 .. 1e2, and so the same GCV choice."""
    model, st, z = small_case(offsets, coordinates=coordinates)
    grid = np.logspace(-6, 2, 9)
    fast = D.GramTikhonov(st, model.moment_scale, usc).points(model, z, grid)
    ref = [D.evaluate_lambda(model, st, z, lam, usc_fixed_point=usc) for lam in grid]
    for f in ("residual_norm", "solution_norm", "trace", "gcv"):
        np.testing.assert_allclose([getattr(p, f) for p in fast], [getattr(p, f) for p in ref], rtol=1e-10,
                                   err_msg=f)
    assert int(np.argmin([p.gcv for p in fast])) == int(np.argmin([p.gcv for p in ref]))


@pytest.mark.parametrize("blocks", [1, 3, 7, 50])
def test_causal_gram_equals_the_dense_product(blocks):
    """Phi^T Phi by blocks of samples, each from its first sample's rows on (cuts inside a sample's
    columns moved to its start), equals the plain product."""
    _, st, _ = small_case((0.0, 3.0, 5.5))
    Phi = impulse_response_matrix(st)
    G = D._causal_gram(Phi, st, blocks=blocks)
    ref = Phi.T @ Phi
    np.testing.assert_allclose(np.tril(G), np.tril(ref), atol=1e-13 * np.abs(ref).max())


def test_gram_solve_equals_the_dp_and_the_dense_solution():
    model, st, z = small_case((0.0, 3.0, 5.5), coordinates="modal")
    gram = D.GramTikhonov(st, model.moment_scale, False)
    Phi = impulse_response_matrix(st)
    other = st.simulate(np.where(st.active, 5e4, 0.0))[0]
    for lam in (1e-3, 0.3, 1e2):
        rho = model.load_penalty(lam)
        dp, gs = D.TikhonovDP(st, rho, model.moment_scale), gram.solver(rho)
        (a, fa, _), (b, fb, _) = dp.solve(z), gs.solve(z)
        dense, _, _ = dense_tikhonov(Phi, z, rho, model.moment_scale)
        scale = np.abs(dense).max()
        np.testing.assert_allclose(b[st.active], a[st.active], atol=1e-9 * scale)
        np.testing.assert_allclose(b[st.active], dense, atol=1e-9 * scale)
        np.testing.assert_allclose(fb, fa, atol=1e-9 * np.abs(fa).max())
        many = gs.solve_many([z, other])
        np.testing.assert_allclose(many[1][0][st.active], dp.solve(other)[0][st.active],
                                   atol=1e-9 * np.abs(many[1][0][st.active]).max())
    with pytest.raises(ValueError, match="no reference loads"):
        gs.solve(z, reference=np.zeros(st.active.shape))


def test_grid_factorisation_by_size(monkeypatch):
    """The Gram reduction while it fits in its byte limit, else None (the DP per lambda)."""
    model, st, _ = small_case((0.0, 3.0))
    g = model.moment_scale
    assert isinstance(D.grid_factorisation(st, g, True), D.GramTikhonov)
    monkeypatch.setattr(D, "GRAM_GRID_MAX_BYTES", 0)
    assert D.grid_factorisation(st, g, True) is None


@pytest.mark.parametrize("usc", [False, True], ids=["dp", "dp-usc"])
def test_identify_dp_on_the_gram_path_equals_the_dp_path(usc, monkeypatch):
    """With lambda chosen on the Gram path, the estimate comes from the same factorisation (no
    Riccati recursion) and equals the DP path's: lambda, GCV values, loads, fit and USC iterations."""
    model, st, z = small_case((0.0, 3.0, 5.5))
    prob = geometry_problem(SMALL, SENSORS, [3.0, 5.5], 15.0)
    rec = Record(t=np.arange(100) * 0.01, measured_moments=z, sensor_positions=np.array(SENSORS))
    grid = tuple(np.logspace(-4, 1, 7))
    riccati = D.TikhonovDP

    def no_riccati(*args, **kwargs):
        raise AssertionError("the Riccati recursion ran on the Gram path")

    monkeypatch.setattr(D, "TikhonovDP", no_riccati)
    fast = D.identify_dp(prob, rec, usc=usc, regularization="gcv", lambda_grid=grid, load_position="start")
    monkeypatch.setattr(D, "TikhonovDP", riccati)
    monkeypatch.setattr(D, "GRAM_GRID_MAX_BYTES", 0)
    ref = D.identify_dp(prob, rec, usc=usc, regularization="gcv", lambda_grid=grid, load_position="start")
    assert fast.lambda_selection.chosen == ref.lambda_selection.chosen
    np.testing.assert_allclose(fast.lambda_selection.gcv, ref.lambda_selection.gcv, rtol=1e-9)
    on = np.isfinite(ref.loads)
    np.testing.assert_array_equal(np.isfinite(fast.loads), on)
    np.testing.assert_allclose(fast.loads[on], ref.loads[on], atol=1e-9 * np.abs(ref.loads[on]).max())
    np.testing.assert_allclose(fast.fitted_moments, ref.fitted_moments, atol=1e-9 * np.abs(z).max())
    if usc:
        assert fast.usc.iterations == ref.usc.iterations and fast.usc.converged
