"""Progress of long computations, reported to a callback the caller installs (silent otherwise).

A long solve (GCV over the lambda grid: one DP pass a lambda; the MHE's windows) calls
:func:`report` as it advances; nothing happens unless a callback is installed for the call by
:func:`reporting` (or by ``bwim.identify(..., progress=callback)``), so the library prints
nothing by default and worker processes of a study stay silent.  ``bwim identify`` installs a
printer (:class:`bwim.cli.progress.Progress`).

The callback is ``callback(done, total, task)``: ``done`` of ``total`` steps of ``task`` (a short
phrase such as "gcv over the lambda grid" or "MHE windows").
"""
from __future__ import annotations

from contextlib import contextmanager
import contextvars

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
