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
live beside the numpy code they replace; numpy's pairwise sums (``np.sum``,
``mean``) are not sequential, so a kernel that replaces one says how its
result may differ.
"""
from __future__ import annotations

import numba

jit = numba.njit(cache=True, nogil=True, fastmath=False)
