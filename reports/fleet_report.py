"""Fleet report: coefficient distributions with limits and outliers, yield, failed units.

``write_fleet_report(fleet_data, html_path)`` renders the plain dict built by
:func:`thermocal.pipeline.report_data.fleet_report_data` (format
``thermocal.report.fleet``; shape documented there).  Outliers and limits are
decided there; this module only draws them.  The failed-units table sorts by
any column with a click (a few lines of inline JS, see :mod:`thermocal.reports.page`).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from thermocal.acquisition.samples import write_text_atomic

from .chart import Chart, Panel, Rule, Series
from .page import COLORS, FigureSink, badge, esc, fmt, kv_table, no_data, page, table

FORMAT = "thermocal.report.fleet"
PER_FIGURE = 9          # coefficient histograms per figure (the figures page the set)
STRIP_MAX = 2000        # above this many units the per-unit strip is left out
FAILED_PAGE = 500       # failed-units table: rows per page
OUTLIERS_LISTED = 20    # outlier ids listed per coefficient in the summary table


def coefficient_panel(c: dict) -> Panel:
    """Histogram + strip of one coefficient over the fleet, limits and outliers marked."""
    v = np.asarray([np.nan if x is None else x for x in c.get("values") or []], float)
    ids = list(c.get("unit_ids") or [])
    out = set(c.get("outliers") or [])
    is_out = np.array([u in out for u in ids], bool) if ids else np.zeros(len(v), bool)
    ok = np.isfinite(v)
    series = []
    if ok.any():
        inliers, outl = v[ok & ~is_out], v[ok & is_out]
        bins = min(30 if ok.sum() <= STRIP_MAX else 60, max(5, int(np.sqrt(ok.sum())) * 2))
        if inliers.size:
            counts, edges = np.histogram(inliers, bins=bins)
            series.append(Series(edges, counts, "bars", COLORS["ok"], "units", alpha=.75))
            top = float(counts.max())
        else:
            top = 1.0
        y0 = -0.06 * max(1.0, top * 1.05)
        if inliers.size and inliers.size <= STRIP_MAX:     # one tick per unit while countable
            series.append(Series(inliers, np.full(inliers.size, y0), "points", COLORS["ok"],
                                 marker="|", size=8))
        if outl.size:
            series.append(Series(outl, np.full(outl.size, y0), "points", COLORS["outlier"],
                                 f"outlier ({outl.size})", marker="x", size=7))
    lim = [x for x in (c.get("limits") or []) if x is not None]
    rules = [Rule(x, COLORS["limit"], 1.4, "--", "limit" if k == 0 else None)
             for k, x in enumerate(lim)]
    if c.get("median") is not None:
        rules.append(Rule(c["median"], "#000000", .9, ":", "median"))
    return Panel(c.get("label") or c["name"], f"{c['name']} ({c.get('unit') or '–'})",
                 "number of units", series, vlines=rules,
                 note=None if ok.any() else "no values")


def coefficient_figure(coeffs: list[dict], title: str) -> Chart:
    """Small multiples, three per row: one :func:`coefficient_panel` per coefficient."""
    return Chart(title, [coefficient_panel(c) for c in coeffs], plot_height=170)


def yield_figure(data: dict) -> Chart:
    reasons = data.get("reason_counts") or {}
    names = list(reasons)[::-1]
    series = ([Series([reasons[k] for k in names], list(range(len(names))), "hbars",
                      COLORS["fail"], "failed units")] if reasons else [])
    panel = Panel(f"Yield {fmt(100 * float(data.get('yield') or 0), 3)} % "
                  f"({data.get('n_pass')} of {data.get('n_units')} units pass): failures by "
                  "reason", "number of units", "failure reason", series,
                  yticks=list(range(len(names))) if reasons else [],
                  yticklabels=[_short(k) for k in names] if reasons else [],
                  note=None if reasons else "no failures",
                  ylim=(-0.6, len(names) - 0.4) if reasons else None)
    return Chart("Failures by reason", [panel], cols=1,
                 plot_height=int(22 * max(3, len(reasons)) + 20))


def _short(text: str, n: int = 60) -> str:
    return text if len(text) <= n else text[:n - 1] + "…"


def _listed(ids: list) -> str:
    if not ids:
        return "–"
    more = len(ids) - OUTLIERS_LISTED
    return ", ".join(ids[:OUTLIERS_LISTED]) + (f" … ({more} more)" if more > 0 else "")


def render_fleet_report(data: dict) -> str:
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise ValueError(f"fleet report: expected a '{FORMAT}' dict (from "
                         "thermocal.pipeline.report_data.fleet_report_data)")
    sink = FigureSink()
    n, k = int(data.get("n_units") or 0), int(data.get("n_pass") or 0)
    body = [f"<h1>{esc(data.get('title') or 'Fleet report')}</h1>"]
    rows = [("units", n), ("pass", k), ("fail", n - k),
            ("yield", f"{100 * float(data.get('yield') or 0):.1f} %"),
            ("runs counted", data.get("run_rule")), ("source", data.get("source"))]
    body.append('<section id="yield"><h2>Yield</h2>' +
                kv_table([r for r in rows if r[1] is not None]) +
                sink.add(yield_figure(data), "failures by reason") + "</section>")
    coeffs = data.get("coefficients") or []
    parts = []
    if coeffs:
        groups: dict[str, list] = {}
        for c in coeffs:
            groups.setdefault(c.get("group") or "coefficients", []).append(c)
        for group, items in groups.items():
            for i in range(0, len(items), PER_FIGURE):
                chunk = items[i:i + PER_FIGURE]
                parts.append(sink.add(coefficient_figure(chunk, f"Distribution of {group} "
                                                                "coefficients over the fleet"),
                                      f"distributions of {', '.join(c['name'] for c in chunk)}"))
        parts.append(table(
            ["coefficient", "unit", "median", "robust σ", "min", "max", "limits", "outliers"],
            [(c["name"], c.get("unit"), c.get("median"), c.get("robust_sigma"), c.get("min"),
              c.get("max"), " … ".join(fmt(x) for x in c["limits"]) if c.get("limits") else "–",
              _listed(c.get("outliers") or [])) for c in coeffs],
            numeric=[False, False, True, True, True, True, False, False], sortable=True,
            table_id="coefficients"))
        parts.append(f'<p class="muted">{esc(data.get("outlier_rule") or "")}</p>')
    else:
        parts.append(no_data("no coefficients in the fleet data"))
    body.append('<section id="coefficients"><h2>Key coefficients</h2>' + "".join(parts) +
                "</section>")
    failed = data.get("failed") or []
    if failed:
        pages = []
        for i in range(0, len(failed), FAILED_PAGE):
            chunk = failed[i:i + FAILED_PAGE]
            t = table(["unit", "run", "time (UTC)", "reasons (count)", "reasons"],
                      [(f.get("unit_id"), f.get("run_id"), f.get("time"),
                        len(f.get("reasons") or []), "; ".join(f.get("reasons") or []))
                       for f in chunk],
                      numeric=[False, False, False, True, False], sortable=True,
                      table_id="failed" if i == 0 else f"failed-{i // FAILED_PAGE + 1}")
            if len(failed) > FAILED_PAGE:
                t = (f'<details{" open" if i == 0 else ""}><summary>failed units '
                     f'{i + 1}–{i + len(chunk)} of {len(failed)}</summary>{t}</details>')
            pages.append(t)
        note = (f" The table is paged, {FAILED_PAGE} units a page (open a page to see it); "
                "sorting applies within a page." if len(failed) > FAILED_PAGE else "")
        ftable = (f'<p class="muted">Click a column header to sort.{note}</p>' + "".join(pages))
    else:
        ftable = f"<p>{badge(True, 'ALL PASS')} No unit failed.</p>"
    body.append(f'<section id="failed"><h2>Failed units ({len(failed)})</h2>{ftable}</section>')
    footer = (f"thermocal {esc(data.get('software_version') or '')} · created "
              f"{esc(data.get('created_utc') or '')}")
    return page(data.get("title") or "thermocal fleet report", "\n".join(body), footer=footer,
                toc=[("yield", "Yield"), ("coefficients", "Coefficients"),
                     ("failed", "Failed units")])


def write_fleet_report(data: dict, html_path: str | Path) -> None:
    write_text_atomic(html_path, render_fleet_report(data))
