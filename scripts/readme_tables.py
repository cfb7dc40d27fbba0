"""Regenerate the measured accuracy and speed tables of README.md.

Runs the benchmark scripts of scripts/ and a study, and writes what they measured between the
markers ``<!-- tables:start -->`` and ``<!-- tables:end -->`` of README.md (nothing else of the
README is touched):

* **accuracy**: ``bwim study problems/study_grid.toml`` (3 speeds x 3 roads x 2 noise levels, or
  ``--study FILE``), the mean and standard deviation of each method's gross and axle weight errors
  (Eq. 3.88) and its COST 323 class (bwim.studies.cost323), from the study's results.csv (rows already
  computed in ``--out`` are reused: a rerun is cheap);
* **speed**: the output of ``scripts/compare_solvers_static.py`` (Method I, Ipopt against
  sqpmethod), ``scripts/benchmark_dp.py`` (DP and DP+USC against the dense solve),
  ``scripts/benchmark_forward.py`` (the forward model), ``scripts/benchmark_mhe.py`` (the
  moving horizon against its previous path) and ``scripts/lfm_reference.py`` (the latent
  force model's load errors, intervals and time beside DP+USC), each as printed.

A script that is missing or fails is reported in its place, so the README says what was not
measured.  Times depend on the machine: the block records the date, the CPU count and Python.

Run:  python scripts/readme_tables.py [--study problems/study_grid.toml] [--out out/readme]
          [--quick]
      python scripts/readme_tables.py --only benchmark_forward.py   # one script's speed tables alone
      python scripts/readme_tables.py --accuracy                    # the accuracy table alone
"""
from __future__ import annotations

import argparse
import datetime
import os
from pathlib import Path
import platform
import subprocess
import sys

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
START, END = "<!-- tables:start -->", "<!-- tables:end -->"

SPEED_SCRIPTS = [
    ("Method I: Ipopt against sqpmethod (reference record)", "compare_solvers_static.py",
     ["--repeats", "20"], ["--repeats", "5"]),
    ("Method II: DP and DP+USC against the dense solve (reference, ISO-A, 20 m/s, 200 Hz)",
     "benchmark_dp.py", ["--repeat", "5"], ["--repeat", "2", "--no-dense"]),
    ("Method II: DP+USC with GCV at 1 kHz (reference, ISO-A, 20 m/s; 3000 unknown loads)",
     "benchmark_dp.py", ["--rate", "1000", "--repeat", "3", "--no-dense"],
     ["--rate", "1000", "--repeat", "1", "--no-dense", "--models", "modal"]),
    ("Forward model: bwim.simulate against a careful NumPy loop (reference problem)",
     "benchmark_forward.py", ["--repeats", "7"], ["--repeats", "5"]),
    ("Method II: the moving horizon's real-time factor with its defaults (reference, 200 Hz and 1 kHz)",
     "benchmark_mhe.py", ["--repeat", "3"], ["--repeat", "1", "--rates", "200"]),
    ("Method II with a learned load prior: LFM against DP+USC (reference crossing, 200 Hz, 5 % noise)",
     "lfm_reference.py", ["--seeds", "1", "2", "3"], ["--seeds", "1"]),
    ("Weighing traffic: bwim weigh on 10 and 60 minutes of traffic (200 Hz, five gauges, 2 processes)",
     "benchmark_weigh.py", ["--minutes", "10", "60"], ["--minutes", "10"]),
]


def replace_between_markers(text: str, block: str) -> str:
    """``text`` with what lies between the markers replaced by ``block`` (markers appended at the
    end when absent)."""
    if START in text and END in text:
        head, rest = text.split(START, 1)
        _, tail = rest.split(END, 1)
        return f"{head}{START}\n{block.strip()}\n{END}{tail}"
    if START in text or END in text:
        raise ValueError(f"README.md has only one of the markers {START} / {END}")
    return text.rstrip() + f"\n\n{START}\n{block.strip()}\n{END}\n"


def speed_section(title: str, name: str, args: list[str]) -> str:
    """One speed table: its title line, the command, and the script's output as printed."""
    return "\n".join([f"**{title}** (`python scripts/{name} {' '.join(args)}`):", "",
                      "```text", script_output(name, args), "```"])


def replace_speed_section(text: str, title: str, name: str, section: str) -> str:
    """``text`` with the speed table titled ``title`` (from its title line to the end of its code
    block, inside the markers) replaced by ``section``; nothing else changes.  A table not yet in
    the README goes after the last table of the same script ``scripts/<name>``.  A ValueError if
    there is neither."""
    if START not in text or END not in text:
        raise ValueError(f"README.md lacks the markers {START} / {END}")
    head, rest = text.split(START, 1)
    block, tail = rest.split(END, 1)
    lines = block.split("\n")

    def table_end(i):
        fence = [j for j in range(i + 1, len(lines)) if lines[j].startswith("```")]
        if len(fence) < 2:
            raise ValueError(f"README.md: the table at {lines[i][:60]!r} has no closed code block")
        return fence[1]

    starts = [i for i, line in enumerate(lines) if line.startswith(f"**{title}**")]
    if len(starts) > 1:
        raise ValueError(f"README.md has {len(starts)} speed tables titled {title!r}, needs one")
    if starts:
        i = starts[0]
        lines[i:table_end(i) + 1] = section.split("\n")
    else:
        same = [i for i, line in enumerate(lines)
                if line.startswith("**") and f"(`python scripts/{name} " in line]
        if not same:
            raise ValueError(f"README.md has no speed table of scripts/{name}")
        end = table_end(same[-1])
        lines[end + 1:end + 1] = [""] + section.split("\n")
    return f"{head}{START}{chr(10).join(lines)}{END}{tail}"


def accuracy_table(study_file: Path, out: Path) -> str:
    """The accuracy table from a study (run here, resuming into ``out``)."""
    from bwim.studies import cost323
    from bwim.studies.study import load_study, read_rows, run_study
    from bwim.studies.report import classes_by_method, criterion_errors

    study = load_study(study_file)
    run = run_study(study, out, progress=True, report=True)
    rows = read_rows(out / "results.csv")
    classes = classes_by_method(study, rows)
    lines = [f"Study `{study_file.relative_to(ROOT) if study_file.is_relative_to(ROOT) else study_file}`: "
             f"{len(study.scenarios)} scenarios ({', '.join(study.varied)}); errors by Eq. 3.88, "
             f"COST 323 classes for {study.test_conditions} / environment {study.environment} "
             f"(bwim.studies.cost323). {run.computed} rows computed now, {run.reused} reused.", "",
             "| method | gross: mean [%] | gross: std [%] | axles: mean [%] | axles: std [%] | "
             "COST 323 gross | COST 323 single axle | rows ok |",
             "|---|---|---|---|---|---|---|---|"]
    for m in study.methods:
        mine = [r for r in rows if r["method"] == m.label]
        if not mine:
            lines.append(f"| {m.label} | not run: no rows |||||||")
            continue
        e = criterion_errors(mine)
        axles = [*e["single"], *e["axle_of_group"]]
        import numpy as np

        def ms(v):
            return (f"{np.mean(v):+.2f}", f"{np.std(v, ddof=1):.2f}") if len(v) > 1 else ("", "")

        g, a = ms(e["gross"]), ms(axles)
        c = classes.get(m.label, {})
        ok = sum(r["status"] == "ok" for r in mine)
        lines.append(f"| {m.label} | {g[0]} | {g[1]} | {a[0]} | {a[1]} | "
                     f"{c['gross'].cls if 'gross' in c else ''} | {c['single'].cls if 'single' in c else ''} "
                     f"| {ok}/{len(mine)} |")
    lines += ["", f"Class tolerances (COST 323): gross {cost323.TOLERANCES['gross'][:6]}, single axle "
                  f"{cost323.TOLERANCES['single'][:6]} % for A(5)..D(25)."]
    return "\n".join(lines)


def script_output(name: str, args: list[str]) -> str:
    path = ROOT / "scripts" / name
    if not path.exists():
        return f"(scripts/{name} is not in this checkout)"
    proc = subprocess.run([sys.executable, str(path), *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=3600)
    if proc.returncode != 0:
        return f"(scripts/{name} failed with exit code {proc.returncode}: {proc.stderr.strip()[-500:]})"
    return proc.stdout.rstrip()


def cpu_model() -> str:
    """The processor's name (Linux: /proc/cpuinfo's ``model name``), or "" when unknown."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and ":" in line:
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def accuracy_section(study_file: Path, out: Path, quick: bool, command: str = "") -> str:
    """The accuracy part of the block: its heading, the stamp and the table."""
    cpu = cpu_model()
    stamp = (f"Measured {datetime.date.today().isoformat()} on {os.cpu_count()} CPU(s)"
             f"{f' ({cpu})' if cpu else ''}, Python "
             f"{platform.python_version()}, by `python scripts/readme_tables.py{command}"
             f"{' --quick' if quick else ''}`; regenerate with it, do not edit by hand.")
    return "\n".join(["### Measured accuracy", "", stamp, "", accuracy_table(study_file, out), ""])


def replace_accuracy_section(text: str, section: str) -> str:
    """``text`` with the part from ``### Measured accuracy`` to ``### Measured speed`` (inside the
    markers) replaced by ``section``; nothing else changes."""
    head, rest = text.split(START, 1)
    block, tail = rest.split(END, 1)
    a, b = "### Measured accuracy", "### Measured speed"
    if block.count(a) != 1 or block.count(b) != 1 or block.index(a) > block.index(b):
        raise ValueError(f"README.md needs one {a!r} followed by one {b!r} between the markers")
    i, j = block.index(a), block.index(b)
    return f"{head}{START}{block[:i]}{section}\n{block[j:]}{END}{tail}"


def build_block(study_file: Path, out: Path, quick: bool) -> str:
    parts = [accuracy_section(study_file, out, quick), "### Measured speed", ""]
    for title, name, args, quick_args in SPEED_SCRIPTS:
        parts += [speed_section(title, name, quick_args if quick else args), ""]
    return "\n".join(parts)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--study", default=str(ROOT / "problems" / "study_grid.toml"))
    ap.add_argument("--out", default=str(ROOT / "out" / "readme"))
    ap.add_argument("--quick", action="store_true", help="fewer repeats (for a look, not the README)")
    ap.add_argument("--only", metavar="SCRIPT",
                    help="rerun the speed tables of one script (e.g. benchmark_forward.py) and replace them alone")
    ap.add_argument("--accuracy", action="store_true",
                    help="rerun the study of the accuracy table and replace that table alone")
    args = ap.parse_args(argv)
    if args.accuracy:
        section = accuracy_section(Path(args.study).resolve(), Path(args.out), args.quick, " --accuracy")
        README.write_text(replace_accuracy_section(README.read_text(), section))
        print(f"updated the accuracy table of {README}")
        return 0
    if args.only:
        found = [entry for entry in SPEED_SCRIPTS if entry[1] == args.only]
        if not found:
            ap.error(f"--only {args.only}: not one of {', '.join(e[1] for e in SPEED_SCRIPTS)}")
        for title, name, full, quick_args in found:
            section = speed_section(title, name, quick_args if args.quick else full)
            README.write_text(replace_speed_section(README.read_text(), title, name, section))
            print(f"updated the scripts/{name} table {title!r} of {README}")
        return 0
    block = build_block(Path(args.study).resolve(), Path(args.out), args.quick)
    README.write_text(replace_between_markers(README.read_text(), block))
    print(f"updated {README} between {START} and {END}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
