"""A real Dask cluster on 127.0.0.1 as processes: ``dask scheduler`` and N ``dask worker``
(one thread each), for bench/bench_dask.py and tests/test_dask_processes.py."""
from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

DASK = Path(sys.executable).with_name("dask")


def wait_for(pattern: str, log: Path, timeout: float = 120.0) -> re.Match:
    """The first match of ``pattern`` in the text of ``log``, waiting for it to appear."""
    end = time.time() + timeout
    while time.time() < end:
        m = re.search(pattern, log.read_text(errors="replace")) if log.exists() else None
        if m:
            return m
        time.sleep(0.2)
    raise AssertionError(f"{pattern!r} not in {log}:\n{log.read_text(errors='replace')}")


def stop(p: subprocess.Popen) -> None:
    """SIGTERM the process group, SIGKILL after 20 s."""
    if p.poll() is None:
        os.killpg(p.pid, signal.SIGTERM)
        try:
            p.wait(20)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(10)


@contextlib.contextmanager
def local_cluster(n_workers: int, logs: Path):
    """Yield (scheduler address, [scheduler, worker 1, …] processes); all stopped after.

    Logs go to ``logs/scheduler.log`` and ``logs/w<k>.log``."""
    logs.mkdir(parents=True, exist_ok=True)
    procs: list[subprocess.Popen] = []
    files = []

    def start(args, name):
        files.append(open(logs / f"{name}.log", "w"))
        procs.append(subprocess.Popen([str(DASK), *args], stdout=files[-1],
                                      stderr=subprocess.STDOUT, start_new_session=True))
        return logs / f"{name}.log"

    try:
        addr = wait_for(r"Scheduler at:\s+(tcp://127\.0\.0\.1:\d+)",
                        start(["scheduler", "--host", "127.0.0.1", "--port", "0",
                               "--no-dashboard"], "scheduler")).group(1)
        wlogs = [start(["worker", addr, "--nthreads", "1", "--nworkers", "1",
                        "--no-dashboard", "--host", "127.0.0.1"], f"w{k + 1}")
                 for k in range(n_workers)]
        for log in wlogs:
            wait_for(r"Registered to", log)
        yield addr, procs
    finally:
        for p in reversed(procs):
            stop(p)
        for f in files:
            f.close()
