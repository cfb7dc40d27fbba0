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

from contextlib import contextmanager
import csv
import os
from pathlib import Path
import re
import secrets

import numpy as np

from bwim.record import Record
from bwim.record_checks import check_covers_crossing, check_record  # noqa: F401 (check_covers_crossing: its old home)
from bwim.sizes import check_csv_file
from bwim.validation import check_input_file, first_non_increasing, shorten, shown


def read_csv_columns(path, what: str = "CSV file") -> dict[str, np.ndarray]:
    """Read a headed numeric CSV file into ``{column name: (n_rows,) float array}``.

    Raises ``FileNotFoundError`` for a missing file and ``ValueError`` (naming ``what``, the file,
    the line and the column) for an empty file, a duplicate or empty column name, a line of the
    wrong length (a blank line inside the data included), a value that is not a number, and a NaN
    or infinite value.
    """
    path = Path(path)
    label = f"{what} {shorten(str(path))}"
    check_input_file(path, label)
    check_csv_file(path, what)
    try:
        # utf-8-sig: a leading byte-order mark (spreadsheets write one) is not part of the header
        with path.open(newline="", encoding="utf-8-sig") as fh:
            rows = list(csv.reader(fh))
    except UnicodeDecodeError as exc:
        raise ValueError(f"{label} is not UTF-8 text (byte {exc.object[exc.start]:#04x} at offset "
                         f"{exc.start}): is it the right file?") from None
    except csv.Error as exc:          # e.g. a NUL byte: a binary file that happens to decode
        raise ValueError(f"{label}: not a CSV text file ({exc})") from None
    while rows and not any(c.strip() for c in rows[-1]):
        rows.pop()                                  # trailing blank lines
    if not rows:
        raise ValueError(f"{label} is empty")
    header = [c.strip() for c in rows[0]]
    if header and header[0].startswith("#"):
        header[0] = header[0].lstrip("#").strip()
    if any(not h for h in header):
        raise ValueError(f"{label}: the header has an empty column name: {shown(rows[0])}")
    dup = sorted({h for h in header if header.count(h) > 1})
    if dup:
        raise ValueError(f"{label}: duplicate column(s) {shorten(', '.join(dup))} in the header")
    try:
        [float(h) for h in header]
    except ValueError:
        pass
    else:
        raise ValueError(f"{label}: the first line must be a header of column names, got {shown(rows[0])}")
    data = np.empty((len(rows) - 1, len(header)))
    for r, row in enumerate(rows[1:]):
        line = r + 2
        if len(row) != len(header):
            raise ValueError(f"{label}: line {line} has {len(row)} values, the header has {len(header)}")
        for c, cell in enumerate(row):
            try:
                data[r, c] = float(cell)
            except ValueError:
                raise ValueError(f"{label}: column {shown(header[c])}, line {line}: {shown(cell.strip())} is "
                                 f"not a number") from None
    bad = ~np.isfinite(data)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise ValueError(f"{label}: column {shown(header[c])}, line {r + 2}: value {float(data[r, c])!r} is not "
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
        raise ValueError(f"{what} {shorten(str(path))}: missing columns {prefix}1..{prefix}k (found: "
                         f"{shorten(', '.join(cols))})")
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
        raise ValueError(f"{what} {shorten(str(path))}: missing column 't' (expected {layout}; found: "
                         f"{shorten(', '.join(cols))})")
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


@contextmanager
def replacing(path):
    """Write ``path`` atomically: yields a temporary path in the same folder (same suffix, so that
    a writer choosing the format by the suffix still can), then renames it over ``path``
    (``os.replace``).  A reader never sees a half-written file, and a failed write leaves the
    old file (or none) and no temporary behind."""
    path = Path(path)
    # a fresh name, created by the writer itself (so the file gets the usual permissions)
    tmp = path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_text(path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically (:func:`replacing`); returns the path."""
    with replacing(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def write_csv(path, columns: dict) -> None:
    """Write equal-length 1-D arrays as a CSV with a header line, full double precision,
    atomically (:func:`replacing`)."""
    names = list(columns)
    data = np.column_stack([np.asarray(columns[n], dtype=float) for n in names])
    with replacing(path) as tmp:
        np.savetxt(tmp, data, delimiter=",", header=",".join(names), comments="", fmt="%.17g")


def iter_measurements(path, chunk_rows: int = 50_000):
    """Read a measurements file ``t, M_1..M_k`` chunk by chunk without loading it whole.

    Yields ``(t, moments)``: ``t`` (n,) [s] and ``moments`` (n, k) [N m], at most ``chunk_rows``
    rows each, in file order; the header is read once.  Checks as :func:`read_measurements`
    does, chunk by chunk (columns ``t`` and ``M_1..M_k``, a number in every cell, finite values,
    ``t`` strictly increasing across chunks too); a ValueError naming the file and the line.
    """
    import itertools

    what = "measurements file"
    path = Path(path)
    label = f"{what} {shorten(str(path))}"
    check_input_file(path, label)
    if int(chunk_rows) != chunk_rows or chunk_rows < 1:
        raise ValueError(f"chunk_rows must be a positive integer, got {shown(chunk_rows)}")
    with path.open(newline="", encoding="utf-8-sig") as fh:
        first = fh.readline()
        header = [c.strip() for c in next(csv.reader([first]), [])]
        if header and header[0].startswith("#"):
            header[0] = header[0].lstrip("#").strip()
        if not header or not any(header):
            raise ValueError(f"{label} is empty")
        cols = {h: None for h in header}
        if "t" not in cols:
            raise ValueError(f"{label}: missing column 't' (expected t, M_1..M_k; found: "
                             f"{shorten(', '.join(header))})")
        names = numbered_columns(cols, "M_", path, what)
        use = [header.index("t")] + [header.index(n) for n in names]
        line, last_t = 2, None
        while True:
            lines = list(itertools.islice(fh, chunk_rows))
            while lines and not lines[-1].strip():
                lines.pop()                          # trailing blank lines
            if not lines:
                return
            try:
                data = np.loadtxt(lines, delimiter=",", ndmin=2, usecols=use)
            except ValueError as exc:
                raise ValueError(f"{label}: lines {line}..{line + len(lines) - 1}: "
                                 f"{shorten(str(exc))}") from None
            bad = ~np.isfinite(data)
            if bad.any():
                r, c = np.argwhere(bad)[0]
                raise ValueError(f"{label}: line {line + r}: column {(['t'] + names)[c]!r} is not finite")
            t = data[:, 0]
            steps = np.diff(t if last_t is None else np.concatenate([[last_t], t]))
            if np.any(steps <= 0):
                i = int(np.flatnonzero(steps <= 0)[0])
                at = line + i - (0 if last_t is None else 1)
                raise ValueError(f"{label}: column 't' must increase strictly, but line {at + 1} "
                                 f"does not")
            yield t, data[:, 1:]
            last_t = float(t[-1])
            line += len(lines)
