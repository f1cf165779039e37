"""Compiled loops: the one place the loop compiler (numba) is set up.

A per-sample pass that numpy can only express as several full-array passes
(running sums, segment medians, binning, heading per sample) is written as a
plain Python loop and compiled with :data:`jit`.  The settings are chosen so a
kernel gives the numbers numpy gave before, bit for bit where the old code
summed in order:

* ``fastmath=False`` (numba's default, stated here): no reassociation, no
  contraction of ``a * b + c`` into a fused multiply-add, IEEE NaN handling;
* ``cache=True``: the machine code is kept beside the module (``__pycache__``,
  or numba's user cache when that is read-only), so a process pays the
  compilation once per source change, not once per start;
* ``nogil=True``: a kernel releases the GIL (a Dask worker's threads);
* no ``parallel``: one process is one core (the pool gives the parallelism,
  ``pipeline/process.py`` pins BLAS to one thread for the same reason).

Only the modules that fit import this one, so commands that only read saved
results (``fleet show``, reports, ``--help``) never load numba
(tests/test_architecture.py checks it).  Kernels are private (``_name``) and
live beside the numpy code they replace.  numpy's own float orders, for kernels
that must give its numbers bit for bit: :func:`pairwise_sum` (``np.sum``, ``mean``,
``np.add.reduceat``) and :func:`fma` (the matrix product's fused multiply-adds).

Caching caveat: numba keys a cached kernel on its own source file only, so a kernel
that calls a helper of this module keeps the helper's old machine code after this
file changes (wrong numbers, or a crash).  After editing a helper here, delete the
caches (``find . -name '*.nb[ic]' -delete``); a fresh clone or install has none.
"""
from __future__ import annotations

import numba
import numpy as np
import numba.extending

jit = numba.njit(cache=True, nogil=True, fastmath=False)


# ------------------------------------------------------------ numpy's own float orders
# Building blocks for kernels that must give numpy's numbers bit for bit (checked
# against numpy in tests/test_fast_numerics.py).

@numba.extending.intrinsic
def _fused_multiply_add(typingctx, x, y, z):
    sig = numba.types.float64(numba.types.float64, numba.types.float64, numba.types.float64)

    def codegen(context, builder, signature, args):
        return builder.fma(*args)
    return sig, codegen


@jit
def fma(x: float, y: float, z: float) -> float:
    """x · y + z rounded once.  numpy's matrix product (OpenBLAS's kernels on a CPU with
    FMA, as every x86-64 since 2013) sums its terms this way, from zero: ``(m, k) @ (k, p)``
    is ``acc = fma(a[i, l], b[l, j], acc)`` for l = 0, 1, … (tests/test_compiled_kernels.py)."""
    return _fused_multiply_add(x, y, z)


@jit
def _pairwise_block(a, lo, n):
    """numpy's pairwise sum of at most 128 values (no further halving)."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[lo + i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    stop = n - n % 8
    while i < stop:
        r0 += a[lo + i]
        r1 += a[lo + i + 1]
        r2 += a[lo + i + 2]
        r3 += a[lo + i + 3]
        r4 += a[lo + i + 4]
        r5 += a[lo + i + 5]
        r6 += a[lo + i + 6]
        r7 += a[lo + i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@jit
def pairwise_sum(a, lo, n):
    """Σ a[lo : lo + n] in numpy's pairwise order (``np.add.reduce`` of a 1-D array,
    ``sum``/``mean``): fewer than 8 values in order; up to 128 in 8 interleaved partial
    sums; longer: the two halves (cut at a multiple of 8) summed apart and added.
    ``np.add.reduceat`` of a segment is ``a[lo] + pairwise_sum(a, lo + 1, n - 1)``.
    (The halving is walked with an explicit stack: numba's disk cache cannot keep a
    recursive function.)"""
    if n <= 128:
        return _pairwise_block(a, lo, n)
    los = np.empty(64, np.int64)     # the open halvings: start, count, left half's sum
    ns = np.empty(64, np.int64)
    left = np.empty(64)
    has_left = np.zeros(64, np.bool_)
    top = 0
    los[0], ns[0], has_left[0] = lo, n, False
    while True:
        if ns[top] > 128:                       # halve: the left half first
            h = ns[top] // 2
            h -= h % 8
            los[top + 1], ns[top + 1], has_left[top + 1] = los[top], h, False
            top += 1
            continue
        v = _pairwise_block(a, los[top], ns[top])
        while True:                             # hand the sum up
            top -= 1
            if top < 0:
                return v
            h = ns[top] // 2
            h -= h % 8
            if not has_left[top]:               # the left half done: now the right one
                left[top], has_left[top] = v, True
                los[top + 1], ns[top + 1], has_left[top + 1] = los[top] + h, ns[top] - h, False
                top += 1
                break
            v = left[top] + v                   # both halves: their sum, one level up
