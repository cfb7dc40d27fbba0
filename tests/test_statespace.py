"""The discrete state-space bridge model (bwim.model.statespace, Eqs. 3.60-3.71, 3.75)."""
import math

import numpy as np
import pytest
import scipy.linalg

from bwim.model.bridge import Beam, BridgeParameters
from bwim.model.statespace import StateSpaceModel, loads_at_samples, zoh_discretise

PARAMS = BridgeParameters(span=30.0, flexural_rigidity=1.274916e11, mass_per_length=12000.0,
                          damping_ratio=0.02, elements=10)
SENSORS = [7.5, 15.0, 22.5]
H = 0.005


def simply_supported_moment(x_sensor, x_load, span):
    """Eq. 3.56: the static moment influence line of a simply supported span [m]."""
    x_load = np.asarray(x_load, dtype=float)
    return np.where(x_load <= x_sensor, x_load * (span - x_sensor) / span,
                    x_sensor * (span - x_load) / span)


def test_zoh_of_a_damped_oscillator_matches_the_closed_form_and_scipy_expm():
    w, xi, h = 7.0, 0.05, 0.013
    A = np.array([[0.0, 1.0], [-w**2, -2 * xi * w]])
    B = np.array([[0.0], [1.0]])
    F, Gamma = zoh_discretise(A, B, h)
    wd = w * math.sqrt(1 - xi**2)
    e = math.exp(-xi * w * h)
    c, s = math.cos(wd * h), math.sin(wd * h)
    F_exact = e * np.array([[c + xi * w / wd * s, s / wd],
                            [-w**2 / wd * s, c - xi * w / wd * s]])
    np.testing.assert_allclose(F, F_exact, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(F, scipy.linalg.expm(A * h), rtol=1e-12, atol=1e-14)
    # held unit force: Gamma = A^-1 (F - I) B (A invertible here; the model never inverts K*)
    np.testing.assert_allclose(Gamma, np.linalg.solve(A, (F - np.eye(2)) @ B), rtol=1e-10, atol=1e-16)


def test_full_fe_transition_matrix_is_the_exponential_of_k_star():
    model = StateSpaceModel(PARAMS, SENSORS, H)
    beam = Beam(PARAMS)
    n = beam.n_dof
    M, K, C = beam.mass_matrix, beam.stiffness_matrix, beam.damping_matrix
    kstar = np.block([[np.zeros((n, n)), np.eye(n)],
                      [-np.linalg.solve(M, K), -np.linalg.solve(M, C)]])
    T = model.state_scale
    F_phys = model.F * T[:, None] / T[None, :]
    F_ref = scipy.linalg.expm(kstar * H)
    for rows in (slice(0, n), slice(n, 2 * n)):      # displacement and velocity blocks
        for cols in (slice(0, n), slice(n, 2 * n)):
            ref = F_ref[rows, cols]
            assert np.abs(F_phys[rows, cols] - ref).max() <= 1e-10 * np.abs(ref).max()
    # input: a constant nodal force held over h (Eq. 3.66 written with the inverse, for the check)
    B = np.vstack([np.zeros((n, n)), np.linalg.inv(M)])
    gamma_ref = np.linalg.solve(kstar, (scipy.linalg.expm(kstar * H) - np.eye(2 * n)) @ B)
    np.testing.assert_allclose(model.Gamma * T[:, None], gamma_ref, rtol=1e-6,
                               atol=1e-9 * np.abs(gamma_ref).max())


@pytest.mark.parametrize("modes", [0, 3])
def test_static_moments_are_exact_beam_theory(modes):
    model = StateSpaceModel(PARAMS, SENSORS, H, modes=modes)
    x = np.array([1.0, 4.4, 7.5, 9.9, 15.0, 21.3, 28.7])
    got = model.static_moments(x)
    for s, xs in enumerate(SENSORS):
        np.testing.assert_allclose(got[:, s], simply_supported_moment(xs, x, PARAMS.span),
                                   rtol=1e-8, atol=1e-9)


def test_modal_model_without_static_correction_misses_the_static_moment():
    model = StateSpaceModel(PARAMS, SENSORS, H, modes=3, static_correction=False)
    x = np.array([7.0, 15.0])
    exact = np.stack([simply_supported_moment(xs, x, PARAMS.span) for xs in SENSORS], axis=1)
    assert np.abs(model.static_moments(x) - exact).max() > 1e-3 * np.abs(exact).max()


def crossing(model, offsets=(0.0, 4.0), speed=20.0, n=260):
    t = np.arange(n) * model.h
    pos = speed * t[:, None] - np.asarray(offsets)[None, :]
    loads = 1e5 * (1 + 0.1 * np.sin(2 * np.pi * 3.0 * t))[:, None] * np.ones(len(offsets))
    return model.stages(pos), loads


def test_all_modes_reproduce_the_full_fe_model():
    full = StateSpaceModel(PARAMS, SENSORS, H)
    modal = StateSpaceModel(PARAMS, SENSORS, H, modes=Beam(PARAMS).n_dof)
    st_f, loads = crossing(full)
    st_m, _ = crossing(modal)
    z_f, x_f = st_f.simulate(loads)
    z_m, x_m = st_m.simulate(loads)
    np.testing.assert_allclose(z_m, z_f, rtol=0, atol=1e-9 * np.abs(z_f).max())
    np.testing.assert_allclose(modal.physical_displacements(x_m), full.physical_displacements(x_f),
                               rtol=0, atol=1e-9 * np.abs(full.physical_displacements(x_f)).max())


def test_input_and_feedthrough_columns_superpose_for_any_number_of_axles():
    model = StateSpaceModel(PARAMS, SENSORS, H)
    pos = np.array([[-1.0, 3.2, 7.6, 31.0], [0.5, 12.0, 15.0, 29.9]])
    st = model.stages(pos)
    np.testing.assert_array_equal(st.active, (pos > 0) & (pos < PARAMS.span))
    for j in range(2):
        for i in range(4):
            if st.active[j, i]:
                np.testing.assert_allclose(st.G[j][:, i], model.input_matrix([pos[j, i]])[:, 0])
                np.testing.assert_allclose(st.D[j][:, i], model.feedthrough([pos[j, i]])[:, 0])
            else:
                assert not st.G[j][:, i].any() and not st.D[j][:, i].any()
    # the feedthrough is nonzero only for a load inside a sensor's element (7.5 m lies in [6, 9])
    assert np.abs(st.D[0][:, 2]).max() > 0 and not st.D[0][:, 1].any()


def test_load_of_sample_j_enters_moment_j_by_feedthrough_and_state_j_plus_1():
    model = StateSpaceModel(PARAMS, SENSORS, H)
    n = 12
    pos = np.full((n, 1), 7.6)  # inside the element of the 7.5 m sensor
    st = model.stages(pos)
    loads = np.zeros((n, 1))
    loads[5] = 1e5
    z, x = st.simulate(loads)
    assert not x[:6].any()                                   # X_0..X_5 untouched
    np.testing.assert_allclose(x[6], st.G[5][:, 0] * 1e5)    # X_6 = G_5 P_5
    np.testing.assert_allclose(z[5], st.D[5][:, 0] * 1e5)    # Z_5 = Q X_5 + D_5 P_5
    assert not z[:5].any()


def test_a_window_started_from_the_record_state_reproduces_the_record():
    model = StateSpaceModel(PARAMS, SENSORS, H, modes=5)
    st, loads = crossing(model)
    z, x = st.simulate(loads)
    w = st.window(100, 160)
    z_w, x_w = w.simulate(loads[100:160], x0=x[100])
    np.testing.assert_allclose(z_w, z[100:160], rtol=1e-12, atol=1e-12 * np.abs(z).max())
    np.testing.assert_allclose(x_w, x[100:161], rtol=1e-12, atol=1e-12 * np.abs(x).max())
    with pytest.raises(ValueError, match="window"):
        st.window(10, 5)


def test_scaled_states_are_of_order_one_per_unit_load():
    for modes in (0, 6):
        model = StateSpaceModel(PARAMS, SENSORS, H, modes=modes)
        st, loads = crossing(model)
        _, x = st.simulate(loads / 1e5)
        peak = np.abs(x).max(axis=0)
        assert peak.max() < 20 and np.median(peak) > 0.05


def test_moment_scale_is_the_rms_influence_line_peak():
    model = StateSpaceModel(PARAMS, SENSORS, H)
    peaks = np.array([xs * (PARAMS.span - xs) / PARAMS.span for xs in SENSORS])
    assert model.moment_scale == pytest.approx(math.sqrt(np.mean(peaks**2)), rel=1e-9)
    assert model.load_penalty(0.5) == pytest.approx(0.5 * 3 * model.moment_scale**2)


@pytest.mark.parametrize("kwargs, field", [
    ({"modes": 999}, "identification.modes"),
    ({"modes": -1}, "identification.modes"),
    ({"sample_interval": -0.01}, "sample_interval"),
    ({"sensor_positions": [40.0]}, "sensors.positions"),
])
def test_bad_settings_raise_value_errors_naming_the_field(kwargs, field):
    args = {"sensor_positions": SENSORS, "sample_interval": H}
    args.update(kwargs)
    modes = args.pop("modes", 0)
    with pytest.raises(ValueError, match=field):
        StateSpaceModel(PARAMS, args["sensor_positions"], args["sample_interval"], modes=modes)


def test_load_penalty_rejects_nonpositive_lambda():
    model = StateSpaceModel(PARAMS, SENSORS, H)
    with pytest.raises(ValueError, match="lambda"):
        model.load_penalty(0.0)


def test_loads_at_samples_recovers_a_linear_force_from_its_interval_means_exactly():
    # P_j = mean of f over [t_j, t_j + h) is f(t_j + h/2) for a linear f: the average of two
    # neighbouring intervals is then f(t_j) exactly; the first sample keeps P_j (h/2 ahead)
    h = 0.005
    t = np.arange(40) * h
    f = lambda tt: 2.0e4 + 3.0e5 * tt
    active = np.zeros((40, 2), dtype=bool)
    active[5:30, 0] = True
    active[12:40, 1] = True
    interval = np.where(active, f(t + h / 2)[:, None], np.nan)
    got = loads_at_samples(interval, active)
    assert np.array_equal(np.isfinite(got), active)
    for i, first in ((0, 5), (1, 12)):
        on = np.flatnonzero(active[:, i])
        np.testing.assert_allclose(got[on[1:], i], f(t[on[1:]]), rtol=1e-14)
        assert got[first, i] == interval[first, i]


def test_loads_at_samples_cuts_the_half_sample_lag_error_of_a_25_hz_force_to_a_quarter():
    h = 1 / 200
    t = np.arange(200) * h
    w = 2 * np.pi * 25
    f = lambda tt: 1.0 + 0.05 * np.sin(w * tt)
    interval = ((np.cos(w * t) - np.cos(w * (t + h))) * 0.05 / (w * h) + 1.0)[:, None]  # exact means
    lag = np.linalg.norm(interval[:, 0] - f(t))
    fixed = np.linalg.norm(loads_at_samples(interval)[1:, 0] - f(t[1:]))
    assert fixed < 0.3 * lag      # 0.26: the phase error goes, an amplitude error cos(w h / 2) stays
