"""Weighing traffic (bwim.weighing, bwim weigh): the traffic log of a record.

Truth: the simulator's own vehicles.csv (bwim.traffic) of a short record of two vehicles, a
fresh simulation of the bundled traffic record, and the same record cut into two files.
"""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from bwim import cli
from bwim.problem import load_problem, problem_from_dict
from bwim.traffic import read_vehicles, write_traffic_record
from bwim.weighing import read_log

ROOT = Path(__file__).resolve().parent.parent
SOURCE = ROOT / "problems" / "weigh_test.toml"       # not a file: relative paths from problems/
SENSORS = [1.0, 7.5, 15.0, 22.5, 29.0]
BRIDGE = {"span": 30.0, "flexural_rigidity": 1.274916e11, "mass_per_length": 12000.0,
          "damping_ratio": 0.02, "elements": 10}
WEIGH_TOML = f"""[bridge]
span = 30.0
flexural_rigidity = 1.274916e11
mass_per_length = 12000.0
damping_ratio = 0.02
elements = 10
[sensors]
positions = {SENSORS}
axle_detectors = [1.0, 29.0]
[measurement]
sampling_rate = 200.0
"""
CUT = 10.0      # [s]: the record is cut here into two files (no vehicle on the bridge)


def veh(name, speed, entry_time):
    return {"file": f"vehicles/{name}.toml", "speed": speed, "entry_time": entry_time}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """A 20 s record at 200 Hz of two vehicles, its truth, its two halves, a weighing problem."""
    root = tmp_path_factory.mktemp("weigh")
    problem = problem_from_dict({
        "bridge": dict(BRIDGE),
        "traffic": {"duration": 20.0, "approach": 0.5,
                    "vehicles": [veh("two_axle", 20.0, 2.0), veh("three_axle_rigid", 15.0, 14.0)]},
        "road": {"profile": "ISO-A", "seed": 3},
        "sensors": {"positions": SENSORS, "axle_detectors": [1.0, 29.0]},
        "measurement": {"sampling_rate": 200.0, "noise_level": 0.02, "noise_seed": 4}}, source=SOURCE)
    (root / "record").mkdir()
    write_traffic_record(problem, root / "record", truth=False)
    lines = (root / "record" / "measurements.csv").read_text().splitlines()
    header, rows = lines[0], lines[1:]
    t = np.array([float(r.split(",", 1)[0]) for r in rows])
    (root / "halves").mkdir()
    (root / "halves" / "a.csv").write_text("\n".join([header] + [r for r, x in zip(rows, t) if x < CUT]) + "\n")
    (root / "halves" / "b.csv").write_text("\n".join([header] + [r for r, x in zip(rows, t) if x >= CUT]) + "\n")
    (root / "weigh.toml").write_text(WEIGH_TOML)
    return root


def weigh(capsys, *argv):
    code = cli.main(["weigh", *map(str, argv)])
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.fixture(scope="module")
def halves(data):
    """Each half alone and the folder of both, weighed once (in this process)."""
    outs = {}
    for name, meas in (("a", data / "halves" / "a.csv"), ("b", data / "halves" / "b.csv"),
                       ("folder", data / "halves")):
        out = data / f"out_{name}"
        argv = ["weigh", str(data / "weigh.toml"), "--measurements", str(meas), "--out", str(out)]
        if name == "folder":
            argv += ["--truth", str(data / "record" / "vehicles.csv"), "--processes", "0"]
        assert cli.main(argv) == 0
        outs[name] = out
    return outs


def test_the_log_has_exactly_the_issues_columns(halves):
    with (halves["folder"] / "vehicles.csv").open() as fh:
        header = next(csv.reader(fh))
    k = 3                                     # the three-axle rigid truck
    assert header == (["vehicle", "entry_time_s", "speed_m_s", "axles", "gross_weight_N"]
                      + [f"axle_weight_{i}_N" for i in range(1, k + 1)]
                      + [f"spacing_{i}_m" for i in range(1, k)] + ["warnings"])


def test_every_vehicle_is_found_and_its_gross_weight_is_within_3_percent(data, halves):
    truth = read_vehicles(data / "record" / "vehicles.csv")
    log = read_log(halves["folder"] / "vehicles.csv")
    assert len(log) == len(truth) == 2
    for found, true in zip(log, truth):
        assert abs(found.entry_time_s - true.entry_time) < 0.05
        assert found.axles == true.axles
        assert abs(found.speed_m_s / true.speed - 1) < 0.02
        assert abs(found.gross_weight_N / true.gross_weight - 1) < 0.03, (found, true)
    report = (halves["folder"] / "report.md").read_text()
    assert "2 matched by entry time" in report and "COST 323" in report
    assert (halves["folder"] / "distributions.png").is_file()


def test_a_folder_of_two_files_is_one_log_of_the_vehicles_of_each_file_alone(halves):
    a, b = read_log(halves["a"] / "vehicles.csv"), read_log(halves["b"] / "vehicles.csv")
    both = read_log(halves["folder"] / "vehicles.csv")
    assert [r.vehicle for r in both] == list(range(1, len(a) + len(b) + 1))
    for alone, merged in zip(list(a) + list(b), both):
        assert (alone.entry_time_s, alone.speed_m_s, alone.axles, alone.axle_weights_N,
                alone.spacings_m) == (merged.entry_time_s, merged.speed_m_s, merged.axles,
                                      merged.axle_weights_N, merged.spacings_m)
    events = (halves["folder"] / "events.csv").read_text().splitlines()[1:]
    assert [e.split(",")[0] for e in events] == [str(i) for i in range(1, len(events) + 1)]
    assert {Path(e.split(",")[1]).name for e in events} == {"a.csv", "b.csv"}
    import json

    summary = json.loads((halves["folder"] / "events" / "0001" / "summary.json").read_text())
    assert Path(summary["source"]).name == "a.csv" and summary["vehicle_numbers"] == [1]


def test_a_rerun_reuses_the_files_done_and_writes_the_same_log(data, halves, capsys):
    before = (halves["folder"] / "vehicles.csv").read_text()
    code, out, _ = weigh(capsys, data / "weigh.toml", "--measurements", data / "halves",
                         "--out", halves["folder"], "--processes", "0")
    assert code == 0
    assert "0 file(s) weighed, 2 reused" in out
    assert (halves["folder"] / "vehicles.csv").read_text() == before
    # a file added to the folder is weighed, the two done are reused (files: by their real path)
    more = data / "halves_and_more"
    more.mkdir()
    for name in ("a.csv", "b.csv"):
        (more / name).symlink_to(data / "halves" / name)
    quiet_record(more / "c.csv")
    code, out, _ = weigh(capsys, data / "weigh.toml", "--measurements", more, "--out", halves["folder"],
                         "--processes", "0")
    assert code == 0 and "1 file(s) weighed, 2 reused" in out
    assert (halves["folder"] / "vehicles.csv").read_text() == before     # c.csv: no vehicle


def quiet_record(path):
    """10 s of white noise at every gauge: no vehicle."""
    rng = np.random.default_rng(1)
    t = np.arange(2001) / 200.0
    cols = np.column_stack([t, 1e3 * rng.standard_normal((t.size, len(SENSORS)))])
    np.savetxt(path, cols, delimiter=",", header="t," + ",".join(f"M_{j + 1}" for j in range(len(SENSORS))),
               comments="", fmt="%.10g")
    return path


def test_a_record_without_a_vehicle_gives_an_empty_log_and_says_so(data, capsys):
    rec = quiet_record(data / "quiet.csv")
    code, out, err = weigh(capsys, data / "weigh.toml", "--measurements", rec, "--out", data / "out_quiet")
    assert code == 0, err
    assert "no vehicle found" in out and "empty log" in out
    assert (data / "out_quiet" / "vehicles.csv").read_text().strip().count("\n") == 0   # header only


@pytest.mark.parametrize("change, message", [
    ("gap", r"sample interval changes at t = 2\.5 s"),
    ("columns", r"4 moment column\(s\) .* \[sensors\] positions lists 5 gauge"),
])
def test_a_gap_or_wrong_gauge_columns_are_refused_in_one_line(data, capsys, change, message):
    import re

    t = np.arange(1001) / 200.0
    k = 4 if change == "columns" else len(SENSORS)
    if change == "gap":
        t = np.concatenate([t[:501], t[501:] + 0.5])
    rec = data / f"bad_{change}.csv"
    np.savetxt(rec, np.column_stack([t, np.ones((t.size, k))]), delimiter=",",
               header="t," + ",".join(f"M_{j + 1}" for j in range(k)), comments="", fmt="%.10g")
    code, _, err = weigh(capsys, data / "weigh.toml", "--measurements", rec, "--out", data / f"out_{change}")
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and re.search(message, err), err


def test_a_weighing_problem_loads_without_vehicles_and_simulate_identify_refuse_it(data, capsys):
    p = load_problem(data / "weigh.toml")
    assert p.weighing_only and p.passages == () and p.crosses is None
    for argv in (["simulate", data / "weigh.toml", "--out", data / "sim"],
                 ["identify", data / "weigh.toml", "--measurements", data / "halves" / "a.csv",
                  "--out", data / "ident"]):
        code = cli.main([str(a) for a in argv])
        err = capsys.readouterr().err
        assert code == 2 and len(err.strip().splitlines()) == 1 and "no vehicle table" in err


def test_a_problem_with_a_vehicle_table_is_weighed_with_the_table_ignored(data):
    import bwim

    p = problem_from_dict({"bridge": dict(BRIDGE), "sensors": {"positions": SENSORS},
                           "vehicle": {"speed": 20.0, "axle_spacings": [4.0]}})
    log = bwim.weigh(p, quiet_record(data / "quiet2.csv"))
    assert len(log) == 0 and any("ignored" in n for n in log.notes)


def test_the_bundled_traffic_record_is_a_fresh_simulation_of_traffic_toml(tmp_path):
    import bwim

    problem = load_problem(ROOT / "problems" / "traffic.toml")
    write_traffic_record(problem, tmp_path, truth=False)
    bundled = ROOT / "problems" / "data" / "traffic"
    fresh = np.loadtxt(tmp_path / "measurements.csv", delimiter=",", skiprows=1)
    kept = np.loadtxt(bundled / "measurements.csv", delimiter=",", skiprows=1)
    assert fresh.shape == kept.shape
    peak = np.max(np.abs(fresh[:, 1:]), axis=0)
    assert np.all(np.abs(fresh[:, 1:] - kept[:, 1:]) <= 1e-9 * peak)
    assert np.array_equal(fresh[:, 0], kept[:, 0])
    assert read_vehicles(tmp_path / "vehicles.csv") == read_vehicles(bundled / "vehicles.csv")
    weighing = load_problem(ROOT / "problems" / "weigh.toml")
    assert weighing.sensor_positions == problem.sensor_positions
    assert weighing.axle_detectors == problem.axle_detectors
    assert weighing.bridge == problem.bridge and isinstance(bwim.weigh, object)


def test_identify_with_a_vehicle_table_without_geometry_finds_the_one_vehicle(data, capsys):
    import json

    problem = data / "no_geometry.toml"
    problem.write_text(WEIGH_TOML.replace("[sensors]", "[vehicle]\n[sensors]"))
    assert load_problem(problem).geometry_from_record
    out = data / "ident_found"
    code = cli.main(["identify", str(problem), "--measurements", str(data / "halves" / "a.csv"),
                     "--out", str(out)])
    printed = capsys.readouterr()
    assert code == 0, printed.err
    assert "found in the record: 2 axles" in printed.out
    summary = json.loads((out / "summary.json").read_text())
    true = read_vehicles(data / "record" / "vehicles.csv")[0]
    assert summary["found_geometry"]["axles"] == 2
    assert abs(summary["found_geometry"]["entry_time_s"] - true.entry_time) < 0.005   # the NLP's
    assert abs(summary["found_geometry"]["speed_m_s"] / true.speed - 1) < 0.005
    assert abs(summary["gross_weight_N"] / true.gross_weight - 1) < 0.03
    code = cli.main(["identify", str(problem), "--measurements", str(quiet_record(data / "quiet3.csv")),
                     "--out", str(data / "ident_quiet")])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and "holds no vehicle" in err


def test_the_nlp_geometry_is_closer_to_the_truth_than_the_detections_and_carries_standard_errors(data):
    """The joint NLP's geometry step against the detection's geometry weighed as found (default):
    both find the two vehicles; the NLP's speeds and entry times are no farther from the
    simulator's truth, and its rows carry the weights' standard errors (Gauss-Newton)."""
    import bwim

    problem = load_problem(data / "weigh.toml")
    record = data / "record" / "measurements.csv"
    truth = read_vehicles(data / "record" / "vehicles.csv")
    nlp = bwim.weigh(problem, record, geometry="nlp")
    det = bwim.weigh(problem, record)
    assert len(nlp.rows) == len(det.rows) == len(truth)
    for a, b, true in zip(nlp.rows, det.rows, truth):
        assert abs(a.speed_m_s - true.speed) <= abs(b.speed_m_s - true.speed) + 1e-3 * true.speed
        assert abs(a.entry_time_s - true.entry_time) <= abs(b.entry_time_s - true.entry_time) + 2e-3
        assert a.std_axle_weights_N is not None and all(s > 0 for s in a.std_axle_weights_N)
    assert all(s["geometry_source"] == "nlp" and s["geometry"]["solver"]["success"] for s in nlp.events)
    assert all(s["geometry_source"] == "detection" and "geometry" not in s for s in det.events)
    with pytest.raises(ValueError, match="--geometry 'exact' is not one of detection, nlp"):
        bwim.weigh(problem, record, geometry="exact")


def test_a_long_record_or_several_files_use_worker_processes_by_default(tmp_path):
    import os

    from bwim.cli.weigh import LARGE_RECORD_BYTES, default_processes

    small, large = tmp_path / "small.csv", tmp_path / "large.csv"
    small.write_text("t,M_1\n0,0\n")
    with large.open("wb") as fh:                      # sparse: the size without the disk
        fh.truncate(LARGE_RECORD_BYTES + 1)
    assert default_processes([small]) == 0
    assert default_processes([large]) == default_processes([small, small]) == (os.cpu_count() or 1)


def test_the_report_classes_the_unflagged_vehicles_alone(tmp_path):
    """The report's second COST 323 table holds only the unflagged vehicles: a flagged vehicle 30 %
    heavy puts the gross class of all vehicles below A(5) but not that of the unflagged ones."""
    from bwim.traffic import TrafficVehicle
    from bwim.weigh_report import write_report
    from bwim.weighing import TrafficLog, WeighedVehicle

    truth, rows = [], []
    rng = np.random.default_rng(5)
    for i in range(12):
        w = (60e3 + 1e3 * i, 90e3)
        truth.append(TrafficVehicle(vehicle=i + 1, entry_time=10.0 * i, speed=20.0, axle_weights=w, spacings=(4.2,)))
        f = 1.30 if i == 3 else 1.0 + 0.005 * rng.standard_normal()
        ws = tuple(f * x for x in w)
        rows.append(WeighedVehicle(vehicle=i + 1, entry_time_s=10.0 * i, speed_m_s=20.0, axles=2,
                                   gross_weight_N=sum(ws), axle_weights_N=ws, spacings_m=(4.2,),
                                   warnings=("geometry_uncertain",) if i == 3 else ()))
    path, cls = write_report(tmp_path, TrafficLog(rows=tuple(rows)), truth=truth, plot=False)
    text = path.read_text()
    assert cls["gross"] != "A(5)"
    unflagged = text.split("The same for the 11 unflagged vehicles of the 12 matched:")[1]
    assert "| gross weight | 11 |" in unflagged and "| A(5) |" in unflagged.split("| gross weight | 11 |")[1].split("\n")[0]
