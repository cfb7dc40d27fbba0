"""bwim.threads: one BLAS thread inside the decorated call, the previous count restored after."""
import numpy as np  # noqa: F401  (loads NumPy's BLAS)
import scipy.linalg  # noqa: F401  (loads SciPy's BLAS)
from threadpoolctl import threadpool_info, threadpool_limits

from bwim.threads import single_threaded


def _blas_threads():
    return [info["num_threads"] for info in threadpool_info() if info["user_api"] == "blas"]


def test_single_threaded_runs_on_one_blas_thread_and_restores():
    @single_threaded
    def inside():
        return _blas_threads()

    with threadpool_limits(limits=2, user_api="blas"):
        before = _blas_threads()
        assert inside() == [1] * len(before)
        assert _blas_threads() == before


def test_single_threaded_keeps_the_name_and_the_result():
    @single_threaded
    def twice(x):
        """Doubles."""
        return 2 * x

    assert twice(3) == 6
    assert twice.__name__ == "twice" and twice.__doc__ == "Doubles."
