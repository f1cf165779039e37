"""Compiled loops: the one place the loop compiler (numba) is set up.

A per-sample pass that numpy can only express as several full-array passes
(running sums, segment medians, binning, heading per sample) is written as a
plain Python loop and compiled with :data:`jit`.  The settings are chosen so a
kernel gives the numbers numpy gave before, bit for bit where the old code
summed in order:

* ``fastmath=False`` (numba's default, stated here): no reassociation, no
  contraction of ``a * b + c`` into a fused multiply-add, IEEE NaN handling;
* cached on disk (numba's ``cache=True``, with two changes, see :func:`jit`): the
  machine code is kept beside the module (``__pycache__``; numba's user cache
  ``~/.cache/numba`` when that is read-only; ``$NUMBA_CACHE_DIR`` before both when
  set), so a process pays the compilation once per source change, not once per start;
* ``nogil=True``: a kernel releases the GIL (a Dask worker's threads);
* no ``parallel``: one process is one core (the pool gives the parallelism,
  ``pipeline/process.py`` pins BLAS to one thread for the same reason).

Only the modules that fit import this one, so commands that only read saved
results (``fleet show``, reports, ``--help``) never load numba
(tests/test_architecture.py checks it).  Kernels are private (``_name``) and
live beside the numpy code they replace.  numpy's own float orders, for kernels
that must give its numbers bit for bit: :func:`pairwise_sum` (``np.sum``, ``mean``,
``np.add.reduceat``) and :func:`fma` (the matrix product's fused multiply-adds).

A cached kernel is valid for the source it was compiled from: numba checks the
kernel's own file (a content hash); :func:`jit` adds the files of the compiled
functions it calls (this module's helpers, a kernel of another module), so a
changed helper recompiles its callers instead of leaving them with its old
machine code.  Several processes may compile the same kernel at once (pool
workers, CLI subprocesses, Dask workers on a cold cache): each compiles it, and
the cache files are read and written under a lock (:class:`_Cache`).
"""
from __future__ import annotations

import contextlib
import hashlib
import inspect
import os
import time
import types
import warnings

import numba
import numba.extending
import numpy as np
from numba.core import caching
from numba.core.dispatcher import Dispatcher

_OPTIONS = {"nogil": True, "fastmath": False}
_PACKAGE = __name__.partition(".")[0] + "."        # thermocal.


def _calls(py_func) -> tuple[str, ...]:
    """Source files, besides its own, of what ``py_func`` calls that numba compiles
    into it: kernels and helpers (and what they call), numba intrinsics, modules of
    this package used as ``module.name``."""
    own = inspect.getfile(py_func)
    files: set[str] = set()
    for name in py_func.__code__.co_names:
        obj = py_func.__globals__.get(name)
        if isinstance(obj, Dispatcher):
            files.add(inspect.getfile(obj.py_func))
            files.update(getattr(obj.py_func, "_thermocal_calls", ()))
        elif isinstance(getattr(obj, "_defn", None), types.FunctionType):   # an intrinsic
            files.add(inspect.getfile(obj._defn))
        elif isinstance(obj, types.ModuleType) and obj.__name__.startswith(_PACKAGE):
            files.add(obj.__file__)
    files.discard(own)
    return tuple(sorted(files))


def _file_hash(path: str) -> str:
    """SHA-256 of a file's content (every kernel cache load stamps the files it calls),
    hashed once per process while the file's inode, size, modification and change times
    stay what they were.  A file changed less than :data:`_SETTLED_NS` before it was
    hashed is hashed again at each call (as git treats a "racily clean" file): an edit
    within the file system's timestamp granularity, keeping the size, would otherwise
    leave the times as they were."""
    try:
        st = os.stat(path)
        key = (st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)
    except OSError:
        key = None
    hit = _hashes.get(path)
    if key is not None and hit is not None and hit[0] == key:
        return hit[1]
    now = time.time_ns()
    with open(path, "rb") as f:
        digest = hashlib.sha256(f.read()).hexdigest()
    if key is not None and now - max(key[2], key[3]) > _SETTLED_NS:
        _hashes[path] = (key, digest)
    return digest


_hashes: dict[str, tuple[tuple, str]] = {}     # path -> (stat key, SHA-256): _file_hash
_SETTLED_NS = 2_000_000_000                    # changed longer ago: its hash is kept


class _WithCalls:
    """A cache locator whose stamp is the kernel's file and the files it calls."""

    def __init__(self, py_func, py_file):
        super().__init__(py_func, py_file)
        self._calls = getattr(py_func, "_thermocal_calls", ())

    def get_source_stamp(self):
        return super().get_source_stamp(), tuple(_file_hash(p) for p in self._calls)


class _CacheImpl(caching.CompileResultCacheImpl):
    _locator_classes = [type(c.__name__, (_WithCalls, c), {}) for c in (
        caching.UserProvidedCacheLocator, caching.InTreeCacheLocator,
        caching.UserWideCacheLocator)]


class _Cache(caching.FunctionCache):
    """numba's per-function disk cache, read and written under a lock.  numba writes
    the index (signature -> data file) and then the data file, each renamed into
    place; two processes compiling two signatures of one kernel at once could pair
    one's index entry with the other's machine code, and a reader could pair a new
    index with an old data file.  An exclusive lock around the write and a shared
    one around the read keep index and data together."""
    _impl_class = _CacheImpl

    @contextlib.contextmanager
    def _lock(self, exclusive: bool):
        try:
            import fcntl              # POSIX; Windows keeps numba's own renames only
            f = open(os.path.join(self._cache_path, "thermocal-cache.lock"), "a+b")
        except (ImportError, OSError):   # no folder yet (nothing to read), not writable
            yield
            return
        with f:
            fcntl.flock(f, fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH)
            yield

    def load_overload(self, sig, target_context):
        with self._lock(exclusive=False):
            return super().load_overload(sig, target_context)

    def save_overload(self, sig, data):
        with contextlib.suppress(OSError):
            self._impl.locator.ensure_cache_path()
        with self._lock(exclusive=True):
            super().save_overload(sig, data)


def jit(py_func):
    """``numba.njit(cache=True, nogil=True, fastmath=False)``, with a cache that is
    also stale when a function the kernel calls changed (numba only checks the
    kernel's own file), and that is left out, with one warning, when no folder is
    writable (read-only install, no writable home, no ``NUMBA_CACHE_DIR``: numba's
    own ``cache=True`` stops the import with RuntimeError) — then each process
    compiles its kernels once."""
    py_func._thermocal_calls = _calls(py_func)
    disp = numba.njit(**_OPTIONS)(py_func)
    try:
        disp._cache = _Cache(py_func)        # what njit(cache=True) does, with our stamp
    except RuntimeError as exc:              # numba: "no locator available"
        if not _uncached:                    # one warning per process
            warnings.warn(f"thermocal: compiled kernels are not cached on disk ({exc}); "
                          "set NUMBA_CACHE_DIR to a writable folder", RuntimeWarning,
                          stacklevel=2)
        _uncached.append(py_func.__qualname__)
    return disp


_uncached: list[str] = []      # kernels compiled in memory only (no writable cache folder)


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
