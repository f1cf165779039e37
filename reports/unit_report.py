"""Per-unit calibration report: one self-contained HTML page, and the same as PDF.

``write_unit_report(report_data, html_path, pdf_path=None)`` renders the
plain dict built by :func:`thermocal.pipeline.unit_diagnostics.unit_report_data` (format
``thermocal.report.unit``; the shape is documented there).  Every number and
curve comes from that dict: this module draws and lays out, it evaluates no
model.  A bare calibration file dict (format ``thermocal.calibration``) is
accepted too and gives a summary-only page (no samples, so no figures).

Sections: summary (pass/fail with reasons, models chosen, validity range),
temperature models per sensor axis (bias vs temperature with heating and
cooling branches and the linear and parabolic fits, residual after
compensation, hysteresis), magnetic calibration (raw and calibrated samples on
xy/xz/yz with the fitted ellipse, direction coverage, heading error versus
heading per method, orientation-independence table) and acquisition quality.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from thermocal.acquisition.samples import write_text_atomic

from .chart import Chart, Heat, Panel, Rule, Series
from .page import (COLORS, CYCLE, FigureSink, badge, esc, fmt, kv_table, no_data, page,
                   pdf_pages, table, text_page)

FORMAT = "thermocal.report.unit"
SENSOR_TITLES = {"gyro": "Gyroscope", "accel": "Accelerometer", "mag": "Magnetometer"}
PLANES = (("xy", 0, 1), ("xz", 0, 2), ("yz", 1, 2))
METHOD_COLORS = {"raw": COLORS["raw"], "hard iron": COLORS["hard iron"],
                 "9-parameter": COLORS["9-parameter"], "12-parameter": COLORS["12-parameter"]}


def _a(x) -> np.ndarray:
    return np.asarray(x if x is not None else [], dtype=float)


# ----------------------------------------------------------------------------- figures
BRANCHES = ("heating", "cooling", "steady")
FIT_STYLES = (("linear", "--"), ("parabolic", "-"), ("cubic", ":"), ("model", "-"))


def _branch_series(d: dict, *, joined: bool, size: float) -> list[Series]:
    out = []
    for branch in BRANCHES:
        b = d.get(branch) or {}
        if len(b.get("temp_c") or []):
            kind = "linepoints" if joined and branch != "steady" else "points"
            out.append(Series(b["temp_c"], b["value"], kind, COLORS[branch], width=.8,
                              size=size, label=branch if joined else
                              f"{branch} (binned median)"))
    return out


def thermal_figure(sensor: str, th: dict) -> Chart:
    """Rows = axes; columns: bias vs T (branches + fits), residual, hysteresis."""
    axes_names = list(th.get("axes") or th["per_axis"].keys())
    unit = th.get("unit", "")
    panels = []
    for name in axes_names:
        d = th["per_axis"][name]
        chosen = d.get("chosen")
        fits = []
        for fit_name, dash in FIT_STYLES:
            f = (d.get("fits") or {}).get(fit_name)
            if f and len(f.get("temp_c") or []):
                label = ("calibration model" if fit_name == "model" else
                         fit_name + (" (chosen)" if fit_name == chosen else ""))
                fits.append(Series(f["temp_c"], f["value"], "line",
                                   COLORS.get(fit_name, "#000000"), label,
                                   width=2.2 if fit_name == chosen else 1.4, dash=dash))
        panels.append(Panel(f"{sensor} {name}: bias vs temperature", "unit temperature (°C)",
                            f"bias ({unit})", _branch_series(d, joined=False, size=5) + fits))
        res = d.get("residual") or {}
        panels.append(Panel(f"{sensor} {name}: residual after compensation "
                            f"(RMS {fmt(d.get('residual_rms'), 2)} {unit})",
                            "unit temperature (°C)", f"residual ({unit})",
                            _branch_series(res, joined=True, size=4.5), hlines=[Rule(0.0)]))
        hy = d.get("hysteresis") or {}
        note = None
        series = []
        if len(hy.get("temp_c") or []):
            series.append(Series(hy["temp_c"], hy["value"], "linepoints", COLORS["parabolic"],
                                 "heating − cooling", marker="s", size=4.5))
        else:
            note = "hysteresis not available: " + (d.get("hysteresis_note") or
                                                   "no overlap of heating and cooling branches")
        panels.append(Panel(f"{sensor} {name}: hysteresis (max "
                            f"{fmt(d.get('hysteresis_max'), 2)} {unit})",
                            "unit temperature (°C)", f"heating − cooling ({unit})", series,
                            hlines=[Rule(0.0)], note=note))
    return Chart(f"{SENSOR_TITLES.get(sensor, sensor)}: bias versus unit temperature", panels)


def projections_figure(mag: dict) -> Chart:
    unit = mag.get("unit", "µT")
    samples, ell = mag.get("samples") or {}, mag.get("ellipse") or {}
    panels = []
    for kind in (k for k in ("raw", "calibrated") if len(samples.get(k) or [])):
        pts = _a(samples[kind])
        frame = "mag" if kind == "raw" else "body"
        for plane, i, j in PLANES:
            series = [Series(pts[:, i], pts[:, j], "points", COLORS[kind], f"{kind} samples",
                             size=2.6, alpha=.45)]
            e = (ell.get(kind) or {}).get(plane)
            if e:
                series.append(Series(e[0], e[1], "line", COLORS["fit"], "fitted ellipse"
                                     if kind == "raw" else "sphere |B| = field", width=1.8))
            panels.append(Panel(f"{kind}: {plane} plane", f"{frame} {plane[0]} ({unit})",
                                f"{frame} {plane[1]} ({unit})", series, equal=True))
    return Chart("Magnetometer samples projected on the coordinate planes", panels,
                 plot_height=300)


def coverage_figure(cov: dict) -> Chart:
    counts = _a(cov["counts"])
    shown = np.where(counts > 0, counts, np.nan)
    az, sel = _a(cov["az_edges_deg"]), _a(cov["sin_el_edges"])
    heat = Heat(az, sel, shown.tolist(), "viridis",
                f"samples per cell ({cov.get('what', 'samples')})", label="direction seen")
    panel = Panel(f"Direction coverage: {fmt(100 * float(cov.get('fraction', 0)), 3)} % of the "
                  "sphere seen (empty cells white)",
                  "azimuth of the field in the body frame (°)", "sin(elevation)  (equal-area)",
                  heat=heat, xticks=list(range(-180, 181, 45)))
    return Chart("Direction coverage of the field in the body frame", [panel], cols=1,
                 width=820, plot_height=300)


def heading_figure(hd: dict) -> Chart:
    """All methods on top; below, the same without 'raw' (zoomed on the calibrated ones)."""
    methods = [(k, m) for k, m in (hd.get("methods") or {}).items()
               if len(m.get("heading_deg") or [])]
    panels = []
    for with_raw in (True, False):
        series = []
        for k, (name, m) in enumerate(methods):
            if name == "raw" and not with_raw:
                continue
            color = METHOD_COLORS.get(name) or ("#000000" if name.startswith("calibration")
                                                else CYCLE[(k + 5) % len(CYCLE)])
            series.append(Series(m["heading_deg"], m["error_deg"], "points", color,
                                 f"{name} (RMS {fmt(m.get('rms_deg'), 2)}°)", size=4,
                                 alpha=.55))
            if len(m.get("curve_heading_deg") or []):
                series.append(Series(m["curve_heading_deg"], m["curve_error_deg"], "line",
                                     color, width=1.8))
        panels.append(Panel("all methods" if with_raw else "calibrated methods only (zoom)",
                            "heading (° clockwise from magnetic north)", "heading error (°)",
                            series, hlines=[Rule(0.0)], xlim=(0.0, 360.0),
                            xticks=list(range(0, 361, 45))))
    return Chart(f"Heading error versus heading per calibration method "
                 f"(reference: {hd.get('reference', '?')})", panels, cols=1, sharex=True,
                 plot_height=230)


def acquisition_figure(acq: dict) -> Chart:
    s = acq["series"]
    t = _a(s["time_s"])
    starts = [b for b in (s.get("recording_starts_s") or []) if b > 0]

    def broken(tt, y):
        """Lines do not join one recording's end to the next one's start."""
        tt, y = _a(tt), _a(y)
        cut = np.searchsorted(tt, starts)
        return np.insert(tt, cut, np.nan) / scale, np.insert(y, cut, np.nan)

    scale, tunit = (60.0, "min") if t.size and t[-1] > 600 else (1.0, "s")
    marks = [Rule(b / scale, "#aaaaaa", .8, ":") for b in starts]
    xlim = (float(np.nanmin(t)) / scale, float(np.nanmax(t)) / scale) if t.size else None
    panels = []
    if len(s.get("temp_c") or []):
        series = [Series(*broken(t, s["temp_c"]), "line", COLORS["heating"], "unit temperature",
                         width=1.3)]
        if len(s.get("chamber_c") or []):
            series.append(Series(*broken(t, s["chamber_c"]), "line", "#777777",
                                 "chamber / air", width=1.1, dash="--"))
        panels.append(Panel("temperature", f"time ({tunit})", "temperature (°C)", series,
                            vlines=marks, xlim=xlim))
    if len(s.get("temp_rate_c_per_min") or []):
        panels.append(Panel("temperature rate of change", f"time ({tunit})", "rate (°C/min)",
                            [Series(*broken(t, s["temp_rate_c_per_min"]), "line",
                                    COLORS["cooling"], "dT/dt (smoothed)", width=1.2)],
                            hlines=[Rule(0.0, width=.6)], vlines=marks, xlim=xlim))
    if len(s.get("sample_rate_hz") or []):
        panels.append(Panel("sample rate (dips = dropped frames)", f"time ({tunit})",
                            "rate (Hz)",
                            [Series(*broken(s.get("sample_rate_time_s") or s["time_s"],
                                            s["sample_rate_hz"]), "line", COLORS["linear"],
                                    "sample rate", width=1.2)], vlines=marks, xlim=xlim))
    return Chart("Acquisition: temperature and rates versus time", panels, cols=1, sharex=True,
                 plot_height=170)


# ----------------------------------------------------------------------------- sections
def _summary_html(d: dict) -> str:
    s = d.get("summary") or {}
    ok = s.get("pass")
    vr = s.get("validity_range_c")
    rows = [("unit", esc(d.get("unit_id"))), ("result", badge(ok)),
            ("validity range", esc(f"{vr[0]:.1f} … {vr[1]:.1f} °C" if vr else "–")),
            ("reference temperature T_ref", esc(f"{s['t_ref_c']:.1f} °C"
                                                if s.get("t_ref_c") is not None else "–")),
            ("sensors calibrated", esc(", ".join(s.get("sensors") or []) or "none")),
            ("recordings", esc(", ".join(s.get("recordings") or []) or "–"))]
    out = [kv_table(rows, raw_html=True)]
    reasons = s.get("reasons") or []
    if reasons:
        out.append("<h3>Reasons for failure</h3><ul>" +
                   "".join(f'<li class="bad">{esc(r)}</li>' for r in reasons) + "</ul>")
    elif ok:
        out.append('<p class="good">Every acceptance check passed.</p>')
    models = s.get("models") or []
    if models:
        out.append("<h3>Models chosen</h3>")
        out.append(table(["sensor", "model", "evidence"],
                         [(m.get("sensor"), m.get("model"), m.get("evidence")) for m in models]))
    checks = s.get("checks") or []
    if checks:
        out.append("<h3>Acceptance checks</h3>")
        out.append(table(["sensor", "check", "value", "limit", "result"],
                         [(c.get("sensor"), c.get("check"), c.get("value"), c.get("limit"),
                           badge(c.get("pass"))) for c in checks],
                         numeric=[False, False, True, False, False], raw_html=True))
    return "\n".join(out)


def _thermal_table(sensor: str, th: dict) -> str:
    unit = th.get("unit", "")
    rows = []
    for name, d in th["per_axis"].items():
        rows.append((f"{sensor} {name}", d.get("chosen_label") or d.get("chosen"),
                     d.get("tempco"),
                     d.get("residual_rms"), d.get("residual_max"), d.get("hysteresis_max")))
    return table(["axis", "model", f"tempco at T_ref ({unit}/°C)",
                  f"residual RMS ({unit})", f"residual max ({unit})",
                  f"hysteresis max ({unit})"], rows,
                 numeric=[False, False, True, True, True, True])


def _magnetic_html(mag: dict, sink: FigureSink) -> str:
    out = []
    rows = [("method", mag.get("method")), ("field magnitude seen (µT)", mag.get("field_ut")),
            ("dip angle seen (°)", mag.get("dip_deg")),
            ("residual |B| RMS after calibration (µT)", mag.get("residual_rms_ut"))]
    out.append(kv_table([r for r in rows if r[1] is not None]))
    if mag.get("samples"):
        out.append(sink.add(projections_figure(mag),
                            "magnetometer raw and calibrated samples on xy, xz, yz",
                            f"{mag.get('n_shown', '')} of {mag.get('n_samples', '')} samples "
                            "shown (evenly subsampled). Raw: the fitted ellipsoid's outline at "
                            f"{fmt(mag.get('ellipse_temp_c'), 3)} °C; calibrated: the sphere "
                            "of the field magnitude."))
    fc = mag.get("field") or {}
    if fc.get("rows"):
        out.append("<h3>Points, field and checks</h3>")
        out.append(kv_table([tuple(r) for r in fc["rows"]]))
    for w in fc.get("cannot_check") or []:
        out.append(f"<p><b>Cannot be checked:</b> {esc(w)}</p>")
    if mag.get("coverage"):
        out.append("<h3>Direction coverage</h3>")
        out.append(sink.add(coverage_figure(mag["coverage"]),
                            "coverage of field directions in the body frame",
                            mag["coverage"].get("note")))
    hd = mag.get("heading")
    out.append("<h3>Heading error versus heading</h3>")
    if hd and hd.get("methods"):
        out.append(sink.add(heading_figure(hd), "heading error versus heading per method",
                            hd.get("note")))
        out.append(table(["method", "heading RMS error (°)", "max |error| (°)", "points",
                          "note"],
                         [(k, m.get("rms_deg"), m.get("max_deg"), len(m.get("error_deg") or []),
                           m.get("error") or "") for k, m in hd["methods"].items()],
                         numeric=[False, True, True, True, False]))
    else:
        out.append(no_data((hd or {}).get("note") or "no heading comparison available"))
    oi = mag.get("orientation")
    out.append("<h3>Orientation independence</h3>")
    if oi and oi.get("rows"):
        worst = oi.get("worst") or {}
        out.append(f"<p>Calibrated once, heading evaluated in each of the {len(oi['rows'])} "
                   f"axis-aligned mountings without recalibrating "
                   f"(reference: {esc(oi.get('reference'))}). Worst mounting: "
                   f"<b>{esc(worst.get('mounting'))}</b>, RMS {esc(fmt(worst.get('rms_deg')))}°; "
                   f"mean RMS {esc(fmt(oi.get('mean_rms_deg')))}°.</p>")
        out.append(table(["mounting", "heading RMS error (°)", "max |error| (°)"],
                         [(r["mounting"], r["rms_deg"], r["max_deg"]) for r in oi["rows"]],
                         numeric=[False, True, True], sortable=True, table_id="orientation"))
    else:
        out.append(no_data((oi or {}).get("note") or "no orientation-independence test "
                           "available"))
    return "\n".join(out)


def _acquisition_html(acq: dict, sink: FigureSink) -> str:
    span = acq.get("temp_span_c")
    rows = [("samples", acq.get("n_samples")), ("duration (s)", acq.get("duration_s")),
            ("median sample rate (Hz)", acq.get("rate_hz")),
            ("dropped frames (estimated from time gaps)", acq.get("dropped_frames")),
            ("gaps (> 1.5 sample periods)", acq.get("gaps")),
            ("largest gap (s)", acq.get("largest_gap_s")),
            ("temperature span (°C)",
             f"{span[0]:.1f} … {span[1]:.1f} ({span[1] - span[0]:.1f} °C)" if span else None),
            ("static samples (fraction)", acq.get("static_fraction"))]
    out = [kv_table([r for r in rows if r[1] is not None])]
    recs = acq.get("recordings") or []
    if len(recs) > 1:
        out.append(table(["recording", "samples", "duration (s)", "rate (Hz)", "dropped",
                          "T min (°C)", "T max (°C)"],
                         [(r.get("name"), r.get("n_samples"), r.get("duration_s"),
                           r.get("rate_hz"), r.get("dropped_frames"), r.get("temp_min_c"),
                           r.get("temp_max_c")) for r in recs],
                         numeric=[False] + [True] * 6))
    if acq.get("series"):
        out.append(sink.add(acquisition_figure(acq), "temperature and rates versus time",
                            "Dotted vertical lines: start of the next recording."))
    return "\n".join(out)


def _validation_html(v: dict) -> str:
    """The validate stage's verdict and metrics (own recordings and validation recordings)."""
    out = [f"<p>Acceptance: {badge(v.get('pass'))}</p>"]
    if v.get("reasons"):
        out.append("<ul>" + "".join(f'<li class="bad">{esc(r)}</li>' for r in v["reasons"]) +
                   "</ul>")
    groups = [(k, v[k]) for k in ("self", "validation") if isinstance(v.get(k), dict)]
    names = list(dict.fromkeys(n for _, g in groups for n, x in g.items()
                               if isinstance(x, (int, float)) and not isinstance(x, bool)))
    if names:
        heads = {"self": "on the calibration recordings", "validation": "on validation "
                 "recordings"}
        out.append(table(["metric"] + [heads[k] for k, _ in groups],
                         [(n, *[g.get(n) for _, g in groups]) for n in names],
                         numeric=[False] + [True] * len(groups)))
    extra = [(k, x) for k, x in v.items() if k not in ("self", "validation", "pass", "reasons",
                                                       "unit_id")
             and isinstance(x, (int, float, str)) and not isinstance(x, bool)]
    if extra:
        out.append(kv_table(extra))
    return "\n".join(out)


def _from_calibration(cal: dict) -> dict:
    """A summary-only report dict read straight from a calibration file dict."""
    qc = cal.get("qc") or {}
    models = []
    if cal.get("gyro"):
        order = ((cal["gyro"].get("model") or {}).get("order"))
        models.append({"sensor": "gyro", "model": f"bias(T) polynomial order {order}",
                       "evidence": ""})
    if cal.get("mag"):
        models.append({"sensor": "mag", "model": str(cal["mag"].get("method")), "evidence": ""})
    prov = cal.get("provenance") or {}
    return {"format": FORMAT, "version": 1, "unit_id": cal.get("unit_id"),
            "created_utc": prov.get("created_utc"),
            "software_version": prov.get("software_version"),
            "summary": {"pass": qc.get("pass", True), "reasons": qc.get("reasons", []),
                        "t_ref_c": cal.get("t_ref_c"), "validity_range_c": cal.get("temp_range_c"),
                        "sensors": [s for s in ("gyro", "accel", "mag") if cal.get(s)],
                        "models": models},
            "note": "Summary only: built from the calibration file without its recordings. "
                    "Run 'thermocal report unit CAL.json SAMPLES... -o OUT.html' for the "
                    "figures."}


def render_unit_report(data: dict, pdf=None) -> str:
    """HTML of the per-unit report; figures also go to ``pdf`` (a PdfPages) if given."""
    if isinstance(data, dict) and data.get("format") == "thermocal.calibration":
        data = _from_calibration(data)
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise ValueError(f"unit report: expected a '{FORMAT}' dict (from "
                         "thermocal.pipeline.unit_diagnostics.unit_report_data) or a calibration file dict")
    sink = FigureSink(pdf)
    uid = str(data.get("unit_id"))
    _pdf_summary(pdf, data)
    sections = [("summary", "Summary", _summary_html(data))]
    if data.get("note"):
        sections[0] = ("summary", "Summary", sections[0][2] + no_data(data["note"]))
    thermal = data.get("thermal") or {}
    tnotes = "".join(no_data(n) for n in data.get("thermal_notes") or [])
    if thermal or tnotes:
        parts = [tnotes] if tnotes else []
        for sensor, th in thermal.items():
            parts.append(f"<h3>{esc(SENSOR_TITLES.get(sensor, sensor))}</h3>")
            parts.append(_thermal_table(sensor, th))
            parts.append(sink.add(thermal_figure(sensor, th),
                                  f"{sensor} bias versus temperature per axis",
                                  th.get("note")))
        sections.append(("thermal", "Temperature models", "\n".join(parts)))
    if data.get("magnetic"):
        sections.append(("magnetic", "Magnetic calibration", _magnetic_html(data["magnetic"],
                                                                           sink)))
    if isinstance(data.get("validation"), dict):
        sections.append(("validation", "Validation", _validation_html(data["validation"])))
    if data.get("acquisition"):
        sections.append(("acquisition", "Acquisition quality",
                         _acquisition_html(data["acquisition"], sink)))
    body = [f"<h1>Calibration report: unit {esc(uid)} "
            f"{badge(((data.get('summary') or {}).get('pass')))}</h1>"]
    for anchor, title, html_ in sections:
        body.append(f'<section id="{anchor}"><h2>{esc(title)}</h2>\n{html_}</section>')
    footer = (f"thermocal {esc(data.get('software_version') or '')} · report created "
              f"{esc(data.get('created_utc') or '')} · calibration file "
              f"{esc(data.get('calibration_file') or '–')}")
    return page(f"thermocal unit {uid}", "\n".join(body), footer=footer,
                toc=[(a, t) for a, t, _ in sections])


def _pdf_summary(pdf, data: dict) -> None:
    if pdf is None:
        return
    s = data.get("summary") or {}
    vr = s.get("validity_range_c")
    lines = [f"# Result: {'PASS' if s.get('pass') else 'FAIL'}"]
    lines += [f"  • {r}" for r in s.get("reasons") or []]
    lines += ["", "# Validity", f"  temperature range: "
              f"{f'{vr[0]:.1f} … {vr[1]:.1f} °C' if vr else '–'};  T_ref "
              f"{fmt(s.get('t_ref_c'))} °C",
              f"  sensors: {', '.join(s.get('sensors') or [])}",
              f"  recordings: {', '.join(s.get('recordings') or [])}", "", "# Models chosen"]
    lines += [f"  {m.get('sensor')}: {m.get('model')}" + (f"  ({m['evidence']})"
                                                          if m.get("evidence") else "")
              for m in s.get("models") or []]
    for sensor, th in (data.get("thermal") or {}).items():
        lines += ["", f"# {SENSOR_TITLES.get(sensor, sensor)} ({th.get('unit')})"]
        for name, d in th["per_axis"].items():
            lines.append(f"  {name}: {d.get('chosen_label') or d.get('chosen')}, "
                         f"tempco {fmt(d.get('tempco'))}/°C, "
                         f"residual RMS {fmt(d.get('residual_rms'))}, max "
                         f"{fmt(d.get('residual_max'))}, hysteresis max "
                         f"{fmt(d.get('hysteresis_max'))}")
    mag = data.get("magnetic") or {}
    if mag:
        lines += ["", "# Magnetic", f"  method {mag.get('method')}, field "
                  f"{fmt(mag.get('field_ut'))} µT, dip {fmt(mag.get('dip_deg'))}°"]
        for k, m in ((mag.get("heading") or {}).get("methods") or {}).items():
            lines.append(f"  heading RMS error {k}: {fmt(m.get('rms_deg'))}°")
        worst = (mag.get("orientation") or {}).get("worst")
        if worst:
            lines.append(f"  worst mounting {worst['mounting']}: RMS {fmt(worst['rms_deg'])}°")
    acq = data.get("acquisition") or {}
    if acq:
        lines += ["", "# Acquisition", f"  {acq.get('n_samples')} samples, "
                  f"{fmt(acq.get('duration_s'))} s at {fmt(acq.get('rate_hz'))} Hz, "
                  f"{acq.get('dropped_frames')} dropped frames"]
    lines += ["", f"thermocal {data.get('software_version') or ''}, created "
              f"{data.get('created_utc') or ''}"]
    text_page(pdf, f"Calibration report: unit {data.get('unit_id')}", lines)


def write_unit_report(report_data: dict, html_path: str | Path,
                      pdf_path: str | Path | None = None) -> None:
    """Write the HTML report (and the PDF when ``pdf_path`` is given), atomically."""
    uid = (report_data or {}).get("unit_id")
    with pdf_pages(pdf_path, f"thermocal calibration report, unit {uid}") as pdf:
        text = render_unit_report(report_data, pdf)
    write_text_atomic(html_path, text)
