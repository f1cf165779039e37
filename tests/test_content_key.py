"""The content key (issue 14 item 2): files are keyed by XXH3-128 digests that name their
algorithm, and an output folder made by the previous release (SHA-256 digests) stays up
to date after upgrading: nothing is recomputed, a touched file is checked once by
SHA-256, a changed one is re-keyed with the new digest (docs/data-safety.md)."""
import hashlib
import io
import json
import os
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

import pandas as pd
import pytest
import xxhash

from thermocal.acquisition.samples import write_samples
from thermocal.acquisition.sim.simulator import simulate_unit
from thermocal.pipeline import digest as D
from thermocal.pipeline.cli import main
from thermocal.pipeline.engine import State

REPO = Path(__file__).resolve().parents[1]
PREVIOUS = "0fc9cda"       # the last release that keyed files by bare SHA-256 digests
SHORT = {"duration_s": 3000.0, "rate_hz": 10.0}
STAGE_DIRS = {"ingest": "samples", "fit": "cal", "validate": "validate", "export": "tables"}


def _sha256(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _xxh3(p: Path) -> str:
    return "xxh3_128:" + xxhash.xxh3_128(p.read_bytes()).hexdigest()


# ---------------------------------------------------------------- the digests themselves
def test_digest_is_xxh3_128_of_the_bytes_and_names_its_algorithm(tmp_path):
    p = tmp_path / "f.bin"
    for size in (0, 1, D.CHUNK - 1, D.CHUNK, 3 * D.CHUNK + 7):     # across the read chunks
        p.write_bytes(os.urandom(size))
        assert D.file_digest(p) == _xxh3(p)
        assert D.file_matches(p, _xxh3(p)) and D.file_matches(p, _sha256(p))
        assert D.file_matches(p, "sha256:" + _sha256(p))
    assert D.algorithm(_sha256(p)) == "sha256" and D.algorithm(_xxh3(p)) == "xxh3_128"
    assert not D.file_matches(p, "xxh3_128:" + "0" * 32)
    for bad in ("abc", "md5:00", "g" * 64):
        with pytest.raises(ValueError):
            D.algorithm(bad)
    # how an input is listed: a SHA-256 digest as the previous release listed it
    assert D.input_record("r.parquet", _xxh3(p)) == {"path": "r.parquet", "digest": _xxh3(p)}
    assert D.input_record("r.parquet", _sha256(p)) == {"path": "r.parquet", "sha256": _sha256(p)}
    assert D.shown_digest(_sha256(p)) == "sha256:" + _sha256(p)
    # what is no known digest (a hand-edited file, a later release's algorithm) is never
    # matched and never stops a run: the file is hashed again / the row keeps it as it is
    assert not D.file_matches(p, "blake3:00") and not D.file_matches(p, None)
    assert D.shown_digest("blake3:00") == "blake3:00" and not D.is_sha256("blake3:00")
    assert D.cache_entry(p, "junk")[2] == _xxh3(p)


def test_threads_hashing_at_once_get_each_file_s_own_digest(tmp_path):
    """A Dask worker runs several tasks in threads of one process: each thread reads into
    a buffer of its own."""
    from concurrent.futures import ThreadPoolExecutor

    files = []
    for k in range(8):
        p = tmp_path / f"r{k}.bin"
        p.write_bytes(os.urandom(3 * D.CHUNK + 1000 * k))
        files.append(p)
    with ThreadPoolExecutor(8) as ex:
        got = list(ex.map(D.file_digest, files * 8))   # one shared buffer: 3 of 32 wrong
    assert got == [_xxh3(p) for p in files * 8]


def test_xxhsum_prints_the_same_digest(tmp_path):
    """The way docs/data-safety.md tells a user to check a digest."""
    if shutil.which("xxhsum") is None:
        pytest.skip("xxhsum not installed (Debian package xxhash)")
    p = tmp_path / "sweep.parquet"
    p.write_bytes(os.urandom(100_000))
    out = subprocess.run(["xxhsum", "-H2", str(p)], capture_output=True, text=True, check=True)
    assert out.stdout.split()[0] == D.hex_of(D.file_digest(p))


def test_a_cached_sha256_digest_is_kept_while_the_content_is_the_same(tmp_path, monkeypatch):
    """State.file_digest on the previous release's cache: an unchanged file is not read; a
    touched one is read once (SHA-256 and XXH3 over the same bytes) and keeps its SHA-256
    digest; a changed one gets the XXH3 digest."""
    p = tmp_path / "rec.parquet"
    p.write_bytes(b"recording" * 1000)
    st = p.stat()
    (tmp_path / ".thermocal-state.json").write_text(json.dumps(
        {"units": {}, "files": {str(p): [st.st_size, st.st_mtime_ns, _sha256(p)]}}))
    state = State(tmp_path, "ingest")
    reads = []
    real_read = D._read
    monkeypatch.setattr(D, "_read", lambda path, hs: (reads.append(len(hs)),
                                                      real_read(path, hs))[1])
    assert state.file_digest(p) == _sha256(p) and reads == []          # not read
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))            # touched
    assert state.file_digest(p) == _sha256(p) and reads == [2]          # one read, both hashes
    assert state.data["files"][str(p)][1] == st.st_mtime_ns + 10**9
    assert state.file_digest(p) == _sha256(p) and reads == [2]          # cached again
    p.write_bytes(b"another recording")                                 # changed
    assert state.file_digest(p) == _xxh3(p) and reads == [2, 2]
    p.write_bytes(b"changed again")                                     # an XXH3 entry:
    assert state.file_digest(p) == _xxh3(p) and reads == [2, 2, 1]      # XXH3 only


@pytest.mark.parametrize("how", ["in place", "renamed over"])
def test_another_file_with_the_same_size_and_times_is_hashed_again(tmp_path, how):
    """A different recording copied over a cached one with its size and modification time
    kept (cp -p overwrites in place, rsync -t renames a new file over it, an archive's
    whole-second times) is not taken for the cached one: the entry holds the inode and
    the change time too, and the file is hashed again."""
    p = tmp_path / "rec.csv"
    p.write_bytes(b"1,2,3\n" * 1000)
    state = State(tmp_path, "ingest")
    first = state.file_digest(p)
    st = p.stat()
    other = b"4,5,6\n" * 1000                       # another recording of the same size
    if how == "in place":
        p.write_bytes(other)
    else:
        q = tmp_path / "rec.csv.tmp"
        q.write_bytes(other)
        os.replace(q, p)
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns))  # the times kept
    assert p.stat().st_size == st.st_size and p.stat().st_mtime_ns == st.st_mtime_ns
    assert state.file_digest(p) == _xxh3(p) != first
    assert state.file_digest(p) == _xxh3(p)            # and cached again


# ---------------------------------------------------------------- a project of the previous release
def _previous_release(dest: Path) -> Path:
    """The package at revision PREVIOUS, unpacked as ``dest/thermocal`` (git archive)."""
    try:
        tar = subprocess.run(["git", "-C", str(REPO), "archive", PREVIOUS],
                             capture_output=True, check=True, timeout=120).stdout
    except (OSError, subprocess.SubprocessError) as exc:
        pytest.skip(f"the previous release ({PREVIOUS}) is not in this checkout's git "
                    f"history: {exc}")
    with tarfile.open(fileobj=io.BytesIO(tar)) as t:
        t.extractall(dest / "thermocal", filter="data")
    return dest


def _outputs(out: Path) -> dict:
    """{relative path: bytes} of the per-unit outputs (the state files and the stage-wide
    summaries that count what a run did are compared by their content below)."""
    skip = {".thermocal-state.json", "fleet_summary.json"}
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*"))
            if p.is_file() and p.name not in skip and "fleet/" not in str(p.relative_to(out))}


def _states(out: Path) -> dict:
    return {s: json.loads((out / d / ".thermocal-state.json").read_text())
            for s, d in STAGE_DIRS.items()}


@pytest.fixture(scope="module")
def old_project(tmp_path_factory):
    """Two units calibrated by the previous release's own code (in a subprocess)."""
    root = tmp_path_factory.mktemp("old_release")
    old = _previous_release(root / "old")
    proj = root / "proj"
    for i, u in enumerate(("U1", "U2")):
        df, _ = simulate_unit({"unit_id": u, **SHORT}, seed=i + 1)
        write_samples(df, proj / "raw" / u / "sweep.parquet")
    (proj / "p.yaml").write_text("report: {units: none, fleet: false}\n")
    code = ("import sys; from thermocal.pipeline.cli import main; "
            "sys.exit(main(['calibrate', 'raw', '-o', 'out', '--params', 'p.yaml', "
            "'--workers', '1']))")
    env = {**os.environ, "PYTHONPATH": str(old)}
    r = subprocess.run([sys.executable, "-c", code], cwd=proj, env=env, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    return proj


def test_a_project_of_the_previous_release_is_up_to_date_after_upgrading(
        old_project, tmp_path, monkeypatch, capsys):
    proj = tmp_path / "proj"
    shutil.copytree(old_project, proj)            # copytree keeps the files' mtimes
    monkeypatch.chdir(proj)
    out = proj / "out"
    before, states = _outputs(out), _states(out)
    man = json.loads((out / "samples" / "U1.json").read_text())
    rec = Path("raw/U1/sweep.parquet")
    assert man["inputs"] == [{"path": str(rec), "sha256": _sha256(rec)}]   # the old format
    assert states["ingest"]["files"][str(rec)][2] == _sha256(rec)
    store_before = pd.read_csv(out / "fleet.csv")
    assert "inputs_sha256" in store_before.columns

    def calibrate() -> str:
        capsys.readouterr()
        assert main(["calibrate", "raw", "-o", "out", "--params", "p.yaml",
                     "--workers", "1"]) == 0
        return capsys.readouterr().out

    # 1. upgraded, nothing changed: nothing recomputed, every output byte for byte
    text = calibrate()
    for stage in ("ingest", "fit", "validate", "export"):
        assert f"{stage}: 0 computed, 2 up to date" in text, text
    assert "fleet: 0 new row(s), 0 updated" in text, text
    assert _outputs(out) == before
    for s, st in _states(out).items():
        assert st["units"] == states[s]["units"] and st["files"] == states[s]["files"], s

    # 2. a recording touched (copied without its times, checked out again): read once,
    #    its SHA-256 is the one cached, nothing recomputed, the cache has the new time
    os.utime(rec, ns=(rec.stat().st_atime_ns, rec.stat().st_mtime_ns + 5 * 10**9))
    text = calibrate()
    assert "ingest: 0 computed, 2 up to date" in text and "fit: 0 computed" in text, text
    assert _outputs(out) == before
    entry = _states(out)["ingest"]["files"][str(rec)]
    st = rec.stat()
    assert entry == [st.st_size, st.st_mtime_ns, _sha256(rec), st.st_ino, st.st_ctime_ns]

    # 3. a recording changed: that unit only is recomputed, keyed by its XXH3 digest
    df, _ = simulate_unit({"unit_id": "U2", **SHORT}, seed=2)
    rec2 = Path("raw/U2/sweep.parquet")
    write_samples(df.assign(gyro_y=df["gyro_y"] + 1e-4), rec2)
    text = calibrate()
    for stage in ("ingest", "fit", "validate", "export"):
        assert f"{stage}: 1 computed, 1 up to date" in text, text
    assert "fleet: 1 new row(s), 0 updated" in text, text
    after = _outputs(out)
    assert {k for k in after if after[k] != before.get(k)} >= {"cal/U2.json",
                                                                "samples/U2.json"}
    assert all(after[k] == v for k, v in before.items() if "U2" not in k and "U1" in k)
    man2 = json.loads((out / "samples" / "U2.json").read_text())
    assert man2["inputs"] == [{"path": str(rec2), "digest": _xxh3(rec2)}]
    cal2 = json.loads((out / "cal" / "U2.json").read_text())
    assert cal2["provenance"]["inputs"] == man2["inputs"]
    cal1 = json.loads((out / "cal" / "U1.json").read_text())
    assert cal1["provenance"]["inputs"] == man["inputs"]
    # the store: the old run's row as it was, the new run's digest named as what it is
    store = pd.read_csv(out / "fleet.csv")
    assert len(store) == 3
    old_rows = store[store["inputs_sha256"].notna()]
    assert len(old_rows) == 2 and old_rows["inputs_digest"].isna().all()
    new_row = store[store["inputs_digest"].notna()]
    assert new_row["inputs_digest"].tolist() == [_xxh3(rec2)]

    # 4. the stage commands (dvc repro's way) agree: nothing left to do
    for stage in ("ingest", "fit", "validate", "export"):
        capsys.readouterr()
        assert main(["stage", stage, "--raw", "raw", "--out", "out",
                     "--params", "p.yaml"]) == 0
        assert f"{stage}: 0 computed, 2 up to date" in capsys.readouterr().out
