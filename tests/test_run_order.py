"""A unit's runs are put in order by when they were recorded (then by run name), never
by which parallel fit finished first or by which store file a run landed in; fitting
times have sub-second resolution, so runs fitted and added one after another within
one second keep their order (the flaky-test hunt: CI failed on a seconds tie)."""
import json

from thermocal.acquisition.samples import write_samples
from thermocal.acquisition.sim.simulator import simulate_unit
from thermocal.pipeline.cli import main
from thermocal.pipeline.commands import fit_files, write_calibration
from thermocal.pipeline.config import load_params
from thermocal.pipeline.engine import Layout
from thermocal.pipeline.fleet import FleetStore, flatten_calibration, judged_run
from thermocal.pipeline.stages import runs_by_unit

SMALL = {"duration_s": 3000.0, "rate_hz": 10.0}
SAME = "2026-05-01T10:00:00+00:00"


def _cal(uid: str, created: str, n: int) -> dict:
    return {"unit_id": uid, "qc": {"pass": True},
            "provenance": {"created_utc": created, "software_version": "t",
                           "inputs": [{"path": f"r{n}.parquet", "sha256": f"{n:064x}"}]}}


def test_runs_recorded_together_are_judged_by_name_not_by_which_fit_finished_last(tmp_path):
    """Two runs of U1 recorded in the same second; run 'a' was fitted after run 'b' (the
    pool finished it last).  The judged run is the later by name ('b'), both in the
    stages (exports, fleet report) and in the fleet store."""
    lay = Layout(tmp_path / "raw", tmp_path / "val", tmp_path / "out")
    lay.cal.mkdir(parents=True)
    lay.samples.mkdir(parents=True)
    fitted = {"a": "2026-05-01T10:05:00.900000+00:00", "b": "2026-05-01T10:05:00.100000+00:00"}
    for n, (run, t) in enumerate(fitted.items()):
        (lay.cal / f"{run}.json").write_text(json.dumps(_cal("U1", t, n)))
        (lay.samples / f"{run}.json").write_text(json.dumps({"unit_id": "U1",
                                                             "recorded_utc": SAME}))
    units, bad = runs_by_unit(lay, ["a", "b"])
    assert not bad and [r["name"] for r in units["U1"]] == ["a", "b"]
    assert judged_run(units["U1"])["name"] == "b"
    store = FleetStore(tmp_path / "store")
    for n, (run, t) in enumerate(fitted.items()):          # separate adds: two part files
        store.append([flatten_calibration(_cal("U1", t, n),
                                          run={"name": run, "recorded_utc": SAME})])
    latest = store.latest()
    assert list(latest["run_name"]) == ["b"]
    assert list(store.latest(columns=["pass"])["run_name"]) == ["b"]


def test_runs_fitted_and_added_one_by_one_within_a_second_keep_their_order(tmp_path):
    """Run 1 then run 2 of one unit, each fitted and added by its own `fleet add` well
    within one second of each other: drift lists run 1 first (a seconds-resolution
    fitting time made them a tie, broken by the store's part-file names at random)."""
    params = load_params(None)
    df, _ = simulate_unit({"unit_id": "O1", **SMALL}, seed=31, run=0)
    rec = write_samples(df, tmp_path / "rec.parquet")
    cal_a = fit_files([rec], params)
    df["gyro_x"] += 1e-4                                   # a second run: other data
    rec_b = write_samples(df, tmp_path / "rec_b.parquet")
    cal_b = fit_files([rec_b], params)
    ta, tb = cal_a.provenance["created_utc"], cal_b.provenance["created_utc"]
    assert "." in ta and ta < tb                           # sub-second, in fitting order
    store = tmp_path / "store"
    for n, cal in enumerate((cal_a, cal_b)):
        p = tmp_path / f"cal{n}.json"
        write_calibration(cal, p)
        assert main(["fleet", "add", str(store), str(p)]) == 0
    out = tmp_path / "drift.json"
    assert main(["drift", str(store), "--unit", "O1", "-o", str(out), "--no-cross-apply"]) == 0
    runs = json.loads(out.read_text())["runs"]
    assert [r["time"] for r in runs] == [ta, tb]


def test_one_rule_judges_a_unit_in_the_exports_and_the_store():
    """judged_run: the latest passing run, else the latest (the rule the exports, the
    fleet report and FleetStore.latest apply: the store's case in the test above)."""
    runs = [{"name": n, "pass": p} for n, p in (("a", True), ("b", False), ("c", True),
                                                 ("d", False))]
    assert judged_run(runs)["name"] == "c"
    assert judged_run([r for r in runs if not r["pass"]])["name"] == "d"
    assert judged_run([]) is None
