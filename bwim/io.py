"""Reading CSV files: measured moments, truth records and numbered columns.

Files are comma-separated with one header line of column names (a leading ``#`` is allowed) and
one row a sample, as ``bwim simulate`` writes them:

* measurements: ``t, M_1..M_k``: time [s] and the sagging moment at each sensor [N m];
* truth: ``t, x_1..x_n, P_1..P_n, M_1..M_k``: axle positions [m], axle forces on the bridge [N]
  (positive downward) and the noise-free moments [N m].

Every error is a ``ValueError`` that names the file, and the column and line where there is one
(the header is line 1).
Units and signs: :mod:`bwim.conventions`.
"""
from __future__ import annotations

import csv
from pathlib import Path
import re

import numpy as np

from bwim.record import Record
from bwim.record_checks import check_covers_crossing, check_record  # noqa: F401 (check_covers_crossing: its old home)
from bwim.validation import first_non_increasing


def read_csv_columns(path, what: str = "CSV file") -> dict[str, np.ndarray]:
    """Read a headed numeric CSV file into ``{column name: (n_rows,) float array}``.

    Raises ``FileNotFoundError`` for a missing file and ``ValueError`` (naming ``what``, the file,
    the line and the column) for an empty file, a duplicate or empty column name, a line of the
    wrong length (a blank line inside the data included), a value that is not a number, and a NaN
    or infinite value.
    """
    path = Path(path)
    label = f"{what} {path}"
    if not path.exists():
        raise FileNotFoundError(f"{label} does not exist")
    with path.open(newline="") as fh:
        rows = list(csv.reader(fh))
    while rows and not any(c.strip() for c in rows[-1]):
        rows.pop()                                  # trailing blank lines
    if not rows:
        raise ValueError(f"{label} is empty")
    header = [c.strip() for c in rows[0]]
    if header and header[0].startswith("#"):
        header[0] = header[0].lstrip("#").strip()
    if any(not h for h in header):
        raise ValueError(f"{label}: the header has an empty column name: {rows[0]!r}")
    dup = sorted({h for h in header if header.count(h) > 1})
    if dup:
        raise ValueError(f"{label}: duplicate column(s) {', '.join(dup)} in the header")
    try:
        [float(h) for h in header]
    except ValueError:
        pass
    else:
        raise ValueError(f"{label}: the first line must be a header of column names, got {rows[0]!r}")
    data = np.empty((len(rows) - 1, len(header)))
    for r, row in enumerate(rows[1:]):
        line = r + 2
        if len(row) != len(header):
            raise ValueError(f"{label}: line {line} has {len(row)} values, the header has {len(header)}")
        for c, cell in enumerate(row):
            try:
                data[r, c] = float(cell)
            except ValueError:
                raise ValueError(f"{label}: column {header[c]!r}, line {line}: {cell.strip()!r} is "
                                 f"not a number") from None
    bad = ~np.isfinite(data)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise ValueError(f"{label}: column {header[c]!r}, line {r + 2}: value {float(data[r, c])!r} is not "
                         f"finite ({int(bad[:, c].sum())} such value(s) in that column)")
    return {h: data[:, c].copy() for c, h in enumerate(header)}


def numbered_columns(cols: dict, prefix: str, path, what: str) -> list[str]:
    """Names ``prefix1..prefixk`` found in ``cols``, in order; they must run from 1 without a gap."""
    found = {}
    for name in cols:
        m = re.fullmatch(re.escape(prefix) + r"(\d+)", name)
        if m:
            found[int(m.group(1))] = name
    if not found:
        raise ValueError(f"{what} {path}: missing columns {prefix}1..{prefix}k (found: {', '.join(cols)})")
    missing = [f"{prefix}{i}" for i in range(1, max(found) + 1) if i not in found]
    if missing:
        raise ValueError(f"{what} {path}: missing column(s) {', '.join(missing)} (found: "
                         f"{', '.join(found[i] for i in sorted(found))})")
    return [found[i] for i in sorted(found)]


def increasing_column(cols: dict, name: str, path, what: str, unit: str = "", rows: str = "rows") -> np.ndarray:
    """Column ``name`` with at least 2 ``rows``, strictly increasing; errors give the file line."""
    x = cols[name]
    if x.size < 2:
        raise ValueError(f"{what} {path}: needs at least 2 {rows}, got {x.size}")
    i = first_non_increasing(x)
    if i is not None:
        raise ValueError(f"{what} {path}: column '{name}' must increase strictly, but line {i + 3} has "
                         f"{name} = {x[i + 1]!r}{unit} after {name} = {x[i]!r}{unit}")
    return x


def _time_column(cols: dict, path, what: str, layout: str) -> np.ndarray:
    if "t" not in cols:
        raise ValueError(f"{what} {path}: missing column 't' (expected {layout}; found: {', '.join(cols)})")
    return increasing_column(cols, "t", path, what, " s", rows="samples")


def _check_sensor_count(k: int, problem, path, what: str) -> None:
    n = len(problem.sensor_positions)
    if k != n:
        raise ValueError(f"{what} {path}: {k} moment column(s) (M_1..M_{k}) but the problem has {n} "
                         f"sensor(s) at {list(problem.sensor_positions)} m")


def read_measurements(path, problem=None) -> Record:
    """Read a measurements file ``t, M_1..M_k`` into a :class:`~bwim.record.Record`.

    Parameters
    ----------
    path : str or Path
        CSV file; time ``t`` [s] strictly increasing, moments ``M_j`` [N m] (sagging positive).
        Other columns are ignored.  Its sampling rate need not be the problem's.
    problem : bwim.problem.Problem, optional
        When given, the record is checked against it as :func:`bwim.identify` checks it
        (:func:`bwim.record_checks.check_record`: the problem's sensor count, moments within
        range, the whole crossing covered); the record then carries the problem's sensor positions
        (otherwise they are NaN: a file does not say where its gauges are).

    Raises
    ------
    FileNotFoundError, ValueError
        Naming the file and the column or line: missing ``t`` or ``M_j`` columns, non-numeric or
        NaN values, non-increasing time, a sensor count other than the problem's, or a record
        shorter than the crossing.
    """
    what = "measurements file"
    cols = read_csv_columns(path, what)
    t = _time_column(cols, path, what, "t, M_1..M_k")
    names = numbered_columns(cols, "M_", path, what)
    moments = np.column_stack([cols[n] for n in names])
    sensors = (np.full(len(names), np.nan) if problem is None
               else np.array(problem.sensor_positions, dtype=float))
    record = Record(t=t, measured_moments=moments, sensor_positions=sensors, info={"source": str(path)})
    if problem is not None:
        # the checks bwim.identify runs (bwim.record_checks), here naming the file
        check_record(problem, record, label=f"{what} {path}")
    return record


def read_truth(path, problem=None) -> Record:
    """Read a truth file ``t, x_1..x_n, P_1..P_n, M_1..M_k`` (as ``bwim simulate`` writes it).

    Returns a :class:`~bwim.record.Record` with ``axle_positions`` [m], ``axle_forces`` [N] and
    noise-free ``moments`` [N m] (also used as ``measured_moments``).  The file has no static axle
    loads, so ``static_axle_loads`` is None.  With ``problem`` the axle and sensor counts are
    checked against it.
    """
    what = "truth file"
    cols = read_csv_columns(path, what)
    t = _time_column(cols, path, what, "t, x_1..x_n, P_1..P_n, M_1..M_k")
    xs = numbered_columns(cols, "x_", path, what)
    ps = numbered_columns(cols, "P_", path, what)
    ms = numbered_columns(cols, "M_", path, what)
    if len(xs) != len(ps):
        raise ValueError(f"{what} {path}: {len(xs)} axle position column(s) x_i but {len(ps)} "
                         f"axle force column(s) P_i")
    if problem is not None:
        if len(xs) != problem.n_axles:
            raise ValueError(f"{what} {path}: {len(xs)} axle(s) (x_1..x_{len(xs)}) but the problem's "
                             f"vehicle has {problem.n_axles}")
        _check_sensor_count(len(ms), problem, path, what)
        sensors = np.array(problem.sensor_positions, dtype=float)
    else:
        sensors = np.full(len(ms), np.nan)
    moments = np.column_stack([cols[n] for n in ms])
    return Record(t=t, measured_moments=moments, sensor_positions=sensors, moments=moments,
                  axle_positions=np.column_stack([cols[n] for n in xs]),
                  axle_forces=np.column_stack([cols[n] for n in ps]),
                  info={"source": str(path)})


def write_csv(path, columns: dict) -> None:
    """Write equal-length 1-D arrays as a CSV with a header line, full double precision."""
    names = list(columns)
    data = np.column_stack([np.asarray(columns[n], dtype=float) for n in names])
    np.savetxt(path, data, delimiter=",", header=",".join(names), comments="", fmt="%.17g")
