"""``bwim study`` as a process: its workers die with it, an interrupted run ends cleanly, and one
run at a time writes into an ``--out`` (bwim.studies.workers, bwim.studies.lock)."""
from __future__ import annotations

import os
from pathlib import Path
import signal
import subprocess
import sys
import time

import pytest

from bwim import cli
from bwim.studies import lock, study, workers

ROOT = Path(__file__).resolve().parent.parent
REFERENCE = ROOT / "problems" / "reference.toml"

pytestmark = pytest.mark.skipif(os.name != "posix", reason="signals and process trees of POSIX")

# many short scenarios (200 Hz, 10 elements, Method I): a run that lasts until it is stopped
STUDY = f"""
[study]
name = "procs"
problem = "{REFERENCE.as_posix()}"
seed = 7
scenarios = 400

[[methods]]
method = "static"

[random]
vehicle.speed = {{ distribution = "uniform", low = 15.0, high = 30.0 }}
bridge.elements = 10
measurement.sampling_rate = 200.0
measurement.noise_level = 0.02
"""


@pytest.fixture()
def study_file(tmp_path):
    path = tmp_path / "procs.toml"
    path.write_text(STUDY)
    return path


# ---------------------------------------------------------------------- processes, psutil or /proc
try:
    import psutil
except ImportError:
    psutil = None


def _proc_table() -> dict[int, tuple[int, str, str]]:
    """{pid: (ppid, state, command line)} from /proc."""
    out = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        out[int(d.name)] = (int(fields[1]), fields[0], cmd)
    return out


def descendants(pid: int) -> dict[int, str]:
    """{pid: command line} of the live processes below ``pid``."""
    if psutil is not None:
        out = {}
        try:
            kids = psutil.Process(pid).children(recursive=True)
        except psutil.Error:
            return out
        for c in kids:
            try:
                out[c.pid] = " ".join(c.cmdline())
            except psutil.Error:
                pass
        return out
    table = _proc_table()
    out, todo = {}, [pid]
    while todo:
        parent = todo.pop()
        for p, (pp, state, cmd) in table.items():
            if pp == parent and state != "Z":
                out[p] = cmd
                todo.append(p)
    return out


def alive(pid: int) -> bool:
    if psutil is not None:
        try:
            return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
        except psutil.Error:
            return False
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2:].split()[0] != "Z"


needs_proc = pytest.mark.skipif(psutil is None and not Path("/proc/self/stat").exists(),
                                reason="needs psutil or /proc to see the worker processes")


def start_study(study_file, out, tmp_path, *extra):
    err = open(tmp_path / "stderr.txt", "w")
    # files, not pipes, for its output: an orphaned worker holding a pipe would hang the test
    p = subprocess.Popen([sys.executable, "-m", "bwim", "study", str(study_file), "--out", str(out), *extra],
                         cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), stdout=subprocess.DEVNULL,
                         stderr=err, start_new_session=True)
    err.close()
    return p


def wait_for(condition, timeout=90.0, what="condition"):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        value = condition()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def the_workers(p):
    """The 2 worker processes and the resource tracker below ``p``, once they all exist."""
    def found():
        procs = {pid: cmd for pid, cmd in descendants(p.pid).items() if "multiprocessing" in cmd}
        n_workers = sum("spawn_main" in cmd for cmd in procs.values())
        if p.poll() is not None:
            raise AssertionError(f"bwim study ended early, exit {p.returncode}")
        return procs if n_workers >= 2 and any("resource_tracker" in c for c in procs.values()) else None
    return wait_for(found, what="2 workers and the resource tracker")


def rows_written(out):
    path = out / "results.csv"
    return path.exists() and len(path.read_text().splitlines()) >= 2


def stop(p, pids=()):
    """Leave nothing behind whatever a test found: the study and the processes it recorded."""
    if p.poll() is None:
        p.kill()
        p.wait()
    for pid in pids:
        if alive(pid):
            os.kill(pid, signal.SIGKILL)


# ---------------------------------------------------------------------- the tests
@needs_proc
def test_no_worker_outlives_a_killed_study(study_file, tmp_path):
    p = start_study(study_file, tmp_path / "out", tmp_path, "--workers", "2")
    procs = {}
    try:
        procs = the_workers(p)
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        t0 = time.monotonic()
        while time.monotonic() - t0 < 5.0 and any(alive(pid) for pid in procs):
            time.sleep(0.1)
        left = {pid: cmd[:120] for pid, cmd in procs.items() if alive(pid)}
        assert not left, f"alive 5 s after SIGKILL of bwim study: {left}"
    finally:
        stop(p, procs)


@needs_proc
@pytest.mark.parametrize("how, delay_s", [("SIGTERM", 0.0), ("SIGTERM", 1.0), ("SIGTERM", 3.0),
                                          ("SIGINT to the process group", 2.0)])
def test_an_interrupted_study_exits_130_without_a_traceback_and_stops_its_workers(study_file, tmp_path,
                                                                                  how, delay_s):
    # several times, at several moments: the executor of before raced in about one run of four
    out = tmp_path / "out"
    p = start_study(study_file, out, tmp_path, "--workers", "2")
    procs = {}
    try:
        procs = the_workers(p)
        time.sleep(delay_s)
        if how == "SIGTERM":
            os.kill(p.pid, signal.SIGTERM)
        else:
            os.killpg(p.pid, signal.SIGINT)           # Ctrl-C: every process of the group
        assert p.wait(timeout=30) == 130
        err = (tmp_path / "stderr.txt").read_text()
        assert "Traceback" not in err and "Error" not in err, err
        assert "interrupted; the rows written so far are kept" in err
        t0 = time.monotonic()          # the resource tracker ends when it sees its pipe close
        while time.monotonic() - t0 < 5.0 and any(alive(pid) for pid in procs):
            time.sleep(0.05)
        assert not {pid: cmd[:120] for pid, cmd in procs.items() if alive(pid)}
        assert not (out / lock.LOCK_FILE).exists()
        rows = study.read_rows(out / "results.csv")
        assert all(r["status"] == "ok" for r in rows)
    finally:
        stop(p, procs)


def test_a_second_study_into_the_same_out_is_refused_naming_the_lock_and_its_pid(study_file, tmp_path,
                                                                                  capsys):
    out = tmp_path / "out"
    p = start_study(study_file, out, tmp_path, "--workers", "0")
    try:
        lock_path = out / lock.LOCK_FILE
        wait_for(lambda: lock_path.exists() and lock_path.read_text().strip() == str(p.pid),
                 what="the first run's lock")
        inode = (out / "results.csv").stat().st_ino
        assert cli.main(["study", str(study_file), "--out", str(out), "--limit", "1", "--workers", "0"]) == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and err.startswith("bwim study: error: ")
        assert str(lock_path) in err and f"process {p.pid}" in err
        assert (out / "results.csv").stat().st_ino == inode       # the first run's file untouched
        wait_for(lambda: rows_written(out), what="a first row")
        os.kill(p.pid, signal.SIGTERM)               # in-process (--workers 0): between scenarios
        assert p.wait(timeout=60) == 130
        err = (tmp_path / "stderr.txt").read_text()
        assert "Traceback" not in err and "Error" not in err, err
        assert len(study.read_rows(out / "results.csv")) >= 1    # its rows are in the file, not lost
    finally:
        stop(p)


def test_a_stale_lock_is_taken_over_saying_so(study_file, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    (out / lock.LOCK_FILE).write_text(f"{gone.pid}\n")
    assert cli.main(["study", str(study_file), "--out", str(out), "--limit", "1", "--workers", "0"]) == 0
    err = capsys.readouterr().err
    assert f"taking over the stale lock {out / lock.LOCK_FILE} of process {gone.pid}" in err
    assert "no longer running" in err
    assert not (out / lock.LOCK_FILE).exists()
    assert len(study.read_rows(out / "results.csv")) == 1


def test_the_lock_refuses_a_second_holder_and_is_released(tmp_path):
    with lock.locked(tmp_path) as path:
        assert path.read_text().strip() == str(os.getpid())
        with pytest.raises(lock.StudyLocked, match=f"locked by process {os.getpid()}"):
            with lock.locked(tmp_path):
                pass
    assert not path.exists()
    with lock.locked(tmp_path):                   # free again
        pass


def _fail_on_three(x):
    if x == 3:
        raise ArithmeticError("three")
    return x * x


def test_a_task_error_in_a_worker_is_raised_in_the_parent_after_the_results_before_it():
    got = []
    with pytest.raises(ArithmeticError, match="three"):
        workers.run_in_processes(_fail_on_three, [1, 2, 3, 4], 1, got.append)
    assert got == [1, 4]


def test_a_signal_is_raised_at_once_while_waiting_on_workers_and_between_scenarios_otherwise():
    previous = signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt):
        with workers.interruptible(), workers.raising_at_once():
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(2.0)
            raise AssertionError("not raised at once")
    assert signal.getsignal(signal.SIGTERM) is previous
    reached = []
    with pytest.raises(KeyboardInterrupt):
        with workers.interruptible():
            os.kill(os.getpid(), signal.SIGTERM)    # "inside CasADi": deferred
            time.sleep(0.2)
            reached.append("after the signal")
            workers.check()                          # the next scenario boundary
            reached.append("after check")
    assert reached == ["after the signal"]
    assert signal.getsignal(signal.SIGTERM) is previous


def test_a_second_signal_ends_the_process_at_once_without_a_traceback():
    code = ("import os, signal, time\n"
            "from bwim.studies.workers import interruptible\n"
            "with interruptible():\n"
            "    os.kill(os.getpid(), signal.SIGTERM)\n"
            "    time.sleep(0.2)\n"
            "    os.kill(os.getpid(), signal.SIGTERM)\n"
            "    time.sleep(20)\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == -signal.SIGTERM and "Traceback" not in r.stderr
    assert "interrupt again to stop at once" in r.stderr
