"""Reports: per-unit (HTML + PDF), fleet and drift, rendered for simulated units and
opened in headless Chromium (every image loaded, no console errors, screenshot not blank).

Chromium is Debian's ``chromium`` package (``.ci/run`` installs it).  Without it
the browser tests skip, except on CI (``CI=true``) where they fail.
"""
from __future__ import annotations

import base64
import json
import os
import re
import shutil
import subprocess
import tempfile
from pathlib import Path
from xml.etree import ElementTree

import numpy as np
import pytest

from thermocal.acquisition.samples import write_samples
from thermocal.acquisition.sim.simulator import simulate_unit
from thermocal.models.calibration import Calibration, fit_unit
from thermocal.pipeline.config import load_params
from thermocal.pipeline.report_data import drift_report_data, fleet_report_data
from thermocal.pipeline.unit_diagnostics import unit_report_data
from thermocal.reports.drift_report import write_drift_report
from thermocal.reports.fleet_report import write_fleet_report
from thermocal.reports.unit_report import write_unit_report

# short, fast sweeps: hair dryer to ~57 °C then freezer, 10 min at 25 Hz
SHORT = {"duration_s": 600.0, "rate_hz": 25.0,
         "thermal": {"dryer_s": 200.0, "dryer_tau_s": 50.0, "freezer_tau_s": 200.0}}
CHROME_FLAGS = ["--no-sandbox", "--headless", "--disable-gpu", "--disable-quic", "--no-first-run",
                "--disable-background-networking", "--disable-component-update",
                "--disable-sync", "--hide-scrollbars", "--enable-logging=stderr", "--v=0",
                "--host-resolver-rules=MAP * ~NOTFOUND"]   # offline: any network fetch fails
ON_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")

# Injected at the top of <head> of a copy of the report: records script errors,
# failed resource loads and console.error/warn, then, on load, every image's
# naturalWidth, into <pre id="__probe"> (read back with --dump-dom).
PROBE = """<script>
window.__probe = {errors: [], actions: {}};
window.addEventListener("error", function (e) {
  var t = e.target || {};
  window.__probe.errors.push(e.message ? ("script: " + e.message)
                             : ("resource: " + (t.src || t.href || t.tagName)));
}, true);
["error", "warn"].forEach(function (k) {
  var f = console[k];
  console[k] = function () {
    window.__probe.errors.push("console." + k + ": " + Array.prototype.join.call(arguments, " "));
    return f.apply(console, arguments);
  };
});
window.addEventListener("load", function () {
  try { %ACTIONS% } catch (e) { window.__probe.errors.push("probe: " + e); }
  var imgs = Array.prototype.map.call(document.images, function (i) {
    return {w: i.naturalWidth, h: i.naturalHeight, alt: i.alt, complete: i.complete};
  });
  var pre = document.createElement("pre");
  pre.id = "__probe";
  pre.textContent = JSON.stringify({images: imgs, errors: window.__probe.errors,
                                    actions: window.__probe.actions});
  document.body.appendChild(pre);
});
</script>"""

# Click a sortable table's first header twice; record the first column after each click.
SORT_ACTION = """
var th = document.querySelector("table#%ID% thead th");
var col = function () { return Array.prototype.map.call(
  document.querySelectorAll("table#%ID% tbody tr td:first-child"),
  function (c) { return c.textContent.trim(); }); };
window.__probe.actions.before = col();
th.click(); window.__probe.actions.asc = col();
th.click(); window.__probe.actions.desc = col();
"""


def chromium() -> str:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe:
        return exe
    msg = ("chromium not found: install Debian's 'chromium' package "
           "(apt-get install -y chromium; .ci/run does this)")
    if ON_CI:
        pytest.fail(msg + " — required on CI")
    pytest.skip(msg)


def open_in_browser(html_path: Path, tmp: Path, actions: str = "",
                    size: tuple[int, int] = (1280, 2400)) -> dict:
    """Load a copy of the page (with the probe) in headless Chromium; return the probe."""
    exe = chromium()
    text = html_path.read_text(encoding="utf-8")
    probed = tmp / f"probe_{html_path.name}"
    probed.write_text(text.replace("<head>", "<head>" + PROBE.replace("%ACTIONS%", actions), 1),
                      encoding="utf-8")
    shot = tmp / f"{html_path.stem}.png"
    profile = tempfile.mkdtemp(prefix="chromium-", dir=tmp)
    proc = subprocess.run(
        [exe, *CHROME_FLAGS, f"--user-data-dir={profile}", f"--window-size={size[0]},{size[1]}",
         "--virtual-time-budget=10000", f"--screenshot={shot}", "--dump-dom",
         probed.resolve().as_uri()],
        capture_output=True, text=True, timeout=120)
    m = re.search(r'<pre id="__probe">(.*?)</pre>', proc.stdout, re.S)
    assert m, f"chromium gave no probe result (rc {proc.returncode}): {proc.stderr[-2000:]}"
    import html as _html
    probe = json.loads(_html.unescape(m.group(1)))
    probe["console"] = [ln for ln in proc.stderr.splitlines() if ":CONSOLE" in ln]
    probe["screenshot"] = shot
    return probe


def assert_page_ok(probe: dict, n_images: int) -> None:
    imgs = probe["images"]
    assert len(imgs) == n_images, f"{len(imgs)} images in the DOM, {n_images} in the HTML"
    bad = [i["alt"] for i in imgs if not (i["w"] > 0 and i["h"] > 0)]
    assert not bad, f"images not loaded: {bad}"
    assert not probe["errors"], f"page errors: {probe['errors']}"
    assert not probe["console"], f"console messages: {probe['console']}"
    assert_not_blank(probe["screenshot"])


def assert_not_blank(png: Path) -> None:
    import matplotlib.image as mpimg

    assert png.exists() and png.stat().st_size > 0, "no screenshot written"
    img = mpimg.imread(png)[..., :3]
    nonwhite = np.mean(np.any(img < 0.9, axis=-1))
    assert nonwhite > 0.03, f"screenshot nearly blank ({100 * nonwhite:.1f} % non-white pixels)"
    assert img.std() > 0.05, "screenshot has (almost) one colour"


def assert_self_contained(html: str) -> int:
    """No network or file references; every image inline. Returns the number of <img>."""
    assert not re.search(r"""(?:src|href)\s*=\s*["']?\s*(?:https?:|//|file:)""", html, re.I)
    assert "@import" not in html and not re.search(r"url\(\s*['\"]?https?:", html)
    assert not re.search(r"<link[^>]+stylesheet", html, re.I)
    srcs = re.findall(r"<img[^>]*\ssrc=\"([^\"]*)\"", html)
    assert srcs and all(s.startswith("data:image/svg+xml;base64,") for s in srcs)
    for s in srcs:                        # each figure: one SVG document, nothing it fetches
        doc = base64.b64decode(s.split(",", 1)[1]).decode("utf-8")
        assert doc.startswith("<svg ") and doc.endswith("</svg>")
        ElementTree.fromstring(doc)       # well-formed XML
        assert not re.search(r"<script|<image|<foreignObject|href=|@import", doc, re.I)
    return len(srcs)


def figure_titles_ok(html: str) -> None:
    assert all(re.search(r'alt="[^"]+"', tag) for tag in re.findall(r"<img[^>]*>", html))


# Axis labels without a unit in parentheses are allowed only for these categories/counts.
UNITLESS_LABELS = {"run", "failure reason", "number of units", "data of run",
                   "calibration of run"}


def _audit_figure(chart, where: str) -> list[str]:
    """Every panel drawn: a title, axis labels with units, a legend when it shows data;
    every coordinate in the SVG finite; the same chart also draws with matplotlib (PDF)."""
    from thermocal.reports import chart as ch

    problems = []
    assert isinstance(chart, ch.Chart), f"{where}: FigureSink got {type(chart).__name__}"
    for k, p in enumerate(chart.panels):
        tag = f"{where}: panel '{p.title or '?'}'"
        if not (p.title or chart.title):
            problems.append(f"{tag} has no title")
        last_row = k >= len(chart.panels) - chart.cols
        for name, label in (("x", p.xlabel), ("y", p.ylabel)):
            if not label and name == "x" and chart.sharex and not last_row:
                continue                      # shared x axis: labelled on the bottom panel
            if not label:
                problems.append(f"{tag} has no {name} label")
            elif "(" not in label and label not in UNITLESS_LABELS:
                problems.append(f"{tag}: {name} label '{label}' states no unit")
        if p.has_data() and not p.legend():
            problems.append(f"{tag} shows data without a legend")
        for s in p.series:
            if len(s.x) != len(s.y) + (1 if s.kind == "bars" else 0):
                problems.append(f"{tag}: series '{s.label}' has {len(s.x)} x, {len(s.y)} y")
    text = ch.svg(chart)
    if re.search(r"nan|inf", re.sub(r"<text[^>]*>[^<]*</text>", "", text), re.I):
        problems.append(f"{where}: SVG has a non-finite coordinate")
    return problems


@pytest.fixture(scope="module", autouse=True)
def figure_audit():
    """Audit every figure the reports draw in this module (collected per report)."""
    import thermocal.reports.page as page

    problems: list[str] = []
    orig = page.FigureSink.add

    def add(self, chart, alt, caption=None):
        problems.extend(_audit_figure(chart, alt))
        return orig(self, chart, alt, caption)

    mp = pytest.MonkeyPatch()
    mp.setattr(page.FigureSink, "add", add)
    yield problems
    mp.undo()


# ----------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def unit(tmp_path_factory):
    """One simulated unit: sweep with a few dropped frames, its truth, calibration, report data."""
    d = tmp_path_factory.mktemp("unit")
    df, truth = simulate_unit({"unit_id": "RPT001", **SHORT}, seed=11)
    drop = np.arange(3000, 3000 + 7 * 40, 40)          # 7 isolated dropped frames
    df = df.drop(index=drop).reset_index(drop=True)
    df["recording"] = "sweep.parquet"
    params = load_params(None)
    cal = fit_unit(df.drop(columns="recording"), params)
    data = unit_report_data(cal, df, params, truth={"sweep.parquet": truth})
    return {"dir": d, "df": df, "truth": truth, "cal": cal, "data": data, "params": params,
            "n_dropped": len(drop)}


@pytest.fixture(scope="module")
def fleet():
    """Eight simulated units; a tight gyro tempco limit (0.02 °/s/°C) fails some of them."""
    params = load_params(None)
    params["thermal"]["limits"] = {"tempco": float(np.radians(0.02))}
    params["mag"]["limits"] = {"offset_max_ut": 22.0}
    cals = []
    for k in range(8):
        df, _ = simulate_unit({"unit_id": f"FL{k + 1:03d}", **SHORT}, seed=100 + k)
        cals.append((fit_unit(df, params), None))
    return cals, params


# ----------------------------------------------------------------------------- unit report
def test_unit_report_data_holds_what_the_report_shows(unit):
    d = unit["data"]
    json.dumps(d, allow_nan=False)                      # plain, JSON-safe
    assert d["format"] == "thermocal.report.unit"
    s = d["summary"]
    assert s["pass"] in (True, False) and s["validity_range_c"][1] - s["validity_range_c"][0] > 40
    assert {m["sensor"] for m in s["models"]} == {"gyro", "accel", "mag"}
    for sensor in ("gyro", "accel", "mag"):
        th = d["thermal"][sensor]
        for axis in "xyz":
            ax = th["per_axis"][axis]
            assert len(ax["heating"]["temp_c"]) >= 5 and len(ax["cooling"]["temp_c"]) >= 5
            assert {"linear", "parabolic"} <= set(ax["fits"])
            assert ax["residual_rms"] is not None and ax["residual_rms"] >= 0
            assert len(ax["hysteresis"]["temp_c"]) > 5
    # compensation flattens the gyro: residual far below the bias swing
    g = d["thermal"]["gyro"]["per_axis"]["y"]
    swing = np.ptp(g["fits"]["parabolic"]["value"])
    assert g["residual_rms"] < 0.25 * swing + 0.02
    m = d["magnetic"]
    assert {"raw", "hard iron", "9-parameter", "12-parameter"} <= set(m["heading"]["methods"])
    he = {k: v["rms_deg"] for k, v in m["heading"]["methods"].items()}
    assert he["12-parameter"] < he["raw"] and he["hard iron"] < he["raw"]
    assert len(m["orientation"]["rows"]) == 24
    assert m["orientation"]["worst"]["rms_deg"] < 2.0
    assert len(m["samples"]["raw"]) <= 1500 and set(m["ellipse"]["raw"]) == {"xy", "xz", "yz"}
    assert 0.5 < m["coverage"]["fraction"] <= 1.0
    a = d["acquisition"]
    assert a["dropped_frames"] == unit["n_dropped"] and a["gaps"] == unit["n_dropped"]
    assert a["temp_span_c"][1] - a["temp_span_c"][0] > 40
    assert len(a["series"]["temp_c"]) == len(a["series"]["time_s"])


def test_observed_bias_is_the_reading_minus_the_inverse_of_the_scaled_correction(unit):
    """b_obs = b + (1 − |·|/|f|)(x − b) is x − L⁻¹ f̂ with L built from the model's own
    correct() (its columns: correct(e_i) − correct(0)), solved sample by sample."""
    from thermocal.pipeline.unit_diagnostics import _observed_bias

    cal, df = unit["cal"], unit["df"]
    T = df["temp_c"].to_numpy(float)[:4000]
    for model, cols, size, bias in (
            (cal.accel, ["accel_x", "accel_y", "accel_z"], float(cal.accel.gravity),
             cal.accel.bias),
            (cal.mag, ["mag_x", "mag_y", "mag_z"], float(cal.mag.field_ut), cal.mag.offsets)):
        x = df[cols].to_numpy(float)[:4000]
        zero = model.correct(np.zeros_like(x), T)
        L = np.stack([model.correct(np.eye(3)[[i] * len(x)], T) - zero for i in range(3)],
                     axis=2)
        f = model.correct(x, T)
        fhat = size * f / np.linalg.norm(f, axis=1, keepdims=True)
        ref = x - np.linalg.solve(L, fhat[:, :, None])[:, :, 0]
        np.testing.assert_allclose(_observed_bias(model, x, T, size, bias(T)), ref,
                                   rtol=0, atol=1e-9 * size)


@pytest.fixture(scope="module")
def unit_cli(unit):
    """The unit's recording, truth and calibration as files, and its report made by the CLI."""
    from thermocal.pipeline.cli import main

    d = unit["dir"]
    rec = d / "RPT001" / "sweep.parquet"
    write_samples(unit["df"].drop(columns="recording"), rec)
    rec.with_name("sweep.truth.json").write_text(json.dumps(unit["truth"]))
    cal_path = d / "cal" / "RPT001.json"
    cal_path.parent.mkdir()
    cal_path.write_text(json.dumps(unit["cal"].to_dict()))
    out = d / "out"
    assert main(["report", "unit", str(cal_path), str(rec), "-o", str(out / "unit.html"),
                 "--pdf", str(out / "unit.pdf"), "--json", str(out / "unit.json")]) == 0
    return {"rec": rec, "cal": cal_path, "out": out}


def test_unit_report_html_and_pdf_in_browser(unit_cli, tmp_path, figure_audit):
    html_path, pdf_path = unit_cli["out"] / "unit.html", unit_cli["out"] / "unit.pdf"
    data = json.loads((unit_cli["out"] / "unit.json").read_text())
    # the CLI found the truth file beside the recording
    assert data["magnetic"]["heading"]["reference"] == "simulator truth"
    html = html_path.read_text(encoding="utf-8")
    n = assert_self_contained(html)
    assert n >= 7           # gyro, accel, mag, projections, coverage, heading, acquisition
    figure_titles_ok(html)
    for text in ("PASS" if data["summary"]["pass"] else "FAIL", "Models chosen",
                 "validity range", "Orientation independence", "dropped frames"):
        assert text in html
    pdf = pdf_path.read_bytes()
    pages = len(re.findall(rb"/Type\s*/Page[^s]", pdf))
    assert pdf.startswith(b"%PDF") and n + 1 <= pages <= n + 3     # summary page(s) + figures
    probe = open_in_browser(html_path, tmp_path)
    assert_page_ok(probe, n)
    assert not figure_audit, figure_audit


def test_failed_unit_lists_reasons_and_calibration_dict_still_renders(unit, tmp_path):
    cal = Calibration.from_dict(unit["cal"].to_dict())
    cal.qc = {"pass": False, "reasons": ["mag: field 12 outside 15–80 µT"]}
    data = unit_report_data(cal, unit["df"], unit["params"])          # no truth
    assert data["magnetic"]["orientation"].get("rows") is None
    assert "truth" in data["magnetic"]["orientation"]["note"]
    hd = data["magnetic"]["heading"]          # the magnetic model's own comparison
    assert "unit's calibration" in hd["reference"]
    assert {"raw", "hard iron", "9-parameter", "12-parameter"} <= set(hd["methods"])
    assert len(hd["methods"]["raw"]["heading_deg"]) == 72           # every 5°
    assert hd["methods"]["12-parameter"]["rms_deg"] < hd["methods"]["raw"]["rms_deg"]
    # the old entry point: a bare calibration dict gives a summary-only page
    p = tmp_path / "summary.html"
    write_unit_report(cal.to_dict(), p)
    html = p.read_text(encoding="utf-8")
    assert "FAIL" in html and "field 12 outside" in html and "<img" not in html
    with pytest.raises(ValueError, match="expected a 'thermocal.report.unit'"):
        write_unit_report({"format": "nope"}, tmp_path / "x.html")
    assert not (tmp_path / "x.html").exists()


# ----------------------------------------------------------------------------- fleet report
def test_fleet_report_in_browser_with_sortable_failed_table(fleet, tmp_path, figure_audit):
    cals, params = fleet
    data = fleet_report_data(cals, params, title="Test fleet")
    json.dumps(data, allow_nan=False)
    n_fail = sum(not c.qc["pass"] for c, _ in cals)
    assert 0 < n_fail < len(cals), "fixture should give some failing units"
    assert data["n_units"] == 8 and data["n_pass"] == 8 - n_fail
    assert data["yield"] == pytest.approx((8 - n_fail) / 8)
    assert len(data["failed"]) == n_fail and all(f["reasons"] for f in data["failed"])
    off = {c["name"]: c for c in data["coefficients"]}
    flagged = set()
    for a in "xyz":                      # limits drawn and units beyond them marked
        c = off[f"mag_offset_{a}"]
        assert c["limits"] == [-22.0, 22.0]
        beyond = {u for u, v in zip(c["unit_ids"], c["values"]) if abs(v) > 22.0}
        assert beyond <= set(c["outliers"])
        flagged |= set(c["outliers"])
        c = off[f"gyro_tempco_max_{a}"]
        assert c["limits"] == [None, pytest.approx(0.02)]
        flagged |= set(c["outliers"])
    assert {f["unit_id"] for f in data["failed"]} <= flagged    # failures are visible
    html_path = tmp_path / "fleet.html"
    write_fleet_report(data, html_path)
    html = html_path.read_text(encoding="utf-8")
    n = assert_self_contained(html)
    figure_titles_ok(html)
    probe = open_in_browser(html_path, tmp_path, SORT_ACTION.replace("%ID%", "failed"))
    assert_page_ok(probe, n)
    act = probe["actions"]
    ids = sorted(f["unit_id"] for f in data["failed"])
    assert act["asc"] == ids and act["desc"] == ids[::-1]
    assert not figure_audit, figure_audit


# ----------------------------------------------------------------------------- drift report
def test_drift_report_two_runs_with_cross_apply(tmp_path, figure_audit):
    params = load_params(None)
    cals, samples = [], {}
    for run in (0, 1):
        df, _ = simulate_unit({"unit_id": "DR001", **SHORT}, seed=5, run=run)
        cal = fit_unit(df, params)
        cal.provenance = {"created_utc": f"2026-01-0{run + 1}T00:00:00Z", "run_id": f"run{run}"}
        cals.append((cal, None))
        samples[f"run{run}"] = df
    data = drift_report_data(cals, samples, params)
    json.dumps(data, allow_nan=False)
    assert [r["run_id"] for r in data["runs"]] == ["run0", "run1"]
    p = {q["name"]: q for q in data["parameters"]}
    assert p["gyro_bias_x"]["change"] is not None and p["gyro_bias_x"]["change_sigma"] > 0
    # the same unit recorded twice: its bias barely moves (well under the bias itself)
    assert abs(p["gyro_bias_x"]["change"]) < 0.05
    assert len(data["cross_apply"]) == 4
    diag = [r for r in data["cross_apply"] if r["cal_run"] == r["data_run"]]
    assert all(r["heading_rms_deg"] == pytest.approx(0, abs=1e-9) for r in diag)
    assert all(r["gyro_bias_rms_dps"] < 0.5 for r in data["cross_apply"])
    html_path = tmp_path / "drift.html"
    write_drift_report(data, html_path)
    html = html_path.read_text(encoding="utf-8")
    n = assert_self_contained(html)
    figure_titles_ok(html)
    assert_page_ok(open_in_browser(html_path, tmp_path), n)
    assert not figure_audit, figure_audit


# ----------------------------------------------------------------------------- CLI
def test_cli_report_commands(unit_cli, fleet, tmp_path, capsys):
    from thermocal.pipeline.cli import main

    rec, cal_path = unit_cli["rec"], unit_cli["cal"]
    cdir = tmp_path / "cal"
    cdir.mkdir()
    shutil.copy(cal_path, cdir / cal_path.name)
    for c, _ in fleet[0][:3]:
        (cdir / f"{c.unit_id}.json").write_text(json.dumps(c.to_dict()))
    (cdir / "notes.json").write_text("{}")                  # not a calibration: ignored
    out = tmp_path / "out"
    assert main(["report", "fleet", str(cdir), "-o", str(out / "f.html")]) == 0
    assert "4 units" in capsys.readouterr().out
    assert main(["report", "drift", str(cal_path), "-o", str(out / "d.html")]) == 0
    assert "fewer than two runs" in (out / "d.html").read_text(encoding="utf-8")
    # bad input: one line naming the file, non-zero, nothing written
    capsys.readouterr()
    assert main(["report", "unit", str(tmp_path / "missing.json"), str(rec),
                 "-o", str(out / "bad.html")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "missing.json" in err[0]
    assert not (out / "bad.html").exists()
    assert main(["report", "drift", str(cal_path), "-o", str(out / "d2.html"),
                 "--samples", "nosuchrun=" + str(rec)]) == 2
    assert "nosuchrun" in capsys.readouterr().err
    assert main(["report", "fleet", "-o", str(out / "f2.html")]) == 2
    assert "--store" in capsys.readouterr().err


def test_drift_report_from_a_fleet_store_drift_document(tmp_path):
    """The fleet store's drift study (thermocal.pipeline.fleet.drift_unit) renders as it is."""
    doc = {"format": "thermocal.drift", "version": 1, "unit_id": "U9",
           "runs": [{"run_id": "a1", "time": "2026-01-01T00:00:00+00:00", "pass": True,
                     "reasons": [], "software_version": "0.1.0"},
                    {"run_id": "b2", "time": "2026-02-01T00:00:00+00:00", "pass": False,
                     "reasons": ["gyro: axis x: residual"], "software_version": "0.1.0"}],
           "parameters": [{"name": "gyro_bias_c0_x", "group": "gyro", "unit": "°/s",
                           "label": "gyro bias c0 x", "values": [0.31, 0.33],
                           "sigma": [0.004, 0.004], "first": 0.31, "last": 0.33,
                           "change": 0.02, "change_sigma": 0.0057, "z": 3.5, "max_step": 0.02},
                          {"name": "mag_field_ut", "group": "mag", "unit": "µT",
                           "label": "mag field ut", "values": [50.1, 50.0], "sigma": [None, None],
                           "first": 50.1, "last": 50.0, "change": -0.1, "change_sigma": None,
                           "z": None, "max_step": -0.1}],
           "cross_apply": [{"cal_run": "a1", "data_run": "b2", "heading_rms_deg": 0.4,
                            "gyro_bias_rms_dps": 0.02},
                           {"cal_run": "b2", "data_run": "a1", "heading_rms_deg": 0.5,
                            "gyro_bias_rms_dps": 0.021}],
           "summary": {"n_runs": 2, "max_abs_z": 3.5}}
    p = tmp_path / "doc.json"
    p.write_text(json.dumps(doc))
    from thermocal.pipeline.cli import main

    assert main(["report", "drift", str(p), "-o", str(tmp_path / "d.html")]) == 0
    html = (tmp_path / "d.html").read_text(encoding="utf-8")
    assert "gyro_bias_c0_x" in html and "FAIL" in html and "max abs z" in html
    assert assert_self_contained(html) == 4   # gyro, mag parameters; heading, gyro-bias maps
    data = drift_report_data(doc)
    assert data["parameters"][1]["sigma"] is None


def test_reports_from_the_fleet_store(tmp_path, capsys):
    """`report fleet --store` and `report drift --store` render pipeline.fleet's store."""
    from thermocal.pipeline.cli import main

    cals = []
    for run in (0, 1):
        df, _ = simulate_unit({"unit_id": "ST001", **SHORT}, seed=21, run=run)
        rec = tmp_path / "raw" / "ST001" / f"run{run}.parquet"
        write_samples(df, rec)
        cal = tmp_path / "cal" / f"run{run}.json"
        assert main(["fit", str(rec), "-o", str(cal)]) == 0
        cals.append(str(cal))
    store = tmp_path / "store"
    assert main(["fleet", "add", str(store), *cals]) == 0
    assert main(["report", "fleet", "--store", str(store), "-o", str(tmp_path / "f.html"),
                 "--json", str(tmp_path / "f.json")]) == 0
    assert json.loads((tmp_path / "f.json").read_text())["n_units"] == 1
    assert main(["report", "drift", "--store", str(store), "--unit", "ST001",
                 "--base", str(tmp_path), "-o", str(tmp_path / "d.html"),
                 "--json", str(tmp_path / "d.json")]) == 0
    d = json.loads((tmp_path / "d.json").read_text())
    assert d["format"] == "thermocal.report.drift" and len(d["runs"]) == 2
    assert len(d["cross_apply"]) == 2 and all(r["heading_rms_deg"] is not None
                                              for r in d["cross_apply"])
    html = (tmp_path / "d.html").read_text(encoding="utf-8")
    assert assert_self_contained(html) >= 3
    capsys.readouterr()
    assert main(["report", "drift", "--store", str(store), "-o", str(tmp_path / "x.html")]) == 2
    assert "--unit" in capsys.readouterr().err


def test_unit_without_temperature_or_gyro_says_what_is_missing(tmp_path):
    df, _ = simulate_unit({"unit_id": "NT001", **SHORT, "thermal": {"profile": "constant"}},
                          seed=4)
    df = df.drop(columns=["temp_c", "chamber_c", "gyro_x", "gyro_y", "gyro_z"])
    params = load_params(None)
    cal = fit_unit(df, params)
    data = unit_report_data(cal, df, params)
    assert data["thermal"] == {} and "no temperature" in data["thermal_notes"][0]
    assert "temp_c" not in data["acquisition"]["series"]
    assert data["magnetic"]["heading"]["methods"]["12-parameter"]["rms_deg"] is not None
    p = tmp_path / "nt.html"
    write_unit_report(data, p)
    html = p.read_text(encoding="utf-8")
    assert "no temperature column" in html and assert_self_contained(html) >= 4


# ----------------------------------------------------------------------------- report stage
def test_report_stage_only_reads_saved_results(tmp_path, monkeypatch, capsys):
    """The validate stage saves what the report shows (out/report-data/<unit>.json); the
    report stage renders from it with no recordings and every fitting function disabled."""
    from thermocal.models import calibration as mcal
    from thermocal.models import magnetic as mmag
    from thermocal.models import thermal as mthermal
    from thermocal.pipeline.cli import main
    from thermocal.pipeline.report_data import read_unit_report_data

    df, truth = simulate_unit({"unit_id": "RS1", **SHORT}, seed=21)
    raw = tmp_path / "data" / "raw"
    write_samples(df, raw / "RS1" / "sweep.parquet")
    (raw / "RS1" / "sweep.truth.json").write_text(json.dumps(truth))
    (tmp_path / "p.yaml").write_text("report: {fleet: false, units: all}\n")
    out = tmp_path / "out"
    common = ["--params", str(tmp_path / "p.yaml"), "--workers", "1"]
    assert main(["calibrate", str(raw), "-o", str(out), *common,
                 "--validation", str(tmp_path / "none")]) in (0, 1)
    saved = read_unit_report_data(out / "report-data" / "RS1.json")
    assert saved["magnetic"]["heading"]["reference"] == "simulator truth"
    assert saved["thermal"]["accel"]["per_axis"]["x"]["fits"]      # refits saved, not redone
    assert saved["validation"]["unit_id"] == "RS1"
    html = out / "reports" / "RS1.html"
    first = html.read_text()

    def refuse(*a, **k):
        raise AssertionError("the report stage fitted a model")

    for mod, name in ((mmag, "fit_magnetic"), (mmag, "compare_methods"),
                      (mthermal, "fit_bias_vs_temperature"), (mthermal, "branch_difference"),
                      (mcal, "fit_unit"), (mcal, "static_samples")):
        monkeypatch.setattr(mod, name, refuse)
    shutil.rmtree(out / "samples")                  # the report needs no recordings
    shutil.rmtree(raw)
    html.unlink()
    capsys.readouterr()
    assert main(["stage", "report", "--out", str(out), *common, "--force"]) == 0, \
        capsys.readouterr().out
    assert html.read_text() == first                # the same report, from saved results
    # a missing report-data file is one clear error for that unit, not a silent summary
    for p in (out / "report-data").glob("*.json"):
        p.unlink()
    assert main(["stage", "report", "--out", str(out), *common, "--force"]) == 1
    text = capsys.readouterr().out
    assert "report data not found; run 'thermocal stage validate'" in text


# ----------------------------------------------------------------------------- real data
def test_unit_report_on_real_sap6_shots(real_data, tmp_path):
    """A real instrument (SAP6: 24 static shots, magnetometer mounted -Y-X-Z to the
    accelerometer): the method comparison is scored in the body frame, so the mag-only
    methods are not charged the mounting (they read ~104° RMS when they were); a method
    that could not be fitted says why; every figure is a well-formed SVG."""
    from thermocal.pipeline.cli import main

    rec = real_data / "cave_survey_mag_grav" / "SAP6" / "BB.json"
    cal, html_path, js = tmp_path / "cal.json", tmp_path / "r.html", tmp_path / "r.json"
    assert main(["fit", str(rec), "-o", str(cal)]) == 0
    assert json.loads(cal.read_text())["mag"]["axis_map"] == "-Y-X-Z"
    assert main(["report", "unit", str(cal), str(rec), "-o", str(html_path),
                 "--json", str(js)]) == 0
    methods = json.loads(js.read_text())["magnetic"]["heading"]["methods"]
    for name in ("raw", "hard iron", "9-parameter"):
        assert methods[name]["rms_deg"] < 10, (name, methods[name]["rms_deg"])
    html = html_path.read_text(encoding="utf-8")
    assert assert_self_contained(html) >= 4
    for m in methods.values():
        if m.get("error"):
            assert esc_text(m["error"]) in html


@pytest.mark.parametrize("run", ["BB", "HC"])
def test_sap6_method_comparison_uses_the_calibrations_shots(real_data, tmp_path, run):
    """SAP6 (24 static shots): the unit's calibration uses every shot, and so does the
    method comparison: the 12-parameter (accelerometer-aided) method is fitted on the
    same 24 shots (it was refused with "only 1 usable points (static_means)" when the
    comparison averaged the one 'static run' the shots make), so it reproduces the
    calibration (same method, same points) with a finite dip spread."""
    from thermocal.pipeline.cli import main

    rec = real_data / "cave_survey_mag_grav" / "SAP6" / f"{run}.json"
    cal, js = tmp_path / "cal.json", tmp_path / "r.json"
    assert main(["fit", str(rec), "-o", str(cal)]) == 0
    c = json.loads(cal.read_text())["mag"]
    assert c["stats"]["selection"] == {"kind": "static shots", "n_kept": 24}
    assert main(["report", "unit", str(cal), str(rec), "-o", str(tmp_path / "r.html"),
                 "--json", str(js)]) == 0
    hd = json.loads(js.read_text())["magnetic"]["heading"]
    m12 = hd["methods"]["12-parameter"]
    assert "error" not in m12, m12.get("error")
    assert np.isfinite(m12["rms_deg"]) and np.isfinite(m12["max_deg"])
    assert m12["max_deg"] < 1e-6                 # the calibration itself, on the same shots
    assert np.isfinite(m12["dip_std_deg"])
    assert abs(m12["dip_std_deg"] - c["stats"]["dip_std_deg"]) < 1e-9
    assert hd["points"] == "static shots: 24"
    for name in ("raw", "hard iron", "9-parameter"):
        assert np.isfinite(hd["methods"][name]["rms_deg"]), name


def test_hand_turned_method_comparison_uses_the_quasi_static_samples():
    """A hand-turned unit (few holds: the calibration fits the quasi-static samples):
    the comparison fits every method on those samples, so the 12-parameter method is
    there (it was refused on the few hold means) and, against truth, equals the
    calibration's heading error."""
    from thermocal.acquisition.sim.simulator import HAND_PRESET

    df, truth = simulate_unit({"unit_id": "H1", **HAND_PRESET}, seed=3)
    df = df.drop(columns=[c for c in df.columns if c.startswith("gyro_")])
    params = load_params(None)
    cal = fit_unit(df, params)
    sel = cal.mag.stats["selection"]
    assert sel["kind"] == "quasi-static samples"
    df["recording"] = "s.parquet"
    by_model = unit_report_data(cal, df, params)["magnetic"]["heading"]
    assert by_model["methods"]["12-parameter"].get("max_deg", 1.0) < 1e-6, \
        by_model["methods"]["12-parameter"].get("error")
    assert by_model["points"] == f"quasi-static samples: {sel['n_kept']}"
    by_truth = unit_report_data(cal, df, params, truth={"s.parquet": truth})
    rms = {k: m.get("rms_deg") for k, m in by_truth["magnetic"]["heading"]["methods"].items()}
    assert rms["12-parameter"] == pytest.approx(rms["calibration (accel_dot)"], abs=1e-9)


def esc_text(s: str) -> str:
    import html as _html

    return _html.escape(s)


def test_heading_comparison_with_truth_is_in_the_body_frame_for_a_rotated_magnetometer():
    """Magnetometer axes +X-Y-Z in the body (AK09916 in an ICM-20948): against simulator
    truth, raw and the mag-only fits are turned into the body frame through the unit's
    axis map, so they are not charged the mounting (they read ~130° RMS when they were)."""
    df, truth = simulate_unit({"unit_id": "AX1", "mag_axes": "+X-Y-Z", **SHORT}, seed=3)
    df["recording"] = "s.parquet"
    params = load_params(None)
    cal = fit_unit(df.drop(columns="recording"), params)
    assert cal.mag.axis_map == "+X-Y-Z"
    hd = unit_report_data(cal, df, params, truth={"s.parquet": truth})["magnetic"]["heading"]
    assert hd["reference"] == "simulator truth"
    rms = {k: m["rms_deg"] for k, m in hd["methods"].items()}
    assert rms["hard iron"] < 10 and rms["9-parameter"] < 10 and rms["12-parameter"] < 3
    assert rms["12-parameter"] < rms["hard iron"] < rms["raw"]
