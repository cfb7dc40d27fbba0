"""Partly fixed supports (issue 8): rotational and vertical springs at the supports, checked
against the closed-form limits of beam theory."""
from __future__ import annotations

import math

import numpy as np
import pytest

from bwim.model.bridge import Beam, BridgeParameters

L, EI, RHO_A = 30.0, 1.274916e11, 12000.0


def _beam(**kw):
    return Beam(BridgeParameters(L, EI, RHO_A, 0.02, 30, **kw))


def _midspan_deflection(beam, load=1e5):
    return beam.deflection_at(L / 2, beam.static_displacements(load * beam.load_vector(L / 2)))


def test_default_supports_are_pinned_and_rigid():
    params = BridgeParameters(L, EI, RHO_A)
    assert params.is_simply_supported
    assert _midspan_deflection(Beam(params)) == pytest.approx(1e5 * L**3 / (48 * EI), rel=1e-10)


def test_stiff_rotational_springs_approach_the_clamped_beam():
    beam = _beam(support_rotational_stiffness=1e16)
    assert _midspan_deflection(beam) == pytest.approx(1e5 * L**3 / (192 * EI), rel=1e-4)
    # clamped-clamped first frequency: (4.7300407 / L)^2 sqrt(EI / rhoA)
    omega1 = (4.730040745 / L) ** 2 * math.sqrt(EI / RHO_A)
    assert beam.angular_frequencies[0] == pytest.approx(omega1, rel=1e-3)


def test_rotational_spring_gives_the_propped_end_moment_of_beam_theory():
    # a central point load on a beam with equal end springs k: end moment
    # M_e = P L / 8 * (k L / (2 EI)) / (1 + k L / (2 EI)) (slope-deflection), hogging
    k = 2.0 * EI / L
    beam = _beam(support_rotational_stiffness=k)
    r = beam.static_displacements(1e5 * beam.load_vector(L / 2))
    theta_end = r[0]          # rotation at the left support is the first free DOF
    m_end = k * abs(theta_end)
    expected = 1e5 * L / 8 * (k * L / (2 * EI)) / (1 + k * L / (2 * EI))
    assert m_end == pytest.approx(expected, rel=1e-9)
    # the mid-span moment drops by the same amount from P L / 4
    q = beam.moment_rows([L / 2]) @ r
    assert q[0] == pytest.approx(1e5 * L / 4 - expected, rel=1e-6)


def test_vertical_springs_add_the_rigid_settlement():
    kv = 1e8
    beam = _beam(support_vertical_stiffness=kv)
    assert beam.n_dof == 62        # the end translations are free, on springs
    expected = 1e5 * L**3 / (48 * EI) + 0.5e5 / kv
    assert _midspan_deflection(beam) == pytest.approx(expected, rel=1e-9)


@pytest.mark.parametrize("value", [-1.0, float("nan"), [1.0, 2.0, 3.0], "stiff"])
def test_bad_support_stiffness_names_the_field(value):
    with pytest.raises(ValueError, match="support_rotational_stiffness"):
        BridgeParameters(L, EI, RHO_A, support_rotational_stiffness=value)
