"""pipeline.filetext writes what json.dumps(indent=2) and DataFrame.to_csv wrote."""
from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest

from thermocal.pipeline.filetext import csv_text, float_csv, float_rows, float_text, json_text


def test_json_text_is_json_dumps_with_indent_2():
    rng = np.random.default_rng(4)
    doc = {"format": "x", "n": 3, "ok": True, "no": False, "none": None, "empty": [],
           "nothing": {}, "text": "é \" \\ \n\t€", "rows": rng.normal(size=(40, 3)).tolist(),
           "column": (rng.normal(size=7) * 1e-300).tolist(), "mixed": [1, 2.5, "a", None, [],
                                                                      {"k": [1.0, -0.0]}],
           "tuple": (1.0, 2.0), "ragged": [[1.0, 2.0], [3.0]], "nested": [[[1.0]]],
           "big": 10 ** 30, "np": np.float64(0.1), "keys": {1: 2, 2.5: 3, None: 4, True: 5},
           "tiny": [5e-324, 1e308, -1e-7]}
    assert json_text(doc) == json.dumps(doc, indent=2, allow_nan=False)
    for v in ([], {}, 1.5, "s", [[]], [{}], [[1.0], []]):
        assert json_text(v) == json.dumps(v, indent=2, allow_nan=False)


@pytest.mark.parametrize("bad", [math.nan, [1.0, math.inf], [[1.0, -math.inf]], {"a": math.nan},
                                 [[1.0, 2.0], [math.nan, 1.0]]])
def test_json_text_refuses_what_json_dumps_refuses(bad):
    with pytest.raises(ValueError, match="not JSON compliant"):
        json.dumps(bad, allow_nan=False)
    with pytest.raises(ValueError, match="not JSON compliant"):
        json_text(bad)
    with pytest.raises(TypeError):
        json_text({"a": object()})


def test_csv_text_is_what_pandas_writes():
    rng = np.random.default_rng(1)
    cols = {"a": rng.normal(size=50), "b": np.full(50, np.nan), "c": rng.normal(size=50) * 1e9}
    cols["a"][:4] = [np.inf, -np.inf, 0.0, -0.0]
    for fmt in ("%.6g", "%.10g", "%.17g"):
        assert float_csv(cols, fmt) == pd.DataFrame(cols).to_csv(index=False, float_format=fmt,
                                                                 lineterminator="\n")
    text = csv_text(["s", "x"], [["a,b", 'q"', ""], float_text([1.0, np.nan, 2.0], "%.3g")])
    assert text == pd.DataFrame({"s": ["a,b", 'q"', ""], "x": [1.0, np.nan, 2.0]}).to_csv(
        index=False, float_format="%.3g", lineterminator="\n")


def test_csv_text_quotes_and_numbers_as_the_csv_writer_and_pandas():
    """Text fields the csv writer quotes (comma, quote, line ends; an empty one alone on
    its line) and number columns formatted by one row template, NaN empty."""
    import csv
    import io

    rng = np.random.default_rng(2)
    texts = ["a", "a,b", 'q"', "", "x\ny", "c\rd", " s", "t\tu", "nan", "%s", "é"]
    col = [texts[i] for i in rng.integers(0, len(texts), 60)]
    nums = rng.normal(size=60) * 10.0 ** rng.integers(-300, 300, 60)
    nums[[3, 7]] = np.nan
    nums[[5, 9, 11]] = [np.inf, -np.inf, -0.0]
    ints = rng.integers(-5, 5, 60).astype(float)
    for fmt in ("%.17g", "%.10g", "%r"):
        got = csv_text(["s", "x", "i"], [col, nums, ints], [None, fmt, fmt])
        want = pd.DataFrame({"s": col, "x": nums, "i": ints}).to_csv(
            index=False, float_format=fmt if fmt != "%r" else "%.17g", lineterminator="\n")
        if fmt != "%r":
            assert got == want
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(["s", "x", "i"])
        w.writerows(zip(col, float_text(nums, fmt), float_text(ints, fmt)))
        assert got == buf.getvalue()
    for one in ([""], ["a", ""], ["a,b"]):        # a single column: an empty field is ""
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerows([["h,1"]] + [[t] for t in one])
        assert csv_text(["h,1"], [one]) == buf.getvalue()
    assert csv_text(["a", "b"], [[], []], ["%.3g", None]) == "a,b\n"


def test_float_rows_are_the_rows_float_text_writes():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(30, 4)) * 10.0 ** rng.integers(-20, 20, (30, 4))
    for fmt in ("%.17g", "%.6g"):
        want = [",".join(r) for r in zip(*(float_text(c, fmt) for c in a.T))]
        assert float_rows(a, fmt) == want
    a[4, 2], a[7, 0] = np.nan, np.inf
    assert float_rows(a, "%.17g")[4].split(",")[2] == "" and \
        float_rows(a, "%.17g")[7].startswith("inf,")
    assert float_rows(np.zeros((2, 0)), "%g") == ["", ""] and float_rows(np.zeros((0, 3)),
                                                                          "%g") == []
    with pytest.raises(ValueError, match="2-D"):
        float_rows([1.0, 2.0], "%g")


def test_float_rows_write_what_json_dumps_writes_and_keep_their_texts():
    """A FloatRows table in a document: json_text writes what json.dumps writes for the
    plain lists (its numbers formatted once, repeated values once, -0.0 kept apart from
    0.0); a NaN or inf refused as json.dumps refuses it."""
    from thermocal.pipeline.filetext import FloatRows

    rng = np.random.default_rng(5)
    a = rng.normal(size=(20, 3))
    a[4] = [1.0, 1.0, 1.0]
    cases = [a, np.ones((7, 3)), np.repeat(a[:, :1], 3, axis=1),
             np.array([[0.0, -0.0, 1.0], [-0.0, 0.0, 1.0]]), np.zeros((0, 3))]
    for rows in cases:
        doc = {"t": {"bias": FloatRows(rows), "n": 1}}
        plain = {"t": {"bias": rows.tolist(), "n": 1}}
        assert json_text(doc) == json.dumps(plain, indent=2, allow_nan=False)
        assert doc["t"]["bias"] == rows.tolist()
        assert [[float(x) for x in r] for r in doc["t"]["bias"].texts()] == rows.tolist()
    assert FloatRows([[0.0, -0.0]]).texts() == [["0.0", "-0.0"]]
    for bad in (np.nan, np.inf):
        with pytest.raises(ValueError, match="not JSON compliant"):
            json_text({"b": FloatRows([[1.0, bad, 1.0], [1.0, 1.0, 1.0]])})
