"""``bwim study``: scenarios from a seed, rows per (scenario, method), resume, Dask, report."""
from __future__ import annotations

import csv
import dataclasses
import io
import itertools
import json
from contextlib import redirect_stdout
from pathlib import Path

import numpy as np
import pytest

from bwim import cli
from bwim.studies import cost323
from bwim.studies import study
from bwim.studies.report import criterion_errors

ROOT = Path(__file__).resolve().parent.parent
REFERENCE = ROOT / "problems" / "reference.toml"
TIMING = {"simulate_time_s", "identify_time_s", "solve_time_s", "code"}   # not results: left out of comparisons

STUDY = """
[study]
name = "small"
problem = "{problem}"
seed = {seed}
scenarios = 6

[cost323]
test_conditions = "RII"
environment = "I"

[[methods]]
method = "static"
[[methods]]
method = "static"
solver = "sqpmethod"
{extra_methods}

[random.vehicle]
speed = {{ distribution = "uniform", low = 15.0, high = 30.0 }}
body_mass = {{ distribution = "uniform", low = 9000.0, high = 25000.0 }}
[random.road]
profile = {{ distribution = "choice", values = ["smooth", "ISO-A"] }}
seed = {{ distribution = "integers", low = 0, high = 100000 }}
[random.measurement]
sampling_rate = 200.0
noise_level = 0.05
noise_seed = {{ distribution = "integers", low = 0, high = 100000 }}
"""


def write_study(tmp_path, seed=11, extra_methods="", name="small.toml"):
    path = tmp_path / name
    path.write_text(STUDY.format(problem=REFERENCE.as_posix(), seed=seed, extra_methods=extra_methods))
    return path


def rows_of(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def comparable(rows):
    """Rows keyed by (scenario, method), timing columns left out, numbers as floats."""
    out = {}
    for r in rows:
        key = (r["scenario"], r["method"])
        vals = {}
        for k, v in r.items():
            if k in TIMING:
                continue
            try:
                vals[k] = float(v)
            except ValueError:
                vals[k] = v
        out[key] = vals
    return out


def assert_same_rows(a, b):
    assert a.keys() == b.keys()
    for key in a:
        for col, va in a[key].items():
            vb = b[key][col]
            if isinstance(va, float) and isinstance(vb, float):
                assert vb == pytest.approx(va, rel=1e-9, abs=1e-9, nan_ok=True), (key, col)
            else:
                assert va == vb, (key, col)


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory):
    """Three scenarios of the small study, in this process."""
    tmp = tmp_path_factory.mktemp("study")
    path = write_study(tmp)
    out = tmp / "out"
    buf = io.StringIO()
    with redirect_stdout(buf):
        code = cli.main(["study", str(path), "--limit", "3", "--out", str(out), "--workers", "0"])
    return {"code": code, "stdout": buf.getvalue(), "out": out, "path": path,
            "rows": rows_of(out / "results.csv")}


def test_limit_runs_first_scenarios_and_writes_rows_report_figures(reference_run):
    assert reference_run["code"] == 0
    rows = reference_run["rows"]
    assert sorted({r["scenario"] for r in rows}) == ["s0000", "s0001", "s0002"]
    assert sorted({r["method"] for r in rows}) == ["static", "static-sqpmethod"]
    assert len(rows) == 6 and all(r["status"] == "ok" for r in rows)
    assert {r["code"] for r in rows} == {study.code_fingerprint()}
    # errors are Eq. 3.88 of the row's own weights
    for r in rows:
        gross, true = float(r["gross"]), float(r["true_gross"])
        assert float(r["err_gross"]) == pytest.approx(100 * (gross - true) / true, rel=1e-9)
        assert abs(float(r["err_gross"])) < 5          # Method I at 5 % noise: gross within a few %
        assert 15 <= float(r["vehicle.speed"]) <= 30 and r["road.profile"] in ("smooth", "ISO-A")
    out = reference_run["out"]
    report = (out / "report.md").read_text()
    for name in ("errors_distribution.png", "error_vs_speed.png", "error_vs_roughness.png",
                 "cost323_classes.png"):
        assert (out / name).stat().st_size > 1000 and name in report
    assert "pi0 = 2 Phi(2 / 1" in report and "| static | gross weight | 3 |" in report
    assert "COST 323 classes (RII, environment I)" in reference_run["stdout"]
    assert "static: gross weight" in reference_run["stdout"]


def test_scenarios_are_drawn_from_the_seed_and_do_not_depend_on_their_number(tmp_path):
    a = study.load_study(write_study(tmp_path, seed=11, name="a.toml"))
    b = study.load_study(write_study(tmp_path, seed=11, name="b.toml"))
    c = study.load_study(write_study(tmp_path, seed=12, name="c.toml"))
    assert [s.values for s in a.scenarios] == [s.values for s in b.scenarios]
    assert [s.values for s in a.scenarios] != [s.values for s in c.scenarios]
    # scenario i from default_rng([seed, i]) alone: draw it again by hand
    rng = np.random.default_rng([11, 4])
    assert a.scenarios[4].values["vehicle.speed"] == rng.uniform(15.0, 30.0)
    assert len({s.values["road.seed"] for s in a.scenarios}) == 6


def test_rows_are_the_same_in_worker_processes(reference_run, tmp_path):
    out = tmp_path / "procs"
    run = study.run_study(study.load_study(reference_run["path"]), out, workers=2, limit=2,
                          progress=False, report=False)
    assert run.computed == 4 and run.workers == 2
    mine = comparable(rows_of(out / "results.csv"))
    ref = {k: v for k, v in comparable(reference_run["rows"]).items() if k[0] in ("s0000", "s0001")}
    assert_same_rows(ref, mine)


def test_resume_computes_only_the_missing_rows(reference_run, tmp_path):
    out = tmp_path / "resume"
    out.mkdir()
    lines = (reference_run["out"] / "results.csv").read_text().splitlines(keepends=True)
    kept = lines[:3]                                   # header + 2 rows
    (out / "results.csv").write_text("".join(kept) + lines[3][: len(lines[3]) // 2])  # a cut line
    s = study.load_study(reference_run["path"])
    run = study.run_study(s, out, workers=0, limit=3, progress=False, report=False)
    assert (run.computed, run.reused) == (4, 2)
    text = (out / "results.csv").read_text()
    assert text.startswith("".join(kept))              # the rows already there are kept as written
    got = comparable(rows_of(out / "results.csv"))
    assert len(got) == 6 == len(rows_of(out / "results.csv"))
    assert_same_rows(comparable(reference_run["rows"]), got)
    again = study.run_study(s, out, workers=0, limit=3, progress=False, report=False)
    assert (again.computed, again.reused) == (0, 6)


def test_a_changed_study_refuses_to_mix_rows(reference_run, tmp_path):
    other = study.load_study(write_study(tmp_path, seed=99))
    with pytest.raises(ValueError, match="another problem"):
        study.run_study(other, reference_run["out"], workers=0, limit=1, progress=False, report=False)


def test_dask_local_cluster_gives_the_same_rows(reference_run, tmp_path):
    distributed = pytest.importorskip("distributed")
    # the 200-truck population study's first scenarios (Method I only, to stay quick), and the small study
    population = study.load_study(ROOT / "problems" / "study_population.toml")
    population = dataclasses.replace(population, methods=population.methods[:2])
    local = study.run_study(population, tmp_path / "local", workers=0, limit=3, progress=False, report=False)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        run = study.run_study(population, tmp_path / "dask_pop", scheduler=client.scheduler.address,
                              limit=3, progress=False, report=False)
        small = study.run_study(study.load_study(reference_run["path"]), tmp_path / "dask",
                                scheduler=client.scheduler.address, limit=3, progress=False, report=False)
    assert (local.computed, run.computed, small.computed) == (6, 6, 6) and run.workers == "dask"
    assert_same_rows(comparable(rows_of(tmp_path / "local" / "results.csv")),
                     comparable(rows_of(tmp_path / "dask_pop" / "results.csv")))
    assert_same_rows(comparable(reference_run["rows"]), comparable(rows_of(tmp_path / "dask" / "results.csv")))


def test_dp_usc_rows_have_load_errors(tmp_path):
    path = write_study(tmp_path, extra_methods='[[methods]]\nmethod = "dp-usc"\nregularization = 1e-3\nmodes = 8\n')
    run = study.run_study(study.load_study(path), tmp_path / "o", workers=0, limit=1, progress=False)
    rows = {r["method"]: r for r in rows_of(tmp_path / "o" / "results.csv")}
    dp = rows["dp-usc"]
    assert dp["status"] == "ok", dp["status"]
    assert float(dp["lambda"]) == 1e-3 and float(dp["load_err_1"]) > 0
    assert abs(float(dp["err_gross"])) < 5
    assert run.computed == 3


@pytest.mark.parametrize("edit, message", [
    (("[study]", "[studies]"), "missing section \\[study\\]"),
    (('method = "static"\n[[methods]]', 'method = "static-ish"\n[[methods]]'), "methods\\[0\\].method"),
    (('distribution = "uniform", low = 15.0', 'distribution = "gaussian", low = 15.0'),
     "random.vehicle.speed.distribution"),
    (("low = 15.0, high = 30.0", "low = 30.0, high = 15.0"), "random.vehicle.speed: low must be below high"),
    (("body_mass =", "body_mas ="), "scenario s0000 .*unknown key.*body_mas"),
    (('test_conditions = "RII"', 'test_conditions = "R2"'), "cost323.test_conditions"),
    (("scenarios = 6", "scenarios = 0"), "study.scenarios"),
    (('values = ["smooth", "ISO-A"]', 'values = ["smooth", "ISO-Q"]'), "road.profile"),
])
def test_bad_study_file_raises_naming_the_key_before_any_work(tmp_path, edit, message, capsys):
    path = write_study(tmp_path)
    path.write_text(path.read_text().replace(*edit, 1))
    with pytest.raises(ValueError, match=message):
        study.load_study(path)
    assert cli.main(["study", str(path), "--out", str(tmp_path / "o")]) == 2
    assert "bwim study: error" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_criteria_split_single_axles_groups_and_axles_of_groups():
    # hand-made rows: a 3-axle truck (steer + tandem 2-3) and a 2-axle truck
    rows = [{"status": "ok", "axle_groups": "1|2-3", "err_gross": "1.0", "err_axle_1": "2.0",
             "err_axle_2": "-3.0", "err_axle_3": "4.0", "err_group_1": "0.5"},
            {"status": "ok", "axle_groups": "1|2", "err_gross": "-1.0", "err_axle_1": "5.0",
             "err_axle_2": "6.0"},
            {"status": "failed: SolveError", "axle_groups": "1|2", "err_gross": ""}]
    e = criterion_errors(rows)
    assert e["gross"].tolist() == [1.0, -1.0]
    assert e["single"].tolist() == [2.0, 5.0, 6.0]
    assert e["group"].tolist() == [0.5]
    assert e["axle_of_group"].tolist() == [-3.0, 4.0]


def test_report_classes_are_cost323_of_the_rows(reference_run):
    rows = reference_run["rows"]
    gross = [float(r["err_gross"]) for r in rows if r["method"] == "static"]
    expected = cost323.classify(gross, "gross", "RII", "I")
    report = (reference_run["out"] / "report.md").read_text()
    assert f"| static | gross weight | 3 | {expected.mean:+.2f} | {expected.std:.2f} |" in report
    assert f"**{expected.cls}**" in report


@pytest.mark.parametrize("method_table, message", [
    ('method = "dp"\nregularization = -1', r"methods\[2\].*identification.regularization .*-1"),
    ('method = "static"\nlabel = "typo"\nsolvr = "ipopt"', r"methods\[2\].*'solvr' \(did you mean 'solver'\?\)"),
    ('method = "static"\nlabel = "q"\nsolver = "sqpmethod"\nqpsol = "nosuch"', r"methods\[2\] \(q\): qpsol 'nosuch'"),
    ('method = "static"\nlabel = "o"\nsolver_options = { nosuch = 1 }',
     r"methods\[2\] \(o\): identification.solver_options = \{'nosuch': 1\} \(ipopt\): Unknown option: nosuch"),
    ('method = "static"\nlabel = "i"\nsolver_options = { ipopt = { nosuch = 1 } }', r"No such IPOPT option: nosuch"),
    ('method = "static"\nlabel = "b"\nweights = [1.0, 2.0]', r"methods\[2\] \(b\): weights \(B\) must be a \(3, 3\)"),
    ('method = "static"\nlabel = "il"\ninfluence_lines = "no_such_lines.csv"', r"methods\[2\] \(il\): .*no_such_lines.csv"),
    ('method = "mhe"\nsolver = "osqp"\nsolver_options = { osqp = { nosuch = 1 } }',
     r"methods\[2\] \(mhe-osqp\): identification.mhe_solver_options"),
])
def test_bad_method_options_are_refused_before_the_first_scenario(tmp_path, method_table, message, capsys,
                                                                  monkeypatch):
    path = write_study(tmp_path, extra_methods="[[methods]]\n" + method_table + "\n")
    simulated = []
    monkeypatch.setattr(study, "_run_scenario", lambda task: simulated.append(task) or [])
    with pytest.raises(ValueError, match=message):
        study.load_study(path)
    assert cli.main(["study", str(path), "--out", str(tmp_path / "o"), "--workers", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("bwim study: error: ") and "\n" not in err and len(err) < 600
    assert not (tmp_path / "o").exists() and not simulated


def test_limit_applies_before_validating_a_huge_study(tmp_path, monkeypatch):
    text = STUDY.format(problem=REFERENCE.as_posix(), seed=3, extra_methods="").replace(
        "scenarios = 6", "scenarios = 10000000")
    path = tmp_path / "huge.toml"
    path.write_text(text + '\n[grid]\nbridge.damping_ratio = [0.01, 0.02, 0.05]\n')
    validated = []
    real = study.Scenarios.problem
    monkeypatch.setattr(study.Scenarios, "problem", lambda self, s: validated.append(s.index) or real(self, s))
    s = study.load_study(path)
    assert len(s.scenarios) == 30_000_000 and validated == [0]
    run = study.run_study(s, tmp_path / "o", workers=0, limit=1, progress=False, report=False)
    assert validated == [0, 0] and run.computed == 2
    rows = rows_of(tmp_path / "o" / "results.csv")
    assert [r["scenario"] for r in rows] == ["s00000000", "s00000000"]
    # scenario ids, draws and the grid's order do not depend on how many are made
    last = s.scenarios[-1]
    assert last.id == "s29999999" and last.values["bridge.damping_ratio"] == 0.05
    assert s.scenarios[10_000_000].values["bridge.damping_ratio"] == 0.02
    assert s.scenarios.index_of(last.id) == 29_999_999 and s.scenarios.index_of("s0001") is None
    rng = np.random.default_rng([3, 29_999_999])
    assert last.values["vehicle.speed"] == rng.uniform(15.0, 30.0)


def test_scenarios_are_the_grid_points_first_key_outermost_each_drawn_scenarios_times(tmp_path):
    path = write_study(tmp_path)
    path.write_text(path.read_text().replace("scenarios = 6", "scenarios = 2")
                    + "\n[grid]\nbridge.elements = [10, 12]\nvehicle.cg_from_front_axle = [1.8, 2.0, 2.2]\n")
    s = study.load_study(path)
    points = [(sc.values["bridge.elements"], sc.values["vehicle.cg_from_front_axle"]) for sc in s.scenarios]
    assert points == [p for p in itertools.product([10, 12], [1.8, 2.0, 2.2]) for _ in range(2)]
    assert len({sc.digest for sc in s.scenarios}) == 12


def test_a_flagged_result_carries_its_warning_codes_into_the_row_and_the_report(tmp_path):
    # a weight cap of 20 kN holds every axle of the ~100 kN trucks at its bound
    path = write_study(tmp_path, extra_methods='[[methods]]\nmethod = "static"\nlabel = "capped"\n'
                                               'weight_cap = 20000.0\n')
    out = tmp_path / "out"
    with redirect_stdout(io.StringIO()):
        assert cli.main(["study", str(path), "--limit", "1", "--out", str(out), "--workers", "0"]) == 0
    rows = {r["method"]: r for r in rows_of(out / "results.csv")}
    assert rows["static"]["warnings"] == ""
    assert "weight_at_bound" in rows["capped"]["warnings"].split("|")
    report = (out / "report.md").read_text()
    assert "1 row(s) flagged by the result checks (bwim.trust: " in report and "weight_at_bound" in report
