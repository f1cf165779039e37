"""Content digests of the files the pipeline keys on (recordings, calibration files,
validation recordings, truth files, report data).

A digest names its algorithm: ``xxh3_128:<32 hex digits>`` (XXH3, 128 bits, from the
xxhash library: a non-cryptographic hash, ≈ 20 times faster than SHA-256 here, used
to notice that a file changed — not to prove that nobody tampered with it).  A bare
64-hex-digit digest, as earlier releases wrote them (they keyed files by SHA-256), is
SHA-256 (``sha256:<hex>`` is read too).

Compatibility with outputs of those releases (docs/data-safety.md, "Content digests"):
an unchanged file keeps the SHA-256 digest cached for it, so every key made from it
stays what it was and nothing is recomputed; a cached SHA-256 file whose size or
modification time changed is read once, SHA-256 and XXH3 over the same bytes: the
same SHA-256 keeps the old digest (the file was only touched or copied), another
one records the new XXH3 digest (the file changed; its outputs are recomputed).

Where a digest is shown (manifests' and calibration files' ``inputs``), an input is
``{"path", "digest": "xxh3_128:…"}``; one hashed by SHA-256 keeps the previous
release's ``{"path", "sha256": "<hex>"}`` (so its keys, made from these records, do
not change).  A user checks a digest with ``xxhsum -H2 FILE`` (the hex after
``xxh3_128:``) or ``python -c "import xxhash,sys; print(xxhash.xxh3_128(open(sys.argv[1],
'rb').read()).hexdigest())" FILE``.
"""
from __future__ import annotations

import hashlib
import os
import re
import threading
from pathlib import Path

import xxhash

ALGORITHM = "xxh3_128"
LEGACY = "sha256"                  # the bare 64-hex digests of earlier releases
CHUNK = 256 << 10                  # bytes per read into one reused buffer per thread (the
                                   # hash reads them while they are in the CPU cache)
_SHA256_HEX = re.compile(r"[0-9a-f]{64}")
_HASHERS = {ALGORITHM: xxhash.xxh3_128, LEGACY: hashlib.sha256}
_local = threading.local()        # one buffer per thread (a Dask worker runs several)


def _read(path: str | Path, hashers) -> None:
    """Every byte of a file, read into this thread's one buffer, fed to ``hashers``."""
    view = getattr(_local, "view", None)
    if view is None:
        view = _local.view = memoryview(bytearray(CHUNK))
    with open(path, "rb", buffering=0) as f:
        while n := f.readinto(view):
            chunk = view[:n] if n < CHUNK else view
            for h in hashers:
                h.update(chunk)


def file_digest(path: str | Path) -> str:
    """The content digest of a file: ``xxh3_128:<hex>``."""
    h = xxhash.xxh3_128()
    _read(path, (h,))
    return f"{ALGORITHM}:{h.hexdigest()}"


def algorithm(digest: str) -> str:
    """The algorithm of a digest (``sha256`` for a bare 64-hex one); ValueError if unknown."""
    name, sep, hexd = str(digest).partition(":")
    if not sep:
        if _SHA256_HEX.fullmatch(name):
            return LEGACY
        raise ValueError(f"{digest!r} is not a content digest (xxh3_128:<hex> or SHA-256 hex)")
    if name not in _HASHERS:
        raise ValueError(f"content digest {digest!r}: unknown algorithm {name!r} "
                         f"(known: {', '.join(_HASHERS)})")
    return name


def is_sha256(digest) -> bool:
    """Whether a digest is a SHA-256 one (bare 64 hex or ``sha256:``); False for anything
    else, also what is no digest at all (never raises)."""
    try:
        return algorithm(digest) == LEGACY
    except ValueError:
        return False


def hex_of(digest: str) -> str:
    """The hex digits of a digest (without its algorithm)."""
    return str(digest).rpartition(":")[2]


def shown_digest(digest: str | None) -> str:
    """A digest as a table shows it: always with its algorithm (``""`` for none; what is no
    known digest, as it is)."""
    if not digest:
        return ""
    return f"{LEGACY}:{hex_of(digest)}" if is_sha256(digest) else str(digest)


def file_matches(path: str | Path, digest: str) -> bool:
    """Whether a file's content has ``digest`` (hashed by the digest's own algorithm); False
    for what is no known digest."""
    try:
        h = _HASHERS[algorithm(digest)]()
    except ValueError:
        return False
    _read(path, (h,))
    return h.hexdigest() == hex_of(digest)


def cache_entry(path: str | Path, was: str | None = None) -> list:
    """A file's entry in a state's digest cache: ``[size, mtime_ns, digest, inode,
    ctime_ns]`` (stat, then read: a file changed meanwhile is hashed again next time).
    ``was``: the digest cached before for this path (its size or time changed); a SHA-256
    one is checked in the same read and kept when the content is the same."""
    st = os.stat(path)
    h = xxhash.xxh3_128()
    digest = None
    if is_sha256(was):
        old = hashlib.sha256()
        _read(path, (h, old))
        if old.hexdigest() == hex_of(was):
            digest = was
    else:
        _read(path, (h,))
    return [st.st_size, st.st_mtime_ns, digest or f"{ALGORITHM}:{h.hexdigest()}",
            st.st_ino, st.st_ctime_ns]


def entry_matches(entry, st: os.stat_result) -> bool:
    """Whether a digest cache entry still describes the file ``st`` is the stat of: the same
    size and modification time, and for entries that hold them (this release's) the same
    inode and change time — a different file copied in with the same size and its times
    kept (``cp -p``, ``rsync -t``, an archive's whole-second times) has another change
    time.  Entries of earlier releases (``[size, mtime_ns, digest]``) match on size and
    time alone, as those releases matched them."""
    return bool(entry) and entry[0] == st.st_size and entry[1] == st.st_mtime_ns and (
        len(entry) < 5 or (entry[3] == st.st_ino and entry[4] == st.st_ctime_ns))


def input_record(path: str | Path, digest: str) -> dict:
    """How an input file is listed (manifests, calibration provenance): its path and digest;
    a SHA-256 digest as the previous release listed it (``sha256``: the bare hex)."""
    if is_sha256(digest):
        return {"path": str(path), LEGACY: hex_of(digest)}
    return {"path": str(path), "digest": digest}


def input_digest(record: dict) -> str | None:
    """The digest of a listed input (either form of :func:`input_record`), None if absent."""
    return record.get("digest") or record.get(LEGACY) or None
