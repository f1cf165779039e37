"""Static holds of a recording as labels, and the per-hold sums of values over them.

Validation scores a calibration on the means of its static holds (noise averaged
out): each static row is labelled with its hold (:func:`hold_labels`) and the
calibrated values are summed per hold a block of rows at a time
(:func:`add_hold_sums`), row after row, as ``np.bincount`` with weights summed them.
"""
from __future__ import annotations

import numpy as np

from .compiled import jit
from .segmentation import run_edges


def hold_labels(static: np.ndarray, min_len: int) -> tuple[np.ndarray, np.ndarray]:
    """Each static row's hold (in row order): its number among the holds of at least
    ``min_len`` rows, or that count for a shorter hold; and those holds' lengths."""
    starts, stops = run_edges(static)
    lengths = stops - starts
    scored = lengths >= min_len
    n = int(np.count_nonzero(scored))
    label = np.full(len(lengths), n, np.int64)
    label[scored] = np.arange(n)
    return np.repeat(label, lengths), lengths[scored]


def add_hold_sums(sums: np.ndarray, labels: np.ndarray, values: np.ndarray) -> None:
    """``sums[j] +=`` the sum of the rows of ``values`` (k, 3) labelled ``j`` (``labels``
    (k,), each < len(sums)): the block's sums start at zero and add the rows in order,
    then go into ``sums`` (what ``sums[:, c] += np.bincount(labels, values[:, c])`` did
    per column, in one pass)."""
    lab = np.ascontiguousarray(labels, np.int64)
    if len(lab) != len(values) or not _add_hold_sums(sums, lab, np.ascontiguousarray(values,
                                                                                        float)):
        raise ValueError(f"hold sums: {len(lab)} labels in [0, {len(sums)}) for "
                         f"{len(values)} rows")


@jit
def _add_hold_sums(sums, labels, values):
    """False (nothing added) when a label is out of range.  A run of rows with one label
    is summed in registers, the running sums stored when the label changes and taken up
    again when it comes back: the same additions, in the same order, as bincount's.  A
    label is checked where it starts a run (each row is read once)."""
    n_lab = sums.shape[0]
    n = labels.shape[0]
    block = np.zeros(sums.shape)
    if n:
        j = labels[0]
        if j < 0 or j >= n_lab:
            return False
        s0 = s1 = s2 = 0.0
        for i in range(n):
            k = labels[i]
            if k != j:
                if k < 0 or k >= n_lab:
                    return False
                block[j, 0], block[j, 1], block[j, 2] = s0, s1, s2
                j = k
                s0, s1, s2 = block[j, 0], block[j, 1], block[j, 2]
            s0 += values[i, 0]
            s1 += values[i, 1]
            s2 += values[i, 2]
        block[j, 0], block[j, 1], block[j, 2] = s0, s1, s2
    for j in range(n_lab):
        for c in range(3):
            sums[j, c] += block[j, c]
    return True
