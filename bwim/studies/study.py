"""``bwim study``: many scenarios, simulated and identified by several methods, in parallel.

A study file (TOML) names a base problem and says what varies::

    [study]
    name = "population"           # optional
    problem = "reference.toml"    # the base problem file, relative to the study file
    seed = 323                    # the population is a function of this seed only
    scenarios = 200               # random draws (per grid point when [grid] is given; default 1)

    [cost323]                     # optional: the test conditions of the classification
    test_conditions = "RII"       # r1, r2, RI, RII (bwim.studies.cost323.TEST_CONDITIONS)
    environment = "I"             # I, II, III

    [[methods]]                   # one table a method; every key but label and method is an
    method = "static"             # option of bwim.api.identify: a field of the method's settings
                                  # (bwim.estimators.settings: solver, regularization, modes, ...)
    solver = "ipopt"
    [[methods]]
    label = "dp-usc-gcv"          # optional; default: method, or method-solver
    method = "dp-usc"
    regularization = "gcv"

    [random]                      # problem-file keys drawn for each scenario
    vehicle.speed = { distribution = "uniform", low = 10.0, high = 30.0 }
    road.profile = { distribution = "choice", values = ["smooth", "ISO-A", "ISO-B"] }
    road.seed = { distribution = "integers", low = 0, high = 1000000 }
    measurement.noise_level = 0.05          # a plain value is set in every scenario

    [grid]                        # optional: problem-file keys and the values they take; the
    vehicle.speed = [10.0, 20.0]  # scenarios are the Cartesian product (first key outermost)

Distributions: ``uniform`` (low, high), ``loguniform`` (low, high > 0), ``normal`` (mean, std,
optional low/high to clip), ``integers`` (low, high exclusive), ``choice`` (values, optional
weights).  Scenario ``i`` draws its values, in the order of the file, from
``numpy.random.default_rng([seed, i])``: a scenario does not depend on how many there are, so
``--limit N`` gives the first N scenarios of the same population.

Scenarios are made on demand (:class:`Scenarios`): loading a study of 10^7 scenarios costs no
more than loading one of ten.  Loading checks the file, the base problem, scenario 0 as a problem
(:func:`bwim.problem.problem_from_dict`) and every method (:func:`check_methods`: its settings
resolved by :func:`bwim.estimators.settings.settings_for` for scenario 0's problem, and its solver
built on a tiny problem, so an unknown ``qpsol`` or solver option is caught); a run then checks
each scenario it will run (the first ``--limit``) before any work starts.  A bad file raises
``ValueError`` naming the key.

Execution: each scenario is simulated once (:func:`bwim.api.simulate`) and identified by each
method (:func:`bwim.api.identify`) in a worker process (``--workers``, default the CPU count;
``multiprocessing`` 'spawn' context, never threads: CASADI_NOTES.md; the workers die with the
parent and stop on Ctrl-C or SIGTERM, :mod:`bwim.studies.workers`), or on a Dask cluster
(``--scheduler tcp://host:port``; start its workers with ``--nthreads 1``; a lock makes the
scenarios of one worker process run one at a time in any case).  A worker process keeps the
forward model's CasADi graph and the estimators' solvers across scenarios of one structure.
One run at a time writes into an ``--out``: ``study.lock`` holds the owner's process id
(:mod:`bwim.studies.lock`; a stale lock, its owner gone, is taken over).

Output in ``--out DIR``: ``results.csv``, one row per (scenario, method) with the drawn values,
the weight errors (Eq. 3.88, per axle and gross), the group errors, the load errors (Eq. 3.86,
methods with loads) and timings, written and flushed as each scenario finishes; ``report.md``
with figures (PNG) and the COST 323 class per method (:mod:`bwim.studies.cost323`).  A rerun with the same
``--out`` computes only the rows missing from ``results.csv`` (a scenario id and a hash of the
scenario's problem in each row guard against mixing different studies).
"""
from __future__ import annotations

from collections.abc import Sequence
import copy
import csv
from dataclasses import dataclass, field
import hashlib
import json
import math
import os
from pathlib import Path
import re
import sys
import threading
import time

import numpy as np

from bwim.estimators.preflight import one_line
from bwim.studies.lock import LOCK_FILE, StudyLocked, locked  # noqa: F401 - LOCK_FILE, StudyLocked re-exported
from bwim.studies.workers import check as check_interrupt, interruptible, raising_at_once

RESULTS_FILE = "results.csv"
REPORT_FILE = "report.md"
DISTRIBUTIONS = ("uniform", "loguniform", "normal", "integers", "choice")
_STUDY_KEYS = {"name", "problem", "seed", "scenarios"}
_TIMING_COLUMNS = ("simulate_time_s", "identify_time_s", "solve_time_s")


# ====================================================================== the study file
@dataclass(frozen=True)
class MethodSpec:
    """One identification of every scenario: ``label`` (the row's ``method`` column), the
    :func:`bwim.api.identify` method and its keyword options."""

    label: str
    method: str
    options: dict = field(default_factory=dict)

    @property
    def options_json(self) -> str:
        return json.dumps(self.options, sort_keys=True)


@dataclass(frozen=True)
class Scenario:
    """One problem of the study: ``values`` are the drawn/grid values (dotted problem keys),
    ``data`` the whole problem table, ``digest`` a hash of it."""

    index: int
    id: str
    values: dict
    data: dict
    digest: str


class Scenarios(Sequence):
    """The scenarios of a study, made on demand: ``scenarios[i]`` is grid point ``i // draws`` (the
    first [grid] key outermost) with draw ``i % draws`` of [random] from
    ``numpy.random.default_rng([seed, i])``.  Indexing draws the values; :meth:`problem` validates."""

    def __init__(self, base: dict, problem_path: Path, seed: int, grid_leaves, random_leaves, draws: int):
        self.base, self.problem_path, self.seed, self.draws = base, problem_path, seed, draws
        self.grid_leaves = tuple((k, tuple(v)) for k, v in grid_leaves)
        self.random_leaves = tuple(random_leaves)
        self._n = math.prod(len(v) for _, v in self.grid_leaves) * draws
        if self._n > sys.maxsize:
            raise ValueError(f"study: {self._n:.3g} scenarios ([grid] points x study.scenarios) are more "
                             f"than can be counted")
        self.width = max(4, len(str(self._n - 1)))

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(self._n))]
        i = int(i)
        if i < 0:
            i += self._n
        if not 0 <= i < self._n:
            raise IndexError(f"scenario {i} of {self._n}")
        return self._draw(i)

    def id_of(self, i: int) -> str:
        return f"s{i:0{self.width}d}"

    def index_of(self, sid: str) -> int | None:
        """The index of scenario id ``sid``, None if it is not one of this study's."""
        m = re.fullmatch(r"s(\d+)", str(sid))
        if m is None or len(m.group(1)) != self.width or int(m.group(1)) >= self._n:
            return None
        return int(m.group(1))

    def _draw(self, index: int) -> Scenario:
        g = index // self.draws
        point = []
        for _, values in reversed(self.grid_leaves):      # mixed radix, the first key outermost
            g, j = divmod(g, len(values))
            point.append(values[j])
        point.reverse()
        rng = np.random.default_rng([self.seed, index])
        values = {k: copy.deepcopy(v) for (k, _), v in zip(self.grid_leaves, point)}
        values.update({k: _draw(spec, rng) for k, spec in self.random_leaves})
        data = copy.deepcopy(self.base)
        for k, v in values.items():
            _set(data, k, v)
        return Scenario(index, self.id_of(index), values, data, _digest(data))

    def problem(self, scenario: Scenario):
        """The validated problem of ``scenario``; a ValueError names the scenario and its values."""
        from bwim.problem import problem_from_dict

        try:
            problem = problem_from_dict(copy.deepcopy(scenario.data), source=self.problem_path.resolve())
        except ValueError as exc:
            shown = ", ".join(f"{k} = {v!r}" for k, v in scenario.values.items())
            raise ValueError(f"study: scenario {scenario.id} ({_short(shown)}): {exc}") from None
        if problem.crosses == "geometry":
            raise ValueError(f"study.problem {self.problem_path}: the base problem has no vehicle or "
                             f"forces to simulate (axle geometry only)")
        return problem


@dataclass(frozen=True)
class Study:
    """A validated study (see the module docstring)."""

    name: str
    source: Path
    problem_path: Path
    seed: int
    scenarios: Scenarios
    methods: tuple[MethodSpec, ...]
    varied: tuple[str, ...]
    test_conditions: str = "RII"
    environment: str = "I"


def _leaves(table: dict, prefix: str = ""):
    """(dotted key, leaf) pairs of a nested table; a leaf is a non-table or a table with
    ``distribution``."""
    for key, value in table.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict) and "distribution" not in value:
            if not value:
                raise ValueError(f"study: [{name}] is an empty table")
            yield from _leaves(value, name + ".")
        else:
            yield name, value


def _number(where: str, spec: dict, key: str, positive: bool = False) -> float:
    if key not in spec:
        raise ValueError(f"{where}: missing {key}")
    v = spec[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f"{where}.{key} must be a finite number, got {v!r}")
    if positive and v <= 0:
        raise ValueError(f"{where}.{key} must be positive, got {v!r}")
    return float(v)


def _check_distribution(where: str, spec: dict) -> None:
    kind = spec.get("distribution")
    if kind not in DISTRIBUTIONS:
        raise ValueError(f"{where}.distribution must be one of {', '.join(DISTRIBUTIONS)}, got {kind!r}")
    allowed = {"uniform": {"low", "high"}, "loguniform": {"low", "high"},
               "normal": {"mean", "std", "low", "high"}, "integers": {"low", "high"},
               "choice": {"values", "weights"}}[kind] | {"distribution"}
    extra = sorted(set(spec) - allowed)
    if extra:
        raise ValueError(f"{where}: unknown key(s) {', '.join(extra)} for a {kind} distribution")
    if kind in ("uniform", "loguniform", "integers"):
        lo = _number(where, spec, "low", positive=(kind == "loguniform"))
        hi = _number(where, spec, "high", positive=(kind == "loguniform"))
        if not lo < hi:
            raise ValueError(f"{where}: low must be below high, got low = {lo!r}, high = {hi!r}")
        if kind == "integers" and not (float(lo).is_integer() and float(hi).is_integer()):
            raise ValueError(f"{where}: integers needs whole low and high, got {lo!r}, {hi!r}")
    elif kind == "normal":
        _number(where, spec, "mean")
        _number(where, spec, "std", positive=True)
        lo = _number(where, spec, "low") if "low" in spec else -math.inf
        hi = _number(where, spec, "high") if "high" in spec else math.inf
        if not lo < hi:
            raise ValueError(f"{where}: low must be below high, got {lo!r}, {hi!r}")
    else:
        values = spec.get("values")
        if not isinstance(values, list) or not values:
            raise ValueError(f"{where}.values must be a non-empty list, got {values!r}")
        if "weights" in spec:
            w = spec["weights"]
            if (not isinstance(w, list) or len(w) != len(values)
                    or any(isinstance(x, bool) or not isinstance(x, (int, float)) or x < 0 for x in w)
                    or sum(w) <= 0):
                raise ValueError(f"{where}.weights must be {len(values)} non-negative numbers with a "
                                 f"positive sum, got {w!r}")


def _draw(spec, rng):
    """A value of a leaf (a distribution table or a fixed value)."""
    if not isinstance(spec, dict):
        return copy.deepcopy(spec)
    kind = spec["distribution"]
    if kind == "uniform":
        return float(rng.uniform(spec["low"], spec["high"]))
    if kind == "loguniform":
        return float(math.exp(rng.uniform(math.log(spec["low"]), math.log(spec["high"]))))
    if kind == "normal":
        v = float(rng.normal(spec["mean"], spec["std"]))
        return float(min(max(v, spec.get("low", -math.inf)), spec.get("high", math.inf)))
    if kind == "integers":
        return int(rng.integers(int(spec["low"]), int(spec["high"])))
    values = spec["values"]
    p = None
    if "weights" in spec:
        w = np.asarray(spec["weights"], dtype=float)
        p = w / w.sum()
    return copy.deepcopy(values[int(rng.choice(len(values), p=p))])


def _set(data: dict, dotted: str, value) -> None:
    keys = dotted.split(".")
    node = data
    for k in keys[:-1]:
        nxt = node.setdefault(k, {})
        if not isinstance(nxt, dict):
            raise ValueError(f"study: {dotted}: {k!r} is not a table of the problem file")
        node = nxt
    node[keys[-1]] = value


def _short(text: str, limit: int = 80) -> str:
    text = str(text)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _digest(data: dict) -> str:
    return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _method_specs(entries) -> tuple[MethodSpec, ...]:
    from bwim.api import METHODS
    from bwim.estimators.settings import settings_for

    if not isinstance(entries, list) or not entries:
        raise ValueError("study: give at least one [[methods]] table (method = \"static\", ...)")
    out, labels = [], set()
    for j, entry in enumerate(entries):
        where = f"methods[{j}]"
        if not isinstance(entry, dict):
            raise ValueError(f"{where} must be a table, got {entry!r}")
        e = dict(entry)
        method = e.pop("method", None)
        if method not in METHODS:
            raise ValueError(f"{where}.method must be one of {', '.join(METHODS)}, got {method!r}")
        label = e.pop("label", None)
        if label is None:
            label = method if "solver" not in e else f"{method}-{e['solver']}"
        if not isinstance(label, str) or not label or "," in label:
            raise ValueError(f"{where}.label must be a non-empty string without commas, got {label!r}")
        if label in labels:
            raise ValueError(f"{where}.label {label!r} is used twice; give each method a label")
        labels.add(label)
        try:
            settings_for(method, None, **e)      # the options apply to the method and are valid
        except ValueError as exc:
            raise type(exc)(f"{where}: {exc}") from None
        out.append(MethodSpec(label, method, e))
    return tuple(out)


def check_methods(methods, problem) -> None:
    """Check every method of a study for ``problem`` before any work: its settings resolved by
    :func:`bwim.estimators.settings.settings_for` (the problem's ``[identification]`` table with
    the method's options over it), then what needs no record
    (:func:`bwim.estimators.preflight.check_method`).  A ValueError
    names the method table, the option and the value."""
    from bwim.estimators.preflight import check_method
    from bwim.estimators.settings import settings_for

    for j, m in enumerate(methods):
        try:
            check_method(m.method, settings_for(m.method, problem, **m.options), problem)
        except (ValueError, RuntimeError, OSError) as exc:
            raise ValueError(f"methods[{j}] ({m.label}): {one_line(exc)}") from None


def study_from_dict(data: dict, source: Path) -> Study:
    """Validate a parsed study file; builds (and so validates) every scenario's problem."""
    from bwim.studies import cost323

    data = dict(data)
    s = data.pop("study", None)
    if not isinstance(s, dict):
        raise ValueError("study: missing section [study] (problem = \"...\", seed = ...)")
    s = dict(s)
    unknown = sorted(set(s) - _STUDY_KEYS)
    if unknown:
        raise ValueError(f"study: unknown key(s) in [study]: {', '.join(unknown)}")
    if "problem" not in s or not isinstance(s["problem"], str):
        raise ValueError(f"study.problem must be the path of the base problem file, got {s.get('problem')!r}")
    problem_path = Path(s["problem"])
    if not problem_path.is_absolute():
        problem_path = source.parent / problem_path
    if not problem_path.exists():
        raise ValueError(f"study.problem: file {str(problem_path)!r} does not exist")
    seed = s.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"study.seed must be a non-negative integer, got {seed!r}")
    n_draws = s.get("scenarios", 1)
    if isinstance(n_draws, bool) or not isinstance(n_draws, int) or n_draws < 1:
        raise ValueError(f"study.scenarios must be a positive integer, got {n_draws!r}")
    name = str(s.get("name", source.stem))

    c = dict(data.pop("cost323", {}) or {})
    test_conditions = c.pop("test_conditions", "RII")
    environment = c.pop("environment", "I")
    if c:
        raise ValueError(f"study: unknown key(s) in [cost323]: {', '.join(sorted(c))}")
    cost323.pi0(10, test_conditions, environment)      # validates both names

    methods = _method_specs(data.pop("methods", None))
    random_leaves = list(_leaves(data.pop("random", {}) or {}))
    for key, spec in random_leaves:
        if isinstance(spec, dict):
            _check_distribution(f"random.{key}", spec)
    grid_leaves = list(_leaves(data.pop("grid", {}) or {}))
    for key, values in grid_leaves:
        if not isinstance(values, list) or not values:
            raise ValueError(f"grid.{key} must be a non-empty list of values, got {values!r}")
    both = sorted({k for k, _ in random_leaves} & {k for k, _ in grid_leaves})
    if both:
        raise ValueError(f"study: {', '.join(both)} given in both [random] and [grid]")
    if data:
        raise ValueError(f"study: unknown section(s) {', '.join(sorted(data))}")

    from bwim.problem import read_toml

    base, _ = read_toml(problem_path, "study.problem")
    scenarios = Scenarios(base, problem_path, seed, grid_leaves, random_leaves, n_draws)
    first = scenarios.problem(scenarios[0])          # the rest when a run comes to them
    check_methods(methods, first)
    return Study(name=name, source=source, problem_path=problem_path, seed=seed,
                 scenarios=scenarios, methods=methods,
                 varied=tuple(k for k, _ in grid_leaves) + tuple(k for k, _ in random_leaves),
                 test_conditions=test_conditions, environment=environment)


def load_study(path) -> Study:
    """Read and validate a study file; errors name the file and the key."""
    from bwim.problem import read_toml

    data, path = read_toml(path, "study file")
    try:
        return study_from_dict(data, path.resolve())
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


# ====================================================================== rows
def columns(study: Study, n: int, g: int) -> list[str]:
    """The CSV header of a study's results for ``n`` axles and ``g`` axle groups at most."""
    cols = ["scenario", "method", "estimator", "solver", "status", "scenario_hash", "options", "code"]
    cols += list(study.varied)
    cols += ["speed_m_s", "road", "roughness_Gd0_1e-6m3", "noise_level", "n_axles", "axle_groups"]
    cols += [f"true_N_{i}" for i in range(1, n + 1)] + ["true_gross"]
    cols += [f"N_{i}" for i in range(1, n + 1)] + ["gross"]
    cols += [f"err_axle_{i}" for i in range(1, n + 1)] + ["err_gross"]
    cols += [f"err_group_{j}" for j in range(1, g + 1)]
    cols += [f"load_err_{i}" for i in range(1, n + 1)]
    cols += ["iterations", "lambda"] + list(_TIMING_COLUMNS)
    cols += ["warnings"]                      # the result flags' codes (bwim.trust), "|"-joined
    return cols


def _roughness(profile: str) -> float:
    from bwim.model.road import ISO8608_CLASSES

    p = str(profile)
    if p.lower() == "smooth":
        return 0.0
    if p.upper().startswith("ISO-"):
        return ISO8608_CLASSES[p.upper()[4:]] * 1e6
    return math.nan


def _fmt(value) -> str:
    if value is None:
        return ""
    if isinstance(value, (bool, np.bool_)):
        return str(bool(value))
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return "" if not math.isfinite(value) else repr(float(value))
    if isinstance(value, (list, tuple, dict)):
        return json.dumps(value)
    return str(value)


_LOCK = threading.Lock()
_CODE: list = []


def code_fingerprint() -> str:
    """A hash of this installation's bwim sources (cached): rows say which code computed them,
    so a study resumed across code changes (or a cluster of mixed installs) shows it."""
    if not _CODE:
        h = hashlib.sha256()
        root = Path(__file__).resolve().parents[1]     # the whole bwim package, not only studies/
        for f in sorted(root.rglob("*.py")):
            h.update(str(f.relative_to(root)).encode())
            h.update(f.read_bytes())
        _CODE.append(h.hexdigest()[:12])
    return _CODE[0]


def run_scenario(task: dict) -> list[dict]:
    """Simulate one scenario and identify it by each method (runs in a worker).

    ``task``: ``scenario`` (id), ``hash``, ``data`` (problem table), ``source`` (the base problem
    file, for relative paths), ``values``, ``methods`` [(label, method, options), ...].  Returns
    one row (column -> text) per method; a method that fails gives a row whose ``status`` says why.
    """
    with _LOCK:                      # one CasADi solve at a time per process, even under threads
        return _run_scenario(task)


def _run_scenario(task: dict) -> list[dict]:
    from bwim import api
    from bwim.axle_groups import axle_groups
    from bwim.scoring import estimate_load_errors, group_error_percent, true_axle_weights
    from bwim.scoring import weight_error_percent
    from bwim.problem import problem_from_dict

    problem = problem_from_dict(copy.deepcopy(task["data"]), source=Path(task["source"]))
    t0 = time.perf_counter()
    record = api.simulate(problem)
    sim_time = time.perf_counter() - t0
    true_w, _ = true_axle_weights(problem, record)
    groups = axle_groups(problem)
    multi = [g for g in groups if len(g) > 1]
    base = {"scenario": task["scenario"], "scenario_hash": task["hash"], "code": code_fingerprint(),
            "speed_m_s": problem.passages[0].speed, "road": problem.road.profile,
            "roughness_Gd0_1e-6m3": _roughness(problem.road.profile),
            "noise_level": problem.measurement.noise_level, "n_axles": problem.n_axles,
            "axle_groups": "|".join("-".join(str(i + 1) for i in g) for g in groups),
            "true_gross": true_w.sum(), "simulate_time_s": sim_time}
    base.update(task["values"])
    base.update({f"true_N_{i + 1}": w for i, w in enumerate(true_w)})
    rows = []
    for label, method, options in task["methods"]:
        row = dict(base, method=label, estimator=method, options=json.dumps(options, sort_keys=True))
        t1 = time.perf_counter()
        try:
            est = api.identify(problem, record, method=method, **options)
        except Exception as exc:  # noqa: BLE001 - a failed solve is a result of the study
            row.update(status=f"failed: {type(exc).__name__}: {exc}".replace("\n", " ")[:300],
                       identify_time_s=time.perf_counter() - t1, solver=options.get("solver", ""))
            rows.append(row)
            continue
        row["identify_time_s"] = time.perf_counter() - t1
        w = np.asarray(est.axle_weights, dtype=float)
        err = weight_error_percent(w, true_w)
        row.update(status="ok", solver=est.solver, solve_time_s=est.time_s,
                   warnings="|".join(w.code for w in est.warnings),
                   iterations=est.iterations, gross=w.sum(), err_gross=err[-1],
                   **{"lambda": (est.info or {}).get("lambda")})
        row.update({f"N_{i + 1}": v for i, v in enumerate(w)})
        row.update({f"err_axle_{i + 1}": v for i, v in enumerate(err[:-1])})
        if multi:
            ge = group_error_percent(w, true_w, multi)
            row.update({f"err_group_{j + 1}": v for j, v in enumerate(ge)})
        load_errors = estimate_load_errors(est, record)
        if load_errors is not None:
            row.update({f"load_err_{i + 1}": v for i, v in enumerate(load_errors)})
        rows.append(row)
    return [{k: _fmt(v) for k, v in r.items()} for r in rows]


# ====================================================================== the results file
def read_rows(path) -> list[dict]:
    """The complete rows of a results file (a line cut short by a killed run is left out)."""
    path = Path(path)
    if not path.exists():
        return []
    text = path.read_text()
    lines = text.splitlines(keepends=True)
    if lines and not lines[-1].endswith("\n"):
        lines = lines[:-1]                       # the last line was being written
    if not lines:
        return []
    reader = csv.reader(lines)
    header = next(reader)
    out = []
    for row in reader:
        if len(row) == len(header):
            out.append(dict(zip(header, row)))
    return out


def _header_counts(header) -> tuple[int, int]:
    """(axles, axle groups) a results header has columns for."""
    return (sum(bool(re.fullmatch(r"true_N_\d+", c)) for c in header),
            sum(bool(re.fullmatch(r"err_group_\d+", c)) for c in header))


def _prepare_results(path: Path, study: Study, n_axles: int, n_groups: int) -> tuple[dict, list[str]]:
    """Check an existing results file against the study, rewrite it without a cut line (with
    columns for ``n_axles`` axles and ``n_groups`` groups, or the file's if more), and return
    ({(scenario, method): row} of the rows already done, the header)."""
    if not path.exists():
        header = columns(study, n_axles, n_groups)
        with path.open("w", newline="") as fh:
            csv.writer(fh).writerow(header)
        return {}, header
    with path.open(newline="") as fh:
        first = next(csv.reader(fh), None) or []
    had = _header_counts(first)
    if first != columns(study, *had):
        raise ValueError(f"{path}: its columns are not this study's (another study, or a changed "
                         f"[random]/[grid]); use another --out or remove the file")
    header = columns(study, max(n_axles, had[0]), max(n_groups, had[1]))
    rows = read_rows(path)
    specs = {m.label: m for m in study.methods}
    digests = {}
    done = {}
    for r in rows:
        sid = r["scenario"]
        if sid not in digests:
            i = study.scenarios.index_of(sid)
            digests[sid] = None if i is None else study.scenarios[i].digest
        if digests[sid] is not None and r["scenario_hash"] != digests[sid]:
            raise ValueError(f"{path}: scenario {sid} was computed for another problem "
                             f"(hash {r['scenario_hash']}, the study now gives {digests[sid]}: a changed "
                             f"seed, distribution or base problem); use another --out")
        spec = specs.get(r["method"])
        if spec is not None and r["options"] != spec.options_json:
            raise ValueError(f"{path}: method {r['method']!r} was run with options {r['options']}, the "
                             f"study now gives {spec.options_json}; use another label or --out")
        done[(sid, r["method"])] = r
    tmp = path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=header)
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)
    return done, header


def check_scenarios(study: Study, n: int) -> tuple[int, int]:
    """Validate the first ``n`` scenarios (their problems, and every method's settings for each:
    a [random] or [grid] key may change the ``[identification]`` table) before a run's first
    solve; returns the most axles and axle groups among them (the results' columns)."""
    from bwim.axle_groups import axle_groups
    from bwim.estimators.settings import settings_for

    n_axles = n_groups = 0
    for i in range(n):
        check_interrupt()
        scen = study.scenarios[i]
        problem = study.scenarios.problem(scen)
        if i:                                     # scenario 0's were checked by load_study in full
            for j, m in enumerate(study.methods):
                try:
                    settings_for(m.method, problem, **m.options)
                except ValueError as exc:
                    raise ValueError(f"study: scenario {scen.id}: methods[{j}] ({m.label}): "
                                     f"{one_line(exc)}") from None
        n_axles = max(n_axles, problem.n_axles)
        n_groups = max(n_groups, sum(len(g) > 1 for g in axle_groups(problem)))
    return n_axles, n_groups


# ====================================================================== running
class _Progress:
    """A plain-text progress line on stderr."""

    def __init__(self, total: int, enabled: bool = True):
        self.total, self.done, self.rows = total, 0, 0
        self.t0 = time.perf_counter()
        self.last = -1.0
        self.enabled = enabled
        self.tty = sys.stderr.isatty()

    def update(self, rows: int):
        self.done += 1
        self.rows += rows
        now = time.perf_counter()
        if not self.enabled or (now - self.last < (0.5 if self.tty else 5.0) and self.done < self.total):
            return
        self.last = now
        el = now - self.t0
        eta = el / self.done * (self.total - self.done)
        width = 30
        bar = "#" * int(width * self.done / max(self.total, 1))
        line = (f"study [{bar:<{width}}] {self.done}/{self.total} scenarios, {self.rows} rows, "
                f"{el:.0f} s elapsed, ~{eta:.0f} s left")
        end = "\n" if (self.done == self.total or not self.tty) else ""
        print(("\r" if self.tty else "") + line, end=end, file=sys.stderr, flush=True)


@dataclass
class StudyRun:
    """What a run did: rows computed now, rows found done, wall time, workers."""

    out: Path
    computed: int
    reused: int
    wall_time_s: float
    workers: int | str
    classes: dict = field(default_factory=dict)
    report: Path | None = None


def _execute_local(tasks, workers: int, on_rows):
    if workers == 0:
        for task in tasks:
            check_interrupt()            # a signal is raised between scenarios, not inside CasADi
            on_rows(run_scenario(task))
        check_interrupt()
        return
    from bwim.studies.workers import run_in_processes

    run_in_processes(run_scenario, tasks, workers, on_rows, describe=lambda t: f"scenario {t['scenario']}")


def _connect(scheduler):
    """A ``distributed.Client`` for a scheduler address (or the client given)."""
    if hasattr(scheduler, "submit"):
        return scheduler
    try:
        from distributed import Client
    except ImportError:
        raise ValueError("--scheduler needs dask.distributed: pip install distributed "
                         "(or, from bwim's folder, pip install '.[study]')") from None
    try:
        return Client(scheduler, timeout="20s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise ValueError(f"--scheduler {scheduler!r}: cannot connect to the Dask scheduler: {exc}") from None


def _execute_dask(tasks, client, on_rows):
    from distributed import as_completed

    futures = client.map(run_scenario, tasks, pure=False,
                         key=[f"bwim-study-{t['scenario']}-{t['hash']}-{time.time_ns()}" for t in tasks])
    with raising_at_once():              # here the main thread only waits and writes rows
        for fut in as_completed(futures):
            on_rows(fut.result())


def run_study(study: Study, out, scheduler=None, workers: int | None = None, limit: int | None = None,
              progress: bool = True, report: bool = True) -> StudyRun:
    """Run the missing rows of ``study`` into ``out``/results.csv, then write the report.

    The scenarios to run (the first ``limit``) are checked (:func:`check_scenarios`) before
    anything is written; ``out`` is locked for the run (:func:`bwim.studies.lock.locked`: a second
    run into it raises :class:`~bwim.studies.lock.StudyLocked`).  SIGTERM, like Ctrl-C, raises
    KeyboardInterrupt here after the workers are stopped (with ``workers = 0``, after the current
    scenario: :func:`bwim.studies.workers.interruptible`); the rows written so far are kept.

    Parameters
    ----------
    study : Study
    out : path of the output folder.
    scheduler : a Dask scheduler address (or a ``distributed.Client``); None runs locally.
    workers : local worker processes (default: the CPU count); 0 runs in this process.
    limit : only the first ``limit`` scenarios.
    """
    if limit is not None and (isinstance(limit, bool) or int(limit) != limit or limit < 1):
        raise ValueError(f"--limit must be a positive integer, got {limit!r}")
    if workers is not None and (isinstance(workers, bool) or int(workers) != workers or workers < 0):
        raise ValueError(f"--workers must be a non-negative integer, got {workers!r}")
    if workers is None:
        workers = os.cpu_count() or 1
    n = len(study.scenarios) if limit is None else min(int(limit), len(study.scenarios))
    with interruptible():
        shape = check_scenarios(study, n)                                   # --limit first, then validate
        client = _connect(scheduler) if scheduler is not None else None    # before any file is written
        try:
            return _run(study, Path(out), client, workers, n, shape, progress, report)
        finally:
            if client is not None and client is not scheduler:
                client.close()


def _run(study, out, client, workers, n, shape, progress, report) -> StudyRun:
    out.mkdir(parents=True, exist_ok=True)
    with locked(out):
        return _run_locked(study, out, client, workers, n, shape, progress, report)


def _run_locked(study, out, client, workers, n, shape, progress, report) -> StudyRun:
    methods = study.methods
    path = out / RESULTS_FILE
    done, header = _prepare_results(path, study, *shape)
    ids = [study.scenarios.id_of(i) for i in range(n)]
    todo = [[m for m in methods if (sid, m.label) not in done] for sid in ids]
    reused = sum(len(methods) - len(t) for t in todo)
    source = str(study.problem_path.resolve())

    def tasks():                      # made as the workers ask for them: one scenario's data at a time
        for i, mine in enumerate(todo):
            if mine:
                s = study.scenarios[i]
                yield {"scenario": s.id, "hash": s.digest, "data": s.data, "values": s.values,
                       "source": source, "methods": [(m.label, m.method, m.options) for m in mine]}

    n_tasks = sum(bool(t) for t in todo)
    bar = _Progress(n_tasks, enabled=progress)
    counts = {"rows": 0}
    t0 = time.perf_counter()
    with path.open("a", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=header, extrasaction="ignore")

        def on_rows(rows):
            writer.writerows(rows)
            fh.flush()
            counts["rows"] += len(rows)
            bar.update(len(rows))

        if n_tasks:
            if client is not None:
                _execute_dask(list(tasks()), client, on_rows)
            else:
                _execute_local(tasks(), workers, on_rows)
    wall = time.perf_counter() - t0
    run = StudyRun(out=out, computed=counts["rows"], reused=reused, wall_time_s=wall,
                   workers=("dask" if client is not None else workers))
    if report:
        from bwim.studies.report import write_report

        wanted = set(ids)
        rows = [r for r in read_rows(path) if r["scenario"] in wanted]
        run.report, run.classes = write_report(study, rows, out, run)
    return run
