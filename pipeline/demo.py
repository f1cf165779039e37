"""``thermocal demo``: the main job end to end on the simulated rig.

Simulates units (hair-dryer/freezer sweep while swinging), runs the DVC
pipeline over them in a self-contained folder, then applies each calibration
to a separate validation recording of the same unit and prints heading error
and gyro residual before and after calibration, scored against the truth.
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
from pathlib import Path

from acquisition.samples import read_samples, write_samples
from acquisition.simulator import simulate_fleet, true_state
from models.calibration import apply_calibration

from .commands import load_calibration
from .scoring import score

REPO = Path(__file__).resolve().parents[1]
VALIDATION = {"duration_s": 900.0, "thermal": {"profile": "chamber",
                                                "chamber_steps": [[-5, 6, 200], [20, 6, 150],
                                                                  [45, 6, 200]]},
              "motion": {"max_tilt_deg": 40.0}}


def _dvc() -> str:
    cand = Path(sys.executable).with_name("dvc")
    if cand.exists():
        return str(cand)
    found = shutil.which("dvc")
    if not found:
        raise ValueError("dvc is not installed; run 'make demo' (installs it) or "
                         "pip install 'thermocal[pipeline]'")
    return found


def run_demo(out: Path, n_units: int = 3, seed: int = 1) -> list[dict]:
    out.mkdir(parents=True, exist_ok=True)
    for name in ("dvc.yaml", "params.yaml"):
        shutil.copy2(REPO / name, out / name)
    env = {**os.environ, "DVC_NO_ANALYTICS": "1"}
    bindir = str(Path(sys.executable).parent)
    env["PATH"] = bindir + os.pathsep + env.get("PATH", "")
    if not (out / ".dvc").exists():
        subprocess.run([_dvc(), "init", "--no-scm", "-q"], cwd=out, check=True, env=env)
    raw = out / "data" / "raw"
    val = out / "data" / "validation"
    print(f"simulating {n_units} units (hair dryer then freezer, swinging) ...", flush=True)
    for (df, truth), (vdf, vtruth) in zip(simulate_fleet(n_units, seed=seed),
                                          simulate_fleet(n_units, VALIDATION, seed=seed, run=1)):
        uid = truth["unit_id"]
        if not (raw / uid / "sweep.parquet").exists():
            write_samples(df, raw / uid / "sweep.parquet")
        write_samples(vdf, val / uid / "validation.parquet")
        vtruth_path = val / uid / "validation.truth.json"
        vtruth_path.write_text(__import__("json").dumps(vtruth))
    print("running the pipeline: dvc repro", flush=True)
    proc = subprocess.run([_dvc(), "repro", "-q"], cwd=out, env=env, capture_output=True,
                          text=True)
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["(no output)"]
        raise ValueError(f"{out}: dvc repro failed: {tail[0]}")
    rows = []
    import json
    for unit_dir in sorted(val.iterdir()):
        uid = unit_dir.name
        vdf = read_samples(unit_dir / "validation.parquet")
        vtruth = json.loads((unit_dir / "validation.truth.json").read_text())
        state = true_state(vtruth)
        cal = load_calibration(out / "out" / "cal" / f"{uid}.json")
        cdf, _ = apply_calibration(cal, vdf)
        before, after = score(vdf, vtruth, state), score(cdf, vtruth, state)
        rows.append({"unit": uid, "pass": cal.qc.get("pass", True),
                     "heading_raw": before["heading_rms_deg"], "heading_cal": after["heading_rms_deg"],
                     "gyro_raw": before["gyro_rms_dps"], "gyro_cal": after["gyro_rms_dps"]})
    return rows


def cmd_demo(args) -> int:
    out = Path(args.out).resolve()
    rows = run_demo(out, args.units, args.seed)
    print()
    print(f"calibrations : {out / 'out' / 'cal'}")
    print(f"tables       : {out / 'out' / 'tables'}")
    print(f"reports      : {out / 'out' / 'reports'}")
    print(f"metrics      : {out / 'out' / 'metrics'} (dvc metrics show; plots: dvc plots show)")
    print(f"firmware     : {out / 'out' / 'firmware'} (C header + apply, PX4, ArduPilot)")
    print(f"fleet store  : {out / 'out' / 'fleet'} (Parquet; CSV {out / 'out' / 'fleet.csv'})")
    print()
    print("validation run per unit (static holds, tilt ≤ 40°, -5..45 °C), scored with the truth:")
    print(f"{'unit':<10} {'QC':<5} {'heading RMS raw':>16} {'calibrated':>11} "
          f"{'gyro RMS raw':>13} {'calibrated':>11}")
    for r in rows:
        print(f"{r['unit']:<10} {'pass' if r['pass'] else 'FAIL':<5} {r['heading_raw']:>14.2f}° "
              f"{r['heading_cal']:>10.3f}° {r['gyro_raw']:>10.3f}°/s {r['gyro_cal']:>8.4f}°/s")
    return 0


def add_parser(sub) -> None:
    p = sub.add_parser("demo", formatter_class=argparse.ArgumentDefaultsHelpFormatter,
                       help="run the main job end to end on the simulated rig",
                       description="Simulate units, run the DVC pipeline, print where the "
                       "outputs are and heading/gyro error before and after calibration.")
    p.add_argument("--out", default="demo", help="working folder")
    p.add_argument("--units", type=int, default=3)
    p.add_argument("--seed", type=int, default=1)
    p.set_defaults(func=cmd_demo)
