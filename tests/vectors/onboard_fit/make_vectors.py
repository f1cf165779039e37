"""Write the on-board fit's test vectors (inputs, expected outputs, iteration counts) from the
Python twin, thermocal.models.linearised; the C side (tests/test_onboard_fit.py) checks them.

    .venv/bin/python tests/vectors/onboard_fit/make_vectors.py

Inputs are rounded to 1e-6 before the expected outputs are computed from them, so the
JSON holds exactly what both sides read."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[2]
REAL = REPO.parent / "shared" / "data" / "real"
sys.path.insert(0, str(REPO))

from thermocal.acquisition.sim.simulator import oracle_apply, simulate_unit, true_state  # noqa: E402
from thermocal.models.linearised import FitStart, accumulate, solve  # noqa: E402
from thermocal.models.magnetic import fit_magnetic  # noqa: E402

MAG = ["mag_x", "mag_y", "mag_z"]
ACC = ["accel_x", "accel_y", "accel_z"]
HAND = {"duration_s": 90.0, "motion": {"hold_s": [0.4, 1.2], "move_s": [1.0, 2.5],
                                       "linear_accel": 0.2}}


def sim_static(seed: int, n: int, cfg: dict | None = None, run: int = 0):
    """n static samples (evenly picked) of a simulated unit at 20 °C, oracle accelerometer."""
    c = {"duration_s": 600.0, "thermal": {"profile": "constant", "room_c": 20.0}}
    c.update(cfg or {})
    df, truth = simulate_unit(c, seed=seed, run=run)
    st = true_state(truth)
    orc = oracle_apply(truth, df)
    idx = np.flatnonzero(~st["moving"])
    idx = idx[np.linspace(0, len(idx) - 1, n).round().astype(int)]
    return df[MAG].to_numpy()[idx], orc[ACC].to_numpy()[idx]


def vector(name, model, mag, acc=None, start=None, source=""):
    mag = np.round(np.asarray(mag, float), 6)
    acc = None if acc is None else np.round(np.asarray(acc, float), 6)
    mo = accumulate(mag, acc, start)
    res = solve(mo, model, start)
    return {"name": name, "model": str(model), "source": source,
            "input": {"mag_ut": mag.tolist(), "accel": None if acc is None else acc.tolist(),
                      "start": None if start is None else start.to_dict()},
            "expected": res}


def main():
    vecs = []
    m, a = sim_static(101, 300)
    src = "simulator swing, seed 101, 300 static samples, 20 °C, oracle accelerometer"
    for model in ("3", "9", "classic"):
        vecs.append(vector(f"sim_swing_{model}", model, m, None, source=src))
    vecs.append(vector("sim_swing_12", "12", m, a, source=src))
    m1k, a1k = sim_static(101, 1000)
    vecs.append(vector("sim_swing_12_n1000", "12", m1k, a1k, source=src.replace("300", "1000")))
    mh, ah = sim_static(102, 300, HAND)
    vecs.append(vector("sim_hand_12", "12", mh, ah,
                       source="simulator hand-turned-like (holds 0.4–1.2 s), seed 102, 300 samples"))
    # factory start from another recording of the same unit; a field recalibration from it
    mf, af = sim_static(101, 2000, run=1)
    fc = fit_magnetic(mf, None, af, None, method="accel_dot")
    start = FitStart(offset_ut=np.asarray(fc.offset_poly)[:, 0].tolist(), matrix=fc.matrix,
                     field_ut=fc.field_ut, limits={})
    from thermocal.models.linearised import default_limits
    start.limits = default_limits()
    vecs.append(vector("sim_swing_12_start", "12", m, a, start,
                       source=src + "; start = accel_dot fit of run 1"))
    vecs.append(vector("sim_swing_9_start", "9", m, None, start, source=src + "; start"))
    # real data: every SAP6 run with model 12 (24 shots each: the hardest case for single
    # precision, few samples with residuals ~1e-3 of the field), BB also classic
    from thermocal.models.magnetic import fit_ellipsoid_dls
    for sap in sorted((REAL / "cave_survey_mag_grav" / "SAP6").glob("*.json")):
        d = json.loads(sap.read_text())
        grav = np.asarray(d["grav"], float)
        c, T = fit_ellipsoid_dls(grav)
        acc = -(grav - c) @ T.T * 9.80665
        vecs.append(vector(f"sap6_{sap.stem}_12", "12", d["mag"], acc,
                           source=f"real: SAP6 run {sap.stem} (24 shots), grav ellipsoid-corrected, "
                                  "as specific force"))
        if sap.stem == "BB":
            vecs.append(vector("sap6_BB_classic", "classic", d["mag"], None,
                               source="real: SAP6 BB"))
    counts = REAL / "mag_counts" / "mag_out.txt"
    if counts.exists():
        mc = np.loadtxt(counts)
        vecs.append(vector("mag_counts_9", "9", mc, None,
                           source="real: mag_counts (raw counts: field check fails)"))
    # refusals
    rng = np.random.default_rng(3)
    t = rng.uniform(0, 2 * np.pi, 400)
    z = rng.uniform(-1, 1, 400)
    r = np.sqrt(1 + z ** 2 / 4)
    hyp = np.column_stack([r * np.cos(t), r * np.sin(t), z]) * 30 + [10, -5, 3]
    vecs.append(vector("hyperboloid_classic", "classic", hyp, None,
                       source="one-sheet hyperboloid: classic refuses (degenerate)"))
    ang = np.linspace(0, 2 * np.pi, 300)
    ring = np.column_stack([20 * np.cos(ang), 20 * np.sin(ang), np.full(300, 40.0)]) + [3, 4, 5]
    vecs.append(vector("planar_9", "9", ring, None, source="turned about one axis: planar"))
    vecs.append(vector("few_9", "9", m[:5], None, source="5 samples"))
    vecs.append(vector("no_accel_12", "12", m, None, source="model 12 without accelerometer"))
    for p in HERE.glob("*.json"):
        p.unlink()
    for v in vecs:
        (HERE / f"{v['name']}.json").write_text(json.dumps(v, separators=(",", ":")) + "\n")
        e = v["expected"]
        print(f"{v['name']:22s} {e['status']:14s} iterations {e['iterations']:3d} "
              f"field {e['field_ut']}")


if __name__ == "__main__":
    main()
