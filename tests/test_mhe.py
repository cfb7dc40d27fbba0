"""Method II as moving-horizon estimation (bwim.estimators.mhe): exactness against DP, solver
agreement against a dense least-squares solve of the window, bounds, the comparison grid, errors."""
from functools import lru_cache
from pathlib import Path
import json
import tomllib

import numpy as np
import pytest
import scipy.optimize

from bwim import api
from bwim.model.bridge import BridgeParameters
from bwim.estimate import SolveError
from bwim.estimators import dp as D
from bwim.estimators import mhe as M
from bwim.scoring import load_error_percent
from bwim.problem import problem_from_dict
from bwim.record import Record
from bwim.model.statespace import model_for_problem, record_stages

from factories import geometry_problem

ROOT = Path(__file__).resolve().parent.parent
SMALL = BridgeParameters(span=20.0, flexural_rigidity=1.274916e11, mass_per_length=12000.0,
                         damping_ratio=0.02, elements=8)
SENSORS = [5.0, 10.0, 14.0]
SOLVER_FORMS = [(s, f) for s in M.SUPPORTED_SOLVERS for f in M._SOLVER_FORMULATIONS[s]]


@lru_cache(maxsize=None)
def small_record(light_front=False, noise=0.03, n=155, h=0.01, seed=0):
    """Two axles 3 m apart at 15 m/s on the 8-element 20 m bridge, the whole crossing (1.53 s, as
    bwim.identify requires); moments from the discrete model of the record itself (known loads)
    with noise."""
    prob = geometry_problem(SMALL, SENSORS, [3.0], 15.0, sampling_rate=1 / h)
    t = np.arange(n) * h
    model = model_for_problem(prob, h)
    blank = Record(t=t, measured_moments=np.zeros((n, 3)), sensor_positions=np.array(SENSORS))
    st = record_stages(prob, blank, model)
    front = 0.06 if light_front else 1.0
    truth = 1e5 * np.column_stack([front * (1 + 0.1 * np.sin(2 * np.pi * 2.5 * t)),
                                   1.4 - 0.1 * np.sin(2 * np.pi * 3 * t)])
    z, _ = st.simulate(truth)
    z = z + noise * z.std(axis=0) * np.random.default_rng(seed).standard_normal(z.shape)
    rec = Record(t=t, measured_moments=z, sensor_positions=np.array(SENSORS))
    return prob, rec, model, st, np.where(st.active, truth, np.nan)


def rel_err(a, b):
    ok = np.isfinite(b)
    return np.max(np.abs(a[ok] - b[ok])) / np.max(np.abs(b[ok]))


# ------------------------------------------------------------------ exact against DP
@pytest.mark.parametrize("solver, formulation", [("qpoases", "condensed"), ("hpipm", "banded")])
@pytest.mark.parametrize("arrival", [True, False])
def test_whole_record_window_without_bounds_equals_dp_with_the_same_lambda(solver, formulation, arrival):
    """Acceptance: W = N, no arrival cost (nothing before the window: the bridge at rest), no
    bounds, zeroth-order Tikhonov -> the DP solution (and with the static component: DP+USC)."""
    prob, rec, *_ = small_record()
    N = rec.t.size
    for lam in (1e-4, 1e-1):
        dp = api.identify(prob, rec, method="dp", regularization=lam)
        est = api.identify(prob, rec, method="mhe", regularization=lam, window=N, solver=solver,
                           formulation=formulation, mhe_regularization="tikhonov", arrival_cost=arrival)
        assert est.info["windows"] == 1 and est.info["window"] == N
        np.testing.assert_array_equal(np.isnan(est.loads), np.isnan(dp.loads))
        assert rel_err(est.loads, dp.loads) < 1e-6, lam
        np.testing.assert_allclose(est.axle_weights, dp.axle_weights, rtol=1e-6)
    usc = api.identify(prob, rec, method="dp-usc", regularization=1e-2)
    est = api.identify(prob, rec, method="mhe", regularization=1e-2, window=N, solver=solver,
                       formulation=formulation, arrival_cost=arrival)
    assert rel_err(est.loads, usc.loads) < 1e-6
    np.testing.assert_allclose(est.axle_weights, usc.axle_weights, rtol=1e-6)


@pytest.mark.parametrize("regularization", ["tikhonov", "usc"])
def test_exact_arrival_cost_reproduces_dp_on_the_record_seen_so_far(regularization):
    """With the exact prior, window w's loads are the whole-information solution of the record cut
    at the window's end: the last window is the whole-record DP (DP+USC) solution and each emitted
    load the DP solution of the record up to its window's end (fixed-lag smoothing)."""
    _, _, model, st, _ = small_record()
    z = small_record()[1].measured_moments
    N, W, step = st.n_stages, 30, 4
    lam = 1e-2
    rho = model.load_penalty(lam)

    def dp_loads(m):
        sub = st.window(0, m)
        dp = D.TikhonovDP(sub, rho, model.moment_scale)
        loads, _, _ = dp.solve(z[:m])
        if regularization == "usc":
            loads, _, rep = D.updated_static_component(dp, z[:m], tolerance=1e-12, initial=loads)
            assert rep["converged"]
        return loads

    est = M.MovingHorizonEstimator(st, rho, model.moment_scale, W, step=step,
                                   regularization=regularization, solver="osqp")
    res = est.run(z)
    whole = dp_loads(N)
    assert rel_err(res.last_window_loads, whole[N - W:]) < 1e-6
    starts = res.window_starts
    assert starts[0] == 0 and starts[-1] == N - W and np.all(np.diff(starts)[:-1] == step)
    for s in starts[[3, 8, 12]]:
        cut = dp_loads(s + W)
        for j in range(s, s + step):              # the samples this window emits
            ok = np.isfinite(cut[j])
            assert np.allclose(res.loads[j, ok], cut[j, ok], rtol=0, atol=1e-6 * np.nanmax(np.abs(whole)))
    if regularization == "usc":
        np.testing.assert_allclose(res.static_component, D.axle_means(whole, st.active), rtol=1e-8)


# ------------------------------------------------------------------ the window problem itself
def dense_window(F, Q, z, G, Dm, active, xhat, L, rho, Psi=None, A=None, b=None, lower=None):
    """The window problem written as one stacked least-squares system in [e; c; P] and solved by
    numpy's lstsq (or scipy's BVLS with a lower bound on the active loads): independent of
    bwim.estimators.mhe's formulations and of CasADi."""
    W, k = z.shape
    n, a = F.shape[0], G.shape[2]
    ac = a if Psi is not None else 0
    nv = n + ac + W * a
    pcol = lambda j: n + ac + j * a + np.arange(a)          # noqa: E731
    S = np.zeros((n, nv))
    S[:, :n] = L
    if ac:
        S[:, n:n + ac] = Psi
    x0 = xhat.copy()
    rows, rhs = [], []
    for j in range(W):
        Z = Q @ S
        Z[:, pcol(j)] += Dm[j] * active[j]
        rows.append(Z)
        rhs.append(z[j] - Q @ x0)
        S = F @ S
        S[:, pcol(j)] += G[j] * active[j]
        x0 = F @ x0
    rows.append(np.hstack([np.eye(n), np.zeros((n, nv - n))]))     # ||e||^2
    rhs.append(np.zeros(n))
    reg = np.zeros((W * a, nv))
    for j in range(W):
        reg[j * a + np.arange(a), pcol(j)] = np.sqrt(rho)
        if ac:
            reg[j * a + np.arange(a), n + np.arange(a)] = -np.sqrt(rho) * active[j]
    rows.append(reg)
    rhs.append(np.zeros(W * a))
    if ac:                                       # c^T A c - 2 b^T c = ||R c - y||^2 + const
        d, V = np.linalg.eigh(A)                 # A is only semi-definite (an axle not yet seen)
        keep = d > 1e-14 * max(d.max(), 1e-300)
        R = np.sqrt(d[keep])[:, None] * V[:, keep].T
        rows.append(np.hstack([np.zeros((R.shape[0], n)), R, np.zeros((R.shape[0], W * a))]))
        rhs.append((V[:, keep].T @ b) / np.sqrt(d[keep]))
    Amat, y = np.vstack(rows), np.concatenate(rhs)
    if lower is None:
        v = np.linalg.lstsq(Amat, y, rcond=None)[0]
    else:
        lb = np.full(nv, -np.inf)
        for j in range(W):
            lb[pcol(j)] = np.where(active[j], lower, -np.inf)
        v = scipy.optimize.lsq_linear(Amat, y, bounds=(lb, np.inf), method="bvls", tol=1e-14).x
    return v[n:n + ac], v[n + ac:].reshape(W, a)


def window_case(light_front, s, W, static):
    """A mid-record window's data in internal units, with the exact prior of the samples before."""
    _, rec, model, st, _ = small_record(light_front=light_front, noise=0.05 if light_front else 0.03)
    z = rec.measured_moments
    g, ps = model.moment_scale, np.abs(z).max() / model.moment_scale
    rho_i = model.load_penalty(1e-4 if light_front else 1e-2) / g**2
    zi, Qi, Di = z / (g * ps), st.Q / g, st.D / g
    prior = M.ArrivalCost(st.F, Qi, rho_i, st.n_axles, static, F_blocks=st.F_blocks)
    for j in range(s):
        prior.step(zi[j], st.G[j], Di[j], st.active[j])
    sl = slice(s, s + W)
    A = prior.A + np.diag(np.where(prior.seen | st.active[sl].any(axis=0), 0.0, 1.0))
    data = dict(F=st.F, Q=Qi, z=zi[sl], G=st.G[sl], Dm=Di[sl], active=st.active[sl],
                xhat=prior.xhat, L=prior.L, rho=rho_i)
    if static:
        data.update(Psi=prior.Psi, A=A, b=prior.b)
    assert np.abs(prior.L).max() > 0                   # a nontrivial prior
    return st, data


@pytest.mark.parametrize("solver, formulation", SOLVER_FORMS)
@pytest.mark.parametrize("static", [True, False], ids=["usc", "tikhonov"])
def test_every_supported_solver_gives_the_dense_window_solution(solver, formulation, static):
    st, data = window_case(False, s=40, W=25, static=static)
    c_ref, p_ref = dense_window(**data)
    est = M.MovingHorizonEstimator(st, 1.0, 1.0, 25, solver=solver, formulation=formulation,
                                   regularization="usc" if static else "tikhonov")
    qp, _ = M.window_qp(est.structure)
    p = qp.pack(est._f_values, data["Q"], data["z"], data["G"], data["Dm"], data["active"], data["xhat"],
                data["L"], data["rho"], Psi=data.get("Psi"), A=data.get("A"), b=data.get("b"))
    sol = qp.solve(p, *qp.bounds(data["active"], -np.inf, np.inf))
    assert sol.success, sol.status
    act = data["active"]
    assert np.max(np.abs(sol.loads - p_ref)[act]) <= 1e-6 * np.max(np.abs(p_ref[act]))
    if static:
        np.testing.assert_allclose(sol.c, c_ref, rtol=1e-6)


@pytest.mark.parametrize("solver, formulation", SOLVER_FORMS)
def test_every_supported_solver_gives_the_dense_bounded_window_solution(solver, formulation):
    """A light front axle with noise at entry: the unbounded window goes negative, and every
    solver's bounded solution is BVLS's."""
    st, data = window_case(True, s=10, W=30, static=True)
    act = data["active"]
    _, free = dense_window(**data)
    assert free[act].min() < -0.01 * np.abs(free[act]).max()       # the bound matters here
    c_ref, p_ref = dense_window(**data, lower=0.0)
    est = M.MovingHorizonEstimator(st, 1.0, 1.0, 30, solver=solver, formulation=formulation)
    qp, _ = M.window_qp(est.structure)
    p = qp.pack(est._f_values, data["Q"], data["z"], data["G"], data["Dm"], act, data["xhat"],
                data["L"], data["rho"], Psi=data["Psi"], A=data["A"], b=data["b"])
    sol = qp.solve(p, *qp.bounds(act, 0.0, np.inf))
    assert sol.success, sol.status
    scale = np.max(np.abs(p_ref[act]))
    assert sol.loads[act].min() >= -1e-9 * scale
    assert np.max(np.abs(sol.loads - p_ref)[act]) <= 1e-6 * scale
    np.testing.assert_allclose(sol.c, c_ref, rtol=1e-6)


@pytest.mark.parametrize("bounded", [False, True], ids=["free", "0 <= P"])
def test_every_supported_solver_gives_the_same_estimate_window_after_window(bounded):
    """W = 20 and a solve every sample: every entry position of the rear axle in the window comes
    up, including the window whose last sample is the axle's first (its static component is then
    undetermined and pinned; it made the Hessian singular before)."""
    prob, rec, *_ = small_record(light_front=True, noise=0.05)
    kw = dict(method="mhe", regularization=1e-4, window=20, step=1, nonnegative=bounded)
    runs = {(s, f): api.identify(prob, rec, solver=s, formulation=f, **kw) for s, f in SOLVER_FORMS}
    ref = runs[("qpoases", "condensed")].loads
    if bounded:
        assert np.nanmin(runs[("osqp", "condensed")].loads) >= -1e-9 * np.nanmax(ref)
    else:
        assert np.nanmin(ref) < 0                      # so that the bound has work to do
    for key, est in runs.items():
        assert est.info["windows"] == rec.t.size - 19
        assert rel_err(est.loads, ref) < 1e-6, key
        np.testing.assert_allclose(est.axle_weights, runs[("qpoases", "condensed")].axle_weights, rtol=1e-6)


def test_rate_penalty_smooths_the_loads_and_the_solvers_agree():
    prob, rec, *_ = small_record()
    base = api.identify(prob, rec, method="mhe", regularization=1e-3, window=30, step=2, solver="osqp")
    sols = [api.identify(prob, rec, method="mhe", regularization=1e-3, window=30, step=2, solver=s,
                         formulation=f, rate_penalty=20.0).loads for s, f in SOLVER_FORMS]
    tv = lambda p: np.nansum(np.abs(np.diff(p, axis=0)))              # noqa: E731
    assert tv(sols[0]) < 0.5 * tv(base.loads)
    for other in sols[1:]:
        assert rel_err(other, sols[0]) < 1e-6


# ------------------------------------------------------------------ bounds on simulated records
def light_axle_problem():
    """The reference bridge crossed by prescribed forces: a 30 kN front axle, 120 kN rear."""
    data = tomllib.loads((ROOT / "problems" / "reference.toml").read_text())
    for key in ("vehicle", "road"):
        data.pop(key)
    data["vehicle"] = {"speed": 20.0}
    data["forces"] = [{"offset": 0.0, "static": 30e3, "harmonics": [{"amplitude": 3e3, "frequency": 3.0}]},
                      {"offset": 4.26, "static": 120e3, "harmonics": [{"amplitude": 8e3, "frequency": 2.6}]}]
    data["measurement"] = {"sampling_rate": 200.0, "noise_level": 0.05, "noise_seed": 1}
    data["simulation"] = {"tail": 0.1}
    return problem_from_dict(data)


def test_nonnegative_loads_respect_the_bound_without_growing_the_weight_error():
    prob = light_axle_problem()
    rec = api.simulate(prob)
    true_w = prob.static_axle_loads
    kw = dict(method="mhe", regularization=1e-3, window="0.3 s", solver="osqp")
    free = api.identify(prob, rec, **kw)
    bounded = api.identify(prob, rec, nonnegative=True, **kw)
    assert np.nanmin(free.interval_loads[:, 0]) < -0.1 * true_w[0]    # negative at entry
    assert np.nanmin(bounded.interval_loads) >= -1e-9 * true_w.max()
    assert np.nanmin(bounded.loads) >= -1e-9 * true_w.max()
    err_free = np.abs(100 * (free.axle_weights / true_w - 1))
    err_bounded = np.abs(100 * (bounded.axle_weights / true_w - 1))
    assert np.all(err_bounded <= err_free + 1e-6)
    truth = np.where(np.isfinite(free.loads), rec.axle_forces, np.nan)
    assert load_error_percent(bounded.loads, truth)[0] < load_error_percent(free.loads, truth)[0]
    assert bounded.info["load_bounds_N"] == [0.0, None]


def flipped(rec):
    """The record with the gauges wired the other way round (every moment's sign flipped)."""
    return Record(t=rec.t, measured_moments=-rec.measured_moments, sensor_positions=rec.sensor_positions)


BOUNDS_KW = dict(method="mhe", regularization=1e-3, window=30, step=6, solver="osqp")


@pytest.mark.parametrize("mhe_regularization", ["usc", "tikhonov"])
def test_nonnegative_loads_on_a_sign_flipped_record_give_no_negative_weight(mhe_regularization):
    prob, rec, *_ = small_record()
    est = api.identify(prob, flipped(rec), nonnegative=True, mhe_regularization=mhe_regularization, **BOUNDS_KW)
    assert np.nanmin(est.loads) >= -1e-9 * np.nanmax(est.loads)
    assert np.all(est.axle_weights >= 0.0), est.axle_weights
    if mhe_regularization == "usc":                # the unbounded static component is negative
        assert max(est.info["static_component_N"]) < -1e4
        assert est.info["weights_clipped_to_bounds"] == [True, True]
        assert "projected onto the load bounds 0 N <= P" in est.info["weights_from"]


@pytest.mark.parametrize("mhe_regularization", ["usc", "tikhonov"])
def test_a_load_cap_of_one_newton_gives_no_weight_above_it(mhe_regularization):
    prob, rec, *_ = small_record()
    est = api.identify(prob, rec, load_cap=1.0, mhe_regularization=mhe_regularization, **BOUNDS_KW)
    assert np.nanmax(est.loads) <= 1.0 + 1e-9
    assert np.all(est.axle_weights <= 1.0), est.axle_weights
    if mhe_regularization == "usc":                # the unbounded static component is tens of kN
        assert min(est.info["static_component_N"]) > 1e4


def test_without_bounds_the_weights_are_the_static_component_unchanged():
    prob, rec, *_ = small_record()
    est = api.identify(prob, flipped(rec), **BOUNDS_KW)
    np.testing.assert_array_equal(est.axle_weights, est.info["static_component_N"])
    assert np.all(est.axle_weights < 0)           # without bounds nothing holds them up
    assert "weights_clipped_to_bounds" not in est.info
    assert est.info["weights_from"] == "static component c of the last window (Eq. 3.87 of the whole-record estimate)"


# ------------------------------------------------------------------ the comparison grid
def reference_variant(speed, road, noise):
    data = tomllib.loads((ROOT / "problems" / "reference.toml").read_text())
    data["vehicle"]["speed"] = speed
    data["road"]["profile"] = road
    data["measurement"].update({"noise_level": noise, "sampling_rate": 200.0})
    return problem_from_dict(data, source=ROOT / "problems" / "reference.toml")


@pytest.mark.parametrize("speed, road", [(20.0, "ISO-A"), (10.0, "ISO-B")])
def test_mhe_weights_within_one_point_of_dp_usc_with_a_window_shorter_than_the_crossing(speed, road):
    prob = reference_variant(speed, road, 0.05)
    rec = api.simulate(prob)
    usc = api.identify(prob, rec, method="dp-usc", regularization="gcv")
    est = api.identify(prob, rec, method="mhe", regularization=usc.info["lambda"])   # default W
    assert est.info["window_s"] <= 0.5 * prob.bridge.span / speed        # L / v: 1.5 s and 3 s
    err_usc = 100 * (usc.axle_weights / rec.static_axle_loads - 1)
    err_mhe = 100 * (est.axle_weights / rec.static_axle_loads - 1)
    assert np.all(np.abs(err_mhe) <= np.abs(err_usc) + 1.0), (err_mhe, err_usc)


# ------------------------------------------------------------------ failures and bad input
def test_a_failed_window_raises_solve_error_with_the_solver_status():
    prob, rec, *_ = small_record()
    with pytest.raises(SolveError, match="MHE window 0") as info:
        api.identify(prob, rec, method="mhe", regularization=1e-3, window=30, solver="osqp",
                     solver_options={"osqp": {"max_iter": 1, "polish": False}})
    assert info.value.status == "maximum iterations reached"           # osqp's own words


@pytest.mark.parametrize("kwargs, match", [
    ({"window": 500}, "longer than the record"),
    ({"window": 1}, "at least 2"),
    ({"window": 2.5}, "window"),
    ({"solver": "daqp"}, "unknown MHE solver"),
    ({"solver": "qpoases", "formulation": "banded"}, "mhe_formulation"),
    ({"regularization": -1.0}, "regularization"),
    ({"regularization": "best"}, "regularization"),
    ({"window": 30, "step": 0}, "mhe_step"),
    ({"window": 30, "step": 31}, "mhe_step"),
    ({"mhe_regularization": "ridge"}, "mhe_regularization"),
    ({"nonnegative": "yes"}, "nonnegative"),
    ({"load_cap": -5.0}, "load_cap"),
    ({"rate_penalty": -1.0}, "rate_penalty"),
    ({"window": "a while"}, "window"),
    ({"influence_lines": "x.csv"}, "do not apply"),
])
def test_bad_settings_raise_value_errors_naming_the_field_before_any_build(kwargs, match, monkeypatch):
    prob, rec, *_ = small_record()

    def no_build(*_a, **_k):
        raise AssertionError("a window problem was built before the settings were checked")

    monkeypatch.setattr(M.estimator, "window_qp", no_build)     # where the estimator looks it up
    with pytest.raises(ValueError, match=match):
        api.identify(prob, rec, method="mhe", **{"regularization": 1e-3, **kwargs})


def test_the_window_problem_is_built_once_per_structure(monkeypatch):
    prob, rec, *_ = small_record()
    other = small_record(seed=7)[1]
    built = []
    original = M.WindowQP.__init__

    def counting(self, structure):
        built.append(structure)
        original(self, structure)

    monkeypatch.setattr(M.WindowQP, "__init__", counting)
    M.QP_CACHE.clear()
    kw = dict(method="mhe", regularization=1e-3, window=33, step=3, solver="osqp")
    first = api.identify(prob, rec, **kw)
    second = api.identify(prob, other, **{**kw, "regularization": 0.1})    # data and lambda only
    assert len(built) == 1 and first.info["windows"] > 20
    assert not first.info["build_cached"] and second.info["build_cached"]
    api.identify(prob, rec, **{**kw, "window": 34})
    assert len(built) == 2


def test_identify_cli_mhe_writes_window_times_and_the_real_time_factor(tmp_path):
    from bwim.cli import main

    problem_file = ROOT / "problems" / "two_moving_forces.toml"
    assert main(["simulate", str(problem_file), "--out", str(tmp_path)]) == 0
    assert main(["identify", str(problem_file), "--measurements", str(tmp_path / "measurements.csv"),
                 "--truth", str(tmp_path / "truth.csv"), "--method", "mhe", "--window", "40",
                 "--solver", "osqp", "--lambda", "0.05", "--modes", "8", "--out", str(tmp_path)]) == 0
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["method"] == "mhe" and s["solver"] == "osqp" and s["lambda"] == 0.05 and s["window"] == 40
    assert 0 < s["window_solve_time_median_s"] <= s["window_solve_time_max_s"]
    assert s["real_time_factor"] > 0 and s["windows"] >= 2
    assert s["window_status_counts"] == {"solved": s["windows"]}
    assert s["window_statuses"] == ["solved"] * s["windows"]
    assert len(s["load_errors_percent"]) == 2 and all(e < 10 for e in s["load_errors_percent"])
    assert (tmp_path / "loads.csv").read_text().splitlines()[0] == "t,P_1,P_2"


# ------------------------------------------------------------------ the window at its structural cost
def _packed_window(static=True, W=25, s0=40, seed=1):
    """A window's parameter vector with a non-trivial prior (the exact arrival cost after s0 samples)."""
    _, rec, model, st, _ = small_record()
    g = model.moment_scale
    z = rec.measured_moments / g / 1e5
    rho_i = model.load_penalty(1e-2) / g**2
    est = M.MovingHorizonEstimator(st, model.load_penalty(1e-2), g, W, solver="direct",
                                   regularization="usc" if static else "tikhonov")
    qp, _ = M.window_qp(est.structure)
    prior = M.ArrivalCost(st.F, st.Q / g, rho_i, st.n_axles, static, F_blocks=st.F_blocks)
    prior.advance(z[:s0], st.G[:s0], st.D[:s0] / g, st.active[:s0])
    sl = slice(s0, s0 + W)
    kw = dict(Psi=prior.Psi, A=prior.A + np.eye(st.n_axles) * 1e-3, b=prior.b) if static else {}
    p = qp.pack(est._f_values, st.Q / g, z[sl], st.G[sl], st.D[sl] / g, st.active[sl], prior.xhat, prior.L,
                rho_i, **kw)
    return qp, p


@pytest.mark.parametrize("static", [True, False], ids=["usc", "tikhonov"])
def test_direct_window_data_in_numpy_equal_the_casadi_condensing(static):
    """DirectWindow's NumPy QP data (H, g and the map back to e) are CondensedWindow's CasADi graph's."""
    qp, p = _packed_window(static)
    assert isinstance(qp, M.DirectWindow)
    H, g, CY = qp.numeric_data(p)
    KB = qp.prior_map(CY)
    out = qp.data(p)
    ref_H, ref_g, ref_KB = np.asarray(out[0]), np.asarray(out[1]).ravel(), np.asarray(out[4])
    np.testing.assert_allclose(H, ref_H, rtol=0, atol=1e-12 * np.abs(ref_H).max())
    np.testing.assert_allclose(g, ref_g, rtol=0, atol=1e-12 * np.abs(ref_g).max())
    np.testing.assert_allclose(KB, ref_KB, rtol=0, atol=1e-10 * np.abs(ref_KB).max())


def test_direct_window_solution_is_the_unbounded_qp_minimiser():
    """Without bounds the direct solve satisfies H v = -g to round-off (qpOASES agrees to 1e-8)."""
    qp, p = _packed_window(True)
    lb, ub = qp.bounds(np.ones((qp.W, qp.a), bool), -np.inf, np.inf)
    sol = qp.solve(p, lb, ub)
    H, g, _ = qp.numeric_data(p)
    assert sol.success and sol.status == "solved"
    assert np.linalg.norm(H @ sol.x + g) <= 1e-10 * np.linalg.norm(g)


@pytest.mark.parametrize("static", [True, False], ids=["usc", "tikhonov"])
def test_arrival_cost_over_a_block_equals_sample_by_sample(static):
    """ArrivalCost.advance over T samples gives T calls of step's covariance, mean, Psi, A, b."""
    _, rec, model, st, _ = small_record()
    g = model.moment_scale
    z = rec.measured_moments / g / 1e5
    rho_i = model.load_penalty(1e-2) / g**2
    one = M.ArrivalCost(st.F, st.Q / g, rho_i, st.n_axles, static, F_blocks=st.F_blocks)
    blk = M.ArrivalCost(st.F, st.Q / g, rho_i, st.n_axles, static, F_blocks=st.F_blocks)
    for s, e in ((0, 7), (7, 27), (27, 47), (47, 50)):        # before, as and after axles enter
        for j in range(s, e):
            one.step(z[j], st.G[j], st.D[j] / g, st.active[j])
        blk.advance(z[s:e], st.G[s:e], st.D[s:e] / g, st.active[s:e])
    S1, S2 = one.L @ one.L.T, blk.L @ blk.L.T
    np.testing.assert_allclose(S2, S1, rtol=0, atol=1e-11 * np.abs(S1).max())
    np.testing.assert_allclose(blk.xhat, one.xhat, rtol=0, atol=1e-11 * np.abs(one.xhat).max())
    if static:
        for name in ("Psi", "A", "b"):
            ref = getattr(one, name)
            np.testing.assert_allclose(getattr(blk, name), ref, rtol=0, atol=1e-10 * np.abs(ref).max(), err_msg=name)
    assert blk.steps == one.steps == 50 and np.array_equal(blk.seen, one.seen)


def test_default_mhe_reproduces_dp_usc_on_the_last_window():
    """The default solver (direct) with the exact arrival cost: the last window is DP+USC's."""
    _, rec, model, st, _ = small_record()
    z = rec.measured_moments
    rho = model.load_penalty(1e-2)
    dp = D.TikhonovDP(st, rho, model.moment_scale)
    whole, _, rep = D.updated_static_component(dp, z, tolerance=1e-13)
    res = M.MovingHorizonEstimator(st, rho, model.moment_scale, 30, step=5).run(z)
    assert M.DEFAULT_SOLVER == "direct"
    assert rel_err(res.last_window_loads, whole[-30:]) < 1e-9
    np.testing.assert_allclose(res.static_component, D.axle_means(whole, st.active), rtol=1e-9)
