"""The newcomer's path: the README stands alone, its first command installs what the tour needs, and
scripts/readme_tour.py (run by .ci/run) finds and runs exactly the README's commands."""
from __future__ import annotations

import importlib.util
from pathlib import Path
import re
import shlex
import tomllib

import pytest

from bwim.cli import build_parser

ROOT = Path(__file__).resolve().parent.parent
README_TEXT = (ROOT / "README.md").read_text(encoding="utf-8")

spec = importlib.util.spec_from_file_location("readme_tour", ROOT / "scripts" / "readme_tour.py")
readme_tour = importlib.util.module_from_spec(spec)
spec.loader.exec_module(readme_tour)


# ---------------------------------------------------------------- the README stands alone
@pytest.mark.parametrize("pattern, what", [
    (r"\.\./", "a path outside the repository"),
    (r"(?<![\w.])/(work|tmp|root|home|usr|opt|mnt)/", "an absolute path"),
    (r"(?i)\bissues?\s*#?\d+", "an issue number"),
    (r"(?<![\w/])#\d+\b", "an issue number"),
    (r"ERRATA\.md|shared/seed", "a file that is not in the repository"),
])
def test_readme_names_nothing_outside_the_repository(pattern, what):
    hits = [line.strip()[:100] for line in README_TEXT.splitlines() if re.search(pattern, line)]
    assert not hits, f"README.md has {what}: {hits}"


def test_readme_states_the_machine_with_its_timings():
    timed = [p for p in README_TEXT.split("\n\n") if re.search(r"\btook (about )?\d+ (minutes|s)\b", p)]
    assert timed
    for paragraph in timed:
        assert "CPU" in paragraph, f"a timing without the machine: {paragraph[:100]!r}"


def test_readme_starts_with_install_and_main_job_then_install_tests_and_run_them():
    first, second = readme_tour.commands(readme_tour.code_blocks(README_TEXT)[0])[:2]
    assert first.startswith("python3 -m venv .venv && . .venv/bin/activate && pip install . && bwim ")
    # the main job is weighing traffic: the bundled record into its log
    assert "bwim weigh problems/weigh.toml --measurements problems/data/traffic/measurements.csv" in first
    assert second.startswith("python3 -m venv .venv && . .venv/bin/activate && pip install '.[test]'")
    assert second.endswith("&& python -m pytest -q")


# ---------------------------------------------------------------- the first command installs the tour
def test_matplotlib_is_a_core_dependency_so_pip_install_dot_draws_the_figures():
    with (ROOT / "pyproject.toml").open("rb") as fh:
        project = tomllib.load(fh)["project"]
    assert any(re.match(r"matplotlib\b", d) for d in project["dependencies"])
    assert "plot" not in project.get("optional-dependencies", {})
    assert any(re.match(r"hypothesis\b", d) for d in project["optional-dependencies"]["test"])


def test_no_install_hint_names_an_extra_of_an_uninstalled_package():
    """``pip install 'bwim[...]'`` does not work from a clone: hints say ``'.[...]'`` or the package."""
    offenders = [f"{p.relative_to(ROOT)}:{i}" for p in sorted((ROOT / "bwim").rglob("*.py"))
                 for i, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1)
                 if "bwim[" in line]
    assert not offenders, offenders


# ---------------------------------------------------------------- the tour check finds the commands
def test_tour_check_runs_the_first_commands_bwim_parts_then_every_tour_command_in_order():
    cmds = readme_tour.all_commands(README_TEXT)
    assert cmds[:1] == ["bwim weigh problems/weigh.toml --measurements problems/data/traffic/measurements.csv "
                        "--truth problems/data/traffic/vehicles.csv --out out/traffic/"]
    tour = readme_tour.tour_commands(README_TEXT)
    assert cmds[1:] == tour
    assert tour[:2] == ["bwim simulate problems/reference.toml --out out/",
                        "bwim identify problems/reference.toml --measurements out/measurements.csv "
                        "--truth out/truth.csv --out out/weigh/"]
    subcommands = [c.split()[1] for c in tour if c.startswith("bwim ")]
    for needed in ("simulate", "identify", "study", "explain"):
        assert needed in subcommands
    assert any(c.startswith("bwim simulate") and "--plot" in c for c in tour)
    assert any(c.startswith("bwim identify") and "--plot" in c for c in tour)
    assert any(c.startswith("bwim explain") and "--plot" in c for c in tour)


def _expanded(cmds):
    """The tour's bwim commands as argv lists, its ``NAME="..."`` variables substituted."""
    env, out = {}, []
    for cmd in cmds:
        words = shlex.split(cmd, comments=True)
        m = re.fullmatch(r"([A-Za-z_]\w*)=(.*)", cmd.split("#")[0].strip())
        if m and len(words) == 1:
            env[m.group(1)] = words[0].split("=", 1)[1]
            continue
        argv = []
        for w in words:
            argv += env[w[1:]].split() if w.startswith("$") else [w]
        out.append(argv)
    return out


def test_every_tour_command_parses_and_every_study_in_it_is_limited():
    for argv in _expanded(readme_tour.all_commands(README_TEXT)):
        assert argv[0] == "bwim", argv
        args = build_parser().parse_args(argv[1:])     # a README typo fails here, not in CI
        if args.command == "study":
            assert args.limit is not None and args.limit <= 2, f"study without a small --limit: {argv}"
            assert args.scheduler is None, "the tour cannot assume a Dask cluster"


def test_code_blocks_join_continuations_and_drop_comments():
    text = "```bash\n# a comment\nbwim simulate p.toml \\\n    --out o   # note\n\n```\n```python\nx = 1\n```\n"
    assert readme_tour.commands(readme_tour.code_blocks(text)[0]) == ["bwim simulate p.toml --out o   # note"]
    assert readme_tour.code_blocks(text, "python") == [["x = 1"]]


def test_tour_stops_at_the_first_failing_command_with_its_exit_code(tmp_path, capfd):
    rc = readme_tour.run_tour(['X="a b"', 'test "$X" = "a b"', "test -d problems", "(exit 7)",
                               "touch never"], tmp_path, ["true"], timeout=30)
    assert rc == 7
    assert not (tmp_path / "never").exists()
    err = capfd.readouterr().err
    assert "[3/5] ok" in err and "FAILED (exit 7)" in err
