"""The on-board magnetometer fit: Python twin (models/linearised.py) vs the stored vectors,
C (pipeline/firmware/thermocal_fit.c) vs the vectors on the host (double and float) and on
an emulated Cortex-M4F (qemu mps2-an386, when the toolchain is installed), and the
linearised method against thermocal's best fit on simulated and real data."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from thermocal.models import FitError
from thermocal.models.linearised import CHECKS, STATUS, accumulate, fit_linearised, solve, FitStart
from thermocal.models.magnetic import fit_magnetic
from thermocal.pipeline import onboard

REPO = Path(__file__).resolve().parents[1]
REAL = REPO.parent / "shared/data/real"
VECS = onboard.load_vectors()
NAMES = [v["name"] for v in VECS]

# C single precision vs Python (double): the targets, 1e-3 µT and 1e-5, on every
# vector, the real 24-shot SAP6 one included (every sum Kahan-compensated; the centring
# shift and the residual costs that set the variance-component weight compensated too).
FLOAT_TOL = {"default": (1e-3, 1e-5)}


def _float_tol(v, table=FLOAT_TOL):
    return table.get(v["name"]) or table["default"]


def _inputs(v):
    inp = v["input"]
    acc = None if inp["accel"] is None else np.asarray(inp["accel"])
    st = None if inp["start"] is None else FitStart.from_dict(inp["start"])
    return np.asarray(inp["mag_ut"]), acc, st


def test_vectors_cover_every_model_and_status():
    assert {v["model"] for v in VECS} == {"3", "9", "12", "classic"}
    assert {v["expected"]["status"] for v in VECS} >= {"ok", "rejected", "degenerate",
                                                        "poor_coverage", "no_accel"}
    assert any(v["input"]["start"] for v in VECS)


@pytest.mark.parametrize("name", NAMES)
def test_python_reproduces_vectors(name):
    v = VECS[NAMES.index(name)]
    mag, acc, st = _inputs(v)
    got = solve(accumulate(mag, acc, st), v["model"], st)
    e = v["expected"]
    assert got["status"] == e["status"] and got["iterations"] == e["iterations"]
    assert got["failed_checks"] == e["failed_checks"]
    for k in ("offset_ut", "matrix", "field_ut", "dip_deg", "residual_rms_ut", "coverage"):
        if e[k] is None:
            assert got[k] is None
        else:
            np.testing.assert_allclose(got[k], e[k], rtol=1e-9, atol=1e-9)


def _check_c(c: dict, v: dict, off_tol: float, mat_tol: float, same_iterations: bool):
    e = v["expected"]
    assert STATUS[c["status"]] == e["status"], v["name"]
    assert [CHECKS[i] for i in range(len(CHECKS)) if c["failed_checks"] >> i & 1] == \
        e["failed_checks"], v["name"]
    if same_iterations:
        assert c["iterations"] == e["iterations"], v["name"]
    assert c["n"] == len(v["input"]["mag_ut"])
    if e["offset_ut"] is None:
        return
    np.testing.assert_allclose([c["ox"], c["oy"], c["oz"]], e["offset_ut"], rtol=0, atol=off_tol,
                               err_msg=v["name"])
    np.testing.assert_allclose([c[f"m{i}"] for i in range(9)], np.ravel(e["matrix"]), rtol=0,
                               atol=mat_tol, err_msg=v["name"])
    np.testing.assert_allclose(c["field_ut"], e["field_ut"], rtol=0, atol=20 * off_tol)
    assert abs(c["coverage"] - e["coverage"]) <= 1 / 32 + 1e-9       # a sample on a cell edge
    if e["dip_deg"] is not None:
        assert c["has_dip"] == 1 and abs(c["dip_deg"] - e["dip_deg"]) < 1e3 * off_tol


@pytest.fixture(scope="module")
def host_runs(tmp_path_factory):
    if onboard.host_compiler() is None:
        pytest.skip("no host C compiler (cc/gcc)")
    out = tmp_path_factory.mktemp("onboard_host")
    return {real: onboard.parse_selftest(onboard.run_selftest(onboard.build_host(VECS, out, real)))
            for real in ("double", "float")}


@pytest.mark.parametrize("name", NAMES)
def test_c_double_matches_python_exactly(host_runs, name):
    v = VECS[NAMES.index(name)]
    _check_c(host_runs["double"]["vectors"][name], v, 1e-6, 1e-8, same_iterations=True)


@pytest.mark.parametrize("name", NAMES)
def test_c_float_matches_python(host_runs, name):
    v = VECS[NAMES.index(name)]
    off, mat = _float_tol(v)
    _check_c(host_runs["float"]["vectors"][name], v, off, mat, same_iterations=False)


def test_state_sizes(host_runs):
    # 155 sums + their 155 16-bit low parts + reference, scale, counts, cell masks, start
    assert host_runs["float"]["sizeof_state"] <= 1024
    assert host_runs["double"]["sizeof_state"] <= 1700


_ARM_WHY = onboard.arm_toolchain_missing()


@pytest.fixture(scope="module")
def arm_run(tmp_path_factory):
    if _ARM_WHY:
        pytest.skip(f"Cortex-M4F check skipped: {_ARM_WHY}")
    out = tmp_path_factory.mktemp("onboard_arm")
    elf = onboard.build_arm(VECS, out)
    res = onboard.parse_selftest(onboard.run_selftest(elf, qemu=True, timeout=600))
    res["sizes"] = onboard.arm_sizes(out / "thermocal_fit_m4f.o")
    return res


@pytest.mark.skipif(bool(_ARM_WHY), reason=f"Cortex-M4F check skipped: {_ARM_WHY}")
def test_cortex_m4f_under_qemu(arm_run):
    assert set(arm_run["vectors"]) == set(NAMES)
    for v in VECS:
        off, mat = _float_tol(v)
        _check_c(arm_run["vectors"][v["name"]], v, off, mat, same_iterations=False)
    assert arm_run["sizeof_state"] <= 1024
    assert arm_run["sizes"]["text"] <= 8192 and arm_run["sizes"]["data"] == 0
    insns, ticks = arm_run["calib"]
    assert 35 <= insns / ticks <= 45           # qemu -icount shift=0: 1 ns each, 25 MHz timer


# ----------------------------------------------------------------------------- accuracy
SAP6 = REAL / "cave_survey_mag_grav" / "SAP6"
SAP6_RUNS = sorted(p.stem for p in SAP6.glob("*.json")) if SAP6.exists() else []


@pytest.mark.skipif(not SAP6_RUNS, reason="SAP6 real data not present")
@pytest.mark.parametrize("run", SAP6_RUNS)
def test_sap6_linearised_within_5_percent_of_best(run):
    import sys
    sys.path.insert(0, str(REPO))
    from bench.bench_magnetic import _grav_to_accel, _spreads
    d = json.loads((SAP6 / f"{run}.json").read_text())
    mag, acc = np.asarray(d["mag"], float), _grav_to_accel(np.asarray(d["grav"], float))
    best = fit_magnetic(mag, None, acc, None, method="auto")
    lin = fit_magnetic(mag, None, acc, None, method="linearised")
    assert lin.method == "linearised" and lin.stats["model"] == "12" and lin.qc["pass"]
    assert lin.axis_map == best.axis_map == "-Y-X-Z"
    fb, db = _spreads(best.correct(mag), acc)
    fl, dl = _spreads(lin.correct(mag), acc)
    assert fl <= 1.05 * fb and dl <= 1.05 * db, (fl, fb, dl, db)
    assert abs(lin.dip_deg - best.dip_deg) < 0.1


def test_scale_and_centring_point_are_the_c_bit_operations():
    """pow2_near = the exponent bits of x√2 (C: binary32), trunc6 = the significand cut to
    6 bits (C: the bit mask), so both sides normalise and centre at the same points."""
    from thermocal.models.linearised import pow2_near, trunc6
    rng = np.random.default_rng(5)
    x = np.exp(rng.uniform(-30, 30, 2000)) * rng.choice([-1.0, 1.0], 2000)
    for v in x:
        bits = np.array([v]).view(np.uint64) & np.uint64(0xFFFF800000000000)
        assert trunc6(float(v)) == float(bits.view(np.float64)[0])
        assert abs(trunc6(float(v))) <= abs(v) < abs(trunc6(float(v))) * (1 + 2.0 ** -5)
        if v > 0:
            p = pow2_near(float(v))
            assert p / np.sqrt(2) <= v <= p * np.sqrt(2) and np.log2(p) == int(np.log2(p))
            f = np.array([v * np.sqrt(2)], np.float32).view(np.uint32) & np.uint32(0x7F800000)
            assert p == float(f.view(np.float32)[0])
    assert trunc6(0.0) == 0.0 and pow2_near(0.0) == pow2_near(float("nan")) == 1.0
    assert pow2_near(1e-40) == pow2_near(1e39) == pow2_near(float("inf")) == 1.0
    assert pow2_near(43.36) == 32.0


def test_fit_magnetic_linearised_refusals():
    rng = np.random.default_rng(0)
    with pytest.raises(FitError, match="usable samples"):
        fit_magnetic(rng.normal(size=(5, 3)), method="linearised")
    a = np.linspace(0, 2 * np.pi, 300)
    ring = np.column_stack([20 * np.cos(a), 20 * np.sin(a), np.full(300, 40.0)])
    with pytest.raises(FitError, match="one plane"):
        fit_magnetic(ring, method="linearised")
    with pytest.raises(FitError, match="accelerometer"):
        fit_linearised(rng.normal(size=(50, 3)) * 40, model="12")
    t = rng.uniform(0, 2 * np.pi, 400)
    z = rng.uniform(-1, 1, 400)
    r = np.sqrt(1 + z ** 2 / 4)
    hyp = np.column_stack([r * np.cos(t), r * np.sin(t), z]) * 30
    with pytest.raises(FitError, match="not an ellipsoid|singular"):
        fit_linearised(hyp, model="classic")


def test_linearised_heading_on_simulated_sets():
    """Heading error of the on-board fit within 1.05× of thermocal's best (accel_dot) on
    a swinging and a hand-turned-like recording of one unit (constant 20 °C)."""
    import sys
    sys.path.insert(0, str(REPO))
    from bench.bench_embedded import SETS, heading_ratio_case
    for name in ("swing", "hand"):
        res = heading_ratio_case(SETS[name], seed=100)
        assert res["linearised"] <= 1.05 * res["best"], (name, res)


# ----------------------------------------------------------------------------- records
def test_c_records_decode_to_the_results(host_runs):
    for real in ("double", "float"):
        res = host_runs[real]
        for name, c in res["vectors"].items():
            rec = onboard.decode_record(res["records"][name], name)
            assert rec["status"] == STATUS[c["status"]] and rec["iterations"] == c["iterations"]
            assert rec["unit_id"] == name[:16] and rec["base_run_id"] == "0123456789abcdef"
            assert rec["n"] == c["n"] and rec["model"] == VECS[NAMES.index(name)]["model"]
            np.testing.assert_allclose(rec["offset_ut"], [c["ox"], c["oy"], c["oz"]],
                                       rtol=1e-6, atol=1e-9)
            np.testing.assert_allclose(np.ravel(rec["matrix"]), [c[f"m{i}"] for i in range(9)],
                                       rtol=1e-6, atol=1e-9)
            assert (rec["dip_deg"] is None) == (c["has_dip"] == 0)
    raw = bytearray(host_runs["float"]["records"]["sim_swing_12"])
    raw[60] ^= 1
    with pytest.raises(ValueError, match="CRC-32"):
        onboard.decode_record(bytes(raw), "x.tcfit")
    with pytest.raises(ValueError, match="bytes"):
        onboard.decode_record(bytes(raw[:100]), "x.tcfit")


def test_export_start_apply_onboard_fleet_and_drift(tmp_path, capsys):
    """Factory calibration → export (start) → the C fit on the unit (host build, from the
    exported start) with +3 µT of new hard iron → apply --onboard → fleet → drift."""
    if onboard.host_compiler() is None:
        pytest.skip("no host C compiler (cc/gcc)")
    from thermocal.acquisition.samples import write_samples
    from thermocal.acquisition.sim.simulator import simulate_unit, true_state
    from thermocal.models.calibration import apply_calibration
    from thermocal.pipeline.cli import main
    from thermocal.pipeline.commands import fit_files, load_calibration
    from thermocal.pipeline.config import load_params
    df, _ = simulate_unit({"unit_id": "F1", "duration_s": 3000.0, "rate_hz": 10.0}, seed=31)
    factory = fit_files([write_samples(df, tmp_path / "factory" / "sweep.parquet")],
                        load_params(None))
    fpath = tmp_path / "F1.json"
    fpath.write_text(json.dumps(factory.to_dict()))
    assert main(["export", str(fpath), "-o", str(tmp_path / "exp"), "--no-device-id"]) == 0
    fw = tmp_path / "exp" / "firmware"
    start = json.loads((fw / "F1" / "F1_fit_start.json").read_text())
    assert start["unit_id"] == "F1" and len(start["base_run_id"]) == 16
    assert "TC_FIT_START" in (fw / "F1" / "F1_fit_start.h").read_text()
    assert (fw / "thermocal_fit.c").exists() and (fw / "thermocal_fit_record.c").exists()
    # in the field: same unit, new hard iron, 20 °C, the unit's calibrated accelerometer
    fdf, ftruth = simulate_unit({"unit_id": "F1", "duration_s": 600.0, "rate_hz": 10.0,
                                 "thermal": {"profile": "constant", "room_c": 20.0}},
                                seed=31, run=1)
    fdf["mag_x"] += 3.0
    fpath_s = write_samples(fdf, tmp_path / "field.parquet")
    cal_out, _ = apply_calibration(factory, fdf)
    idx = np.flatnonzero(~true_state(ftruth)["moving"])
    idx = idx[np.linspace(0, len(idx) - 1, 300).round().astype(int)]
    vec = {"name": "F1", "model": "12",
           "input": {"mag_ut": fdf[["mag_x", "mag_y", "mag_z"]].to_numpy()[idx].tolist(),
                     "accel": cal_out[["accel_x", "accel_y", "accel_z"]].to_numpy()[idx].tolist(),
                     "start": start}}
    exe = onboard.build_host([vec], tmp_path / "unit", "float")
    rec = onboard.parse_selftest(onboard.run_selftest(exe))["records"]["F1"]
    (tmp_path / "F1.tcfit").write_bytes(rec)
    field = tmp_path / "F1_field.json"
    assert main(["apply", str(fpath), str(fpath_s), "-o", str(tmp_path / "out.parquet"),
                 "--onboard", str(tmp_path / "F1.tcfit"), "--save-calibration", str(field)]) == 0
    fc = load_calibration(field)
    assert fc.provenance["source"] == "onboard" and fc.mag.method == "onboard12"
    assert fc.provenance["base_run_id"] == start["base_run_id"][:16]
    dh = np.asarray(fc.mag.offset_poly)[:, 0] - np.asarray(factory.mag.offsets(20.0))[0]
    assert abs(dh[0] - 3.0) < 0.3 and np.all(np.abs(dh[1:]) < 0.3), dh
    # the same record as JSON reads the same
    jrec = onboard.decode_record(rec)
    (tmp_path / "F1.json.rec").write_text(json.dumps(jrec))
    assert onboard.read_onboard_record(tmp_path / "F1.json.rec")["offset_ut"] == jrec["offset_ut"]
    # fleet store holds both; the drift report compares them
    store = tmp_path / "fleet"
    assert main(["fleet", "add", str(store), str(fpath), str(field)]) == 0
    out = tmp_path / "drift.json"
    assert main(["drift", str(store), "--unit", "F1", "-o", str(out),
                 "--base", str(tmp_path / "factory")]) == 0
    doc = json.loads(out.read_text())
    assert [r["source"] for r in doc["runs"]] == ["factory", "onboard"]
    par = {p["name"]: p for p in doc["parameters"]}
    assert abs(par["mag_offset_c0_x"]["change"] - 3.0) < 0.6
    # bad input: one line, nothing written
    bad = tmp_path / "bad.tcfit"
    bad.write_bytes(rec[:-1] + bytes([rec[-1] ^ 0xFF]))
    capsys.readouterr()
    assert main(["apply", str(fpath), str(fpath_s), "-o", str(tmp_path / "bad.parquet"),
                 "--onboard", str(bad)]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "CRC-32" in err[0] and not (tmp_path / "bad.parquet").exists()


def test_glitch_sample_skipped_by_both_sides(tmp_path):
    """A reading 2^16 fields away would overflow the single-precision sums: the unit and
    the twin skip it (and nothing else); the fit is the one without it."""
    if onboard.host_compiler() is None:
        pytest.skip("no host C compiler (cc/gcc)")
    v = dict(VECS[NAMES.index("sim_swing_9")])
    mag = np.asarray(v["input"]["mag_ut"], float)
    bad = np.insert(mag, 7, [3e7, -1e7, 2e7], axis=0)
    v = {**v, "name": "glitch_9", "input": {**v["input"], "mag_ut": bad.tolist()}}
    clean = solve(accumulate(mag), "9")
    got = solve(accumulate(bad), "9")
    assert got["n"] == clean["n"] == len(mag)
    np.testing.assert_allclose(got["matrix"], clean["matrix"], rtol=0, atol=1e-12)
    for real in ("double", "float"):
        c = onboard.parse_selftest(onboard.run_selftest(onboard.build_host([v], tmp_path, real)))
        c = c["vectors"]["glitch_9"]
        assert c["n"] == len(mag) and STATUS[c["status"]] == clean["status"]
        np.testing.assert_allclose([c[f"m{i}"] for i in range(9)], np.ravel(clean["matrix"]),
                                   rtol=0, atol=1e-8 if real == "double" else 1e-5)
