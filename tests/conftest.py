"""Test-suite set-up: one BLAS thread per process.

bwim's matrices are small (n <= ~200); threaded OpenBLAS buys nothing on them and, on a machine
whose cores are busy with other processes, its threads wait on each other far longer than the
products take (the calibration tests most of all).
Set before NumPy is imported by any test module.
"""
import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
