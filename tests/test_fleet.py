"""Fleet parameter store, drift studies and scale-out on a Dask LocalCluster."""
import json

import numpy as np
import pandas as pd
import pytest

from thermocal.acquisition.samples import write_samples
from thermocal.acquisition.sim.simulator import simulate_unit
from thermocal.pipeline.cli import main
from thermocal.pipeline.commands import fit_files
from thermocal.pipeline.config import load_params
from thermocal.pipeline.fleet import FleetStore, drift_study, flatten_calibration, run_id_of
from thermocal.pipeline.parallel import run_units

SMALL = {"duration_s": 3000.0, "rate_hz": 10.0}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Unit D1: run A, run B with +2 µT hard-iron drift on mag x, run C without drift."""
    d = tmp_path_factory.mktemp("runs")
    params = load_params(None)
    cals, paths = {}, {}
    for name, run, shift in (("A", 0, 0.0), ("B", 1, 2.0), ("C", 2, 0.0)):
        df, _ = simulate_unit({"unit_id": "D1", **SMALL}, seed=21, run=run)
        df["mag_x"] += shift
        p = write_samples(df, d / name / "sweep.parquet")
        cal = fit_files([p], params)
        cal.provenance["created_utc"] = f"2026-0{run + 1}-15T10:00:00+00:00"
        cals[name], paths[name] = cal, p
    return cals, paths, d


def test_store_rows_are_idempotent_flat_and_exportable(runs, tmp_path):
    cals, _, _ = runs
    store = FleetStore(tmp_path / "fleet")
    rows = [flatten_calibration(c.to_dict()) for c in cals.values()]
    assert store.append(rows) == 3
    assert store.append(rows) == 0                       # same inputs: nothing added
    assert store.append(rows[:1] + rows[:1]) == 0
    df = store.read()
    assert len(df) == 3 and df["run_id"].is_unique
    # partitioned by calibration month, hive style (the date stays a column)
    assert sorted(p.parent.name for p in store.files()) == \
        ["month=2026-01", "month=2026-02", "month=2026-03"]
    assert sorted(df["date"]) == ["2026-01-15", "2026-02-15", "2026-03-15"]
    # stable column names whatever polynomial order was chosen (padded to cubic)
    for col in ("gyro_bias_c0_x", "gyro_bias_c3_z", "gyro_bias_se_c1_y", "accel_bias_c2_y",
                "accel_m_xy", "mag_offset_c0_x", "mag_offset_c3_z", "mag_m_zx",
                "mag_field_ut", "pass", "reasons", "software_version", "time_utc"):
        assert col in df.columns, col
    assert df["unit_id"].eq("D1").all()
    n = store.export_csv(tmp_path / "fleet.csv")
    csv = pd.read_csv(tmp_path / "fleet.csv")
    assert n == 3 and "calibration_json" not in csv.columns
    assert list(csv.columns[:3]) == ["unit_id", "run_id", "time_utc"]


def test_changed_metrics_replace_the_run_not_duplicate(runs, tmp_path):
    cals, _, _ = runs
    store = FleetStore(tmp_path / "fleet", partition="batch")
    d = cals["A"].to_dict()
    store.append([flatten_calibration(d, {"pass": True, "reasons": []}, batch="lot7")])
    store.append([flatten_calibration(d, {"pass": False, "reasons": ["too noisy"]},
                                      batch="lot7")])
    df = store.read()
    assert len(df) == 1 and not df["pass"].iloc[0] and df["reasons"].iloc[0] == "too noisy"
    assert [p.parent.name for p in store.files()] == ["batch=lot7"]
    assert run_id_of(d) == df["run_id"].iloc[0]


def test_drift_parameter_changes_and_cross_apply(runs, tmp_path):
    cals, paths, base = runs
    store = FleetStore(tmp_path / "fleet")
    store.append([flatten_calibration(cals[k].to_dict()) for k in "ABC"])
    doc = drift_study(store, "D1", bases=[base])
    assert [r["time"][:7] for r in doc["runs"]] == ["2026-01", "2026-02", "2026-03"]
    par = {p["name"]: p for p in doc["parameters"]}
    mx = par["mag_offset_c0_x"]
    assert mx["values"][1] - mx["values"][0] == pytest.approx(2.0, abs=0.2)
    assert abs(mx["change"]) < 0.2                  # run C is back where A was
    assert mx["change_sigma"] > 0
    gx = par["gyro_bias_c0_x"]
    assert gx["z"] is not None and abs(gx["z"]) < 6   # no gyro drift: change within noise
    ca = {(r["cal_run"], r["data_run"]): r for r in doc["cross_apply"]}
    ids = [r["run_id"] for r in doc["runs"]]
    assert len(ca) == 6
    drifted = ca[(ids[0], ids[1])]["heading_rms_deg"]    # A's cal on B's data
    steady = ca[(ids[0], ids[2])]["heading_rms_deg"]     # A's cal on C's data
    assert drifted > 1.0 and steady < 0.5 and drifted > 5 * steady
    assert ca[(ids[0], ids[2])]["gyro_bias_rms_dps"] < 0.05
    # fleet-wide form and the CLI
    fleet = drift_study(store, None, cross_apply=False)
    assert fleet["n_units_with_runs"] == 1 and fleet["units"][0]["cross_apply"] == []
    out = tmp_path / "drift.json"
    assert main(["drift", str(store.root), "--unit", "D1", "-o", str(out),
                 "--base", str(base)]) == 0
    assert json.loads(out.read_text())["format"] == "thermocal.drift"


def _square(x):
    if x == 3:
        raise ValueError("unit 3: no static holds; record longer holds")
    return x * x


def test_parallel_reports_failures_and_completes_the_rest():
    res, failed = run_units(_square, range(6), workers=2)
    assert res == {0: 0, 1: 1, 2: 4, 4: 16, 5: 25}
    assert failed == {3: "unit 3: no static holds; record longer holds"}
    res1, failed1 = run_units(_square, range(6), workers=1)
    assert res1 == res and failed1 == failed


@pytest.fixture(scope="module")
def cluster():
    distributed = pytest.importorskip("distributed")
    c = distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                 dashboard_address=None)
    yield c
    c.close()


def test_dask_cluster_runs_the_fleet_and_skips_a_failing_unit(cluster, tmp_path, capsys):
    res, failed = run_units(_square, range(5), scheduler=cluster.scheduler_address)
    assert res == {0: 0, 1: 1, 2: 4, 4: 16} and list(failed) == [3]
    raw = tmp_path / "data" / "raw"
    for k, uid in enumerate(("G1", "G2")):
        df, _ = simulate_unit({"unit_id": uid, **SMALL}, seed=30 + k)
        write_samples(df, raw / uid / "sweep.parquet")
    bad, _ = simulate_unit({"unit_id": "BAD", "duration_s": 30.0, "rate_hz": 10.0}, seed=3)
    write_samples(bad, raw / "BAD" / "sweep.parquet")
    out = tmp_path / "out"
    params = tmp_path / "params.yaml"
    params.write_text("report: {fleet: false}\n")      # keep the test fast
    args = ["--raw", str(raw), "--out", str(out), "--validation", str(tmp_path / "none"),
            "--scheduler", cluster.scheduler_address, "--params", str(params)]
    assert main(["stage", "ingest", *args]) == 0
    capsys.readouterr()
    assert main(["stage", "fit", *args]) == 1                 # a unit failed: non-zero
    text = capsys.readouterr().out
    assert "error: unit BAD:" in text and "static samples" in text
    assert sorted(p.name for p in (out / "cal").glob("[!.]*.json")) == ["G1.json", "G2.json"]
    assert main(["stage", "fit", *args, "--keep-going"]) == 0
    assert main(["stage", "fleet", *args]) == 1                # the fleet says some failed
    s = json.loads((out / "fleet_summary.json").read_text())
    assert s["n_units"] == 2 and "BAD" in s["unit_errors"]
    assert np.isfinite(pd.read_csv(out / "fleet.csv")["gyro_bias_c0_x"]).all()


def test_fleet_cli_add_show_export(runs, tmp_path, capsys):
    cals, _, _ = runs
    files = []
    for k in "AB":
        p = tmp_path / f"{k}.json"
        p.write_text(json.dumps(cals[k].to_dict()))
        files.append(str(p))
    store = str(tmp_path / "fleet")
    assert main(["fleet", "add", store, *files, "--batch", "lot1"]) == 0
    assert "2 new row(s)" in capsys.readouterr().out
    assert main(["fleet", "add", store, *files, "--batch", "lot1"]) == 0
    assert "0 new row(s), 0 updated, 2 already stored" in capsys.readouterr().out
    assert main(["fleet", "show", store]) == 0
    assert "D1" in capsys.readouterr().out
    assert main(["fleet", "export", store, "-o", str(tmp_path / "f.csv")]) == 0
    assert set(pd.read_csv(tmp_path / "f.csv")["batch"]) == {"lot1"}
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    assert main(["fleet", "add", store, str(bad)]) == 2
    assert "not a thermocal calibration" in capsys.readouterr().err


def test_cross_apply_never_uses_another_runs_recording(runs, tmp_path):
    import copy
    import shutil

    cals, paths, _ = runs
    rows = []
    for k in "AB":
        d = copy.deepcopy(cals[k].to_dict())
        dst = tmp_path / k / "sweep.parquet"
        dst.parent.mkdir()
        shutil.copy(paths[k], dst)
        d["provenance"]["inputs"][0]["path"] = str(dst)
        rows.append(flatten_calibration(d))
    shutil.copy(paths["C"], tmp_path / "B" / "sweep.parquet")   # B's file replaced by a newer run
    store = FleetStore(tmp_path / "fleet")
    store.append(rows)
    doc = drift_study(store, "D1")
    ids = [r["run_id"] for r in doc["runs"]]
    assert [(r["cal_run"], r["data_run"]) for r in doc["cross_apply"]] == [(ids[1], ids[0])]
    assert ids[1] in doc["cross_apply_note"] and "SHA-256" in doc["cross_apply_note"]


# ---------------------------------------------------------------- store at scale (issue 14)
def _rows(n, prefix="U", date="2026-05-01", start=0):
    """Minimal store rows: key, time, pass and one parameter."""
    rows = []
    for i in range(start, start + n):
        r = {"unit_id": f"{prefix}{i:05d}", "run_id": f"r{i:015d}",
             "time_utc": f"{date}T10:00:00+00:00", "date": date, "batch": "",
             "pass": i % 7 != 0, "reasons": "" if i % 7 else "gyro: residual",
             "gyro_bias_c0_x": 1e-3 * i, "calibration_json": "{}"}
        r["content_sha256"] = f"{hash((r['unit_id'], r['run_id'])) & (2**64 - 1):016x}"
        rows.append(r)
    return rows


def test_key_index_has_files_only_for_shards_holding_keys(tmp_path):
    """A new store writes the index shards its units fall in, not all 256 (each a Parquet
    file: 1.5 s for a new store); a lost shard file makes the index rebuild."""
    from thermocal.pipeline.fleet import _bucket

    store = FleetStore(tmp_path / "fleet")
    rows = _rows(5)
    assert store.append(rows) == 5
    shards = sorted(p.name for p in (store.root / "_index").glob("*.keys"))
    assert shards == sorted({f"b{_bucket(r['unit_id']):03d}.keys" for r in rows})
    assert store.append(_rows(3, start=5)) == 3 and store.n_units() == 8
    (store.root / "_index" / shards[0]).unlink()
    assert FleetStore(store.root).append(rows) == 0          # known from the part files
    assert len(store.read(columns=["unit_id"])) == 8


def _append_many(root, prefix, n, batch):
    store = FleetStore(root)
    for k in range(0, n, batch):
        store.append(_rows(batch, prefix=prefix, start=k))


def test_concurrent_writers_lose_nothing(tmp_path):
    """Two processes adding at once (one unit at a time) under the store's lock."""
    import multiprocessing as mp

    root = tmp_path / "fleet"
    FleetStore(root).append(_rows(2000, prefix="S"))          # a store that is not empty
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_append_many, args=(root, p, 40, 1)) for p in ("A", "B")]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
        assert p.exitcode == 0
    store = FleetStore(root)
    df = store.read(columns=["pass"])
    assert len(df) == 2080 and not df.duplicated(["unit_id", "run_id"]).any()
    assert store.n_units() == 2080
    # partition compaction kept the file count bounded although 80 files were added
    assert len(store.files()) <= 9
    assert len(store.unit_runs("A00039")) == 1 and len(store.unit_runs("B00000")) == 1


def test_unit_runs_index_rebuilds_and_show_one_unit(runs, tmp_path, capsys):
    cals, _, _ = runs
    store = FleetStore(tmp_path / "fleet")
    store.append([flatten_calibration(c.to_dict()) for c in cals.values()])
    store.append(_rows(50))
    assert list(store.unit_runs("D1")["unit_id"]) == ["D1"] * 3
    # only the columns asked for, even without the key columns
    assert list(store.unit_runs("D1", columns=["pass"]).columns) == ["pass"]
    assert len(store.unit_runs("D1", columns=["pass"])) == 3
    # the index is derived data: deleted or stale, it is rebuilt from the part files
    import shutil
    shutil.rmtree(store.root / "_index")
    assert len(FleetStore(store.root).unit_runs("D1")) == 3
    assert main(["fleet", "show", str(store.root), "D1"]) == 0
    out = capsys.readouterr().out
    assert out.count("D1") == 3 and "U00001" not in out
    assert main(["fleet", "show", str(store.root), "NOPE"]) != 0
    assert "NOPE not in the fleet store (51 units stored)" in capsys.readouterr().err
    n = store.export_csv(tmp_path / "f.csv")
    csv = pd.read_csv(tmp_path / "f.csv")
    assert n == 53 == len(csv) and "calibration_json" not in csv.columns
    assert csv["pass"].dtype == bool


def _old_layout_store(root, rows):
    """A store as written before month folders: one date=YYYY-MM-DD folder per day, the
    date in the folder name only (what that code wrote, row groups of 1,024)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    df = pd.DataFrame(rows)
    for day, grp in df.groupby("date"):
        t = pa.Table.from_pandas(grp.drop(columns="date").sort_values("unit_id")
                                 .reset_index(drop=True), preserve_index=False)
        (root / f"date={day}").mkdir(parents=True)
        pq.write_table(t, root / f"date={day}" / "part-0123456789abcdef.parquet",
                       compression="zstd", row_group_size=1024)


def test_old_day_folder_store_is_read_added_to_and_migrated(runs, tmp_path, capsys):
    cals, _, _ = runs
    root = tmp_path / "fleet"
    old = [r for d in ("2026-04-01", "2026-04-02", "2026-05-07")
           for r in _rows(30, prefix=f"O{d[-2:]}", date=d)]
    _old_layout_store(root, old)
    store = FleetStore(root)
    before = store.read()
    assert len(before) == 90 and sorted(set(before["date"])) == ["2026-04-01", "2026-04-02",
                                                                  "2026-05-07"]
    assert len(store.unit_runs("O0200003")) == 1
    # adding to an old store: the new rows go to month folders, the old rows stay readable
    assert store.append([flatten_calibration(cals["A"].to_dict())]) == 1
    assert store.append(old[:5]) == 0                          # already stored in a day folder
    store.export_csv(tmp_path / "before.csv")
    assert main(["fleet", "compact", str(root)]) == 0
    assert "rows moved from day folders into month folders" in capsys.readouterr().out
    assert sorted(p.parent.name for p in store.files()) == \
        ["month=2026-01", "month=2026-04", "month=2026-05"]
    assert not list(root.glob("date=*"))
    store.export_csv(tmp_path / "after.csv")
    a, b = pd.read_csv(tmp_path / "before.csv"), pd.read_csv(tmp_path / "after.csv")
    pd.testing.assert_frame_equal(a, b[a.columns])             # every row, every value
    assert FleetStore(root).unit_runs("O0700029")["date"].tolist() == ["2026-05-07"]
    assert FleetStore(root).n_units() == 91
    assert main(["fleet", "compact", str(root)]) == 0          # again: nothing to do
    assert "3 part files → 3" in capsys.readouterr().out


def test_single_adds_keep_each_partition_to_a_few_files(tmp_path):
    """Size-tiered compaction: 300 one-unit adds into one month leave few files, each row
    once, and one unit is still found through the index."""
    store = FleetStore(tmp_path / "fleet")
    for i in range(300):
        store.append(_rows(1, start=i))
    files = store.files()
    assert len(files) <= 9 and {f.parent.name for f in files} == {"month=2026-05"}
    df = store.read(columns=["pass"])
    assert len(df) == 300 and not df.duplicated(["unit_id", "run_id"]).any()
    assert store.unit_runs("U00123")["gyro_bias_c0_x"].tolist() == [0.123]


def test_reader_lists_again_when_a_merge_removed_a_file(tmp_path, monkeypatch):
    """A reader takes no lock: a part file merged away between listing and reading makes
    it list the files again, not fail."""
    import thermocal.pipeline.fleet as fleet

    store = FleetStore(tmp_path / "fleet")
    store.append(_rows(5))
    real, calls = fleet._read_table, []

    def vanishing(f, *a, **k):
        calls.append(f)
        if len(calls) == 1:
            raise FileNotFoundError(f)
        return real(f, *a, **k)

    monkeypatch.setattr(fleet, "_read_table", vanishing)
    assert len(store.read(columns=["pass"])) == 5 and len(calls) == 2
    calls.clear()
    assert store.export_csv(tmp_path / "f.csv") == 5 and len(calls) == 2
