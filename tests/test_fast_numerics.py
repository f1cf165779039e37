"""The fast exact helpers give numpy's values (they replace np.median/np.quantile in the fit)."""
import numpy as np
import pytest

from thermocal.models import median, quantile, polyval
from thermocal.models import segmentation as seg
from thermocal.models.segmentation import row_medians, runs, segment_medians


@pytest.mark.parametrize("n", [1, 2, 3, 10, 11, 1000, 1001, 20000])
def test_median_and_quantile_equal_numpy(n):
    rng = np.random.default_rng(n)
    for x in (rng.normal(size=n), np.round(rng.normal(size=n), 1)):
        assert median(x) == np.median(x)
        for q in (0.0, 0.1, 0.5, 0.9, 0.95, 1.0):
            assert quantile(x, q) == np.quantile(x, q)
    x = rng.normal(size=n)
    x[0] = np.nan
    assert np.isnan(median(x)) and np.isnan(quantile(x, 0.1))


def test_row_medians_equal_numpy_and_keep_input():
    rng = np.random.default_rng(0)
    for L in (1, 2, 5, 50, 51, 255, 256, 257, 258, 600):    # sorted up to 256, then partitioned
        for v in (rng.normal(size=(3, 40, L)), np.round(rng.normal(size=(2, 30, L)) * 2),
                  rng.choice([-0.0, 0.0, 1.0, np.inf, -np.inf], size=(4, L))):   # ties, ±0, ±inf
            keep = v.copy()
            with np.errstate(invalid="ignore"):
                want = np.median(v, axis=-1)
                assert np.array_equal(row_medians(v), want, equal_nan=True)
            assert np.array_equal(v, keep)
            w = np.ascontiguousarray(v.copy())
            with np.errstate(invalid="ignore"):
                assert np.array_equal(row_medians(w, overwrite=True), want, equal_nan=True)


def test_segment_medians_equal_per_segment_median():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(5000, 3))
    cuts = np.sort(rng.choice(np.arange(1, 5000), 80, replace=False))
    starts = np.concatenate([[0], cuts])
    stops = np.concatenate([cuts, [5000]])
    want = np.array([np.median(x[a:b], axis=0) for a, b in zip(starts, stops)])
    assert np.array_equal(segment_medians(x, starts, stops), want)
    assert np.array_equal(segment_medians(x[:, 0], starts, stops), want[:, 0])
    x[7, 1] = np.nan                       # NaN: numpy's rule (NaN in that segment)
    got = segment_medians(x, starts, stops)
    assert np.isnan(got[0, 1]) and np.isfinite(got[1:, 1]).all()


@pytest.mark.parametrize("kind", ["normal", "ties", "outliers", "constant", "inf", "skewed"])
def test_segment_medians_equal_numpy_on_awkward_values(kind):
    """The selection gathers the values near the segment's mean: ties (quantised
    readings), outliers that pull the mean away from the median, ±inf, a constant and a
    skewed segment (the fallback over every value) give np.median's values too."""
    rng = np.random.default_rng(5)
    for n in (1, 2, 3, 7, 8, 64, 255, 256, 257, 499, 500, 1001):
        x = {"normal": lambda: rng.normal(size=(n, 3)),
             "ties": lambda: np.round(rng.normal(scale=2.0, size=(n, 3))),
             "outliers": lambda: rng.standard_cauchy(size=(n, 3)),
             "constant": lambda: np.full((n, 3), -2.5),
             "inf": lambda: np.where(rng.random((n, 3)) < 0.05, np.inf, rng.normal(size=(n, 3))),
             "skewed": lambda: rng.exponential(size=(n, 3)) ** 3}[kind]()
        if kind == "inf":
            x[::5, 2] = -np.inf
        cuts = np.unique(rng.integers(1, n, 4)) if n > 1 else np.zeros(0, int)
        starts, stops = np.concatenate([[0], cuts]), np.concatenate([cuts, [n]])
        want = np.array([np.median(x[a:b], axis=0) for a, b in zip(starts, stops)])
        assert np.array_equal(segment_medians(x, starts, stops), want, equal_nan=True), n


def _numpy_baseline_free(x, block):
    """x minus the gyro baseline as the numpy code made it (None: x itself)."""
    from scipy.ndimage import median_filter

    n = len(x)
    if block is None:
        return x.copy()
    nb = n // block
    if nb < 3:
        return x - np.median(x, axis=0)
    xb = np.median(x[:nb * block].T.reshape(3, nb, block), axis=-1)
    centres = (np.arange(nb) + 0.5) * block
    out = x.copy()
    for j in range(3):
        out[:, j] -= np.interp(np.arange(n, dtype=float), centres,
                               median_filter(xb[j], size=7, mode="nearest"))
    return out


CASES = [(20, 9, None), (20, 9, 10), (7, 25, None), (7, 25, 10), (5000, 25, None),
         (5000, 25, 50), (5001, 51, 10), (30000, 9, 50)]


@pytest.mark.parametrize("n,w,block", CASES)
def test_sensor_pass_gives_scipys_moving_means(n, w, block):
    """The compiled window statistic: the same bits as scipy's uniform_filter1d (mode
    nearest) of the baseline-free columns, the variance clipped at 0 and summed over the
    axes as numpy did; the gyro's baseline np.interp of the median-filtered block medians."""
    from scipy.ndimage import uniform_filter1d

    rng = np.random.default_rng(n + w)
    x = seg._readonly(rng.normal(size=(n, 3)) * [1.0, 0.01, 3.0] + [0.0, 9.8, -2.0])
    s = seg._Sensor.raw(x) if block is None else seg._running_median_baseline(x, block, 7)
    c = _numpy_baseline_free(x, block)
    for centred in (True, False):
        total = None
        for j in range(3):
            m = uniform_filter1d(c[:, j], w, mode="nearest")
            v = uniform_filter1d(c[:, j] * c[:, j], w, mode="nearest")
            if centred:
                v -= m * m
                np.clip(v, 0, None, out=v)
            total = v if total is None else total + v
        stat = np.empty(n)
        s.window_statistic(w, centred, stat)
        assert np.array_equal(stat, total)


@pytest.mark.parametrize("n,w,block", CASES)
def test_two_sensors_in_one_pass_give_each_ones_statistic(n, w, block):
    """detect_static's accelerometer and gyro statistics in one pass: the bits of one
    pass per sensor, either order, either sensor with or without a baseline."""
    rng = np.random.default_rng(n * w)
    x = seg._readonly(rng.normal(size=(n, 3)) * [1.0, 0.01, 3.0])
    y = seg._readonly(rng.standard_t(3, size=(n, 3)) + [0.0, 9.8, -2.0])
    sx = seg._Sensor.raw(x) if block is None else seg._running_median_baseline(x, block, 7)
    sy = seg._running_median_baseline(y, block or 10, 5) if n >= 30 else seg._Sensor.raw(y)
    for a, b in ((sx, sy), (sy, sx)):
        for ca, cb in ((True, False), (False, True), (True, True)):
            one = np.empty((2, n))
            a.window_statistic(w, ca, one[0])
            b.window_statistic(w, cb, one[1])
            both = np.full((2, n), np.nan)
            seg._window_statistics([a, b], w, [ca, cb], both)
            assert np.array_equal(both, one)


@pytest.mark.parametrize("n,w,block", CASES)
def test_sensor_pass_hold_sums_are_cumulative_sums_at_the_edges(n, w, block):
    """The compiled hold sums: np.cumsum of the samples winsorised about their window
    mean, their squares and i·y, read at the flagged positions (the first sum 0)."""
    from scipy.ndimage import uniform_filter1d

    rng = np.random.default_rng(n)
    x = seg._readonly(rng.standard_t(3, size=(n, 3)))
    s = seg._Sensor.raw(x) if block is None else seg._running_median_baseline(x, block, 7)
    c = _numpy_baseline_free(x, block)
    lim = 1.5
    flag = np.zeros(n + 1, bool)
    flag[np.unique(rng.integers(0, n + 1, 6))] = True
    flag[[0, n]] = True
    out, rank = np.empty((3, int(flag.sum()), 3)), np.empty(n + 1, np.int64)
    s.hold_sums(w, lim, flag, out, rank)
    for j in range(3):
        m = uniform_filter1d(c[:, j], w, mode="nearest")
        y = np.clip(c[:, j] - m, -lim, lim) + m
        for q, v in enumerate((y, y * y, np.arange(n, dtype=float) * y)):
            buf = np.zeros(n + 1)
            np.cumsum(v, out=buf[1:])
            assert np.array_equal(out[q, :, j], buf[flag])
    assert list(rank[flag]) == list(range(int(flag.sum())))


@pytest.mark.parametrize("n,half", [(1, 1), (5, 3), (200, 1), (3000, 30), (3001, 7)])
def test_running_median_is_scipys_median_filter(n, half):
    from scipy.ndimage import median_filter

    rng = np.random.default_rng(n * half)
    for x in (rng.normal(size=n), np.round(rng.normal(size=n) * 2) / 2):   # ties too
        out = np.empty(n)
        seg._running_median(x, half, out)
        assert np.array_equal(out, median_filter(x, size=2 * half + 1, mode="nearest"))


def test_candidate_holds_keep_long_runs_below_each_multiple():
    rng = np.random.default_rng(2)
    stats = rng.gamma(1.0, size=(2, 3000)) * [[1.0], [3.0]]
    stats[1, 100:103] = np.nan                 # not below any multiple (np.maximum: NaN)
    quiet = np.array([0.5, 1.2])
    ratio = np.maximum(stats[0] / quiet[0], stats[1] / quiet[1])
    multiples = [0.5, 1.5, 2.0, 2.0, 4.0, 8.0]
    holds, below = seg._candidate_holds(stats, quiet, multiples, 4)
    for (starts, stops), c in zip(holds, multiples):
        want = [(a, b) for a, b in runs(ratio < c) if b - a >= 4]
        assert list(zip(starts.tolist(), stops.tolist())) == want
    assert np.array_equal(below, stats[:, ratio < multiples[-1]])


def test_polyval_horner():
    c = np.array([[1.0, 2.0, 3.0], [0.5, -1.0, 0.0]])
    dT = np.array([-1.0, 0.0, 2.0])
    want = np.stack([np.polyval(row[::-1], dT) for row in c], axis=1)
    assert np.allclose(polyval(c, dT), want, rtol=0, atol=1e-12)


@pytest.mark.parametrize("n", [2048, 32768, 32769, 150000])
@pytest.mark.parametrize("k", [1, 2, 4])
def test_polyval_long_inputs_in_blocks_equal_the_row_by_row_horner(n, k):
    """Long inputs (block by block, axis by axis) give the short inputs' values bit for
    bit: the same Horner steps from zero, NaN, inf and the sign of zero included."""
    rng = np.random.default_rng(n + k)
    dT = rng.uniform(-30, 30, n)
    dT[[5, 7, 9]] = np.nan, np.inf, -0.0
    c = rng.normal(size=(3, k))
    c[1, 0], c[2] = -0.0, 0.0
    with np.errstate(invalid="ignore"):             # inf · 0
        want = np.concatenate([polyval(c, dT[a:a + 1000]) for a in range(0, n, 1000)])
        got = polyval(c, dT)
    assert np.array_equal(got, want, equal_nan=True) and got.flags.c_contiguous
    assert np.array_equal(np.signbit(got), np.signbit(want))


def _ref_runs(mask):
    d = np.diff(np.concatenate([[0], np.asarray(mask, np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist()))


@pytest.mark.parametrize("seed", range(6))
def test_run_helpers_equal_the_plain_loops(seed):
    """runs / run_edges / split_runs / unique_labels give what the
    plain numpy code they replaced gives."""
    from thermocal.models import unique_labels
    from thermocal.models.segmentation import run_edges, split_runs

    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 3000))
    mask = np.repeat(rng.random(n // 7 + 1) < 0.6, 7)[:n]
    assert runs(mask) == _ref_runs(mask)
    s, e = run_edges(mask)
    assert list(zip(s.tolist(), e.tolist())) == _ref_runs(mask)
    lo, hi = split_runs(s, e, 5)
    want = [np.linspace(a, b, max(1, int(np.ceil((b - a) / 5))) + 1) for a, b in zip(s, e)]
    assert np.array_equal(lo, np.concatenate([w[:-1] for w in want] or [np.zeros(0)]))
    assert np.array_equal(hi, np.concatenate([w[1:] for w in want] or [np.zeros(0)]))
    ids = np.array(["U7"] * n, dtype=object)
    assert list(unique_labels(ids)) == ["U7"]
    ids[n // 2] = "U8" if n > 1 else "U7"
    assert list(unique_labels(ids)) == list(dict.fromkeys(ids))


def _ref_static_means(m, T, acc, mask, max_run, trim):
    """The per-run means as written before batching (one packed copy of every sample)."""
    import math
    runs_ = []
    for s, e in _ref_runs(mask):
        if e - s > 2 * trim + 2:
            s, e = s + trim, e - trim
        if e - s < 2:
            continue
        k = max(1, int(math.ceil((e - s) / max_run)))
        edges = np.linspace(s, e, k + 1).round().astype(int)
        runs_ += [(edges[i], edges[i + 1]) for i in range(k) if edges[i + 1] - edges[i] >= 2]
    starts = np.array([r[0] for r in runs_])
    stops = np.array([r[1] for r in runs_])
    lens = stops - starts
    offs = np.concatenate([[0], np.cumsum(lens)[:-1]])
    sel = np.repeat(starts - offs, lens) + np.arange(int(lens.sum()))
    seg_id = np.repeat(np.arange(len(runs_)), lens)
    good = mask[sel]
    m = np.where(good[:, None], m[sel], 0.0)
    T = np.where(good, T[sel], 0.0)
    acc = np.where(good[:, None], acc[sel], 0.0)

    def seg_mean(x, wt):
        cnt = np.maximum(np.add.reduceat(wt, offs, axis=0), 1e-300)
        xw = x * (wt if x.ndim == 1 else wt[:, None])
        return np.add.reduceat(xw, offs, axis=0) / (cnt if x.ndim == 1 else cnt[:, None])

    wt = good.astype(float)
    mm = seg_mean(m, wt)
    d = m - mm[seg_id]
    dev = np.sqrt(np.einsum("ij,ij->i", d, d))
    spikes = dev > 6.0 * (1.4826 * np.median(dev) + 1e-12)
    if spikes.sum():
        wt = wt * ~spikes
        mm = seg_mean(m, wt)
    var = seg_mean(m * m, wt) - mm * mm
    noise = float(np.sqrt(np.median(np.clip(var, 0, None).mean(axis=1))))
    return mm, seg_mean(T, wt), seg_mean(acc, wt), noise, int(spikes.sum())


@pytest.mark.parametrize("case", ["clean", "spikes", "nan rows", "nan rows in the mask"])
def test_mag_static_means_equal_the_packed_copy(case):
    """The run means as the plain numpy code made them; masked rows with a value that is
    not finite (magnetometer, temperature, accelerometer) are left out of the runs, and
    the magnetometer's column extremes are those of its finite rows."""
    from thermocal.models.magnetic import _static_means, _usable_rows

    rng = np.random.default_rng(3)
    n = 20000
    mask = np.repeat(rng.random(n // 250) < 0.7, 250)
    m = rng.normal(size=(n, 3)) + 40.0
    T = rng.normal(size=n) + 20.0
    acc = rng.normal(size=(n, 3))
    if case == "spikes":
        m[rng.integers(0, n, 40)] += 50.0
    given = mask
    if case.startswith("nan rows"):
        m[rng.integers(0, n, 30), 0] = np.nan
        T[rng.integers(0, n, 10)] = np.inf
        acc[rng.integers(0, n, 10), 2] = np.nan
        mask = mask & np.isfinite(m).all(axis=1) & np.isfinite(T) & np.isfinite(acc).all(axis=1)
        if case == "nan rows":
            given = mask                   # the finite rows only: the same runs
    want = _ref_static_means(m, T, acc, mask, 100, 1)
    got = _static_means(m, T, acc, given, max_run=100, trim=1)
    for g, w in zip(got[:5], want):
        assert np.array_equal(g, w)
    assert got[5][0] == _usable_rows(m, None, None)[1][0]
    for g, w in zip(got[5][1:], _usable_rows(m, None, None)[1][1:]):
        assert np.array_equal(g, w)
    if case == "spikes":
        assert want[4] > 0


def _ref_detect_quantum(temp_c, min_quantum_c=0.05):
    T = np.asarray(temp_c, float)
    T = T[np.isfinite(T)]
    if T.size < 10:
        return 0.0
    steps = np.abs(np.diff(T))
    steps = steps[steps > 1e-9]
    if steps.size == 0:
        return 0.0
    q = float(np.min(steps))
    if q < min_quantum_c:
        return 0.0
    frac = np.abs(T / q - np.round(T / q))
    if np.max(frac) > 0.01 or np.unique(np.round(T / q)).size > T.size / 5:
        return 0.0
    return round(q, 6)


@pytest.mark.parametrize("case", ["whole degrees", "0.25 grid", "fine", "nan", "constant",
                                  "many levels", "off grid", "long"])
def test_detect_quantum_blockwise_equals_the_plain_version(case):
    from thermocal.models import thermal

    rng = np.random.default_rng(5)
    n = 700_000 if case == "long" else 5000
    T = 20 + np.cumsum(rng.normal(scale=0.05, size=n))
    T = {"whole degrees": np.round(T), "0.25 grid": np.round(T * 4) / 4, "fine": T,
         "nan": np.where(rng.random(n) < 0.01, np.nan, np.round(T)),
         "constant": np.full(n, 21.0), "many levels": np.round(np.linspace(-50, 150, n), 1),
         "off grid": np.round(T) + np.where(rng.random(n) < 0.001, 0.3, 0.0),
         "long": np.round(T * 16) / 16}[case]
    assert thermal.detect_quantum(T) == _ref_detect_quantum(T)


def test_jsonable_lists_of_floats_as_before():
    """``jsonable``'s quick path for lists of finite Python floats gives what the
    element-by-element conversion gives; anything else (NaN, inf, an overflowing sum,
    numpy floats, bools, ints, nested lists) still goes element by element."""
    import math

    from thermocal.models import jsonable

    def slow(x):
        if isinstance(x, (list, tuple)):
            return [slow(v) for v in x]
        if isinstance(x, (bool, np.bool_)):
            return bool(x)
        if isinstance(x, np.integer):
            return int(x)
        if isinstance(x, (float, np.floating)):
            return float(x) if math.isfinite(float(x)) else None
        return x

    cases = [[1.5, -2.0, 3e-300], [1.0, float("nan")], [float("inf"), 1.0],
             [1e308, 1e308], [np.float64(2.5), 1.0], [True, 1.0], [1, 2.0], (0.5, 0.25),
             [[1.0, 2.0], [3.0, float("-inf")]], [], [-0.0, 0.0]]
    for c in cases:
        got = jsonable(c)
        assert got == slow(c) and [type(v) for v in got] == [type(v) for v in slow(c)], c
        assert got is not c
    assert math.copysign(1.0, jsonable([-0.0, 1.0])[0]) == -1.0
