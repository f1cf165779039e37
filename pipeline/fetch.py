"""``thermocal fetch URL -o FOLDER``: recordings from an fsspec URL into a local folder.

The stages read and write a local (or shared, e.g. NFS) file system: outputs are
written then renamed, the fleet store is locked with ``flock``, and the per-unit
state is keyed on file size and mtime — none of which an object store offers.
So recordings kept in an object store (``s3://``, ``gs://``, ``az://``, with the
matching fsspec package installed), on a web server (``https://``) or anywhere
else fsspec reaches (``file://``, ``memory://``) are copied first, keeping their
relative paths (``URL/<unit>/<recording>`` → ``FOLDER/<unit>/<recording>``), and
``thermocal calibrate FOLDER`` runs on the copy.

Never loses data: a file already in FOLDER with the same SHA-256 is left as it
is (a second fetch copies only what is new); one with other content is not
replaced — the fetch refuses before it writes anything, naming the file.  Each
file is written under a temporary name and renamed when complete.  The source
URL and every file's SHA-256 are recorded in ``FOLDER/.thermocal-fetch.json`` (one
entry per fetch into the folder).

The command's parser is in ``parsers.py`` (with the stages' refusal of URLs).
"""
from __future__ import annotations

import hashlib
import json
from datetime import datetime, timezone
from pathlib import Path, PurePosixPath

CHUNK = 8 << 20
MANIFEST = ".thermocal-fetch.json"


def _filesystem(url: str):
    try:
        import fsspec
    except ImportError:
        raise ValueError(f"{url}: reading URLs needs fsspec (pip install fsspec)") from None
    try:
        return fsspec.core.url_to_fs(url)
    except (ImportError, ValueError) as exc:    # e.g. s3:// without s3fs installed
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise ValueError(f"{url}: {first}") from None


def remote_files(url: str) -> tuple[object, list[tuple[str, str, int]]]:
    """(filesystem, [(remote path, relative path, size)]) of every file under ``url``
    (hidden files and folders skipped)."""
    fs, root = _filesystem(url)
    try:
        if not fs.exists(root):
            raise ValueError(f"{url}: not found; check the URL")
        found = fs.find(root, detail=True)
    except ValueError:
        raise
    except Exception as exc:  # noqa: BLE001 - each filesystem raises its own types
        raise ValueError(f"{url}: cannot list ({type(exc).__name__}: {exc})") from None
    base = PurePosixPath(root.rstrip("/"))
    out = []
    for path, info in sorted(found.items()):
        if info.get("type", "file") != "file":
            continue
        rel = PurePosixPath(path).relative_to(base) if path != str(base) else \
            PurePosixPath(PurePosixPath(path).name)
        if any(p.startswith(".") or p == ".." for p in rel.parts):
            continue
        out.append((path, str(rel), int(info.get("size") or 0)))
    if not out:
        raise ValueError(f"{url}: no files under it (expected <unit>/<recording> files)")
    return fs, out


def _sha256_local(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(CHUNK), b""):
            h.update(block)
    return h.hexdigest()


def _sha256_remote(fs, path: str) -> str:
    h = hashlib.sha256()
    with fs.open(path, "rb") as fh:
        for block in iter(lambda: fh.read(CHUNK), b""):
            h.update(block)
    return h.hexdigest()


def fetch(url: str, folder: str | Path) -> dict:
    """Copy every file under ``url`` into ``folder`` (see the module docstring)."""
    from thermocal.acquisition.samples import atomic_output, write_json_atomic

    folder = Path(folder)
    fs, files = remote_files(url)
    todo, same = [], []
    for path, rel, size in files:           # check everything before writing anything
        dst = folder / rel
        if dst.is_dir():
            raise ValueError(f"{dst}: a folder where {url.rstrip('/')}/{rel} is to be "
                             "copied; fetch into another folder")
        if dst.exists():
            sha = _sha256_local(dst) if dst.stat().st_size == size else None
            if sha is not None and sha == _sha256_remote(fs, path):
                same.append((rel, sha))
                continue
            raise ValueError(f"{dst}: exists with other content than {url.rstrip('/')}/{rel}; "
                             "not replaced (move it away or fetch into another folder)")
        todo.append((path, rel))
    fetched, n_bytes = [], 0
    for path, rel in todo:
        h = hashlib.sha256()
        try:
            with fs.open(path, "rb") as src, atomic_output(folder / rel) as tmp, \
                    open(tmp, "wb") as out:
                for block in iter(lambda: src.read(CHUNK), b""):
                    h.update(block)
                    out.write(block)
                    n_bytes += len(block)
        except OSError as exc:
            raise ValueError(f"{url.rstrip('/')}/{rel}: cannot read ({exc}); the "
                             f"{len(fetched)} files fetched before it are complete") from None
        fetched.append((rel, h.hexdigest()))
    try:                                    # every fetch into the folder is kept
        earlier = json.loads((folder / MANIFEST).read_text(encoding="utf-8"))["fetches"]
    except (OSError, ValueError, KeyError, TypeError):
        earlier = []
    write_json_atomic(folder / MANIFEST, {"format": "thermocal.fetch", "version": 1, "fetches": [
        *earlier, {"url": url,
                   "fetched_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                   "files": [{"path": rel, "sha256": sha, "fetched": k < len(fetched)}
                             for k, (rel, sha) in enumerate(fetched + same)]}]})
    return {"fetched": len(fetched), "bytes": n_bytes, "already": len(same)}


def cmd_fetch(args) -> int:
    r = fetch(args.url, args.output)
    print(f"{args.output}: {r['fetched']} file(s) fetched from {args.url} "
          f"({r['bytes'] / 1e6:.1f} MB), {r['already']} already there")
    return 0
