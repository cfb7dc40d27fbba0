"""BLAS threads: run small-matrix numerics on one thread.

DP's recursions, the MHE's prior updates and the calibration multiply many small matrices
(n <= ~200).  OpenBLAS's threads buy nothing there, and on a loaded machine they cost 10-200x
(measured on this project's 2-core CI machine), so those entry points run with one BLAS thread
and restore the setting afterwards.  The test suite sets one thread for the whole process
(``tests/conftest.py``).
"""
from __future__ import annotations

from contextlib import contextmanager
import ctypes
import functools


def _openblas_controls():
    """(get, set) pairs of every OpenBLAS loaded in this process (NumPy's and SciPy's)."""
    found = []
    try:
        with open("/proc/self/maps") as fh:
            paths = {line.split()[-1] for line in fh if "openblas" in line.lower() and "/" in line}
    except OSError:
        return found
    for path in sorted(paths):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for get_name, set_name in (("openblas_get_num_threads", "openblas_set_num_threads"),
                                   ("scipy_openblas_get_num_threads", "scipy_openblas_set_num_threads"),
                                   ("scipy_openblas_get_num_threads64_", "scipy_openblas_set_num_threads64_"),
                                   ("openblas_get_num_threads64_", "openblas_set_num_threads64_")):
            if hasattr(lib, get_name) and hasattr(lib, set_name):
                found.append((getattr(lib, get_name), getattr(lib, set_name)))
                break
    return found


_BLAS = None


@contextmanager
def single_threaded_blas():
    """Run the block with one BLAS thread, then restore.

    The stage-wise recursions multiply many small (n <= ~200) matrices; OpenBLAS's threads buy
    nothing there and, on a loaded 2-core machine, cost 10-200x (measured: the influence-trace
    pass of the 120-state model took 40 s instead of 0.19 s with other processes running).
    A no-op where no OpenBLAS control is found.
    """
    global _BLAS
    if _BLAS is None:
        _BLAS = _openblas_controls()
    before = []
    try:
        for get, set_ in _BLAS:
            before.append((set_, get()))
            set_(1)
    except Exception:  # a BLAS without the calls: run as is
        before = []
    try:
        yield
    finally:
        for set_, n in before:
            set_(n)


def single_threaded(func):
    """Decorator: run ``func`` inside :func:`single_threaded_blas`."""
    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        with single_threaded_blas():
            return func(*args, **kwargs)

    return wrapper
