"""The fleet and drift reports' data, and the reader of the saved unit report data.

The reports (:mod:`thermocal.reports`) only draw plain dicts; this module gathers
and formats saved numbers into them (no model is fitted here):

``read_unit_report_data(path)``                  the unit dict the validate stage saved
                                                 (computed by :mod:`thermocal.pipeline.unit_diagnostics`)
``fleet_report_data(cals, params=None)``         format ``thermocal.report.fleet``
``drift_report_data(cals, samples=None, params=None)``  format ``thermocal.report.drift``

Fleet dict (``thermocal.report.fleet``): title, n_units, n_pass, yield, source,
run_rule, outlier_rule, reason_counts {reason: n},
coefficients [{name, label, group, unit, unit_ids, values, limits [lo, hi] | None,
median, robust_sigma, min, max, outliers [unit_id]}],
failed [{unit_id, run_id, time, reasons}].

Drift dict (``thermocal.report.drift``): unit_id, runs [{run_id, time, pass,
reasons, software_version}], parameters [{name, label, group, unit, values
[per run], sigma [per run] | None, first, last, change, change_sigma, z,
max_step}], cross_apply [{cal_run, data_run, heading_rms_deg,
gyro_bias_rms_dps}] | None, cross_apply_note, summary {..}.
"""
from __future__ import annotations

import json
import math
import re
from datetime import datetime, timezone
from pathlib import Path
from typing import Sequence

import numpy as np
import pandas as pd

from thermocal.models import qc_passed
from thermocal.models.constants import AXES, MG_PER_MS2, RAD2DEG
from thermocal.models import magnetic as mmag
from thermocal.models.calibration import Calibration, static_samples
from thermocal.models import jsonable as _clean  # JSON-safe: numpy → Python, NaN → None

from .config import software_version

UNIT_FORMAT = "thermocal.report.unit"


def _now() -> str:
    return datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def _r(x, nd: int = 6):
    """Round arrays for compact JSON (significant digits are kept by relative rounding)."""
    a = np.asarray(x, float)
    return [None if not math.isfinite(v) else float(f"{v:.{nd}g}") for v in a.ravel()]



def read_unit_report_data(path: str | Path) -> dict:
    """The unit report dict saved by the validate stage (``out/report-data/<run>.json``)."""
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ValueError(f"{p}: report data not found; run 'thermocal stage validate' (it "
                         "saves what the report shows)") from None
    except (OSError, ValueError) as exc:
        raise ValueError(f"{p}: unreadable report data ({exc}); re-run 'thermocal stage "
                         "validate --force'") from None
    if not isinstance(data, dict) or data.get("format") != UNIT_FORMAT:
        raise ValueError(f"{p}: not a '{UNIT_FORMAT}' document; re-run 'thermocal stage "
                         "validate --force'")
    return data


# ----------------------------------------------------------------------------- flatten
def key_coefficients(cal: Calibration) -> list[dict]:
    """Key scalars of one calibration: name, label, group, unit, value, sigma (display units)."""
    out = []

    def add(name, label, group, unit, value, sigma=None):
        out.append({"name": name, "label": label, "group": group, "unit": unit,
                    "value": None if value is None else float(value),
                    "sigma": None if sigma is None else float(sigma)})

    d = RAD2DEG
    if cal.gyro is not None:
        m = cal.gyro.fits.get(2) or cal.gyro.model
        se = m.stats.get("coeff_se") or []
        for k, a in enumerate(AXES):
            c = m.coeffs[k]
            s = se[k] if k < len(se) else []
            add(f"gyro_bias_{a}", f"gyro {a} bias at T_ref", "gyro", "°/s", d * c[0],
                d * s[0] if len(s) > 0 else None)
            add(f"gyro_tempco_{a}", f"gyro {a} tempco at T_ref", "gyro", "°/s/°C",
                d * c[1] if len(c) > 1 else None, d * s[1] if len(s) > 1 else None)
            add(f"gyro_curv_{a}", f"gyro {a} curvature", "gyro", "°/s/°C²",
                d * c[2] if len(c) > 2 else None, d * s[2] if len(s) > 2 else None)
        st = cal.gyro.model.stats
        for k, a in enumerate(AXES):
            add(f"gyro_tempco_max_{a}", f"gyro {a} max |tempco| over the range", "gyro",
                "°/s/°C", d * st["tempco_max"][k] if st.get("tempco_max") else None)
        for k, a in enumerate(AXES):
            add(f"gyro_resid_rms_{a}", f"gyro {a} residual RMS", "gyro", "°/s",
                d * st["residual_rms"][k] if st.get("residual_rms") else None)
    if cal.accel is not None:
        A = cal.accel
        mg = MG_PER_MS2
        bse = (A.stats or {}).get("bias_coeff_se") or []
        for k, a in enumerate(AXES):
            c = A.bias_coeffs[k]
            s = bse[k] if k < len(bse) and isinstance(bse[k], list) else []
            add(f"accel_bias_{a}", f"accel {a} bias at T_ref", "accel", "mg", mg * c[0],
                mg * s[0] if len(s) > 0 else None)
            add(f"accel_tempco_{a}", f"accel {a} bias tempco", "accel", "mg/°C",
                mg * c[1] if len(c) > 1 else 0.0, mg * s[1] if len(s) > 1 else None)
            add(f"accel_scale_{a}", f"accel {a} scale error", "accel", "%",
                100 * (A.matrix[k][k] - 1.0))
    if cal.mag is not None:
        M = cal.mag
        for k, a in enumerate(AXES):
            add(f"mag_offset_{a}", f"mag {a} hard iron at T_ref", "mag", "µT",
                M.offset_poly[k][0])
        add("mag_field_ut", "field magnitude seen", "mag", "µT", M.field_ut)
        if M.dip_deg is not None:
            add("mag_dip_deg", "dip angle seen", "mag", "°", M.dip_deg)
        add("mag_resid_rms_ut", "mag |B| residual RMS", "mag", "µT", M.residual_rms_ut)
        sv = np.linalg.svd(np.asarray(M.matrix, float), compute_uv=False)
        add("mag_condition", "mag matrix condition", "mag", "–", sv[0] / sv[-1])
    return out


def _limits(params: dict | None) -> dict[str, list]:
    """Acceptance limits per key coefficient, in display units (from params.yaml)."""
    p = params or {}
    d = RAD2DEG
    lim: dict[str, list] = {}
    tl = (p.get("thermal") or {}).get("limits") or {}
    if tl.get("residual_rms") is not None:
        for a in AXES:
            lim[f"gyro_resid_rms_{a}"] = [None, d * float(tl["residual_rms"])]
    if tl.get("tempco") is not None:
        for a in AXES:
            lim[f"gyro_tempco_max_{a}"] = [None, d * float(tl["tempco"])]
    ml = {**mmag.DEFAULT_LIMITS, **((p.get("mag") or {}).get("limits") or {})}
    lim["mag_field_ut"] = [ml["field_min_ut"], ml["field_max_ut"]]
    for a in AXES:
        lim[f"mag_offset_{a}"] = [-ml["offset_max_ut"], ml["offset_max_ut"]]
    lim["mag_condition"] = [None, ml["condition_max"]]
    return lim


def _run_id(cal: Calibration, path: str | None) -> str:
    prov = cal.provenance or {}
    if prov.get("run_id"):
        return str(prov["run_id"])
    if path:
        return Path(path).stem
    return str(prov.get("created_utc") or "run")


def fleet_report_data(cals: Sequence[tuple[Calibration, str | None]], params: dict | None = None,
                      *, title: str = "Fleet report", z_outlier: float = 4.0,
                      source: str | None = None,
                      run_rule: str = "latest calibration of each unit") -> dict:
    """Fleet dict from calibrations (one per unit: the latest run of each is used, by
    fitting time, then by path)."""
    latest: dict[str, tuple[Calibration, str | None]] = {}

    def order(item) -> tuple:
        return (str((item[0].provenance or {}).get("created_utc") or ""), str(item[1] or ""))

    for cal, path in cals:
        prev = latest.get(cal.unit_id)
        if prev is None or order((cal, path)) >= order(prev):
            latest[cal.unit_id] = (cal, path)
    units = sorted(latest)
    if not units:
        raise ValueError("fleet report: no calibrations given; pass calibration files or a "
                         "folder of them")
    table: dict[str, dict] = {}
    for u in units:
        for c in key_coefficients(latest[u][0]):
            e = table.setdefault(c["name"], {**{k: c[k] for k in ("name", "label", "group",
                                                                   "unit")},
                                            "unit_ids": [], "values": []})
            e["unit_ids"].append(u)
            e["values"].append(c["value"])
    failed = []
    for u in units:
        cal, path = latest[u]
        if not qc_passed(cal.qc):
            failed.append({"unit_id": u, "run_id": _run_id(cal, path),
                           "time": (cal.provenance or {}).get("created_utc"),
                           "reasons": list(cal.qc.get("reasons") or ["failed"])})
    return _fleet_doc(units, table, failed, params, title=title, z_outlier=z_outlier,
                      source=source, run_rule=run_rule)


# store column -> (key coefficient name, label, group, unit, factor); the same names as
# key_coefficients, from the flattened store rows (gyro: the chosen model's coefficients)
_D, _MG = RAD2DEG, MG_PER_MS2
STORE_COEFFICIENTS = tuple(
    [(f"gyro_bias_c0_{a}", f"gyro_bias_{a}", f"gyro {a} bias at T_ref", "gyro", "°/s", _D)
     for a in AXES] +
    [(f"gyro_bias_c1_{a}", f"gyro_tempco_{a}", f"gyro {a} tempco at T_ref", "gyro", "°/s/°C",
      _D) for a in AXES] +
    [(f"gyro_bias_c2_{a}", f"gyro_curv_{a}", f"gyro {a} curvature", "gyro", "°/s/°C²", _D)
     for a in AXES] +
    [(f"gyro_resid_rms_{a}", f"gyro_resid_rms_{a}", f"gyro {a} residual RMS", "gyro", "°/s",
      _D) for a in AXES] +
    [(f"accel_bias_c0_{a}", f"accel_bias_{a}", f"accel {a} bias at T_ref", "accel", "mg", _MG)
     for a in AXES] +
    [(f"accel_bias_c1_{a}", f"accel_tempco_{a}", f"accel {a} bias tempco", "accel", "mg/°C",
      _MG) for a in AXES] +
    [(f"accel_m_{a}{a}", f"accel_scale_{a}", f"accel {a} scale error", "accel", "%", None)
     for a in AXES] +
    [(f"mag_offset_c0_{a}", f"mag_offset_{a}", f"mag {a} hard iron at T_ref", "mag", "µT", 1.0)
     for a in AXES] +
    [("mag_field_ut", "mag_field_ut", "field magnitude seen", "mag", "µT", 1.0),
     ("mag_dip_deg", "mag_dip_deg", "dip angle seen", "mag", "°", 1.0),
     ("mag_residual_rms_ut", "mag_resid_rms_ut", "mag |B| residual RMS", "mag", "µT", 1.0)])
STORE_REPORT_COLUMNS = (["pass", "reasons", "time_utc", "recorded_utc"] +
                        [c[0] for c in STORE_COEFFICIENTS] +
                        [f"mag_m_{i}{j}" for i in AXES for j in AXES])


def fleet_report_data_from_store(latest: pd.DataFrame, params: dict | None = None, *,
                                 title: str = "Fleet report", z_outlier: float = 4.0,
                                 source: str | None = None) -> dict:
    """Fleet dict from the fleet store's rows (one row per unit: the run it is judged by).

    Reads the flattened columns only (``STORE_REPORT_COLUMNS``), never the
    calibration JSON, so a store of 100,000 units reports in seconds.
    """
    if latest.empty:
        raise ValueError("fleet report: the fleet store is empty; run 'thermocal fleet add' "
                         "first")
    df = latest.sort_values("unit_id", kind="stable").reset_index(drop=True)
    units = df["unit_id"].astype(str).tolist()
    table: dict[str, dict] = {}
    for col, name, label, group, unit, f in STORE_COEFFICIENTS:
        if col not in df.columns:
            continue
        v = pd.to_numeric(df[col], errors="coerce").to_numpy(float)
        v = 100.0 * (v - 1.0) if f is None else f * v
        table[name] = {"name": name, "label": label, "group": group, "unit": unit,
                       "unit_ids": units, "values": v}
    mcols = [f"mag_m_{i}{j}" for i in AXES for j in AXES]
    if all(c in df.columns for c in mcols):
        M = df[mcols].apply(pd.to_numeric, errors="coerce").to_numpy(float).reshape(-1, 3, 3)
        good = np.isfinite(M).all(axis=(1, 2))
        cond = np.full(len(M), np.nan)
        if good.any():
            sv = np.linalg.svd(M[good], compute_uv=False)
            cond[good] = sv[:, 0] / sv[:, -1]
        table["mag_condition"] = {"name": "mag_condition", "label": "mag matrix condition",
                                  "group": "mag", "unit": "–", "unit_ids": units,
                                  "values": cond}
    ok = df["pass"].astype(bool).to_numpy() if "pass" in df.columns else np.ones(len(df), bool)
    time_col = "recorded_utc" if "recorded_utc" in df.columns else "time_utc"
    failed = [{"unit_id": str(u), "run_id": str(r), "time": str(t),
               "reasons": [x for x in str(why or "").split("; ") if x] or ["failed"]}
              for u, r, t, why in zip(df.loc[~ok, "unit_id"], df.loc[~ok, "run_id"],
                                      df.loc[~ok, time_col], df.loc[~ok, "reasons"]
                                      if "reasons" in df.columns else [""] * int((~ok).sum()))]
    return _fleet_doc(units, table, failed, params, title=title, z_outlier=z_outlier,
                      source=source, run_rule="the run each unit is judged by (fleet store)")


def _fleet_doc(units, table, failed, params, *, title, z_outlier, source, run_rule) -> dict:
    """Coefficient statistics with outliers, yield and failure reasons: the fleet dict."""
    lims = _limits(params)
    coeffs = []
    for name, e in table.items():
        v = np.array([np.nan if x is None else x for x in e["values"]], float)
        ok = np.isfinite(v)
        if not ok.any():
            continue
        med = float(np.median(v[ok]))
        rs = float(1.4826 * np.median(np.abs(v[ok] - med)))
        lim = lims.get(name)
        out = ok & (rs > 0) & (np.abs(v - med) > z_outlier * rs) & (ok.sum() >= 5)
        if lim is not None:
            if lim[0] is not None:
                out |= ok & (v < lim[0])
            if lim[1] is not None:
                out |= ok & (v > lim[1])
        ids = np.asarray(e["unit_ids"], object)
        coeffs.append({**{k: e[k] for k in ("name", "label", "group", "unit")},
                       "unit_ids": list(e["unit_ids"]), "values": v.tolist(),
                       "median": med, "robust_sigma": rs, "min": float(v[ok].min()),
                       "max": float(v[ok].max()), "limits": lim,
                       "outliers": ids[out].tolist()})
    reason_counts: dict[str, int] = {}
    for f in failed:
        for r in f["reasons"]:
            key = re.sub(r"[-+]?\d+(\.\d+)?(e[-+]?\d+)?", "#", r)[:80]
            reason_counts[key] = reason_counts.get(key, 0) + 1
    n_pass = len(units) - len(failed)
    return _clean({"format": "thermocal.report.fleet", "version": 1, "title": title,
                   "created_utc": _now(), "software_version": software_version(),
                   "source": source, "run_rule": run_rule,
                   "n_units": len(units), "n_pass": n_pass,
                   "yield": n_pass / len(units), "reason_counts": reason_counts,
                   "outlier_rule": f"Outlier: more than {z_outlier:g} robust σ (1.4826 × MAD) "
                                   "from the fleet median (with ≥ 5 units), or outside the "
                                   "acceptance limit.",
                   "coefficients": coeffs, "failed": failed})


# ----------------------------------------------------------------------------- drift
def drift_from_study(doc: dict) -> dict:
    """Drift dict from a drift study of the fleet store (``thermocal.pipeline.fleet.drift_unit``).

    That document already holds runs, parameters (values, σ, change, z) and the
    cross-apply rows in the shape the report draws; this only labels it.
    """
    if doc.get("format") != "thermocal.drift":
        raise ValueError("drift report: expected a 'thermocal.drift' document (thermocal "
                         "drift … --output) or calibration files")
    out = {k: v for k, v in doc.items() if k not in ("format", "version")}
    out["parameters"] = [{**p, "sigma": p.get("sigma") if any(
        x is not None for x in (p.get("sigma") or [])) else None}
        for p in doc.get("parameters") or []]
    out["summary"] = {k.replace("_", " "): v for k, v in (doc.get("summary") or {}).items()}
    out.setdefault("created_utc", _now())
    return _clean({"format": "thermocal.report.drift", "version": 1, **out})


def drift_report_data(cals, samples: dict[str, pd.DataFrame] | None = None,
                      params: dict | None = None) -> dict:
    """Drift dict for one unit from its calibrations (one per run), oldest first.

    ``cals``: [(Calibration, path or None)], or a drift study document of the
    fleet store (format ``thermocal.drift``, see :func:`drift_from_study`).
    ``samples``: {run_id: recordings of that run} enables the cross-apply
    test (run A's calibration applied to run B's data): gyro bias RMS on B's
    static samples, and the heading difference against B's own calibration.
    """
    if isinstance(cals, dict):
        return drift_from_study(cals)
    if len(cals) < 1:
        raise ValueError("drift report: no calibrations given; pass two or more calibration "
                         "files of one unit")
    ids = sorted({c.unit_id for c, _ in cals})
    if len(ids) != 1:
        raise ValueError(f"drift report: calibrations of {len(ids)} units ({', '.join(ids[:4])});"
                         " pass the runs of one unit")
    runs = sorted(cals, key=lambda cp: str((cp[0].provenance or {}).get("created_utc") or
                                           _run_id(*cp)))
    run_ids = [_run_id(c, p) for c, p in runs]
    if len(set(run_ids)) != len(run_ids):
        run_ids = [f"{r}#{i + 1}" for i, r in enumerate(run_ids)]
    per_run = [{c["name"]: c for c in key_coefficients(cal)} for cal, _ in runs]
    names = list(dict.fromkeys(n for pr in per_run for n in pr))
    params_out = []
    for name in names:
        entries = [pr.get(name) for pr in per_run]
        first = next(e for e in entries if e)
        vals = [None if e is None else e["value"] for e in entries]
        sig = [None if e is None else e["sigma"] for e in entries]
        finite = [(v, s) for v, s in zip(vals, sig) if v is not None]
        p = {"name": name, "label": first["label"], "group": first["group"],
             "unit": first["unit"], "values": vals,
             "sigma": sig if any(s is not None for s in sig) else None}
        if len(finite) >= 2:
            (v0, s0), (v1, s1) = finite[0], finite[-1]
            p["first"], p["last"], p["change"] = v0, v1, v1 - v0
            if s0 is not None and s1 is not None:
                p["change_sigma"] = math.hypot(s0, s1)
                p["z"] = (v1 - v0) / p["change_sigma"] if p["change_sigma"] > 0 else None
            steps = np.diff([v for v, _ in finite])
            p["max_step"] = float(steps[np.argmax(np.abs(steps))])
        params_out.append(p)
    ca, note = None, None
    if samples:
        from .fleet import cross_apply_errors

        ca = []
        seg = (params or {}).get("segmentation")
        for (cal_b, _), rb in zip(runs, run_ids):
            df = samples.get(rb)
            if df is None:
                continue
            static = static_samples(df, seg).mask
            for (cal_a, _), ra in zip(runs, run_ids):
                err = cross_apply_errors(cal_a, cal_b, df, static)
                ca.append({"cal_run": ra, "data_run": rb,
                           "gyro_bias_rms_dps": err.get("gyro_bias_rms_dps"),
                           "heading_rms_deg": err.get("heading_rms_deg")})
        note = ("on the data run's static samples, the calibration run's calibration against "
                "the data run's own: heading difference and gyro bias difference (RMS)")
    else:
        note = "cross-apply needs each run's recordings (--samples RUN=FILES)"
    moved = [p for p in params_out if p.get("z") is not None and abs(p["z"]) > 3]
    summary = {"runs": len(runs), "parameters compared": len(params_out),
               "changed by more than 3σ": ", ".join(p["name"] for p in moved) or "none"}
    if ca:
        off = [r["heading_rms_deg"] for r in ca if r["heading_rms_deg"] is not None
               and r["cal_run"] != r["data_run"]]
        if off:
            summary["worst cross-apply heading RMS (°)"] = max(off)
    return _clean({"format": "thermocal.report.drift", "version": 1, "unit_id": ids[0],
                   "created_utc": _now(), "software_version": software_version(),
                   "runs": [{"run_id": r, "time": (c.provenance or {}).get("created_utc"),
                             "pass": qc_passed(c.qc),
                             "reasons": list(c.qc.get("reasons") or []),
                             "software_version": (c.provenance or {}).get("software_version")}
                            for (c, _), r in zip(runs, run_ids)],
                   "parameters": params_out, "cross_apply": ca, "cross_apply_note": note,
                   "summary": summary})
