"""Local worker processes of a study: they die with the parent, and an interrupted run stops them.

:func:`run_in_processes` runs a function over tasks in ``n`` processes of the 'spawn' context
(never fork, never threads: CASADI_NOTES.md), one task at a time a worker, each worker on its own
pipe, and the parent single-threaded: no executor thread, no call queue, no futures to cancel.
(``concurrent.futures.ProcessPoolExecutor`` on Python 3.11 raced there: cancelling the futures
while terminating the workers made its manager thread set an exception on a cancelled future,
``InvalidStateError: CANCELLED``, or write to a pipe it had closed, ``OSError: Bad file
descriptor``, in about one interrupted run of four.)

A worker dies with its parent: on Linux the kernel sends it SIGKILL when the parent ends
(``prctl(PR_SET_PDEATHSIG)``); everywhere a daemon thread polls the parent's pid and exits when it
changes (the fallback, and a guard against a parent that died before the signal was armed).  Both
are armed by the worker's first lines, before anything of bwim is imported: ``import bwim``
(CasADi) takes seconds on a busy machine, and a parent killed then left its workers alive about
7 s (measured on 2 shared cores; 0.4 s once armed first).  A worker ignores SIGINT: Ctrl-C reaches the whole process group, and the parent stops the workers.
With the workers gone, multiprocessing's resource tracker sees its pipe close and exits too.

:func:`interruptible` turns SIGTERM, like SIGINT, into one KeyboardInterrupt, raised at once where
the main thread only waits on its workers (:func:`raising_at_once`) and otherwise at the next
:func:`check`, between scenarios: raised inside a CasADi call it came out as a ``SystemError``
with a traceback (``--workers 0``).  A second signal ends the process by its default action.
"""
from __future__ import annotations

from contextlib import contextmanager
import os
import pickle
import signal
import threading
import time
import traceback

PARENT_POLL_S = 0.5
"""How often a worker checks that its parent is alive (the fallback to PR_SET_PDEATHSIG)."""

STOP_TIMEOUT_S = 3.0
"""How long an interrupted run waits for a terminated worker before killing it."""


class WorkerDied(RuntimeError):
    """A worker process ended without returning its task's result."""


# ====================================================================== in the worker
_BOOT = """\
import os, signal, sys, threading, time
signal.signal(signal.SIGINT, signal.SIG_IGN)
if sys.platform.startswith("linux"):
    try:
        import ctypes
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)   # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
if os.getppid() != parent_pid:
    os._exit(1)
def watch():
    while True:
        time.sleep(poll_s)
        if os.getppid() != parent_pid:
            os._exit(1)
threading.Thread(target=watch, name="bwim-parent-watch", daemon=True).start()
from bwim.studies.workers import worker_loop
worker_loop(conn, fn)
"""
"""A worker's first code, run by ``exec`` (the Process target): it arms the death signal and the
parent watch before anything of bwim is imported, since ``import bwim`` (CasADi) takes seconds on
a loaded machine, seconds in which an orphan would otherwise wait.  ``fn`` comes as
"module:name" for the same reason (unpickling a function imports its module)."""


def worker_loop(conn, fn: str) -> None:
    """A worker's loop: receive a task, send ("ok", result) or ("error", exception, traceback);
    None or a closed pipe ends it."""
    import importlib

    module, name = fn.split(":")
    fn = getattr(importlib.import_module(module), name)
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return
        if task is None:
            return
        try:
            reply = ("ok", fn(task))
        except Exception as exc:  # noqa: BLE001 - re-raised in the parent
            reply = ("error", exc, traceback.format_exc())
        try:
            conn.send(reply)
        except (pickle.PicklingError, TypeError, AttributeError):
            conn.send(("error", RuntimeError(f"{type(reply[1]).__name__}: {reply[1]}"), reply[-1]))
        except OSError:
            return


# ====================================================================== in the parent
@contextmanager
def _sigint_ignored():
    """SIGINT ignored while workers are started: they inherit the disposition from the first
    instruction, before their own handler is installed."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _stop(procs, conns, graceful: bool) -> None:
    if graceful:
        for c in conns:
            try:
                c.send(None)
            except OSError:
                pass
    else:
        for p in procs:
            if p.is_alive():
                p.terminate()
    deadline = time.monotonic() + STOP_TIMEOUT_S
    for p in procs:
        p.join(max(0.0, deadline - time.monotonic()))
        if p.is_alive():
            p.kill()
            p.join(1.0)
    for c in conns:
        c.close()
    for p in procs:
        if not p.is_alive():
            p.close()


def run_in_processes(fn, tasks, n: int, on_result, describe=str) -> None:
    """``on_result(fn(task))`` for every task of the iterable ``tasks``, in ``n`` worker processes.

    ``fn`` must be importable (a module-level function).  Results come in the order they finish.
    An exception in ``fn`` is raised here (its traceback from the worker as the cause's text); a
    worker that dies is :class:`WorkerDied` naming ``describe(task)``, or KeyboardInterrupt if it
    was killed by SIGINT/SIGTERM (the run was interrupted from outside).  On any exception here,
    KeyboardInterrupt included, the workers are terminated before it propagates.  The workers
    run with one BLAS thread each (``OMP/OPENBLAS/MKL_NUM_THREADS`` = 1 where not set).
    """
    with _one_blas_thread_per_worker():
        _run_in_processes(fn, tasks, n, on_result, describe)


BLAS_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@contextmanager
def environment_restored(names):
    """Run the block, then give the environment variables ``names`` back the values (or the
    absence) they had before it, whatever the block set."""
    saved = {k: os.environ.get(k) for k in names}
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@contextmanager
def _one_blas_thread_per_worker():
    """One BLAS thread a worker unless the environment says otherwise (the workers fill the
    cores; spawned workers read these at start), the parent's environment restored after."""
    with environment_restored(BLAS_THREAD_VARIABLES):
        for k in BLAS_THREAD_VARIABLES:
            os.environ.setdefault(k, "1")
        yield


def _run_in_processes(fn, tasks, n: int, on_result, describe) -> None:
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    tasks = iter(tasks)
    first = [t for _, t in zip(range(n), tasks)]
    if not first:
        return
    procs, conns, busy = [], [], {}
    graceful = False
    try:
        with raising_at_once(), _sigint_ignored():
            for _ in first:
                parent_end, child_end = ctx.Pipe(duplex=True)
                scope = {"conn": child_end, "parent_pid": os.getpid(), "poll_s": PARENT_POLL_S,
                         "fn": f"{fn.__module__}:{fn.__qualname__}", "__name__": "bwim_study_worker"}
                p = ctx.Process(target=exec, args=(_BOOT, scope), daemon=True, name="bwim-study-worker")
                p.start()
                child_end.close()
                procs.append(p)
                conns.append(parent_end)
        with raising_at_once():
            _serve(procs, conns, first, tasks, busy, on_result, describe)
        graceful = True
    finally:
        _stop(procs, conns, graceful)


def _serve(procs, conns, first, tasks, busy, on_result, describe) -> None:
    """Hand the tasks to the workers as they finish, until every result is in."""
    from multiprocessing.connection import wait

    for conn, task in zip(conns, first):
        conn.send(task)
        busy[conn] = task
    by_sentinel = {p.sentinel: (p, c) for p, c in zip(procs, conns)}
    while busy:
        ready = wait(list(busy) + [p.sentinel for p, c in zip(procs, conns) if c in busy])
        for r in ready:
            if r in by_sentinel:
                p, c = by_sentinel[r]
                if c in busy and not c.poll():
                    _died(p, busy[c], describe)
                continue
            try:
                reply = r.recv()
            except (EOFError, OSError):
                p = procs[conns.index(r)]
                p.join(1.0)
                _died(p, busy[r], describe)
            if reply[0] == "error":
                raise reply[1] from RuntimeError(f"in the worker process:\n{reply[2]}")
            on_result(reply[1])
            nxt = next(tasks, None)
            if nxt is None:
                del busy[r]
            else:
                r.send(nxt)
                busy[r] = nxt


def _died(p, task, describe) -> None:
    code = p.exitcode
    if code is not None and code < 0 and -code in (signal.SIGINT, signal.SIGTERM):
        raise KeyboardInterrupt              # the process group was interrupted: a stop, not a crash
    raise WorkerDied(f"study: worker process {p.pid} ended (exit code {code}) while computing "
                     f"{describe(task)}")


class _Interrupts:
    """The state of an :func:`interruptible` block: the signal received, whether the run is
    stopping, and how deep in :func:`raising_at_once` regions the main thread is."""

    def __init__(self):
        self.pending = None
        self.stopping = False
        self.safe = 0


_ACTIVE: list[_Interrupts] = []


@contextmanager
def interruptible():
    """SIGINT and SIGTERM stop the run as KeyboardInterrupt, raised where that is safe.

    Inside :func:`raising_at_once` (the parent waiting on its workers' pipes, or writing rows) it
    is raised at once.  Elsewhere it is deferred to the next :func:`check` (between scenarios):
    raised inside a CasADi call, a KeyboardInterrupt surfaces as ``SystemError: <function
    DM.__array__> returned a result with an exception set``, with a traceback.  A second signal
    while the run stops ends the process at once by the signal's default action (no traceback; the
    rows written are kept, the lock is left stale for the next run to take over).  Re-entrant; a
    no-op outside the main thread.
    """
    if threading.current_thread() is not threading.main_thread() or _ACTIVE:
        yield
        return
    state = _Interrupts()
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

    def handler(signum, frame):
        if state.stopping or state.pending is not None:
            signal.signal(signum, signal.SIG_DFL)          # asked twice: stop now
            os.kill(os.getpid(), signum)
            return
        state.pending = signum
        if state.safe:
            state.stopping = True
            raise KeyboardInterrupt
        os.write(2, b"\nstudy: stopping after the current scenario (interrupt again to stop at once)\n")

    _ACTIVE.append(state)
    for s in previous:
        signal.signal(s, handler)
    try:
        yield
        check()                                  # a signal during the block's last stretch
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        _ACTIVE.clear()


def check() -> None:
    """Raise KeyboardInterrupt if a signal came in an :func:`interruptible` block."""
    if _ACTIVE and _ACTIVE[0].pending is not None and not _ACTIVE[0].stopping:
        _ACTIVE[0].stopping = True
        raise KeyboardInterrupt


@contextmanager
def raising_at_once():
    """A region where the main thread runs no CasADi (it waits on pipes, writes rows): a signal
    raises KeyboardInterrupt at once."""
    if not _ACTIVE or threading.current_thread() is not threading.main_thread():
        yield
        return
    state = _ACTIVE[0]
    check()
    state.safe += 1
    try:
        yield
    finally:
        state.safe -= 1
