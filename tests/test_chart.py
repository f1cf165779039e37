"""reports/chart.py: the hand-written SVG figures on awkward data (NaN, inf, one point,
constant or huge values, empty panels, markup in labels) stay well-formed, finite and
readable, and the same charts draw with matplotlib for the PDF."""
from __future__ import annotations

import math
import re
from xml.etree import ElementTree

import numpy as np
import pytest

from thermocal.reports.chart import (Band, Chart, Heat, Panel, Rule, Series, cmap_color,
                                     nice_ticks, svg, tick_labels, to_matplotlib)

NAN = float("nan")


def _coordinates(doc: str) -> str:
    """The SVG without its text (where 'nan' could be a word)."""
    return re.sub(r"<text[^>]*>[^<]*</text>|<title>[^<]*</title>", "", doc)


AWKWARD = [
    Panel("all NaN <&>", "x (s)", "y (m)", [Series([NAN, NAN], [NAN, NAN], "linepoints",
                                                   label="a & b <c>")]),
    Panel("one point", "x (s)", "y (m)", [Series([1.0], [2.0], "points", label="p")]),
    Panel("constant", "x (s)", "y (m)", [Series([0, 1, 2], [5, 5, 5], label="c")],
          hlines=[Rule(5.0)]),
    Panel("huge", "x (s)", "y (m)", [Series([1e9, 2e9], [-1e12, 1e12], label="h")]),
    Panel("tiny", "x (s)", "y (m)", [Series([0, 1e-9], [1e-12, 3e-12], label="t")]),
    Panel("empty", "x (s)", "y (m)", [], note="nothing to show here"),
    Panel("gaps", "x (s)", "y (m)", [Series([0, 1, None, 3], [1, None, 2, 3], "errorbar",
                                            label="e", yerr=[None, 1, 1, None])]),
    Panel("heat, no value", "x (s)", "y (m)",
          heat=Heat([0, 1, 2], [0, 1], [[None], [None]], clabel="c (1)", label="h",
                    annotate=2)),
    Panel("heat, one value", "x (s)", "y (m)",
          heat=Heat([0, 1, 2], [0, 1], [[3.0], [3.0]], clabel="c (1)", label="h", annotate=2)),
    Panel("bars", "x (s)", "number of units", [Series([0, 1, 2], [0, 0], "bars", label="b")],
          vlines=[Rule(NAN, label="limit")], bands=[Band(1, 2), Band(NAN, 1)]),
    Panel("inf", "x (s)", "y (m)", [Series([0, 1, 2], [1, math.inf, -math.inf], "linepoints",
                                           label="i")]),
    Panel("hbars", "number of units", "failure reason",
          [Series([3, 1], [0, 1], "hbars", label="failed")], yticks=[0, 1],
          yticklabels=["a <reason>", "b & c"]),
]


def test_awkward_data_gives_a_well_formed_finite_svg():
    doc = svg(Chart("edge <cases> & more", AWKWARD))
    ElementTree.fromstring(doc)
    assert not re.search(r"nan|inf", _coordinates(doc), re.I)
    assert "a &amp; b &lt;c&gt;" in doc and "edge &lt;cases&gt; &amp; more" in doc
    assert "nothing to show here" in doc
    # a rule at NaN is neither drawn nor listed in the legend
    assert ">limit<" not in doc


def test_the_same_charts_draw_with_matplotlib():
    import matplotlib.pyplot as plt

    fig = to_matplotlib(Chart("edge cases", AWKWARD))
    try:
        fig.canvas.draw()
        assert len([a for a in fig.axes if a.axison]) >= len(AWKWARD)
    finally:
        plt.close(fig)


def test_every_point_is_drawn():
    """Translucent dots are one element each (density shows); opaque markers one path."""
    x = np.linspace(0, 1, 1500)
    doc = svg(Chart("t", [Panel("p", "x (m)", "y (m)", [
        Series(x, x ** 2, "points", label="dots", alpha=.4),
        Series(x[:200], x[:200], "points", label="opaque", marker="s")])]))
    assert doc.count("<circle") == 1500
    assert len(re.findall(r"h0", doc)) >= 200


@pytest.mark.parametrize("lo, hi, want", [
    (-13.6, 62.3, ["0", "20", "40", "60"]),
    (0.0184, 0.02008, ["0.0185", "0.0190", "0.0195", "0.0200"]),
    (-1.2e-4, 2.1e-4, ["\u22121e\u22124", "0", "1e\u22124", "2e\u22124"]),
    (1e5, 3e5, ["1.0e5", "1.5e5", "2.0e5", "2.5e5", "3.0e5"]),
])
def test_ticks_are_round_and_labelled_with_just_enough_digits(lo, hi, want):
    t = nice_ticks(lo, hi)
    assert np.all((t >= lo) & (t <= hi))
    assert tick_labels(t) == want


def test_colour_map_ends():
    assert cmap_color("viridis", 0) == "#440154" and cmap_color("viridis", 1) == "#fde725"
    assert cmap_color("viridis", 2) == "#fde725"        # clipped
