"""Simulator truth: the one place the pipeline reads what the simulated rig knew.

A simulated recording ``<name>.parquet`` has its truth beside it in
``<name>.truth.json`` (written by ``thermocal simulate`` and the virtual rig).
Validation, scoring and the reports use it, when it is there, as the reference
for heading and sensor errors; recordings of real units have none, and every
caller goes on without it.  Only this module (and the CLI's simulate/demo
paths) import :mod:`thermocal.acquisition.sim`.
"""
from __future__ import annotations

import json
from pathlib import Path

TRUTH_SUFFIX = ".truth.json"


def __getattr__(name: str):
    """``poly_eval`` and ``true_state``: the simulator's, imported when first used (the
    simulator loads scipy.signal, ~0.5 s that every stage process paid at start-up for
    recordings that mostly have no truth)."""
    if name in ("poly_eval", "true_state"):
        from thermocal.acquisition.sim import simulator

        return getattr(simulator, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def truth_path(recording: str | Path) -> Path:
    """Where a recording's simulator truth would be: ``<stem>.truth.json`` beside it."""
    p = Path(recording)
    return p.with_name(p.stem + TRUTH_SUFFIX)


def truth_beside(recording: str | Path) -> dict | None:
    """The truth beside a recording, or None (absent or not valid JSON)."""
    t = truth_path(recording)
    if t.exists():
        try:
            return json.loads(t.read_text())
        except json.JSONDecodeError:
            return None
    return None
