"""`thermocal fetch URL -o FOLDER` (fsspec URLs: memory://, file://) and the stages' refusal
of URLs (issue 14 item 5)."""
import hashlib
import json
from pathlib import Path

import fsspec
import xxhash
import pytest

from thermocal.acquisition.samples import write_samples
from thermocal.acquisition.sim.simulator import simulate_unit
from thermocal.pipeline.cli import main

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"


def _sha(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()


@pytest.fixture
def memfs():
    fs = fsspec.filesystem("memory")
    yield fs
    fs.rm("/fetchtest", recursive=True) if fs.exists("/fetchtest") else None


def test_fetch_from_memory_url_then_calibrate(memfs, tmp_path, capsys):
    df, _ = simulate_unit({"unit_id": "M1", "duration_s": 3000.0, "rate_hz": 10.0}, seed=5)
    local = write_samples(df, tmp_path / "src" / "sweep.parquet")
    blob = local.read_bytes()
    memfs.pipe({"/fetchtest/raw/M1/sweep.parquet": blob,
                "/fetchtest/raw/M1/notes.txt": b"chamber 2\n",
                "/fetchtest/raw/.hidden": b"x"})
    raw = tmp_path / "raw"
    assert main(["fetch", "memory://fetchtest/raw", "-o", str(raw)]) == 0
    assert "2 file(s) fetched" in capsys.readouterr().out
    assert (raw / "M1" / "sweep.parquet").read_bytes() == blob
    assert not (raw / ".hidden").exists()
    man = json.loads((raw / ".thermocal-fetch.json").read_text())["fetches"]
    assert [m["url"] for m in man] == ["memory://fetchtest/raw"]
    assert {f["path"]: f["sha256"] for f in man[0]["files"]}["M1/sweep.parquet"] == _sha(blob)
    # again: nothing copied, the second fetch recorded beside the first
    assert main(["fetch", "memory://fetchtest/raw", "-o", str(raw)]) == 0
    assert "0 file(s) fetched" in capsys.readouterr().out
    man = json.loads((raw / ".thermocal-fetch.json").read_text())["fetches"]
    assert len(man) == 2 and not any(f["fetched"] for f in man[1]["files"])
    # a local file with other content is never replaced; nothing else is written either
    (raw / "M1" / "notes.txt").write_text("edited here\n")
    memfs.pipe("/fetchtest/raw/M2/sweep.parquet", blob)
    assert main(["fetch", "memory://fetchtest/raw", "-o", str(raw)]) == 2
    err = capsys.readouterr().err
    assert "notes.txt: exists with other content" in err and "Traceback" not in err
    assert (raw / "M1" / "notes.txt").read_text() == "edited here\n"
    assert not (raw / "M2").exists()
    # the copy calibrates like any folder; the provenance has the digest of the remote
    # file's bytes (XXH3-128, as `xxhsum -H2` prints it), the fetch record their SHA-256
    params = tmp_path / "params.yaml"
    params.write_text("report: {fleet: false, units: none}\n")
    (raw / "M1" / "notes.txt").unlink()
    out = tmp_path / "out"
    assert main(["calibrate", str(raw), "-o", str(out), "--params", str(params),
                 "--validation", str(tmp_path / "none"), "--workers", "1"]) == 0
    cal = json.loads((out / "cal" / "M1.json").read_text())
    assert cal["provenance"]["inputs"] == [
        {"path": str(raw / "M1" / "sweep.parquet"),
         "digest": "xxh3_128:" + xxhash.xxh3_128(blob).hexdigest()}]


@pytest.mark.skipif(not (REAL / "imu_six_position").is_dir(), reason="real data not present")
def test_fetch_file_url_of_the_real_recordings(tmp_path, capsys):
    src = REAL / "imu_six_position"
    assert main(["fetch", src.as_uri(), "-o", str(tmp_path / "copy")]) == 0
    for f in src.iterdir():
        if f.is_file() and not f.name.startswith("."):
            assert (tmp_path / "copy" / f.name).read_bytes() == f.read_bytes()


def test_bad_urls_get_one_line(tmp_path, capsys):
    assert main(["fetch", "memory://fetchtest/nothing-here", "-o", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "memory://fetchtest/nothing-here: not found" in err and "Traceback" not in err
    assert not (tmp_path / "x").exists()
    assert main(["fetch", "nosuchproto://bucket/raw", "-o", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "nosuchproto://bucket/raw" in err


def test_stages_refuse_urls_with_what_to_do(capsys):
    with pytest.raises(SystemExit) as e:
        main(["calibrate", "s3://bucket/raw", "-o", "out"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "s3://bucket/raw: a URL" in err and "thermocal fetch s3://bucket/raw" in err
    with pytest.raises(SystemExit):
        main(["stage", "fit", "--out", "memory://out"])
    assert "memory://out: a URL" in capsys.readouterr().err
