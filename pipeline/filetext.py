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
from json.encoder import encode_basestring_ascii as _json_str

import numpy as np


def float_text(values, fmt: str) -> list[str]:
    """Numbers as ``DataFrame.to_csv(float_format=fmt)`` writes them (NaN: empty)."""
    return [fmt % v if v == v else "" for v in np.asarray(values, float).ravel().tolist()]


def csv_text(names: list[str], columns: list[list]) -> str:
    """CSV of text columns with a header line, '\\n' line ends and minimal quoting: what
    ``DataFrame.to_csv(index=False, lineterminator="\\n")`` writes."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(names)
    w.writerows(zip(*columns))
    return buf.getvalue()


def float_csv(columns: dict, fmt: str) -> str:
    """CSV of float columns ``{name: values}``, each number written with ``fmt``."""
    return csv_text(list(columns), [float_text(v, fmt) for v in columns.values()])


def json_text(obj) -> str:
    """``json.dumps(obj, indent=2, allow_nan=False)``: the same text (dicts with str keys,
    lists, tuples, str, int, float, bool, None; anything else or a NaN/inf raises as
    json.dumps does)."""
    out: list[str] = []
    _json_value(obj, out, "\n")
    return "".join(out)


_INFINITIES = (math.inf, -math.inf)


def _json_value(o, out: list, nl: str) -> None:
    if type(o) is list and _all_floats(o):             # the common cases: numbers, rows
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
