"""Influence lines of the sagging bending moment at the sensors (chapter section 3.4.1).

An influence line ``IL_j(x)`` is the static sagging moment at sensor ``j`` [N m] per unit
downward force at ``x`` [N], so its unit is the metre.  Method I predicts the moments of a
crossing by superposing the axles (Eq. 3.57)::

    Z_hat_j(t) = sum_i N_i IL_j(x_i(t)).

Three sources give the same :class:`InfluenceLines` type:

* :func:`closed_form`: the triangle of a simply supported span (Eq. 3.56);
* :func:`from_beam`: the FE beam of :mod:`bwim.model.bridge`, ``IL(x) = Q K_b^-1 H(x) + D(x)``
  (Eqs. 3.37, 3.54), exact for the Euler-Bernoulli beam at any support condition the beam has;
* :func:`from_csv`: a calibrated line supplied as a CSV file with the header ``x, IL_1..IL_k``.

Each is a table (``positions``, ``values``) evaluated by linear interpolation, and zero off the
table, i.e. off the bridge.  For a simply supported span the moment influence line is piecewise
linear with its only kink at the sensor, so the closed-form and FE tables, which contain the
sensor positions, are evaluated exactly.  Units and signs: :mod:`bwim.conventions`.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bwim.cache import StructureCache
from bwim.validation import check_finite_array, check_positive, first_non_increasing


@dataclass(frozen=True)
class InfluenceLines:
    """Tabulated moment influence lines of ``k`` sensors.

    Parameters
    ----------
    positions : (n_x,) array
        Load positions [m] from the left support, strictly increasing.
    values : (n_x, k) array
        ``IL_j`` at each position [m] (sagging moment [N m] per downward unit force [N]).
    source : str
        Where the table came from ("closed form (Eq. 3.56)", "FE beam", a file path).

    Calling the object with positions ``x`` (any shape) returns ``IL(x)`` of shape
    ``x.shape + (k,)`` by linear interpolation, zero outside ``[positions[0], positions[-1]]``.
    """

    positions: np.ndarray
    values: np.ndarray
    source: str = "table"

    def __post_init__(self):
        x = check_finite_array("influence_lines.positions", self.positions).copy()
        v = check_finite_array("influence_lines.values", self.values).copy()
        if x.ndim != 1 or x.size < 2:
            raise ValueError(f"influence_lines.positions must be a 1-D array of at least 2 "
                             f"positions, got shape {x.shape}")
        i = first_non_increasing(x)
        if i is not None:
            raise ValueError(f"influence_lines.positions must increase strictly, got "
                             f"{x[i]} then {x[i + 1]} m ({self.source})")
        if v.ndim == 1:
            v = v[:, None]
        if v.ndim != 2 or v.shape[0] != x.size or v.shape[1] == 0:
            raise ValueError(f"influence_lines.values must have shape ({x.size}, k), got {v.shape}")
        x.setflags(write=False)
        v.setflags(write=False)
        object.__setattr__(self, "positions", x)
        object.__setattr__(self, "values", v)

    @property
    def n_sensors(self) -> int:
        """k, the number of sensors (columns)."""
        return int(self.values.shape[1])

    @property
    def extent(self) -> tuple[float, float]:
        """(first, last) tabulated position [m]."""
        return float(self.positions[0]), float(self.positions[-1])

    def __call__(self, x) -> np.ndarray:
        """IL(x) [m], shape ``x.shape + (k,)``; zero off the table (Eq. 3.56 off the span)."""
        xs = np.asarray(x, dtype=float)
        flat = xs.ravel()
        out = np.empty((flat.size, self.n_sensors))
        for j in range(self.n_sensors):  # k columns, each vectorised over x
            out[:, j] = np.interp(flat, self.positions, self.values[:, j], left=0.0, right=0.0)
        return out.reshape(xs.shape + (self.n_sensors,))

    def check_covers(self, span: float, n_sensors: int) -> None:
        """Raise ValueError unless the table has ``n_sensors`` columns, covers ``[0, span]`` and
        no more (a line is zero off the bridge: positions beyond it are in another unit, e.g. mm),
        and no line is zero everywhere (it would explain no moment)."""
        if self.n_sensors != n_sensors:
            raise ValueError(f"influence lines ({self.source}) have {self.n_sensors} sensor "
                             f"column(s), the problem has {n_sensors} sensor(s)")
        lo, hi = self.extent
        tol = 1e-6 * span
        if lo > tol or hi < span - tol:
            raise ValueError(f"influence lines ({self.source}) cover x = {lo:g}..{hi:g} m, "
                             f"not the whole span 0..{span:g} m")
        if lo < -tol or hi > span + tol:
            unit = (" (x in mm? it must be in m)" if hi > 100 * span else "")
            raise ValueError(f"influence lines ({self.source}) have x = {lo:g}..{hi:g} m, beyond the "
                             f"span 0..{span:g} m{unit}: positions run from the left support to the "
                             f"right one")
        zero = np.flatnonzero(~np.any(self.values != 0, axis=0))
        if zero.size:
            raise ValueError(f"influence lines ({self.source}): IL_{zero[0] + 1} is zero at every "
                             f"position: a line must give the sensor's moment per unit load (a failed "
                             f"calibration, or a dead gauge?)")


def _table_positions(span: float, sensor_positions, extra=()) -> np.ndarray:
    pts = np.concatenate([[0.0, span], np.asarray(sensor_positions, dtype=float), np.asarray(extra, dtype=float)])
    return np.unique(pts)


def closed_form_values(x, span: float, sensor_positions) -> np.ndarray:
    """Eq. 3.56 evaluated directly: IL_j(x) = x (L - x_j)/L for x <= x_j, x_j (L - x)/L beyond.

    Zero off the span.  ``x`` (n_x,) [m]; returns (n_x, k) [m].
    """
    x = np.asarray(x, dtype=float)[:, None]
    xj = np.asarray(sensor_positions, dtype=float)[None, :]
    il = np.where(x <= xj, x - x * xj / span, xj - x * xj / span)
    return np.where((x >= 0) & (x <= span), il, 0.0)


def closed_form(span: float, sensor_positions) -> InfluenceLines:
    """Influence lines of a simply supported span of length ``span`` [m] (Eq. 3.56).

    The table holds the supports and the sensors, where the triangle has its corners, so the
    interpolation is exact.
    """
    span = check_positive("bridge.span", span)
    pos = check_finite_array("sensors.positions", sensor_positions)
    if pos.ndim != 1 or pos.size == 0 or np.any((pos <= 0) | (pos >= span)):
        raise ValueError(f"sensors.positions must lie inside the span (0, {span}) m, got {pos.tolist()}")
    x = _table_positions(span, pos)
    return InfluenceLines(x, closed_form_values(x, span, pos), source="closed form (Eq. 3.56)")


def beam_values(beam, sensor_positions, x) -> np.ndarray:
    """Static sagging moment at the sensors per unit load at each ``x``: Q K_b^-1 H(x) + D(x).

    ``Q`` are the moment rows (Eq. 3.54), ``H(x)`` the equivalent nodal loads (Eq. 3.37) and
    ``D(x)`` the fixed-end moment of a load inside a sensor's element; Hermite elements give exact
    nodal displacements, so the sum is the exact Euler-Bernoulli moment.  One linear solve with
    ``k`` right-hand sides, then one matrix product over every position.  Returns (n_x, k) [m].
    """
    x = np.atleast_1d(np.asarray(x, dtype=float))
    q = beam.moment_rows(sensor_positions)                 # (k, n_dof)
    g = beam.static_displacements(q.T)                     # K^-1 Q^T, (n_dof, k); K symmetric
    return beam.load_vector(x) @ g + beam.section_correction(sensor_positions, x)


def from_beam(beam, sensor_positions, positions=None, points_per_element: int = 8) -> InfluenceLines:
    """Influence lines computed from an FE :class:`~bwim.model.bridge.Beam`.

    Parameters
    ----------
    beam : bwim.model.bridge.Beam
    sensor_positions : (k,) [m]
    positions : (n_x,) array, optional
        Where to tabulate [m].  Default: every node, every sensor and ``points_per_element - 1``
        equally spaced points inside each element (exact for a simply supported span, whose line
        is piecewise linear; fine enough for the cubic pieces of other supports).
    """
    if positions is None:
        n = int(points_per_element)
        if n < 1:
            raise ValueError(f"points_per_element must be a positive integer, got {points_per_element!r}")
        grid = np.linspace(0.0, beam.span, beam.elements * n + 1)
        positions = _table_positions(beam.span, sensor_positions, grid)
    positions = np.asarray(positions, dtype=float)
    return InfluenceLines(positions, beam_values(beam, sensor_positions, positions), source="FE beam")


def from_csv(path, n_sensors: int | None = None) -> InfluenceLines:
    """Read influence lines from a CSV file with the header ``x, IL_1..IL_k``.

    ``x`` [m] from the left support, strictly increasing; ``IL_j`` [m] (N m per N).  Errors name
    the file and the column.  With ``n_sensors`` the number of IL columns is checked too.
    """
    from bwim.io import increasing_column, numbered_columns, read_csv_columns

    path = Path(path)
    cols = read_csv_columns(path, what="influence-line file")
    if "x" not in cols:
        raise ValueError(f"influence-line file {path}: missing column 'x' (header must be x, IL_1..IL_k)")
    names = numbered_columns(cols, "IL_", path, "influence-line file")
    if n_sensors is not None and len(names) != n_sensors:
        raise ValueError(f"influence-line file {path}: {len(names)} IL column(s) "
                         f"({', '.join(names)}) but the problem has {n_sensors} sensor(s)")
    x = increasing_column(cols, "x", path, "influence-line file")
    return InfluenceLines(x, np.column_stack([cols[n] for n in names]), source=str(path))


def resolve(problem, influence_lines=None) -> InfluenceLines:
    """The influence lines Method I uses for ``problem``.

    ``influence_lines`` is an :class:`InfluenceLines`, ``None`` or ``"fe"`` (from the problem's FE
    beam), ``"closed-form"`` (Eq. 3.56), or a path to a CSV file (relative paths are taken from the
    current folder).  The result is checked to have one column a sensor and to cover the span.
    """
    k = len(problem.sensor_positions)
    if influence_lines is None or (isinstance(influence_lines, str) and influence_lines == "fe"):
        il = _beam_lines(problem.bridge, problem.sensor_positions)
    elif isinstance(influence_lines, str) and influence_lines == "closed-form":
        il = closed_form(problem.bridge.span, problem.sensor_positions)
    elif isinstance(influence_lines, InfluenceLines):
        il = influence_lines
    elif isinstance(influence_lines, (str, Path)):
        il = from_csv(influence_lines, n_sensors=k)
    else:
        raise ValueError(f"influence_lines must be None, 'fe', 'closed-form', a CSV path or "
                         f"InfluenceLines, got {influence_lines!r}")
    il.check_covers(problem.bridge.span, k)
    return il


LINES_CACHE = StructureCache("fe_influence_lines", maxsize=32)
"""FE influence lines by (bridge parameters, sensors): small tables, and a study of sensor
layouts over a few bridges asks for many."""


def _beam_lines(params, sensor_positions) -> InfluenceLines:
    """FE influence lines, cached on the (frozen) bridge parameters and the sensors."""
    from bwim.model.bridge import beam_for

    return LINES_CACHE.get_or_build((params, tuple(sensor_positions)),
                                    lambda: from_beam(beam_for(params), sensor_positions))
