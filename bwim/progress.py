"""Progress of long computations, reported to a callback the caller installs (silent otherwise).

A long solve (GCV over the lambda grid: one DP pass a lambda; the MHE's windows) calls
:func:`report` as it advances; nothing happens unless a callback is installed for the call by
:func:`reporting` (or by ``bwim.identify(..., progress=callback)``), so the library prints
nothing by default and worker processes of a study stay silent.  ``bwim identify`` installs a
printer (:class:`Progress`).

The callback is ``callback(done, total, task)``: ``done`` of ``total`` steps of ``task`` (a short
phrase such as "gcv over the lambda grid" or "MHE windows").
"""
from __future__ import annotations

from contextlib import contextmanager
import contextvars
import sys
import time

_CALLBACK = contextvars.ContextVar("bwim_progress", default=None)


@contextmanager
def reporting(callback):
    """Install ``callback(done, total, task)`` for the computations inside the block (None: none)."""
    token = _CALLBACK.set(callback)
    try:
        yield callback
    finally:
        _CALLBACK.reset(token)


def report(done: int, total: int, task: str) -> None:
    """Tell the installed callback, if any, that ``done`` of ``total`` steps of ``task`` are done."""
    callback = _CALLBACK.get()
    if callback is not None:
        callback(done, total, task)


# ---------------------------------------------------------------------------- the printer
# The command line's callback.  On a terminal the line is updated in place (``\r``).  Redirected
# to a file or a pipe, ``\r`` would garble the log, so plain lines are written instead, at most
# one every HEARTBEAT_S seconds (none for a short run), and, for ``final=True``, one at the end.
HEARTBEAT_S = 5.0
"""Seconds between two plain progress lines when stderr is not a terminal."""


class Progress:
    """A ``progress(done, total, task=None)`` callback printing ``label[: task]: NN %``.

    Parameters
    ----------
    label : the command's word ("simulate", "dp-usc", ...).
    final : also write the 100 % line when stderr is not a terminal.
    stream : default ``sys.stderr`` at the time of each call.
    clock : a monotonic clock [s] (for tests).
    """

    def __init__(self, label: str, final: bool = False, stream=None, clock=time.monotonic):
        self.label = label
        self.final = final
        self._stream = stream
        self._clock = clock
        self._task = None
        self._start = clock()
        self._last_line = None          # when a plain line was last written
        self._last_pct = -1
        self._open = False              # a terminal line without its newline yet

    @property
    def stream(self):
        return self._stream if self._stream is not None else sys.stderr

    def _tty(self) -> bool:
        try:
            return bool(self.stream.isatty())
        except (AttributeError, ValueError):
            return False

    def __call__(self, done: int, total: int, task: str | None = None) -> None:
        pct = int(100 * done / max(total, 1))
        text = f"{self.label}: {task}: {pct:3d} %" if task else f"{self.label}: {pct:3d} %"
        stream = self.stream
        if task != self._task:
            if self._open:
                print(file=stream, flush=True)
                self._open = False
            self._task, self._last_pct = task, -1
            self._start, self._last_line = self._clock(), None
        if self._tty():
            if pct != self._last_pct or done >= total:
                self._last_pct = pct
                end = "\n" if done >= total else ""
                print(f"\r{text}", end=end, file=stream, flush=True)
                self._open = done < total
            return
        now = self._clock()
        since = now - (self._last_line if self._last_line is not None else self._start)
        if done >= total:
            if self.final or self._last_line is not None:
                print(text, file=stream, flush=True)
        elif since >= HEARTBEAT_S:
            print(text, file=stream, flush=True)
            self._last_line = now
