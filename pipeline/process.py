"""Process-wide settings of a thermocal process, in one place: one BLAS thread, and how
freed memory is kept and given back (glibc's allocator).

thermocal's array work is many small (n,3) products: a multi-threaded BLAS spins its
threads for them and costs CPU (export of one unit 1.28 -> 0.90 s CPU with one thread,
docs/performance.md).  The CLI sets one thread unless the user set the variable; a pool
worker (one process per core) always runs one.  Set before numpy is imported; this
module imports only ``os`` at load (``ctypes``, ``pyarrow`` when called), so the CLI's
start-up stays fast.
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


# glibc's malloc: blocks up to this size come from the heap (larger ones are mapped and
# unmapped on every allocation), and up to this much free memory at the heap's top is kept
MALLOC_MMAP_THRESHOLD = 6 << 20       # (n, 3) float arrays of up to 262,144 rows
MALLOC_TRIM_THRESHOLD = 32 << 20
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3      # mallopt parameters (malloc.h)


def keep_freed_memory() -> bool:
    """Let the process reuse the memory it frees instead of handing it back at once.

    A fit allocates and frees arrays of a few MB hundreds of times; glibc's default
    (arrays above its adaptive threshold mapped, free memory above 2x that trimmed)
    returned them to the system and took them back as fresh zeroed pages: 8,500 page
    faults and 10-30 ms of system CPU per 150,000-sample unit (docs/performance.md).
    Arrays above ``MALLOC_MMAP_THRESHOLD`` (a column of 1 M rows) are still mapped, so
    large inputs keep their peak (1 M rows: 0.42 GB either way).  The user's
    ``MALLOC_*_`` variables win.
    Returns whether the setting was made (glibc only)."""
    import ctypes

    try:
        glibc = os.confstr("CS_GNU_LIBC_VERSION").startswith("glibc")
    except (AttributeError, ValueError, OSError):
        glibc = False
    if not glibc or any(v in os.environ
                        for v in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")):
        return False
    try:
        libc = ctypes.CDLL(None)
        return bool(libc.mallopt(_M_MMAP_THRESHOLD, MALLOC_MMAP_THRESHOLD)
                    and libc.mallopt(_M_TRIM_THRESHOLD, MALLOC_TRIM_THRESHOLD))
    except (OSError, AttributeError):
        return False


LONG_RECORDING_ROWS = 1 << 20   # calibrate: freed memory goes back after each step on more


def release_freed_memory() -> None:
    """Give the memory freed so far back to the system (glibc's ``malloc_trim``, Arrow's
    pool): after a step on a long recording, whose blocks of a few MB :func:`keep_freed_memory`
    keeps in the heap (5 M rows: 0.45 GB still resident when the next step starts)."""
    import ctypes

    try:
        ctypes.CDLL(None).malloc_trim(0)
    except (OSError, AttributeError):
        pass
    try:
        import pyarrow as pa

        pa.default_memory_pool().release_unused()
    except ImportError:
        pass
