"""Every bundled problem through ``bwim simulate`` and every applicable ``bwim identify`` method
(the latent force model included), ``bwim calibrate`` on the bundled runs and ``bwim weigh`` on the
bundled traffic record: record the outputs, or compare them with a record.

A refactoring must leave the numbers alone.  Run once before it and once after::

    python scripts/outputs_unchanged.py record out/outputs_before
    python scripts/outputs_unchanged.py compare out/outputs_before out/outputs_after

``compare`` runs everything again into the second folder and checks every ``summary.json``,
``loads.csv``, ``fit.csv``, ``truth.csv``, ``measurements.csv`` and the calibrated line to 1e-10
**relative to each column's peak**: ``|a - b| <= 1e-10 max|column|``, the column a CSV column or
a JSON list of numbers (a JSON scalar is its own column).  Elementwise relative tolerances are
meaningless on the near-zero values of a time series (a moment crossing zero), so a change of
the arithmetic at round-off (another, equivalent order of the same operations) passes, and any
change of the model does not.  Entries that are wall times are skipped, and so are the few keys
of :data:`SCALE_FLOORS` are compared on the scale of what they are derived from (each with the
reason); keys added after the record are allowed.  It
prints one line per file (the worst deviation over the column peak if any) and exits 1 on any
difference.
"""
from __future__ import annotations

import csv
import json
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"
RTOL = 1e-10

# problem -> (simulate?, measurements file if not simulated, extra identify arguments)
MEASURED = {
    "measured_template.toml": ("data/measured_record.csv",
                               ["--influence-lines", str(PROBLEMS / "data/influence_lines.csv")]),
    "static_5axle.toml": ("data/five_axle_record.csv", []),
}
STATIC_ONLY = {"static_3axle.toml", "static_5axle.toml", "event_two_trucks.toml"}
SKIP = {"study_grid.toml", "study_population.toml", "weigh.toml"}   # weigh.toml: the bundled record's bwim weigh
SIMULATE_ONLY = {"traffic.toml"}    # a record of many vehicles: simulated, not identified
METHODS = ("static", "dp", "dp-usc", "mhe", "lfm")


def _runs():
    """(name, argv) of every run, in order."""
    for path in sorted(PROBLEMS.glob("*.toml")):
        if path.name in SKIP:
            continue
        if path.name in MEASURED:
            rel, extra = MEASURED[path.name]
            meas, truth = str(PROBLEMS / rel), None
        else:
            yield path.stem, ["simulate", str(path), "--out", "{out}/" + path.stem]
            meas, truth, extra = "{out}/" + path.stem + "/measurements.csv", "{out}/" + path.stem + "/truth.csv", []
        methods = ("static",) if path.name in STATIC_ONLY else METHODS
        if path.name in SIMULATE_ONLY:
            methods = ()
        for m in methods:
            argv = ["identify", str(path), "--measurements", meas, "--method", m,
                    "--out", "{out}/" + f"{path.stem}/{m}"] + extra
            if truth:
                argv += ["--truth", truth]
            if m != "static" and path.name == "measured_template.toml":
                argv = argv[:-2]  # influence lines are Method I's
            yield f"{path.stem}/{m}", argv
    cal = PROBLEMS / "calibration"
    yield "calibration", ["calibrate", str(cal / "partly_fixed.toml"), "--runs", str(cal / "runs.toml"),
                          "--out", "{out}/calibration"]
    traffic = PROBLEMS / "data" / "traffic"
    yield "weigh", ["weigh", str(PROBLEMS / "weigh.toml"), "--measurements", str(traffic / "measurements.csv"),
                    "--truth", str(traffic / "vehicles.csv"), "--out", "{out}/weigh"]


def run_all(out: Path) -> None:
    from bwim.cli import main

    for name, argv in _runs():
        argv = [a.replace("{out}", str(out)) for a in argv]
        rc = main(argv)
        print(f"{name}: exit {rc}", flush=True)
        if rc != 0:
            raise SystemExit(f"{name} failed: {' '.join(argv)}")


PATH_KEYS = ("problem", "source", "measurements", "influence_lines", "influence_lines_csv", "runs_file", "truth")


def _is_time_key(key: str) -> bool:
    """Wall times and what is made of them (a real-time factor), which no two runs share; ``events_s``
    is the time ``bwim weigh`` took to find a file's events."""
    return "time" in key or "wall" in key or key == "events_s"


PERCENT_OF_TRUTH = 100.0
SCALE_FLOORS: dict[str, float] = {
    # 100 (N_hat - N) / N (Eq. 3.88) and ||P_hat - P|| / ||P|| 100 (Eq. 3.86): differences of
    # nearly equal numbers; a round-off change d of the estimate (relative) moves them by 100 d,
    # so they are compared on the scale of the estimate itself, 100 (percent of the truth):
    # the same 1e-10 relative check as the estimated weights and loads get
    "weight_errors_percent": PERCENT_OF_TRUTH,
    "group_errors_percent": PERCENT_OF_TRUTH,
    "vehicle_gross_errors_percent": PERCENT_OF_TRUTH,
    "load_errors_percent": PERCENT_OF_TRUTH,
    # ||P_k - P_(k-1)|| / ||P_k|| at the last USC iteration: a ratio at round-off level once
    # converged (1e-16..1e-10), compared on its own scale, 1
    "usc_delta": 1.0,
}
"""JSON keys compared on a scale of at least this (instead of their own peak), and why."""


def _close(a, b, scale: float = 0.0) -> bool:
    """Equal to RTOL relative to ``max(|a|, |b|, scale)`` (``scale``: the column's peak)."""
    if isinstance(a, bool) or isinstance(b, bool) or a is None or b is None or isinstance(a, str):
        return a == b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        if math.isnan(a) and math.isnan(b):
            return True
        return abs(a - b) <= RTOL * max(abs(a), abs(b), scale, 1e-300) or a == b
    return False


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _diff_json(a, b, path="", floor=0.0) -> list[str]:
    out = []
    if isinstance(a, dict):
        if not isinstance(b, dict):
            return [f"{path}: was a dict"]
        for k, v in a.items():
            if _is_time_key(k):
                continue
            if k not in b:
                out.append(f"{path}/{k}: missing")
            else:
                out += _diff_json(v, b[k], f"{path}/{k}", SCALE_FLOORS.get(k, floor))
        return out
    if isinstance(a, list):
        if not isinstance(b, list) or len(a) != len(b):
            return [f"{path}: length {len(a)} -> {len(b) if isinstance(b, list) else type(b)}"]
        if a and all(_is_number(x) for x in a + b):          # a column: its peak is the scale
            peak = max([abs(x) for x in a + b if not math.isnan(x)] or [0.0])
            return [f"{path}[{i}]: {x!r} -> {y!r}" for i, (x, y) in enumerate(zip(a, b))
                    if not _close(x, y, max(peak, floor))]
        for i, (x, y) in enumerate(zip(a, b)):
            out += _diff_json(x, y, f"{path}[{i}]", floor)
        return out
    if isinstance(a, str) and path.rsplit("/", 1)[-1] in PATH_KEYS:
        return []  # where the run's files were
    return [] if _close(a, b, floor) else [f"{path}: {a!r} -> {b!r}"]


def _number(cell: str):
    """A CSV cell as a float (an empty cell, as a log leaves for a missing spacing, is NaN), or None
    for text (a warnings column)."""
    if cell == "":
        return math.nan
    try:
        return float(cell)
    except ValueError:
        return None


def _diff_csv(a: Path, b: Path) -> list[str]:
    ra = list(csv.reader(a.open()))
    rb = list(csv.reader(b.open()))
    if ra[0] != rb[0]:
        return [f"header {ra[0]} -> {rb[0]}"]
    if len(ra) != len(rb):
        return [f"rows {len(ra)} -> {len(rb)}"]
    texts, fa, fb = [], [], []
    for i, (row_a, row_b) in enumerate(zip(ra[1:], rb[1:])):
        na, nb = [_number(u) for u in row_a], [_number(v) for v in row_b]
        for c, (u, v) in enumerate(zip(row_a, row_b)):
            if (na[c] is None or nb[c] is None) and u != v:
                texts.append(f"row {i + 1} column {ra[0][c]!r}: {u!r} -> {v!r}")
        # equal text cells (a warnings column) take no part in the numbers' comparison
        fa.append([math.nan if x is None else x for x in na])
        fb.append([math.nan if x is None else x for x in nb])
    if texts:
        return texts
    worst = 0.0
    for c in range(len(ra[0])):
        col_a, col_b = [row[c] for row in fa], [row[c] for row in fb]
        peak = max([abs(u) for u in col_a + col_b if not math.isnan(u)] or [0.0])
        for u, v in zip(col_a, col_b):
            if u != v and not (math.isnan(u) and math.isnan(v)):
                worst = max(worst, abs(u - v) / max(peak, 1e-300))
    return [f"max difference {worst:.3g} of the column's peak"] if worst > RTOL else []


def compare(before: Path, after: Path) -> int:
    bad = 0
    files = sorted(p for p in before.rglob("*") if p.suffix in (".json", ".csv"))
    for p in files:
        q = after / p.relative_to(before)
        if not q.exists():
            msgs = ["missing"]
        elif p.suffix == ".json":
            msgs = _diff_json(json.loads(p.read_text()), json.loads(q.read_text()))
        else:
            msgs = _diff_csv(p, q)
        status = "equal" if not msgs else "DIFFERS: " + "; ".join(msgs[:5])
        bad += bool(msgs)
        print(f"{p.relative_to(before)}: {status}")
    print(f"{len(files)} files compared, {bad} differ ({RTOL:g} of each column's peak, wall "
          f"times skipped)")
    return 1 if bad else 0


if __name__ == "__main__":
    if len(sys.argv) < 3 or sys.argv[1] not in ("record", "compare"):
        raise SystemExit(__doc__)
    if sys.argv[1] == "record":
        run_all(Path(sys.argv[2]))
    else:
        run_all(Path(sys.argv[3]))
        sys.exit(compare(Path(sys.argv[2]), Path(sys.argv[3])))
