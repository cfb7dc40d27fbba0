"""Unit tests of problem files (bwim.problem): the reference problem and every kind of bad input."""
from __future__ import annotations

import copy
from pathlib import Path
import tomllib

import numpy as np
import pytest

import bwim
from bwim.problem import Problem, RoadSettings, load_problem, problem_from_dict
from bwim.model.road import read_road_csv

REFERENCE = Path(__file__).resolve().parents[1] / "problems" / "reference.toml"


@pytest.fixture
def reference_dict():
    with REFERENCE.open("rb") as fh:
        return tomllib.load(fh)


def modified(data, section, key, value=...):
    """A deep copy of ``data`` with ``[section].key`` set to value (or removed if value is ...)."""
    d = copy.deepcopy(data)
    if value is ...:
        del d[section][key]
    else:
        d.setdefault(section, {})[key] = value
    return d


def write_problem(tmp_path, text, name="problem.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


# ----------------------------------------------------------------------------- the reference problem
def test_reference_problem_loads_with_the_values_of_the_issue():
    p = bwim.load_problem(REFERENCE)
    assert isinstance(p, Problem)
    b = p.bridge
    assert (b.span, b.flexural_rigidity, b.mass_per_length, b.damping_ratio, b.elements) == \
        (30.0, 1.274916e11, 12000.0, 0.02, 30)
    v = p.passages[0].vehicle
    assert v.body_mass == 17735.0 and v.pitch_inertia == 1.47e5
    assert v.axle_masses == (1500.0, 1500.0)
    assert v.axle_spacing == 4.26 and v.cg_from_front_axle == 1.92
    assert v.suspension_stiffness == (2.47e6, 4.23e6)
    assert v.suspension_damping == (3.0e4, 4.0e4)
    assert v.tyre_stiffness == (3.74e6, 4.6e6)
    assert v.tyre_damping == (3.9e3, 4.3e3)
    assert p.passages[0].speed == 20.0 and p.passages[0].entry_time == 0.0
    assert p.passages[0].axle_offsets == (0.0, 4.26) and p.n_axles == 2
    assert p.road.profile == "smooth" and p.road.seed == 1
    assert p.sensor_positions == (7.5, 15.0, 22.5)
    m = p.measurement
    assert (m.sampling_rate, m.noise_level, m.noise_seed) == (1000.0, 0.0, 1)
    assert p.simulation.time_step is None and p.simulation.tail == 0.0
    assert p.source == REFERENCE
    assert p.passages[0].crossing_duration(p.bridge.span) == pytest.approx((30.0 + 4.26) / 20.0)


def test_problem_from_dict_does_not_consume_the_callers_dict(reference_dict):
    before = copy.deepcopy(reference_dict)
    problem_from_dict(reference_dict)
    assert reference_dict == before


def test_optional_sections_take_their_defaults(reference_dict):
    d = copy.deepcopy(reference_dict)
    del d["road"], d["measurement"]
    del d["bridge"]["damping_ratio"], d["bridge"]["elements"], d["vehicle"]["tyre_damping"]
    p = problem_from_dict(d)
    assert p.road.profile == "smooth"
    assert p.measurement.sampling_rate == 1000.0 and p.measurement.noise_level == 0.0
    assert p.bridge.damping_ratio == 0.02 and p.bridge.elements == 30
    assert p.passages[0].vehicle.tyre_damping == (0.0, 0.0)


def test_damping_ratio_list_is_kept_per_mode(reference_dict):
    p = problem_from_dict(modified(reference_dict, "bridge", "damping_ratio", [0.01, 0.02, 0.03]))
    assert p.bridge.damping_ratio == (0.01, 0.02, 0.03)


# ----------------------------------------------------------------------------- bad input
BAD = [
    # (section, key, value, field named in the error); value ... removes the key
    ("vehicle", "body_mass", -17735.0, "vehicle.body_mass"),
    ("vehicle", "axle_masses", [1500.0, -1.0], "vehicle.axle_masses"),
    ("vehicle", "pitch_inertia", 0.0, "vehicle.pitch_inertia"),
    ("bridge", "mass_per_length", -1.0, "bridge.mass_per_length"),
    ("bridge", "span", 0.0, "bridge.span"),
    ("sensors", "positions", [7.5, 31.0], "sensors.positions"),
    ("sensors", "positions", [0.0, 15.0], "sensors.positions"),
    ("sensors", "positions", [-2.0], "sensors.positions"),
    ("sensors", "positions", [], "sensors.positions"),
    ("vehicle", "speed", 0.0, "vehicle.speed"),
    ("vehicle", "speed", -20.0, "vehicle.speed"),
    ("road", "profile", "ISO-Z", "road.profile"),
    ("road", "profile", "ISOA", "road.profile"),
    ("road", "profile", "bumpy", "road.profile"),
    ("road", "seed", -1, "road.seed"),
    ("measurement", "noise_seed", -3, "measurement.noise_seed"),
    ("measurement", "sampling_rate", 0.0, "measurement.sampling_rate"),
    ("measurement", "noise_level", -0.1, "measurement.noise_level"),
    ("vehicle", "cg_from_front_axle", 5.0, "vehicle.cg_from_front_axle"),
    ("vehicle", "tyre_stiffness", [3.74e6], "vehicle.tyre_stiffness"),
    # missing keys
    ("bridge", "span", ..., "bridge.span"),
    ("vehicle", "body_mass", ..., "vehicle.body_mass"),
    ("vehicle", "speed", ..., "vehicle.speed"),
    ("sensors", "positions", ..., "sensors.positions"),
    # unknown keys
    ("bridge", "spam", 1.0, "spam"),
    ("vehicle", "body_mas", 17735.0, "body_mas"),
    ("road", "sead", 2, "sead"),
    ("measurement", "rate", 1000.0, "rate"),
    # wrong types
    ("bridge", "span", "30", "bridge.span"),
    ("bridge", "elements", 30.0, "bridge.elements"),
    ("bridge", "elements", True, "bridge.elements"),
    ("bridge", "damping_ratio", "0.02", "bridge.damping_ratio"),
    ("bridge", "damping_ratio", [0.02, "x"], "bridge.damping_ratio"),
    ("bridge", "damping_ratio", [[0.02]], "bridge.damping_ratio"),
    ("vehicle", "body_mass", "17735", "vehicle.body_mass"),
    ("vehicle", "body_mass", True, "vehicle.body_mass"),
    ("vehicle", "axle_masses", ["1500", "1500"], "vehicle.axle_masses"),
    ("vehicle", "axle_masses", 1500.0, "vehicle.axle_masses"),
    ("vehicle", "axle_spacing", "4.26", "vehicle.axle_spacing"),
    ("vehicle", "speed", "fast", "vehicle.speed"),
    ("sensors", "positions", ["7.5"], "sensors.positions"),
    ("sensors", "positions", [True], "sensors.positions"),
    ("sensors", "positions", 7.5, "sensors.positions"),
    ("road", "seed", 1.5, "road.seed"),
    ("measurement", "noise_seed", "1", "measurement.noise_seed"),
    ("simulation", "time_step", "0.001", "simulation.time_step"),
    ("simulation", "time_step", -1e-3, "simulation.time_step"),
    ("simulation", "tail", "1", "simulation.tail"),
    ("simulation", "modes_resolved", 0, "simulation.modes_resolved"),
    ("identification", "window", -5, "identification.window"),
    ("identification", "window", 2.5, "identification.window"),
    ("identification", "modes", True, "identification.modes"),
    ("identification", "modes", "abc", "identification.modes"),
    ("identification", "regularization", True, "identification.regularization"),
    ("identification", "regularization", "aic", "identification.regularization"),
    ("identification", "weight_cap", "big", "identification.weight_cap"),
    ("identification", "solver", 3, "identification.solver"),
]


@pytest.mark.parametrize("section, key, value, field", BAD,
                         ids=[f"{s}.{k}={v!r}" for s, k, v, _ in BAD])
def test_bad_input_raises_value_error_naming_the_field(reference_dict, section, key, value, field):
    with pytest.raises(ValueError) as info:
        problem_from_dict(modified(reference_dict, section, key, value))
    assert field in str(info.value)


@pytest.mark.parametrize("value, field", [
    ("nan", "bridge.flexural_rigidity"), ("inf", "bridge.flexural_rigidity"),
])
def test_toml_nan_and_inf_raise_naming_the_field(tmp_path, value, field):
    text = REFERENCE.read_text().replace("flexural_rigidity = 1.274916e11", f"flexural_rigidity = {value}")
    path = write_problem(tmp_path, text)
    with pytest.raises(ValueError, match=field) as info:
        load_problem(path)
    assert str(path) in str(info.value)  # errors name the file too


@pytest.mark.parametrize("old, new, field", [
    ("body_mass = 17735.0", "body_mass = nan", "vehicle.body_mass"),
    ("axle_masses = [1500.0, 1500.0]", "axle_masses = [1500.0, nan]", "vehicle.axle_masses"),
    ("positions = [7.5, 15.0, 22.5]", "positions = [7.5, nan]", "sensors.positions"),
    ("damping_ratio = 0.02", "damping_ratio = [0.02, nan]", "bridge.damping_ratio"),
    ("speed = 20.0", "speed = nan", "vehicle.speed"),
    ("noise_level = 0.0", "noise_level = nan", "measurement.noise_level"),
    ("cg_from_front_axle = 1.92", "cg_from_front_axle = nan", "vehicle.cg_from_front_axle"),
])
def test_toml_nan_anywhere_raises_naming_the_field(tmp_path, old, new, field):
    text = REFERENCE.read_text()
    assert old in text
    with pytest.raises(ValueError, match=field):
        load_problem(write_problem(tmp_path, text.replace(old, new)))


def test_missing_section_and_unknown_section_raise(reference_dict):
    d = copy.deepcopy(reference_dict)
    del d["bridge"]
    with pytest.raises(ValueError, match=r"\[bridge\]"):
        problem_from_dict(d)
    d = copy.deepcopy(reference_dict)
    d["bridges"] = {"span": 3.0}
    with pytest.raises(ValueError, match="bridges"):
        problem_from_dict(d)
    d = copy.deepcopy(reference_dict)
    d["sensors"] = [7.5]
    with pytest.raises(ValueError, match=r"\[sensors\]"):
        problem_from_dict(d)


def test_invalid_toml_and_missing_file_raise(tmp_path):
    with pytest.raises(ValueError, match="not valid TOML"):
        load_problem(write_problem(tmp_path, "[bridge\nspan = 3"))
    with pytest.raises(FileNotFoundError):
        load_problem(tmp_path / "nope.toml")


def test_road_class_spellings_accepted(tmp_path, reference_dict):
    # accepted by [road] and by the road the crossing is built on, whatever the case
    from bwim.model.interaction import road_profile

    (tmp_path / "data").mkdir()
    for name in ("road.csv", "data/ROAD.CSV"):
        (tmp_path / name).write_text("x,r\n-100,0\n0,0.001\n100,0\n")
    expected = {"ISO-A": "ISO-A seed 1", "iso-c": "ISO-C seed 1", "ISO-h": "ISO-H seed 1",
                "Smooth": "smooth", "road.csv": str(tmp_path / "road.csv"),
                "data/ROAD.CSV": str(tmp_path / "data/ROAD.CSV")}
    for spelling, road in expected.items():
        assert RoadSettings(profile=spelling).profile == spelling
        problem = problem_from_dict(modified(reference_dict, "road", "profile", spelling),
                                    source=tmp_path / "problem.toml")
        assert road_profile(problem, -10.0, 40.0).name == road, spelling


# ----------------------------------------------------------------------------- identification only
AXLES_ONLY = """
[bridge]
span = 30.0
flexural_rigidity = 1.274916e11
mass_per_length = 12000.0

[vehicle]
axle_spacings = [3.6, 1.3, 5.1, 1.3]
speed = 22.0
entry_time = 0.4

[sensors]
positions = [10.0, 20.0]
"""


def test_axle_spacings_problem_gives_the_axle_offsets(tmp_path):
    p = load_problem(write_problem(tmp_path, AXLES_ONLY))
    (v,) = p.passages
    assert v.vehicle is None
    np.testing.assert_allclose(v.axle_offsets, [0.0, 3.6, 4.9, 10.0, 11.3], rtol=1e-15)
    assert p.n_axles == 5
    assert v.speed == 22.0 and v.entry_time == 0.4
    assert v.crossing_duration(p.bridge.span) == pytest.approx((30.0 + 11.3) / 22.0)


@pytest.mark.parametrize("line, field", [
    ("axle_spacings = [3.6, -1.3]", "vehicle.axle_spacings"),
    ("axle_spacings = [3.6, 0.0]", "vehicle.axle_spacings"),
    ("axle_spacings = [3.6, nan]", "vehicle.axle_spacings"),
    ('axle_spacings = ["3.6"]', "vehicle.axle_spacings"),
    ("axle_spacings = 3.6", "vehicle.axle_spacings"),
])
def test_bad_axle_spacings_raise_naming_the_field(tmp_path, line, field):
    text = AXLES_ONLY.replace("axle_spacings = [3.6, 1.3, 5.1, 1.3]", line)
    with pytest.raises(ValueError, match=field):
        load_problem(write_problem(tmp_path, text))


def test_axle_spacings_and_half_car_together_raise(tmp_path):
    text = AXLES_ONLY.replace("speed = 22.0", "speed = 22.0\nbody_mass = 17735.0")
    with pytest.raises(ValueError, match="axle_spacings"):
        load_problem(write_problem(tmp_path, text))


# ----------------------------------------------------------------------------- paths
def test_relative_csv_path_resolves_from_the_problem_folder(tmp_path, monkeypatch):
    folder = tmp_path / "case"
    (folder / "data").mkdir(parents=True)
    (folder / "data" / "road.csv").write_text("x,r\n-50,0\n0,0.001\n100,0\n")
    text = REFERENCE.read_text().replace('profile = "smooth"', 'profile = "data/road.csv"')
    path = write_problem(folder, text)
    monkeypatch.chdir(tmp_path)  # a different working directory: the path must not depend on it
    p = load_problem(Path("case") / "problem.toml")
    resolved = p.resolve_path(p.road.profile)
    assert resolved == (folder / "data" / "road.csv").resolve()
    assert resolved.exists()
    assert read_road_csv(resolved).r[1] == 0.001
    # absolute paths are kept as written
    assert p.resolve_path(str(folder / "x.csv")) == folder / "x.csv"
    assert path.exists()


# ----------------------------------------------------------------------------- what crosses: passages
PROBLEMS = REFERENCE.parent


@pytest.mark.parametrize("name, kind, n_passages", [
    ("reference.toml", "vehicle", 1),
    ("event_two_trucks.toml", "vehicle", 2),
    ("two_moving_forces.toml", "forces", 1),
    ("static_3axle.toml", "forces", 1),
    ("static_5axle.toml", "geometry", 1),
    ("measured_template.toml", "geometry", 1),
])
def test_each_bundled_problem_states_what_crosses(name, kind, n_passages):
    p = load_problem(PROBLEMS / name)
    assert p.crosses == kind
    assert len(p.passages) == n_passages
    assert all(q.kind == kind for q in p.passages)
    assert (p.static_axle_loads is None) == (kind == "geometry")


def _passages_problem(passages):
    from bwim.model.bridge import BridgeParameters

    return Problem(bridge=BridgeParameters(span=30.0, flexural_rigidity=1.274916e11,
                                           mass_per_length=12000.0),
                   sensor_positions=(15.0,), passages=passages)


def test_mixed_or_empty_passages_are_refused_naming_the_field():
    from bwim.model.vehicle import MovingForce
    from bwim.problem import Passage

    car = load_problem(REFERENCE).passages[0].vehicle
    truck = Passage(20.0, vehicle=car)
    axles = Passage(20.0, 2.0, axle_offsets=(0.0, 4.26))
    forces = Passage(20.0, forces=(MovingForce(offset=0.0, static=1e5),))
    assert _passages_problem([truck, Passage(20.0, 2.0, vehicle=car)]).crosses == "vehicle"
    assert _passages_problem([axles, axles]).crosses == "geometry"
    with pytest.raises(ValueError, match=r"passages: .*one kind.*vehicle and geometry"):
        _passages_problem((truck, axles))
    with pytest.raises(ValueError, match=r"passages: .*one kind.*vehicle and forces"):
        _passages_problem((forces, truck))
    with pytest.raises(ValueError, match=r"passages: prescribed forces cross as one passage"):
        _passages_problem((forces, forces))
    for empty in ((), None):
        with pytest.raises(ValueError, match=r"passages must be a non-empty sequence"):
            _passages_problem(empty)


def test_a_passage_takes_its_axles_from_its_vehicle_or_forces_and_refuses_a_disagreement():
    from bwim.model.vehicle import MovingForce
    from bwim.problem import Passage

    car = load_problem(REFERENCE).passages[0].vehicle
    assert Passage(20.0, vehicle=car).axle_offsets == (0.0, 4.26)
    forces = (MovingForce(offset=0.0, static=1e5), MovingForce(offset=3.0, static=1e5))
    assert Passage(20.0, forces=forces).axle_offsets == (0.0, 3.0)
    with pytest.raises(ValueError, match=r"passage.axle_offsets \[0.0, 4.0\] differ"):
        Passage(20.0, axle_offsets=(0.0, 4.0), vehicle=car)
    with pytest.raises(ValueError, match=r"passage.axle_offsets: .*geometry only"):
        Passage(20.0)
    with pytest.raises(ValueError, match=r"passage: give either a vehicle model or prescribed forces"):
        Passage(20.0, vehicle=car, forces=forces)
    with pytest.raises(ValueError, match=r"passage.speed"):
        Passage(0.0, vehicle=car)
    with pytest.raises(ValueError, match=r"passage.vehicle must be a HalfCar or a RigidBodyVehicle"):
        Passage(20.0, vehicle="truck")


def test_vehicles_array_gives_the_passages_and_no_separate_single_vehicle_fields():
    from dataclasses import fields as dc_fields

    from bwim.problem import Passage, load_vehicle

    p = load_problem(PROBLEMS / "event_two_trucks.toml")
    first = Passage(20.0, 0.0, vehicle=load_vehicle(PROBLEMS / "vehicles" / "three_s_two.toml"))
    second = Passage(20.0, 1.67, vehicle=load_vehicle(PROBLEMS / "vehicles" / "two_axle.toml"))
    assert p.passages == (first, second)
    names = {f.name for f in dc_fields(Problem)}
    assert names.isdisjoint({"speed", "entry_time", "axle_offsets", "vehicle", "forces", "traffic"})
    for name in ("speed", "entry_time", "axle_offsets", "vehicle", "crossing_duration"):
        assert not hasattr(p, name), name
    assert p.n_axles == 7
    np.testing.assert_array_equal(p.static_axle_loads, np.concatenate(
        [first.vehicle.static_axle_loads, second.vehicle.static_axle_loads]))


def test_vehicles_array_with_forces_is_refused(reference_dict):
    d = copy.deepcopy(reference_dict)
    del d["vehicle"]
    d["vehicles"] = [{"file": "vehicles/two_axle.toml", "speed": 20.0}]
    d["forces"] = [{"offset": 0.0, "static": 1e5}]
    with pytest.raises(ValueError, match=r"either \[\[vehicles\]\] or \[\[forces\]\]"):
        problem_from_dict(d, source=REFERENCE)


def test_forces_out_of_order_are_refused_naming_the_forces(reference_dict):
    d = copy.deepcopy(reference_dict)
    d["vehicle"] = {"speed": 20.0}
    d["forces"] = [{"offset": 0.0, "static": 1e5}, {"offset": 4.0, "static": 1e5},
                   {"offset": 2.0, "static": 1e5}]
    with pytest.raises(ValueError, match=r"forces: the offsets must start at 0"):
        problem_from_dict(d)


def test_simulating_axle_geometry_only_is_refused_with_a_clear_error():
    p = load_problem(PROBLEMS / "static_5axle.toml")
    with pytest.raises(ValueError, match=r"simulate: .*axle geometry only"):
        bwim.simulate(p)
