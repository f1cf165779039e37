"""The public Python API, re-exported by ``thermocal`` (``import thermocal``).

``read_samples`` → samples table; ``fit(samples, params=None, **sections)`` →
:class:`Calibration`; ``Calibration.apply / save / load``; ``load_params``.
Settings: one ``params`` mapping (what ``params.yaml`` holds) whose defaults,
types and meanings are defined once, in :data:`thermocal.pipeline.config.SETTINGS`
and the model functions' keywords; ``fit``'s keyword arguments override whole
settings sections key by key.
"""
from __future__ import annotations

import os
from dataclasses import fields
from pathlib import Path
from typing import Any, Iterable

import pandas as pd

from thermocal.acquisition import samples as _samples
from thermocal.acquisition.samples import SampleError, validate_samples, write_json_atomic
from thermocal.models import FitError, qc_passed
from thermocal.models import calibration as _mcal

from . import config

__all__ = ["Calibration", "FitError", "SampleError", "fit", "load_params", "read_samples"]


class Calibration(_mcal.Calibration):
    """One unit's calibration (the versioned JSON calibration file in memory)."""

    @classmethod
    def _from(cls, cal: _mcal.Calibration) -> "Calibration":
        return cls(**{f.name: getattr(cal, f.name) for f in fields(_mcal.Calibration)})

    @property
    def passed(self) -> bool:
        """Every sensor's QC passed (the calibration file's ``qc.pass``)."""
        return qc_passed(self.qc)

    def apply(self, samples: pd.DataFrame) -> pd.DataFrame:
        """The samples compensated and calibrated (``thermocal apply``).

        Same columns plus ``temp_extrapolated``; what was calibrated, passed
        through or clamped is in ``result.attrs["thermocal.apply"]``.
        """
        out, summary = _mcal.apply_calibration(self, samples)
        out.attrs["thermocal.apply"] = summary
        return out

    def save(self, path: str | os.PathLike) -> Path:
        """Write the calibration file (temporary name, then rename)."""
        write_json_atomic(path, self.to_dict())
        return Path(path)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Calibration":
        """Read a calibration file; a bad file raises ``ValueError`` naming it."""
        from .commands import load_calibration

        return cls._from(load_calibration(path))


def _sensor(sensor):
    """A sensor description: as given, read from its YAML file, or from a mapping with the
    file's keys (``{"scale": {"mag": "unknown"}}``)."""
    from thermocal.acquisition.sensor import SensorDescription, load_sensor, parse_sensor

    if isinstance(sensor, (str, os.PathLike)):
        return load_sensor(sensor)
    if isinstance(sensor, dict):
        return parse_sensor(sensor, "sensor")
    if sensor is not None and not isinstance(sensor, SensorDescription):
        raise ValueError(f"sensor: give a sensor-description YAML path or a mapping of its "
                         f"keys, not {type(sensor).__name__}")
    return sensor


def read_samples(path: str | os.PathLike, *, drop_nan: bool = False, sensor=None,
                 format: str | None = None) -> pd.DataFrame:
    """One recording as a samples table, checked against the contract.

    Parquet or CSV in the contract's columns, or an outside format (detected,
    or named by ``format``); ``sensor`` (a sensor-description YAML path, a mapping
    of its keys, or :class:`thermocal.acquisition.sensor.SensorDescription`) maps a maker's
    column names, scales and time base onto the contract
    (docs/field-calibration.md).  Bad input raises :class:`SampleError`.
    """
    return _samples.read_samples(path, drop_nan=drop_nan, sensor=_sensor(sensor), fmt=format)


def load_params(path: str | os.PathLike | None = None) -> dict:
    """The settings of ``params.yaml`` at ``path`` over the defaults (None: the defaults)."""
    return config.load_params(path)


def fit(samples: pd.DataFrame | str | os.PathLike | Iterable[str | os.PathLike],
        params: dict | None = None, *, sensor=None, format: str | None = None,
        **sections: dict[str, Any]) -> Calibration:
    """Fit one unit: gyro bias(T), accelerometer and magnetometer, as ``thermocal fit``.

    ``samples`` is a samples table or the path(s) of one unit's recordings (read as
    :func:`read_samples` does, with ``sensor`` and ``format``).
    ``params`` is a settings mapping (``load_params(...)``; missing settings
    take their defaults); each keyword argument overrides the settings of one
    section, e.g. ``fit(df, mag={"method": "iterative9"}, fit={"t_ref_c": 20})``.
    Unknown or wrong-typed settings raise ``ValueError`` naming them.
    """
    p = config.merge_params(params or {}, "params")
    for section, over in sections.items():
        if not isinstance(over, dict):
            raise ValueError(f"fit(): keyword '{section}' must be a mapping of settings, got "
                             f"{over!r}")
        p = config.merge_params({section: over}, "fit() keyword arguments", base=p)
    if isinstance(samples, pd.DataFrame):
        if sensor is not None or format is not None:
            raise ValueError("fit(): sensor= and format= apply to recording files; pass the "
                             "path, or read the table with read_samples(path, sensor=...)")
        df = validate_samples(samples, "samples", drop_nan=bool(p["fit"]["drop_nan"]))
        cal = _mcal.fit_unit(df, p)
        cal.provenance = config.provenance([], p)
        return Calibration._from(cal)
    from .commands import fit_files

    paths = [samples] if isinstance(samples, (str, os.PathLike)) else list(samples)
    return Calibration._from(fit_files(paths, p, sensor=_sensor(sensor), fmt=format))
