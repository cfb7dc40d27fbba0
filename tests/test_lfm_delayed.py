"""The delayed-road latent force prior (lfm_sharing = "delayed"): its Pade delay, its kernel, its
smoother (the dense Gaussian posterior of the same prior), its likelihood graph (the NumPy filter's,
with an exact gradient) and its run through bwim.identify."""
from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg

import bwim
from bwim.estimators.lfm import kernels as KN, likelihood as LK, smoother as KS
from bwim.estimators.lfm.augmented import augmented_model
from bwim.estimators.settings import LFMSettings
from lfm_checks import (assert_gradient_is_central_differences, assert_smoother_is_the_dense_posterior,
                        small_two_forces)

NOISE = np.array([3000.0, 4000.0, 3500.0])
SW = 1e6
TAU = 0.1                      # the two forces' 4 m at 40 m/s
# one road-driven resonant component (every axle on every axle's road), a Matern-3/2 of each axle's own
# (and the road component's residual of each axle, an own component of its dynamics)
PRIOR = KN.DelayedPrior(("resonant",), ((2.0, 0.2),), ((((1500.0,), (300.0, 200.0)), ((400.0, -100.0), (1200.0, 150.0))),),
                        ("resonant", "matern32"), ((2.0, 0.2), (0.04,)), ((250.0, 350.0), (500.0, 700.0)), (0.0, TAU))
# PRIOR's values in the order of LFMStructure.names() (delayed), physical units
HYP = [2.0, 0.2, 1500.0, 300.0, 200.0, 400.0, -100.0, 1200.0, 150.0, 250.0, 350.0, 0.04, 500.0, 700.0] + NOISE.tolist()
# the estimator's structure: each axle on its own road only (no cross gains)
DIRECT = KN.DelayedPrior(("resonant",), ((2.0, 0.2),), ((((1500.0,), (0.0, 0.0)), ((0.0, 0.0), (1200.0, 150.0))),),
                         ("resonant", "matern32"), ((2.0, 0.2), (0.04,)), ((250.0, 350.0), (500.0, 700.0)), (0.0, TAU))
HYP_DIRECT = [2.0, 0.2, 1500.0, 1200.0, 150.0, 250.0, 350.0, 0.04, 500.0, 700.0] + NOISE.tolist()


@pytest.fixture(scope="module")
def small():
    return small_two_forces()


def _response(A, B, C, Dm, w):
    n = A.shape[0]
    return np.array([(C @ np.linalg.solve(1j * x * np.eye(n) - A, B) + Dm)[0, 0] for x in w])


def test_pade_delay_is_all_pass_and_holds_the_delays_phase_in_its_band():
    tau = 0.43
    A, B, C, Dm = KN.pade_delay(tau)
    assert A.shape == (KN.PADE_ORDER, KN.PADE_ORDER) and np.linalg.eigvals(A).real.max() < 0
    w = np.linspace(0.05, 40.0, 800)
    H = _response(A, B, C, Dm, w)
    assert np.abs(np.abs(H) - 1).max() <= 1e-12                            # all-pass at every frequency
    err = np.abs(np.unwrap(np.angle(H)) + w * tau)
    assert err[w * tau <= 8.9].max() <= 1e-3 and err[w * tau <= 10.6].max() <= 1e-2   # the docstring's band
    assert err[w * tau >= 16.0].min() > 0.5                               # and beyond it, it is not the delay
    # against the [8/8] Pade's polynomials directly
    n = KN.PADE_ORDER
    c = [math.factorial(2 * n - k) * math.factorial(n) / (math.factorial(2 * n) * math.factorial(k) * math.factorial(n - k))
         for k in range(n + 1)]
    x = 1j * w * tau
    ref = np.polyval(c[::-1], -x) / np.polyval(c[::-1], x)
    assert np.abs(H - ref).max() <= 1e-10


def test_delayed_prior_cross_kernel_is_the_exact_delayed_kernel_where_the_pade_holds():
    # a slow mode (omega tau = 0.75): the rear axle's load is the front's, delayed by tau
    q = KN.DelayedPrior(("resonant",), ((0.4, 0.3),), ((((1.0,), (0.0, 0.0)), ((0.0, 0.0), (1.0, 0.0))),),
                        (), (), (), (0.0, 0.3))
    lags = np.linspace(0.0, 2.0, 21)
    k = q.covariance(lags)
    one = KN.LoadPrior(("resonant",), ((0.4, 0.3, 1.0),))
    assert np.abs(k[:, 0, 0] - one.covariance(lags)).max() <= 1e-12
    assert np.abs(k[:, 1, 1] - one.covariance(lags)).max() <= 1e-12       # all-pass: the same spectrum
    assert np.abs(k[:, 1, 0] - one.covariance(np.abs(lags - 0.3))).max() <= 1e-4
    assert np.abs(k[:, 1, 0] - k[:, 0, 1]).max() > 0.3                    # the lag really is there


def _dense_covariance(prior, st, h):
    """Cov of the dynamic loads at the active cells from the continuous model: P_inf by a Kronecker
    solve of F P + P F^T + B B^T = 0 (not the Bartels-Stewart solver the prior uses), the kernel
    H expm(F tau) P_inf H^T (no Van Loan)."""
    F, Lq, _, H = prior.continuous()
    n = F.shape[0]
    P = np.linalg.solve(np.kron(np.eye(n), F) + np.kron(F, np.eye(n)), -Lq.reshape(-1)).reshape(n, n)
    P = 0.5 * (P + P.T)
    kv = np.array([H @ scipy.linalg.expm(F * (j * h)) @ P @ H.T for j in range(st.n_stages)])
    cells = np.argwhere(st.active)
    j, ax = cells[:, 0], cells[:, 1]
    lag = j[:, None] - j[None, :]
    fwd = kv[np.abs(lag), ax[:, None], ax[None, :]]
    back = kv[np.abs(lag), ax[None, :], ax[:, None]]
    return np.where(lag >= 0, fwd, back), ax


def test_delayed_prior_smoother_equals_the_dense_posterior_of_its_continuous_model(small):
    _, rec, h, model, st = small
    am = augmented_model(st, h, PRIOR, NOISE, SW, model.moment_scale, 2e4)
    z = rec.measured_moments
    Cd, ax = _dense_covariance(PRIOR, st, h)
    assert np.abs(Cd - Cd.T).max() <= 1e-9 * np.abs(Cd).max()
    assert abs(Cd[ax == 0][:, ax == 1]).max() > 0.1 * np.abs(Cd).max()      # the axles really are coupled
    assert_smoother_is_the_dense_posterior(am, st, z, Cd, ax, SW, NOISE)


def test_a_band_pass_road_component_loads_axle_1_as_the_band_pass_kernel():
    # axle 1's single gain sits on the band-pass mode's load state (its rate u'/w)
    q = KN.DelayedPrior(("bandpass",), ((2.0, 0.2),), ((((1500.0,), (0.0, 0.0)), ((0.0, 0.0), (0.0, 900.0))),),
                        (), (), (), (0.0, 0.3))
    lags = np.linspace(0.0, 1.5, 16)
    k = q.covariance(lags)
    one = KN.LoadPrior(("bandpass",), ((2.0, 0.2, 1500.0),))
    assert np.abs(k[:, 0, 0] - one.covariance(lags)).max() <= 1e-9 * 1500.0**2
    assert np.abs(k[:, 1, 1] / 900.0**2 - one.covariance(lags) / 1500.0**2).max() <= 1e-12 + 1e-9


@pytest.mark.parametrize("kind", ["resonant", "bandpass"])
def test_delayed_likelihood_graph_equals_the_filter_and_its_gradient_finite_differences(small, monkeypatch, kind):
    _, rec, h, model, st = small
    # the SX step as it is (compiling its C takes ~30 s in the tests' fresh cache; the compiled
    # step is the same code, checked for the other structures in test_lfm.py), built uncached
    monkeypatch.setattr(LK, "compiled_step", lambda step: step)
    g, L0 = model.moment_scale, 2e4
    prior = PRIOR if kind == "resonant" else KN.DelayedPrior(
        (kind,), PRIOR.road_dyn, PRIOR.gains, (kind, "matern32"), PRIOR.own_dyn, PRIOR.own_sigma, PRIOR.delays)
    am = augmented_model(st, h, prior, NOISE, SW, g, L0)
    z = rec.measured_moments / am.moment_unit
    f = KS.kalman_filter(am.A, am.C, am.Qp, am.R, z, am.x0, am.P0)
    structure = LK.LFMStructure((kind, "matern32"), 2, 3, False, False, (0.0, TAU), (True, False), cross=True)
    graph = LK.build_graph(structure, st.n_states, st.n_stages, h, 4, True)
    p = graph.pack(np.column_stack(st.F_blocks), st.Q / g, st.G, st.D / g, z, SW / L0)
    sg = np.asarray(structure.signed())
    assert structure.n_theta == len(HYP) and sg.sum() == 6
    scale = np.array([1.0 / L0 if n.endswith(("gain_n", "sigma_n")) else 1.0 for n in structure.names()[:-3]]
                     + [1.0 / (g * L0)] * 3)
    values = np.asarray(HYP) * scale
    theta = np.where(sg, values / structure.signed_unit, np.log(np.abs(values)))
    assert abs(float(graph.loglik(theta, p)) - f.loglik) <= 1e-9 * abs(f.loglik)
    assert_gradient_is_central_differences(graph, theta, p)


def test_delayed_identify_takes_the_delay_from_the_geometry_and_is_the_smoother_of_its_prior(small):
    problem, rec, h, model, st = small
    est = bwim.identify(problem, rec, method="lfm", modes=4, sharing="delayed", components=["resonant", "matern32"],
                        hyperparameters=HYP_DIRECT)
    d = est.details
    assert d["lfm_sharing"] == "delayed" and np.allclose(d["lfm_hyperparameters"], HYP_DIRECT)
    assert np.allclose(d["lfm_axle_delays_s"], [0.0, 4.0 / 40.0], rtol=1e-9, atol=1e-12)   # offset / speed
    assert d["lfm_road_components"] == [True, False]
    am = augmented_model(st, h, DIRECT, NOISE, SW, model.moment_scale, d["lfm_load_scale_N"])
    f = KS.kalman_filter(am.A, am.C, am.Qp, am.R, rec.measured_moments / am.moment_unit, am.x0, am.P0)
    xs, _ = KS.smoother(am.A, am.C, f, covariances=False)
    assert np.allclose(est.axle_weights, xs[0, am.weight_index] * am.load_scale, rtol=1e-10)
    bad = list(HYP_DIRECT)
    bad[8] = -500.0                             # an own component's sigma: a log parameter, must be positive
    with pytest.raises(ValueError, match="lfm_hyperparameters: axle 1: matern32 2 sigma_n"):
        bwim.identify(problem, rec, method="lfm", modes=4, sharing="delayed", components=["resonant", "matern32"],
                      hyperparameters=bad)


def test_delayed_sharing_is_a_setting_with_signed_hyperparameters_and_the_default_unchanged():
    assert LFMSettings(sharing="delayed", hyperparameters=(1.0, -2.0)).sharing == "delayed"
    assert LFMSettings().sharing == "shared"
    with pytest.raises(ValueError, match="lfm_hyperparameters"):
        LFMSettings(hyperparameters=(1.0, -2.0))


def test_explain_lfm_delayed_shows_the_pade_and_road_states_and_the_delayed_theta(small):
    from bwim.explanation import explain, format_text

    problem, rec, *_ = small
    ex = explain(problem, rec, "lfm", modes=4, sharing="delayed", components=["resonant", "matern32"],
                 hyperparameters=HYP_DIRECT)
    assert ex.sizes()["theta[delayed road]"] == len(HYP_DIRECT) - 3 and ex.sizes()["theta[noise]"] == 3
    n = 8 + 2 + DIRECT.n_states                  # bridge, weights, Pade 8 + road 2 x 2 + residual 2 x 2 + Matern 2 x 2
    assert DIRECT.n_states == KN.PADE_ORDER + 12 and ex.patterns[0].shape == (n, n)
    assert "dynamic load states (20)" in format_text(ex)
