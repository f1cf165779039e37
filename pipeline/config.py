"""Settings: ``params.yaml`` merged over built-in defaults, with clear errors."""
from __future__ import annotations

import copy
import functools
import json
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from dataclasses import dataclass
from typing import Any

from thermocal.acquisition.samples import read_yaml_file
from thermocal.models.calibration import FIT_DEFAULTS

from .digest import file_digest, input_record

_NUM, _BOOL, _STR, _ANY, _MAP = "number", "true/false", "text", "any", "mapping"


@dataclass(frozen=True)
class Setting:
    """One setting of ``params.yaml``: its type, default and meaning."""

    kind: str
    default: Any
    meaning: str


# Every setting the pipeline itself reads, defined once (default, type, meaning).
# The model sections (segmentation, thermal, accel, mag) are the keywords of the
# model function that reads them: their defaults and types are those keywords'
# (``_MODEL_SECTIONS`` below; ``describe_settings`` lists them too).
SETTINGS: dict[str, dict[str, Setting]] = {
    "fit": {
        "t_ref_c": Setting(_NUM, FIT_DEFAULTS["t_ref_c"],
                           "reference temperature of every polynomial, °C"),
        "drop_nan": Setting(_BOOL, False, "drop rows with NaN instead of failing"),
        "mounting": Setting(_STR, FIT_DEFAULTS["mounting"],
                            'e.g. "down=-z,forward=+y": outputs in device axes'),
        "min_orientation_deg": Setting(_NUM, FIT_DEFAULTS["min_orientation_deg"],
                                       "no magnetometer fit when gravity never leaves this "
                                       "cone (a still unit), degrees"),
        "allow_corrected": Setting(_BOOL, False, "fit samples a flight controller had already "
                                   "corrected (flight-log ingest marks them)"),
    },
    "tables": {
        "grid_step_c": Setting(_NUM, 1.0, "compensation-table grid step, °C (coarsest allowed)"),
        "interp_tolerance": Setting(_MAP, {"gyro": 1e-5, "accel": 1e-4, "mag": 0.01,
                                           "scale": 1e-6},
                                    "linear interpolation vs the fitted model, max: gyro "
                                    "rad/s, accel m/s², mag µT, scale relative"),
        "allow_fail": Setting(_BOOL, False, "export units with no passing run (their latest "
                              "run, marked FAIL in every file); docs/data-safety.md"),
    },
    "acceptance": {
        "min_temp_span_c": Setting(_NUM, 20.0, "°C of unit temperature seen"),
        "gyro_resid_max_dps": Setting(_NUM, 0.05, "RMS of calibrated gyro on static holds, °/s"),
        "accel_gravity_err_max_mg": Setting(_NUM, 5.0, "RMS of |f| − g on static holds, mg"),
        "mag_field_spread_max_pct": Setting(_NUM, 1.0,
                                            "std(|B|)/mean(|B|) on static holds, %"),
        "dip_std_max_deg": Setting(_NUM, 0.5, "std of the field–gravity angle on static holds, °"),
        "heading_rms_max_deg": Setting(_NUM, 1.5,
                                       "heading RMS against a reference (simulator truth), °"),
        "require_model_qc": Setting(_BOOL, True, "each sensor's own QC must pass"),
    },
    "report": {
        "pdf": Setting(_BOOL, False, "also write out/reports/<unit>.pdf"),
        "figures": Setting(_BOOL, True, "false: summary-only unit reports (fast)"),
        "fleet": Setting(_BOOL, True, "the fleet stage renders out/fleet_report.html"),
        "units": Setting(_STR, "auto", "per-unit reports for: all, failed (QC or validation "
                         "failed), none; auto = all up to 50 units, failed above"),
    },
    "fleet": {
        "partition": Setting(_STR, "date", "fleet store partitions: date or batch"),
        "batch": Setting(_ANY, "", "batch name stored with each row"),
        "fail_on_unit_errors": Setting(_BOOL, True,
                                       "the fleet stage exits 1 when any unit failed"),
        "store": Setting(_STR, None, "fleet store folder (default out/fleet)"),
    },
    "parallel": {
        "workers": Setting(_ANY, "auto", "per-unit processes (auto: one per core)"),
        "scheduler": Setting(_STR, None, "tcp://host:8786: run on an existing Dask cluster"),
    },
}

def _defaults(section: str) -> dict:
    return {k: copy.deepcopy(v.default) for k, v in SETTINGS[section].items()}


# The settings mapping with every pipeline default filled in (``load_params(None)``).
DEFAULT_PARAMS: dict[str, Any] = {
    "fit": _defaults("fit"), "segmentation": {}, "thermal": {}, "accel": {}, "mag": {},
    **{s: _defaults(s) for s in SETTINGS if s != "fit"},
}


@functools.lru_cache(maxsize=1)
def software_version() -> str:
    """The installed thermocal version (read once per process: ~3 ms a look-up)."""
    try:
        return metadata.version("thermocal")
    except metadata.PackageNotFoundError:  # running from a source tree
        return "0+unknown"


def _merge(base: dict, over: dict, source: str, where: str = "") -> dict:
    out = copy.deepcopy(base)
    for k, v in (over or {}).items():
        key = f"{where}.{k}" if where else str(k)
        if isinstance(out.get(k), dict) and isinstance(v, dict):
            out[k] = _merge(out[k], v, source, key)
        elif isinstance(out.get(k), dict) and v is not None:
            what = f"setting '{key}'" if where else f"section '{key}'"
            raise ValueError(f"{source}: {what} must be a mapping (indented 'name: value' "
                             f"lines), got {v!r}; fix it in the params file")
        else:
            out[k] = v
    return out


def setting(params: dict | None, section: str, key: str):
    """``params[section][key]``, or its default from :data:`SETTINGS` when not given."""
    sec = (params or {}).get(section) or {}
    return sec[key] if key in sec else copy.deepcopy(SETTINGS[section][key].default)


def merge_params(over: dict, source: str, base: dict | None = None) -> dict:
    """Settings ``over`` merged over ``base`` (default: the defaults), then checked."""
    if not isinstance(over, dict):
        raise ValueError(f"{source}: expected a mapping of sections at the top level")
    params = _merge(DEFAULT_PARAMS if base is None else base, over, source)
    check_params(params, source)
    return params


def load_params(path: str | Path | None = None) -> dict:
    """Load ``params.yaml`` (or the defaults when ``path`` is None)."""
    if path is None:
        return copy.deepcopy(DEFAULT_PARAMS)
    path = Path(path)
    data = read_yaml_file(path, "params file", "pass --params PATH or create it") or {}
    return merge_params(data, path.name)


# ----------------------------------------------------------------------------- checking
# Sections whose settings are passed as keywords to a model function, and the
# keywords ``thermocal.models.calibration.fit_unit`` sets itself (not settable there).
_MODEL_SECTIONS = {
    "segmentation": ("thermocal.models.segmentation", "detect_static", ()),
    "thermal": ("thermocal.models.thermal", "fit_bias_vs_temperature", ("t_ref_c", "unit", "time_s", "mask")),
    "accel": ("thermocal.models.accel", "fit_accel", ("t_ref_c",)),
    "mag": ("thermocal.models.magnetic", "fit_magnetic", ("t_ref_c",)),
}
# Keys of the ``limits`` mapping each model checks (see its check_*limits).
_LIMIT_KEYS = {
    "thermal": ("residual_rms", "residual_max", "tempco", "hysteresis", "min_span_c"),
    "accel": ("gravity_residual_rms", "gravity_residual_max", "bias_tempco_mg_per_c",
              "scale_tempco_ppm_per_c"),
}
# Sections read by the pipeline itself: key -> expected type.
_PIPELINE_SECTIONS: dict[str, dict[str, str]] = {
    s: {k: v.kind for k, v in keys.items()} for s, keys in SETTINGS.items()}
_TOLERANCE_KEYS = tuple(SETTINGS["tables"]["interp_tolerance"].default)


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_type(v, kind: str, where: str, source: str) -> None:
    ok = {_NUM: lambda: _is_num(v), _BOOL: lambda: isinstance(v, bool),
          _STR: lambda: isinstance(v, str), _MAP: lambda: isinstance(v, dict),
          _ANY: lambda: True}[kind]()
    if v is not None and not ok:
        raise ValueError(f"{source}: setting '{where}' must be a {kind}, got {v!r}; fix it "
                         "in the params file")


def _annotation_kind(annotation, default) -> str | None:
    """Expected kind of a model keyword from its annotation (None: not checked)."""
    tokens = {t.strip() for t in annotation.split("|")} if isinstance(annotation, str) \
        and annotation else set()
    if not tokens:
        if isinstance(default, bool):
            return _BOOL
        if _is_num(default):
            return _NUM
        if isinstance(default, (tuple, list)):
            return "list"
        return None
    tokens.discard("None")
    if tokens <= {"float", "int"}:
        return _NUM
    if tokens == {"bool"}:
        return _BOOL
    if tokens == {"dict"}:
        return "mapping"
    if len(tokens) == 1 and next(iter(tokens)).startswith("Sequence[") and \
            next(iter(tokens))[9:-1] in ("int", "float"):
        return "list"
    return None


def _model_keywords(section: str) -> tuple[dict, tuple]:
    import importlib
    import inspect

    module, func, fixed = _MODEL_SECTIONS[section]
    sig = inspect.signature(getattr(importlib.import_module(module), func))
    if any(p.kind is p.VAR_KEYWORD for p in sig.parameters.values()):
        return {}, fixed
    kw = {n: p for n, p in sig.parameters.items()
          if p.kind is p.KEYWORD_ONLY and n not in fixed}
    return kw, fixed


def check_params(params: dict, source: str = "params.yaml") -> None:
    """Unknown or wrong-typed settings raise ``ValueError`` naming the setting.

    Unknown keys in a known section would otherwise reach the models as
    unexpected keywords (or be silently ignored by the pipeline).
    """
    known = list(DEFAULT_PARAMS) + [s for s in _PIPELINE_SECTIONS if s not in DEFAULT_PARAMS]
    for section in params:
        if section not in known:
            raise ValueError(f"{source}: unknown section '{section}'; known sections: "
                             f"{', '.join(known)}")
    for section, keys in _PIPELINE_SECTIONS.items():
        sec = params.get(section)
        if sec is None:
            continue
        if not isinstance(sec, dict):
            raise ValueError(f"{source}: section '{section}' must be a mapping, got {sec!r}")
        for k, v in sec.items():
            if k not in keys:
                raise ValueError(f"{source}: unknown setting '{section}.{k}'; known settings "
                                 f"of '{section}': {', '.join(keys)}")
            _check_type(v, keys[k], f"{section}.{k}", source)
    tol = (params.get("tables") or {}).get("interp_tolerance") or {}
    for k, v in tol.items():
        if k not in _TOLERANCE_KEYS:
            raise ValueError(f"{source}: unknown setting 'tables.interp_tolerance.{k}'; known: "
                             f"{', '.join(_TOLERANCE_KEYS)}")
        _check_type(v, _NUM, f"tables.interp_tolerance.{k}", source)
    for section in _MODEL_SECTIONS:
        sec = params.get(section)
        if sec is None:
            continue
        if not isinstance(sec, dict):
            raise ValueError(f"{source}: section '{section}' must be a mapping, got {sec!r}")
        kw, fixed = _model_keywords(section)
        if not kw:
            continue
        for k, v in sec.items():
            where = f"{section}.{k}"
            if k in fixed:
                hint = "set fit.t_ref_c instead" if k == "t_ref_c" else "it is set by the fit"
                raise ValueError(f"{source}: setting '{where}' cannot be set here; {hint}")
            if k not in kw:
                raise ValueError(f"{source}: unknown setting '{where}'; known settings of "
                                 f"'{section}': {', '.join(kw)}")
            kind = _annotation_kind(kw[k].annotation, kw[k].default)
            if kind == "list":
                if v is not None and not (isinstance(v, (list, tuple)) and v
                                          and all(_is_num(x) for x in v)):
                    raise ValueError(f"{source}: setting '{where}' must be a list of numbers, "
                                     f"got {v!r}; fix it in the params file")
            elif kind is not None:
                _check_type(v, kind, where, source)
            if k == "limits" and isinstance(v, dict):
                _check_limits(section, v, source)
    _check_choices(params, source)


def _check_choices(params: dict, source: str) -> None:
    """Settings naming one of a fixed set of choices (else the fit fails later with a
    message naming the samples, not the setting)."""
    from thermocal.models.heading import mounting_name
    from thermocal.models.magnetic import METHODS, TEMP_MODELS
    from thermocal.models.thermal import SELECTIONS

    choices = {("mag", "method"): ("auto", "none", *METHODS),
               ("mag", "temp_model"): TEMP_MODELS, ("thermal", "selection"): SELECTIONS}
    for (section, key), allowed in choices.items():
        v = (params.get(section) or {}).get(key)
        if v is not None and str(v).lower() not in allowed:
            raise ValueError(f"{source}: setting '{section}.{key}' is {v!r}; use one of "
                             f"{', '.join(allowed)}")
    lag = (params.get("thermal") or {}).get("lag")
    if lag is not None and lag not in ("auto", "off") and not (_is_num(lag) and lag >= 0):
        raise ValueError(f"{source}: setting 'thermal.lag' is {lag!r}; use auto, off (or 0) "
                         "or the sensor's time constant in seconds")
    order = (params.get("mag") or {}).get("offset_order")
    if order is not None and order != "auto" and not (
            isinstance(order, int) and not isinstance(order, bool) and order >= 0):
        raise ValueError(f"{source}: setting 'mag.offset_order' is {order!r}; use auto or an "
                         "order 0, 1, 2, …")
    mounting = (params.get("fit") or {}).get("mounting")
    if mounting:
        try:
            mounting_name(mounting)
        except ValueError as exc:
            raise ValueError(f"{source}: setting 'fit.mounting': {exc}") from None


def _check_limits(section: str, limits: dict, source: str) -> None:
    known = _LIMIT_KEYS.get(section)
    if known is None and section == "mag":
        from thermocal.models.magnetic import DEFAULT_LIMITS
        known = tuple(DEFAULT_LIMITS)
    for k, v in limits.items():
        where = f"{section}.limits.{k}"
        if known is not None and k not in known:
            raise ValueError(f"{source}: unknown setting '{where}'; known limits of "
                             f"'{section}': {', '.join(known)}")
        _check_type(v, _NUM, where, source)


def provenance(inputs: list[str | Path], params: dict) -> dict:
    """Who/what/when made an output: input digests (:mod:`.digest`), software version,
    time, params."""
    return {
        "software": "thermocal", "software_version": software_version(),
        "created_utc": datetime.now(timezone.utc).isoformat(timespec="microseconds"),  # orders runs
        "inputs": [input_record(p, file_digest(p)) for p in inputs],
        "params": json.loads(json.dumps(params, default=str)),
    }


def settings_markdown() -> str:
    """docs/settings.md: every setting with its type, default and meaning.

    The pipeline's settings come from :data:`SETTINGS`; the model sections from
    the keywords of the model function that reads them (their one definition).
    """
    import inspect

    def show(v) -> str:
        return "`null`" if v is None else f"`{json.dumps(v)}`"

    lines = ["# Settings (`params.yaml`)", "",
             "Generated by `thermocal.pipeline.config.settings_markdown()` from the settings' one",
             "definition (`SETTINGS` in `pipeline/config.py`; the model sections are the keywords",
             "of the model function named). `thermocal.load_params()` returns these defaults;",
             "`thermocal.load_params(\"params.yaml\")` the file's settings over them. An unknown or",
             "wrong-typed setting is refused with one line naming it.", ""]
    for section, keys in SETTINGS.items():
        lines += [f"## `{section}`", "", "| setting | type | default | meaning |", "|---|---|---|---|"]
        lines += [f"| `{k}` | {s.kind} | {show(s.default)} | {s.meaning.replace('|', chr(92) + '|')} |"
                  for k, s in keys.items()]
        lines.append("")
    for section, (module, func, fixed) in _MODEL_SECTIONS.items():
        kw, _ = _model_keywords(section)
        lines += [f"## `{section}`", "", f"Keywords of `{module}.{func}`"
                  + (f" (set by the fit itself: {', '.join(fixed)})" if fixed else "") + ".", ""]
        if section == "mag":
            lines += ["`method: none` skips the magnetometer.", ""]
        lines += ["| setting | type | default |", "|---|---|---|"]
        for k, prm in kw.items():
            kind = _annotation_kind(prm.annotation, prm.default) or (
                str(prm.annotation) if prm.annotation is not inspect.Parameter.empty else "")
            default = prm.default
            if isinstance(default, tuple):
                default = list(default)
            try:
                shown = show(default)
            except TypeError:
                shown = f"`{default!r}`"
            lines.append(f"| `{k}` | {kind} | {shown} |")
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"
