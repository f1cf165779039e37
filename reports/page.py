"""Shared HTML machinery for the reports: one self-contained page, no network.

Everything a page needs is inline: the CSS, the small script that makes
tables sortable, and every figure as a base64 SVG image (``data:`` URI, drawn
by :mod:`thermocal.reports.chart` without a plotting library).  A page
therefore opens offline, from a mail attachment or a USB stick, and looks the
same everywhere.  Nothing here computes results: callers hand over plain
values (strings, numbers, lists) and :class:`~thermocal.reports.chart.Chart`
figures built from them.  matplotlib is imported only to write a PDF.
"""
from __future__ import annotations

import base64
import html
import math
from contextlib import contextmanager
from pathlib import Path
from typing import Iterable, Iterator, Sequence

from . import chart as _chart

# Colours used consistently across figures (colour-blind-safe Okabe–Ito set).
COLORS = {"heating": "#D55E00", "cooling": "#0072B2", "steady": "#888888", "linear": "#009E73",
          "parabolic": "#CC79A7", "cubic": "#000000", "model": "#000000", "chosen": "#000000",
          "raw": "#999999",
          "calibrated": "#0072B2", "fit": "#D55E00", "limit": "#D55E00",
          "outlier": "#D55E00", "ok": "#0072B2", "hard iron": "#E69F00",
          "9-parameter": "#56B4E9", "12-parameter": "#009E73", "fail": "#D55E00"}
CYCLE = ["#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#F0E442",
         "#000000"]

CSS = """
:root{--fg:#1b1b1b;--muted:#5a5a5a;--line:#d0d0d0;--pass:#1a7f37;--fail:#c62828;
--warn:#9a6700;--bg2:#f5f6f8}
*{box-sizing:border-box}
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,"DejaVu Sans",sans-serif;
color:var(--fg);margin:0 auto;padding:1.5em 2em 3em;max-width:1180px;line-height:1.4}
h1{font-size:1.6em;margin:.2em 0 .4em}h2{font-size:1.25em;margin:1.6em 0 .5em;
border-bottom:1px solid var(--line);padding-bottom:.2em}h3{font-size:1.05em;margin:1.2em 0 .4em}
table{border-collapse:collapse;margin:.4em 0 1em;font-size:.92em}
th,td{border:1px solid var(--line);padding:.25em .6em;text-align:left;vertical-align:top}
thead th{background:var(--bg2)}td.num,th.num{text-align:right;font-variant-numeric:tabular-nums}
table.kv th{background:var(--bg2);font-weight:600;white-space:nowrap}
.badge{display:inline-block;padding:.15em .7em;border-radius:.3em;color:#fff;font-weight:700;
letter-spacing:.04em}.pass{background:var(--pass)}.fail{background:var(--fail)}
.warn{background:var(--warn)}
.bad{color:var(--fail);font-weight:600}.good{color:var(--pass)}
figure{margin:.8em 0 1.4em}figure img{max-width:100%;height:auto;border:1px solid #eee}
figcaption{color:var(--muted);font-size:.9em;margin-top:.2em}
.muted{color:var(--muted)}.note{background:var(--bg2);padding:.5em .8em;border-radius:.3em}
th.sortable{cursor:pointer;user-select:none}th.sortable::after{content:" \\2195";color:#999}
th.sorted-asc::after{content:" \\2191";color:var(--fg)}
th.sorted-desc::after{content:" \\2193";color:var(--fg)}
nav.toc{font-size:.92em}nav.toc a{margin-right:1em}
footer{margin-top:3em;color:var(--muted);font-size:.85em;border-top:1px solid var(--line);
padding-top:.5em}
@media print{body{max-width:none;padding:0}h2{break-after:avoid}figure{break-inside:avoid}}
"""

# Sortable tables: click a header to sort by that column (numbers numerically).
SORT_JS = """
document.querySelectorAll("table.sortable").forEach(function (table) {
  var heads = table.querySelectorAll("thead th");
  heads.forEach(function (th, col) {
    th.classList.add("sortable");
    th.addEventListener("click", function () {
      var asc = !th.classList.contains("sorted-asc");
      heads.forEach(function (h) { h.classList.remove("sorted-asc", "sorted-desc"); });
      th.classList.add(asc ? "sorted-asc" : "sorted-desc");
      var body = table.tBodies[0], rows = Array.prototype.slice.call(body.rows);
      var key = function (r) {
        var c = r.cells[col], v = c.getAttribute("data-sort");
        if (v === null) { v = c.textContent.trim(); }
        var f = parseFloat(v);
        return (v !== "" && isFinite(v)) ? f : v.toLowerCase();
      };
      rows.sort(function (a, b) {
        var x = key(a), y = key(b);
        if (typeof x !== typeof y) { x = String(x); y = String(y); }
        return (x < y ? -1 : x > y ? 1 : 0) * (asc ? 1 : -1);
      });
      rows.forEach(function (r) { body.appendChild(r); });
    });
  });
});
"""


def esc(value) -> str:
    """HTML-escape anything (None becomes an empty string)."""
    return "" if value is None else html.escape(str(value))


def fmt(value, digits: int = 3) -> str:
    """A number for a table: ``digits`` significant digits; text passes through."""
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "–"
        if value == 0:
            return "0"
        if abs(value) >= 1e5 or abs(value) < 1e-3:
            return f"{value:.{digits - 1}e}"
        return f"{value:.{digits}g}" if abs(value) < 10 ** digits else f"{value:.0f}"
    return str(value)


def badge(ok: bool | None, text: str | None = None) -> str:
    if ok is None:
        return f'<span class="badge warn">{esc(text or "N/A")}</span>'
    return (f'<span class="badge {"pass" if ok else "fail"}">'
            f'{esc(text or ("PASS" if ok else "FAIL"))}</span>')


def kv_table(rows: Iterable[tuple[str, object]], raw_html: bool = False) -> str:
    """Two-column key/value table; values escaped unless ``raw_html``."""
    body = "".join(f"<tr><th>{esc(k)}</th><td>{v if raw_html else esc(fmt(v))}</td></tr>"
                   for k, v in rows)
    return f'<table class="kv">{body}</table>'


def table(headers: Sequence[str], rows: Iterable[Sequence[object]], *, sortable: bool = False,
          numeric: Sequence[bool] | None = None, cls: str = "", table_id: str = "",
          raw_html: bool = False) -> str:
    """A data table; cells are formatted with :func:`fmt` and escaped.

    Numeric cells carry their exact value in ``data-sort`` so sorting is exact.
    With ``raw_html`` the cells are inserted as given (caller escapes).
    """
    numeric = list(numeric) if numeric is not None else [False] * len(headers)
    head = "".join(f'<th{" class=num" if n else ""} scope="col">{esc(h)}</th>'
                   for h, n in zip(headers, numeric))
    out = []
    for row in rows:
        cells = []
        for v, n in zip(row, numeric):
            text = v if raw_html and isinstance(v, str) else esc(fmt(v))
            if n and isinstance(v, (int, float)) and not isinstance(v, bool):
                cells.append(f'<td class="num" data-sort="{v!r}">{text}</td>')
            else:
                cells.append(f"<td>{text}</td>")
        out.append("<tr>" + "".join(cells) + "</tr>")
    classes = " ".join(c for c in ("sortable" if sortable else "", cls) if c)
    attrs = (f' class="{classes}"' if classes else "") + (f' id="{esc(table_id)}"'
                                                           if table_id else "")
    return f"<table{attrs}><thead><tr>{head}</tr></thead><tbody>{''.join(out)}</tbody></table>"


def img_tag(svg_text: str, alt: str) -> str:
    """An ``<img>`` holding an SVG document inline (base64 ``data:`` URI)."""
    b64 = base64.b64encode(svg_text.encode("utf-8")).decode("ascii")
    return f'<img alt="{esc(alt)}" src="data:image/svg+xml;base64,{b64}">'


def figure_html(svg_text: str, alt: str, caption: str | None = None) -> str:
    cap = f"<figcaption>{esc(caption)}</figcaption>" if caption else ""
    return f"<figure>{img_tag(svg_text, alt)}{cap}</figure>"


class FigureSink:
    """Collects figures for one report: SVG for the HTML page, and the PDF when asked.

    ``add(chart, alt, caption)`` returns the ``<figure>`` HTML of a
    :class:`~thermocal.reports.chart.Chart`; with a PDF open, the same chart is
    drawn by matplotlib onto a PDF page.
    """

    def __init__(self, pdf=None):
        self.pdf = pdf
        self.count = 0

    def add(self, chart: _chart.Chart, alt: str, caption: str | None = None) -> str:
        if self.pdf is not None:
            import matplotlib.pyplot as plt

            fig = _chart.to_matplotlib(chart)
            try:
                self.pdf.savefig(fig)
            finally:
                plt.close(fig)
        self.count += 1
        return figure_html(_chart.svg(chart), alt, caption)


@contextmanager
def pdf_pages(path: str | Path | None, title: str) -> Iterator[object]:
    """A matplotlib PdfPages writing to a temporary name, renamed on success."""
    if path is None:
        yield None
        return
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.backends.backend_pdf import PdfPages

    from thermocal.acquisition.samples import atomic_output

    with atomic_output(path) as tmp:
        with PdfPages(tmp, metadata={"Title": title, "Creator": "thermocal"}) as pdf:
            yield pdf


def text_page(pdf, title: str, lines: Sequence[str]) -> None:
    """A PDF page of plain text lines (the summary page of a PDF report)."""
    if pdf is None:
        return
    import textwrap

    import matplotlib.pyplot as plt

    wrapped: list[str] = []
    for line in lines:
        if line.startswith("# ") or len(line) <= 112:
            wrapped.append(line)
        else:
            indent = " " * (len(line) - len(line.lstrip()) + 4)
            wrapped += textwrap.wrap(line, 112, subsequent_indent=indent) or [""]
    fig = plt.figure(figsize=(8.27, 11.69))        # A4 portrait
    fig.text(0.07, 0.95, title, fontsize=16, weight="bold", va="top")
    y = 0.91
    for line in wrapped:
        bold = line.startswith("# ")
        fig.text(0.07, y, line[2:] if bold else line, fontsize=10.5 if bold else 9,
                 weight="bold" if bold else "normal", va="top", family="DejaVu Sans")
        y -= 0.022 if bold else 0.0165
        if y < 0.05:
            pdf.savefig(fig)
            plt.close(fig)
            fig = plt.figure(figsize=(8.27, 11.69))
            y = 0.95
    pdf.savefig(fig)
    plt.close(fig)


def page(title: str, body: str, *, footer: str = "", toc: Sequence[tuple[str, str]] = ()) -> str:
    """The whole HTML document: inline CSS and JS, nothing fetched."""
    nav = ""
    if toc:
        nav = '<nav class="toc">' + "".join(f'<a href="#{esc(a)}">{esc(t)}</a>'
                                            for a, t in toc) + "</nav>"
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<meta name="generator" content="thermocal">
<title>{esc(title)}</title>
<style>{CSS}</style></head>
<body>
{nav}
{body}
<footer>{footer}</footer>
<script>{SORT_JS}</script>
</body></html>
"""


def no_data(what: str) -> str:
    return f'<p class="note">{esc(what)}</p>'
