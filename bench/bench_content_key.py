"""The recording's content key: SHA-256 (the previous release) vs xxh3_128 (now).

Writes one simulated 150,000-sample unit recording (the bench_fleet unit, ≈ 12 MB),
reads it once to put it in the page cache, then times (CPU, ``time.process_time``,
interleaved, median of ``--repeat``) each way of hashing the whole file:

* ``sha256 1 MiB reads``: the previous ``file_sha256`` (a new 1 MiB bytes per read);
* ``sha256 readinto``: SHA-256 over one reused buffer (the cost of the algorithm alone);
* ``xxh3_128 readinto``: ``pipeline.digest.file_digest`` (what ingest runs now);
* ``read only``: the reads into the reused buffer without hashing (the copy from the
  page cache that every variant pays).

Usage:  .venv/bin/python bench/bench_content_key.py [--repeat 41] [--file PATH]
"""
from __future__ import annotations

import argparse
import hashlib
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import xxhash  # noqa: E402

from thermocal.pipeline import digest as D  # noqa: E402

BUF = bytearray(D.CHUNK)


def sha256_chunks(path: Path) -> str:
    """The previous release's ``file_sha256``."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _readinto(path: Path, h) -> None:
    view = memoryview(BUF)
    with open(path, "rb", buffering=0) as f:
        while n := f.readinto(view):
            if h is not None:
                h.update(view[:n])


def sha256_readinto(path: Path) -> str:
    h = hashlib.sha256()
    _readinto(path, h)
    return h.hexdigest()


def read_only(path: Path) -> None:
    _readinto(path, None)


WAYS = {"sha256 1 MiB reads": sha256_chunks, "sha256 readinto": sha256_readinto,
        "xxh3_128 readinto": D.file_digest, "read only": read_only}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=41)
    ap.add_argument("--file", type=Path, help="hash this file instead of a simulated unit")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = args.file
        if path is None:
            from thermocal.acquisition.samples import write_samples
            from thermocal.acquisition.sim.simulator import simulate_unit

            df, _ = simulate_unit({"unit_id": "B0001"}, seed=1000)
            path = Path(tmp) / "sweep.parquet"
            write_samples(df, path)
        size = path.stat().st_size
        # the same bytes, the same digests as the reference implementations
        data = path.read_bytes()
        assert D.file_digest(path) == "xxh3_128:" + xxhash.xxh3_128(data).hexdigest()
        assert sha256_readinto(path) == sha256_chunks(path) == hashlib.sha256(data).hexdigest()
        cpu: dict[str, list[float]] = {k: [] for k in WAYS}
        for _ in range(args.repeat):        # interleaved: the machine's load hits all alike
            for name, f in WAYS.items():
                c = time.process_time()
                f(path)
                cpu[name].append(time.process_time() - c)
    print(f"{path.name}: {size / 1e6:.1f} MB, from the page cache; CPU ms per file "
          f"(median of {args.repeat}, interleaved)")
    print(f"{'way':<22}{'ms':>8}{'GB/s':>8}")
    for name, ts in cpu.items():
        ms = 1000 * statistics.median(ts)
        print(f"{name:<22}{ms:>8.2f}{size / (ms / 1000) / 1e9 if ms else float('inf'):>8.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
