"""Progress of long runs on stderr, for the library's ``progress`` callbacks.

The library stays silent: :func:`bwim.simulate` and :func:`bwim.identify` call
``progress(done, total)`` (simulate) or ``progress(done, total, task)`` (identify: "gcv over
the lambda grid", "MHE windows", ...) only when given a callback; the command line passes a
:class:`Progress`.

On a terminal the line is updated in place (``\\r``).  Redirected to a file or a pipe, ``\\r``
would garble the log, so plain lines are written instead, at most one every
:data:`HEARTBEAT_S` seconds (none for a short run), and, for ``final=True``, one at the end.
"""
from __future__ import annotations

import sys
import time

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
