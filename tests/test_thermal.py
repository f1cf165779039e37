"""Temperature models: bias(T) fits, selection, lag, quantisation, accel, errors."""
import json

import numpy as np
import pytest

from thermocal.acquisition.sim.simulator import simulate_unit
from thermocal.models import FitError
from thermocal.models.accel import AccelCalibration, fit_accel
from thermocal.models.segmentation import detect_static
from thermocal.models.thermal import (PolyModel, ThermalFit, dequantise, fit_bias_vs_temperature,
                            lag_filter)

G_COLS = ["gyro_x", "gyro_y", "gyro_z"]
A_COLS = ["accel_x", "accel_y", "accel_z"]


@pytest.fixture(scope="module")
def sweep():
    cfg = {"thermal": {"sensor_lag_s": 30.0, "quantum_c": 1.0},
           "spikes": {"rate": 0.002, "size": 10.0}}
    df, truth = simulate_unit(cfg, seed=1)
    t = df["time_s"].to_numpy()
    g, a = df[G_COLS].to_numpy(), df[A_COLS].to_numpy()
    seg = detect_static(t, g, a)
    return df, truth, t, g, a, seg


def test_gyro_fit_recovers_truth(sweep):
    df, truth, t, g, a, seg = sweep
    fit = fit_bias_vs_temperature(df["temp_c"].to_numpy(), g, mask=seg.mask, time_s=t,
                                  t_ref_c=25.0, unit="rad/s")
    assert {1, 2} <= set(fit.fits)
    assert fit.selection["method"] == "cv" and str(fit.model.order) in fit.selection["scores"]
    assert fit.temperature["quantum_c"] == 1.0
    assert fit.temperature["lag_tau_s"] == pytest.approx(-30.0, abs=8.0)
    true = np.asarray(truth["errors"]["gyro"]["bias_poly_rads"])
    Tg = np.linspace(fit.model.t_min_c, fit.model.t_max_c, 50)
    err = fit.model.evaluate(Tg) - np.stack([np.polyval(true[k][::-1], Tg - 25.0)
                                             for k in range(3)], axis=1)
    assert np.sqrt(np.mean(err ** 2)) < 1.5e-4          # rad/s, about 0.009 deg/s
    st = fit.model.stats
    assert len(st["residual_rms"]) == 3 and len(st["coeff_se"][0]) == fit.model.order + 1
    d = fit.to_dict()
    json.dumps(d, allow_nan=False)
    assert ThermalFit.from_dict(d).to_dict() == d


def test_polymodel_clamps_and_roundtrips():
    m = PolyModel(t_ref_c=25.0, order=1, coeffs=[[1.0, 0.1]], unit="uT", t_min_c=0.0,
                  t_max_c=50.0, axes=["x"])
    assert m.evaluate([-20.0, 25.0, 80.0]).ravel() == pytest.approx([-1.5, 1.0, 3.5])
    assert m.evaluate([80.0], clamp=False).ravel() == pytest.approx([6.5])
    assert list(m.outside([-1.0, 10.0, 51.0])) == [True, False, True]
    assert PolyModel.from_dict(m.to_dict()).to_dict() == m.to_dict()


def test_even_weighting_against_bunching():
    rng = np.random.default_rng(0)
    # 90 % of the samples bunched at the cold end; truth is parabolic
    T = np.concatenate([rng.uniform(-10, -5, 90000), rng.uniform(-5, 50, 10000)])
    y = (0.01 + 1e-3 * (T - 25) + 2e-5 * (T - 25) ** 2)[:, None]
    y = y + rng.normal(0, 1e-3, y.shape)
    fit = fit_bias_vs_temperature(T, y, orders=(1, 2))
    assert fit.model.order == 2
    assert fit.model.coeffs[0][2] == pytest.approx(2e-5, rel=0.05)


def test_spikes_are_rejected():
    rng = np.random.default_rng(1)
    T = rng.uniform(0, 40, 20000)
    y = np.column_stack([1e-3 * (T - 25), -2e-3 * (T - 25)]) + rng.normal(0, 1e-3, (20000, 2))
    hit = rng.random(20000) < 0.01
    y[hit] += rng.normal(0, 0.5, (hit.sum(), 2))
    fit = fit_bias_vs_temperature(T, y, orders=(1, 2))
    assert fit.fits[1].coeffs[0][1] == pytest.approx(1e-3, rel=0.02)
    assert fit.fits[1].coeffs[1][1] == pytest.approx(-2e-3, rel=0.02)


def test_dequantise_removes_staircase():
    t = np.arange(0, 1000, 0.1)
    true = 20 + 0.02 * t
    q = np.round(true)
    smooth = dequantise(t, q, 1.0)
    inner = (t > 50) & (t < 950)
    assert np.max(np.abs(smooth - true)[inner]) < 0.1
    assert np.max(np.abs(q - true)) > 0.45


def test_lag_filter_inverts_first_order_lag():
    t = np.arange(0, 2000, 0.1)
    die = 20 + 30 * np.sin(t / 300.0)
    a = np.exp(-0.1 / 40.0)
    from scipy.signal import lfilter
    reading, _ = lfilter([1 - a], [1, -a], die, zi=[a * die[0]])
    back = lag_filter(t, reading, -40.0)
    sel = (t > 300) & (t < 1900)
    assert np.max(np.abs(back - die)[sel]) < 0.05
    fwd = lag_filter(t, die, 40.0)
    assert np.max(np.abs(fwd - reading)) < 1e-9


def test_errors_are_clear():
    T = np.linspace(20, 22, 5000)
    y = np.random.default_rng(0).normal(size=(5000, 3))
    with pytest.raises(FitError, match="need at least 5 °C"):
        fit_bias_vs_temperature(T, y)
    with pytest.raises(FitError, match="constant"):
        fit_bias_vs_temperature(np.full(5000, 25.0), y)
    with pytest.raises(FitError, match="missing"):
        fit_bias_vs_temperature(None, y)
    with pytest.raises(FitError, match="missing"):
        fit_bias_vs_temperature(np.full(5000, np.nan), y)
    T2 = np.linspace(0, 40, 5000)
    with pytest.raises(FitError, match="static samples"):
        fit_bias_vs_temperature(T2, y, mask=np.arange(5000) < 50)
    y2 = y.copy()
    y2[:, 1] = 0.25
    with pytest.raises(FitError, match="axis y is stuck"):
        fit_bias_vs_temperature(T2, y2)


def test_accel_fit_symmetric_body_frame(sweep):
    df, truth, t, g, a, seg = sweep
    T = df["temp_c"].to_numpy()
    gfit = fit_bias_vs_temperature(T, g, mask=seg.mask, time_s=t)
    Te = gfit.effective_temperature(t, T)
    cal = fit_accel(a, Te, seg.mask, t_ref_c=25.0)
    assert cal.method == "symmetric"
    C = np.asarray(cal.matrix)
    assert np.allclose(C, C.T)
    # correction matrix inverts the true (symmetric) error matrix
    assert np.max(np.abs(C @ np.asarray(truth["errors"]["accel"]["matrix"]) - np.eye(3))) < 1e-3
    tb = np.asarray(truth["errors"]["accel"]["bias_poly_ms2"])
    assert np.max(np.abs(np.asarray(cal.bias_coeffs)[:, 0] - tb[:, 0])) < 5e-3
    d = cal.to_dict()
    json.dumps(d, allow_nan=False)
    assert AccelCalibration.from_dict(d).to_dict() == d
    f = cal.correct(a[seg.mask][:1000], Te[seg.mask][:1000])
    assert np.median(np.abs(np.linalg.norm(f, axis=1) - 9.80665)) < 0.03


# ----------------------------------------------------------------------------- limits, hysteresis
def test_limits_pass_fail_with_reasons(sweep):
    df, truth, t, g, a, seg = sweep
    T = df["temp_c"].to_numpy()
    ok = fit_bias_vs_temperature(T, g, mask=seg.mask, time_s=t,
                                 limits={"residual_rms": 1e-3, "tempco": 1e-2})
    assert ok.qc["pass"] and ok.qc["reasons"] == []
    bad = fit_bias_vs_temperature(T, g, mask=seg.mask, time_s=t, lag=None,
                                  limits={"residual_max": 1e-7, "tempco": 1e-7})
    assert not bad.qc["pass"]
    assert any("residual max" in r and "exceeds limit" in r for r in bad.qc["reasons"])
    assert any(r.startswith("axis ") and "tempco" in r for r in bad.qc["reasons"])


def test_hysteresis_branches_and_lag(sweep):
    df, truth, t, g, a, seg = sweep
    T = df["temp_c"].to_numpy()
    raw = fit_bias_vs_temperature(T, g, mask=seg.mask, time_s=t, lag=None)
    comp = fit_bias_vs_temperature(T, g, mask=seg.mask, time_s=t)
    assert raw.hysteresis["available"] and comp.hysteresis["available"]
    # lagging reading shows as a heating/cooling difference; compensation removes most
    assert max(comp.hysteresis["diff_max"]) < 0.5 * max(raw.hysteresis["diff_max"])
    lag = comp.hysteresis["lag"]
    assert lag["used"] and lag["score_best"] < lag["score_at_0"]
    # apply path: the same preparation from raw readings
    Te = comp.effective_temperature(t, T)
    assert np.allclose(comp.evaluate(T, time_s=t), comp.model.evaluate(Te))


def test_quantised_readings_no_staircase(sweep):
    df, truth, t, g, a, seg = sweep
    T = df["temp_c"].to_numpy()
    fit = fit_bias_vs_temperature(T, g, mask=seg.mask, time_s=t)
    corr = fit.evaluate(T, time_s=t)
    # compensation changes smoothly in time: no jumps of a whole-degree step
    step = np.abs(np.diff(corr[:, 0]))
    slope = max(abs(fit.model.stats["tempco_max"][0]), 1e-12)
    assert np.max(step) < 0.05 * slope     # far below one 1 °C step


# ----------------------------------------------------------------------------- production
def _synthetic_fits(n=8, seed=0):
    rng = np.random.default_rng(seed)
    fits, truths = [], []
    for _ in range(n):
        c = np.column_stack([rng.normal(0, 1e-3, 3), rng.uniform(1e-4, 3e-4, 3),
                             rng.uniform(2e-6, 6e-6, 3), np.zeros(3)])
        T = rng.uniform(-10, 60, 30000)
        y = np.stack([np.polyval(c[k][::-1], T - 25) for k in range(3)], 1)
        y = y + rng.normal(0, 2e-4, y.shape)
        fits.append(fit_bias_vs_temperature(T, y, orders=(1, 2, 3)))
        truths.append(c.tolist())
    return fits, truths


def test_fleet_prior_and_few_point_fit():
    from thermocal.models.thermal import FleetPrior, fit_with_prior, fleet_prior
    fits, truths = _synthetic_fits()
    prior = fleet_prior(fits[1:], order=2)
    assert FleetPrior.from_dict(prior.to_dict()).to_dict() == prior.to_dict()
    assert np.all(np.asarray(prior.mean)[:, 1] > 0)          # curvature shared by the fleet
    c = np.asarray(truths[0])
    pts = np.array([0.0, 50.0])
    vals = np.stack([np.polyval(c[k][::-1], pts - 25) for k in range(3)], 1)
    m = fit_with_prior(pts, vals, prior)
    assert np.allclose(m.evaluate(pts, clamp=False), vals, atol=1e-6)   # passes the soaks
    grid = np.linspace(-5, 55, 30)
    true = np.stack([np.polyval(c[k][::-1], grid - 25) for k in range(3)], 1)
    line = vals[0] + (vals[1] - vals[0]) * ((grid - 0) / 50.0)[:, None]
    assert np.sqrt(np.mean((m.evaluate(grid) - true) ** 2)) < \
        np.sqrt(np.mean((line - true) ** 2))
    with pytest.raises(FitError, match="at least 3"):
        fleet_prior(fits[:2])


def test_few_point_study_orders_methods():
    from thermocal.models.thermal import few_point_study
    fits, truths = _synthetic_fits(6)
    res = few_point_study(fits, truths=truths)
    s = res["summary"]
    assert s["full"]["rms"] < s["3pt+prior"]["rms"] <= s["2pt+prior"]["rms"] < s["none"]["rms"]
    assert s["2pt+prior"]["rms"] < s["2pt"]["rms"]
    assert {r["method"] for r in res["rows"]} == set(s)


def test_study_cli_writes_table_and_figure(tmp_path):
    import argparse
    from thermocal.pipeline.cli import COMMAND_MODULES
    from thermocal.pipeline.parsers import study_parser as add_parser
    assert "thermocal.pipeline.parsers" in COMMAND_MODULES
    ap = argparse.ArgumentParser()
    add_parser(ap.add_subparsers())

    def main(argv):
        args = ap.parse_args(argv)
        try:
            return args.func(args)
        except ValueError:
            return 2
    rc = main(["study", "--units", "4", "--duration-s", "1500", "--rate-hz", "10",
               "--out", str(tmp_path)])
    assert rc == 0
    import pandas as pd
    tab = pd.read_csv(tmp_path / "study.csv")
    assert list(tab["method"])[:3] == ["full", "3pt+prior", "2pt+prior"]
    assert (tmp_path / "study.png").stat().st_size > 1000
    assert main(["study", "--units", "2", "--out", str(tmp_path)]) == 2


# ----------------------------------------------------------------------------- real data
def test_accel_six_position_real_session():
    import json as _json
    from pathlib import Path
    import pandas as pd
    real = Path(__file__).resolve().parents[1].parent / "shared/data/real/imu_six_position"
    if not (real / "session.csv").exists():
        pytest.skip("real data not available")
    d = pd.read_csv(real / "session.csv")
    ann = _json.loads((real / "segments.json").read_text())
    t = d["n_samples"].to_numpy() / 204.8
    g = np.deg2rad(d[["gyr_x", "gyr_y", "gyr_z"]].to_numpy())
    acc = d[["acc_x", "acc_y", "acc_z"]].to_numpy()
    seg = detect_static(t, g, acc)
    poses = np.zeros(len(t), bool)
    for name, r in ann.items():
        if not name.endswith("_rot"):
            poses[r["start"]:r["end"]] = True
    cal = fit_accel(acc, None, seg.mask & poses)
    assert cal.method == "six_position"
    C = np.asarray(cal.matrix)
    assert np.allclose(C, C.T)
    g0 = 9.80665
    for name, r in ann.items():
        f = cal.correct(acc[r["start"]:r["end"]])
        raw = np.linalg.norm(acc[r["start"]:r["end"]], axis=1)
        err = np.median(np.abs(np.linalg.norm(f, axis=1) - g0))
        if name.endswith("_rot"):
            # held-out orientations during the rotations: magnitude closer to g than raw
            assert err < np.median(np.abs(raw - g0)), name
        else:
            assert err < 0.02, name
            up = np.median(f, axis=0)
            k = "xyz".index(name[0])
            assert abs(up[k]) > 0.99 * g0 and np.sign(up[k]) == (1 if name[2] == "p" else -1)


def test_accel_limits_and_single_orientation():
    df, _ = simulate_unit({"duration_s": 1500.0, "rate_hz": 20.0, "motion": {"mode": "still"}},
                          seed=2)
    a, T = df[A_COLS].to_numpy(), df["temp_c"].to_numpy()
    cal = fit_accel(a, T, None, limits={"gravity_residual_rms": 1e-9,
                                        "bias_tempco_mg_per_c": 1e-6})
    assert cal.method == "drift" and not cal.qc["pass"]
    assert any("exceeds limit" in r for r in cal.qc["reasons"])
    f = cal.correct(a, T)
    assert np.median(np.abs(np.linalg.norm(f, axis=1) - 9.80665)) < 0.03
    with pytest.raises(FitError, match="stuck"):
        a2 = a.copy()
        a2[:, 0] = 1.0
        fit_accel(a2, T)
    with pytest.raises(FitError, match="in g"):
        fit_accel(a / 9.80665, T)


def test_study_on_recorded_units(tmp_path):
    from thermocal.acquisition.samples import write_samples
    from thermocal.acquisition.sim.simulator import simulate_fleet
    from thermocal.pipeline.parsers import study_parser as add_parser
    import argparse
    for df, _ in simulate_fleet(4, {"duration_s": 1500.0, "rate_hz": 10.0,
                                    "motion": {"mode": "still"}}, seed=7):
        write_samples(df, tmp_path / "in" / f"{df['unit_id'].iloc[0]}.parquet")
    ap = argparse.ArgumentParser()
    add_parser(ap.add_subparsers())
    args = ap.parse_args(["study", "--samples", str(tmp_path / "in"), "--soaks-2", "5", "45",
                          "--soaks-3", "5", "25", "45", "--out", str(tmp_path / "out")])
    assert args.func(args) == 0
    import pandas as pd
    tab = pd.read_csv(tmp_path / "out" / "study.csv")
    assert tab["n_units"].iloc[0] == 4 and "bin medians" in tab["source"].iloc[0]


@pytest.mark.parametrize("true, order", [([0.01, 1e-3, 0, 0], 1), ([0.01, 1e-3, 3e-5, 0], 2),
                                         ([0.01, 1e-3, 2e-5, 3e-7], 3)])
def test_order_selection_by_blocked_cv(true, order):
    rng = np.random.default_rng(4)
    T = np.concatenate([rng.uniform(-10, -5, 30000), rng.uniform(-5, 55, 20000)])
    y = np.polyval(true[::-1], T - 25)[:, None] + rng.normal(0, 2e-3, (50000, 1))
    fit = fit_bias_vs_temperature(T, y, axes=["x"])
    assert fit.model.order == order
    assert set(fit.selection["scores"]) == {"1", "2", "3"}
    assert fit.selection["scores"]["3"]["bic"]


def _numpy_huber_wls(dT, y, w, order, iters, huber=2.5):
    """The Huber fit as numpy/LAPACK solved it before the compiled one (per axis: lstsq of
    the weighted design, residual median scale, weights; then s² (Xᵀ W X)⁻¹)."""
    X = np.vander(dT, order + 1, increasing=True)
    cs, covs = [], []
    for j in range(y.shape[1]):
        rw = np.ones(len(dT))
        for _ in range(iters):
            sw = np.sqrt(w[:, j] * rw)
            c = np.linalg.lstsq(X * sw[:, None], y[:, j] * sw, rcond=None)[0]
            r = y[:, j] - X @ c
            u = np.abs(r) / (huber * (1.4826 * np.median(np.abs(r)) + 1e-300))
            rw = np.where(u <= 1, 1.0, 1.0 / np.maximum(u, 1e-12))
        ww = w[:, j] * rw
        s2 = np.sum(ww * r ** 2) / max(1, len(dT) - order - 1)
        cs.append(c)
        covs.append(s2 * np.linalg.inv((X * ww[:, None]).T @ X))
    return np.array(cs), np.array(covs)


@pytest.mark.parametrize("order", [1, 2, 3])
def test_compiled_huber_fits_equal_lapack_to_rounding(order):
    """The compiled Huber fits (Householder QR of the scaled design, ``_huber_fits``) give
    LAPACK's least-squares coefficients and covariance to rounding (1e-11 relative, far
    inside the 1e-9 promise), all problems and orders of one stack in one call; a
    rank-deficient problem is solved by per-axis lstsq (its minimum-norm solution); a
    NaN leaves only its axis NaN."""
    from thermocal.models.thermal import _wls_stack

    rng = np.random.default_rng(order)
    probs = []
    for n, lo, hi in ((12, -35.0, 40.0), (60, -40.0, 45.0), (130, 5.0, 70.0), (9, -3.0, 2.0)):
        dT = np.sort(rng.uniform(lo, hi, n))
        y = np.stack([1e-3 + 2e-5 * dT - 3e-7 * dT ** 2 + 4e-9 * dT ** 3 + 1e-6 * j
                      for j in range(3)], 1) + 1e-6 * rng.standard_normal((n, 3))
        y[n // 2, 1] += 1e-3                                # an outlier for Huber
        probs.append((dT, y, rng.uniform(0.5, 1.0, (n, 3))))
    probs.append((np.full(6, 5.0), np.ones((6, 3)), np.ones((6, 3))))    # rank 1
    nan = probs[0][1].copy()
    nan[3, 2] = np.nan
    probs.append((probs[0][0], nan, probs[0][2]))
    off = np.cumsum([0] + [len(d) for d, _, _ in probs])
    C, COV, S2 = _wls_stack(*(np.concatenate([p[i] for p in probs]) for i in range(3)), off,
                            [order] * len(probs), [3] * len(probs), [True] * len(probs))
    p = order + 1
    for i, (dT, y, w) in enumerate(probs[:4]):
        want_c, want_cov = _numpy_huber_wls(dT, y, w, order, 3)
        np.testing.assert_allclose(C[i, :, :p], want_c, rtol=1e-11,
                                   atol=1e-13 * np.abs(want_c).max())
        np.testing.assert_allclose(COV[i, :, :p, :p], want_cov, rtol=1e-10,
                                   atol=1e-12 * np.abs(want_cov).max())
    flat = np.linalg.lstsq(np.vander(np.full(6, 5.0), p, increasing=True), np.ones(6),
                           rcond=None)[0]
    np.testing.assert_allclose(C[4, :, :p], np.tile(flat, (3, 1)), rtol=1e-12)
    assert np.isnan(C[5, 2]).all() and np.isnan(COV[5, 2]).all()
    np.testing.assert_array_equal(C[5, :2], C[0, :2])
    np.testing.assert_array_equal(COV[5, :2], COV[0, :2])


def test_wls_many_agrees_with_one_fit_per_problem():
    """The stacked Huber fits of the lag search and the CV folds (``_wls_many``: one
    compiled call) give each problem's ``_wls`` coefficients, problems of different
    lengths stacked; a rank-deficient problem falls back to per-axis lstsq."""
    from thermocal.models.thermal import _wls, _wls_many

    rng = np.random.default_rng(7)
    probs = []
    for n in (12, 40, 73, 9):
        dT = np.sort(rng.uniform(-35.0, 40.0, n))
        y = np.stack([1e-3 + 2e-5 * dT - 3e-7 * dT ** 2 + 4e-9 * dT ** 3 + 1e-6 * j
                      for j in range(3)], 1) + 1e-6 * rng.standard_normal((n, 3))
        y[n // 2, 1] += 1e-3                                # an outlier for Huber
        probs.append((dT, y, rng.uniform(0.5, 1.0, (n, 3))))
    flat = np.full(6, 5.0)                                  # one temperature: rank 1
    probs.append((flat, np.ones((6, 3)), np.ones((6, 3))))
    got = _wls_many(probs, 3, iters=2)
    assert len(got) == len(probs)
    for (dT, y, w), c in zip(probs, got):
        want = _wls(dT, y, w, 3, iters=2, cov=False)[0]
        assert c.shape == want.shape
        np.testing.assert_allclose(c, want, rtol=1e-8, atol=1e-12 * np.abs(want).max())
    assert _wls_many([], 3) == []


# ----------------------------------------------------------------------------- compiled loops
# Each compiled step of the gyro fit against the numpy code it replaced: the same values
# exactly (the calibration files' numbers are checked in tests/test_fit_reference.py).
def _ref_bins(T, V, bin_c, min_count=5, groups=None):
    key = np.floor(T / bin_c).astype(np.int64) * 4
    if groups is not None:
        key += np.asarray(groups, np.int64)
    uk, inv = np.unique(key, return_inverse=True)
    rows = [(np.flatnonzero(inv == i), u) for i, u in enumerate(uk)]
    rows = [(r, u) for r, u in rows if len(r) >= min_count]
    v = np.array([np.median(V[r], axis=0) for r, _ in rows]).reshape(-1, V.shape[1])
    return {"t": np.array([np.median(T[r]) for r, _ in rows]), "v": v,
            "count": np.array([len(r) for r, _ in rows], float),
            "mad": np.array([1.4826 * np.median(np.abs(V[r] - m), axis=0)
                             for (r, _), m in zip(rows, v)]).reshape(-1, V.shape[1]),
            "group": np.array([u % 4 for _, u in rows], int)}


@pytest.mark.parametrize("case", ["plain", "groups", "nan value", "columns", "long"])
def test_bin_by_temperature_equals_one_median_per_bin(case):
    from thermocal.models.thermal import bin_by_temperature

    rng = np.random.default_rng(11)
    n = 300_000 if case == "long" else 20_000
    T = np.cumsum(rng.normal(0, 0.01, n)) + 20 + rng.normal(0, 0.05, n)
    V = np.round(rng.normal(0, 1e-3, (n, 3)), 5)              # repeated values, like LSBs
    groups = rng.integers(0, 3, n) if case in ("groups", "long") else None
    if case == "nan value":
        V[123, 1] = np.nan
    if case == "columns":                   # an (n, k) view of a (k, n) array, as the fit has
        V = np.ascontiguousarray(V.T).T
    got = bin_by_temperature(T, V, 0.25, groups=groups)
    want = _ref_bins(T, V, 0.25, groups=groups)
    for key in want:
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)
    no_mad = bin_by_temperature(T, V, 0.25, groups=groups, mad=False)
    assert np.isnan(no_mad["mad"]).all()
    np.testing.assert_array_equal(no_mad["v"], want["v"])
    rows = rng.random(n) < 0.7                 # only these samples, not copied out first
    g = None if groups is None else groups[rows]
    got = bin_by_temperature(T, V, 0.25, groups=g, rows=rows)
    want = _ref_bins(T[rows], V[rows], 0.25, groups=g)
    for key in want:
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)


def _heating_and_cooling(seed, n, uniform):
    """Times (a constant 0.02 s step, or jittered) and a noisy heating/cooling temperature."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.02 if uniform else np.cumsum(rng.uniform(0.015, 0.025, n))
    return t, 20 + 10 * np.sin(t / 150) + rng.normal(0, 0.02, n)


@pytest.mark.parametrize("uniform", [True, False])
def test_branch_codes_equal_the_numpy_steps(uniform):
    from scipy.ndimage import uniform_filter1d

    from thermocal.models.thermal import _branches, temperature_rate

    t, T = _heating_and_cooling(3, 40_000, uniform)
    w = max(3, int(round(30.0 / np.median(np.diff(t)))) | 1)
    d = np.gradient(uniform_filter1d(T, w, mode="nearest"), t)
    thr = max(1e-4, 0.05 * np.quantile(np.abs(d), 0.9))
    want = np.where(d > thr, 1, np.where(d < -thr, 2, 0))
    assert np.array_equal(_branches(t, T), want)
    assert np.array_equal(temperature_rate(t, T), d)
    assert (want == 1).any() and (want == 2).any()


def test_static_chunks_and_bin_means_equal_numpy():
    from thermocal.models.thermal import _bin_means, _static_chunks

    rng = np.random.default_rng(4)
    n = 30_000
    t = np.arange(n) * 0.02
    V = np.round(rng.normal(0, 1e-3, (n, 3)), 5)
    m = np.repeat(rng.random(60) < 0.7, n // 60)
    starts, L, med = _static_chunks(t, m, V)
    assert L == 100 and len(starts) > 50
    want = np.array([np.median(V[s:s + L], axis=0) for s in starts])
    assert np.array_equal(med, want) and m[starts].all() and m[starts + L - 1].all()
    Tc = rng.uniform(-10, 40, len(starts))
    br = rng.integers(0, 3, len(starts))
    tb, vb, cnt, gb = _bin_means(Tc, med, 1.0, br)
    key = np.floor(Tc / 1.0).astype(np.int64) * 4 + br
    uk, inv, c = np.unique(key, return_inverse=True, return_counts=True)
    assert np.array_equal(cnt, c) and np.array_equal(gb, uk % 4)
    assert np.array_equal(tb, np.bincount(inv, Tc) / c)
    assert np.array_equal(vb, np.stack([np.bincount(inv, med[:, j]) / c for j in range(3)], 1))


def test_static_rows_checked_in_one_pass():
    from thermocal.models.thermal import _checked_samples

    rng = np.random.default_rng(6)
    T = rng.uniform(0, 40, 1000)
    V = rng.normal(size=(1000, 3))
    T[5], V[7, 2], V[9, 0] = np.nan, np.inf, np.nan
    mask = rng.random(1000) < 0.8
    _, _, m, axes = _checked_samples(T, V, mask, None, "rad/s", 10, "fit")
    want = mask & np.isfinite(T) & np.isfinite(V).all(axis=1)
    assert np.array_equal(m, want) and axes == ["x", "y", "z"]
    assert not m[5] and not m[7] and not m[9]
    V[11] = [1e308, 1e308, -1e308]          # finite, though their sum is not: usable
    _, _, m, _ = _checked_samples(T, V, mask, None, "rad/s", 10, "fit")
    assert np.array_equal(m, want) and m[11] == mask[11]
    _, _, m2, axes = _checked_samples(T, V[:, :2], mask, None, "rad/s", 10, "fit")
    assert np.array_equal(m2, mask & np.isfinite(T) & np.isfinite(V[:, :2]).all(axis=1))
    assert axes == ["x", "y"]
    V[want, 1] = 0.25                       # constant on the static rows only: stuck
    with pytest.raises(FitError, match="axis y is stuck at 0.25"):
        _checked_samples(T, V, mask, None, "rad/s", 10, "fit")


def _ref_lag_filter(t, T, tau):
    """lag_filter of one recording as numpy and scipy computed it."""
    from scipy.ndimage import uniform_filter1d
    from scipy.signal import lfilter

    dt = float(np.median(np.diff(t)))
    if tau > 0:
        a = np.exp(-dt / tau)
        return lfilter([1 - a], [1, -a], T, zi=[a * T[0]])[0]
    w = max(3, int(round(max(-tau, 5.0) / dt)) | 1)
    Ts = uniform_filter1d(T, w, mode="nearest")
    dT = np.gradient(Ts, t)
    h = w // 2
    if len(T) > 2 * h + 2:
        dT[:h] = dT[h]
        dT[-h:] = dT[-h - 1]
    return Ts + -tau * dT


@pytest.mark.parametrize("uniform", [True, False])
def test_lag_filter_and_dequantise_equal_scipy_and_numpy(uniform):
    from thermocal.models.thermal import _pieces

    n = 30_000
    t, T = _heating_and_cooling(8, n, uniform)
    for tau in (-240.0, -30.0, -5.0, 7.5, 60.0, 240.0):
        assert np.array_equal(lag_filter(t, T, tau), _ref_lag_filter(t, T, tau)), tau
    Tq = np.round(T)
    ch = np.flatnonzero(np.diff(Tq) != 0)
    want = np.interp(t, 0.5 * (t[ch] + t[ch + 1]), 0.5 * (Tq[ch] + Tq[ch + 1]))
    assert np.array_equal(dequantise(t, Tq, 1.0), want)
    assert np.array_equal(dequantise(t, np.full(n, 21.0), 1.0), np.full(n, 21.0))
    one = np.where(np.arange(n) < n // 2, 20.0, 21.0)       # one change: one midpoint
    assert np.array_equal(dequantise(t, one, 1.0), np.full(n, 20.5))
    # recordings: cut where time steps back or jumps by more than 5 median steps
    t2 = np.concatenate([t[:1000], t[1000:2000] + 100.0, t[2000:3000] - 50.0, t[3000:4000]])
    d = np.diff(t2)
    cut = np.flatnonzero((d <= 0) | (d > 5 * np.median(d[d > 0]))) + 1
    edges = [0] + cut.tolist() + [len(t2)]
    assert _pieces(t2) == list(zip(edges[:-1], edges[1:])) and len(edges) == 5


def _ref_chunk_temperature(t, T, starts, L, tau, decimate_s=1.0):
    """The chunk temperatures as numpy computed them before the compiled pass: per
    recording the ~1 Hz means, ``lag_filter`` of them, ``np.interp`` at the chunk centres."""
    from thermocal.models import median_dt
    from thermocal.models.thermal import _pieces

    D = max(1, int(round(decimate_s / median_dt(t))))
    centre = starts + 0.5 * (L - 1)
    out = np.full(len(starts), np.nan)
    for a, b in _pieces(t):
        sel = (centre >= a) & (centre < b)
        n = (b - a) // D * D
        if not sel.any():
            continue
        if n < 2 * D:
            out[sel] = np.interp(centre[sel], np.arange(a, b), T[a:b])
            continue
        Td = T[a:a + n].reshape(-1, D).mean(axis=1)
        td = t[a:a + n].reshape(-1, D).mean(axis=1)
        Te = lag_filter(td, Td, tau) if tau else Td
        out[sel] = np.interp((centre[sel] - a - 0.5 * (D - 1)) / D, np.arange(len(Te)), Te)
    return out


@pytest.mark.parametrize("uniform", [True, False])
def test_lag_search_passes_equal_the_numpy_steps(uniform):
    """The lag search's compiled passes give the numpy steps' values bit for bit: the
    chunk temperatures of every candidate (three recordings, one too short to decimate,
    lag and lead filters and none), the branch bins' means (a NaN temperature too:
    numpy's int64 cast) and the misfits (polyval, the mean of the squares)."""
    from thermocal.models import polyval
    from thermocal.models.thermal import (_bin_means, _chunk_temperatures, _lag_bins,
                                          _rms_misfits, _unique_counts)

    t, T = _heating_and_cooling(5, 60_000, uniform)
    t = np.concatenate([t[:30_000], t[30_000:59_930] + 500.0, t[59_930:] + 900.0])
    starts = np.concatenate([np.arange(0, 29_800, 150), np.arange(30_000, 59_700, 130),
                             [59_935, 59_950]]).astype(np.int64)
    L = 40
    ct = _chunk_temperatures(t, T, starts, L)
    assert len(ct.dts) == 2 and ct.base[-1] > 0           # the short recording: fixed
    taus = [0.0, -240.0, -45.0, -5.0, -2.5, 3.0, 60.0, 180.0, 17.3]
    many = ct.many(taus)
    for tau, got in zip(taus, many):
        want = _ref_chunk_temperature(t, T, starts, L, tau)
        assert np.array_equal(got, want), tau
        assert np.array_equal(ct(tau), want)

    rng = np.random.default_rng(2)
    Vc = rng.normal(0, 1e-3, (len(starts), 3))
    bc = rng.integers(0, 3, len(starts))
    D, Y, off, which = _lag_bins(many, Vc, bc, 0.5, 25.0, 6)
    got_i = 0
    for i, Tc in enumerate(many):
        key = np.floor(Tc / 0.5).astype(np.int64) * 4 + bc
        uk, inv, c = _unique_counts(key)
        tb, vb, cnt, gb = _bin_means(Tc, Vc, 0.5, bc)
        assert np.array_equal(cnt, c) and np.array_equal(gb, uk % 4)
        assert np.array_equal(tb, np.bincount(inv, Tc) / c)
        ok = cnt >= 2
        if ok.sum() >= 6:
            a, b = off[got_i], off[got_i + 1]
            assert which[got_i] == i
            assert np.array_equal(D[a:b], tb[ok] - 25.0) and np.array_equal(Y[a:b], vb[ok])
            got_i += 1
    assert got_i == len(which) > 3
    C = rng.normal(0, 1e-3, (len(which), 3, 4))
    want = [np.sqrt(np.mean((Y[a:b] - polyval(c, D[a:b])) ** 2))
            for c, a, b in zip(C, off[:-1], off[1:])]
    assert np.array_equal(_rms_misfits(D, Y, off, C), want)
    Tn = many[1].copy()
    Tn[[3, 7]] = np.nan                              # numpy's cast: INT64_MIN, × 4 wraps
    with np.errstate(invalid="ignore"):
        key = np.floor(Tn / 0.5).astype(np.int64) * 4 + bc
    uk, inv, c = np.unique(key, return_inverse=True, return_counts=True)
    tb, vb, cnt, gb = _bin_means(Tn, Vc, 0.5, bc)
    assert np.array_equal(cnt, c) and np.array_equal(gb, uk % 4)
    assert np.array_equal(vb, np.stack([np.bincount(inv, Vc[:, j]) / c for j in range(3)], 1))


def test_cv_and_decimation_passes_equal_numpy():
    """The CV's held-out errors (``_cv_score`` with ``_held_out_errors``), the ~1 Hz
    decimation's means (``_block_means``) and the static range (``_masked_range``) give
    the numpy steps' values bit for bit."""
    from thermocal.models import polyval
    from thermocal.models.thermal import (_block_means, _cv_blocks, _cv_folds, _cv_score,
                                          _masked_range, _wls_many)

    rng = np.random.default_rng(9)
    x = np.cumsum(rng.normal(size=20_000)) * 1e-3 + 20.0
    for D in (1, 7, 50, 100, 205, 300):
        a, n = 13, (19_000 // D) * D
        assert np.array_equal(_block_means(x, a, n, D), x[a:a + n].reshape(-1, D).mean(axis=1))
    m = rng.random(len(x)) < 0.5
    assert _masked_range(x, m) == (x[m].min(), x[m].max(), m.sum())
    x[np.flatnonzero(m)[3]] = np.nan
    assert np.isnan(_masked_range(x, m)[:2]).all()

    nb = 64
    t = np.sort(rng.uniform(-20, 60, nb))
    dT = t - 25.0
    y = np.stack([1e-3 + 2e-5 * dT - 3e-7 * dT ** 2 + 1e-6 * j for j in range(3)], 1)
    y += 1e-6 * rng.standard_normal((nb, 3))
    w = rng.uniform(0.5, 1.0, (nb, 3))
    blocks = _cv_blocks(t, 5)
    for order in (1, 2, 3):
        trains = [blocks != b for b in np.unique(blocks)]
        cs = _wls_many([(dT[tr], y[tr], w[tr]) for tr in trains], order, iters=2)
        err, wsum, per_block = np.zeros(3), np.zeros(3), []
        for tr, c in zip(trains, cs):
            r = y[~tr] - polyval(c, dT[~tr])
            e = np.sum(w[~tr] * r ** 2, axis=0)
            ws = np.sum(w[~tr], axis=0)
            err += e
            wsum += ws
            per_block.append(float(np.mean(e / ws)))
        cv, blk = _cv_score(dT, y, w, order, _cv_folds(blocks))
        assert np.array_equal(cv, np.sqrt(err / wsum)) and np.array_equal(blk, per_block)
    cv, blk = _cv_score(dT[:6], y[:6], w[:6], 3, _cv_folds(_cv_blocks(t[:6], 5)))
    assert np.isinf(cv).all() and np.isinf(blk).all() and len(blk) == 5


def test_a_fitted_lead_is_a_valid_calibration_end_to_end(tmp_path):
    """A temperature sensor that lags the gyro is fitted as a lead (lag_tau_s < 0, the
    inverse filter of lag_filter). The calibration file check used to refuse any negative
    time constant, so such a unit passed the fit and then failed validate and export."""
    from thermocal.acquisition.samples import write_samples
    from thermocal.pipeline.cli import main

    df, _ = simulate_unit({"unit_id": "LEAD1", "thermal": {"sensor_lag_s": 30.0}}, seed=1)
    write_samples(df, tmp_path / "raw" / "LEAD1" / "sweep.parquet")
    out = tmp_path / "out"
    assert main(["calibrate", str(tmp_path / "raw"), "-o", str(out), "--workers", "1",
                 "--validation", str(tmp_path / "none")]) == 0
    cal = json.loads((out / "cal" / "LEAD1.json").read_text())
    assert cal["gyro"]["temperature"]["lag_tau_s"] < 0
    assert json.loads((out / "validate" / "LEAD1.json").read_text())["pass"] is not None
    notes = "\n".join(p.read_text() for p in (out / "firmware").rglob("*") if p.is_file())
    assert "first-order lead of" in notes and "lag of -" not in notes
