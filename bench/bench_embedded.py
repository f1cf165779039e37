"""Benchmark of the on-board magnetometer fit (models/linearised.py, firmware/thermocal_fit.c).

    .venv/bin/python bench/bench_embedded.py [--units 4] [--no-mcu]

1. Heading: per simulated unit (seed 100+u, constant 20 °C) a calibration recording —
   "swing" (600 s, holds 4–12 s anywhere on the sphere), "hand-like holds" (90 s: holds
   0.4–1.2 s, moves 1–2.5 s, 0.2 m/s² jitter) or the simulator's own hand mode
   (HAND_PRESET: 30 s at 10 Hz turned continuously) — fitted with the oracle
   accelerometer (static samples; every sample for the hand mode) or magnetometer only
   by thermocal's best Python fit (fit_magnetic auto: accel_dot / iterative9, LM) and by
   the linearised on-board fit (12 / 9); scored by the RMS heading error on a validation
   recording of the same unit (500 s, tilt ≤ 40°, static).
2. SAP6 (real, 24 shots per run): std of |B| and of the dip after each fit.
3. Cortex-M4F (qemu -M mps2-an386 -icount shift=0, semihosting; gcc-arm-none-eabi -Os,
   single precision, hard float): code size of thermocal_fit.o (arm-none-eabi-size),
   accumulator state, solver scratch, and instructions for every test vector (the
   guest reads a 25 MHz timer; under -icount shift=0 one instruction = 1 ns, i.e. 40 per
   tick, checked by a 2,000,000-instruction loop), with the time at 168 MHz assuming one
   instruction per cycle.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from thermocal.acquisition.sim.simulator import oracle_apply, simulate_unit, true_state  # noqa: E402
from thermocal.models.heading import (tilt_compensated_heading,  # noqa: E402
                                      true_heading_from_rotation, wrap180)
from thermocal.models.magnetic import fit_magnetic  # noqa: E402

MAG = ["mag_x", "mag_y", "mag_z"]
ACC = ["accel_x", "accel_y", "accel_z"]
CONST = {"thermal": {"profile": "constant", "room_c": 20.0}}
SETS = {"swing": {"duration_s": 600.0, **CONST},
        "hand": {"duration_s": 90.0, **CONST,
                 "motion": {"hold_s": [0.4, 1.2], "move_s": [1.0, 2.5], "linear_accel": 0.2}}}
MCU_HZ = 168e6


def heading_ratio_case(cfg: dict, seed: int, kind: str = "12 static") -> dict:
    """RMS heading error [deg] of the best Python fit and of the linearised fit.

    kind "12 static": accelerometer-aided on the static samples; "12 all": on every
    sample (the accelerometer also sees the motion); "9": magnetometer only."""
    df, truth = simulate_unit(cfg, seed=seed)
    st = true_state(truth)
    orc = oracle_apply(truth, df)
    mag, acc, static = df[MAG].to_numpy(), orc[ACC].to_numpy(), ~st["moving"]
    if kind == "9":
        acc = static = None
    elif kind == "12 all":
        static = None
    vdf, vtr = simulate_unit({"duration_s": 500.0, **CONST, "motion": {"max_tilt_deg": 40.0}},
                             seed=seed, run=1)
    vst = true_state(vtr)
    vorc = oracle_apply(vtr, vdf)
    vs = ~vst["moving"]
    va, vm = vorc[ACC].to_numpy()[vs], vdf[MAG].to_numpy()[vs]
    ref = true_heading_from_rotation(vst["rot"].as_matrix()[vs])

    def rms(cal):
        e = wrap180(tilt_compensated_heading(va, cal.correct(vm)) - ref)
        return float(np.sqrt(np.mean(e ** 2)))

    best = fit_magnetic(mag, None, acc, static, method="auto")
    lin = fit_magnetic(mag, None, acc, static, method="linearised")
    return {"best": rms(best), "linearised": rms(lin), "best_method": best.method,
            "n_static": int(len(mag) if static is None else static.sum()),
            "iterations": lin.stats["iterations"], "status": lin.stats["stop_reason"]}


def heading_table(units: int, out=print):
    from thermocal.acquisition.sim.simulator import HAND_PRESET
    hand = {**HAND_PRESET, "thermal": {"profile": "constant", "room_c": 20.0,
                                       "self_heat_c": 0.0}}
    cases = [("swing", SETS["swing"], "12 static"), ("hand-like holds", SETS["hand"], "12 static"),
             ("simulate --motion hand (30 s, 10 Hz)", hand, "12 all"),
             ("simulate --motion hand (30 s, 10 Hz)", hand, "9")]
    out("\nHeading RMS [deg] on the validation recordings (mean over units; ratio = "
        "linearised / best, worst unit in brackets)\n")
    out("| set | fit | units | samples fitted | best Python | linearised | ratio | iterations |")
    out("|---|---|---|---|---|---|---|---|")
    for name, cfg, kind in cases:
        rows = [heading_ratio_case(cfg, 100 + u, kind) for u in range(units)]
        b = np.mean([r["best"] for r in rows])
        li = np.mean([r["linearised"] for r in rows])
        worst = max(r["linearised"] / r["best"] for r in rows)
        out(f"| {name} | {kind} | {units} | {int(np.mean([r['n_static'] for r in rows]))} | "
            f"{b:.3f} ({rows[0]['best_method']}) | {li:.3f} | {li / b:.3f} ({worst:.3f}) | "
            f"{int(np.mean([r['iterations'] for r in rows]))} |")


def sap6_table(out=print):
    from bench.bench_magnetic import SAP6, _grav_to_accel, _spreads
    if not SAP6.exists():
        out("\nSAP6 not present: skipped")
        return
    out("\nSAP6 (real, 24 shots): std of |B| [% of mean] and of dip [deg]\n")
    out("| run | \\|B\\| best | \\|B\\| linearised | ratio | dip best | dip linearised | ratio |"
        " iterations |")
    out("|---|---|---|---|---|---|---|---|")
    for f in sorted(SAP6.glob("*.json")):
        d = json.loads(f.read_text())
        mag, acc = np.asarray(d["mag"], float), _grav_to_accel(np.asarray(d["grav"], float))
        fb, db = _spreads(fit_magnetic(mag, None, acc, None, method="auto").correct(mag), acc)
        lin = fit_magnetic(mag, None, acc, None, method="linearised")
        fl, dl = _spreads(lin.correct(mag), acc)
        out(f"| {f.stem} | {100 * fb:.3f} | {100 * fl:.3f} | {fl / fb:.3f} | {db:.3f} | "
            f"{dl:.3f} | {dl / db:.3f} | {lin.stats['iterations']} |")


def _errors(c: dict, e: dict) -> tuple[float, float]:
    """max |Δ offset| [µT] and max |Δ matrix element| of a C result against the vector."""
    if e["offset_ut"] is None:
        return float("nan"), float("nan")
    do = np.max(np.abs(np.subtract([c["ox"], c["oy"], c["oz"]], e["offset_ut"])))
    dm = np.max(np.abs(np.subtract([c[f"m{i}"] for i in range(9)], np.ravel(e["matrix"]))))
    return float(do), float(dm)


def mcu_table(out=print):
    from thermocal.models.linearised import STATUS
    from thermocal.pipeline import onboard
    why = onboard.arm_toolchain_missing()
    if why:
        out(f"\nCortex-M4F: skipped ({why})")
        return
    vecs = onboard.load_vectors()
    with tempfile.TemporaryDirectory() as tmp:
        elf = onboard.build_arm(vecs, Path(tmp))
        sizes = onboard.arm_sizes(Path(tmp) / "thermocal_fit_m4f.o")
        lean = onboard.arm_sizes(onboard.build_arm_object("thermocal_fit", Path(tmp),
                                                          ("-DTC_FIT_NO_CLASSIC",)))
        rec = onboard.arm_sizes(Path(tmp) / "thermocal_fit_record_m4f.o")
        syms = onboard.arm_symbol_sizes(Path(tmp) / "thermocal_fit_m4f.o")
        libm = {k: v for k, v in onboard.arm_symbol_sizes(elf).items()
                if k in ("atan2f", "atanf", "sqrtf", "fabsf", "__ieee754_atan2f", "memset")}
        res = onboard.parse_selftest(onboard.run_selftest(elf, qemu=True, timeout=900))
        host = onboard.parse_selftest(onboard.run_selftest(onboard.build_host(vecs, Path(tmp))))
    insns, ticks = res["calib"]
    per_tick = insns / ticks
    out(f"\nCortex-M4F (qemu mps2-an386, -icount shift=0): thermocal_fit.o text "
        f"{sizes['text']} B, data {sizes['data']} B, bss (solver scratch) {sizes['bss']} B; "
        f"without the classic method (-DTC_FIT_NO_CLASSIC) text {lean['text']} B; "
        f"thermocal_fit_record.o text {rec['text']} B; "
        f"accumulator state sizeof(tc_fit_t) = {res['sizeof_state']} B; "
        f"clock check: {insns} instructions = {ticks} ticks ({per_tick:.2f} per tick)\n")
    out("code by function (arm-none-eabi-nm --size-sort -S thermocal_fit.o; static helpers "
        "inlined by -Os count in their caller): " +
        ", ".join(f"{k} {v}" for k, v in syms.items()))
    out("pulled from newlib by the link (not in the text above): " +
        (", ".join(f"{k} {v} B" for k, v in libm.items()) or "none") + "\n")
    out("| vector | model | samples | status | iterations (M4F / Python / host double) | "
        "add [instr] | solve [instr] | total [instr] | at 168 MHz [ms] |")
    out("|---|---|---|---|---|---|---|---|---|")
    for v in vecs:
        c, hd = (r["vectors"][v["name"]] for r in (res, host))
        a, s = c["t_add"] * per_tick, c["t_solve"] * per_tick
        out(f"| {v['name']} | {v['model']} | {c['n']} | {STATUS[c['status']]} | "
            f"{c['iterations']} / {v['expected']['iterations']} / {hd['iterations']} | "
            f"{a / 1e3:.0f} k | {s / 1e3:.0f} k | {(a + s) / 1e6:.2f} M | "
            f"{(a + s) / MCU_HZ * 1e3:.1f} |")
    out("\nC against the Python twin (max |Δ offset| [µT] / max |Δ matrix element|; targets "
        "1e-3 µT / 1e-5 in single precision)\n")
    out("| vector | model | start | host double | M4F float |")
    out("|---|---|---|---|---|")
    for v in vecs:
        e = v["expected"]
        if e["offset_ut"] is None:
            continue
        cells = [_errors(r["vectors"][v["name"]], e) for r in (host, res)]
        out(f"| {v['name']} | {v['model']} | {'yes' if v['input']['start'] else 'no'} | " +
            " | ".join(f"{do:.1e} / {dm:.1e}" for do, dm in cells) + " |")


def float_floor_table(out=print, trials: int = 20):
    """What single precision can give for model 12 without a start: the Python twin (exact
    double arithmetic) on the vector's sums taken about the solution's centre and rounded
    once to float (every sum × (1 + u), u uniform in ±2⁻²⁴), with and without the
    variance-component rounds (VC_ROUNDS = 1: W fixed at W0), and the relative error that
    the rounding puts into the two costs and the balance λ that sets W."""
    import copy
    from thermocal.models import linearised as L
    from thermocal.pipeline import onboard
    out("\nFloat floor of model 12 without a start: sums rounded once to float, solved "
        f"exactly ({trials} draws; max |Δ matrix| median / max)\n")
    out("| vector | samples | rms \\|u\\|−1 | Δ matrix, VC rounds | Δ matrix, W fixed | "
        "cost_m error | cost_d error | λ error |")
    out("|---|---|---|---|---|---|---|---|")
    rounds = L.VC_ROUNDS
    for v in onboard.load_vectors():
        if v["model"] != "12" or v["input"]["start"] or v["expected"]["matrix"] is None:
            continue
        mag, acc = np.asarray(v["input"]["mag_ut"]), np.asarray(v["input"]["accel"])
        base = L.solve(L.accumulate(mag, acc), "12")
        st = L.FitStart(offset_ut=base["offset_ut"], matrix=base["matrix"],
                        field_ut=base["field_ut"])
        mo = L.accumulate(mag, acc, st)             # the sums about the centre, as the C keeps them
        G, H, cen = L.gram(mo)
        A = np.asarray(base["matrix"]) * mo.scale / base["field_ut"]
        h = (np.asarray(base["offset_ut"]) - mo.ref) / mo.scale - cen
        c = float(H[0, :13] @ L._dot_coeffs(A, h, 0.0)) / mo.n_acc

        def costs(G, H):
            rm = L._quad_coeffs(A.T @ A, h)
            rm[0] -= 1.0
            rc = L._dir_coeffs(A, h, c)
            return float(rm @ G @ rm), float(rc @ H @ rc)

        cm0, cd0 = costs(G, H)
        rng = np.random.default_rng(1)
        dm = {rounds: [], 1: []}
        err = []
        for _ in range(trials):
            m2 = copy.deepcopy(mo)
            for k in "STV":
                a = getattr(m2, k)
                setattr(m2, k, a * (1 + 2.0 ** -24 * rng.uniform(-1, 1, a.shape)))
            for r in dm:
                L.VC_ROUNDS = r
                try:
                    ref = L.solve(mo, "12")["matrix"]
                    dm[r].append(float(np.max(np.abs(np.subtract(L.solve(m2, "12")["matrix"],
                                                                 ref)))))
                finally:
                    L.VC_ROUNDS = rounds
            cm, cd = costs(*L.gram(m2)[:2])
            err.append((abs(cm / cm0 - 1), abs(cd / cd0 - 1),
                        abs(0.5 * ((cm / cm0 - 1) - (cd / cd0 - 1)))))
        e = np.asarray(err)

        def mm(x):
            return f"{np.median(x):.1e} / {np.max(x):.1e}"
        out(f"| {v['name']} | {mo.n} | {np.sqrt(cm0 / mo.n) / 2:.1e} | {mm(dm[rounds])} | "
            f"{mm(dm[1])} | {mm(e[:, 0])} | {mm(e[:, 1])} | {mm(e[:, 2])} |")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--units", type=int, default=4)
    ap.add_argument("--no-mcu", action="store_true", help="skip the Cortex-M4F table")
    ap.add_argument("--only", choices=("heading", "sap6", "floor", "mcu"),
                    help="print only this table")
    a = ap.parse_args(argv)
    if a.only:
        {"heading": lambda: heading_table(a.units), "sap6": sap6_table,
         "floor": float_floor_table, "mcu": mcu_table}[a.only]()
        return
    heading_table(a.units)
    sap6_table()
    float_floor_table()
    if not a.no_mcu:
        mcu_table()


if __name__ == "__main__":
    main()
