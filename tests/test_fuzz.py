"""Fuzz test of the command line: hostile problem and measurement files never give a traceback,
a hang or an unflagged nonsense estimate.

Hypothesis draws

* problem files: ``problems/reference.toml`` at a small size (200 Hz, ``elements = 10``, 2 % noise,
  a fixed lambda) with one to three faults: a value made NaN, infinite, negative, zero, huge or
  tiny, of the wrong type (a string, a list, a table, a boolean), a very long string, a key or a
  whole table missing or misspelled, a list too short or too long;
* measurement files: the base problem's simulated record with one or two faults (NaN or
  non-numeric cells, a column missing or added, a row with the wrong number of values,
  non-monotonic or duplicated t, a record shifted, cut short or with its last line cut, moments
  sign-flipped, scaled by 1e-3, or all zero) and perhaps a fault of the bytes (an empty file, a
  UTF-8 BOM, CRLF line ends, binary or non-UTF-8 bytes),

and runs ``bwim.cli.main`` in-process: ``simulate`` on the problem, ``identify`` with Method I
(static) and DP+USC on its record (or the base record when the simulation was refused), each under
a time limit.  Each run must end in

* exit 0: ``simulate``'s measurements finite; ``identify``'s weights finite and, unless
  ``summary.json``'s ``warnings`` flag the result, positive and within 25 % of the true static
  axle loads (the record's own truth: a clean run of the base case is within 1.5 %);
* exit 2 with one line on stderr, ``bwim <command>: error: ...``, at most 1000 characters
  (values are truncated, never echoed whole);
* with ``--strict`` (when ``identify`` has it) its exit code for a flagged result;

never an exception out of ``main``, a run past the time limit, or a memory blow-up (each run has a
cap on its address space so that a size nobody refused ends in a MemoryError, a failure here,
rather than in swapping the machine).

Derandomized (the same examples every run), no example database, no shrinking (a failing example
is reported as drawn), a fixed number of examples: 120 problem files and 150 measurement files,
~40 s on two shared cores once every run passes (most faults are refused at once; a valid
problem costs ~1 s: simulate, then both methods).  ``--strict``'s exit code is taken as
:data:`STRICT_EXIT`.
"""
from __future__ import annotations

import contextlib
import copy
import csv
import faulthandler
import io
import json
import math
import os
from pathlib import Path
import re
import resource
import signal
import sys
import tempfile
import threading
import tomllib

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from bwim.cli import build_parser, main
from bwim.studies.workers import environment_restored

ROOT = Path(__file__).resolve().parents[1]

RUN_TIME_LIMIT_S = 30.0
"""Wall-clock limit of one in-process run.  The slowest run of the base case (DP+USC at a fixed
lambda) takes 0.6 s on two shared cores; a size that would take longer must be refused up front."""

SIZE_LIMITS = {"BWIM_MAX_SECONDS": "10", "BWIM_MAX_MEMORY_GB": "1.5"}
"""The limits bwim's up-front size check (bwim.sizes) is given during a run: a problem it estimates
at more is refused (exit 2), one it allows takes seconds (its estimates err high, ~2.5x), so
:data:`RUN_TIME_LIMIT_S` and :data:`ADDRESS_SPACE_HEADROOM` catch an underestimate or a hang, not a
large run the default limits (300 s, 4 GB) allow; a 200 kHz record takes 30-45 s to simulate."""

ADDRESS_SPACE_HEADROOM = 3 * 2**30
"""Address space one run may add [bytes] (the base case adds well under 100 MB)."""

WEIGHT_TOLERANCE = 0.25
"""An unflagged estimate further than this from the true static axle loads is nonsense (the base
record gives 0.2 to 1.5 % with either method)."""

STRICT_EXIT = 3
"""``bwim identify --strict``'s exit code for a flagged result."""

MAX_ERROR_LINE = 1000
"""Longest acceptable error line [characters]: a value shown in a message is truncated (~80
characters), but a message may list the keys that do apply (a misspelled [identification] key:
~550 characters with a temporary path)."""

METHODS = ("static", "dp-usc")


# ====================================================================== the base case
def base_problem() -> dict:
    """``problems/reference.toml`` at a fuzzing size, as a TOML document (a dict)."""
    with (ROOT / "problems" / "reference.toml").open("rb") as fh:
        doc = tomllib.load(fh)
    doc["bridge"]["elements"] = 10
    doc["measurement"]["sampling_rate"] = 200.0
    doc["measurement"]["noise_level"] = 0.02
    # a fixed lambda, and a short grid should a fault fall back to GCV: GCV over the default
    # 25-point grid costs ~10 s a run
    doc["identification"] = {"regularization": 0.05, "lambda_grid": [1e-4, 1e-3, 1e-2, 1e-1, 1.0], "modes": 10}
    return doc


def _toml_key(key: str) -> str:
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else json.dumps(key)


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in value.items()) + "}"
    raise TypeError(value)


def toml_dumps(doc: dict) -> str:
    """``doc`` as TOML: its plain keys first, then a table a section."""
    lines = [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in doc.items() if not isinstance(v, dict)]
    for name, table in doc.items():
        if isinstance(table, dict):
            lines += ["", f"[{_toml_key(name)}]"]
            lines += [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in table.items()]
    return "\n".join(lines) + "\n"


BASE = base_problem()
SECTIONS = tuple(BASE)
DELETABLE_SECTIONS = tuple(s for s in SECTIONS if s != "identification")
"""Without [identification] the default lambda grid applies: ~10 s a run, too slow to fuzz."""
KEYS = tuple((s, k) for s in SECTIONS for k in BASE[s])
NUMERIC_KEYS = tuple((s, k) for s, k in KEYS
                     if isinstance(BASE[s][k], (int, float)) and not isinstance(BASE[s][k], bool))
LIST_KEYS = tuple((s, k) for s, k in KEYS if isinstance(BASE[s][k], list))

class LongText(str):
    """A very long string, shown short (hypothesis prints the examples it reports)."""

    def __repr__(self):
        return f"LongText({self[:1]!r} * {len(self)})"


BAD_VALUES = st.one_of(
    st.sampled_from([math.nan, math.inf, -math.inf, -1.0, -1, 0, 0.0, 1e300, -1e300, 1e-300, 10**9,
                     2**63, "abc", "", "1.0", [1.0, 2.0], [], True, {"a": 1}, LongText("x" * 100_000)]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-10**6, max_value=10**6),
    st.text(alphabet=st.characters(min_codepoint=32, max_codepoint=0xFFFF,
                                   blacklist_categories=("Cs",)), max_size=30),
)


def _misspelled(key: str, how: int) -> str:
    if how == 0:
        return key + key[-1]
    if how == 1:
        return key[:-1]
    if how == 2 and len(key) > 2:
        return key[0] + key[2] + key[1] + key[3:]
    return key.replace("_", "-") if "_" in key else key.upper()


MUTATION = st.one_of(
    st.tuples(st.just("set"), st.sampled_from(KEYS), BAD_VALUES),
    st.tuples(st.just("negate"), st.sampled_from(NUMERIC_KEYS), st.none()),
    st.tuples(st.just("scale"), st.sampled_from(NUMERIC_KEYS), st.sampled_from([1e-6, 1e-3, 1e3, 1e6])),
    st.tuples(st.just("set item"), st.sampled_from(LIST_KEYS), st.tuples(st.integers(0, 2), BAD_VALUES)),
    st.tuples(st.just("resize list"), st.sampled_from(LIST_KEYS), st.sampled_from([0, 1, 4])),
    st.tuples(st.just("delete"), st.sampled_from(KEYS), st.none()),
    st.tuples(st.just("delete table"), st.sampled_from(DELETABLE_SECTIONS), st.none()),
    st.tuples(st.just("misspell"), st.sampled_from(KEYS), st.integers(0, 3)),
    st.tuples(st.just("misspell table"), st.sampled_from(SECTIONS), st.integers(0, 3)),
    st.tuples(st.just("table made value"), st.sampled_from(SECTIONS), BAD_VALUES),
)


def mutate_problem(doc: dict, mutations) -> dict:
    """``doc`` with ``mutations`` applied (one that no longer applies is skipped)."""
    doc = copy.deepcopy(doc)
    for kind, where, arg in mutations:
        section, key = (where, None) if isinstance(where, str) else where
        table = doc.get(section)
        if kind in ("delete table", "misspell table", "table made value"):
            if section not in doc:
                continue
            if kind == "delete table":
                del doc[section]
            elif kind == "misspell table":
                doc[_misspelled(section, arg)] = doc.pop(section)
            else:
                doc[section] = arg
            continue
        if not isinstance(table, dict) or key not in table:
            continue
        value = table[key]
        if kind == "set":
            table[key] = arg
        elif kind == "negate" and isinstance(value, (int, float)):
            table[key] = -value if value else -1.0
        elif kind == "scale" and isinstance(value, (int, float)):
            table[key] = value * arg
        elif kind == "set item" and isinstance(value, list) and value:
            value[arg[0] % len(value)] = arg[1]
        elif kind == "resize list" and isinstance(value, list) and value:
            table[key] = (value * 4)[:arg]
        elif kind == "delete":
            del table[key]
        elif kind == "misspell":
            table[_misspelled(key, arg)] = table.pop(key)
    return doc


# ====================================================================== measurement files
CELL_FAULTS = ["nan", "", "inf", "-inf", "abc", "1e400", "0x10", "1,5"]

RECORD_MUTATION = st.one_of(
    st.tuples(st.just("bad cells"), st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 3),
                                                        st.sampled_from(CELL_FAULTS)), min_size=1, max_size=3)),
    st.tuples(st.just("drop column"), st.integers(0, 3)),
    st.tuples(st.just("add column"), st.sampled_from(["M_4", "x", "M_1"])),
    st.tuples(st.just("row length"), st.tuples(st.integers(0, 10**6), st.sampled_from([-1, 1]))),
    st.tuples(st.just("swap t"), st.integers(0, 10**6)),
    st.tuples(st.just("duplicate t"), st.integers(1, 10**6)),
    st.tuples(st.just("duplicate row"), st.integers(0, 10**6)),
    st.tuples(st.just("shift t"), st.sampled_from([-0.5, 0.5, 100.0])),
    st.tuples(st.just("shift signal"), st.sampled_from([-100, -20, 20, 100])),
    st.tuples(st.just("cut short"), st.floats(0.0, 0.95)),
    st.tuples(st.just("sign flip"), st.none()),
    st.tuples(st.just("scale"), st.sampled_from([1e-3, 1e-6, 1e3, 1e300])),
    st.tuples(st.just("zero"), st.none()),
)
BYTE_MUTATION = st.one_of(
    st.none(),
    st.tuples(st.just("empty"), st.none()),
    st.tuples(st.just("bom"), st.none()),
    st.tuples(st.just("crlf"), st.none()),
    st.tuples(st.just("cut last line"), st.integers(1, 30)),
    st.tuples(st.just("binary"), st.binary(min_size=1, max_size=64)),
    st.tuples(st.just("insert bytes"), st.tuples(st.integers(0, 10**6), st.binary(min_size=1, max_size=8))),
    st.tuples(st.just("latin-1"), st.none()),
)


def mutate_record(text: str, mutations, byte_mutation) -> bytes:
    """The measurements file ``text`` with ``mutations`` (on its rows) and ``byte_mutation``."""
    rows = list(csv.reader(io.StringIO(text)))
    header, body = rows[0], [list(r) for r in rows[1:]]
    n = len(body)
    for kind, arg in mutations:
        if kind == "bad cells" and body:
            for i, j, cell in arg:
                row = body[i % len(body)]
                row[j % len(row)] = cell
        elif kind == "drop column":
            j = arg % len(header)
            header = header[:j] + header[j + 1:]
            body = [r[:j] + r[j + 1:] for r in body]
        elif kind == "add column":
            header = header + [arg]
            body = [r + [r[-1] if r else "0"] for r in body]
        elif kind == "row length" and body:
            i, d = arg
            row = body[i % len(body)]
            body[i % len(body)] = row + ["1.0"] if d > 0 else row[:-1]
        elif kind in ("swap t", "duplicate t", "duplicate row") and len(body) > 2:
            i = arg % (len(body) - 1)
            if kind == "swap t":
                body[i][0], body[i + 1][0] = body[i + 1][0], body[i][0]
            elif kind == "duplicate t":
                body[i + 1][0] = body[i][0]
            else:
                body.insert(i, list(body[i]))
        elif kind in ("shift t", "shift signal", "cut short", "sign flip", "scale", "zero") and body:
            try:
                data = np.array(body, dtype=float)
            except ValueError:                    # an earlier fault made it non-numeric
                continue
            if data.ndim != 2 or data.shape[1] < 2:
                continue
            if kind == "shift t":
                data[:, 0] += arg
            elif kind == "shift signal":           # the crossing earlier or later in the same t
                m = np.zeros_like(data[:, 1:])
                if arg > 0:
                    m[arg:] = data[:-arg, 1:]
                else:
                    m[:arg] = data[-arg:, 1:]
                data[:, 1:] = m
            elif kind == "cut short":
                data = data[: int(arg * len(data))]
            elif kind == "sign flip":
                data[:, 1:] *= -1
            elif kind == "scale":
                with np.errstate(over="ignore"):     # 1e300 twice: inf, a fault like another
                    data[:, 1:] *= arg
            else:
                data[:, 1:] = 0.0
            body = [[repr(float(v)) for v in r] for r in data]
    out = io.StringIO()
    csv.writer(out, lineterminator="\n").writerows([header, *body])
    raw = out.getvalue().encode()
    if byte_mutation is None:
        return raw
    kind, arg = byte_mutation
    if kind == "empty":
        return b""
    if kind == "bom":
        return b"\xef\xbb\xbf" + raw
    if kind == "crlf":
        return raw.replace(b"\n", b"\r\n")
    if kind == "cut last line":
        return raw.rstrip(b"\n")[:-arg] if len(raw) > arg + n else raw
    if kind == "binary":
        return arg
    if kind == "insert bytes":
        i = arg[0] % (len(raw) + 1)
        return raw[:i] + arg[1] + raw[i:]
    return raw.replace(b"M_1", b"M\xe9_1", 1)      # latin-1: not UTF-8


# ====================================================================== one guarded run
class RunTimedOut(BaseException):
    """A run past :data:`RUN_TIME_LIMIT_S` (a BaseException: ``except Exception`` does not hide it)."""


def _address_space() -> int:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    return 0


@contextlib.contextmanager
def guarded():
    """A time limit (SIGALRM; a watchdog ends the process if C code never returns), an
    address-space cap and bwim's size limits (:data:`SIZE_LIMITS`) for the run inside."""
    main_thread = threading.current_thread() is threading.main_thread()
    if main_thread:
        def on_alarm(signum, frame):
            raise RunTimedOut(f"no result within {RUN_TIME_LIMIT_S:g} s")
        old_handler = signal.signal(signal.SIGALRM, on_alarm)
        signal.setitimer(signal.ITIMER_REAL, RUN_TIME_LIMIT_S)
    faulthandler.dump_traceback_later(4 * RUN_TIME_LIMIT_S, exit=True)
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    cap = _address_space() + ADDRESS_SPACE_HEADROOM
    capped = _address_space() > 0 and (soft == resource.RLIM_INFINITY or soft > cap)
    if capped:
        resource.setrlimit(resource.RLIMIT_AS, (cap, hard))
    try:
        with environment_restored(SIZE_LIMITS):
            os.environ.update(SIZE_LIMITS)
            yield
    finally:
        if capped:
            resource.setrlimit(resource.RLIMIT_AS, (soft, hard))
        faulthandler.cancel_dump_traceback_later()
        if main_thread:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, old_handler)


def run_cli(argv: list[str]):
    """``bwim.cli.main(argv)`` guarded: (exit code or None, stderr, the exception escaped or None)."""
    err = io.StringIO()
    try:
        with guarded(), contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            rc = main(argv)
    except SystemExit as exc:                    # argparse: the argv here is always valid
        return (exc.code if isinstance(exc.code, int) else 1), err.getvalue(), None
    except BaseException as exc:                 # noqa: BLE001 - any escape is the finding
        if isinstance(exc, KeyboardInterrupt):
            raise
        return None, err.getvalue(), exc
    return rc, err.getvalue(), None


_PROGRESS = re.compile(r"^\s*[\w ]+:\s+\d+ %\s*$")


def error_lines(stderr: str) -> list[str]:
    """stderr's lines without progress reports (``simulate:  42 %``)."""
    return [line for line in stderr.replace("\r", "\n").splitlines()
            if line.strip() and not _PROGRESS.match(line)]


def _finite_json(path: Path):
    def refuse(name):
        raise ValueError(f"{path.name} has {name}")
    return json.loads(path.read_text(), parse_constant=refuse)


def strict_supported() -> bool:
    """Whether ``bwim identify`` has ``--strict``."""
    with contextlib.redirect_stderr(io.StringIO()):
        try:
            build_parser().parse_args(["identify", "p", "--measurements", "m", "--out", "o", "--strict"])
        except SystemExit:
            return False
    return True


STRICT = strict_supported()


def verdict(command: str, argv: list[str], out: Path, true_weights=None) -> str | None:
    """Run ``argv`` and return what is wrong with the outcome, or None when it is acceptable."""
    rc, stderr, exc = run_cli(argv)
    if exc is not None:
        return f"{type(exc).__name__}: {str(exc)[:200]}"
    if rc == 2:
        lines = error_lines(stderr)
        if "Traceback" in stderr or len(lines) != 1:
            return f"exit 2 with {len(lines)} stderr lines: {[l[:120] for l in lines[:4]]}"
        if not lines[0].startswith(f"bwim {command}: error: "):
            return f"exit 2, but the line is not 'bwim {command}: error: ...': {lines[0][:120]!r}"
        if len(lines[0]) > MAX_ERROR_LINE:
            return f"exit 2, but the error line has {len(lines[0])} characters: {lines[0][:120]!r}..."
        return None
    if rc == STRICT_EXIT and STRICT and command == "identify":
        return None
    if rc != 0:
        return f"exit {rc}: {error_lines(stderr)[-3:]}"
    if command == "simulate":
        data = np.loadtxt(out / "measurements.csv", delimiter=",", skiprows=1, ndmin=2)
        if not np.all(np.isfinite(data)):
            return "exit 0, but measurements.csv has non-finite values"
        return None
    try:
        summary = _finite_json(out / "summary.json")
    except (OSError, ValueError) as e:
        return f"exit 0, but summary.json: {e}"
    weights = np.asarray(summary.get("axle_weights_N", []), dtype=float)
    gross = float(summary.get("gross_weight_N", math.nan))
    if weights.size == 0 or not np.all(np.isfinite(weights)) or not math.isfinite(gross):
        return f"exit 0 with weights {weights.tolist()}, gross {gross}"
    if summary.get("warnings"):
        return None                              # flagged: a warned result may be anything
    kn = [round(float(w) / 1e3, 2) for w in weights]
    if np.any(weights <= 0) or gross <= 0:
        return f"exit 0, unflagged, weights {kn} kN"
    if true_weights is not None:
        true_weights = np.asarray(true_weights, dtype=float)
        if weights.shape == true_weights.shape and np.any(
                np.abs(weights / true_weights - 1) > WEIGHT_TOLERANCE):
            return (f"exit 0, unflagged, weights {kn} kN against the true "
                    f"{[round(float(w) / 1e3, 2) for w in true_weights]} kN")
    return None


def identify_argv(problem: Path, measurements: Path, method: str, out: Path) -> list[str]:
    return ["identify", str(problem), "--measurements", str(measurements), "--method", method,
            "--out", str(out), *(["--strict"] if STRICT else [])]


# ====================================================================== the base record
@pytest.fixture(scope="module")
def base_case(tmp_path_factory):
    """The base problem file, its simulated record and its true static axle loads."""
    return make_base_case(tmp_path_factory.mktemp("fuzz_base"))


def make_base_case(folder: Path):
    """:func:`base_case` in ``folder``."""
    problem = folder / "problem.toml"
    problem.write_text(toml_dumps(BASE))
    assert main(["simulate", str(problem), "--out", str(folder / "sim")]) == 0
    truth = json.loads((folder / "sim" / "summary.json").read_text())["static_axle_loads_N"]
    for method in METHODS:                       # the base case itself is clean
        assert verdict("identify", identify_argv(problem, folder / "sim" / "measurements.csv", method,
                                                 folder / method), folder / method, truth) is None
    return problem, folder / "sim" / "measurements.csv", truth


FUZZ_SETTINGS = dict(deadline=None, derandomize=True, database=None, print_blob=False,
                     phases=(Phase.explicit, Phase.generate),   # no shrinking: seconds a run
                     suppress_health_check=(HealthCheck.too_slow, HealthCheck.data_too_large,
                                            HealthCheck.function_scoped_fixture))


def check_problem(base_case, mutations) -> list[str]:
    """The findings of simulate + identify (both methods) on the base problem with ``mutations``."""
    _, base_measurements, base_truth = base_case
    findings = []
    with tempfile.TemporaryDirectory(prefix="bwim-fuzz-") as tmp:
        tmp = Path(tmp)
        problem = tmp / "problem.toml"
        problem.write_text(toml_dumps(mutate_problem(BASE, mutations)), encoding="utf-8")
        sim = tmp / "sim"
        bad = verdict("simulate", ["simulate", str(problem), "--out", str(sim)], sim)
        if bad:
            findings.append(f"simulate: {bad}")
        own = sim / "measurements.csv"
        if not bad and (sim / "summary.json").exists() and own.exists():
            measurements = own
            truth = json.loads((sim / "summary.json").read_text()).get("static_axle_loads_N")
        else:
            measurements, truth = base_measurements, base_truth
        for method in METHODS:
            out = tmp / method
            bad = verdict("identify", identify_argv(problem, measurements, method, out), out, truth)
            if bad:
                findings.append(f"identify --method {method}: {bad}")
    return findings


def check_record(base_case, mutations, byte_mutation) -> list[str]:
    """The findings of identify (both methods) on the base problem with a faulty record."""
    problem, base_measurements, truth = base_case
    findings = []
    with tempfile.TemporaryDirectory(prefix="bwim-fuzz-") as tmp:
        tmp = Path(tmp)
        measurements = tmp / "measurements.csv"
        measurements.write_bytes(mutate_record(base_measurements.read_text(), mutations, byte_mutation))
        for method in METHODS:
            out = tmp / method
            bad = verdict("identify", identify_argv(problem, measurements, method, out), out, truth)
            if bad:
                findings.append(f"identify --method {method}: {bad}")
    return findings


# ====================================================================== the properties
@settings(max_examples=120, **FUZZ_SETTINGS)
@given(mutations=st.lists(MUTATION, min_size=1, max_size=3))
def test_a_faulty_problem_file_ends_in_a_result_a_clear_error_or_a_flag(base_case, mutations):
    findings = check_problem(base_case, mutations)
    assert not findings, f"problem mutations {mutations!r}: {findings}"


@settings(max_examples=150, **FUZZ_SETTINGS)
@given(mutations=st.lists(RECORD_MUTATION, min_size=1, max_size=2), byte_mutation=BYTE_MUTATION)
def test_a_faulty_measurements_file_ends_in_a_result_a_clear_error_or_a_flag(base_case, mutations,
                                                                             byte_mutation):
    findings = check_record(base_case, mutations, byte_mutation)
    assert not findings, f"measurement mutations {mutations!r}, bytes {byte_mutation!r}: {findings}"


@pytest.mark.parametrize("samples", [-20, 20])
def test_a_record_shifted_by_a_few_samples_gives_the_axle_weights_or_a_flag(base_case, tmp_path, samples):
    """0.1 s at 200 Hz, which moves ~85 kN between the axles: flagged (bwim.trust's
    ``entry_time_mismatch``), not weighed as a success."""
    problem, base_measurements, truth = base_case
    measurements = tmp_path / "measurements.csv"
    measurements.write_bytes(mutate_record(base_measurements.read_text(), [("shift signal", samples)], None))
    findings = [f"{method}: {bad}" for method in METHODS
                if (bad := verdict("identify", identify_argv(problem, measurements, method, tmp_path / method),
                                   tmp_path / method, truth))]
    assert not findings, findings


# ====================================================================== the harness itself
def test_the_harness_reports_an_escaped_exception_a_hang_a_long_or_second_line_and_nonsense(
        monkeypatch, tmp_path):
    import time

    module = sys.modules[__name__]
    monkeypatch.setattr(module, "RUN_TIME_LIMIT_S", 0.3)

    def fake(behaviour):
        def run(argv):
            return behaviour(argv)
        monkeypatch.setattr(module, "main", run)

    def raises(argv):
        raise RuntimeError("solver failed")

    def hangs(argv):
        while True:
            time.sleep(0.01)

    def two_lines(argv):
        print("bwim identify: error: one", file=sys.stderr)
        print("and another", file=sys.stderr)
        return 2

    def long_line(argv):
        print("bwim identify: error: " + "x" * 5000, file=sys.stderr)
        return 2

    def clean_error(argv):
        print("simulate:  42 %\rbwim identify: error: p.toml: bridge.span must be > 0, got -1",
              file=sys.stderr)
        return 2

    def writes(weights, warnings=None):
        def run(argv):
            summary = {"axle_weights_N": weights, "gross_weight_N": sum(weights)}
            if warnings is not None:
                summary["warnings"] = warnings
            (tmp_path / "summary.json").write_text(json.dumps(summary))
            return 0
        return run

    argv = ["identify", "p.toml"]
    for behaviour, expected in [(raises, "RuntimeError: solver failed"), (hangs, "RunTimedOut"),
                                (two_lines, "exit 2 with 2 stderr lines"),
                                (long_line, "5022 characters"),
                                (writes([0.0, 0.0]), "unflagged, weights [0.0, 0.0] kN"),
                                (writes([110e3, 1e6]), "against the true"),
                                (lambda argv: 1, "exit 1")]:
        fake(behaviour)
        assert expected in (verdict("identify", argv, tmp_path, [110e3, 93e3]) or "")
    for behaviour in (clean_error, writes([0.0, 0.0], [{"code": "weight_at_bound"}]),
                      writes([110e3, 94e3], [])):
        fake(behaviour)
        assert verdict("identify", argv, tmp_path, [110e3, 93e3]) is None
    fake(writes([23.5e3, 176.6e3]))                 # the gross right, the axles not
    assert "against the true" in verdict("identify", argv, tmp_path, [110e3, 93e3])


def test_the_mutations_do_what_they_say():
    assert tomllib.loads(toml_dumps(BASE)) == BASE
    doc = mutate_problem(BASE, [("set", ("bridge", "span"), math.nan), ("delete", ("road", "seed"), None),
                                ("misspell", ("sensors", "positions"), 0),
                                ("set", ("vehicle", "speed"), LongText("x" * 1000))])
    back = tomllib.loads(toml_dumps(doc))
    assert math.isnan(back["bridge"]["span"]) and "seed" not in back["road"]
    assert "positionss" in back["sensors"] and len(back["vehicle"]["speed"]) == 1000
    assert repr(LongText("x" * 1000)) == "LongText('x' * 1000)"
    text = "t,M_1\n0,1.0\n0.1,2.0\n0.2,3.0\n"
    assert mutate_record(text, [("sign flip", None)], ("bom", None)).startswith(b"\xef\xbb\xbft,M_1\n0.0,-1.0")
    assert mutate_record(text, [("drop column", 1)], ("crlf", None)) == b"t\r\n0\r\n0.1\r\n0.2\r\n"
    assert mutate_record(text, [("swap t", 0)], None).splitlines()[1:3] == [b"0.1,1.0", b"0,2.0"]
    assert mutate_record(text, [("cut short", 0.5)], ("empty", None)) == b""
