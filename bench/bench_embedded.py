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


_PARENT = [0, 0, 0, 0, 1, 2, 3, 2, 3, 3, 4, 5, 6, 7, 8, 9, 7, 8, 9, 9, 10, 11, 12, 13, 14, 15, 16,
           17, 18, 19, 16, 17, 18, 19, 19]          # monomial k = parent[k] x axis[k] (as the C)
_AXIS = [0, 0, 1, 2, 0, 0, 0, 1, 1, 2, 0, 0, 0, 0, 0, 0, 1, 1, 1, 2, 0, 0, 0, 0, 0, 0, 0, 0, 0,
         0, 1, 1, 1, 1, 2]


def emulated_sums(mag, acc, rounded: str):
    """The 155 sums of tc_fit_add (no start: about the first sample) with the per-sample
    arithmetic in float32 as the C does it, summed exactly: ``rounded`` "inputs" (only the
    readings rounded to float32), "monomials" (also the monomial chain), "products" (also
    the accelerometer direction and the products g_i g_k x monomial, g_i x monomial: the C
    before its product errors were compensated).  Returns a Moments for the Python solve."""
    from thermocal.models import linearised as L
    f32 = np.float32
    m32, a32 = np.asarray(mag).astype(f32), np.asarray(acc).astype(f32)
    mo = L.accumulate(mag, acc)
    scale = f32(L.pow2_near(float(np.sqrt(m32[0].astype(float) @ m32[0]))))
    x = ((m32 - m32[0]) * (f32(1) / scale)).astype(f32)
    rm, rp = rounded in ("monomials", "products"), rounded == "products"
    mono = [np.ones(len(x), f32 if rm else float)]
    for k in range(1, 35):
        v = mono[_PARENT[k]] * (x[:, _AXIS[k]] if rm else x[:, _AXIS[k]].astype(float))
        mono.append(v.astype(f32) if rm else v)
    mono = np.column_stack(mono).astype(float)
    a = a32.astype(float)
    if rp:
        gn = np.sqrt((a32[:, 0] * a32[:, 0] + a32[:, 1] * a32[:, 1]) + a32[:, 2] * a32[:, 2])
        g = (a32 / gn[:, None]).astype(f32)
    else:
        g = a / np.sqrt(np.sum(a * a, axis=1))[:, None]

    def prod(u, v):
        return (u.astype(f32) * v.astype(f32)).astype(float) if rp else u * v
    phi = [L._EIDX[e] for e in L.PHI]
    mo.S = mono.sum(axis=0)
    mo.T = np.array([prod(mono[:, phi], prod(g[:, i], g[:, k])[:, None]).sum(axis=0)
                     for i, k in L._QIDX])
    mo.V = np.array([prod(mono[:, :20], g[:, i][:, None]).sum(axis=0) for i in range(3)])
    mo.ref, mo.scale = m32[0].astype(float), float(scale)
    return mo


def float_table(out=print):
    """Model 12 in single precision on the real SAP6 runs (24 shots: few samples, residuals
    ~1e-3 of the field, so the residual costs that set the variance-component weight cancel
    by ~1e6 in the moment sums): the exact (double) Python solve of sums formed with the C's
    float32 per-sample arithmetic (emulated), with every sum rounded once to float, and the
    host float build of the C as it is, each against the Python twin."""
    from thermocal.models import linearised as L
    from thermocal.pipeline import onboard
    vecs = [v for v in onboard.load_vectors() if v["name"].startswith("sap6_")
            and v["model"] == "12"]
    if not vecs:
        out("\nSAP6 vectors not present: skipped")
        return
    res = None
    if onboard.host_compiler():
        with tempfile.TemporaryDirectory() as tmp:
            res = onboard.parse_selftest(onboard.run_selftest(
                onboard.build_host(vecs, Path(tmp), real="float")))
    out("\nModel 12 in single precision on SAP6 (max |Δ offset| [µT] / max |Δ matrix| against "
        "the Python twin; targets 1e-3 µT / 1e-5)\n")
    out("| run | float32 inputs | + monomials | + products (sums exact) | every sum rounded "
        "once to float | C float (host) | iterations C float / Python |")
    out("|---|---|---|---|---|---|---|")
    for v in vecs:
        mag, acc = np.asarray(v["input"]["mag_ut"]), np.asarray(v["input"]["accel"])
        e = v["expected"]

        def err(r):
            return (f"{np.max(np.abs(np.subtract(r['offset_ut'], e['offset_ut']))):.1e} / "
                    f"{np.max(np.abs(np.ravel(r['matrix']) - np.ravel(e['matrix']))):.1e}")
        cells = [err(L.solve(emulated_sums(mag, acc, k), "12"))
                 for k in ("inputs", "monomials", "products")]
        mo = L.accumulate(mag, acc)
        for k in "STV":
            setattr(mo, k, getattr(mo, k).astype(np.float32).astype(float))
        cells.append(err(L.solve(mo, "12")))
        if res:
            c = res["vectors"][v["name"]]
            cells.append(err({"offset_ut": [c["ox"], c["oy"], c["oz"]],
                              "matrix": [c[f"m{i}"] for i in range(9)]}))
            cells.append(f"{c['iterations']} / {e['iterations']}")
        else:
            cells += ["no host compiler", ""]
        out(f"| {v['name'].split('_', 1)[1].rsplit('_', 1)[0]} | " + " | ".join(cells) + " |")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--units", type=int, default=4)
    ap.add_argument("--no-mcu", action="store_true", help="skip the Cortex-M4F table")
    ap.add_argument("--only", choices=("heading", "sap6", "float", "mcu"),
                    help="print only this table")
    a = ap.parse_args(argv)
    if a.only:
        {"heading": lambda: heading_table(a.units), "sap6": sap6_table,
         "float": float_table, "mcu": mcu_table}[a.only]()
        return
    heading_table(a.units)
    sap6_table()
    float_table()
    if not a.no_mcu:
        mcu_table()


if __name__ == "__main__":
    main()
