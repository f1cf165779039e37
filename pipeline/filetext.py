"""The text of the small files every unit gets, formatted without the general writers.

The validate stage's plot files and the export's tables, vectors and JSON documents
are written for every unit; formatting them here gives the same bytes for a
fraction of the CPU:

* CSV as ``DataFrame.to_csv`` writes it (pandas formats a float column with
  ``float_format % value``, NaN as the empty string, and writes the rows with the
  same ``csv`` writer) — without building a frame;
* JSON as ``json.dumps(obj, indent=2, allow_nan=False)`` writes it (the standard
  library's indenting encoder is pure Python, a generator per container).
"""
from __future__ import annotations

import csv
import io
import math
import re
from json.encoder import encode_basestring_ascii as _json_str

import numpy as np


def float_text(values, fmt: str) -> list[str]:
    """Numbers as ``DataFrame.to_csv(float_format=fmt)`` writes them (NaN: empty)."""
    return [fmt % v if v == v else "" for v in np.asarray(values, float).ravel().tolist()]


def csv_text(names: list[str], columns: list, formats: list | None = None) -> str:
    """CSV with a header line, '\\n' line ends and minimal quoting: what
    ``DataFrame.to_csv(index=False, lineterminator="\\n", float_format=fmt)`` writes.

    ``columns``: text columns (lists of str), or with ``formats`` (one per column) a
    column of numbers where its format is a ``%`` float format (``"%.17g"``; NaN as
    the empty string, as :func:`float_text`) and of text where it is None.  The rows
    are formatted by one ``%`` template, a number straight from its float (no
    per-value call)."""
    formats = formats or [None] * len(columns)
    specs, cols = [], []
    for col, fmt in zip(columns, formats):
        if fmt is None:
            cols.append(_csv_field(list(col), len(columns)))
            specs.append("%s")
            continue
        a = np.asarray(col, float).ravel()
        if np.isnan(a).any():               # a NaN is written empty, not 'nan'
            cols.append(float_text(a, fmt))
            specs.append("%s")
        else:
            cols.append(a.tolist())
            specs.append(fmt)
    head = ",".join(_csv_field(list(names), len(names))) + "\n"
    row = ",".join(specs)
    return head + "".join([row % r + "\n" for r in zip(*cols)])


def float_rows(rows, fmt: str) -> list[str]:
    """The rows of a 2-D array of numbers as CSV fields, ``fmt`` each, comma-separated (NaN
    empty, as :func:`float_text`): ``["1.5,2,3", …]``."""
    a = np.asarray(rows, float)
    if a.ndim != 2:
        raise ValueError(f"float_rows: a 2-D array, not {a.ndim}-D")
    if not a.shape[1]:
        return [""] * len(a)
    if np.isnan(a).any():
        return [",".join(r) for r in zip(*(float_text(c, fmt) for c in a.T))]
    row = ",".join([fmt] * a.shape[1])
    return [row % tuple(r) for r in a.tolist()]


_CSV_SPECIAL = re.compile(r'[,"\r\n]')       # what the csv writer may quote


def _csv_field(texts: list[str], n_fields: int) -> list[str]:
    """Text fields as the ``csv`` writer's minimal quoting writes them (the few that
    may need quotes written by it: one with a comma, quote or line end; an empty one
    alone on its line)."""
    bad = {t for t in set(texts) if _CSV_SPECIAL.search(t) or (n_fields == 1 and t == "")}
    if not bad:
        return texts
    quoted = {}
    for t in bad:       # alone on a line, as it is quoted among others (empty: only alone)
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerow([t])
        quoted[t] = buf.getvalue()[:-1]
    return [quoted.get(t, t) for t in texts]


def float_csv(columns: dict, fmt: str) -> str:
    """CSV of float columns ``{name: values}``, each number written with ``fmt``."""
    return csv_text(list(columns), list(columns.values()), [fmt] * len(columns))


class FloatRows(list):
    """Rows of floats (a list of lists, as ``ndarray.tolist()`` gives) that keep the repr
    text of their numbers, made once on first use (:meth:`texts`): a table several files
    write (the export's JSON document and C header) formats its numbers once — a float's
    shortest repr costs about 1 µs.  Read-only once made (the texts would not follow)."""

    __slots__ = ("_texts",)

    def __init__(self, rows):
        super().__init__(np.asarray(rows, float).tolist())
        self._texts = None

    def texts(self) -> list[list[str]]:
        """``float.__repr__`` of every number, row by row (a value repeated in the table is
        formatted once)."""
        if self._texts is None:
            flat = [v for r in self for v in r]
            memo = dict.fromkeys(flat)
            if 0.0 in memo or len(memo) == len(flat):       # 0.0 and -0.0: one key
                self._texts = [list(map(float.__repr__, r)) for r in self]
            else:
                for v in memo:
                    memo[v] = float.__repr__(v)
                self._texts = [[memo[v] for v in r] for r in self]
        return self._texts


def json_text(obj) -> str:
    """``json.dumps(obj, indent=2, allow_nan=False)``: the same text (dicts with str keys,
    lists, tuples, str, int, float, bool, None; anything else or a NaN/inf raises as
    json.dumps does)."""
    out: list[str] = []
    _json_value(obj, out, "\n")
    return "".join(out)


_INFINITIES = (math.inf, -math.inf)


def _json_value(o, out: list, nl: str) -> None:
    if type(o) is FloatRows and o and all(o):         # numbers already formatted
        inner, inner2 = nl + "  ", nl + "    "
        row = ("," + inner2).join
        out.append(_finite("[" + inner + ("," + inner).join(
            ["[" + inner2 + row(r) + inner + "]" for r in o.texts()]) + nl + "]"))
    elif type(o) is list and _all_floats(o):           # the common cases: numbers, rows
        inner = nl + "  "
        out.append(_finite("[" + inner + ("," + inner).join(map(float.__repr__, o)) + nl + "]"))
    elif type(o) is list and o and all(type(r) is list and _all_floats(r) for r in o):
        inner, inner2 = nl + "  ", nl + "    "
        row = ("," + inner2).join
        out.append(_finite("[" + inner + ("," + inner).join(
            ["[" + inner2 + row(map(float.__repr__, r)) + inner + "]" for r in o]) + nl + "]"))
    elif isinstance(o, str):
        out.append(_json_str(o))
    elif o is None:
        out.append("null")
    elif o is True:
        out.append("true")
    elif o is False:
        out.append("false")
    elif isinstance(o, int):
        out.append(int.__repr__(o))
    elif isinstance(o, float):
        out.append(_json_float(o))
    elif isinstance(o, (list, tuple)):
        if not o:
            out.append("[]")
            return
        inner = nl + "  "
        sep = "[" + inner
        for v in o:
            out.append(sep)
            sep = "," + inner
            _json_value(v, out, inner)
        out.append(nl + "]")
    elif isinstance(o, dict):
        if not o:
            out.append("{}")
            return
        inner = nl + "  "
        sep = "{" + inner
        for k, v in o.items():
            out.append(sep + _json_str(_json_key(k)) + ": ")
            sep = "," + inner
            _json_value(v, out, inner)
        out.append(nl + "}")
    else:
        raise TypeError(f"Object of type {type(o).__name__} is not JSON serializable")


_FLOAT = {float}


def _all_floats(values: list) -> bool:
    return bool(values) and set(map(type, values)) == _FLOAT


def _finite(text: str) -> str:
    """``text`` of float reprs, refused when one is NaN or ±inf (the only reprs with an n)."""
    if "n" in text:
        raise ValueError("Out of range float values are not JSON compliant: "
                         + next(w for w in ("nan", "-inf", "inf") if w in text))
    return text


def _json_float(o: float) -> str:
    if o != o or o in _INFINITIES:
        raise ValueError(f"Out of range float values are not JSON compliant: {o!r}")
    return float.__repr__(o)


def _json_key(k) -> str:
    """A dict key as json.dumps writes it (str, or a number, bool or None as text)."""
    if isinstance(k, str):
        return k
    if k is True or k is False or k is None:
        return {True: "true", False: "false", None: "null"}[k]
    if isinstance(k, int):
        return int.__repr__(k)
    if isinstance(k, float):
        return _json_float(k)
    raise TypeError(f"keys must be str, int, float, bool or None, not {type(k).__name__}")
