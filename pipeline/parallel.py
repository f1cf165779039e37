"""Per-unit work in parallel: local processes (default) or an existing Dask cluster.

``run_units(func, items)`` calls ``func(item)`` for every item and returns
``(results, failures)``: ``results`` maps each item's key to its return value,
``failures`` maps the key to a one-line reason.  A unit whose work raises is
reported and skipped; the others complete.  ``func`` must be a picklable
top-level function (it runs in other processes or on Dask workers).

Executors:
  * ``workers=None`` (default): one process per core (``os.cpu_count()``);
  * ``workers=1``: in this process, no pool (debugging, tiny fleets);
  * ``scheduler="tcp://host:8786"``: submit to that Dask cluster (its workers
    need thermocal installed and the input paths reachable); a
    ``distributed.Client`` object is accepted too.
"""
from __future__ import annotations

import logging
import os
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any, Callable, Iterable

log = logging.getLogger("thermocal")

# Bad input (one line naming the file or setting); anything else is an internal error.
EXPECTED = (ValueError, OSError)


def _reason(exc: BaseException) -> str:
    """One line saying why a unit failed."""
    msg = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    if isinstance(exc, EXPECTED):
        return msg or type(exc).__name__
    return f"internal error {type(exc).__name__}: {msg}" if msg else \
        f"internal error {type(exc).__name__}"


def _guarded(func: Callable, item: Any) -> tuple[bool, Any]:
    """Run ``func(item)``; return (True, result) or (False, reason). Never raises."""
    try:
        return True, func(item)
    except Exception as exc:  # noqa: BLE001 - every failure becomes a reported reason
        log.debug("unit failed:\n%s", traceback.format_exc())
        return False, _reason(exc)


class _Call:
    """Picklable ``functools.partial(_guarded, func)``."""

    def __init__(self, func: Callable):
        self.func = func

    def __call__(self, item):
        return _guarded(self.func, item)


def limit_blas_threads(n: int = 1) -> int:
    """Set every loaded OpenBLAS to ``n`` threads (worker processes: one core each).

    Fork-started workers inherit the parent's BLAS thread pool; with one process
    per core, extra BLAS threads only compete.  Returns how many libraries were set.
    """
    import ctypes

    done = 0
    try:
        with open("/proc/self/maps") as fh:
            libs = {line.split()[-1] for line in fh
                    if "openblas" in line.lower() and ".so" in line.split()[-1]}
    except OSError:
        return 0
    for lib in libs:
        try:
            dll = ctypes.CDLL(lib)
        except OSError:
            continue
        for name in ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
                     "openblas_set_num_threads64_", "openblas_set_num_threads"):
            fn = getattr(dll, name, None)
            if fn is not None:
                fn(int(n))
                done += 1
                break
    return done


def _worker_init() -> None:
    import signal
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C is handled by the parent
    from .process import keep_freed_memory, one_blas_thread

    one_blas_thread(keep_user=False)                 # one process per core: one thread each
    os.environ["THERMOCAL_PROGRESS"] = "off"        # the parent draws the units bar
    limit_blas_threads(1)
    keep_freed_memory()


def default_workers() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def _check_scheduler(address: str) -> str:
    if not isinstance(address, str) or "://" not in address:
        raise ValueError(f"--scheduler {address!r}: expected a Dask scheduler address like "
                         "tcp://host:8786")
    return address


def run_units(func: Callable, items: Iterable, *, key: Callable = lambda x: x,
              workers: int | None = None, scheduler: Any = None,
              progress: Callable | None = None) -> tuple[dict, dict]:
    """Run ``func`` over ``items`` in parallel; see the module docstring.

    ``key(item)`` names an item in the result dicts (default: the item).
    ``progress(key, ok, result_or_reason)`` is called as each unit finishes.
    A pool is started for this call and stopped after it; a run of several
    steps shares one :class:`UnitPool` instead.
    """
    items = list(items)
    if not items:
        return {}, {}
    with UnitPool(workers, scheduler, max_items=len(items)) as pool:
        return pool.run(func, items, key=key, progress=progress)


class UnitPool:
    """One executor for a whole run: a process pool, this process, or a Dask client.

    Worker processes (or the connection to the cluster) are started once, on
    first use, and reused by every :meth:`run` until the pool is closed, so a
    run of several stages pays process start-up once, not per stage or unit.
    ``workers``/``scheduler`` as :func:`run_units`; ``max_items`` caps the
    number of processes when the amount of work is known.
    """

    def __init__(self, workers: int | None = None, scheduler: Any = None,
                 max_items: int | None = None):
        self.scheduler = scheduler
        n = default_workers() if workers is None else int(workers)
        if n < 1:
            raise ValueError(f"--workers {workers}: need at least 1 worker")
        self.workers = min(n, max_items) if max_items else n
        self._pool = None
        self._client = None
        self._own_client = False

    def __enter__(self) -> "UnitPool":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def in_process(self) -> bool:
        return self.scheduler is None and self.workers == 1

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
        if self._client is not None and self._own_client:
            self._client.close()
        self._client = None

    def _terminate(self) -> None:
        """Ctrl-C: stop the worker processes without waiting for them."""
        pool, self._pool = self._pool, None
        if pool is not None:
            for proc in list((getattr(pool, "_processes", None) or {}).values()):
                proc.terminate()
            pool.shutdown(wait=False, cancel_futures=True)

    def run(self, func: Callable, items: Iterable, *, key: Callable = lambda x: x,
            progress: Callable | None = None) -> tuple[dict, dict]:
        """``func`` over ``items``: ``(results, failures)`` keyed by ``key(item)``, in input
        order; a failing item is a one-line reason, the others complete."""
        items = list(items)
        results: dict = {}
        failures: dict = {}

        from .progress import bar
        units_bar = bar(len(items), "units", unit="unit") if len(items) > 1 else None

        def record(item, ok, value):
            k = key(item)
            if units_bar is not None:
                units_bar.update(1)
            if ok:
                results[k] = value
            else:
                failures[k] = value
                log.info("unit %s failed: %s", k, value)   # the caller reports it once
            if progress:
                progress(k, ok, value)

        if not items:
            return results, failures
        call = _Call(func)
        if self.scheduler is not None:
            if self._client is None:
                self._client, self._own_client = _dask_client(self.scheduler)
            _run_dask(call, items, self._client, record)
        elif self.workers == 1 or len(items) == 1 and self._pool is None:
            for item in items:        # one unit, no pool running: not worth starting one
                record(item, *call(item))
        else:
            self._run_pool(call, items, record)
        if units_bar is not None:
            units_bar.close()
        # keep the input order in the returned dicts
        order = {key(i): n for n, i in enumerate(items)}
        return (dict(sorted(results.items(), key=lambda kv: order[kv[0]])),
                dict(sorted(failures.items(), key=lambda kv: order[kv[0]])))

    def _run_pool(self, call: "_Call", items: list, record: Callable) -> None:
        if self._pool is None:
            self._pool = ProcessPoolExecutor(max_workers=self.workers,
                                             initializer=_worker_init)
        broken = False
        try:
            futs = {self._pool.submit(call, item): item for item in items}
            for fut in as_completed(futs):
                item = futs[fut]
                try:
                    ok, value = fut.result()
                except Exception as exc:  # worker died (e.g. killed, out of memory)
                    ok, value = False, f"worker process failed: {_reason(exc)}"
                    broken = True
                record(item, ok, value)
        except BaseException:     # Ctrl-C: stop the workers, do not wait for them
            self._terminate()
            raise
        if broken:                # a dead worker breaks the pool: a new one next time
            pool, self._pool = self._pool, None
            pool.shutdown(wait=False, cancel_futures=True)


def _dask_client(scheduler: Any):
    """(client, owned): a ``distributed.Client`` given, or one connected to the address."""
    try:
        from distributed import Client
    except ImportError:  # pragma: no cover - optional dependency
        raise ValueError("--scheduler needs dask.distributed; pip install "
                         "'thermocal[pipeline]'") from None
    if isinstance(scheduler, Client):
        return scheduler, False
    address = _check_scheduler(scheduler)
    try:
        return Client(address, timeout="10s"), True
    except (OSError, TimeoutError) as exc:
        raise ValueError(f"--scheduler {address}: cannot connect to the Dask scheduler "
                         f"({exc}); is it running?") from None


def _run_dask(call: _Call, items: list, client: Any, record: Callable) -> None:
    from distributed import as_completed as dask_completed

    futs = client.map(call, items, pure=False)
    index = {f.key: item for f, item in zip(futs, items)}
    for fut in dask_completed(futs):
        item = index[fut.key]
        try:
            ok, value = fut.result()
        except Exception as exc:  # noqa: BLE001 - worker lost, unpicklable result …
            ok, value = False, f"dask worker failed: {_reason(exc)}"
        record(item, ok, value)
