"""The compiled kernels give numpy's numbers bit for bit (issue 14: the same numbers).

Each kernel is checked against the numpy code it replaced (kept here as the reference),
on random inputs of several sizes and every variant the fit can ask for."""
import itertools

import numpy as np
import pytest

from thermocal.models.compiled import fma, pairwise_sum

SIZES = [1, 2, 7, 8, 9, 24, 127, 128, 129, 347, 1293, 5000]


@pytest.mark.parametrize("n", SIZES + [70000])
def test_pairwise_sum_is_numpys_sum_and_reduceat(n):
    x = np.random.default_rng(n).normal(size=n + 5)
    assert pairwise_sum(x, 0, n) == np.add.reduce(x[:n]) == x[:n].sum()
    assert pairwise_sum(x, 3, n) == np.add.reduce(x[3:3 + n])
    if n > 1:
        seg = np.add.reduceat(x, [2, 2 + n])[0]
        assert seg == x[2] + pairwise_sum(x, 3, n - 1)
        X = np.random.default_rng(n).normal(size=(n + 5, 3))
        col = np.ascontiguousarray(X[:, 1])
        assert np.add.reduceat(X, [2, 2 + n], axis=0)[0, 1] == col[2] + pairwise_sum(col, 3, n - 1)


@pytest.mark.parametrize("k", [1, 2, 3])
def test_fma_chain_is_numpys_matrix_product(k):
    rng = np.random.default_rng(k)
    a, b = rng.normal(size=(500, k)), rng.normal(size=(3, k))
    want = a @ b.T
    got = np.empty_like(want)
    for i, j in itertools.product(range(500), range(3)):
        acc = 0.0
        for l_ in range(k):
            acc = fma(a[i, l_], b[j, l_], acc)
        got[i, j] = acc
    assert np.array_equal(got, want)


# ------------------------------------------------------------------ magnetometer
def _ref_mag_residuals(spec, p, d, want_jac):
    """models.magnetic._residuals as numpy code (before the kernel)."""
    from thermocal.models.magnetic import _n_matrix, _unpack

    A, H, s, cst = _unpack(spec, p)
    dT = d.dT
    no = spec.offset_order + 1
    powers = np.empty((len(dT), no))
    powers[:, 0] = 1.0
    for k in range(1, no):
        powers[:, k] = powers[:, k - 1] * dT
    v = d.m - powers @ H.T
    q = 1.0 / (1.0 + s * dT)
    u = q[:, None] * (v @ A.T)
    nu = np.sqrt(np.einsum("ij,ij->i", u, u))
    sw = np.sqrt(d.w)
    uh = u / nu[:, None]
    r_list = [(nu - 1.0) * sw]
    g_list = [uh]
    if spec.constraint:
        a = d.a
        uu = uh if spec.unit_constraint else u
        if spec.constraint == "dot":
            rc = np.einsum("ij,ij->i", uu, a) - cst
            gc = a
        else:
            wv = np.cross(uu, a)
            nw = np.sqrt(np.einsum("ij,ij->i", wv, wv))
            if spec.constraint == "cross":
                rc = nw - cst
                gc = np.cross(a, wv / np.maximum(nw, 1e-12)[:, None])
            else:
                rc = nw ** 2 - cst
                gc = 2 * np.cross(a, wv)
        if spec.unit_constraint:
            e = np.einsum("ij,ij->i", uh, gc)
            out = np.empty_like(uh)
            for j in range(3):
                np.divide(gc[:, j] - uh[:, j] * e, nu, out=out[:, j])
            gc = out
        r_list.append(rc * sw * spec.weight_c)
        g_list.append(gc)
    r = np.concatenate(r_list) if len(r_list) > 1 else r_list[0]
    if not want_jac:
        return r, None
    n = len(q)
    km = _n_matrix(spec.matrix)
    npar = km + 3 * no + int(spec.sens) + int(bool(spec.constraint))
    J = np.empty((npar, n * len(g_list))).T
    for bi, g in enumerate(g_list):
        Jb = J[bi * n:(bi + 1) * n]
        wq = q * sw * (spec.weight_c if bi == 1 else 1.0)
        G = g * wq[:, None]
        if spec.matrix == "scalar":
            Jb[:, 0] = np.einsum("ij,ij->i", G, v)
        elif spec.matrix == "sym":
            Jb[:, 0:3] = G * v
            Jb[:, 3] = G[:, 0] * v[:, 1] + G[:, 1] * v[:, 0]
            Jb[:, 4] = G[:, 0] * v[:, 2] + G[:, 2] * v[:, 0]
            Jb[:, 5] = G[:, 1] * v[:, 2] + G[:, 2] * v[:, 1]
        else:
            for a_ in range(3):
                for b_ in range(3):
                    np.multiply(G[:, a_], v[:, b_], out=Jb[:, 3 * a_ + b_])
        Atg = -(G @ A)
        for k in range(no):
            for c_ in range(3):
                np.multiply(Atg[:, c_], powers[:, k], out=Jb[:, km + 3 * k + c_])
        i = km + 3 * no
        if spec.sens:
            Jb[:, i] = -dT * np.einsum("ij,ij->i", G, u)
            i += 1
        if spec.constraint:
            Jb[:, i] = 0.0 if bi == 0 else -sw * spec.weight_c
    return r, J


def _mag_points(n, seed):
    from thermocal.models.magnetic import _Data

    rng = np.random.default_rng(seed)
    b = rng.normal(size=(n, 3))
    b /= np.linalg.norm(b, axis=1)[:, None]
    m = 48.0 * b @ np.array([[1.1, 0.05, 0.0], [0.02, 0.95, 0.03], [0.0, 0.01, 1.02]]).T
    m += np.array([12.0, -7.0, 30.0]) + rng.normal(scale=0.2, size=(n, 3))
    up = rng.normal(size=(n, 3))
    up /= np.linalg.norm(up, axis=1)[:, None]
    return _Data(m=m, dT=rng.uniform(-20, 30, n), a=up, w=rng.uniform(0.2, 3.0, n), n_in=n,
                 kind="static_means", noise_ut=None)


@pytest.mark.parametrize("n", [10, 24, 347, 1293])
@pytest.mark.parametrize("matrix", ["scalar", "sym", "full"])
@pytest.mark.parametrize("constraint", [None, "dot", "cross", "det"])
def test_mag_residual_kernel_equals_the_numpy_residuals(n, matrix, constraint):
    from thermocal.models.magnetic import _Spec, _n_matrix, _residuals

    d = _mag_points(n, n)
    rng = np.random.default_rng(7)
    for order, sens, unit in itertools.product((0, 1, 2), (False, True), (True, False)):
        if unit is False and not constraint:
            continue
        spec = _Spec(matrix=matrix, offset_order=order, sens=sens, constraint=constraint,
                     weight_c=1.7, unit_constraint=unit)
        npar = _n_matrix(matrix) + 3 * (order + 1) + int(sens) + int(bool(constraint))
        p = rng.normal(scale=0.01, size=npar)
        p[:_n_matrix(matrix)] += {"scalar": [0.02], "sym": [0.02] * 3 + [0] * 3,
                                  "full": [0.02, 0, 0, 0, 0.02, 0, 0, 0, 0.02]}[matrix]
        p[_n_matrix(matrix):_n_matrix(matrix) + 3] += [12.0, -7.0, 30.0]
        for want_jac in (False, True):
            r, J = _residuals(spec, p, d, want_jac)
            r0, J0 = _ref_mag_residuals(spec, p, d, want_jac)
            assert np.array_equal(r, r0)
            if want_jac:
                assert np.array_equal(J, J0) and J.flags.f_contiguous == J0.flags.f_contiguous


def _ref_axis_scores(u, up, w):
    from thermocal.models.magnetic import signed_permutations

    un = u / np.linalg.norm(u, axis=1)[:, None]
    Ps = np.stack(signed_permutations())
    c = np.sum((un @ Ps.transpose(0, 2, 1)) * up, axis=2)
    wsum = np.asarray(w, float).sum()
    mu = np.multiply(c, w).sum(axis=1) / wsum
    sd = np.sqrt(np.multiply((c - mu[:, None]) ** 2, w).sum(axis=1) / wsum)
    return sd, mu


@pytest.mark.parametrize("n", [10, 24, 347, 1293])
def test_mag_axis_scores_equal_numpy(n):
    from thermocal.models.magnetic import _axis_scores, _permutation_table

    d = _mag_points(n, n + 1)
    u = d.m - 10.0
    un = u / np.linalg.norm(u, axis=1)[:, None]
    Ps, perm, sign, mirror = _permutation_table()
    assert (mirror >= 0).sum() == 24 and np.array_equal(Ps[mirror[mirror >= 0]],
                                                        -Ps[mirror >= 0])
    sd, mu = _axis_scores(un, d.a, d.w, perm, sign, mirror)
    sd0, mu0 = _ref_axis_scores(u, d.a, d.w)
    assert np.array_equal(sd, sd0) and np.array_equal(mu, mu0)


def _ref_clipped_axes(m, min_frac=0.03, min_count=5):
    out = []
    if not np.isfinite(m).all():
        m = m[np.all(np.isfinite(m), axis=1)]
    if len(m) < 10:
        return out
    for j, ax in enumerate("xyz"):
        x = m[:, j]
        hi, lo = float(np.max(x)), float(np.min(x))
        for end, v in (("max", hi), ("min", lo)):
            k = int(np.count_nonzero(x == v))
            if k >= max(min_count, min_frac * len(m)) and hi > lo:
                out.append({"axis": ax, "end": end, "value": v, "count": k})
    return out


@pytest.mark.parametrize("case", ["clean", "clipped", "nan", "few", "constant"])
def test_mag_clipped_axes_equal_numpy(case):
    from thermocal.models.magnetic import _clipped_axes, _usable_rows

    rng = np.random.default_rng(11)
    m = np.round(rng.normal(scale=40, size=(3000, 3)))
    if case == "clipped":
        m[:, 1] = np.minimum(m[:, 1], 20.0)
        m[:, 2] = np.maximum(m[:, 2], -30.0)
    if case == "nan":
        m[rng.integers(0, 3000, 50), rng.integers(0, 3, 50)] = np.nan
        m[:, 0] = np.minimum(m[:, 0], 25.0)
    if case == "few":
        m = m[:9]
    if case == "constant":
        m[:, 0] = 3.0
    ok, extremes = _usable_rows(m, None, None)
    assert _clipped_axes(extremes) == _ref_clipped_axes(m)
    assert np.array_equal(ok, np.all(np.isfinite(m), axis=1))
    if case in ("clipped", "nan"):
        assert _clipped_axes(extremes)
    T, acc = rng.normal(size=len(m)), rng.normal(size=(len(m), 3))
    if case == "nan":
        T[rng.integers(0, len(m), 20)] = np.inf
        acc[rng.integers(0, len(m), 20), rng.integers(0, 3, 20)] = np.nan
    ok2, extremes2 = _usable_rows(m, T, acc)     # the extremes are the magnetometer's alone
    assert np.array_equal(ok2, ok & np.isfinite(T) & np.all(np.isfinite(acc), axis=1))
    assert _clipped_axes(extremes2) == _clipped_axes(extremes)


# ------------------------------------------------------------------ corrections
def _ref_dT(cal, temp_c, n):
    """The calibrations' ΔT as numpy code (before the kernel): t_ref for a non-finite
    temperature, clipped to the fitted range, minus t_ref."""
    if temp_c is None:
        return np.zeros(n)
    T = np.asarray(temp_c, float)
    lo = -np.inf if cal.t_min_c is None else cal.t_min_c
    hi = np.inf if cal.t_max_c is None else cal.t_max_c
    return np.clip(np.where(np.isfinite(T), T, cal.t_ref_c), lo, hi) - cal.t_ref_c


def _ref_accel_correct(cal, a, temp_c):
    """AccelCalibration._correct as numpy code (before the kernel)."""
    from thermocal.models import polyval

    dT = _ref_dT(cal, temp_c, len(a))
    b = polyval(np.asarray(cal.bias_coeffs, float), dT)
    f = np.subtract(a, b, out=b) @ np.asarray(cal.matrix, float).T
    sc = np.asarray(cal.scale_coeffs, float)
    if sc.size:
        s = polyval(np.concatenate([np.zeros((3, 1)), sc], axis=1), dT)
        s += 1.0
        f /= s
    return f


def _ref_mag_correct(cal, m, temp_c):
    from thermocal.models import polyval

    dT = _ref_dT(cal, temp_c, len(m))
    v = m - polyval(np.asarray(cal.offset_poly, float), dT)
    return (v @ np.asarray(cal.matrix, float).T) / (1.0 + cal.sens_tc_per_c * dT)[:, None]


@pytest.mark.parametrize("n", [2, 3, 24, 2047, 2048, 5000])
@pytest.mark.parametrize("orders", [(0, 0), (1, 0), (2, 1), (3, 2)])
def test_corrections_equal_numpy(n, orders):
    from thermocal.models.accel import AccelCalibration
    from thermocal.models.magnetic import MagCalibration

    bo, so = orders
    rng = np.random.default_rng(n + bo)
    M = np.eye(3) + rng.normal(scale=0.01, size=(3, 3))
    acal = AccelCalibration(t_ref_c=25.0, matrix=((M + M.T) / 2).tolist(),
                            bias_coeffs=rng.normal(scale=0.01, size=(3, bo + 1)).tolist(),
                            scale_coeffs=rng.normal(scale=1e-4, size=(3, so)).tolist(),
                            t_min_c=-10.0, t_max_c=60.0)
    mcal = MagCalibration(method="accel_dot", matrix=M.tolist(),
                          offset_poly=rng.normal(scale=10, size=(3, bo + 1)).tolist(),
                          sens_tc_per_c=1e-4 * so, t_ref_c=25.0, t_min_c=-10.0, t_max_c=60.0)
    a = rng.normal(scale=9.81, size=(n, 3))
    T = rng.uniform(-30, 80, n)
    T[::17] = np.nan
    T[1::19] = np.inf
    for temp in (None, T):
        assert np.array_equal(acal.correct(a, temp), _ref_accel_correct(acal, a, temp))
        assert np.array_equal(mcal.correct(a, temp), _ref_mag_correct(mcal, a, temp))
        for cal in (acal, mcal):
            assert np.array_equal(cal._dT(temp, n), _ref_dT(cal, temp, n))
    unbounded = AccelCalibration(t_ref_c=20.0, matrix=acal.matrix,
                                 bias_coeffs=acal.bias_coeffs, scale_coeffs=acal.scale_coeffs)
    assert np.array_equal(unbounded.correct(a, T), _ref_accel_correct(unbounded, a, T))
    assert np.array_equal(acal.correct(a, 31.5), acal.correct(a, np.full(n, 31.5)))
    # one row: the value it has among others (numpy's one-row product summed otherwise)
    assert np.array_equal(acal.correct(a[:1], T[:1]), acal.correct(a, T)[:1])
    assert np.array_equal(mcal.correct(a[:1], T[:1]), mcal.correct(a, T)[:1])


# ------------------------------------------------------------------ accelerometer
def _ref_gravity_residuals(pts, dT, w, bo, so, g, prior, prior_w):
    """accel._fit_symmetric's resid and resid_many as numpy code (before the kernel)."""
    from thermocal.models.accel import _sym_from6

    nb = 3 * (bo + 1)
    sw = np.sqrt(w)
    Vb = np.vander(dT, bo + 1, increasing=True)
    Vs = np.vander(dT, so + 1, increasing=True)[:, 1:]

    def resid(x):
        C = _sym_from6(x[:6])
        b = x[6:6 + nb].reshape(3, bo + 1)
        s = x[6 + nb:].reshape(3, so) if so else np.zeros((3, 0))
        f = (pts - Vb @ b.T) @ C.T
        if so:
            f = f / (1 + Vs @ s.T)
        r = (np.sqrt(np.einsum("ij,ij->i", f, f)) - g) * sw
        if so:
            r = np.concatenate([r, x[6 + nb:] / prior * prior_w])
        return r

    def resid_many(X):
        P = len(X)
        C = np.stack([_sym_from6(x[:6]) for x in X])     # each vector's symmetric matrix
        b = X[:, 6:6 + nb].reshape(P, 3, bo + 1)
        f = (pts[None] - Vb[None] @ b.transpose(0, 2, 1)) @ C.transpose(0, 2, 1)
        if so:
            s = X[:, 6 + nb:].reshape(P, 3, so)
            f = f / (1 + Vs[None] @ s.transpose(0, 2, 1))
        r = (np.sqrt(np.einsum("pij,pij->pi", f, f)) - g) * sw
        if so:
            r = np.concatenate([r, X[:, 6 + nb:] / prior * prior_w], axis=1)
        return r

    return resid, resid_many


@pytest.mark.parametrize("m", [12, 37, 300])
@pytest.mark.parametrize("orders", [(0, 0), (1, 1), (2, 1), (2, 2)])
def test_accel_gravity_residuals_equal_numpy(m, orders):
    from thermocal.models.accel import _gravity_residuals

    bo, so = orders
    rng = np.random.default_rng(m + 10 * bo + so)
    pts = rng.normal(size=(m, 3))
    pts *= 9.81 / np.linalg.norm(pts, axis=1)[:, None]
    dT = rng.uniform(-20, 30, m)
    w = rng.uniform(0.5, 2, m)
    resid, resid_many = _ref_gravity_residuals(pts, dT, w, bo, so, 9.81, 3e-4, 123.0)
    npar = 6 + 3 * (bo + 1) + 3 * so
    X = np.tile(np.r_[[1.01, 0.99, 1.0], [0.002, -0.001, 0.003], np.zeros(npar - 6)], (npar, 1))
    X[:, 6:] += rng.normal(scale=1e-3, size=(npar, npar - 6))
    Vb = np.vander(dT, bo + 1, increasing=True)
    Vs = np.ascontiguousarray(np.vander(dT, so + 1, increasing=True)[:, 1:])
    got = _gravity_residuals(pts, Vb, Vs, np.sqrt(w), X, 9.81, bo, so, 3e-4, 123.0)
    assert np.array_equal(got, resid_many(X))
    for p in range(npar):
        assert np.array_equal(got[p], resid(X[p]))


@pytest.mark.parametrize("m", [12, 37, 364])
def test_accel_lm_system_and_cost_equal_numpy(m):
    from thermocal.models.accel import _lm_system, _soft_l1_cost

    rng = np.random.default_rng(m)
    k, n_data, f_scale = 18, m - 3, 0.03
    r = rng.normal(scale=0.05, size=m)
    F = r + rng.normal(scale=1e-8, size=(k, m))
    h = 1e-7 * np.maximum(1.0, np.abs(rng.normal(size=k)))
    # the numpy code before the kernels (accel._robust_lm)
    z = (r[:n_data] / f_scale) ** 2
    rho = 2 * f_scale ** 2 * (np.sqrt(1 + z) - 1)
    cost0, sw0 = float(np.sum(rho) + np.sum(r[n_data:] ** 2)), 1.0 / np.sqrt(np.sqrt(1 + z))
    J0 = np.ascontiguousarray(((F - r) / h[:, None]).T)
    wv = np.concatenate([sw0, np.ones(len(r) - n_data)])
    Jw, rw = J0 * wv[:, None], r * wv
    d0 = np.sqrt(np.sum(Jw * Jw, axis=0)) + 1e-300
    Js = Jw / d0
    H0, g0 = np.einsum("ij,ik->jk", Js, Js), np.einsum("ij,i->j", Js, rw)
    cost, sw = _soft_l1_cost(r, n_data, f_scale, 2 * f_scale ** 2)
    assert cost == cost0 and np.array_equal(sw, sw0)
    J, d, H, g = _lm_system(F, r, h, sw)
    for got, want in ((J, J0), (d, d0), (H, H0), (g, g0)):
        assert np.array_equal(got, want)
    assert J.flags.c_contiguous


def _ref_quasi_static_mask(time_s, accel, gyro, norm_tol_frac=0.03, max_turn_rad_s=3.0,
                           max_gyro_rad_s=3.0):
    """accel.quasi_static_mask's mask as numpy code (before the kernels)."""
    from thermocal.models import median, row_norm

    a, t, n = accel, time_s, len(accel)
    nrm = row_norm(a)
    ok = np.isfinite(nrm) & (nrm > 0)
    g = median(np.compress(ok, nrm))
    keep = ok & (np.abs(nrm - g) <= norm_tol_frac * g)
    den = np.where(ok, nrm, 1.0)
    u = [np.where(ok, a[:, j] / den, np.nan) for j in range(3)]
    turn = np.full(n, np.inf)
    if n > 1:
        dt = np.maximum(np.diff(t), 1e-9)
        cos = u[0][1:] * u[0][:-1]
        cos += u[1][1:] * u[1][:-1]
        cos += u[2][1:] * u[2][:-1]
        ang = np.arccos(np.clip(cos, -1, 1)) / dt
        ang = np.where(np.isfinite(ang), ang, np.inf)
        turn[:-1] = ang
        turn[1:] = np.minimum(turn[1:], ang) if n > 2 else ang
        turn[1:-1] = np.maximum(ang[:-1], ang[1:])
    keep &= turn <= max_turn_rad_s
    if gyro is not None:
        w = row_norm(gyro)
        keep &= np.isfinite(w) & (w <= max_gyro_rad_s)
    return keep, g


def _ref_gravity_spread_deg(a):
    from thermocal.models import row_norm

    a = np.compress(np.all(np.isfinite(a), axis=1), a, axis=0)
    if not len(a):
        return 0.0
    den = np.maximum(row_norm(a), 1e-300)
    u = np.empty((len(a), 3))
    for j in range(3):
        np.divide(a[:, j], den, out=u[:, j])
    mean = u.mean(axis=0)
    mean = mean / max(float(np.linalg.norm(mean)), 1e-12)
    return float(np.degrees(np.arccos(np.clip(u @ mean, -1, 1))).max())


@pytest.mark.parametrize("n", [1, 2, 3, 50, 3000])
@pytest.mark.parametrize("case", ["turning", "nan rows", "zero rows", "no gyro"])
def test_quasi_static_mask_and_gravity_spread_equal_numpy(n, case):
    from thermocal.models.accel import gravity_spread_deg, quasi_static_mask

    rng = np.random.default_rng(n)
    t = np.arange(n) * 0.02
    ang = np.cumsum(rng.normal(scale=0.05, size=n))
    a = 9.81 * np.column_stack([np.sin(ang), np.cos(ang) * 0.3, np.cos(ang)])
    a += rng.normal(scale=0.2, size=(n, 3))
    gyro = rng.normal(scale=2.0, size=(n, 3))
    if case == "nan rows" and n > 2:
        a[rng.integers(0, n, max(1, n // 20)), 1] = np.nan
    if case == "zero rows" and n > 2:
        a[rng.integers(0, n, max(1, n // 20))] = 0.0
    g = None if case == "no gyro" else gyro
    qs = quasi_static_mask(t, a, g)
    keep, g_med = _ref_quasi_static_mask(t, a, g)
    assert np.array_equal(qs["mask"], keep) and qs["criteria"]["gravity"] == g_med
    assert gravity_spread_deg(a) == _ref_gravity_spread_deg(a)
    if n >= 3:
        sel = np.arange(n) % 3 == 0
        assert gravity_spread_deg(a, sel) == _ref_gravity_spread_deg(a[sel])


def test_gravity_spread_of_a_long_recording_equals_numpy():
    """Past ROW_BLOCK rows the directions are made again for the cosines instead of kept
    (no (3, n) array): the same angle, also when the widest row is among the later ones."""
    from thermocal.models import ROW_BLOCK
    from thermocal.models.accel import gravity_spread_deg

    n = ROW_BLOCK + 5000
    rng = np.random.default_rng(7)
    a = rng.normal(scale=0.3, size=(n, 3)) + [0.0, 0.0, 9.81]
    a[rng.integers(0, n, 500), 0] = np.nan
    for widest in (10, n - 3):
        b = a.copy()
        b[widest] = [9.81, 0.0, 0.1]
        assert gravity_spread_deg(b) == _ref_gravity_spread_deg(b) > 80
        sel = rng.random(n) < 0.9
        sel[widest] = True
        assert gravity_spread_deg(b, sel) == _ref_gravity_spread_deg(b[sel]) > 80


def _ref_orientations(points, tol_deg=10.0):
    from thermocal.models import row_norm

    u = points / row_norm(points)[:, None]
    ct = np.cos(np.deg2rad(tol_deg))
    lab = np.full(len(u), -1)
    centres = []
    free = np.arange(len(u))
    while free.size:
        k = free[0]
        j = len(centres)
        centres.append(u[k])
        lab[k] = j
        rest = free[1:]
        hit = (u[rest] @ u[k]) > ct
        lab[rest[hit]] = j
        free = rest[~hit]
    return np.array(centres).reshape(-1, 3), lab


@pytest.mark.parametrize("n", [1, 2, 3, 40, 361])
def test_accel_orientation_clusters_equal_numpy(n):
    from thermocal.models.accel import _orientations

    rng = np.random.default_rng(n)
    poses = rng.normal(size=(7, 3))
    pts = poses[rng.integers(0, 7, n)] + rng.normal(scale=0.08, size=(n, 3))
    c, lab = _orientations(pts * 9.81)
    c0, lab0 = _ref_orientations(pts * 9.81)
    assert np.array_equal(c, c0) and np.array_equal(lab, lab0)


def test_accel_static_rows_refuse_as_before():
    """fit_accel's checks of the static rows (one pass now): too few, a stuck axis, g."""
    from thermocal.models import FitError
    from thermocal.models.accel import fit_accel

    rng = np.random.default_rng(0)
    a = rng.normal(scale=0.01, size=(400, 3)) + [0.0, 0.0, 9.81]
    mask = np.ones(400, bool)
    a[:360, 0] = np.nan                       # 40 finite static rows left
    with pytest.raises(FitError, match="only 40 static samples"):
        fit_accel(a, None, mask)
    a[:, 0] = 0.25
    with pytest.raises(FitError, match="axis x is stuck at 0.25"):
        fit_accel(a, None, mask)
    a = rng.normal(scale=0.01, size=(400, 3)) + [0.0, 0.0, 9.81]
    with pytest.raises(FitError, match="static .accel. is 1"):
        fit_accel(a / 9.81, None, mask)      # in g
    T = np.full(400, np.nan)
    T[:45] = 20.0                            # the rows without a temperature left out
    with pytest.raises(FitError, match="only 45 static samples"):
        fit_accel(a, T, mask)
    T[:] = np.nan                            # no temperature at all: fitted without one
    assert fit_accel(a, T, mask).to_dict() == fit_accel(a, None, mask).to_dict()
    # the g check counts the norms below 3 m/s²; half of an even count: the median decides
    u = a / np.linalg.norm(a, axis=1)[:, None]
    for low, high, refused in ((2.9, 3.05, True), (2.9, 3.2, False), (2.0, 2.5, True)):
        b = u * np.where(np.arange(400) < 200, low, high)[:, None]
        try:
            fit_accel(b, None, mask)
            got = False
        except FitError as exc:
            got = "is the accelerometer in g" in str(exc)
        assert got == refused, (low, high)


def test_sensor_array_of_a_plain_frame_is_row_ordered():
    """Frames not laid out by read_samples (concatenated recordings, a caller's own frame)
    give the fit a C-ordered copy (the kernels read rows: no further copies), the values
    of to_numpy; read_samples' frames their own read-only array, no copy."""
    import pandas as pd

    from thermocal.models.calibration import sensor_array

    rng = np.random.default_rng(0)
    df = pd.DataFrame(rng.normal(size=(50, 4)), columns=["a", "b", "c", "d"])
    df = pd.concat([df, df], ignore_index=True)
    got = sensor_array(df, ["a", "b", "c"])
    assert got.flags.c_contiguous and np.array_equal(got, df[["a", "b", "c"]].to_numpy())
    base = rng.normal(size=(30, 3))
    framed = pd.DataFrame({k: base[:, j] for j, k in enumerate("xyz")}, copy=False)
    view = sensor_array(framed, list("xyz"))
    if np.shares_memory(view, base):
        assert not view.flags.writeable


def test_nearest_signed_permutation_as_one_sum_per_candidate():
    """All 48 scores at once give the candidate the per-candidate np.sum(P * M) picked
    (the first of the largest), on random matrices of many scales and on ties."""
    from thermocal.models.magnetic import nearest_signed_permutation, signed_permutations

    rng = np.random.default_rng(2)
    cands = signed_permutations()
    for k in range(300):
        M = rng.normal(size=(3, 3)) * 10.0 ** rng.uniform(-3, 3)
        if k % 50 == 0:
            M = np.eye(3)[[1, 0, 2]] * 0.5          # several candidates tie
        want = max(cands, key=lambda P: float(np.sum(P * M)))
        assert np.array_equal(nearest_signed_permutation(M), want)
