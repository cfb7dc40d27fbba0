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

:func:`interruptible` turns SIGTERM into KeyboardInterrupt once, and ignores further SIGINT/SIGTERM
while the run cleans up, so an interrupted run ends in one clean message.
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
    KeyboardInterrupt included, the workers are terminated before it propagates.
    """
    import multiprocessing as mp
    from multiprocessing.connection import wait

    ctx = mp.get_context("spawn")
    tasks = iter(tasks)
    first = [t for _, t in zip(range(n), tasks)]
    if not first:
        return
    procs, conns, busy = [], [], {}
    graceful = False
    try:
        with _sigint_ignored():
            for _ in first:
                parent_end, child_end = ctx.Pipe(duplex=True)
                scope = {"conn": child_end, "parent_pid": os.getpid(), "poll_s": PARENT_POLL_S,
                         "fn": f"{fn.__module__}:{fn.__qualname__}", "__name__": "bwim_study_worker"}
                p = ctx.Process(target=exec, args=(_BOOT, scope), daemon=True, name="bwim-study-worker")
                p.start()
                child_end.close()
                procs.append(p)
                conns.append(parent_end)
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
        graceful = True
    finally:
        _stop(procs, conns, graceful)


def _died(p, task, describe) -> None:
    code = p.exitcode
    if code is not None and code < 0 and -code in (signal.SIGINT, signal.SIGTERM):
        raise KeyboardInterrupt              # the process group was interrupted: a stop, not a crash
    raise WorkerDied(f"study: worker process {p.pid} ended (exit code {code}) while computing "
                     f"{describe(task)}")


@contextmanager
def interruptible():
    """SIGTERM raises KeyboardInterrupt, as SIGINT does, once; later SIGINT/SIGTERM are ignored
    until the block ends (the run is cleaning up).  A no-op outside the main thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    fired = []

    def handler(signum, frame):
        if fired:
            return
        fired.append(signum)
        raise KeyboardInterrupt

    for s in previous:
        signal.signal(s, handler)
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
