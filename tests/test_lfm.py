"""The latent-force-model Method II: its smoother is the dense Gaussian posterior, its
likelihood graph the filter's with an exact gradient, and it runs through bwim.identify and the CLI."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

import bwim
from bwim.estimators import dp as D
from bwim.estimators.lfm import kernels as KN, likelihood as LK, smoother as KS
from bwim.estimators.lfm.augmented import augmented_model
from lfm_checks import (assert_gradient_is_central_differences, assert_smoother_is_the_dense_posterior,
                        small_two_forces)

ROOT = Path(__file__).resolve().parent.parent
TWO = ROOT / "problems" / "two_moving_forces.toml"
PRIOR = KN.LoadPrior(("resonant", "matern52"), ((5.0, 0.05, 2000.0), (0.03, 800.0)))
BANDPASS = KN.LoadPrior(("bandpass", "resonant"), ((3.0, 0.1, 2500.0), (15.0, 0.2, 800.0)))
NOISE = np.array([3000.0, 4000.0, 3500.0])
SW = 1e6


@pytest.fixture(scope="module")
def small():
    return small_two_forces()


def test_van_loan_by_taylor_equals_scipy_and_the_stationary_identity():
    for kind, par in (("resonant", (12.0, 0.03, 0.7)), ("bandpass", (2.0, 0.2, 1.1)), ("matern32", (0.05, 1.3)),
                      ("matern52", (0.02, 0.4))):
        F, Lq, P = KN.component(kind, par)
        Ad, Qd = KN.van_loan(F, Lq, 0.005)
        At, Qt = KN.van_loan(F, Lq, 0.005, KN.squarings_for(2 * KN.drift_norm_bound(kind, par) * 0.005))
        assert np.allclose(At, Ad, rtol=0, atol=1e-13) and np.allclose(Qt, Qd, rtol=0, atol=1e-13 * np.abs(P).max())
        assert np.allclose(Ad, scipy.linalg.expm(F * 0.005), atol=1e-14)
        assert np.allclose(Qd, P - Ad @ P @ Ad.T, atol=1e-12 * np.abs(P).max())   # stationary P_inf
        assert np.allclose(F @ P + P @ F.T + Lq, 0, atol=1e-10 * np.abs(Lq).max())


def test_bandpass_kernel_is_the_rate_of_a_damped_mode_with_no_power_at_zero_frequency():
    """"bandpass" is u = x'/w of x'' + 2 zeta w x' + w^2 x = noise: its covariance is the closed form
    sigma^2 e^(-zeta w t) (cos w_d t - zeta / sqrt(1 - zeta^2) sin w_d t) and integrates to zero over
    all lags (its spectrum vanishes at 0 Hz), while "resonant" (u = x) has the + sign and power there."""
    f, zeta, sigma = 2.0, 0.2, 1500.0
    w = 2 * np.pi * f
    wd = w * np.sqrt(1 - zeta**2)
    t = np.linspace(0.0, 12.0, 24001)
    k_bp = KN.LoadPrior(("bandpass",), ((f, zeta, sigma),)).covariance(t)
    k_res = KN.LoadPrior(("resonant",), ((f, zeta, sigma),)).covariance(t)
    c = zeta / np.sqrt(1 - zeta**2)
    decay = sigma**2 * np.exp(-zeta * w * t)
    np.testing.assert_allclose(k_bp, decay * (np.cos(wd * t) - c * np.sin(wd * t)), atol=1e-9 * sigma**2)
    np.testing.assert_allclose(k_res, decay * (np.cos(wd * t) + c * np.sin(wd * t)), atol=1e-9 * sigma**2)
    # the spectrum at 0 Hz is 2 * integral_0^inf k: zero for the rate, 4 zeta sigma^2 / w for x
    S0_bp = 2 * scipy.integrate.trapezoid(k_bp, t)
    S0_res = 2 * scipy.integrate.trapezoid(k_res, t)
    assert abs(S0_bp) <= 1e-5 * sigma**2 / w         # the trapezoid rule's error; S0_res is 0.8 sigma^2 / w
    np.testing.assert_allclose(S0_res, 4 * zeta * sigma**2 / w, rtol=1e-6)


@pytest.mark.parametrize("prior", [PRIOR, BANDPASS], ids=["resonant+matern52", "bandpass+resonant"])
def test_smoother_equals_the_dense_gaussian_posterior(small, prior):
    _, rec, h, model, st = small
    am = augmented_model(st, h, [prior, prior], NOISE, SW, model.moment_scale, 2e4)
    z = rec.measured_moments
    # the same linear-Gaussian problem, dense: Z = Phi P + e, P = w + d, Cov d from the kernel k(tau)
    cells = np.argwhere(st.active)
    j, ax = cells[:, 0], cells[:, 1]
    kv = prior.covariance(np.arange(st.n_stages) * h)
    Cd = np.where(ax[:, None] == ax[None, :], kv[np.abs(j[:, None] - j[None, :])], 0.0)
    Phi, B, mean = assert_smoother_is_the_dense_posterior(am, st, z, Cd, ax, SW, NOISE)
    # and, the weights' prior being diffuse, DP's dense posterior with a flat prior on them
    flat = D.gaussian_prior_loads(Phi, z, np.tile(NOISE**2, st.n_stages), Cd, B)
    assert np.abs(flat - mean).max() <= 1e-5 * np.abs(mean).max()


@pytest.mark.parametrize("kinds", [("resonant", "resonant"), ("bandpass", "resonant")], ids="+".join)
def test_likelihood_graph_equals_the_filter_and_its_gradient_finite_differences(small, kinds):
    _, rec, h, model, st = small
    g, L0 = model.moment_scale, 2e4
    comps = ((5.0, 0.05, 2000.0), (15.0, 0.2, 800.0))
    prior = KN.LoadPrior(kinds, comps)
    am = augmented_model(st, h, [prior, prior], NOISE, SW, g, L0)
    z = rec.measured_moments / am.moment_unit
    f = KS.kalman_filter(am.A, am.C, am.Qp, am.R, z, am.x0, am.P0)
    structure = LK.LFMStructure(kinds, 2, 3, True)
    graph = LK.likelihood_graph(structure, st.n_states, st.n_stages, h, 4, True)
    p = graph.pack(np.column_stack(st.F_blocks), st.Q / g, st.G, st.D / g, z, SW / L0)
    theta = np.log([5.0, 0.05, 2000 / L0, 15.0, 0.2, 800 / L0] + list(NOISE / (g * L0)))
    assert abs(float(graph.loglik(theta, p)) - f.loglik) <= 1e-9 * abs(f.loglik)
    assert_gradient_is_central_differences(graph, theta, p)


def test_the_filter_stays_symmetric_and_positive_over_a_hundred_thousand_samples():
    # a tiny model: one bridge mode, one axle (static weight + a resonant load), one sensor
    rng = np.random.default_rng(1)
    N = 100_000
    prior = KN.LoadPrior(("resonant",), ((3.0, 0.05, 0.1),))
    Ad, Qd, Pinf, H = prior.discrete(0.005)
    Fb = scipy.linalg.expm(np.array([[0.0, 30.0], [-30.0, -1.2]]) * 0.005)
    A = np.zeros((5, 5))
    A[:2, :2], A[:2, 2], A[:2, 3], A[3:, 3:] = Fb, [0.0, 0.005], [0.0, 0.005], Ad
    A[2, 2] = 1.0
    Cm = np.array([[1.0, 0.0, 0.3, 0.3, 0.0]])
    Qp = np.zeros((5, 5))
    Qp[3:, 3:] = Qd
    P0 = np.zeros((5, 5))
    P0[2, 2], P0[3:, 3:] = 1e4, Pinf
    z = rng.normal(size=(N, 1)) * 0.01 + 1.0
    f = KS.kalman_filter(np.broadcast_to(A, (N, 5, 5)), np.broadcast_to(Cm, (N, 1, 5)), Qp, np.array([1e-4]),
                         z, np.zeros(5), P0)
    assert np.isfinite(f.loglik)
    last = f.P_filt[-1]
    assert np.array_equal(last, last.T) and np.linalg.eigvalsh(last).min() > -1e-12
    assert np.allclose(f.P_filt[-1][3:, 3:], f.P_filt[-2][3:, 3:], rtol=1e-6)   # steady state


def test_identify_lfm_through_bwim_identify_with_fixed_hyperparameters(small):
    problem, rec, *_ = small
    hyp = [5.0, 0.05, 2000.0, 20.0, 0.1, 800.0] + NOISE.tolist()
    est = bwim.identify(problem, rec, method="lfm", modes=4, hyperparameters=hyp)
    d = est.to_dict()
    assert est.method == "lfm" and len(d["axle_weights_std_N"]) == 2 and d["gross_weight_std_N"] > 0
    assert np.allclose(d["lfm_hyperparameters"], hyp)
    assert est.load_std.shape == est.loads.shape and np.all(np.isfinite(est.load_std) == np.isfinite(est.loads))
    assert np.allclose(est.axle_weights, 20e3, rtol=0.05)
    with pytest.raises(ValueError, match="lfm_hyperparameters"):
        bwim.identify(problem, rec, method="lfm", modes=4, hyperparameters=hyp[:-1])


def test_the_cli_writes_the_standard_deviations_of_the_loads(tmp_path):
    from bwim import cli

    sim = tmp_path / "sim"
    assert cli.main(["simulate", str(TWO), "--out", str(sim)]) == 0
    out = tmp_path / "lfm"
    hyp = "[5.0, 0.01, 1500.0, 22.0, 0.02, 700.0, 4000.0, 5000.0, 4000.0]"
    problem = tmp_path / "p.toml"
    problem.write_text(TWO.read_text().replace('regularization = "gcv"', f"modes = 4\nlfm_hyperparameters = {hyp}"))
    assert cli.main(["identify", str(problem), "--measurements", str(sim / "measurements.csv"),
                     "--truth", str(sim / "truth.csv"), "--method", "lfm", "--out", str(out)]) == 0
    import json

    summary = json.loads((out / "summary.json").read_text())
    assert summary["method"] == "lfm" and len(summary["axle_weights_std_N"]) == 2
    header = (out / "loads.csv").read_text().splitlines()[0].split(",")
    assert header == ["t", "P_1", "P_2", "P_1_std", "P_2_std"]


def _psd_sqrt(M):
    w, V = np.linalg.eigh(0.5 * (M + M.T))
    return V * np.sqrt(np.clip(w, 0.0, None))


def test_the_95_percent_intervals_of_the_weights_cover_the_truth_in_90_to_98_percent_of_200_draws(small):
    """Calibration of the posterior intervals, conditional on the hyperparameters and the model:
    200 seeded records of the augmented model itself (the static weights held at 20 kN and 15 kN,
    the dynamic loads drawn from the prior, the noise from R), one smoother's gains for all (they
    do not depend on the data).  The gross weight's and each axle weight's 95 % interval must
    cover the truth in 90-98 % of the records."""
    _, rec, h, model, st = small
    L0 = 2e4
    am = augmented_model(st, h, [PRIOR, PRIOR], NOISE, SW, model.moment_scale, L0)
    rng = np.random.default_rng(7)
    S, (N, k, n) = 200, am.C.shape
    wi = am.weight_index
    truth = np.array([20e3, 15e3])
    dyn = np.setdiff1d(np.arange(am.n_bridge, n), wi)
    x = np.zeros((n, S))
    x[wi] = truth[:, None] / L0
    x[dyn] = _psd_sqrt(am.P0[np.ix_(dyn, dyn)]) @ rng.standard_normal((dyn.size, S))
    q, r = _psd_sqrt(am.Qp), np.sqrt(am.R)
    Z = np.empty((N, k, S))
    for j in range(N):
        Z[j] = am.C[j] @ x + r[:, None] * rng.standard_normal((k, S))
        x = am.A[j] @ x + q @ rng.standard_normal((n, S))
    f = KS.kalman_filter(am.A, am.C, am.Qp, am.R, Z[:, :, 0], am.x0, am.P0)
    xs1, Ps = KS.smoother(am.A, am.C, f)
    xs = KS.smoothed_means(am.A, am.C, f, Z)
    assert np.abs(xs[:, :, 0] - xs1).max() <= 1e-10 * np.abs(xs1).max()     # the batch = the smoother
    w = xs[0, wi, :] * L0                                                    # (a, S)
    cov = Ps[0][np.ix_(wi, wi)] * L0**2
    axle_cover = np.abs(w - truth[:, None]) <= 1.96 * np.sqrt(np.diag(cov))[:, None]
    gross_cover = np.abs(w.sum(axis=0) - truth.sum()) <= 1.96 * np.sqrt(cov.sum())
    assert 0.90 <= gross_cover.mean() <= 0.98, gross_cover.mean()
    for c in axle_cover:
        assert 0.90 <= c.mean() <= 0.98, c.mean()


def test_a_failed_fit_and_a_telling_bound_are_flagged_and_a_damping_at_its_bound_is_not():
    from bwim.estimate import Estimate, SolverReport
    from bwim.trust import _lfm_checks

    def flags(**d):
        base = {"lfm_hyperparameter_rule": "maximum likelihood", "lfm_fit_fallback": False,
                "lfm_fit_statuses": ["Solve_Succeeded"], "lfm_hyperparameters_at_bound": [],
                "lfm_hyperparameter_bound_sides": []}
        base.update(d)
        est = Estimate(method="lfm", axle_weights=np.array([2e4, 2e4]),
                       solver_report=SolverReport("ipopt+kalman-rts", "x", True, 1, 0.0), time_s=0.0,
                       details=base)
        return [w.code for w in _lfm_checks(est)]

    assert flags() == []
    assert flags(lfm_hyperparameters_at_bound=["all axles: resonant 2 damping"],
                 lfm_hyperparameter_bound_sides=["upper"]) == []
    assert flags(lfm_hyperparameters_at_bound=["all axles: resonant 1 frequency_hz"],
                 lfm_hyperparameter_bound_sides=["lower"]) == []
    assert flags(lfm_hyperparameters_at_bound=["all axles: resonant 1 sigma_n", "sensor 2 noise_std_Nm"],
                 lfm_hyperparameter_bound_sides=["lower", "upper"]) == ["lfm_hyperparameter_at_bound"]
    assert flags(lfm_fit_fallback=True, lfm_fit_statuses=["Infeasible_Problem_Detected"]) == ["lfm_fit_failed"]
    assert flags(lfm_hyperparameter_rule="given", lfm_fit_fallback=True) == []


def test_explain_lfm_shows_the_augmented_model_and_the_likelihood_nlp(small):
    from bwim.explanation import explain, format_text

    problem, rec, *_ = small
    hyp = [5.0, 0.05, 2000.0, 20.0, 0.1, 800.0] + NOISE.tolist()
    ex = explain(problem, rec, "lfm", modes=4, hyperparameters=hyp)
    assert ex.n_variables == 9 and ex.sizes()["theta[noise]"] == 3
    A, C = ex.patterns[0], ex.patterns[1]
    assert A.shape == (18, 18) and C.shape == (3, 18)     # 8 bridge + 2 weights + 2 x 4 load states
    assert "static weights (2)" in format_text(ex)


def test_a_study_runs_lfm_and_refuses_its_bad_hyperparameters_before_the_first_scenario(tmp_path):
    from bwim.studies import study
    from tests.test_study import rows_of, write_study

    with pytest.raises(ValueError, match=r"methods\[2\] \(lfm\): identification.lfm_hyperparameters: 9 values"):
        study.load_study(write_study(tmp_path, extra_methods='[[methods]]\nmethod = "lfm"\nhyperparameters = [1.0]\n'))
    path = write_study(tmp_path, extra_methods='[[methods]]\nmethod = "lfm"\n', name="lfm.toml")
    study.run_study(study.load_study(path), tmp_path / "o", workers=0, limit=1, progress=False, report=False)
    row = {r["method"]: r for r in rows_of(tmp_path / "o" / "results.csv")}["lfm"]
    assert row["status"] == "ok", row["status"]
    assert abs(float(row["err_gross"])) < 5 and float(row["load_err_1"]) > 0


def test_the_horizon_over_the_record_is_the_smoother_and_a_window_is_the_cut_records_smoother(small):
    from bwim.estimators.lfm.horizon import window_estimate

    _, rec, h, model, st = small
    am = augmented_model(st, h, [PRIOR, PRIOR], NOISE, SW, model.moment_scale, 2e4)
    z = rec.measured_moments / am.moment_unit
    f = KS.kalman_filter(am.A, am.C, am.Qp, am.R, z, am.x0, am.P0)
    xs, _ = KS.smoother(am.A, am.C, f)
    N = z.shape[0]
    whole = window_estimate(am.A, am.C, am.Qp, am.R, z, f, 0, N)
    assert np.abs(whole - xs).max() <= 1e-8 * np.abs(xs).max()
    # a window [s, e) with the filter's arrival cost: the smoother of the record cut at e, and its
    # last state the filter's
    s, e = N // 3, N // 3 + 60
    fc = KS.kalman_filter(am.A[:e], am.C[:e], am.Qp, am.R, z[:e], am.x0, am.P0)
    cut, _ = KS.smoother(am.A[:e], am.C[:e], fc, covariances=False)
    win = window_estimate(am.A, am.C, am.Qp, am.R, z, f, s, e)
    assert np.abs(win - cut[s:e]).max() <= 1e-8 * np.abs(cut).max()
    assert np.abs(win[-1] - f.x_filt[e - 1]).max() <= 1e-8 * np.abs(cut).max()


def test_a_clean_bundled_problem_gives_no_warnings_with_lfm():
    problem = bwim.load_problem(TWO)
    est = bwim.identify(problem, bwim.simulate(problem), method="lfm")
    assert est.warnings == () and not est.details["lfm_fit_fallback"]
    assert est.details["lfm_hyperparameter_se"] is not None


COUPLED = KN.CoupledPrior(("resonant", "matern32"), ((3.0, 0.1), (0.04,)),
                          (((2500.0, 0.0), (-1500.0, 900.0)), ((700.0, 0.0), (300.0, -400.0))),
                          ((600.0, 900.0), (200.0, 350.0)))


def _dense_coupled_covariance(prior, st, h):
    """Cov of the dynamic loads at the active cells from the cross-kernel k_ab(tau) (matrix exponential)."""
    cells = np.argwhere(st.active)
    j, ax = cells[:, 0], cells[:, 1]
    kv = prior.covariance(np.arange(st.n_stages) * h)                      # (N, a, a): Cov(d_a(t + tau), d_b(t))
    lag = j[:, None] - j[None, :]
    fwd = kv[np.abs(lag), ax[:, None], ax[None, :]]
    back = kv[np.abs(lag), ax[None, :], ax[:, None]]
    return np.where(lag >= 0, fwd, back), ax


def test_coupled_prior_smoother_equals_the_dense_posterior_of_its_cross_kernel(small):
    _, rec, h, model, st = small
    am = augmented_model(st, h, COUPLED, NOISE, SW, model.moment_scale, 2e4)
    z = rec.measured_moments
    Cd, ax = _dense_coupled_covariance(COUPLED, st, h)
    assert np.abs(Cd - Cd.T).max() <= 1e-9 * np.abs(Cd).max()
    assert abs(Cd[ax == 0][:, ax == 1]).max() > 0.1 * np.abs(Cd).max()      # the axles really are coupled
    assert_smoother_is_the_dense_posterior(am, st, z, Cd, ax, SW, NOISE)


def test_coupled_likelihood_graph_equals_the_filter_and_its_gradient_finite_differences(small):
    _, rec, h, model, st = small
    g, L0 = model.moment_scale, 2e4
    am = augmented_model(st, h, COUPLED, NOISE, SW, g, L0)
    z = rec.measured_moments / am.moment_unit
    f = KS.kalman_filter(am.A, am.C, am.Qp, am.R, z, am.x0, am.P0)
    structure = LK.LFMStructure(("resonant", "matern32"), 2, 3, False, True)
    graph = LK.likelihood_graph(structure, st.n_states, st.n_stages, h, 4, True)
    p = graph.pack(np.column_stack(st.F_blocks), st.Q / g, st.G, st.D / g, z, SW / L0)
    values = [3.0, 0.1, 2500 / L0, -1500 / L0, 900 / L0, 600 / L0, 900 / L0,
              0.04, 700 / L0, 300 / L0, -400 / L0, 200 / L0, 350 / L0] + list(NOISE / (g * L0))
    sg = np.asarray(structure.signed())
    assert structure.n_theta == len(values) and sg.sum() == 4
    theta = np.where(sg, values, np.log(np.abs(values)))
    assert abs(float(graph.loglik(theta, p)) - f.loglik) <= 1e-9 * abs(f.loglik)
    assert_gradient_is_central_differences(graph, theta, p)


def test_coupled_identify_with_signed_gains_is_the_smoother_of_its_prior(small):
    problem, rec, h, model, st = small
    # COUPLED's values in the order of LFMStructure.names() (coupled): the other axle's gains signed
    hyp = [3.0, 0.1, 2500.0, -1500.0, 900.0, 600.0, 900.0, 0.04, 700.0, 300.0, -400.0, 200.0, 350.0] + NOISE.tolist()
    est = bwim.identify(problem, rec, method="lfm", modes=4, sharing="coupled", components=["resonant", "matern32"],
                        hyperparameters=hyp)
    d = est.details
    assert d["lfm_sharing"] == "coupled" and np.allclose(d["lfm_hyperparameters"], hyp)
    am = augmented_model(st, h, COUPLED, NOISE, SW, model.moment_scale, d["lfm_load_scale_N"])
    f = KS.kalman_filter(am.A, am.C, am.Qp, am.R, rec.measured_moments / am.moment_unit, am.x0, am.P0)
    xs, _ = KS.smoother(am.A, am.C, f, covariances=False)
    assert np.allclose(est.axle_weights, xs[0, am.weight_index] * am.load_scale, rtol=1e-10)
    bad = list(hyp)
    bad[5] = -600.0                              # an own part's sigma: a log parameter, must be positive
    with pytest.raises(ValueError, match="lfm_hyperparameters: axle 1: resonant 1 sigma_n"):
        bwim.identify(problem, rec, method="lfm", modes=4, sharing="coupled", components=["resonant", "matern32"],
                      hyperparameters=bad)
