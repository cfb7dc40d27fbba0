"""Unit tests of the 4-DOF half-car (bwim.model.vehicle.HalfCar) against independent derivations.

The stiffness and damping matrices are checked against (a) the Hessian of the springs' potential
energy (and the dampers' Rayleigh dissipation function), built with CasADi in this file, and (b)
the free-body equations 3.1-3.10 (with the ERRATA corrections) written out directly.
"""
from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
import scipy.linalg

from bwim.conventions import GRAVITY
from bwim.model.vehicle import HalfCar

REFERENCE = dict(
    body_mass=17735.0, pitch_inertia=1.47e5, axle_masses=(1500.0, 1500.0), axle_spacing=4.26,
    cg_from_front_axle=1.92, suspension_stiffness=(2.47e6, 4.23e6),
    suspension_damping=(3.0e4, 4.0e4), tyre_stiffness=(3.74e6, 4.6e6), tyre_damping=(3.9e3, 4.3e3))

# an asymmetric vehicle, every parameter distinct, to catch swapped indices
ODD = dict(
    body_mass=9000.0, pitch_inertia=6.1e4, axle_masses=(700.0, 1100.0), axle_spacing=5.3,
    cg_from_front_axle=3.4, suspension_stiffness=(1.1e6, 2.9e6),
    suspension_damping=(1.7e4, 2.3e4), tyre_stiffness=(2.2e6, 3.3e6), tyre_damping=(1.0e3, 2.0e3))


def car(**overrides) -> HalfCar:
    kw = dict(REFERENCE)
    kw.update(overrides)
    return HalfCar(**kw)


def suspension_hessians(params):
    """Hessians of V = 1/2 sum K_si e_i^2 and D = 1/2 sum C_si e_i'^2 over Y = (y_v, th, y_1, y_2).

    e_1 = y_v - th a_1 S - y_1, e_2 = y_v + th a_2 S - y_2 (Eq. 3.1: theta positive front up).
    """
    y = ca.SX.sym("y", 4)
    l1 = params["cg_from_front_axle"]
    l2 = params["axle_spacing"] - l1
    e1 = y[0] - y[1] * l1 - y[2]
    e2 = y[0] + y[1] * l2 - y[3]
    ks, cs = params["suspension_stiffness"], params["suspension_damping"]
    v = 0.5 * ks[0] * e1**2 + 0.5 * ks[1] * e2**2
    d = 0.5 * cs[0] * e1**2 + 0.5 * cs[1] * e2**2
    t = 0.5 * (params["body_mass"] * y[0]**2 + params["pitch_inertia"] * y[1]**2
               + params["axle_masses"][0] * y[2]**2 + params["axle_masses"][1] * y[3]**2)
    f = ca.Function("h", [y], [ca.hessian(v, y)[0], ca.hessian(d, y)[0], ca.hessian(t, y)[0]])
    return [np.array(a) for a in f(np.zeros(4))]


def free_body_forces(params, y, ydot):
    """Left-hand sides of Eqs. 3.2, 3.4, 3.7, 3.10 without inertia and tyre terms.

    From Eq. 3.1 (-f_s1 - f_s2 = m_v y_v''), Eq. 3.3 (f_s1 a_1 S - f_s2 a_2 S = I_v th''),
    Eq. 3.5 (f_s1 - f_t1 = m_1 y_1'') and Eq. 3.8 (f_s2 - f_t2 = m_2 y_2''), moved to the
    form M Y'' + (C Y' + K Y) = -f_t.
    """
    s = params["axle_spacing"]
    a1s = params["cg_from_front_axle"]
    a2s = s - a1s
    ks1, ks2 = params["suspension_stiffness"]
    cs1, cs2 = params["suspension_damping"]
    yv, th, y1, y2 = y
    vv, vt, v1, v2 = ydot
    fs1 = ks1 * (yv - th * a1s - y1) + cs1 * (vv - vt * a1s - v1)
    fs2 = ks2 * (yv + th * a2s - y2) + cs2 * (vv + vt * a2s - v2)
    return np.array([fs1 + fs2, -(fs1 * a1s - fs2 * a2s), -fs1, -fs2])


@pytest.mark.parametrize("params", [REFERENCE, ODD], ids=["reference", "odd"])
def test_matrices_are_symmetric(params):
    m, c, k, *_ = HalfCar(**params).numeric_matrices()
    for a in (m, c, k):
        np.testing.assert_array_equal(a, a.T)


@pytest.mark.parametrize("params", [REFERENCE, ODD], ids=["reference", "odd"])
def test_matrices_equal_energy_hessians(params):
    m, c, k, *_ = HalfCar(**params).numeric_matrices()
    k_ref, c_ref, m_ref = suspension_hessians(params)
    np.testing.assert_allclose(k, k_ref, rtol=1e-13, atol=1e-6)
    np.testing.assert_allclose(c, c_ref, rtol=1e-13, atol=1e-9)
    np.testing.assert_allclose(m, m_ref, rtol=1e-13, atol=0)


@pytest.mark.parametrize("params", [REFERENCE, ODD], ids=["reference", "odd"])
def test_matrices_reproduce_the_free_body_equations(params):
    m, c, k, *_ = HalfCar(**params).numeric_matrices()
    rng = np.random.default_rng(7)
    for _ in range(5):
        y = rng.normal(size=4) * np.array([1e-2, 1e-3, 1e-2, 1e-2])
        ydot = rng.normal(size=4) * 0.1
        lhs = c @ ydot + k @ y
        np.testing.assert_allclose(lhs, free_body_forces(params, y, ydot), rtol=1e-11,
                                   atol=1e-9 * np.abs(lhs).max())


def test_pitch_entry_uses_the_lever_arms_squared():
    # ERRATA on Eq. 3.11 entry (2,2): (K_s1 a_1^2 + K_s2 a_2^2) S^2, not ... S
    v = HalfCar(**ODD)
    _, c, k, *_ = v.numeric_matrices()
    l1, l2 = 3.4, 5.3 - 3.4
    assert k[1, 1] == pytest.approx(1.1e6 * l1**2 + 2.9e6 * l2**2, rel=1e-14)
    assert c[1, 1] == pytest.approx(1.7e4 * l1**2 + 2.3e4 * l2**2, rel=1e-14)


def test_tyre_vectors_and_geometry():
    v = HalfCar(**ODD)
    *_, kt, ct, _n = v.numeric_matrices()
    np.testing.assert_array_equal(kt, [2.2e6, 3.3e6])
    np.testing.assert_array_equal(ct, [1.0e3, 2.0e3])
    np.testing.assert_array_equal(v.axle_offsets, [0.0, 5.3])
    assert v.axle_dofs == (2, 3) and v.n_axles == 2 and v.n_dof == 4
    assert len(v.parameter_values) == len(v.parameter_names)


@pytest.mark.parametrize("params", [REFERENCE, ODD], ids=["reference", "odd"])
def test_static_loads_sum_to_total_weight(params):
    n = HalfCar(**params).static_axle_loads
    total = (params["body_mass"] + sum(params["axle_masses"])) * GRAVITY
    assert n.sum() == pytest.approx(total, rel=1e-14)
    assert np.all(n > 0)


@pytest.mark.parametrize("params", [REFERENCE, ODD], ids=["reference", "odd"])
def test_static_loads_balance_moments_about_the_centre_of_gravity(params):
    nf, nr = HalfCar(**params).static_axle_loads
    l1 = params["cg_from_front_axle"]
    l2 = params["axle_spacing"] - l1
    m1, m2 = params["axle_masses"]
    # body alone: the suspension forces (axle load minus axle weight) balance about its cg
    moment = (nf - m1 * GRAVITY) * l1 - (nr - m2 * GRAVITY) * l2
    assert abs(moment) < 1e-10 * nf * params["axle_spacing"]


def test_static_loads_equal_the_spring_forces_of_static_equilibrium():
    # K_total Y = weights, with the tyres on rigid ground: the tyre forces are the axle loads
    v = HalfCar(**ODD)
    m, _, k, kt, _, n = v.numeric_matrices()
    k_total = k + np.diag([0, 0, *kt])
    weights = np.array([ODD["body_mass"], 0.0, *ODD["axle_masses"]]) * GRAVITY
    y = np.linalg.solve(k_total, weights)
    np.testing.assert_allclose(kt * y[2:], n, rtol=1e-12)


def test_rigid_ground_eigenfrequencies_are_physically_sensible():
    v = car()
    m, _, k, kt, _, _ = v.numeric_matrices()
    k_total = k + np.diag([0, 0, *kt])
    lam, modes = scipy.linalg.eigh(k_total, m)
    f = np.sqrt(lam) / (2 * np.pi)
    assert np.all(np.isfinite(f)) and np.all(lam > 0)
    # body modes (bounce and pitch) 1-3 Hz, axle hop 8-15 Hz
    assert 1.0 < f[0] < 3.0 and 1.0 < f[1] < 3.0
    assert 8.0 < f[2] < 15.0 and 8.0 < f[3] < 15.0
    # the two high modes are dominated by the axle DOFs
    energy = modes**2 * np.diag(m)[:, None]
    assert np.all(energy[2:, 2:].sum(axis=0) > 0.9 * energy[:, 2:].sum(axis=0))


def test_matrices_are_differentiable_expressions_in_the_parameters():
    v = HalfCar(**ODD)
    p = ca.SX.sym("p", len(v.parameter_names))
    m, c, k, kt, ct, n = v.matrices(p)
    flat = ca.vertcat(*[ca.vertcat(*row) for row in (*m, *c, *k)], *kt, *ct, *n)
    f = ca.Function("f", [p], [flat])
    numeric = np.concatenate([a.ravel() for a in v.numeric_matrices()])
    np.testing.assert_allclose(np.array(f(v.parameter_values)).ravel(), numeric, rtol=1e-14)
    # dN_f/dm_v = a_2 g (Eq. 3.43)
    jac = ca.Function("j", [p], [ca.jacobian(n[0], p)])(v.parameter_values)
    assert float(jac[0]) == pytest.approx((5.3 - 3.4) / 5.3 * GRAVITY, rel=1e-14)


@pytest.mark.parametrize("overrides, field", [
    (dict(body_mass=-1.0), "vehicle.body_mass"),
    (dict(pitch_inertia=0.0), "vehicle.pitch_inertia"),
    (dict(axle_masses=(1500.0, -3.0)), r"vehicle.axle_masses\[1\]"),
    (dict(axle_masses=(1500.0,)), "vehicle.axle_masses"),
    (dict(axle_masses=(1500.0, 1500.0, 1500.0)), "vehicle.axle_masses"),
    (dict(suspension_stiffness=(2.47e6,)), "vehicle.suspension_stiffness"),
    (dict(tyre_damping=(1.0, 2.0, 3.0)), "vehicle.tyre_damping"),
    (dict(tyre_damping=(-1.0, 2.0)), r"vehicle.tyre_damping\[0\]"),
    (dict(suspension_damping=(float("nan"), 1.0)), "vehicle.suspension_damping"),
    (dict(body_mass=float("nan")), "vehicle.body_mass"),
    (dict(axle_spacing=float("inf")), "vehicle.axle_spacing"),
    (dict(tyre_stiffness=(0.0, 4.6e6)), r"vehicle.tyre_stiffness\[0\]"),
    (dict(cg_from_front_axle=4.5), "vehicle.cg_from_front_axle"),
    (dict(cg_from_front_axle=-0.1), "vehicle.cg_from_front_axle"),
    (dict(cg_from_front_axle=float("nan")), "vehicle.cg_from_front_axle"),
    (dict(body_mass="17735"), "vehicle.body_mass"),
    (dict(body_mass=True), "vehicle.body_mass"),
    (dict(axle_masses=("1500", "1500")), "vehicle.axle_masses"),
    (dict(cg_from_front_axle="1.92"), "vehicle.cg_from_front_axle"),
    (dict(axle_spacing="4.26"), "vehicle.axle_spacing"),
])
def test_bad_input_raises_value_error_naming_the_field(overrides, field):
    with pytest.raises(ValueError, match=field):
        car(**overrides)


def test_cg_on_an_axle_is_accepted_and_loads_follow():
    v = car(cg_from_front_axle=0.0)
    nf, nr = v.static_axle_loads
    assert nf == pytest.approx((1500.0 + 17735.0) * GRAVITY)
    assert nr == pytest.approx(1500.0 * GRAVITY)
