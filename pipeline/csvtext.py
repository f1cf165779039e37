"""CSV text as ``DataFrame.to_csv`` writes it, from columns, without building a frame.

The validate stage's plot files and the export's tables and test vectors are small
CSVs written for every unit; formatting them here costs a fraction of what pandas
spends setting up a frame and its writer, and gives the same bytes (pandas formats
a float column with ``float_format % value``, NaN as the empty string, and writes
the rows with the same ``csv`` writer).
"""
from __future__ import annotations

import csv
import io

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
