"""Minimal per-unit HTML report from a calibration file (dict).

Self-contained: figures are inline PNG (base64).  Computes nothing the models
own: curves are evaluated from the stored polynomial coefficients.
"""
from __future__ import annotations

import base64
import html
import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from acquisition.samples import write_text_atomic  # noqa: E402


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def _poly(coeffs, dT):
    return np.polyval(list(reversed(coeffs)), dT)


def gyro_figure(cal: dict) -> str | None:
    g = cal.get("gyro")
    if not g or not cal.get("temp_range_c"):
        return None
    lo, hi = cal["temp_range_c"]
    T = np.linspace(lo, hi, 200)
    fits = g.get("fits") or {}
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.2), sharex=True)
    for k, (ax, a) in enumerate(zip(axes, "xyz")):
        for order, style in (("1", "--"), ("2", "-")):
            m = fits.get(order) or fits.get(int(order))
            if m:
                ax.plot(T, np.degrees(_poly(m["coeffs"][k], T - m["t_ref_c"])), style,
                        label="linear" if order == "1" else "parabolic")
        ax.set_title(f"gyro {a} bias vs temperature")
        ax.set_xlabel("unit temperature (°C)")
        ax.set_ylabel("bias (°/s)")
        ax.legend()
    return _png(fig)


def render_unit_report(cal: dict) -> str:
    qc = cal.get("qc") or {}
    status = "PASS" if qc.get("pass", True) else "FAIL"
    reasons = "".join(f"<li>{html.escape(r)}</li>" for r in qc.get("reasons", []))
    rows = [("unit", cal["unit_id"]), ("status", status),
            ("validity range (°C)", "–".join(f"{v:.1f}" for v in cal.get("temp_range_c") or [])),
            ("reference temperature (°C)", f"{cal['t_ref_c']:.1f}"),
            ("sensors", ", ".join(s for s in ("gyro", "accel", "mag") if cal.get(s)))]
    if cal.get("gyro"):
        rows.append(("gyro model order", str(cal["gyro"]["model"]["order"])))
    if cal.get("mag"):
        m = cal["mag"]
        rows.append(("magnetic method", str(m.get("method"))))
        if m.get("field_ut") is not None:
            rows.append(("field magnitude seen (µT)", f"{m['field_ut']:.2f}"))
    table = "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(str(v))}</td></tr>"
                    for k, v in rows)
    img = gyro_figure(cal)
    fig = (f'<img alt="gyro bias versus temperature" src="data:image/png;base64,{img}">'
           if img else "")
    prov = cal.get("provenance") or {}
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<title>thermocal unit {html.escape(cal['unit_id'])}</title>
<style>body{{font-family:sans-serif;margin:2em}} th{{text-align:left;padding-right:1em}}
img{{max-width:100%}}</style></head><body>
<h1>Calibration report: unit {html.escape(cal['unit_id'])}</h1>
<table>{table}</table>
{f'<h2>Reasons</h2><ul>{reasons}</ul>' if reasons else ''}
<h2>Gyro bias versus temperature</h2>
{fig}
<p>thermocal {html.escape(str(prov.get('software_version', '')))},
created {html.escape(str(prov.get('created_utc', '')))}</p>
</body></html>
"""


def write_unit_report(cal: dict, path: str | Path) -> None:
    write_text_atomic(path, render_unit_report(cal))
