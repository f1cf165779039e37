"""Settings: ``params.yaml`` merged over built-in defaults, with clear errors."""
from __future__ import annotations

import copy
import hashlib
import json
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any

import yaml

DEFAULT_PARAMS: dict[str, Any] = {
    "fit": {"t_ref_c": 25.0, "drop_nan": False, "mounting": None},
    "segmentation": {},
    "thermal": {},
    "accel": {},
    "mag": {"method": "auto"},
    "tables": {"grid_step_c": 1.0},
}


def software_version() -> str:
    try:
        return metadata.version("thermocal")
    except metadata.PackageNotFoundError:  # running from a source tree
        return "0+unknown"


def _merge(base: dict, over: dict, where: str) -> dict:
    out = copy.deepcopy(base)
    for k, v in (over or {}).items():
        if isinstance(out.get(k), dict) and isinstance(v, dict):
            out[k] = _merge(out[k], v, f"{where}.{k}")
        elif isinstance(out.get(k), dict) and v is not None:
            raise ValueError(f"{where}.{k}: expected a mapping, got {type(v).__name__}")
        else:
            out[k] = v
    return out


def load_params(path: str | Path | None) -> dict:
    """Load ``params.yaml`` (or the defaults when ``path`` is None)."""
    if path is None:
        return copy.deepcopy(DEFAULT_PARAMS)
    path = Path(path)
    if not path.exists():
        raise ValueError(f"{path}: params file not found; pass --params PATH or create it")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except yaml.YAMLError as exc:
        line = getattr(getattr(exc, "problem_mark", None), "line", None)
        where = f" at line {line + 1}" if line is not None else ""
        raise ValueError(f"{path}: not valid YAML{where}; fix the syntax") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping of sections at the top level")
    return _merge(DEFAULT_PARAMS, data, path.name)


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def provenance(inputs: list[str | Path], params: dict) -> dict:
    """Who/what/when made an output: input hashes, software version, time, params."""
    return {
        "software": "thermocal", "software_version": software_version(),
        "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "inputs": [{"path": str(p), "sha256": file_sha256(p)} for p in inputs],
        "params": json.loads(json.dumps(params, default=str)),
    }
