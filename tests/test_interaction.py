"""Acceptance tests of the coupled crossing (issue 2): bwim.model.interaction, bwim.api, bwim.cli.

Truths used here are not computed with the code under test:

* the closed-form modal series of a constant force moving over a damped simply supported
  Euler-Bernoulli beam (Fryba, *Vibration of solids and structures under moving loads*, ch. 1),
  written out below mode by mode: forced harmonic part plus the damped transient that makes the
  beam start at rest, and free vibration once the force has left;
* the damping ratio given in the problem (logarithmic decrement of the free decay);
* the static axle loads of the half-car, (m_1 + a_2 m_v) g and (m_2 + a_1 m_v) g (Eq. 3.43),
  and the triangular influence line of Eq. 3.56, both written out here;
* the dense nodal NumPy implementation (bwim.model.interaction_numpy, which shares no step code with the
  CasADi graph) and central finite differences for the CasADi derivatives.

Problems are built from the TOML dict of problems/reference.toml, so the tests use the same
interface a user does.  Timings belong to scripts/benchmark_forward.py, not here.
"""
from __future__ import annotations

import copy
import importlib.util
import json
from pathlib import Path
import tomllib

import casadi as ca
import numpy as np
import pytest

import bwim
from bwim import api
from bwim.model import interaction
from bwim.model.bridge import Beam
from bwim.cli import main as cli_main
from bwim.conventions import GRAVITY
from bwim.model.interaction_numpy import simulate_crossing_numpy
from bwim.problem import load_problem, problem_from_dict
from bwim.model.vehicle import HalfCar

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "problems" / "reference.toml"
L, EI, RHOA = 30.0, 1.274916e11, 12000.0
MID = 1  # index of the mid-span sensor (15 m) in the reference problem's [sensors].positions


# ----------------------------------------------------------------------------- helpers
def reference_dict() -> dict:
    with REFERENCE.open("rb") as fh:
        return tomllib.load(fh)


def problem(**sections):
    """The reference problem with whole sections or single keys replaced.

    ``problem(road={"profile": "ISO-B"})`` updates keys of ``[road]``; a value ``None`` for a
    section removes it; ``forces=[...]`` replaces the vehicle by moving forces (``[vehicle]``
    then keeps only ``speed``)."""
    d = reference_dict()
    if "forces" in sections:
        d["vehicle"] = {"speed": d["vehicle"]["speed"]}
    for name, value in sections.items():
        if value is None:
            d.pop(name, None)
        elif isinstance(value, dict):
            d.setdefault(name, {}).update(value)
        else:
            d[name] = value
    return problem_from_dict(d)


def constant_force_problem(speed, force=1.0e5, damping=0.02, tail=0.0):
    return problem(vehicle={"speed": float(speed)}, forces=[{"offset": 0.0, "static": force}],
                   bridge={"damping_ratio": damping}, simulation={"tail": tail})


def midspan_translation(record, prob) -> np.ndarray:
    """Mid-span deflection [m, down]: the translation DOF of the node at L/2 (node 15 of 30)."""
    beam = Beam(prob.bridge)
    node = prob.bridge.elements // 2
    col = int(np.flatnonzero(beam.free_dofs == 2 * node)[0])
    return record.bridge_displacements[:, col]


def fryba_series(x, t, force, speed, xi, n_modes, span=L, ei=EI, rho_a=RHOA):
    """Deflection w(x, t) [m, down] and sagging moment M(x, t) [N m] of a simply supported beam
    under a constant force ``force`` entering at x = 0 at t = 0 with ``speed``, from rest.

    w = sum_j q_j(t) sin(j pi x / L), with modal mass rhoA L / 2:
        q_j'' + 2 xi w_j q_j' + w_j^2 q_j = (2 F / (rhoA L)) sin(W_j t)   for 0 <= t <= L/v,
    W_j = j pi v / L, w_j = (j pi / L)^2 sqrt(EI / rhoA); q_j(0) = q_j'(0) = 0, free decay after
    the force has left.  M = -EI w'' = EI sum_j q_j (j pi / L)^2 sin(j pi x / L); that series
    converges only as 1/j^2, so its quasi-static part, whose sum is F IL(vt, x) (the series of
    the static moment), is summed in closed form and only q_j - q_j,static by modes.
    """
    j = np.arange(1, n_modes + 1)[:, None]
    w = (j * np.pi / span) ** 2 * np.sqrt(ei / rho_a)
    wd = w * np.sqrt(1 - xi**2)
    om = j * np.pi * speed / span
    f0 = 2 * force / (rho_a * span)
    den = (w**2 - om**2) ** 2 + (2 * xi * w * om) ** 2
    a = f0 * 2 * xi * w * om / den                                  # q_h(0) = -q_p(0)
    b = (-f0 * (w**2 - om**2) * om / den + xi * w * a) / wd        # q_h'(0) = -q_p'(0)

    def forced(tt):
        e = np.exp(-xi * w * tt)
        cs, sn = np.cos(wd * tt), np.sin(wd * tt)
        q = f0 * ((w**2 - om**2) * np.sin(om * tt) - 2 * xi * w * om * np.cos(om * tt)) / den \
            + e * (a * cs + b * sn)
        qd = f0 * om * ((w**2 - om**2) * np.cos(om * tt) + 2 * xi * w * om * np.sin(om * tt)) / den \
            + e * (-xi * w * (a * cs + b * sn) + wd * (-a * sn + b * cs))
        return q, qd

    t = np.asarray(t, dtype=float)[None, :]
    t_exit = span / speed
    on = t <= t_exit
    q_on, _ = forced(np.minimum(t, t_exit))
    q_t, qd_t = forced(np.array([[t_exit]]))
    tau = np.maximum(t - t_exit, 0.0)
    q_off = np.exp(-xi * w * tau) * (q_t * np.cos(wd * tau) + (qd_t + xi * w * q_t) / wd * np.sin(wd * tau))
    q = np.where(on, q_on, q_off)
    q_static = np.where(on, f0 * np.sin(om * np.minimum(t, t_exit)) / w**2, 0.0)
    shape = np.sin(j * np.pi * x / span)
    deflection = (shape * q).sum(axis=0)
    moment = force * influence_line(speed * t[0], x, span) * on[0] \
        + (ei * (j * np.pi / span) ** 2 * shape * (q - q_static)).sum(axis=0)
    return deflection, moment


def influence_line(x, xs, span=L):
    """Eq. 3.56: static sagging moment at section xs per unit load at x (zero off the span)."""
    x = np.asarray(x, dtype=float)
    il = np.where(x <= xs, x - x * xs / span, xs - x * xs / span)
    return np.where((x >= 0) & (x <= span), il, 0.0)


def half_car_static_loads(v: dict) -> np.ndarray:
    """Eq. 3.43 from the [vehicle] table: a_1 S = cg_from_front_axle, a_2 = 1 - a_1."""
    a1 = v["cg_from_front_axle"] / v["axle_spacing"]
    return np.array([(v["axle_masses"][0] + (1 - a1) * v["body_mass"]) * GRAVITY,
                     (v["axle_masses"][1] + a1 * v["body_mass"]) * GRAVITY])


def peaks(signal, t):
    """Local maxima refined by a parabola through the three samples around each."""
    i = np.flatnonzero((signal[1:-1] > signal[:-2]) & (signal[1:-1] >= signal[2:])) + 1
    y0, y1, y2 = signal[i - 1], signal[i], signal[i + 1]
    curv = y0 - 2 * y1 + y2
    shift = 0.5 * (y0 - y2) / curv
    return t[i] + shift * (t[1] - t[0]), y1 - 0.25 * (y0 - y2) * shift


@pytest.fixture(scope="module")
def reference_record():
    return api.simulate(load_problem(REFERENCE))


# ----------------------------------------------------------------------------- moving force vs Fryba
@pytest.mark.parametrize("speed", [20.0, 40.0])
def test_constant_force_midspan_deflection_matches_fryba_series(speed):
    force = 1.0e5
    prob = constant_force_problem(speed, force)
    rec = api.simulate(prob)
    x = rec.axle_positions[:, 0]
    assert x[0] == pytest.approx(0.0) and x[-1] >= L - 1e-9
    w_fe = midspan_translation(rec, prob)
    w_series, _ = fryba_series(L / 2, x / speed, force, speed, 0.02, n_modes=50)
    peak = np.abs(w_series).max()
    assert np.abs(w_fe - w_series).max() <= 0.01 * peak
    # the comparison is meaningful: the series departs from the quasi-static deflection (the
    # closed-form P a (3 L^2 - 4 a^2) / (48 EI), a = min(x, L - x)) by much more than 1 %
    a = np.minimum(x, L - x)
    w_static = force * a * (3 * L**2 - 4 * a**2) / (48 * EI)
    assert np.abs(w_series - w_static).max() > 0.04 * peak


@pytest.mark.parametrize("speed", [20.0, 40.0])
def test_constant_force_peak_moment_matches_fryba_series(speed):
    force = 1.0e5
    prob = constant_force_problem(speed, force)
    rec = api.simulate(prob)
    x = rec.axle_positions[:, 0]
    for k, xs in enumerate(prob.sensor_positions):
        _, m_series = fryba_series(xs, x / speed, force, speed, 0.02, n_modes=100)
        assert rec.moments[:, k].max() == pytest.approx(m_series.max(), rel=0.015), xs
        assert np.abs(rec.moments[:, k] - m_series).max() <= 0.015 * m_series.max(), xs


# ----------------------------------------------------------------------------- free decay
@pytest.mark.parametrize("xi1", [0.02, 0.05])
def test_free_decay_of_mode_one_gives_the_damping_ratio(xi1):
    """After the force has left, mid-span shows mode 1 alone: mode 2 has a node there and modes
    3.. are given 40 % damping (the damping list's last value holds for the higher modes), so
    they are gone within a few hundredths of a second."""
    speed = 30.0
    prob = constant_force_problem(speed, damping=[xi1, 0.4], tail=2.5)
    rec = api.simulate(prob)
    off = rec.axle_positions[:, 0] > L + 0.1 * speed   # 0.1 s after the force has left
    t, w = rec.t[off], midspan_translation(rec, prob)[off]
    tp, wp = peaks(w, t)
    assert wp.size >= 8
    # the log of successive peaks falls on a line (one mode), slope = -delta per cycle
    n = np.arange(wp.size)
    slope, icpt = np.polyfit(n, np.log(wp), 1)
    assert np.abs(np.log(wp) - (slope * n + icpt)).max() < 1e-3
    delta = -slope
    xi = delta / np.sqrt(4 * np.pi**2 + delta**2)
    assert xi == pytest.approx(xi1, rel=0.02)
    # and it is mode 1: damped frequency of the closed-form first mode (FE and Newmark both
    # within 0.1 % of it at this mesh and step)
    omega1 = (np.pi / L) ** 2 * np.sqrt(EI / RHOA)
    period = np.diff(tp).mean()
    assert 2 * np.pi / period == pytest.approx(omega1 * np.sqrt(1 - xi1**2), rel=0.002)


# ----------------------------------------------------------------------------- smooth road
def test_smooth_road_mean_axle_force_on_bridge_equals_static_load(reference_record):
    rec = reference_record
    static = half_car_static_loads(reference_dict()["vehicle"])
    np.testing.assert_allclose(rec.static_axle_loads, static, rtol=1e-12)
    for i in range(2):
        on = (rec.axle_positions[:, i] >= 0) & (rec.axle_positions[:, i] <= L)
        assert on.sum() > 1000
        assert rec.axle_forces[on, i].mean() == pytest.approx(static[i], rel=0.005)
        # the forces do vary dynamically (the mean is not trivially the static load)
        assert np.ptp(rec.axle_forces[on, i]) > 1e-3 * static[i]


def test_half_car_matrices_are_symmetric_for_any_parameters():
    rng = np.random.default_rng(5)
    ref = load_problem(REFERENCE).passages[0].vehicle
    cars = [ref]
    for _ in range(5):
        spacing = rng.uniform(2, 8)
        cars.append(HalfCar(body_mass=rng.uniform(1e3, 4e4), pitch_inertia=rng.uniform(1e4, 5e5),
                            axle_masses=tuple(rng.uniform(300, 3000, 2)), axle_spacing=spacing,
                            cg_from_front_axle=rng.uniform(0.1, 0.9) * spacing,
                            suspension_stiffness=tuple(rng.uniform(1e5, 1e7, 2)),
                            suspension_damping=tuple(rng.uniform(1e3, 1e5, 2)),
                            tyre_stiffness=tuple(rng.uniform(1e6, 1e7, 2)),
                            tyre_damping=tuple(rng.uniform(1e2, 1e4, 2))))
    for car in cars:
        m, c, k, *_ = car.numeric_matrices()
        for mat in (m, c, k):
            assert mat.shape == (4, 4)
            np.testing.assert_allclose(mat, mat.T, rtol=0, atol=1e-12 * np.abs(mat).max())
        assert np.all(np.linalg.eigvalsh(m) > 0)
        # the suspension alone has two rigid-body modes (the car floats without its tyres)
        assert np.all(np.linalg.eigvalsh(k) > -1e-9 * np.abs(k).max())


def test_very_stiff_bridge_keeps_axle_forces_at_static_loads(reference_record):
    """EI x 1e6.  Tolerance: the largest force change an axle could see is its tyre stiffness
    times the bridge's static mid-span deflection under the whole vehicle, k_t delta with
    delta = (N_1 + N_2) L^3 / (48 EI) (the contact point sinks by delta and the axle does not
    follow at all); here that is ~4e-8 of the static load.  The step must resolve the stiff
    bridge's first mode (5.7 kHz): h = 1/60 ms, modes_resolved = 1."""
    d = reference_dict()
    stiff_ei = EI * 1e6
    static = half_car_static_loads(d["vehicle"])
    kt = np.array(d["vehicle"]["tyre_stiffness"])

    def bound(ei):
        return kt * static.sum() * L**3 / (48 * ei) / static

    prob = problem(bridge={"flexural_rigidity": stiff_ei}, vehicle={"speed": 40.0},
                   simulation={"time_step": 1.0e-3 / 60, "modes_resolved": 1})
    rec = api.simulate(prob)
    dev = np.abs(rec.axle_forces / static[None, :] - 1).max(axis=0)
    assert np.all(dev <= bound(stiff_ei)), (dev, bound(stiff_ei))
    # on the reference bridge the same measure is far larger: the check discriminates
    dev_ref = np.abs(reference_record.axle_forces / static[None, :] - 1).max(axis=0)
    assert np.all(dev_ref > 1e4 * bound(stiff_ei))


# ----------------------------------------------------------------------------- CasADi vs NumPy
def test_casadi_crossing_agrees_with_numpy_on_iso_b_road():
    prob = problem(road={"profile": "ISO-B", "seed": 1})
    cas = interaction.simulate_crossing(prob)
    ref = simulate_crossing_numpy(prob)
    np.testing.assert_array_equal(cas["t"], ref["t"])
    for key in ("axle_forces", "moments", "R", "Y"):
        a, b = np.asarray(cas[key]), np.asarray(ref[key])
        assert a.shape == b.shape, key
        assert np.abs(a - b).max() <= 1e-8 * np.abs(b).max(), key
    # the road is rough enough to matter
    static = prob.static_axle_loads
    assert np.abs(ref["axle_forces"] / static - 1).max() > 0.05


# ----------------------------------------------------------------------------- derivatives
def crossing_arguments(f: ca.Function, inp, p):
    """The inputs of ``crossing_function`` by name (``road``: elevation and its rate under each
    axle, or the prescribed forces)."""
    by_name = {"p": p, "X": inp.X, "road": inp.road, "v": inp.speed}
    return [by_name[name] for name in f.name_in()]


def midspan_moment_function(prob):
    """(graph, inputs, k, m, with_derivatives) for the mid-span moment at step k, a time with
    both axles on the span: ``m(p)`` a CasADi Function through ``crossing_function`` and
    ``with_derivatives(indices)`` its value and forward derivatives in those entries of p."""
    beam = Beam(prob.bridge)
    grid = interaction.crossing_grid(prob, beam)
    inp = interaction.crossing_inputs(prob, grid)
    graph = interaction.crossing_graph(prob, grid)
    f = graph.crossing_function(grid.n_steps)
    k = int(np.argmin(np.abs(inp.X[0] - 0.6 * L)))
    assert 0 < inp.X[-1, k] < L
    p = ca.MX.sym("p", inp.p.size)
    m_k = f(*crossing_arguments(f, inp, p))[2][MID, k]

    def with_derivatives(which):
        seeds = np.zeros((inp.p.size, len(which)))
        seeds[which, range(len(which))] = 1.0
        out = ca.Function("dm", [p], [m_k, ca.jtimes(m_k, p, ca.DM(seeds))])(inp.p)
        return float(out[0]), np.asarray(out[1]).ravel()

    return graph, inp, k, ca.Function("m", [p], [m_k]), with_derivatives


def central_difference(fun, p0, idx, rel=1e-4):
    """(f(p + h e_i) - f(p - h e_i)) / 2h with h = rel |p_i|: relative steps of 1e-4 keep the
    truncation error (h^2 times the third derivative) at a few 1e-6 here, round-off below it."""
    step = rel * abs(p0[idx])
    up, down = p0.copy(), p0.copy()
    up[idx] += step
    down[idx] -= step
    return (fun(up) - fun(down)) / (2 * step)


def test_casadi_derivative_of_midspan_moment_matches_finite_difference():
    prob = problem(road={"profile": "ISO-B", "seed": 2})
    graph, inp, k, m_fun, with_derivatives = midspan_moment_function(prob)
    i_ei = 0
    i_body = 2 + HalfCar.parameter_names.index("body_mass")
    i_ks1 = 2 + HalfCar.parameter_names.index("K_s1")
    assert inp.p[i_ei] == EI and inp.p[i_body] == 17735.0 and inp.p[i_ks1] == 2.47e6
    which = [i_ei, i_body, i_ks1]
    m0, grad = with_derivatives(which)
    # the moment itself is the record's (same graph, same inputs)
    _, _, moments = graph.run(inp.p, inp.X, inp.road, inp.speed)
    assert m0 == pytest.approx(moments[MID, k], rel=1e-12)
    for col, idx in enumerate(which):
        fd = central_difference(lambda q: float(m_fun(q)), inp.p, idx)
        assert grad[col] != 0
        assert grad[col] == pytest.approx(fd, rel=2e-5), ("EI", "body_mass", "K_s1")[col]


def test_derivative_in_tyre_parameters_includes_the_road_forcing():
    """The record's derivative in K_t1 and C_t2 on a rough road, against finite differences of
    whole re-simulated crossings (the problem's tyre stiffness or damping changed, road forcing
    and all)."""
    names = ("K_t1", "C_t2")
    prob = problem(road={"profile": "ISO-B", "seed": 2})
    _, inp, k, _, with_derivatives = midspan_moment_function(prob)
    which = [2 + HalfCar.parameter_names.index(n) for n in names]
    _, grad = with_derivatives(which)

    def record_moment(q):
        d = reference_dict()
        d["road"] = {"profile": "ISO-B", "seed": 2}
        d["vehicle"]["tyre_stiffness"] = [q[which[0]], d["vehicle"]["tyre_stiffness"][1]]
        d["vehicle"]["tyre_damping"] = [d["vehicle"]["tyre_damping"][0], q[which[1]]]
        return interaction.simulate_crossing(problem_from_dict(d))["moments"][k, MID]

    for col, idx in enumerate(which):
        fd = central_difference(record_moment, inp.p, idx)
        assert grad[col] == pytest.approx(fd, rel=2e-5), names[col]


# ----------------------------------------------------------------------------- static limit
def test_very_slow_crossing_gives_influence_line_moments():
    """1 m/s with 10 % damping: what is left of the dynamics is the entry transient (the static
    response starts rising with a jump in slope, ~ N v / (2 omega_1) of moment, 0.15 % of the
    peak) and the viscous lag of order 2 xi W_1 / omega_1 (0.03 %); heavier damping would make the
    lag grow.  Tolerance 0.5 % of each sensor's static peak."""
    d = reference_dict()
    prob = problem(vehicle={"speed": 1.0}, bridge={"damping_ratio": 0.1},
                   measurement={"sampling_rate": 200.0})
    rec = api.simulate(prob)
    static = half_car_static_loads(d["vehicle"])
    for k, xs in enumerate(prob.sensor_positions):
        m_static = (influence_line(rec.axle_positions, xs) * static[None, :]).sum(axis=1)
        assert np.abs(rec.moments[:, k] - m_static).max() <= 0.005 * m_static.max(), xs


# ----------------------------------------------------------------------------- graph reuse
def test_second_simulation_of_same_structure_reuses_the_built_graph(monkeypatch):
    built = []

    class CountingGraph(interaction.CrossingGraph):
        def __init__(self, *args, **kwargs):
            built.append(args[0])
            super().__init__(*args, **kwargs)

    interaction.GRAPH_CACHE.clear()
    monkeypatch.setattr(interaction, "CrossingGraph", CountingGraph)
    first = problem()
    second = problem(vehicle={"speed": 27.0}, road={"profile": "ISO-C", "seed": 7})
    rec1 = api.simulate(first)
    assert len(built) == 1 and interaction.GRAPH_CACHE.info().size == 1
    rec2 = api.simulate(second)
    assert len(built) == 1 and interaction.GRAPH_CACHE.info().size == 1     # no second build
    assert interaction.GRAPH_CACHE.info().hits == 1
    beam = Beam(first.bridge)
    g1 = interaction.crossing_graph(first, interaction.crossing_grid(first, beam))
    g2 = interaction.crossing_graph(second, interaction.crossing_grid(second, beam))
    assert g1 is g2
    assert rec2.n_samples != rec1.n_samples                     # a different record all the same
    # a structural change (sensor positions) does build a new graph
    api.simulate(problem(sensors={"positions": [10.0, 20.0]}))
    assert len(built) == 2 and interaction.GRAPH_CACHE.info().size == 2


# ----------------------------------------------------------------------------- determinism, noise
def test_same_seeds_give_identical_records():
    kw = dict(road={"profile": "ISO-B", "seed": 3},
              measurement={"noise_level": 0.05, "noise_seed": 11})
    a, b = api.simulate(problem(**kw)), api.simulate(problem(**kw))
    for name in ("t", "measured_moments", "moments", "axle_positions", "axle_forces",
                 "bridge_displacements", "vehicle_dofs"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    other_noise = api.simulate(problem(road=kw["road"],
                                       measurement={"noise_level": 0.05, "noise_seed": 12}))
    np.testing.assert_array_equal(other_noise.moments, a.moments)
    assert not np.allclose(other_noise.measured_moments, a.measured_moments)
    other_road = api.simulate(problem(road={"profile": "ISO-B", "seed": 4},
                                      measurement=kw["measurement"]))
    assert np.abs(other_road.axle_forces - a.axle_forces).max() > 1e-3 * a.static_axle_loads.min()


def test_noise_has_std_ep_times_std_of_moments(reference_record):
    ep = 0.05
    rec = api.simulate(problem(measurement={"noise_level": ep, "noise_seed": 4}))
    np.testing.assert_array_equal(rec.moments, reference_record.moments)
    noise = rec.measured_moments - rec.moments
    n = noise.shape[0]
    expected = ep * rec.moments.std(axis=0)
    # sample std of n normal draws: relative standard error 1/sqrt(2(n-1)); allow 4 of them
    np.testing.assert_allclose(noise.std(axis=0), expected, rtol=4 / np.sqrt(2 * (n - 1)))
    assert np.all(np.abs(noise.mean(axis=0)) <= 4 * expected / np.sqrt(n))
    # independent between sensors
    corr = np.corrcoef(noise.T)
    assert np.abs(corr[np.triu_indices(3, 1)]).max() < 4 / np.sqrt(n)


# ----------------------------------------------------------------------------- bad input
def _without(section, key):
    d = reference_dict()
    del d[section][key]
    return d


def _with(section, key, value):
    d = reference_dict()
    d[section][key] = value
    return d


@pytest.mark.parametrize("data, field", [
    (_with("vehicle", "body_mass", -17735.0), "vehicle.body_mass"),
    (_with("vehicle", "axle_masses", [1500.0, -1.0]), r"vehicle.axle_masses\[1\]"),
    (_with("bridge", "mass_per_length", -12000.0), "bridge.mass_per_length"),
    (_with("sensors", "positions", [7.5, 31.0]), "sensors.positions"),
    (_with("sensors", "positions", [0.0, 15.0]), "sensors.positions"),
    (_with("vehicle", "speed", 0.0), "vehicle.speed"),
    (_with("bridge", "flexural_rigidity", float("nan")), "bridge.flexural_rigidity"),
    (_with("vehicle", "tyre_stiffness", [float("nan"), 4.6e6]), "vehicle.tyre_stiffness"),
    (_with("road", "profile", "ISO-Z"), "road.profile"),
    (_without("bridge", "span"), "bridge.span"),
    (_without("vehicle", "suspension_stiffness"), "vehicle.suspension_stiffness"),
], ids=["negative body mass", "negative axle mass", "negative rhoA", "sensor beyond span",
        "sensor on support", "zero speed", "NaN EI", "NaN tyre stiffness", "unknown road class",
        "missing span", "missing suspension stiffness"])
def test_bad_problem_raises_value_error_naming_the_field(data, field):
    with pytest.raises(ValueError, match=field):
        problem_from_dict(data)


def test_nan_in_a_toml_file_raises_naming_the_field(tmp_path):
    text = REFERENCE.read_text().replace("mass_per_length = 12000.0", "mass_per_length = nan")
    assert "nan" in text
    path = tmp_path / "nan.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match="bridge.mass_per_length"):
        load_problem(path)


@pytest.mark.parametrize("sim, meas", [
    ({"time_step": 0.005}, {"sampling_rate": 100.0}),      # 5 ms: bridge mode 3 is 51 Hz
    ({"modes_resolved": 12}, {}),                          # default 1 ms, mode 12 is ~820 Hz
], ids=["explicit step", "more modes than the default step resolves"])
def test_time_step_too_coarse_for_the_modes_kept_raises(sim, meas):
    prob = problem(simulation=sim, measurement=meas)
    with pytest.raises(ValueError, match=r"simulation\.time_step.*too coarse"):
        api.simulate(prob)


def test_time_step_not_dividing_the_sampling_interval_raises():
    prob = problem(simulation={"time_step": 3.0e-4})
    with pytest.raises(ValueError, match=r"simulation\.time_step.*divide"):
        api.simulate(prob)


def test_road_csv_not_covering_the_approach_raises(tmp_path):
    """The rear axle starts S = 4.26 m before the left support: a profile from x = 0 misses it."""
    x = np.arange(0.0, 60.0, 0.05)
    csv = tmp_path / "road_from_zero.csv"
    np.savetxt(csv, np.column_stack([x, 1e-3 * np.sin(x)]), delimiter=",", header="x,r", comments="")
    prob = problem(road={"profile": str(csv)})
    with pytest.raises(ValueError, match=r"road.*road_from_zero\.csv.*-4\.26"):
        api.simulate(prob)
    # the same profile extended over the approach is accepted
    x = np.arange(-10.0, 60.0, 0.05)
    np.savetxt(csv, np.column_stack([x, 1e-3 * np.sin(x)]), delimiter=",", header="x,r", comments="")
    rec = api.simulate(problem(road={"profile": str(csv)}))
    assert np.all(np.isfinite(rec.moments))


def test_cli_reports_bad_input_naming_the_field(tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_text(REFERENCE.read_text().replace("speed = 20.0", "speed = 0.0"))
    assert cli_main(["simulate", str(path), "--out", str(tmp_path / "out")]) == 2
    assert "vehicle.speed" in capsys.readouterr().err


# ----------------------------------------------------------------------------- CLI
def _read_csv(path):
    with path.open() as fh:
        header = fh.readline().strip().split(",")
    return header, np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)


def test_cli_simulate_writes_truth_measurements_and_summary(tmp_path, reference_record, capsys):
    out = tmp_path / "out"
    assert cli_main(["simulate", str(REFERENCE), "--out", str(out)]) == 0
    assert "100 %" in capsys.readouterr().err          # progress is shown
    header, truth = _read_csv(out / "truth.csv")
    assert header == ["t", "x_1", "x_2", "P_1", "P_2", "M_1", "M_2", "M_3"]
    rec = reference_record
    np.testing.assert_array_equal(truth[:, 0], rec.t)
    np.testing.assert_array_equal(truth[:, 1:3], rec.axle_positions)
    np.testing.assert_array_equal(truth[:, 3:5], rec.axle_forces)
    np.testing.assert_array_equal(truth[:, 5:8], rec.moments)
    # axle positions: front first, S behind, at the problem's speed and sampling rate
    np.testing.assert_allclose(truth[:, 1] - truth[:, 2], 4.26, rtol=1e-12)
    np.testing.assert_allclose(np.diff(truth[:, 0]), 1e-3, rtol=1e-9)
    np.testing.assert_allclose(np.diff(truth[:, 1]), 20.0e-3, rtol=1e-9)
    assert truth[0, 1] == pytest.approx(0.0, abs=1e-12) and truth[-1, 2] >= L

    header, meas = _read_csv(out / "measurements.csv")
    assert header == ["t", "M_1", "M_2", "M_3"]
    np.testing.assert_array_equal(meas, truth[:, [0, 5, 6, 7]])   # noise_level = 0

    summary = json.loads((out / "summary.json").read_text())
    for key in ("static_axle_loads_N", "peak_moments_Nm", "static_peak_moments_Nm",
                "dynamic_amplification", "run_time_s", "build_time_s"):
        assert key in summary, key
    static = half_car_static_loads(reference_dict()["vehicle"])
    np.testing.assert_allclose(summary["static_axle_loads_N"], static, rtol=1e-12)
    np.testing.assert_allclose(summary["peak_moments_Nm"], truth[:, 5:8].max(axis=0), rtol=1e-12)
    # static peak from Eq. 3.56 over a fine grid of front-axle positions
    xf = np.linspace(0, L + 4.26, 200001)
    pos = np.column_stack([xf, xf - 4.26])
    static_peak = [(influence_line(pos, xs) * static).sum(axis=1).max() for xs in (7.5, 15.0, 22.5)]
    np.testing.assert_allclose(summary["static_peak_moments_Nm"], static_peak, rtol=1e-3)
    np.testing.assert_allclose(summary["dynamic_amplification"],
                               truth[:, 5:8].max(axis=0) / np.array(static_peak), rtol=1e-3)
    assert summary["run_time_s"] > 0 and summary["build_time_s"] >= 0


@pytest.mark.skipif(importlib.util.find_spec("bwim.plots") is None,
                    reason="bwim.plots (written by another engineer) is not in this checkout")
def test_cli_simulate_plot_writes_png_figures(tmp_path):
    pytest.importorskip("matplotlib", reason="plotting needs the 'plot' extra (matplotlib)")
    out = tmp_path / "out"
    assert cli_main(["simulate", str(REFERENCE), "--out", str(out), "--plot"]) == 0
    pngs = sorted(out.glob("*.png"))
    assert pngs
    for png in pngs:
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 1000


def test_a_bump_in_the_road_first_presses_the_wheel_harder_onto_the_deck(tmp_path):
    """Road elevation is positive upward (bwim.conventions): climbing a bump compresses the tyre
    before the axle mass can follow, so the axle force on the bridge first rises above its
    static value, by about k_t r + c_t r' while the bump is short."""
    x = np.arange(-10.0, 60.0, 0.01)
    height, start, length = 0.01, 10.0, 0.5
    u = np.clip((x - start) / length, 0.0, 1.0)
    r = height * 0.5 * (1 - np.cos(2 * np.pi * u))          # a raised-cosine bump [m], up
    csv = tmp_path / "bump.csv"
    np.savetxt(csv, np.column_stack([x, r]), delimiter=",", header="x,r", comments="")
    prob = problem(road={"profile": str(csv)}, measurement={"sampling_rate": 2000.0})
    rec = api.simulate(prob)
    static = prob.static_axle_loads[0]
    xf = rec.axle_positions[:, 0]
    climbing = (xf > start) & (xf < start + length / 4)
    assert climbing.sum() > 5
    extra = rec.axle_forces[climbing, 0] - static
    assert np.all(extra > 0)
    # early on the ramp the axle barely moves: the extra force is close to k_t r + c_t r'
    (v,) = prob.passages
    kt, ct = v.vehicle.tyre_stiffness[0], v.vehicle.tyre_damping[0]
    r_under = np.interp(xf[climbing], x, r)
    rate = v.speed * np.gradient(r, x)
    push = kt * r_under + ct * np.interp(xf[climbing], x, rate)
    assert extra[-1] == pytest.approx(push[-1], rel=0.25)
    # before the bump the force is at its static value
    before = (xf > 5.0) & (xf < start - 0.5)
    assert np.abs(rec.axle_forces[before, 0] / static - 1).max() < 5e-3
