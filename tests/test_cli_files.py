"""The command line and its files: every refusal one line with exit 2 and no traceback, sizes
that cannot fit refused up front, inputs decoded or named, outputs atomic and never stale,
help texts, ``--version`` and progress.

A small problem throughout (the reference half-car at 200 Hz on 10 elements) so the file runs in
seconds.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
import subprocess
import sys

import numpy as np
import pytest

import bwim
from bwim import api, cli, sizes
from bwim.outputs import OutputFolder
from bwim.progress import HEARTBEAT_S, Progress
from bwim.estimate import SolveError
from bwim.io import read_csv_columns, replacing, write_csv
from bwim.validation import SHOWN_LENGTH, shorten, shown

ROOT = Path(__file__).resolve().parent.parent
REFERENCE = ROOT / "problems" / "reference.toml"


def small_problem_text(**changes) -> str:
    """problems/reference.toml at 200 Hz, 2 % noise, 10 elements, with ``changes`` ({"key":
    "value"} replacing the line ``key = ...``, or appended with a section as "[section] key")."""
    lines = REFERENCE.read_text().splitlines()
    base = {"sampling_rate": "200.0", "noise_level": "0.02", "elements": "10"}
    base.update({k: v for k, v in changes.items() if " " not in k})
    out = []
    for line in lines:
        key = line.split("=")[0].strip()
        if "=" in line and key in base:
            line = f"{key} = {base[key]}"
        out.append(line)
    for k, v in changes.items():
        if " " in k:                                   # "[section] key": a new table
            section, key = k.split(" ")
            out += [section, f"{key} = {v}"]
    return "\n".join(out) + "\n"


def write_problem(path: Path, **changes) -> Path:
    path.write_text(small_problem_text(**changes))
    return path


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """The small problem simulated once: its path and the folder of truth.csv, measurements.csv."""
    base = tmp_path_factory.mktemp("files")
    problem = write_problem(base / "small.toml")
    assert cli.main(["simulate", str(problem), "--out", str(base / "sim")]) == 0
    return {"dir": base, "problem": problem, "measurements": base / "sim" / "measurements.csv",
            "truth": base / "sim" / "truth.csv"}


def one_line_error(capsys, code, *words):
    """Exit code 2, stderr one ``bwim <command>: error: ...`` line containing ``words``, no traceback."""
    err = capsys.readouterr().err
    assert code == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("bwim ") and ": error: " in lines[0], err
    assert "Traceback" not in err
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


def identify(run, *extra, out=None, problem=None, measurements=None):
    return cli.main(["identify", str(problem or run["problem"]), "--measurements",
                     str(measurements or run["measurements"]),
                     "--out", str(out or run["dir"] / "weigh")] + list(extra))


# ============================================================================ 1. errors
def test_a_failed_solve_is_one_line_with_exit_2(run, tmp_path, capsys):
    # usc_max_iterations = 1: DP+USC stops unconverged (a SolveError, a RuntimeError)
    problem = write_problem(tmp_path / "usc1.toml", **{"[identification] usc_max_iterations": "1"})
    code = identify(run, "--method", "dp-usc", "--lambda", "1", problem=problem, out=tmp_path / "o")
    one_line_error(capsys, code, "DP+USC", "max_iterations")
    assert not (tmp_path / "o" / "summary.json").exists()


def test_an_ipopt_failure_is_one_line_with_exit_2(run, tmp_path, capsys, monkeypatch):
    def failing(*args, **kwargs):
        raise SolveError("Method I (ipopt) did not solve: 0 iterations", "Invalid_Number_Detected")

    monkeypatch.setattr(api, "identify", failing)
    one_line_error(capsys, identify(run, out=tmp_path / "o"), "Invalid_Number_Detected")
    assert not (tmp_path / "o" / "summary.json").exists()


def test_out_an_existing_file_is_refused_naming_it(run, tmp_path, capsys):
    f = tmp_path / "taken"
    f.write_text("mine")
    one_line_error(capsys, identify(run, out=f), "--out", str(f), "is a file")
    assert f.read_text() == "mine"
    one_line_error(capsys, cli.main(["simulate", str(run["problem"]), "--out", str(f)]), "is a file")


def test_out_below_a_file_gives_the_os_reason_and_the_path(run, tmp_path, capsys):
    f = tmp_path / "taken"
    f.write_text("mine")
    one_line_error(capsys, identify(run, out=f / "sub"), "Not a directory", str(f / "sub"))


def test_an_unwritable_folder_gives_one_line_naming_it(run, tmp_path, capsys, monkeypatch):
    # (the tests may run as root, for whom no folder is unwritable: the OS's refusal is simulated)
    def refuse(self, *args, **kwargs):
        raise PermissionError(13, "Permission denied", str(self))

    monkeypatch.setattr(Path, "mkdir", refuse)
    one_line_error(capsys, identify(run, out=tmp_path / "locked"), "Permission denied", "locked")


def test_a_5000_character_path_is_named_shortened(run, tmp_path, capsys):
    long_out = tmp_path / ("b" * 5000)
    line = one_line_error(capsys, identify(run, out=long_out), "File name too long", "(5")
    assert len(line) < 400
    long_problem = "a/" * 2500 + "p.toml"
    line = one_line_error(capsys, cli.main(["simulate", long_problem, "--out", str(tmp_path / "o")]))
    assert len(line) < 400 and "characters)" in line


def test_a_problem_path_that_is_a_folder_is_named(tmp_path, capsys):
    code = cli.main(["simulate", str(tmp_path), "--out", str(tmp_path / "o")])
    one_line_error(capsys, code, "problem file", "is a folder")


def test_binary_files_are_refused_naming_the_file(run, tmp_path, capsys):
    blob = bytes(range(256)) * 4
    meas = tmp_path / "record.csv"
    meas.write_bytes(blob)
    one_line_error(capsys, identify(run, measurements=meas, out=tmp_path / "o"), "record.csv", "not UTF-8")
    toml = tmp_path / "problem.toml"
    toml.write_bytes(b"[bridge]\nspan = 30.0\n" + blob)
    code = cli.main(["simulate", str(toml), "--out", str(tmp_path / "o")])
    one_line_error(capsys, code, "problem.toml", "not UTF-8")
    il = tmp_path / "lines.csv"
    il.write_bytes(blob)
    code = identify(run, "--influence-lines", str(il), out=tmp_path / "o")
    one_line_error(capsys, code, "lines.csv", "not UTF-8")
    nul = tmp_path / "nul.csv"
    nul.write_bytes(b"t,M_1,M_2,M_3\n0,1,2\x00,3\n")
    one_line_error(capsys, identify(run, measurements=nul, out=tmp_path / "o"), "nul.csv")


def test_out_of_memory_is_one_line(run, tmp_path, capsys, monkeypatch):
    def exhausted(*args, **kwargs):
        raise MemoryError("Unable to allocate 29.1 TiB for an array")

    monkeypatch.setattr(api, "simulate", exhausted)
    code = cli.main(["simulate", str(run["problem"]), "--out", str(tmp_path / "o")])
    one_line_error(capsys, code, "out of memory", "29.1 TiB")


def test_a_huge_value_is_shown_shortened(tmp_path, capsys):
    problem = write_problem(tmp_path / "p.toml", profile='"' + "x" * 1_000_000 + '"')
    code = cli.main(["simulate", str(problem), "--out", str(tmp_path / "o")])
    line = one_line_error(capsys, code, "road.profile", "(1000002 characters)")
    assert len(line) < 300


def test_shorten_keeps_short_values_and_cuts_long_ones():
    assert shown("smooth") == "'smooth'" and shown([1.0, 2.0]) == "[1.0, 2.0]"
    cut = shorten("y" * 10_000)
    assert len(cut) <= SHOWN_LENGTH + 10 and "(10000 characters)" in cut
    assert cut.startswith("yyyy") and cut.endswith("yyyy")


def test_errors_on_the_real_command_line_have_no_traceback(run, tmp_path):
    # through the interpreter, as a user runs it: the real stderr, not a captured one
    blob = tmp_path / "blob.csv"
    blob.write_bytes(b"\xff\xfe\x00binary")
    proc = subprocess.run([sys.executable, "-m", "bwim", "identify", str(run["problem"]),
                           "--measurements", str(blob), "--out", str(tmp_path / "o")],
                          capture_output=True, text=True, cwd=ROOT, timeout=300,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "blob.csv" in proc.stderr
    assert "Traceback" not in proc.stderr


# ============================================================================ 2. sizes
@pytest.mark.parametrize("command", ["simulate", "identify"])
def test_a_million_elements_is_refused_with_the_estimate(run, tmp_path, capsys, command):
    problem = write_problem(tmp_path / "big.toml", elements="1000000")
    argv = [command, str(problem), "--out", str(tmp_path / "o")]
    if command == "identify":
        argv += ["--measurements", str(run["measurements"])]
    one_line_error(capsys, cli.main(argv), "bridge.elements = 1000000", "TB of memory",
                   "BWIM_MAX_MEMORY_GB")
    assert not (tmp_path / "o" / "summary.json").exists()


def test_a_gigahertz_sampling_rate_is_refused_with_the_estimate(tmp_path, capsys):
    problem = write_problem(tmp_path / "fast.toml", sampling_rate="1e9")
    code = cli.main(["simulate", str(problem), "--out", str(tmp_path / "o")])
    one_line_error(capsys, code, "Newmark steps", "measurement.sampling_rate = 1e+09 Hz", "of memory")


def test_3000_elements_are_refused_for_simulate_and_for_method_two(run, tmp_path, capsys):
    problem = write_problem(tmp_path / "e3000.toml", elements="3000")
    code = cli.main(["simulate", str(problem), "--out", str(tmp_path / "o")])
    one_line_error(capsys, code, "bridge.elements = 3000", "6000 bridge DOFs")
    code = identify(run, "--method", "dp-usc", problem=problem, out=tmp_path / "o")
    one_line_error(capsys, code, "bridge.elements = 3000")


def test_the_limits_come_from_the_environment(run, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("BWIM_MAX_SECONDS", "1e-6")
    code = cli.main(["simulate", str(run["problem"]), "--out", str(tmp_path / "o")])
    one_line_error(capsys, code, "the time limit of", "BWIM_MAX_SECONDS")
    monkeypatch.setenv("BWIM_MAX_SECONDS", "soon")
    code = cli.main(["simulate", str(run["problem"]), "--out", str(tmp_path / "o")])
    one_line_error(capsys, code, "BWIM_MAX_SECONDS", "'soon'")


def test_a_record_too_large_to_read_is_refused_before_it_is_opened(run, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("BWIM_MAX_MEMORY_GB", "0.1")         # below what any run needs
    code = identify(run, out=tmp_path / "o")
    one_line_error(capsys, code, "reading measurements file", "measurements.csv", "memory limit of 100 MB")


def test_no_bundled_problem_is_near_the_limits():
    from bwim.model.interaction import time_grid

    max_bytes, max_seconds = sizes.limits()
    for path in sorted((ROOT / "problems").glob("*.toml")):
        if "[study]" in path.read_text():
            continue
        problem = bwim.load_problem(path)
        if problem.crosses not in ("geometry", None):       # None: a weighing problem, nothing to simulate
            grid = time_grid(problem)
            cost = sizes.check_simulation(problem, grid.time_step, grid.n_steps)
            assert cost.memory_bytes < max_bytes / 4 and cost.seconds < max_seconds / 4, path.name


def test_the_estimates_follow_the_measurements():
    from bwim.model.bridge import BridgeParameters

    bridge = BridgeParameters(span=30.0, flexural_rigidity=1.27e11, mass_per_length=12000.0,
                              elements=1600)                                  # 3200 DOFs
    cost = sizes.simulation_cost(bridge, 1715, 4, 2, 3)
    assert 0.7e9 < cost.memory_bytes < 3e9 and 30 < cost.seconds < 120      # 1.4 GB, 56 s measured
    ref = BridgeParameters(span=30.0, flexural_rigidity=1.27e11, mass_per_length=12000.0, elements=30)
    # DP+USC with GCV on the reference at 1 kHz: 16 s measured; an estimate within 1x..4x
    assert 16 < sizes.method_two_cost(ref, 1715, 120, 2, 27).seconds < 64


# ============================================================================ 3. inputs
def test_a_bom_in_the_measurements_is_accepted(run, tmp_path, capsys):
    bom = tmp_path / "bom.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + run["measurements"].read_bytes())
    assert list(read_csv_columns(bom))[0] == "t"
    assert identify(run, measurements=bom, out=tmp_path / "a") == 0
    assert identify(run, out=tmp_path / "b") == 0
    a = json.loads((tmp_path / "a" / "summary.json").read_text())
    b = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert a["axle_weights_N"] == b["axle_weights_N"]


def test_a_bom_in_the_influence_lines_is_accepted(run, tmp_path):
    from bwim.influence import closed_form_values

    problem = bwim.load_problem(run["problem"])
    x = np.linspace(0.0, problem.bridge.span, 121)
    il = closed_form_values(x, problem.bridge.span, problem.sensor_positions)
    plain = tmp_path / "il.csv"
    write_csv(plain, {"x": x, **{f"IL_{j + 1}": il[:, j] for j in range(il.shape[1])}})
    bom = tmp_path / "il_bom.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + plain.read_bytes())
    for path, out in ((plain, "a"), (bom, "b")):
        assert identify(run, "--influence-lines", str(path), out=tmp_path / out) == 0
    a, b = (json.loads((tmp_path / o / "summary.json").read_text()) for o in "ab")
    assert a["axle_weights_N"] == b["axle_weights_N"]


def test_zero_vertical_support_stiffness_names_the_field(tmp_path, capsys):
    problem = tmp_path / "kv0.toml"
    problem.write_text(small_problem_text().replace("elements = 10",
                                                    "elements = 10\nsupport_vertical_stiffness = 0.0"))
    code = cli.main(["simulate", str(problem), "--out", str(tmp_path / "o")])
    one_line_error(capsys, code, "bridge.support_vertical_stiffness", "must be positive")
    with pytest.raises(ValueError, match="support_vertical_stiffness"):
        bwim.load_problem(problem)


# ============================================================================ 4. outputs
def test_replacing_leaves_the_old_file_and_no_temporary_on_failure(tmp_path):
    target = tmp_path / "data.csv"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with replacing(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("disk full")
    assert target.read_text() == "old" and sorted(os.listdir(tmp_path)) == ["data.csv"]
    with replacing(target) as tmp:
        assert tmp.parent == tmp_path and tmp.suffix == ".csv" and tmp != target
        tmp.write_text("new")
    assert target.read_text() == "new" and sorted(os.listdir(tmp_path)) == ["data.csv"]


def test_a_failed_rerun_leaves_no_stale_summary(run, tmp_path, capsys):
    out = tmp_path / "o"
    assert identify(run, "--plot", out=out) == 0
    assert {"summary.json", "fit.csv", "fit.png"} <= set(os.listdir(out))
    (out / "notes.txt").write_text("mine")
    bad = write_problem(tmp_path / "bad.toml", speed="-1.0")
    one_line_error(capsys, identify(run, problem=bad, out=out), "vehicle.speed")
    assert sorted(os.listdir(out)) == ["notes.txt"]        # only what is not identify's


def test_summary_is_not_written_when_another_file_fails(run, tmp_path, capsys, monkeypatch):
    import bwim.io

    real = bwim.io.write_csv

    def no_space(path, columns):
        if Path(path).name == "fit.csv":
            raise OSError(28, "No space left on device", str(path))
        return real(path, columns)

    monkeypatch.setattr(bwim.io, "write_csv", no_space)
    out = tmp_path / "o"
    one_line_error(capsys, identify(run, out=out), "No space left on device", "fit.csv")
    assert not (out / "summary.json").exists() and not (out / "fit.csv").exists()


def _order_of_replacements(monkeypatch):
    import bwim.io

    order = []
    real = os.replace

    def recording(src, dst):
        order.append(Path(dst).name)
        return real(src, dst)

    monkeypatch.setattr(bwim.io.os, "replace", recording)
    return order


def test_summary_json_is_written_last(run, tmp_path, monkeypatch):
    order = _order_of_replacements(monkeypatch)
    assert cli.main(["simulate", str(run["problem"]), "--out", str(tmp_path / "s"), "--plot"]) == 0
    assert order[-1] == "summary.json" and {"truth.csv", "measurements.csv", "moments.png"} <= set(order)
    order.clear()
    assert identify(run, "--method", "dp", "--lambda", "1", "--plot", "--truth", str(run["truth"]),
                    out=tmp_path / "i") == 0
    assert order[-1] == "summary.json" and {"fit.csv", "loads.csv", "fit.png", "loads.png"} <= set(order)


def test_simulate_and_identify_write_only_their_declared_outputs(run, tmp_path):
    from bwim.cli import identify as identify_cmd, simulate as simulate_cmd

    assert cli.main(["simulate", str(run["problem"]), "--out", str(tmp_path / "s"), "--plot"]) == 0
    assert set(os.listdir(tmp_path / "s")) <= set(simulate_cmd.OUTPUTS)
    assert identify(run, "--method", "dp", "--plot", "--truth", str(run["truth"]), out=tmp_path / "i") == 0
    assert set(os.listdir(tmp_path / "i")) <= set(identify_cmd.OUTPUTS)


def test_a_rerun_removes_temporaries_but_never_an_input(run, tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    (out / ".summary.json.123-abcd.tmp.json").write_text("{")
    meas = out / "fit.csv"                                    # an input with an output's name
    meas.write_bytes(run["measurements"].read_bytes())
    folder = OutputFolder(out, ("fit.csv", "summary.json"), inputs=[meas])
    assert [p.name for p in folder.removed] == [".summary.json.123-abcd.tmp.json"]
    assert meas.exists()


def test_calibrate_out_is_a_folder(tmp_path, capsys):
    cal = ROOT / "problems" / "calibration"
    code = cli.main(["calibrate", str(cal / "partly_fixed.toml"), "--runs", str(cal / "runs.toml"),
                     "--out", str(tmp_path / "cal" / "IL.csv")])
    one_line_error(capsys, code, "--out is the output folder", "IL.csv")
    assert not (tmp_path / "cal").exists()


# ============================================================================ 5. newcomer's CLI
def _help(capsys, *argv) -> str:
    with pytest.raises(SystemExit) as exc:
        cli.main(list(argv) + ["--help"])
    assert exc.value.code == 0
    return " ".join(capsys.readouterr().out.split())


def test_help_gives_defaults_and_choices(capsys):
    from bwim.estimators.settings import MHE_SOLVERS, STATIC_SOLVERS

    text = _help(capsys, "identify")
    for word in ("static", "dp-usc", "mhe", "(default)", "gcv", "lcurve", "default gcv",
                 "fe (the FE beam's lines, default)", "closed-form", "0 = all FE DOFs (default 0)",
                 "samples per horizon", *STATIC_SOLVERS, *MHE_SOLVERS):
        assert word in text, word
    text = _help(capsys, "explain")
    assert "default 0" in text and "static (Method I, default)" in text
    text = _help(capsys, "calibrate")
    assert "output folder" in text and "IL.csv" in text


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"bwim {bwim.__version__}"


class _Stream:
    def __init__(self, tty):
        self.tty, self.text = tty, ""

    def isatty(self):
        return self.tty

    def write(self, s):
        self.text += s

    def flush(self):
        pass


def test_progress_updates_in_place_only_on_a_terminal():
    tty = _Stream(True)
    p = Progress("simulate", stream=tty)
    for k in range(1, 5):
        p(k, 4)
    assert tty.text.count("\r") == 4 and tty.text.endswith("simulate: 100 %\n")

    now = [0.0]
    log = _Stream(False)
    p = Progress("dp-usc", stream=log, clock=lambda: now[0])
    for k, when in zip(range(1, 5), (1.0, HEARTBEAT_S + 1.0, HEARTBEAT_S + 2.0, HEARTBEAT_S + 3.0)):
        now[0] = when
        p(k, 4, "gcv over the lambda grid")
    assert "\r" not in log.text
    assert log.text.splitlines() == ["dp-usc: gcv over the lambda grid:  50 %",
                                     "dp-usc: gcv over the lambda grid: 100 %"]
    quick = _Stream(False)
    p = Progress("dp", stream=quick, clock=lambda: 0.0)
    for k in range(1, 5):
        p(k, 4, "gcv over the lambda grid")
    assert quick.text == ""                                 # a short run says nothing when logged


def test_simulate_writes_no_carriage_return_into_a_log(run, tmp_path, capsys):
    assert cli.main(["simulate", str(run["problem"]), "--out", str(tmp_path / "o")]) == 0
    err = capsys.readouterr().err
    assert "\r" not in err and "simulate: 100 %" in err


def test_long_solves_report_progress_only_when_asked(run, capsys):
    problem = bwim.load_problem(run["problem"])
    record = bwim.io.read_measurements(run["measurements"], problem)
    grid = [1e-4, 1e-3, 1e-2, 1e-1, 1.0]
    calls = []
    bwim.identify(problem, record, method="dp", lambda_grid=grid, progress=lambda *a: calls.append(a))
    assert calls == [(k, 5, "gcv over the lambda grid") for k in range(1, 6)]
    calls.clear()
    bwim.identify(problem, record, method="mhe", regularization=1.0, progress=lambda *a: calls.append(a))
    assert calls and calls[-1][2] == "MHE windows" and calls[-1][0] == calls[-1][1]
    bwim.identify(problem, record, method="dp", lambda_grid=grid)   # silent by default
    assert capsys.readouterr().err == ""


def test_simulating_a_geometry_only_problem_is_a_clear_error(tmp_path, capsys):
    problem = bwim.load_problem(ROOT / "problems" / "static_5axle.toml")
    with pytest.raises(ValueError, match="axle geometry only"):
        bwim.simulate(problem)
    code = cli.main(["simulate", str(ROOT / "problems" / "static_5axle.toml"), "--out", str(tmp_path / "o")])
    one_line_error(capsys, code, "axle geometry only")


@pytest.mark.parametrize("argv, says", [
    (["identify", "p.toml"], "the following arguments are required: --measurements, --out"),
    (["identify", "p", "--measurements", "m", "--out", "o", "--modes", "x"], "argument --modes: invalid int value: 'x'"),
    (["weigh-all"], "argument command: invalid choice: 'weigh-all'"),
])
def test_a_usage_error_is_one_line_naming_the_option_and_where_the_usage_is(capsys, argv, says):
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and says in err, err
    assert err.rstrip().endswith("--help)")
