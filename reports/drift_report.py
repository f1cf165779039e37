"""Drift report: one unit's parameters across its calibration runs, and cross-apply errors.

``write_drift_report(drift_data, html_path)`` renders the plain dict built by
:func:`thermocal.pipeline.report_data.drift_report_data` (format
``thermocal.report.drift``; shape documented there).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from thermocal.acquisition.samples import write_text_atomic

from .chart import Band, Chart, Heat, Panel, Series
from .page import COLORS, FigureSink, badge, esc, fmt, kv_table, no_data, page, table

FORMAT = "thermocal.report.drift"
PER_FIGURE = 9


def parameter_panel(p: dict, run_labels: list[str]) -> Panel:
    """One parameter per run with its 1σ, and the allowed change around the first run."""
    x = list(range(len(run_labels)))
    v = np.asarray([np.nan if a is None else a for a in p["values"]], float)
    sig = p.get("sigma")
    err = ([0.0 if a is None else a for a in sig] if sig is not None else None)
    bands = []
    lim = p.get("limit_change")
    if lim is not None and np.isfinite(v).any():
        ref = float(v[np.isfinite(v)][0])
        bands.append(Band(ref - lim, ref + lim, COLORS["limit"], .08,
                          f"first run ± {fmt(lim)}"))
    return Panel(p.get("label") or p["name"], "run", f"{p['name']} ({p.get('unit') or '–'})",
                 [Series(x, v, "errorbar", COLORS["ok"], "value ± 1σ" if err is not None
                         else "value", size=6, yerr=err)], bands=bands,
                 xticks=x, xticklabels=run_labels,
                 xlim=(-0.5, len(run_labels) - 0.5))


def parameters_figure(params: list[dict], run_labels: list[str], title: str) -> Chart:
    return Chart(title, [parameter_panel(p, run_labels) for p in params], plot_height=170)


def cross_apply_figure(rows: list[dict], run_labels: list[str], key: str, label: str) -> Chart:
    """Heat map: calibration of run (rows) applied to data of run (columns)."""
    idx = {r: i for i, r in enumerate(run_labels)}
    n = len(run_labels)
    m = np.full((n, n), np.nan)            # [data run (x), cal run (y)]
    for r in rows:
        if r.get(key) is not None and r["cal_run"] in idx and r["data_run"] in idx:
            m[idx[r["data_run"]], n - 1 - idx[r["cal_run"]]] = r[key]
    heat = Heat(np.arange(n + 1) - 0.5, np.arange(n + 1) - 0.5,
                [[None if not np.isfinite(c) else float(c) for c in col] for col in m],
                "magma_r", label, annotate=2, label="cell = cal run applied to data run")
    panel = Panel("each run's calibration applied to each run's data", "data of run", "calibration of run", heat=heat,
                  xticks=list(range(n)), xticklabels=run_labels, yticks=list(range(n)),
                  yticklabels=run_labels[::-1])
    return Chart(f"Cross-apply: {label}", [panel], cols=1, width=int(min(1110, 90 * n + 420)),
                 plot_height=int(min(520, 46 * n + 60)))


def render_drift_report(data: dict) -> str:
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise ValueError(f"drift report: expected a '{FORMAT}' dict (from "
                         "thermocal.pipeline.report_data.drift_report_data)")
    sink = FigureSink()
    uid = str(data.get("unit_id"))
    runs = data.get("runs") or []
    labels = [str(r["run_id"]) for r in runs]
    body = [f"<h1>Drift report: unit {esc(uid)}</h1>"]
    body.append('<section id="runs"><h2>Runs</h2>' + table(
        ["run", "time (UTC)", "result", "reasons", "software"],
        [(esc(r["run_id"]), esc(r.get("time")), badge(r.get("pass")),
          esc("; ".join(r.get("reasons") or []) or "–"), esc(r.get("software_version")))
         for r in runs], raw_html=True) + "</section>")
    params = data.get("parameters") or []
    parts = []
    if params and len(runs) >= 2:
        groups: dict[str, list] = {}
        for p in params:
            groups.setdefault(p.get("group") or "parameters", []).append(p)
        for group, items in groups.items():
            for i in range(0, len(items), PER_FIGURE):
                chunk = items[i:i + PER_FIGURE]
                parts.append(sink.add(parameters_figure(chunk, labels,
                                                        f"{group} parameters across runs"),
                                      f"{group} parameters across runs"))
        parts.append(table(
            ["parameter", "unit", "first", "last", "change", "σ of change", "change / σ",
             "largest step"],
            [(p["name"], p.get("unit"), p.get("first"), p.get("last"), p.get("change"),
              p.get("change_sigma"), p.get("z"), p.get("max_step")) for p in params],
            numeric=[False, False] + [True] * 6, sortable=True, table_id="drift"))
    else:
        parts.append(no_data("fewer than two runs: nothing to compare"))
    body.append('<section id="parameters"><h2>Parameter drift</h2>' + "".join(parts) +
                "</section>")
    ca = data.get("cross_apply") or []
    parts = []
    if ca:
        for key, label in (("heading_rms_deg", "heading RMS error (°)"),
                           ("gyro_bias_rms_dps", "gyro bias RMS error (°/s)")):
            if any(r.get(key) is not None for r in ca):
                parts.append(sink.add(cross_apply_figure(ca, labels, key, label),
                                      f"cross-apply {label}"))
        parts.append(table(["calibration of run", "applied to run", "heading RMS (°)",
                            "gyro bias RMS (°/s)"],
                           [(r["cal_run"], r["data_run"], r.get("heading_rms_deg"),
                             r.get("gyro_bias_rms_dps")) for r in ca],
                           numeric=[False, False, True, True], sortable=True))
    else:
        parts.append(no_data(data.get("cross_apply_note") or "no cross-apply results (needs "
                             "each run's recordings)"))
    body.append('<section id="cross"><h2>Cross-apply (error the drift would cause in '
                'service)</h2>' + "".join(parts) + "</section>")
    s = data.get("summary") or {}
    if s:
        body.insert(1, kv_table([(k, v) for k, v in s.items()]))
    footer = (f"thermocal {esc(data.get('software_version') or '')} · created "
              f"{esc(data.get('created_utc') or '')}")
    return page(f"thermocal drift {uid}", "\n".join(body), footer=footer,
                toc=[("runs", "Runs"), ("parameters", "Parameters"), ("cross", "Cross-apply")])


def write_drift_report(data: dict, html_path: str | Path) -> None:
    write_text_atomic(html_path, render_drift_report(data))
