"""Every file of problems/ runs with the command its comment block gives.

A problem or study file's comment block has ``# Run:`` followed by one or more ``bwim ...``
commands (a line ending in a backslash continues on the next comment line).  Each command is run
through :func:`bwim.cli.main` from a scratch folder in which ``problems`` points at the library, so
the commands' ``out/...`` folders land in the scratch folder.  Study commands run with
``--limit 2`` appended (the study file itself is loaded and validated whole); everything else runs
as written.  Vehicle files (problems/vehicles/) have no command of their own: they are loaded, and
run as part of the problems that use them.  CSV files are the data the commands read.
"""
from __future__ import annotations

import shlex
from pathlib import Path

import pytest

from bwim import cli
from bwim.problem import load_problem, load_vehicle
from bwim.studies.study import load_study

ROOT = Path(__file__).resolve().parent.parent
LIBRARY = ROOT / "problems"
TOML_FILES = sorted(p for p in LIBRARY.rglob("*.toml") if "vehicles" not in p.parts)
VEHICLE_FILES = sorted((LIBRARY / "vehicles").glob("*.toml"))


def run_commands(path: Path) -> list[list[str]]:
    """The ``bwim`` commands of a file's ``# Run:`` block, as argument lists (without ``bwim``)."""
    lines = path.read_text().splitlines()
    commands, current, in_block = [], None, False
    for line in lines:
        if not line.startswith("#"):
            break
        body = line[1:].strip()
        if body.startswith("Run:"):
            in_block = True
            body = body[len("Run:"):].strip()
        elif not in_block:
            continue
        if current is not None:                       # a continuation line
            current += " " + body
        elif body.startswith("bwim "):
            current = body
        else:
            in_block = False
            continue
        if current.endswith("\\"):
            current = current[:-1].rstrip()
        else:
            commands.append(shlex.split(current)[1:])
            current = None
    return commands


def test_the_parser_reads_continued_and_several_commands(tmp_path):
    f = tmp_path / "x.toml"
    f.write_text("# what it teaches\n# Run:  bwim simulate a.toml \\\n#            --out out/a\n"
                 "#       bwim identify a.toml --out out/b\n#       (a remark)\n# more text\n[bridge]\n")
    assert run_commands(f) == [["simulate", "a.toml", "--out", "out/a"], ["identify", "a.toml", "--out", "out/b"]]


def test_every_file_has_a_teaching_comment_and_a_command():
    assert TOML_FILES, "no problem files found"
    for path in TOML_FILES:
        text = path.read_text()
        assert text.startswith("# problems/"), f"{path.name}: the comment block names the file first"
        assert "Teaches:" in text.split("\n[")[0], f"{path.name}: the comment block says what it teaches"
        assert run_commands(path), f"{path.name}: no '# Run:' command"


@pytest.mark.parametrize("path", VEHICLE_FILES, ids=lambda p: p.name)
def test_vehicle_file_loads(path):
    vehicle = load_vehicle(path)
    assert len(vehicle.axle_offsets) >= 2


@pytest.fixture()
def scratch(tmp_path, monkeypatch):
    (tmp_path / "problems").symlink_to(LIBRARY, target_is_directory=True)
    monkeypatch.chdir(tmp_path)
    return tmp_path


@pytest.mark.parametrize("path", TOML_FILES, ids=lambda p: str(p.relative_to(LIBRARY)))
def test_file_runs_with_its_commands(path, scratch, capsys):
    text = path.read_text()
    if text.lstrip("# \n").find("[study]") >= 0 and "\n[study]" in text:
        load_study(path)                              # the whole study validates
    elif "\n[bridge]" in text:
        load_problem(path)
    for argv in run_commands(path):
        if argv[0] == "study":
            argv = argv + ["--limit", "2"]
        code = cli.main(argv)
        err = capsys.readouterr().err
        assert code == 0, f"{path.name}: bwim {' '.join(argv)} failed:\n{err[-2000:]}"
