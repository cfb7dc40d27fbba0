"""Influence lines (Eq. 3.56): closed form, FE beam, user CSV."""
from __future__ import annotations

import numpy as np
import pytest

from bwim import influence
from bwim.model.bridge import Beam, BridgeParameters
from bwim.influence import InfluenceLines

L = 30.0
PARAMS = BridgeParameters(span=L, flexural_rigidity=1.274916e11, mass_per_length=12000.0, elements=30)


def statics_moment(a, xj, span=L):
    """Sagging moment at xj for a unit load at a, from the reactions of a simply supported span
    (written independently of Eq. 3.56 as printed)."""
    r_left = (span - a) / span
    return r_left * xj - (xj - a if a < xj else 0.0)


def test_closed_form_matches_statics_by_reactions():
    sensors = [7.5, 15.0, 22.5]
    il = influence.closed_form(L, sensors)
    xs = np.random.default_rng(0).uniform(0, L, 200)
    expected = np.array([[statics_moment(a, xj) for xj in sensors] for a in xs])
    assert np.allclose(il(xs), expected, rtol=0, atol=1e-12 * L)
    # hand values: midspan peak L/4, quarter-span sensor peak 3L/16
    assert il(np.array([15.0]))[0, 1] == pytest.approx(L / 4)
    assert il(np.array([7.5]))[0, 0] == pytest.approx(3 * L / 16)


def test_closed_form_is_zero_off_the_span():
    il = influence.closed_form(L, [10.0])
    assert np.all(il(np.array([-5.0, -1e-9, L + 1e-9, L + 4.0])) == 0.0)


def test_call_keeps_the_shape_of_the_positions():
    il = influence.closed_form(L, [7.5, 15.0, 22.5])
    x = np.linspace(-2, 32, 24).reshape(12, 2)
    assert il(x).shape == (12, 2, 3)
    assert np.allclose(il(x)[:, 1, :], il(x[:, 1]))


@pytest.mark.parametrize("elements, sensors", [
    (30, [7.5, 15.0, 22.5]),      # sensors on nodes (mean of two elements)
    (30, [7.3, 14.05, 21.9]),     # sensors inside elements
    (7, [4.0, 13.0, 29.0]),       # coarse mesh
])
def test_fe_influence_line_equals_closed_form(elements, sensors):
    beam = Beam(BridgeParameters(span=L, flexural_rigidity=2e10, mass_per_length=9000.0, elements=elements))
    x = np.concatenate([np.random.default_rng(1).uniform(0, L, 300), sensors, beam.node_positions])
    exact = influence.closed_form_values(x, L, sensors)
    fe_direct = influence.beam_values(beam, sensors, x)            # Q K^-1 H(x) + D(x)
    fe_table = influence.from_beam(beam, sensors)(x)
    scale = np.max(np.abs(exact))
    assert np.max(np.abs(fe_direct - exact)) < 1e-6 * scale
    assert np.max(np.abs(fe_table - exact)) < 1e-6 * scale


def test_fe_influence_line_does_not_depend_on_stiffness():
    sensors = [7.5, 15.0]
    a = influence.from_beam(Beam(PARAMS), sensors)
    b = influence.from_beam(Beam(BridgeParameters(span=L, flexural_rigidity=3e9, mass_per_length=1.0)), sensors)
    assert np.allclose(a.values, b.values, rtol=1e-9, atol=1e-12)


def write_il_csv(path, x, values, header=None):
    k = values.shape[1]
    header = header or ",".join(["x"] + [f"IL_{j + 1}" for j in range(k)])
    np.savetxt(path, np.column_stack([x, values]), delimiter=",", header=header, comments="", fmt="%.17g")


def test_csv_influence_lines_round_trip(tmp_path):
    sensors = [7.5, 15.0, 22.5]
    x = np.linspace(0, L, 61)
    write_il_csv(tmp_path / "il.csv", x, influence.closed_form_values(x, L, sensors))
    il = influence.from_csv(tmp_path / "il.csv", n_sensors=3)
    q = np.random.default_rng(2).uniform(0, L, 100)
    assert np.allclose(il(q), influence.closed_form_values(q, L, sensors), atol=1e-12)
    assert il.source == str(tmp_path / "il.csv")


@pytest.mark.parametrize("content, message", [
    ("t,IL_1\n0,0\n30,0\n", "missing column 'x'"),
    ("x,IL_1,IL_3\n0,0,0\n30,0,0\n", "IL_2"),
    ("x,foo\n0,0\n30,0\n", "IL_1..IL_k"),
    ("x,IL_1\n0,0\n15,nan\n30,0\n", "column 'IL_1', line 3"),
    ("x,IL_1\n0,0\n15,abc\n30,0\n", "'abc' is not a number"),
    ("x,IL_1\n0,0\n15,3\n15,3\n30,0\n", "'x' must increase strictly"),
    ("x,IL_1\n0,0\n30\n", "line 3 has 1 values"),
    ("x,IL_1\n0,0\n\n30,0\n", "line 3 has 0 values"),
    ("x,IL_1\n0,0\n", "at least 2 rows"),
    ("", "is empty"),
    ("0,0\n30,0\n", "header"),
])
def test_bad_influence_line_file_is_rejected_naming_the_problem(tmp_path, content, message):
    path = tmp_path / "il.csv"
    path.write_text(content)
    with pytest.raises(ValueError, match=message) as err:
        influence.from_csv(path)
    assert str(path) in str(err.value)


def test_influence_line_file_with_wrong_sensor_count_is_rejected(tmp_path):
    x = np.linspace(0, L, 5)
    write_il_csv(tmp_path / "il.csv", x, influence.closed_form_values(x, L, [7.5, 15.0]))
    with pytest.raises(ValueError, match="2 IL column.*3 sensor"):
        influence.from_csv(tmp_path / "il.csv", n_sensors=3)


def test_missing_influence_line_file_raises_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.csv"):
        influence.from_csv(tmp_path / "nope.csv")


def test_influence_lines_that_do_not_cover_the_span_are_rejected():
    x = np.linspace(2.0, L, 10)
    il = InfluenceLines(x, influence.closed_form_values(x, L, [15.0]), source="partial")
    with pytest.raises(ValueError, match=r"partial.*cover x = 2\.\.30 m, not the whole span"):
        il.check_covers(L, 1)
    with pytest.raises(ValueError, match="1 sensor column.*2 sensor"):
        influence.closed_form(L, [15.0]).check_covers(L, 2)


@pytest.mark.parametrize("positions, values, message", [
    ([0.0, 1.0, 1.0], np.zeros((3, 1)), "increase strictly"),
    ([0.0, 1.0], np.zeros((3, 1)), r"shape \(2, k\)"),
    ([0.0], np.zeros((1, 1)), "at least 2"),
    ([0.0, np.nan], np.zeros((2, 1)), "finite"),
])
def test_influence_lines_validate_their_table(positions, values, message):
    with pytest.raises(ValueError, match=message):
        InfluenceLines(np.array(positions), values)


def test_closed_form_rejects_sensors_off_the_span():
    with pytest.raises(ValueError, match="sensors.positions"):
        influence.closed_form(L, [0.0, 15.0])
