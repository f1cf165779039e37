"""One BLAS thread per thermocal process: the variables, set in one place.

thermocal's array work is many small (n,3) products: a multi-threaded BLAS spins its
threads for them and costs CPU (export of one unit 1.28 -> 0.90 s CPU with one thread,
docs/performance.md).  The CLI sets one thread unless the user set the variable; a pool
worker (one process per core) always runs one.  Set before numpy is imported; this
module imports nothing else, so the CLI's start-up stays fast.
"""
from __future__ import annotations

import os

BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def one_blas_thread(*, keep_user: bool = True) -> None:
    """Every BLAS thread variable to 1 (``keep_user``: not those the user set)."""
    for var in BLAS_THREAD_VARIABLES:
        if keep_user:
            os.environ.setdefault(var, "1")
        else:
            os.environ[var] = "1"
