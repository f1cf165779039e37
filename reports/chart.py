"""Figures as plain data, drawn as SVG for the HTML page and with matplotlib for the PDF.

A report builds a :class:`Chart` (a title and a grid of :class:`Panel`; each
panel has a title, axis labels with units, and its :class:`Series`, rules,
bands or heat map) from the numbers it was given.  :func:`svg` writes it as a
small self-contained SVG document by hand (no plotting library: a unit report's
seven figures take a few tens of milliseconds instead of seconds of matplotlib
layout and rasterisation), and :func:`to_matplotlib` draws the same chart as a
matplotlib figure for the PDF.  Both read only the chart: what is on the page
and in the PDF is the same data.

Geometry is fixed (no layout solver): each panel cell gets its title above,
tick labels and the axis label below and left, and its legend under the x axis
(never over the data); panels of one row share their plot-area top and height.
"""
from __future__ import annotations

import math
import textwrap
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

FONT = "DejaVu Sans,Verdana,Arial,Helvetica,sans-serif"
CHAR_W = 0.58            # average glyph width / font size (DejaVu Sans)
TICK_FS, LABEL_FS, TITLE_FS, SUPTITLE_FS, LEGEND_FS = 10.5, 11.5, 12, 14.5, 10.5
DASHES = {"": None, "-": None, "--": "6 4", ":": "1.5 3", "-.": "6 3 1.5 3"}
# colour maps as 11 anchors (0, 0.1, ... 1), interpolated linearly
CMAPS = {"viridis": ["#440154", "#482475", "#414487", "#355f8d", "#2a788e", "#21918c",
                     "#22a884", "#44bf70", "#7ad151", "#bddf26", "#fde725"],
         "magma_r": ["#fcfdbf", "#fecf92", "#fe9f6d", "#f7705c", "#de4968", "#b5367a",
                     "#8c2981", "#641a80", "#3b0f70", "#140e36", "#000004"]}


@dataclass
class Series:
    """One data series.  ``kind``: line, points, linepoints, bars (x = bin edges, one
    more than y), hbars (horizontal bars: y = positions, x = lengths) or errorbar
    (points joined by a line, ``yerr`` whiskers).  NaN breaks a line."""
    x: Sequence[float]
    y: Sequence[float]
    kind: str = "line"
    color: str = "#000000"
    label: str | None = None
    width: float = 1.4
    dash: str = ""
    marker: str = "o"            # o (dot), s (square), | (tick), x (cross)
    size: float = 4.0            # marker size in px
    alpha: float = 1.0
    yerr: Sequence[float] | None = None


@dataclass
class Rule:
    """A horizontal (``Panel.hlines``) or vertical (``Panel.vlines``) line across the plot."""
    value: float
    color: str = "#000000"
    width: float = 0.8
    dash: str = ""
    label: str | None = None


@dataclass
class Band:
    """A horizontal band between ``lo`` and ``hi`` across the plot."""
    lo: float
    hi: float
    color: str = "#D55E00"
    alpha: float = 0.1
    label: str | None = None


@dataclass
class Heat:
    """A heat map: ``values[i][j]`` fills x_edges[i..i+1] × y_edges[j..j+1]; NaN or None
    cells stay white.  ``annotate`` writes each cell's value (significant digits)."""
    x_edges: Sequence[float]
    y_edges: Sequence[float]
    values: Sequence[Sequence[float | None]]
    cmap: str = "viridis"
    clabel: str = ""
    annotate: int = 0
    label: str | None = None     # legend entry


@dataclass
class Panel:
    title: str
    xlabel: str
    ylabel: str
    series: list[Series] = field(default_factory=list)
    hlines: list[Rule] = field(default_factory=list)
    vlines: list[Rule] = field(default_factory=list)
    bands: list[Band] = field(default_factory=list)
    heat: Heat | None = None
    xlim: tuple[float, float] | None = None
    ylim: tuple[float, float] | None = None
    xticks: Sequence[float] | None = None
    xticklabels: Sequence[str] | None = None
    yticks: Sequence[float] | None = None
    yticklabels: Sequence[str] | None = None
    equal: bool = False          # same data units per pixel on x and y
    note: str | None = None      # grey text in the middle (e.g. why there is no data)

    def has_data(self) -> bool:
        return bool(self.heat) or any(len(np.asarray(s.x)) for s in self.series)

    def legend(self) -> list[tuple[str, object]]:
        items = [(s.label, s) for s in self.series if s.label]
        items += [(r.label, r) for r in _finite_rules(self.hlines + self.vlines) if r.label]
        items += [(b.label, b) for b in _finite_bands(self.bands) if b.label]
        if self.heat is not None and self.heat.label:
            items.append((self.heat.label, self.heat))
        return items


@dataclass
class Chart:
    title: str
    panels: list[Panel]
    cols: int = 3
    width: int = 1110            # px (the page's content width)
    plot_height: int = 210       # px of each panel's plot area
    sharex: bool = False         # one column of panels over a common x axis


# ----------------------------------------------------------------------------- numbers
def _arr(x) -> np.ndarray:
    return np.asarray([np.nan if v is None else v for v in x] if isinstance(x, list) else x,
                      dtype=float).ravel()


def nice_ticks(lo: float, hi: float, n: int = 5) -> np.ndarray:
    """About ``n`` round tick values inside [lo, hi] (steps 1, 2, 2.5, 5 × 10^k)."""
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return np.array([lo]) if math.isfinite(lo) else np.array([])
    raw = (hi - lo) / max(1, n)
    mag = 10.0 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw * 0.999)
    start = math.ceil(lo / step - 1e-9) * step
    ticks = start + step * np.arange(int(math.floor((hi - start) / step + 1e-9)) + 1)
    ticks[np.abs(ticks) < step * 1e-9] = 0.0
    return ticks


def tick_labels(ticks: np.ndarray) -> list[str]:
    """Labels with just enough decimals; scientific for very small or large values."""
    if not len(ticks):
        return []
    big = float(np.max(np.abs(ticks)))
    step = float(np.min(np.diff(ticks))) if len(ticks) > 1 else max(big, 1e-300)
    if big >= 1e5 or 0 < big < 1e-3:
        for k in range(0, 4):            # fewest mantissa digits that keep the ticks exact
            if all(abs(float(f"{t:.{k}e}") - t) < step * 1e-6 for t in ticks):
                break
        return ["0" if t == 0 else _minus(_short_exp(f"{t:.{k}e}")) for t in ticks]
    for d in range(0, 8):
        if np.all(np.abs(np.round(ticks, d) - ticks) < step * 1e-6):
            break
    return [_minus(f"{t:.{d}f}") for t in ticks]


def _short_exp(s: str) -> str:
    """'1.5e-04' -> '1.5e-4'."""
    m, e = s.split("e")
    return f"{m}e{int(e)}"


def _minus(s: str) -> str:
    return s.replace("-", "\u2212")


def _limits(vals: list[np.ndarray], pad: float = 0.07) -> tuple[float, float]:
    v = np.concatenate([a[np.isfinite(a)] for a in vals]) if vals else np.array([])
    v = v[np.isfinite(v)]
    if not v.size:
        return 0.0, 1.0
    lo, hi = float(v.min()), float(v.max())
    if hi == lo:
        d = abs(lo) * 0.05 or 0.5
        return lo - d, hi + d
    d = (hi - lo) * pad
    return lo - d, hi + d


def _data_limits(p: Panel) -> tuple[tuple[float, float], tuple[float, float]]:
    xs, ys = [], []
    for s in p.series:
        x, y = _arr(s.x), _arr(s.y)
        if s.kind == "bars":
            xs.append(x)
            ys += [y, np.zeros(1)]
        elif s.kind == "hbars":
            xs += [x, np.zeros(1)]
            ys += [y - 0.5, y + 0.5]
        else:
            xs.append(x)
            ys.append(y)
            if s.yerr is not None:
                e = np.nan_to_num(_arr(s.yerr))
                ys += [y - e, y + e]
    xs += [np.array([r.value], float) for r in _finite_rules(p.vlines)]
    ys += [np.array([r.value], float) for r in _finite_rules(p.hlines)]
    ys += [np.array([b.lo, b.hi], float) for b in _finite_bands(p.bands)]
    if p.heat is not None:
        xs.append(_arr(p.heat.x_edges))
        ys.append(_arr(p.heat.y_edges))
    pad = 0.0 if p.heat is not None else 0.07
    xl = p.xlim or _limits(xs, pad)
    yl = p.ylim or _limits(ys, pad)
    return (float(xl[0]), float(xl[1])), (float(yl[0]), float(yl[1]))


def cmap_color(name: str, f: float) -> str:
    anchors = CMAPS[name]
    f = min(1.0, max(0.0, f)) * (len(anchors) - 1)
    i = min(int(f), len(anchors) - 2)
    a, b = anchors[i], anchors[i + 1]
    t = f - i
    rgb = [round(int(a[k:k + 2], 16) * (1 - t) + int(b[k:k + 2], 16) * t) for k in (1, 3, 5)]
    return "#%02x%02x%02x" % tuple(rgb)


# ----------------------------------------------------------------------------- SVG
def _x(s) -> str:
    """XML-escape text."""
    return (str(s).replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
            .replace('"', "&quot;"))


def _w(text: str, fs: float) -> float:
    return len(text) * fs * CHAR_W


def _wrap(text: str, width_px: float, fs: float) -> list[str]:
    return textwrap.wrap(text, max(10, int(width_px / (fs * CHAR_W)))) or [""]


def _num(a: np.ndarray) -> list[str]:
    return [f"{v:.1f}" for v in a]


def _stroke(color: str, width: float, dash: str = "", alpha: float = 1.0) -> str:
    out = f'stroke="{color}" stroke-width="{width:g}" fill="none"'
    if DASHES.get(dash):
        out += f' stroke-dasharray="{DASHES[dash]}"'
    if alpha < 1:
        out += f' stroke-opacity="{alpha:g}"'
    return out


def _finite_rules(rules: list[Rule]) -> list[Rule]:
    return [r for r in rules if r.value is not None and math.isfinite(r.value)]


def _finite_bands(bands: list[Band]) -> list[Band]:
    return [b for b in bands if all(v is not None and math.isfinite(v) for v in (b.lo, b.hi))]


class _Frame:
    """Maps data to pixels for one panel's plot area."""

    def __init__(self, x0, y0, w, h, xl, yl):
        self.x0, self.y0, self.w, self.h = x0, y0, w, h
        self.xl, self.yl = xl, yl

    def px(self, x):
        return self.x0 + (np.asarray(x, float) - self.xl[0]) / (self.xl[1] - self.xl[0]) * self.w

    def py(self, y):
        return self.y0 + self.h - (np.asarray(y, float) - self.yl[0]) / (
            self.yl[1] - self.yl[0]) * self.h


def _line_path(fx: np.ndarray, fy: np.ndarray) -> str:
    ok = np.isfinite(fx) & np.isfinite(fy)
    parts, pen = [], False
    sx, sy = _num(np.where(ok, fx, 0)), _num(np.where(ok, fy, 0))
    for k in range(len(fx)):
        if not ok[k]:
            pen = False
            continue
        parts.append(("L" if pen else "M") + sx[k] + " " + sy[k])
        pen = True
    return "".join(parts)


def _markers(fx, fy, s: Series) -> str:
    ok = np.isfinite(fx) & np.isfinite(fy)
    fx, fy = fx[ok], fy[ok]
    if not fx.size:
        return ""
    size = s.size
    if s.marker == "o" and s.alpha < 1:      # separate dots so overlaps show density
        r = f"{size / 2:g}"
        dots = "".join(f'<circle cx="{a}" cy="{b}" r="{r}"/>'
                       for a, b in zip(_num(fx), _num(fy)))
        return f'<g fill="{s.color}" fill-opacity="{s.alpha:g}">{dots}</g>'
    if s.marker in ("o", "s"):
        d = "".join(f"M{a} {b}h0" for a, b in zip(_num(fx), _num(fy)))
        cap = "round" if s.marker == "o" else "square"
        return (f'<path d="{d}" {_stroke(s.color, size, alpha=s.alpha)} '
                f'stroke-linecap="{cap}"/>')
    h = size / 2
    if s.marker == "|":
        d = "".join(f"M{a} {b}v{size:g}" for a, b in zip(_num(fx), _num(fy - h)))
        return f'<path d="{d}" {_stroke(s.color, 1.2, alpha=s.alpha)}/>'
    d = "".join(f"M{a} {b}l{size:g} {size:g}m0 -{size:g}l-{size:g} {size:g}"
                for a, b in zip(_num(fx - h), _num(fy - h)))
    return f'<path d="{d}" {_stroke(s.color, 2, alpha=s.alpha)}/>'


def _series_svg(s: Series, f: _Frame) -> str:
    x, y = _arr(s.x), _arr(s.y)
    out = []
    if s.kind == "bars":
        base = f.py(0.0)
        top = f.py(y)
        left, right = f.px(x[:-1]), f.px(x[1:])
        rects = "".join(
            f'<rect x="{a:.1f}" y="{min(t, base):.1f}" width="{max(r - a, 0.5):.1f}" '
            f'height="{abs(base - t):.1f}"/>'
            for a, r, t in zip(left, right, top) if math.isfinite(t))
        return (f'<g fill="{s.color}" fill-opacity="{s.alpha:g}" stroke="#ffffff" '
                f'stroke-width="0.5">{rects}</g>')
    if s.kind == "hbars":
        x0 = f.px(0.0)
        hpx = 0.7 * abs(f.py(0.0) - f.py(1.0))
        rects = "".join(
            f'<rect x="{min(x0, e):.1f}" y="{c - hpx / 2:.1f}" width="{abs(e - x0):.1f}" '
            f'height="{hpx:.1f}"/>' for e, c in zip(f.px(x), f.py(y)))
        return f'<g fill="{s.color}" fill-opacity="{s.alpha:g}">{rects}</g>'
    fx, fy = f.px(x), f.py(y)
    if s.yerr is not None:
        e = np.nan_to_num(_arr(s.yerr))
        lo, hi = f.py(y - e), f.py(y + e)
        d = "".join(f"M{a:.1f} {b:.1f}V{c:.1f}M{a - 3:.1f} {b:.1f}h6M{a - 3:.1f} {c:.1f}h6"
                    for a, b, c, ee in zip(fx, lo, hi, e)
                    if ee > 0 and np.isfinite(a) and np.isfinite(b) and np.isfinite(c))
        if d:
            out.append(f'<path d="{d}" {_stroke(s.color, 1)}/>')
    if s.kind in ("line", "linepoints", "errorbar"):
        d = _line_path(fx, fy)
        if d:
            out.append(f'<path d="{d}" {_stroke(s.color, s.width, s.dash, s.alpha)} '
                       'stroke-linejoin="round"/>')
    if s.kind in ("points", "linepoints", "errorbar"):
        out.append(_markers(fx, fy, s))
    return "".join(out)


def _heat_svg(h: Heat, f: _Frame) -> tuple[str, float, float]:
    v = np.array([[np.nan if c is None else c for c in row] for row in h.values], float)
    ok = np.isfinite(v)
    lo, hi = (float(v[ok].min()), float(v[ok].max())) if ok.any() else (0.0, 1.0)
    span = (hi - lo) or 1.0
    xe, ye = f.px(_arr(h.x_edges)), f.py(_arr(h.y_edges))
    mean = float(v[ok].mean()) if ok.any() else 0.0
    cells, notes = [], []
    for i in range(v.shape[0]):
        for j in range(v.shape[1]):
            if not ok[i, j]:
                continue
            x0, x1 = sorted((xe[i], xe[i + 1]))
            y0, y1 = sorted((ye[j], ye[j + 1]))
            cells.append(f'<rect x="{x0:.1f}" y="{y0:.1f}" width="{x1 - x0 + .3:.1f}" '
                         f'height="{y1 - y0 + .3:.1f}" '
                         f'fill="{cmap_color(h.cmap, (v[i, j] - lo) / span)}"/>')
            if h.annotate:
                col = "#ffffff" if v[i, j] > mean else "#000000"
                notes.append(f'<text x="{(x0 + x1) / 2:.1f}" y="{(y0 + y1) / 2 + 4:.1f}" '
                             f'fill="{col}" text-anchor="middle" font-size="{TICK_FS}">'
                             f'{_x(_sig(v[i, j], h.annotate))}</text>')
    return "".join(cells) + "".join(notes), lo, hi


def _sig(v: float, digits: int) -> str:
    if v == 0:
        return "0"
    if abs(v) >= 1e5 or abs(v) < 1e-3:
        return _minus(f"{v:.{digits - 1}e}")
    return _minus(f"{v:.{digits}g}")


def _legend_swatch(item, x: float, y: float) -> str:
    if isinstance(item, Series):
        if item.kind in ("bars", "hbars"):
            return f'<rect x="{x:.1f}" y="{y - 5:.1f}" width="18" height="10" fill="{item.color}"/>'
        out = ""
        if item.kind in ("line", "linepoints", "errorbar"):
            out += (f'<path d="M{x:.1f} {y:.1f}h20" '
                    f'{_stroke(item.color, max(item.width, 1.2), item.dash)}/>')
        if item.kind in ("points", "linepoints", "errorbar"):
            one = Series([0], [0], kind="points", color=item.color, marker=item.marker,
                         size=min(9.0, max(item.size * 1.5, 6.0)))
            out += _markers(np.array([x + 10]), np.array([y]), one)
        return out
    if isinstance(item, Rule):
        return f'<path d="M{x:.1f} {y:.1f}h20" {_stroke(item.color, max(item.width, 1.2), item.dash)}/>'
    if isinstance(item, Band):
        return (f'<rect x="{x:.1f}" y="{y - 5:.1f}" width="20" height="10" fill="{item.color}" '
                f'fill-opacity="{max(item.alpha, .2):g}"/>')
    return (f'<rect x="{x + 4:.1f}" y="{y - 6:.1f}" width="12" height="12" '
            f'fill="{cmap_color(item.cmap, .7)}"/>')


def _legend_rows(items, width: float) -> list[list[tuple[str, object, float]]]:
    rows, cur, used = [], [], 0.0
    for text, item in items:
        w = 26 + _w(text, LEGEND_FS) + 14
        if cur and used + w > width:
            rows.append(cur)
            cur, used = [], 0.0
        cur.append((text, item, used))
        used += w
    if cur:
        rows.append(cur)
    return rows


@dataclass
class _Cell:
    panel: Panel
    xl: tuple
    yl: tuple
    xt: np.ndarray
    xtl: list
    yt: np.ndarray
    ytl: list
    left: float
    right: float
    title: list
    legend: list
    bottom: float


def _cell(p: Panel, cell_w: float, show_xlabels: bool) -> _Cell:
    xl, yl = _data_limits(p)
    if p.xticks is not None:
        xt = _arr(p.xticks)
        xtl = list(p.xticklabels) if p.xticklabels is not None else tick_labels(xt)
    else:
        xt = nice_ticks(*xl)
        xtl = tick_labels(xt)
    if p.yticks is not None:
        yt = _arr(p.yticks)
        ytl = list(p.yticklabels) if p.yticklabels is not None else tick_labels(yt)
    else:
        yt = nice_ticks(*yl, n=4)
        ytl = tick_labels(yt)
    left = 8 + LABEL_FS + 8 + max([_w(t, TICK_FS) for t in ytl] + [10]) + 6
    right = 12 + (78 if p.heat is not None and p.heat.clabel else 0)
    title = _wrap(p.title, cell_w - 16, TITLE_FS)
    legend = _legend_rows(p.legend(), cell_w - left - right + 40)
    rotated = p.xticklabels is not None and max((len(t) for t in xtl), default=0) > 6
    tick_h = (max(_w(t, TICK_FS) for t in xtl) * 0.5 + 14) if rotated and xtl else 16
    bottom = 4 + (tick_h if show_xlabels else 2) + (LABEL_FS + 8 if show_xlabels else 0)
    bottom += 16 * len(legend) + (6 if legend else 0)
    return _Cell(p, xl, yl, xt, xtl, yt, ytl, left, right, title, legend, bottom)


def _panel_svg(c: _Cell, ox: float, oy: float, cw: float, top: float, ph: float,
               idx: int, show_xlabels: bool) -> str:
    p = c.panel
    x0, y0 = ox + c.left, oy + top
    pw = cw - c.left - c.right
    xl, yl = c.xl, c.yl
    if p.equal:        # widen the narrower data range so both axes have the same scale
        upx = max((xl[1] - xl[0]) / pw, (yl[1] - yl[0]) / ph)
        xm, ym = sum(xl) / 2, sum(yl) / 2
        xl = (xm - upx * pw / 2, xm + upx * pw / 2)
        yl = (ym - upx * ph / 2, ym + upx * ph / 2)
        c.xt, c.yt = nice_ticks(*xl), nice_ticks(*yl, n=4)
        c.xtl, c.ytl = tick_labels(c.xt), tick_labels(c.yt)
    f = _Frame(x0, y0, pw, ph, xl, yl)
    o = []
    for k, line in enumerate(c.title):
        o.append(f'<text x="{ox + cw / 2:.1f}" y="{oy + 16 + 15 * k:.1f}" text-anchor="middle" '
                 f'font-size="{TITLE_FS}">{_x(line)}</text>')
    o.append(f'<clipPath id="c{idx}"><rect x="{x0:.1f}" y="{y0:.1f}" width="{pw:.1f}" '
             f'height="{ph:.1f}"/></clipPath>')
    # grid and ticks
    grid, ticks = [], []
    rotated = p.xticklabels is not None and max((len(t) for t in c.xtl), default=0) > 6
    for t, lab in zip(f.px(c.xt), c.xtl):
        if not (x0 - .5 <= t <= x0 + pw + .5):
            continue
        grid.append(f"M{t:.1f} {y0:.1f}v{ph:.1f}")
        ticks.append(f"M{t:.1f} {y0 + ph:.1f}v4")
        if show_xlabels:
            if rotated:
                o.append(f'<text x="{t:.1f}" y="{y0 + ph + 14:.1f}" text-anchor="end" '
                         f'font-size="{TICK_FS}" transform="rotate(-30 {t:.1f} '
                         f'{y0 + ph + 14:.1f})">{_x(lab)}</text>')
            else:
                o.append(f'<text x="{t:.1f}" y="{y0 + ph + 15:.1f}" text-anchor="middle" '
                         f'font-size="{TICK_FS}">{_x(lab)}</text>')
    for t, lab in zip(f.py(c.yt), c.ytl):
        if not (y0 - .5 <= t <= y0 + ph + .5):
            continue
        grid.append(f"M{x0:.1f} {t:.1f}h{pw:.1f}")
        ticks.append(f"M{x0:.1f} {t:.1f}h-4")
        o.append(f'<text x="{x0 - 6:.1f}" y="{t + 3.5:.1f}" text-anchor="end" '
                 f'font-size="{TICK_FS}">{_x(lab)}</text>')
    if p.heat is None and grid:
        o.append(f'<path d="{"".join(grid)}" stroke="#000000" stroke-opacity="0.12" '
                 'stroke-width="1"/>')
    o.append(f'<g clip-path="url(#c{idx})">')
    for b in _finite_bands(p.bands):
        ya, yb = sorted((float(f.py(b.lo)), float(f.py(b.hi))))
        o.append(f'<rect x="{x0:.1f}" y="{ya:.1f}" width="{pw:.1f}" height="{yb - ya:.1f}" '
                 f'fill="{b.color}" fill-opacity="{b.alpha:g}"/>')
    lo = hi = None
    if p.heat is not None:
        cells, lo, hi = _heat_svg(p.heat, f)
        o.append(cells)
    for s in p.series:
        o.append(_series_svg(s, f))
    for r in _finite_rules(p.hlines):
        o.append(f'<path d="M{x0:.1f} {float(f.py(r.value)):.1f}h{pw:.1f}" '
                 f'{_stroke(r.color, r.width, r.dash)}/>')
    for r in _finite_rules(p.vlines):
        o.append(f'<path d="M{float(f.px(r.value)):.1f} {y0:.1f}v{ph:.1f}" '
                 f'{_stroke(r.color, r.width, r.dash)}/>')
    o.append("</g>")
    if p.note:
        lines = _wrap(p.note, pw - 20, LABEL_FS)
        for k, line in enumerate(lines):
            o.append(f'<text x="{x0 + pw / 2:.1f}" '
                     f'y="{y0 + ph / 2 + 15 * (k - (len(lines) - 1) / 2) + 4:.1f}" '
                     f'text-anchor="middle" font-size="{LABEL_FS}" fill="#777777">'
                     f'{_x(line)}</text>')
    o.append(f'<rect x="{x0:.1f}" y="{y0:.1f}" width="{pw:.1f}" height="{ph:.1f}" '
             f'fill="none" stroke="#333333" stroke-width="1"/>')
    if ticks:
        o.append(f'<path d="{"".join(ticks)}" stroke="#333333" stroke-width="1"/>')
    # axis labels
    ylx, yly = ox + 8 + LABEL_FS, y0 + ph / 2
    o.append(f'<text x="{ylx:.1f}" y="{yly:.1f}" text-anchor="middle" font-size="{LABEL_FS}" '
             f'transform="rotate(-90 {ylx:.1f} {yly:.1f})">{_x(p.ylabel)}</text>')
    rotated_h = (max(_w(t, TICK_FS) for t in c.xtl) * 0.5 + 14) if rotated and c.xtl else 16
    yb = y0 + ph + 4 + rotated_h
    if show_xlabels:
        yb += LABEL_FS + 2
        o.append(f'<text x="{x0 + pw / 2:.1f}" y="{yb:.1f}" text-anchor="middle" '
                 f'font-size="{LABEL_FS}">{_x(p.xlabel)}</text>')
        yb += 6
    if p.heat is not None and p.heat.clabel:
        o.append(_colorbar(p.heat, x0 + pw + 10, y0, ph, lo, hi, idx))
    # legend, under the axis
    for row in c.legend:
        yb += 16
        for text, item, dx in row:
            lx = ox + c.left - 40 + dx + 4
            lx = max(ox + 4, lx)
            o.append(_legend_swatch(item, lx, yb - 4))
            o.append(f'<text x="{lx + 26:.1f}" y="{yb:.1f}" font-size="{LEGEND_FS}">'
                     f'{_x(text)}</text>')
    return "".join(o)


def _colorbar(h: Heat, x: float, y: float, ph: float, lo, hi, idx: int) -> str:
    stops = "".join(f'<stop offset="{k / 10:g}" stop-color="{c}"/>'
                    for k, c in enumerate(CMAPS[h.cmap]))
    o = [f'<linearGradient id="g{idx}" x1="0" y1="1" x2="0" y2="0">{stops}</linearGradient>',
         f'<rect x="{x:.1f}" y="{y:.1f}" width="12" height="{ph:.1f}" fill="url(#g{idx})" '
         'stroke="#333333" stroke-width="0.8"/>']
    t = nice_ticks(lo, hi, 4) if hi > lo else np.array([lo])
    for v, lab in zip(t, tick_labels(t)):
        yy = y + ph - ((v - lo) / (hi - lo) * ph if hi > lo else ph / 2)
        o.append(f'<path d="M{x + 12:.1f} {yy:.1f}h4" stroke="#333333"/>'
                 f'<text x="{x + 18:.1f}" y="{yy + 3.5:.1f}" font-size="{TICK_FS}">'
                 f'{_x(lab)}</text>')
    lx, ly = x + 66, y + ph / 2
    o.append(f'<text x="{lx:.1f}" y="{ly:.1f}" text-anchor="middle" font-size="{TICK_FS}" '
             f'transform="rotate(-90 {lx:.1f} {ly:.1f})">{_x(h.clabel)}</text>')
    return "".join(o)


def svg(chart: Chart) -> str:
    """The chart as one SVG document (fixed geometry, no scripts, nothing fetched)."""
    cols = max(1, min(chart.cols, len(chart.panels)))
    cw = chart.width / cols
    title = _wrap(chart.title, chart.width - 20, SUPTITLE_FS)
    y = 10 + 19 * len(title)
    out = [f'<text x="{chart.width / 2:.1f}" y="{22 + 19 * k}" text-anchor="middle" '
           f'font-size="{SUPTITLE_FS}" font-weight="bold">{_x(line)}</text>'
           for k, line in enumerate(title)]
    panels = chart.panels
    idx = 0
    for r0 in range(0, len(panels), cols):
        row = panels[r0:r0 + cols]
        last_row = r0 + cols >= len(panels)
        show = [not chart.sharex or last_row for _ in row]
        cells = [_cell(p, cw, s) for p, s in zip(row, show)]
        top = 8 + 15 * max(len(c.title) for c in cells)
        bottom = max(c.bottom for c in cells)
        ph = chart.plot_height
        for k, (c, s) in enumerate(zip(cells, show)):
            out.append(_panel_svg(c, k * cw, y, cw, top, ph, idx, s))
            idx += 1
        y += top + ph + bottom + 14
    height = int(math.ceil(y + 4))
    return (f'<svg xmlns="http://www.w3.org/2000/svg" width="{chart.width}" height="{height}" '
            f'viewBox="0 0 {chart.width} {height}" font-family="{FONT}" fill="#1b1b1b">'
            f'<title>{_x(chart.title)}</title>'
            f'<rect width="100%" height="100%" fill="#ffffff"/>{"".join(out)}</svg>')


# ----------------------------------------------------------------------------- matplotlib
MPL_DASH = {"": "-", "-": "-", "--": "--", ":": ":", "-.": "-."}


def to_matplotlib(chart: Chart):
    """The same chart as a matplotlib figure (for the PDF); the caller closes it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LinearSegmentedColormap

    cols = max(1, min(chart.cols, len(chart.panels)))
    rows = math.ceil(len(chart.panels) / cols)
    # fixed geometry in inches (a layout engine would double the drawing time)
    ph, gap_h, gap_w = chart.plot_height / 90, 0.85, 0.9
    width, height = chart.width / 90, (ph + gap_h) * rows + 0.4
    fig, axs = plt.subplots(rows, cols, figsize=(width, height), squeeze=False,
                            sharex=chart.sharex)
    aw = (width - 1.05 - (cols - 1) * gap_w) / cols
    cbar = any(p.heat is not None and p.heat.clabel for p in chart.panels)
    fig.subplots_adjust(left=0.8 / width, right=1 - (0.25 + .6 * cbar) / width,
                        top=1 - 0.7 / height, bottom=0.6 / height, hspace=gap_h / ph,
                        wspace=gap_w / aw)
    fig.suptitle(chart.title, fontsize=11, weight="bold")
    for ax in list(axs.flat)[len(chart.panels):]:
        ax.axis("off")
    for ax, p in zip(axs.flat, chart.panels):
        for b in _finite_bands(p.bands):
            ax.axhspan(b.lo, b.hi, color=b.color, alpha=b.alpha, label=b.label)
        if p.heat is not None:
            h = p.heat
            v = np.array([[np.nan if c is None else c for c in r] for r in h.values], float)
            cm = LinearSegmentedColormap.from_list(h.cmap, CMAPS[h.cmap])
            mesh = ax.pcolormesh(_arr(h.x_edges), _arr(h.y_edges), v.T, cmap=cm,
                                 shading="flat")
            if h.clabel:
                fig.colorbar(mesh, ax=ax).set_label(h.clabel, fontsize=8)
            if h.annotate:
                xe, ye = _arr(h.x_edges), _arr(h.y_edges)
                for i in range(v.shape[0]):
                    for j in range(v.shape[1]):
                        if np.isfinite(v[i, j]):
                            ax.text((xe[i] + xe[i + 1]) / 2, (ye[j] + ye[j + 1]) / 2,
                                    _sig(v[i, j], h.annotate), ha="center", va="center",
                                    fontsize=7, color="white" if v[i, j] > np.nanmean(v)
                                    else "black")
            if h.label:
                ax.plot([], [], "s", color=cmap_color(h.cmap, .7), label=h.label)
        for s in p.series:
            x, y = _arr(s.x), _arr(s.y)
            kw = {"color": s.color, "alpha": s.alpha, "label": s.label}
            if s.kind == "bars":
                ax.bar(x[:-1], y, width=np.diff(x), align="edge", edgecolor="white",
                       linewidth=.4, **kw)
            elif s.kind == "hbars":
                ax.barh(y, x, height=.7, **kw)
            elif s.kind == "errorbar":
                ax.errorbar(x, y, yerr=None if s.yerr is None else np.nan_to_num(_arr(s.yerr)),
                            fmt="o-", ms=s.size * .75, capsize=3, lw=s.width, **kw)
            else:
                mk = {"o": "o", "s": "s", "|": "|", "x": "X"}[s.marker]
                fmt = {"line": MPL_DASH[s.dash], "points": mk,
                       "linepoints": mk + MPL_DASH[s.dash]}[s.kind]
                ax.plot(x, y, fmt, lw=s.width, ms=s.size * .75, **kw)
        for r in _finite_rules(p.hlines):
            ax.axhline(r.value, color=r.color, lw=r.width, ls=MPL_DASH[r.dash], label=r.label)
        for r in _finite_rules(p.vlines):
            ax.axvline(r.value, color=r.color, lw=r.width, ls=MPL_DASH[r.dash], label=r.label)
        if p.note:
            ax.text(.5, .5, "\n".join(textwrap.wrap(p.note, 40)), ha="center", va="center",
                    transform=ax.transAxes, color="#777", fontsize=8)
        if p.xlim or p.heat is not None:
            ax.set_xlim(*_data_limits(p)[0])
        if p.ylim or p.heat is not None:
            ax.set_ylim(*_data_limits(p)[1])
        if p.xticks is not None:
            ax.set_xticks(list(p.xticks))
            if p.xticklabels is not None:
                ax.set_xticklabels(list(p.xticklabels), rotation=30, ha="right")
        if p.yticks is not None:
            ax.set_yticks(list(p.yticks))
            if p.yticklabels is not None:
                ax.set_yticklabels(list(p.yticklabels))
        if p.equal:
            ax.set_aspect("equal", adjustable="datalim")
        ax.set_title("\n".join(textwrap.wrap(p.title, 60)), fontsize=8.5)
        if not chart.sharex or ax in axs[-1]:
            ax.set_xlabel(p.xlabel, fontsize=8)
        ax.set_ylabel(p.ylabel, fontsize=8)
        ax.tick_params(labelsize=7)
        if p.heat is None:
            ax.grid(alpha=.3)
        if p.legend():
            ax.legend(fontsize=6.5, loc="best")
    return fig
