"""Unit tests of bwim.model.bridge against closed-form beam theory and independent integrals.

Truths used here are not computed with the module's own formulas: closed-form Euler-Bernoulli
results (frequencies, deflections, the influence line of Eq. 3.56), Gauss quadrature of the
Hermite shapes of Eq. 3.17 written out in this file, an independent eigen-solve, cubic fields
(which Hermite elements reproduce exactly) and finite differences.
"""
from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
import scipy.linalg

from bwim.model.bridge import (Beam, BridgeParameters, element_mass_matrix, element_stiffness_matrix,
                         simply_supported_frequencies)

L, EI, RHOA = 30.0, 1.274916e11, 12000.0


def reference_beam(elements=30, damping=0.02) -> Beam:
    return Beam(BridgeParameters(span=L, flexural_rigidity=EI, mass_per_length=RHOA,
                                 damping_ratio=damping, elements=elements))


def hermite_shapes(eta, l):
    """N1..N4 of Eq. 3.17 at local coordinate eta in [0, l], written out independently."""
    e = np.asarray(eta, dtype=float) / l
    return np.array([1 - 3 * e**2 + 2 * e**3,
                     l * (e - 2 * e**2 + e**3),
                     3 * e**2 - 2 * e**3,
                     l * (-e**2 + e**3)])


def full_dof(node: int, rotation: bool) -> int:
    return 2 * node + int(rotation)


def free_index(beam: Beam, dof: int) -> int:
    return int(np.flatnonzero(beam.free_dofs == dof)[0])


def nodal_field(beam: Beam, u, du) -> np.ndarray:
    """Free-DOF vector of nodal values (u, du/dx) of a field given by callables."""
    full = np.empty(2 * (beam.elements + 1))
    full[0::2] = u(beam.node_positions)
    full[1::2] = du(beam.node_positions)
    return full[beam.free_dofs]


def influence_line(x, xj, span=L):
    """Closed-form static moment influence line of a simply supported beam (Eq. 3.56)."""
    x = np.asarray(x, dtype=float)
    return np.where(x <= xj, x - x * xj / span, xj - x * xj / span)


def static_deflection(x, a, span=L, ei=EI, p=1.0):
    """Closed-form deflection (downward) at x of a simply supported beam under P at a."""
    x = np.asarray(x, dtype=float)
    b = span - a
    left = p * b * x * (span**2 - b**2 - x**2) / (6 * span * ei)
    xr = span - x  # mirror for points right of the load
    right = p * a * xr * (span**2 - a**2 - xr**2) / (6 * span * ei)
    return np.where(x <= a, left, right)


# ----------------------------------------------------------------------------- parameters
@pytest.mark.parametrize("kwargs, field", [
    (dict(span=-30.0), "bridge.span"),
    (dict(flexural_rigidity=0.0), "bridge.flexural_rigidity"),
    (dict(mass_per_length=float("nan")), "bridge.mass_per_length"),
    (dict(elements=1), "bridge.elements"),
    (dict(elements=30.0), "bridge.elements"),
    (dict(damping_ratio=1.2), "bridge.damping_ratio"),
    (dict(damping_ratio=[0.02, -0.01]), "bridge.damping_ratio"),
    (dict(damping_ratio=[0.02, "x"]), "bridge.damping_ratio"),
    (dict(damping_ratio="0.02"), "bridge.damping_ratio"),
    (dict(damping_ratio=[[0.02, 0.03]]), "bridge.damping_ratio"),
    (dict(damping_ratio=[]), "bridge.damping_ratio"),
    (dict(span="30"), "bridge.span"),
])
def test_bad_bridge_parameters_raise_naming_the_field(kwargs, field):
    base = dict(span=L, flexural_rigidity=EI, mass_per_length=RHOA)
    base.update(kwargs)
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        BridgeParameters(**base)


def test_free_dofs_drop_only_the_end_translations():
    beam = reference_beam(elements=5)
    n_all = 2 * 6
    assert beam.free_dofs.tolist() == [d for d in range(n_all) if d not in (0, n_all - 2)]
    assert beam.n_dof == n_all - 2


# ----------------------------------------------------------------------------- element matrices
def gauss_element_integrals(l, order=8):
    """M_e = int N N^T dx and K_e = int N'' N''^T dx by Gauss-Legendre quadrature."""
    pts, wts = np.polynomial.legendre.leggauss(order)
    eta = 0.5 * l * (pts + 1)
    w = 0.5 * l * wts
    n = hermite_shapes(eta, l)
    # second derivatives from the monomial coefficients of each shape (independent of the module)
    coeffs = [np.polynomial.polynomial.polyfit(np.linspace(0, l, 7), hermite_shapes(np.linspace(0, l, 7), l)[i], 3)
              for i in range(4)]
    d2 = np.array([np.polynomial.polynomial.polyval(eta, np.polynomial.polynomial.polyder(c, 2)) for c in coeffs])
    return (n * w) @ n.T, (d2 * w) @ d2.T


@pytest.mark.parametrize("l", [1.0, 0.37, 2.5])
def test_element_mass_matrix_equals_kinetic_energy_integral(l):
    m_int, _ = gauss_element_integrals(l)
    np.testing.assert_allclose(element_mass_matrix(l), m_int, rtol=1e-10, atol=1e-12 * l**3)


@pytest.mark.parametrize("l", [1.0, 0.37, 2.5])
def test_element_stiffness_matrix_equals_strain_energy_integral(l):
    _, k_int = gauss_element_integrals(l)
    np.testing.assert_allclose(element_stiffness_matrix(l), k_int, rtol=1e-9, atol=1e-9 / l**3)


def test_assembled_matrices_symmetric_and_stiffness_positive_definite():
    beam = reference_beam()
    for a in (beam.mass_matrix, beam.stiffness_matrix, beam.damping_matrix):
        np.testing.assert_allclose(a, a.T, rtol=0, atol=1e-12 * np.abs(a).max())
    assert np.linalg.eigvalsh(beam.stiffness_matrix).min() > 0
    assert np.linalg.eigvalsh(beam.mass_matrix).min() > 0
    np.linalg.cholesky(beam.stiffness_matrix)  # raises if not positive definite


def test_total_mass_of_assembly_equals_beam_mass():
    # a rigid unit translation (supports included) carries the whole mass rhoA L
    beam = reference_beam(elements=7)
    full = np.zeros(2 * 8)
    full[0::2] = 1.0
    # rebuild the unconstrained assembly from element matrices to check the support-free sum
    m_all = np.zeros((16, 16))
    for e in range(7):
        m_all[2 * e:2 * e + 4, 2 * e:2 * e + 4] += RHOA * element_mass_matrix(L / 7)
    assert full @ m_all @ full == pytest.approx(RHOA * L, rel=1e-12)
    np.testing.assert_allclose(beam.mass_matrix, m_all[np.ix_(beam.free_dofs, beam.free_dofs)],
                               rtol=1e-14)


# ----------------------------------------------------------------------------- modes
def test_first_three_frequencies_match_closed_form():
    beam = reference_beam()
    exact = np.array([(i * math.pi / L) ** 2 * math.sqrt(EI / RHOA) for i in (1, 2, 3)])
    np.testing.assert_allclose(beam.angular_frequencies[:3], exact, rtol=1e-3)
    np.testing.assert_allclose(beam.natural_frequencies[:3], exact / (2 * math.pi), rtol=1e-3)
    np.testing.assert_allclose(simply_supported_frequencies(beam.params, [1, 2, 3]), exact, rtol=1e-14)
    # the consistent-mass FE frequencies converge from above
    assert np.all(beam.angular_frequencies[:3] >= exact)


def test_frequencies_match_an_independent_eigen_solve():
    beam = reference_beam()
    lam = scipy.linalg.eigvalsh(beam.stiffness_matrix, beam.mass_matrix)
    np.testing.assert_allclose(beam.angular_frequencies, np.sqrt(lam), rtol=1e-9)


def test_mode_shapes_are_mass_normalised_and_diagonalise_stiffness():
    beam = reference_beam()
    v = beam.mode_shapes
    np.testing.assert_allclose(v.T @ beam.mass_matrix @ v, np.eye(beam.n_dof), atol=1e-9)
    np.testing.assert_allclose(v.T @ beam.stiffness_matrix @ v, np.diag(beam.angular_frequencies**2),
                               atol=1e-6 * beam.angular_frequencies[-1] ** 2)


def test_first_mode_shape_is_a_half_sine():
    beam = reference_beam()
    x = np.linspace(0, L, 61)
    shape = beam.load_vector(x) @ beam.mode_shapes[:, 0]
    sine = np.sin(np.pi * x / L)
    scale = shape[30] / sine[30]
    assert scale > 0  # sign convention: largest translation positive (downward)
    np.testing.assert_allclose(shape, scale * sine, atol=1e-4 * abs(scale))


def _independent_modes(beam):
    lam, v = scipy.linalg.eig(beam.stiffness_matrix, beam.mass_matrix)
    order = np.argsort(lam.real)
    lam, v = lam.real[order], v.real[:, order]
    v = v / np.sqrt(np.einsum("ij,jk,ki->i", v.T, beam.mass_matrix, v))
    return np.sqrt(lam), v


def test_modal_damping_is_diagonal_with_one_ratio_for_all_modes():
    beam = reference_beam(damping=0.02)
    omega, v = _independent_modes(beam)
    c_modal = v.T @ beam.damping_matrix @ v
    np.testing.assert_allclose(c_modal, np.diag(2 * 0.02 * omega), atol=1e-7 * 2 * 0.02 * omega.max())


def test_modal_damping_with_a_per_mode_list_extends_the_last_ratio():
    ratios = [0.01, 0.03, 0.05]
    beam = reference_beam(damping=ratios)
    omega, v = _independent_modes(beam)
    xi = np.full(beam.n_dof, 0.05)
    xi[:3] = ratios
    c_modal = v.T @ beam.damping_matrix @ v
    np.testing.assert_allclose(np.diag(c_modal), 2 * xi * omega, rtol=1e-6)
    off = c_modal - np.diag(np.diag(c_modal))
    assert np.abs(off).max() < 1e-7 * np.abs(np.diag(c_modal)).max()
    # low modes checked tightly: they are what the crossing excites
    np.testing.assert_allclose(np.diag(c_modal)[:3], 2 * np.array(ratios) * omega[:3], rtol=1e-9)


def test_damping_scales_as_sqrt_ei_rhoa():
    a = reference_beam()
    b = Beam(BridgeParameters(span=L, flexural_rigidity=4 * EI, mass_per_length=9 * RHOA))
    np.testing.assert_allclose(b.damping_matrix, 6 * a.damping_matrix, rtol=1e-9,
                               atol=1e-12 * np.abs(b.damping_matrix).max())


# ----------------------------------------------------------------------------- statics
def test_static_midspan_deflection_equals_closed_form():
    beam = reference_beam()
    p = 1.0e5
    r = beam.static_displacements(p * beam.load_vector(L / 2))
    w_mid = beam.deflection_at(L / 2, r)
    assert w_mid == pytest.approx(p * L**3 / (48 * EI), rel=1e-10)
    assert w_mid > 0  # downward


@pytest.mark.parametrize("a, x", [(10.0, 21.3), (8.37, 4.0), (8.37, 25.0), (3.2, 5.9), (27.5, 12.25)])
def test_static_deflection_at_another_point_equals_closed_form(a, x):
    beam = reference_beam()
    p = 2.0e5
    r = beam.static_displacements(p * beam.load_vector(a))
    # nodal displacements of Hermite elements are exact for any load position
    np.testing.assert_allclose(beam.deflection_at(beam.node_positions[1:-1], r),
                               static_deflection(beam.node_positions[1:-1], a, p=p), rtol=1e-9)
    # inside an element that does not carry the load the cubic interpolation is exact too
    assert math.floor(x) != math.floor(a)
    assert beam.deflection_at(x, r) == pytest.approx(float(static_deflection(x, a, p=p)), rel=1e-9)


def test_static_end_rotations_equal_closed_form():
    beam = reference_beam()
    a = 11.0
    r = beam.static_displacements(beam.load_vector(a))
    b = L - a
    theta_left = a * b * (L + b) / (6 * L * EI)  # dw/dx at x = 0, w downward
    theta_right = -a * b * (L + a) / (6 * L * EI)
    assert r[free_index(beam, full_dof(0, True))] == pytest.approx(theta_left, rel=1e-10)
    assert r[free_index(beam, full_dof(beam.elements, True))] == pytest.approx(theta_right, rel=1e-10)


# ----------------------------------------------------------------------------- H(x), dH/dx
@pytest.mark.parametrize("x", [3.0, 7.5, 12.34, 16.999, 26.0])
def test_load_vector_translations_sum_to_one_inside_interior_elements(x):
    beam = reference_beam()
    h = beam.load_vector(x)
    trans = [free_index(beam, full_dof(n, False)) for n in range(1, beam.elements)]
    assert h[trans].sum() == pytest.approx(1.0, abs=1e-14)


@pytest.mark.parametrize("x", [0.0, 0.25, 0.999, 29.4, 30.0])
def test_load_vector_translations_plus_support_share_sum_to_one_in_end_elements(x):
    beam = reference_beam()
    l = beam.element_length
    h = beam.load_vector(x)
    trans = [free_index(beam, full_dof(n, False)) for n in range(1, beam.elements)]
    if x < L / 2:
        support_share = hermite_shapes(x, l)[0]
    else:
        support_share = hermite_shapes(x - (L - l), l)[2]
    assert h[trans].sum() + support_share == pytest.approx(1.0, abs=1e-14)


@pytest.mark.parametrize("elements, x", [(30, 7.3), (30, 14.999), (30, 0.4), (30, 29.2), (7, 10.0), (7, 4.0)])
def test_load_vector_matches_hermite_shapes_inside_an_element(elements, x):
    beam = reference_beam(elements=elements)
    l = L / elements
    e = min(int(x // l), elements - 1)
    expected_full = np.zeros(2 * (elements + 1))
    expected_full[2 * e:2 * e + 4] = hermite_shapes(x - e * l, l)
    np.testing.assert_allclose(beam.load_vector(x), expected_full[beam.free_dofs], atol=1e-14)


def test_load_vector_on_a_node_is_a_unit_translation():
    beam = reference_beam()
    expected_full = np.zeros(2 * (beam.elements + 1))
    expected_full[full_dof(12, False)] = 1.0
    np.testing.assert_allclose(beam.load_vector(12.0), expected_full[beam.free_dofs], atol=1e-14)


def test_load_vector_and_slope_are_zero_off_the_span():
    beam = reference_beam()
    xs = np.array([-5.0, -1e-9, L + 1e-9, L + 3.0])
    assert np.all(beam.load_vector(xs) == 0)
    assert np.all(beam.load_vector_slope(xs) == 0)


def test_load_vector_reproduces_cubic_fields_exactly():
    # Hermite elements interpolate any cubic exactly; with u(0) = u(L) = 0 the supports drop out
    beam = reference_beam()
    u = lambda x: x * (L - x) * (x - 11.0)  # noqa: E731
    du = lambda x: (L - x) * (x - 11.0) - x * (x - 11.0) + x * (L - x)  # noqa: E731
    nodal = nodal_field(beam, u, du)
    xs = np.linspace(0, L, 997)
    np.testing.assert_allclose(beam.load_vector(xs) @ nodal, u(xs), atol=1e-9 * np.abs(u(xs)).max())
    np.testing.assert_allclose(beam.load_vector_slope(xs) @ nodal, du(xs), atol=1e-9 * np.abs(du(xs)).max())


def test_array_and_scalar_positions_give_the_same_rows():
    beam = reference_beam()
    xs = np.array([0.3, 15.0, 29.9])
    rows = beam.load_vector(xs)
    assert rows.shape == (3, beam.n_dof)
    for i, x in enumerate(xs):
        assert beam.load_vector(float(x)).shape == (beam.n_dof,)
        np.testing.assert_array_equal(rows[i], beam.load_vector(float(x)))


def test_load_vector_slope_equals_finite_difference():
    beam = reference_beam()
    rng = np.random.default_rng(3)
    xs = rng.uniform(0.01, L - 0.01, 50)
    xs = xs[np.abs(xs - np.round(xs)) > 1e-3]  # away from the nodes (slope kinks in the rotation rows)
    h = 1e-6
    fd = (beam.load_vector(xs + h) - beam.load_vector(xs - h)) / (2 * h)
    np.testing.assert_allclose(beam.load_vector_slope(xs), fd, atol=1e-7)


def test_symbolic_load_vector_equals_numpy_at_many_positions():
    beam = reference_beam()
    x = ca.SX.sym("x")
    h, dh = beam.load_vector_symbolic(x)
    assert h.shape == (beam.n_dof, 1) and dh.shape == (beam.n_dof, 1)
    f = ca.Function("h", [x], [h, dh])
    xs = np.concatenate([np.linspace(-2.0, L + 2.0, 173), beam.node_positions, [0.0, L, 1e-12, L - 1e-12]])
    for xv in xs:
        hv, dhv = f(xv)
        np.testing.assert_allclose(np.array(hv).ravel(), beam.load_vector(xv), atol=1e-14)
        np.testing.assert_allclose(np.array(dhv).ravel(), beam.load_vector_slope(xv), atol=1e-14)


def test_symbolic_section_correction_equals_numpy_at_many_positions():
    beam = reference_beam()
    sensors = [7.5, 15.0, 22.3]
    x = ca.SX.sym("x")
    d = beam.section_correction_symbolic(sensors, x)
    assert d.shape == (1, 3)
    f = ca.Function("d", [x], [d])
    xs = np.concatenate([np.linspace(-1.0, L + 1.0, 311), [7.0, 8.0, 14.0, 15.0, 16.0, 22.0, 23.0]])
    expected = beam.section_correction(sensors, xs)
    assert expected.shape == (xs.size, 3)
    got = np.vstack([np.array(f(xv)).ravel() for xv in xs])
    np.testing.assert_allclose(got, expected, atol=1e-14)


# ----------------------------------------------------------------------------- moments
SENSORS = [7.5, 15.0, 22.3, 0.4, 3.0]  # mid-element, on a node, off-centre, end elements, node


def static_moment(beam, sensors, xs):
    """Q K^-1 H(x) + D(x): sagging moment at the sensors per unit downward load at x."""
    q = beam.moment_rows(sensors)
    r = beam.static_displacements(beam.load_vector(xs).T)  # (n_dof, n_x)
    return (q @ r).T + beam.section_correction(sensors, xs)


def test_exact_static_moment_equals_closed_form_influence_line():
    beam = reference_beam()
    xs = np.concatenate([np.linspace(0, L, 1201), np.array(SENSORS) + 1e-7, np.array(SENSORS) - 1e-7])
    m = static_moment(beam, SENSORS, xs)
    for j, xj in enumerate(SENSORS):
        il = influence_line(xs, xj)
        np.testing.assert_allclose(m[:, j], il, rtol=0, atol=1e-9 * np.abs(il).max())


@pytest.mark.parametrize("elements, sensors", [
    (4, [2.0, 7.5, 11.1, 26.0]),          # element length 7.5 m: one sensor on a node
    (7, [3 * L / 7, 5 * L / 7, 5.0]),     # nodes that are not exact in floating point
])
def test_exact_static_moment_equals_influence_line_with_coarse_mesh(elements, sensors):
    beam = reference_beam(elements=elements)
    xs = np.linspace(0, L, 401)
    m = static_moment(beam, sensors, xs)
    for j, xj in enumerate(sensors):
        il = influence_line(xs, xj)
        np.testing.assert_allclose(m[:, j], il, rtol=0, atol=1e-9 * np.abs(il).max())


def test_fe_moment_alone_is_exact_for_loads_outside_the_sensor_element():
    beam = reference_beam()
    sensors = [7.5, 22.3]
    xs = np.linspace(0, L, 601)
    q = beam.moment_rows(sensors)
    m_fe = (q @ beam.static_displacements(beam.load_vector(xs).T)).T
    for j, xj in enumerate(sensors):
        e = math.floor(xj / beam.element_length)
        outside = (xs < e * beam.element_length) | (xs > (e + 1) * beam.element_length)
        il = influence_line(xs, xj)
        np.testing.assert_allclose(m_fe[outside, j], il[outside], rtol=0, atol=1e-9 * np.abs(il).max())
        np.testing.assert_array_equal(beam.section_correction(sensors, xs[outside])[:, j], 0.0)
        # and inside the element the correction is needed (the FE moment alone is linear there)
        inside = ~outside
        assert np.abs(m_fe[inside, j] - il[inside]).max() > 1e-3 * np.abs(il).max()


def test_fe_moment_on_a_node_is_exact_outside_both_adjacent_elements():
    beam = reference_beam()
    xs = np.concatenate([np.linspace(0, 13.9, 50), np.linspace(16.1, L, 50)])
    q = beam.moment_rows([15.0])
    m_fe = (q @ beam.static_displacements(beam.load_vector(xs).T)).ravel()
    il = influence_line(xs, 15.0)
    np.testing.assert_allclose(m_fe, il, rtol=0, atol=1e-9 * np.abs(il).max())


def test_moment_is_sagging_positive_under_a_downward_load():
    beam = reference_beam()
    xs = np.linspace(0.05, L - 0.05, 300)
    m = static_moment(beam, SENSORS, xs)
    assert np.all(m > 0)
    # and from the curvature: M = -EI w'' with w downward; a centred load gives w'' < 0
    q = beam.moment_rows([15.0])
    r = beam.static_displacements(beam.load_vector(15.0))
    assert (q @ r)[0] == pytest.approx(L / 4, rel=1e-9)


def test_moment_rows_scale_with_ei_and_match_a_curvature_finite_difference():
    beam = reference_beam()
    np.testing.assert_allclose(beam.moment_rows([7.3]), EI * beam.moment_rows_unit([7.3]), rtol=1e-15)
    # -EI d2/dx2 of the interpolated cubic field, by finite differences of H(x)^T R
    u = lambda x: x * (L - x) * (x - 11.0)  # noqa: E731
    du = lambda x: (L - x) * (x - 11.0) - x * (x - 11.0) + x * (L - x)  # noqa: E731
    nodal = nodal_field(beam, u, du)
    for xj in (7.3, 18.6):
        h = 1e-3
        w2 = (beam.deflection_at(xj + h, nodal) - 2 * beam.deflection_at(xj, nodal)
              + beam.deflection_at(xj - h, nodal)) / h**2
        assert beam.moment_rows_unit([xj]) @ nodal == pytest.approx(-w2, rel=1e-5)


@pytest.mark.parametrize("pos", [0.0, L, -1.0, L + 0.5, float("nan")])
def test_sensor_outside_the_span_raises_naming_sensors(pos):
    beam = reference_beam()
    with pytest.raises(ValueError, match=r"sensors\.positions"):
        beam.moment_rows([7.5, pos])
