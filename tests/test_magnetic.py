"""Magnetic calibration and heading tests (simulated units and real recordings)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from thermocal.acquisition.sim.simulator import simulate_unit, oracle_apply, true_state
from thermocal.models import FitError
from thermocal.models.heading import (MOUNTINGS, tilt_compensated_heading, true_heading_from_rotation,
                            wrap180, mounting_axes)
from thermocal.models.magnetic import METHODS, MagCalibration, fit_magnetic

REPO = Path(__file__).resolve().parents[1]
REAL = REPO.parent / "shared/data/real"
if str(REPO) not in sys.path:          # bench/ holds the simulator-side helpers shared with tests
    sys.path.insert(0, str(REPO))
METHODS_3D = [m for m in METHODS if m != "planar2d"]


@pytest.fixture(scope="module")
def unit():
    df, truth = simulate_unit({"duration_s": 1500, "thermal": {"dryer_s": 300,
                                                              "freezer_tau_s": 300}}, seed=11)
    st = true_state(truth)
    orc = oracle_apply(truth, df)
    return {
        "mag": df[["mag_x", "mag_y", "mag_z"]].to_numpy(),
        "temp": df["temp_c"].to_numpy(),
        "acc": orc[["accel_x", "accel_y", "accel_z"]].to_numpy(),
        "static": ~st["moving"],
        "R": st["rot"].as_matrix(),
        "oracle_mag": orc[["mag_x", "mag_y", "mag_z"]].to_numpy(),
        "truth": truth,
    }


def _heading_rms(u, mag_body, max_tilt=40.0):
    R = u["R"]
    tilt = np.rad2deg(np.arccos(np.clip(R[:, 2, 2], -1, 1)))
    sel = u["static"] & (tilt < max_tilt)
    ref = true_heading_from_rotation(R[sel])
    err = wrap180(tilt_compensated_heading(u["acc"][sel], mag_body[sel]) - ref)
    return float(np.sqrt(np.mean(err ** 2)))


def test_auto_accel_aided_reaches_oracle_and_roundtrips(unit):
    cal = fit_magnetic(unit["mag"], unit["temp"], unit["acc"], unit["static"])
    assert cal.method == "accel_dot"
    assert cal.qc["pass"], cal.qc["reasons"]
    oracle = _heading_rms(unit, unit["oracle_mag"])
    mine = _heading_rms(unit, cal.correct(unit["mag"], unit["temp"]))
    assert mine <= 1.1 * oracle + 0.02
    assert abs(cal.dip_deg - 60.0) < 0.2
    d = json.loads(json.dumps(cal.to_dict()))
    cal2 = MagCalibration.from_dict(d)
    assert cal2.to_dict() == cal.to_dict()
    np.testing.assert_allclose(cal2.correct(unit["mag"][:50], unit["temp"][:50]),
                               cal.correct(unit["mag"][:50], unit["temp"][:50]))
    # offsets(T) recovered
    h = np.asarray(unit["truth"]["errors"]["mag"]["hard_poly_ut"])
    np.testing.assert_allclose(np.asarray(cal.offset_poly)[:, 1], h[:, 1], atol=0.01)


@pytest.mark.parametrize("method", METHODS_3D)
def test_every_method_fits(unit, method):
    cal = fit_magnetic(unit["mag"], unit["temp"], unit["acc"], unit["static"], method=method)
    assert cal.stats["converged"]
    b = cal.correct(unit["mag"], unit["temp"])
    spread = np.std(np.linalg.norm(b, axis=1))
    assert spread < 0.05 * cal.field_ut
    assert _heading_rms(unit, b) < 8.0


def test_planar_data_refused():
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 2 * np.pi, 500)
    mag = np.column_stack([30 * np.cos(a) + 5, 30 * np.sin(a) - 3, np.full(500, 10.0)])
    with pytest.raises(FitError, match="planar2d"):
        fit_magnetic(mag, method="iterative9")
    # the 2-D model: level unit turned a full circle, heading right while level
    W2 = np.array([[1.1, 0.05], [0.05, 0.9]])
    psi = np.deg2rad(np.arange(0, 360, 2.0))
    hz = 25.0 * np.column_stack([-np.sin(psi), np.cos(psi)])           # level, heading psi
    raw = np.column_stack([hz @ W2.T + [7.0, -4.0], np.full(len(psi), -43.0 + 9.0)])
    raw += rng.normal(0, 0.05, raw.shape)
    cal = fit_magnetic(raw, method="planar2d")
    assert cal.qc["pass"], cal.qc["reasons"]
    up = np.tile([0, 0, 9.8], (len(psi), 1))
    err = wrap180(tilt_compensated_heading(up, cal.correct(raw)) - np.rad2deg(psi))
    assert np.sqrt(np.mean(err ** 2)) < 0.3


def test_heading_basic_and_mountings():
    # level, facing east: forward (+y) points east -> 90 deg
    dip = np.deg2rad(60)
    b_world = np.array([0, np.cos(dip), -np.sin(dip)])
    yaw = np.deg2rad(-90.0)    # rotate body so +y points east
    Rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    b_body = Rz.T @ b_world
    up_body = Rz.T @ np.array([0, 0, 9.8])
    h = tilt_compensated_heading(up_body[None], b_body[None])
    assert abs(h[0] - 90.0) < 1e-9
    assert len(MOUNTINGS) == 24
    r, f, u = mounting_axes(("-z", "+y"))
    np.testing.assert_allclose(r, [1, 0, 0])


# ----------------------------------------------------------------------------- methods
def test_temperature_terms_recovered(unit):
    cal = fit_magnetic(unit["mag"], unit["temp"], unit["acc"], unit["static"],
                       method="accel_dot")
    e = unit["truth"]["errors"]["mag"]
    assert cal.stats["sens_fitted"] and cal.stats["offset_order"] == 1
    assert abs(cal.sens_tc_per_c - e["sens_tc_per_c"]) < 5e-5
    assert cal.axis_map == "+X+Y+Z"
    # temperature switched off when the span is too small
    cal2 = fit_magnetic(unit["mag"], np.full(len(unit["mag"]), 20.0), unit["acc"],
                        unit["static"], method="accel_dot")
    assert cal2.stats["offset_order"] == 0
    assert any("span" in w for w in cal2.qc["warnings"])


def test_constraint_forms_agree(unit):
    cals = {m: fit_magnetic(unit["mag"], unit["temp"], unit["acc"], unit["static"], method=m)
            for m in ("accel_dot", "accel_cross", "accel_det")}
    ref = np.asarray(cals["accel_dot"].matrix)
    for c in cals.values():
        assert np.max(np.abs(np.asarray(c.matrix) - ref)) < 2e-3
        assert abs(c.dip_deg - cals["accel_dot"].dip_deg) < 0.01


@pytest.mark.parametrize("perm_seed", [1, 2])
def test_axis_mapping_detected(unit, perm_seed):
    from thermocal.models.magnetic import axis_map_name, signed_permutations
    perms = signed_permutations()
    P = perms[np.random.default_rng(perm_seed).integers(len(perms))]
    mag = unit["mag"] @ P.T
    kw = {} if np.linalg.det(P) > 0 else {"dip_sign": +1}   # mirrored part: say the hemisphere
    cal = fit_magnetic(mag, unit["temp"], unit["acc"], unit["static"], **kw)
    assert cal.axis_map == axis_map_name(P.T)
    assert _heading_rms(unit, cal.correct(mag, unit["temp"])) < 1.1 * _heading_rms(
        unit, unit["oracle_mag"]) + 0.02


def test_spikes_rejected():
    df, truth = simulate_unit({"duration_s": 900, "spikes": {"rate": 0.01, "size": 10.0},
                               "thermal": {"profile": "constant"}}, seed=5)
    st = true_state(truth)
    orc = oracle_apply(truth, df)
    mag = df[["mag_x", "mag_y", "mag_z"]].to_numpy()
    acc = orc[["accel_x", "accel_y", "accel_z"]].to_numpy()
    cal = fit_magnetic(mag, None, acc, ~st["moving"], method="accel_dot")
    assert cal.stats["n_spike_samples"] > 0
    cal9 = fit_magnetic(mag, method="iterative9")
    assert cal9.stats["n_rejected"] > 0
    assert cal.qc["pass"], cal.qc["reasons"]


def test_hyperboloid_refused_and_dls_is_ellipsoid():
    from thermocal.models.magnetic import fit_ellipsoid_dls, fit_quadric_classic
    rng = np.random.default_rng(3)
    t = rng.uniform(0, 2 * np.pi, 400)
    z = rng.uniform(-1, 1, 400)
    r = np.sqrt(1 + z ** 2 / 4)                  # one-sheet hyperboloid x²+y²−z²/4 = 1
    pts = np.column_stack([r * np.cos(t), r * np.sin(t), z]) * 30 + [10, -5, 3]
    with pytest.raises(FitError, match="hyperboloid"):
        fit_quadric_classic(pts)
    with pytest.raises(FitError, match="hyperboloid"):
        fit_magnetic(pts, method="classic")
    c, T = fit_ellipsoid_dls(pts)
    assert np.all(np.linalg.eigvalsh(T) > 0)


def test_cone_and_few_points_refused():
    a = np.linspace(0, 2 * np.pi, 300)
    tilt = np.deg2rad(30)        # rotations about the vertical only: a small circle
    mag = np.column_stack([20 * np.cos(a), 20 * np.sin(a), np.full(300, 40.0)]) + [3, 4, 5]
    with pytest.raises(FitError, match="plane"):
        fit_magnetic(mag * np.cos(tilt))
    with pytest.raises(FitError, match="need"):
        fit_magnetic(np.random.default_rng(0).normal(size=(5, 3)))
    with pytest.raises(FitError, match="accel_body"):
        fit_magnetic(np.random.default_rng(0).normal(size=(50, 3)), method="accel_dot")
    with pytest.raises(ValueError, match="unknown"):
        fit_magnetic(np.random.default_rng(0).normal(size=(50, 3)), method="nope")


def test_qc_reasons_for_bad_units():
    rng = np.random.default_rng(1)
    u = rng.normal(size=(2000, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    cal = fit_magnetic(u * 400.0 + 5.0, method="iterative9")    # 400 "µT": counts, not µT
    assert not cal.qc["pass"]
    assert any("field" in r for r in cal.qc["reasons"])
    assert cal.qc["checks"]["coverage"]["pass"]


def test_every_mag_check_is_one_qc_result():
    """Check entries had their own shape ({"ok": …}); now each is a models.qc_result with
    the reason it failed, for the full fit and the linearised (on-board) one."""
    from thermocal.models.linearised import fit_linearised

    rng = np.random.default_rng(1)
    u = rng.normal(size=(2000, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    for cal in (fit_magnetic(u * 400.0 + 5.0, method="iterative9"),
                fit_linearised(u * 400.0 + 5.0, model="classic")):
        checks = cal.qc["checks"]
        assert checks and all(set(c) >= {"pass", "reasons"} and "ok" not in c
                              for c in checks.values()), checks
        failed = [r for c in checks.values() if not c["pass"] for r in c["reasons"]]
        assert failed and set(failed) <= set(cal.qc["reasons"])
        assert all(c["pass"] == (not c["reasons"]) for c in checks.values())


# ----------------------------------------------------------------------------- heading
def test_heading_all_mountings_against_truth():
    from scipy.spatial.transform import Rotation
    from thermocal.models.heading import mounting_matrix
    rng = np.random.default_rng(4)
    dip = np.deg2rad(65)
    b_world = 50 * np.array([0, np.cos(dip), -np.sin(dip)])
    for mt in MOUNTINGS:
        M = mounting_matrix(mt)
        yaw = rng.uniform(0, 360, 50)
        rdev = Rotation.from_euler("ZYX", np.column_stack(
            [-yaw, rng.uniform(-40, 40, 50), rng.uniform(-40, 40, 50)]), degrees=True)
        Rb = rdev.as_matrix() @ M.T
        acc = Rb[:, 2, :] * 9.8
        mag = np.einsum("nji,j->ni", Rb, b_world)
        h = tilt_compensated_heading(acc, mag, mt)
        # device forward axis in world
        fwd = rdev.as_matrix()[:, :, 1]
        want = np.rad2deg(np.arctan2(fwd[:, 0], fwd[:, 1])) % 360
        assert np.max(np.abs(wrap180(h - want))) < 1e-6, mt


def test_heading_near_vertical_switches_axis():
    from scipy.spatial.transform import Rotation
    dip = np.deg2rad(60)
    b_world = 50 * np.array([0, np.cos(dip), -np.sin(dip)])
    # heading 30°, pitched nose-up 89.9° (rotation about the device right axis)
    r = Rotation.from_euler("z", -30, degrees=True) * Rotation.from_euler("x", 89.9, degrees=True)
    R = r.as_matrix()[None]
    rng = np.random.default_rng(0)
    acc = R[:, 2, :] * 9.8 + rng.normal(0, 0.01, (200, 3))
    mag = np.einsum("nji,j->ni", np.repeat(R, 200, 0), b_world) + rng.normal(0, 0.1, (200, 3))
    h, sw = tilt_compensated_heading(acc, mag, return_switched=True)
    assert sw.all()
    assert np.sqrt(np.mean(wrap180(h - 30.0) ** 2)) < 1.0
    h_raw = tilt_compensated_heading(acc, mag, switch_pitch_deg=90.0)
    assert np.sqrt(np.mean(wrap180(h_raw - 30.0) ** 2)) > 5.0     # forward projection is noise


def test_orientation_independence(unit):
    from bench.bench_magnetic import _device_attitudes, _measure_fn
    from thermocal.models.heading import evaluate_mountings
    cal = fit_magnetic(unit["mag"], unit["temp"], unit["acc"], unit["static"])
    res = evaluate_mountings(lambda m, t: cal.correct(m, t),
                             _measure_fn(unit["truth"], np.random.default_rng(1)),
                             _device_attitudes()[::3])
    assert len(res["per_mounting"]) == 24
    assert res["worst"]["rms_deg"] < 0.6


def test_compare_methods(unit):
    from thermocal.models.magnetic import compare_methods
    res = compare_methods(unit["mag"], unit["temp"], unit["acc"], unit["static"])
    assert res["reference"] == "accel_dot+T"
    m = res["methods"]
    assert len(res["headings_deg"]) == 72
    assert m["raw"]["rms_deg"] > m["hard_iron"]["rms_deg"] > m["accel_dot+T"]["rms_deg"]
    assert m["iterative9"]["rms_deg"] > 5 * m["accel_dot"]["rms_deg"] or \
        m["iterative9"]["rms_deg"] > 0.5
    json.dumps(res)
    res3 = compare_methods(unit["mag"], unit["temp"], unit["acc"], unit["static"],
                           methods=("accel_dot", "accel_dot+T"), temps_c="range")
    assert len(res3["temps_c"]) == 3 and len(res3["methods"]["accel_dot"]["error_deg"]) == 3
    assert res3["methods"]["accel_dot"]["rms_deg"] > 3 * res3["methods"]["accel_dot+T"]["rms_deg"]
    res2 = compare_methods(unit["mag"][::10], methods=("raw", "hard_iron", "iterative9",
                                                       "accel_dot"))
    assert res2["reference"] == "iterative9" and res2["dip_assumed"]
    assert res2["methods"]["accel_dot"]["error_deg"] is None
    assert "accel_body" in res2["methods"]["accel_dot"]["error"]


# ----------------------------------------------------------------------------- vectors
VEC = Path(__file__).resolve().parent / "vectors" / "magnetic"


@pytest.mark.parametrize("name", sorted(p.stem for p in VEC.glob("*.json")
                                        if p.stem not in ("inputs", "heading")))
def test_vectors(name):
    inp = json.loads((VEC / "inputs.json").read_text())
    v = json.loads((VEC / f"{name}.json").read_text())
    mag = np.asarray(inp["mag_ut"])
    T = np.asarray(inp["temp_c"]) if v["uses_temp_c"] else None
    acc = np.asarray(inp["accel_body_ms2"]) if v["uses_accel_body"] else None
    cal = fit_magnetic(mag, T, acc, None, method=v["method"], **v["options"])
    e = v["expected"]
    rt, at = v["rtol"], v["atol_ut"]
    np.testing.assert_allclose(cal.matrix, e["matrix"], rtol=rt, atol=at)
    np.testing.assert_allclose(cal.offset_poly, e["offset_poly_ut"], rtol=rt, atol=at)
    np.testing.assert_allclose(cal.field_ut, e["field_ut"], rtol=rt)
    np.testing.assert_allclose(cal.sens_tc_per_c, e["sens_tc_per_c"], atol=1e-8)
    np.testing.assert_allclose(cal.correct(mag[:10], None if T is None else T[:10]),
                               e["corrected_first10_ut"], rtol=rt, atol=at)
    assert cal.axis_map == e["axis_map"]
    if e["dip_deg"] is not None:
        assert abs(cal.dip_deg - e["dip_deg"]) < 1e-5


def test_heading_vectors():
    v = json.loads((VEC / "heading.json").read_text())
    for case in v["cases"]:
        h = tilt_compensated_heading(np.asarray(v["accel_body_ms2"]),
                                     np.asarray(v["mag_body_ut"]), tuple(case["mounting"]),
                                     switch_pitch_deg=v["switch_pitch_deg"])
        np.testing.assert_allclose(h, case["heading_deg"], atol=v["atol_deg"])


# ----------------------------------------------------------------------------- real data
SAP6 = REAL / "cave_survey_mag_grav" / "SAP6"
SAP6_RUNS = sorted(p.stem for p in SAP6.glob("*.json")) if SAP6.exists() else []
G1, G2 = slice(8, 16), slice(16, 24)      # shots rolled about one fixed pointing direction


from bench.bench_magnetic import (_axes_fix, _grav_to_accel, _spreads,  # noqa: E402
                                  _stored_apply)


@pytest.mark.skipif(not SAP6_RUNS, reason="SAP6 real data not present")
@pytest.mark.parametrize("run", SAP6_RUNS)
def test_sap6_accel_aided_beats_9param_and_stored(run):
    from thermocal.models.heading import fit_pointing_axis, inclination_of_axis
    d = json.loads((SAP6 / f"{run}.json").read_text())
    cfg = json.loads((SAP6 / f"{run.split('_')[0]}.cfg").read_text())["calib"]
    mag, grav = np.asarray(d["mag"], float), np.asarray(d["grav"], float)
    acc = _grav_to_accel(grav)
    cal = fit_magnetic(mag, None, acc, None, method="auto")
    assert cal.method == "accel_dot" and cal.stats["converged"]
    assert cal.axis_map == "-Y-X-Z"            # = cfg mag "+X+Y-Z" vs grav "-Y-X+Z", grav down
    mb = cal.correct(mag)
    f12, d12 = _spreads(mb, acc)
    # 9 parameters in the device frame (the instrument's own axis strings applied to both)
    mag_dev = _axes_fix(cfg["mag"]["axes"], mag)
    acc_dev = _grav_to_accel(_axes_fix(cfg["grav"]["axes"], grav))
    cal9 = fit_magnetic(mag_dev, None, acc_dev, None, method="iterative9")
    f9, d9 = _spreads(cal9.correct(mag_dev), acc_dev)
    fst, dst = _spreads(_stored_apply(cfg["mag"], mag), -_stored_apply(cfg["grav"], grav))
    assert d12 < d9 and d12 < dst, (d12, d9, dst)
    assert f12 < fst, (f12, fst)
    # the 9-parameter fit minimises the magnitude spread alone: 12 cannot be below it
    assert f12 <= 1.10 * f9, (f12, f9)
    assert abs(cal.dip_deg - 68.0) < 0.5
    # rolled groups: pointing axis from both groups, inclination constant within each
    p = fit_pointing_axis([(acc[G1], mb[G1]), (acc[G2], mb[G2])], hint=[-1, 0, 0])
    assert p["offset_deg"] < 4.0               # laser vs nominal -x axis
    for g in (G1, G2):
        assert inclination_of_axis(acc[g], p["axis"]).std() < 0.75


@pytest.mark.skipif(not (REAL / "mag_counts/mag_out.txt").exists(), reason="no mag_counts")
@pytest.mark.parametrize("method", METHODS_3D)
def test_mag_counts_every_method_converges_or_refuses(method):
    m = np.loadtxt(REAL / "mag_counts/mag_out.txt")
    try:
        cal = fit_magnetic(m, method=method)
    except FitError as exc:
        assert method.startswith("accel") and "accel_body" in str(exc)
        return
    assert cal.stats["converged"], cal.stats["stop_reason"]
    F_raw = np.linalg.norm(m, axis=1)
    F = np.linalg.norm(cal.correct(m), axis=1)
    # raw |m| spread 37 %; hard iron leaves the (strong) soft iron: 4.3 %; matrices ~2.1 %
    factor = 0.15 if method == "hard_iron" else 0.07
    assert F.std() / F.mean() < factor * F_raw.std() / F_raw.mean()
    assert not cal.qc["pass"] and any("field" in r for r in cal.qc["reasons"])   # counts, not µT


def test_auto_falls_back_without_static_holds(unit):
    mask = np.zeros(len(unit["mag"]), bool)
    cal = fit_magnetic(unit["mag"], unit["temp"], unit["acc"], mask)
    assert cal.method == "iterative9"
    assert "fell back" in cal.qc["warnings"][0]
    with pytest.raises(FitError, match="static"):
        fit_magnetic(unit["mag"], unit["temp"], unit["acc"], mask, method="accel_dot")


@pytest.mark.parametrize("matrix,constraint,unit_c", [
    ("scalar", None, True), ("sym", None, True), ("full", "dot", True), ("full", "cross", True),
    ("full", "det", True), ("full", "dot", False), ("full", "cross", False)])
def test_analytic_jacobian_matches_finite_differences(matrix, constraint, unit_c):
    from thermocal.models.magnetic import _Data, _Spec, _pack, _residuals
    rng = np.random.default_rng(0)
    n = 40
    d = _Data(m=rng.normal(0, 40, (n, 3)) + 10, dT=rng.uniform(-30, 30, n),
              a=rng.normal(size=(n, 3)), w=rng.uniform(0.5, 2, n), n_in=n, kind="samples",
              noise_ut=None)
    d.a /= np.linalg.norm(d.a, axis=1)[:, None]
    spec = _Spec(matrix=matrix, offset_order=2, sens=True, constraint=constraint,
                 weight_c=1.7, unit_constraint=unit_c)
    A = np.eye(3) / 45 + rng.normal(0, 1e-3, (3, 3))
    H = rng.normal(0, 5, (3, 3))
    p = _pack(spec, A, H, 3e-4, 0.3)
    _, J = _residuals(spec, p, d, True)
    Jn = np.zeros_like(J)
    for k in range(len(p)):
        h = 1e-6 * max(1.0, abs(p[k]))
        e = np.zeros_like(p)
        e[k] = h
        Jn[:, k] = (_residuals(spec, p + e, d, False)[0] - _residuals(spec, p - e, d, False)[0]) / (2 * h)
    np.testing.assert_allclose(J, Jn, rtol=1e-5, atol=1e-7)


def test_non_convergence_is_reported(unit):
    cal = fit_magnetic(unit["mag"], unit["temp"], unit["acc"], unit["static"], max_iter=1,
                       offset_order=1)
    assert not cal.stats["converged"]
    assert not cal.qc["pass"] and any("converge" in r for r in cal.qc["reasons"])


def test_undetermined_parameter_refused(unit):
    # offsets(T) forced on a recording at one temperature: h1 is not determined
    T = np.full(len(unit["mag"]), 40.0)
    with pytest.raises(FitError, match="cannot determine parameter h"):
        fit_magnetic(unit["mag"], T, unit["acc"], unit["static"], method="accel_dot",
                     temp_model="offset", offset_order=1)
    cal = fit_magnetic(unit["mag"], unit["temp"], unit["acc"], unit["static"])
    assert 0 < cal.stats["param_std"]["h0_x"] < 0.05          # µT
