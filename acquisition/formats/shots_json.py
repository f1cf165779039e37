"""Static-shot JSON: ``{"mag": [[x,y,z],…], "grav": [[x,y,z],…]}``.

The calibration-run files of furbrain/CircuitPython_mag_cal (the SAP6 cave
survey instrument): each row is one averaged static shot, mag in µT, ``grav``
the gravity vector in m/s² (pointing down; the contract's accel is its
negative, the specific force).  Optional ``"accel"`` instead of ``grav``.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from ..samples import SampleError

NAME = "shots-json"
DESCRIPTION = "static-shot JSON {mag, grav} (CircuitPython_mag_cal / SAP6)"


def sniff(path: Path, head: str) -> bool:
    h = head.lstrip()
    return h.startswith("{") and '"mag"' in h and ('"grav"' in h or '"accel"' in h)


def read(path: Path):
    from . import RawRead

    try:
        d = json.loads(Path(path).read_text(encoding="utf-8"))
        mag = np.asarray(d["mag"], float)
        acc = -np.asarray(d["grav"], float) if "grav" in d else np.asarray(d["accel"], float)
    except KeyError as exc:       # e.g. the instrument's own calibration (.cfg): no shots
        raise SampleError(f"{path}: not a {{mag, grav}} shot file: no top-level {exc} list "
                          f"(its keys: {', '.join(map(str, list(d)[:8]))}); pass the run's "
                          "shot file") from None
    except (json.JSONDecodeError, TypeError, ValueError) as exc:
        raise SampleError(f"{path}: not a {{mag, grav}} shot file ({exc})") from None
    if mag.ndim != 2 or mag.shape[1] != 3 or acc.shape != mag.shape:
        raise SampleError(f"{path}: 'mag' and 'grav' must be lists of [x, y, z] of one length "
                          f"(got {mag.shape} and {acc.shape})")
    df = pd.DataFrame({"accel_x": acc[:, 0], "accel_y": acc[:, 1], "accel_z": acc[:, 2],
                       "mag_x": mag[:, 0], "mag_y": mag[:, 1], "mag_z": mag[:, 2]})
    return RawRead(df=df, shots=True, notes=[f"{len(df)} static shots"])
