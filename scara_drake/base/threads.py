"""One BLAS thread per process in sweeps, workers and benchmarks.

The matrices here are at most 21 x 21: a multi-threaded BLAS gains nothing on them and, on a
loaded 2-core machine, its spinning threads make each scipy CARE solve 16 ms instead of 1 ms
(measured). OpenBLAS, MKL and OpenMP read these variables when they load, so they are set
before numpy is imported: by the CLI at start-up (this module imports only the standard
library) and, for a library caller, before a worker pool starts (spawned workers inherit the
environment). A value the user has set is kept.
"""

from __future__ import annotations

import os

THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS",
                    "VECLIB_MAXIMUM_THREADS")


def pin_blas_threads(threads: int = 1) -> None:
    """Set each of THREAD_VARIABLES to ``threads`` unless already set: this process's BLAS
    follows if numpy is not imported yet, processes started from now on always do."""
    for name in THREAD_VARIABLES:
        os.environ.setdefault(name, str(int(threads)))


def blas_threads() -> dict:
    """The variables as this process sees them (for benchmark reports)."""
    return {name: os.environ.get(name) for name in THREAD_VARIABLES}
