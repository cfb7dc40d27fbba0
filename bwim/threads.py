"""BLAS threads: run small-matrix numerics on one thread.

DP's recursions, the MHE's prior updates and the calibration multiply many small matrices
(n <= ~200).  Threaded BLAS buys nothing there and, on a machine whose cores are busy with other
processes, its threads wait on each other far longer than the products take, so those entry
points run with one BLAS thread (``threadpoolctl``) and restore the setting afterwards.  The test
suite sets one thread for the whole process (``tests/conftest.py``).
"""
from __future__ import annotations

from contextlib import contextmanager
import functools

from threadpoolctl import ThreadpoolController

_CONTROLLER = None


@contextmanager
def single_threaded_blas():
    """Run the block with one BLAS thread, then restore the previous thread counts.

    The BLAS libraries are looked up once, on first use (by then NumPy's and SciPy's are loaded),
    so that entering the block costs little; a no-op where no BLAS is found.
    """
    global _CONTROLLER
    if _CONTROLLER is None:
        _CONTROLLER = ThreadpoolController()
    with _CONTROLLER.limit(limits=1, user_api="blas"):
        yield


def single_threaded(func):
    """Decorator: run ``func`` inside :func:`single_threaded_blas`."""
    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        with single_threaded_blas():
            return func(*args, **kwargs)

    return wrapper
