"""Test-suite set-up: one BLAS thread per process.

bwim's matrices are small (n <= ~200); threaded OpenBLAS buys nothing on them and, on a machine
whose cores are busy with other processes, its threads wait on each other far longer than the
products take (the calibration tests most of all).
Set before NumPy is imported by any test module.
"""
import atexit
import os
import shutil
import tempfile

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

# the compiled backend's libraries (bwim.model.compiled) go to a folder of the session, not the
# user's cache, unless BWIM_CACHE is set; the CLI tests' processes inherit it
if not os.environ.get("BWIM_CACHE"):
    os.environ["BWIM_CACHE"] = tempfile.mkdtemp(prefix="bwim_test_cache_")
    atexit.register(shutil.rmtree, os.environ["BWIM_CACHE"], True)
