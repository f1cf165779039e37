"""The validate stage's result files (out/validate/<run>.json) are read by one reader with one
rule: absent is None, unreadable (damaged, not a JSON object) is one line naming the file
and what to do, and costs that run only — its verdict is never guessed from the fit's QC."""
import json

import pandas as pd
import pytest

from thermocal.acquisition.samples import write_samples
from thermocal.acquisition.sim.simulator import simulate_unit
from thermocal.pipeline.cli import main
from thermocal.pipeline.stages import (Layout, metrics_table, report_units, run_info,
                                       validation_of)

SHORT = {"duration_s": 3000.0, "rate_hz": 10.0}
DAMAGED = ("{\"pass\": tru", "[1, 2]", "")


@pytest.mark.parametrize("text", DAMAGED)
def test_a_damaged_validate_file_is_one_line_naming_it(tmp_path, text):
    lay = Layout(tmp_path / "raw", tmp_path / "val", tmp_path / "out")
    lay.validate.mkdir(parents=True)
    assert validation_of(lay, "U1") is None                   # absent: no verdict
    (lay.validate / "U1.json").write_text(json.dumps({"pass": False, "reasons": ["x"]}))
    assert validation_of(lay, "U1") == {"pass": False, "reasons": ["x"]}
    (lay.validate / "U1.json").write_text(text)
    with pytest.raises(ValueError) as err:
        validation_of(lay, "U1")
    msg = str(err.value)
    assert msg.startswith(f"{lay.validate / 'U1.json'}: unreadable validation results (")
    assert msg.endswith("re-run the validate stage with --force") and "\n" not in msg


def test_each_reader_costs_the_damaged_run_only(tmp_path):
    lay = Layout(tmp_path / "raw", tmp_path / "val", tmp_path / "out")
    lay.cal.mkdir(parents=True)
    lay.validate.mkdir(parents=True)
    for u in ("U1", "U2"):           # both pass the fit's QC; U1's validation failed
        (lay.cal / f"{u}.json").write_text(json.dumps({"unit_id": u, "qc": {"pass": True}}))
    (lay.validate / "U2.json").write_text(json.dumps({"pass": True, "self": {"n_holds": 3}}))
    (lay.validate / "U1.json").write_text('{"pass": false, "reasons": ["heading')   # cut off
    # run_info (export, fleet report): the run's error, not the fit's verdict
    with pytest.raises(ValueError, match="U1.json: unreadable validation results"):
        run_info(lay, "U1")
    assert run_info(lay, "U2")["pass"] is True
    # metrics.json: the other units, and the damaged file's line
    said: list = []
    table = metrics_table(lay, said)
    assert list(table["units"]) == ["U2"] and table["n_pass"] == 1
    assert len(said) == 1 and "U1.json: unreadable validation results" in said[0]
    # report.units failed: worth a look
    assert report_units(lay, ["U1", "U2"], "failed")[0] == {"U1"}


def test_calibrate_with_a_damaged_validate_file_names_it_and_keeps_the_others(tmp_path,
                                                                             capsys):
    """End to end: the fleet stage adds no row for the run whose verdict it cannot read and
    names its file; the validate stage's metrics table keeps the other run."""
    raw = tmp_path / "raw"
    for k, u in enumerate(("Q1", "Q2")):
        df, _ = simulate_unit({"unit_id": u, **SHORT}, seed=30 + k)
        write_samples(df, raw / u / "sweep.parquet")
    out = tmp_path / "out"
    (tmp_path / "p.yaml").write_text("report: {units: none, fleet: false}\n")
    args = ["--params", str(tmp_path / "p.yaml"), "--workers", "1"]
    main(["calibrate", str(raw), "-o", str(out), *args])
    capsys.readouterr()
    good = json.loads((out / "metrics" / "Q2.json").read_text())
    before = pd.read_csv(out / "fleet.csv")
    damaged = out / "validate" / "Q1.json"
    damaged.write_text(damaged.read_text()[:40])
    code = main(["stage", "fleet", "--raw", str(raw), "--out", str(out), *args])
    said = capsys.readouterr()
    text = said.out + said.err
    assert code != 0 or "Q1" in text
    assert f"{damaged}: unreadable validation results" in text, text
    assert "Traceback" not in text
    summary = json.loads((out / "fleet_summary.json").read_text())
    assert "unreadable validation results" in summary["unit_errors"]["Q1"]
    fleet = pd.read_csv(out / "fleet.csv")        # Q1's row of the first run, untouched
    assert fleet[fleet.unit_id == "Q1"].equals(before[before.unit_id == "Q1"])
    assert summary["rows_added"] == 0
    main(["stage", "validate", "--raw", str(raw), "--out", str(out), *args])
    text = "".join(capsys.readouterr())
    assert f"{damaged}: unreadable validation results" in text
    assert json.loads((out / "metrics" / "Q2.json").read_text()) == good


def test_a_run_whose_validation_failed_is_neither_exported_nor_counted_as_passing(tmp_path,
                                                                                  capsys):
    """End to end: a unit's validation recording is truncated, so its validate stage fails.
    Its verdict is unknown — the fit's QC is not it, nor a validate file of an earlier run —
    so it gets no export and no fleet row, and the other unit is exported and stored as
    usual; once the recording is mended, the next run exports and stores it."""
    raw, val = tmp_path / "raw", tmp_path / "val"
    for k, u in enumerate(("Q1", "Q2")):
        df, _ = simulate_unit({"unit_id": u, **SHORT}, seed=30 + k)
        write_samples(df, raw / u / "sweep.parquet")
    out = tmp_path / "out"
    (tmp_path / "p.yaml").write_text("report: {units: none, fleet: false}\n")
    args = ["-o", str(out), "--validation", str(val), "--params", str(tmp_path / "p.yaml"),
            "--workers", "1"]
    (val / "Q1").mkdir(parents=True)
    check = val / "Q1" / "check.parquet"
    check.write_bytes((raw / "Q1" / "sweep.parquet").read_bytes()[:5000])   # truncated
    assert main(["calibrate", str(raw), *args]) == 1
    text = "".join(capsys.readouterr())
    assert f"{check}: cannot read as parquet" in text and "Traceback" not in text
    assert "export: 1 computed, 0 up to date, 1 failed" in text, text
    assert "1/1 units pass" in text, text                      # Q2 only
    assert not (out / "tables" / "Q1.csv").exists() and (out / "tables" / "Q2.csv").exists()
    assert set(pd.read_csv(out / "fleet.csv")["unit_id"]) == {"Q2"}
    summary = json.loads((out / "fleet_summary.json").read_text())
    assert summary["unit_errors"]["Q1"].startswith("validate: ")
    # a validate file of an earlier run does not stand in for the failed one
    (out / "validate" / "Q1.json").write_text(json.dumps({"pass": True, "reasons": []}))
    assert main(["stage", "export", "--raw", str(raw), "--out", str(out), "--validation",
                 str(val), "--params", str(tmp_path / "p.yaml")]) == 1
    assert not (out / "tables" / "Q1.csv").exists()
    capsys.readouterr()
    # mended: exported and stored
    check.write_bytes((raw / "Q1" / "sweep.parquet").read_bytes())
    assert main(["calibrate", str(raw), *args]) == 0
    assert (out / "tables" / "Q1.csv").exists()
    assert set(pd.read_csv(out / "fleet.csv")["unit_id"]) == {"Q1", "Q2"}
