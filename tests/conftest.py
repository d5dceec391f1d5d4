"""Test-wide setup: single-threaded BLAS (our process pools already use both cores; BLAS
threads on top of them oversubscribe a 2-core machine and make small solves 100× slower)."""
import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
