"""The samples contract's checks in fewer passes (issue 14) decide as the numpy code did."""
import numpy as np
import pytest

from thermocal.acquisition.samples import SampleError, validate_samples
from thermocal.models.contract import norm_counts


def _numpy_counts(a, lo, hi):
    """What validate_samples computed before: |a| column by column, then two counts."""
    norm = np.zeros(len(a))
    for c in range(3):
        x = a[:, c]
        norm += x * x
    np.sqrt(norm, out=norm)
    return int(np.count_nonzero(norm <= lo)), int(np.count_nonzero(norm >= hi))


def test_norm_counts_equal_numpy_at_and_around_the_limits():
    rng = np.random.default_rng(7)
    rows = [rng.normal(0, 8, (5000, 3)), np.zeros((3, 3)), np.full((2, 3), -1e-300)]
    for r in (5.0, 20.0):                 # norms exactly at, one ulp under and over a limit
        for v in (r, np.nextafter(r, 0), np.nextafter(r, 40)):
            rows.append(np.array([[v, 0, 0], [0, -v, 0], [0, 0, v]]))
            u = rng.normal(size=(200, 3))
            rows.append(u / np.linalg.norm(u, axis=1, keepdims=True) * v)
    a = np.ascontiguousarray(np.vstack(rows))
    assert norm_counts(a, 5.0, 20.0) == _numpy_counts(a, 5.0, 20.0)
    for part in rows:
        part = np.ascontiguousarray(part)
        assert norm_counts(part, 5.0, 20.0) == _numpy_counts(part, 5.0, 20.0)
    # a frame's separate columns (CSV, joined recordings): counted column by column
    cols = [np.ascontiguousarray(a[:, j]) for j in range(3)]
    assert norm_counts(cols, 5.0, 20.0) == _numpy_counts(a, 5.0, 20.0)
    assert norm_counts(np.asfortranarray(a), 5.0, 20.0) == _numpy_counts(a, 5.0, 20.0)


def _frame(n=400, accel=9.81, dt=0.02):
    import pandas as pd

    rng = np.random.default_rng(1)
    up = rng.normal(size=(n, 3))
    up /= np.linalg.norm(up, axis=1, keepdims=True)
    df = pd.DataFrame({"time_s": np.arange(n) * dt, "unit_id": "U1",
                       "temp_c": np.linspace(-10, 60, n)})
    for i, c in enumerate("xyz"):
        df[f"accel_{c}"] = up[:, i] * accel
        df[f"gyro_{c}"] = rng.normal(0, 0.01, n)
    return df


@pytest.mark.parametrize("accel, said", [(9.81, None), (1.0, "look like g"),
                                         (30.0, "median |a| = 30"), (4.0, "median |a| = 4")])
def test_accelerometer_unit_decided_as_before(accel, said):
    df = _frame(accel=accel)
    if said is None:
        validate_samples(df, "f")
    else:
        with pytest.raises(SampleError, match=said.replace("|", r"\|")):
            validate_samples(df, "f")


@pytest.mark.parametrize("dt, said", [(0.02, None), (200.0, "milliseconds"),
                                      (1e-5, "above 10000 Hz")])
def test_sample_rate_checked_by_the_median_step_when_the_extremes_leave_doubt(dt, said):
    df = _frame(dt=dt)
    if said is None:
        validate_samples(df, "f")
    else:
        with pytest.raises(SampleError, match=said):
            validate_samples(df, "f")
    # one long pause among regular steps: the extremes are out of range, the median is not
    df = _frame()
    df.loc[200:, "time_s"] += 1000.0
    validate_samples(df, "f")


def test_unit_ids_of_a_reader_column_found_by_their_references():
    """A Parquet reader gives every row the same string object: one comparison of the
    references finds the one id; a single other row (or an equal string that is another
    object) is still seen as pandas sees it."""
    import pandas as pd

    from thermocal.models import unique_labels

    words = np.empty(2, dtype=object)
    words[:] = ["U7", "U8"]
    ids = words[np.zeros(100_000, np.intp)]
    assert list(unique_labels(ids)) == ["U7"]
    for row in (0, 50_000, 99_999):
        other = ids.copy()
        other[row] = "U8"
        assert list(unique_labels(other)) == list(pd.unique(other))
        other[row] = "".join(["U", "7"])      # equal text, another object
        assert list(unique_labels(other)) == ["U7"]
    assert list(unique_labels(ids[::3])) == ["U7"]          # a strided view


def test_sensor_columns_read_into_one_array_across_row_groups(tmp_path):
    """The reader lays a sensor's three columns out as one (n, 3) array in one pass, row
    group after row group; a column with nulls is read column by column: the same values
    as pandas reads either way."""
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    from thermocal.acquisition.samples import _read_parquet_frame
    from thermocal.models.calibration import sensor_array

    df = _frame(n=2500)
    table = pa.Table.from_pandas(df, preserve_index=False)
    path = tmp_path / "groups.parquet"
    pq.write_table(table, path, row_group_size=1000)           # three row groups
    got, _, _ = _read_parquet_frame(path)
    pd.testing.assert_frame_equal(got, pd.read_parquet(path), check_dtype=False)
    acc = sensor_array(got, ["accel_x", "accel_y", "accel_z"], copy=False)
    assert acc.flags.c_contiguous and np.shares_memory(acc, got["accel_y"].to_numpy())
    df.loc[1700, "gyro_y"] = np.nan                              # nulls: column by column
    pq.write_table(pa.Table.from_pandas(df, preserve_index=False), path, row_group_size=1000)
    got, _, _ = _read_parquet_frame(path)
    pd.testing.assert_frame_equal(got, pd.read_parquet(path), check_dtype=False)


def test_interleave_copies_the_values_as_they_are():
    """The interleave copies bits: NaN, inf and -0.0 land in their rows; only the rows
    from ``start`` are written; no rows is nothing."""
    from thermocal.models.contract import interleave

    rng = np.random.default_rng(4)
    x, y, z = (rng.normal(size=1001) for _ in range(3))
    x[7], y[8], z[9] = np.nan, np.inf, -0.0
    for col in (x, y, z):
        col.flags.writeable = False        # as the reader passes them: one signature
    out = np.full((1500, 3), 5.0)
    assert interleave(x, y, z, out, 300)[0] is False           # NaN and inf: not finite
    np.testing.assert_array_equal(out[300:1301], np.column_stack([x, y, z]))
    assert (out[:300] == 5.0).all() and (out[1301:] == 5.0).all()
    assert np.signbit(out[309, 2])
    assert interleave(x[:0], y[:0], z[:0], out, 1500) == (True, 0.0)


def test_interleave_finds_finiteness_and_peak_as_numpy_does():
    """What the reader hands the contract's checks: every value finite, and the largest
    |value| (max(x.max(), -x.min()) over the three columns) — NaN, +inf, -inf anywhere
    make the columns not finite."""
    from thermocal.models.contract import interleave

    rng = np.random.default_rng(5)
    cols = [rng.normal(0, 3, 777) for _ in range(3)]
    cols[1][400] = -41.5
    for c in cols:
        c.flags.writeable = False
    out = np.empty((777, 3))
    assert interleave(*cols, out, 0) == (True, max(max(c.max(), -c.min()) for c in cols))
    assert interleave(*cols, out, 0)[1] == 41.5
    for bad in (np.nan, np.inf, -np.inf):
        for j, i in ((0, 0), (2, 776), (1, 300)):
            c = [x.copy() for x in cols]
            c[j][i] = bad
            for x in c:
                x.flags.writeable = False
            assert interleave(*c, out, 0)[0] is False


def test_reader_facts_are_the_columns_facts(tmp_path):
    """The reader's finiteness and peak of each sensor group are those of the frame it
    returns; the contract's checks then decide as on a frame built another way (deg/s
    gyro refused, NaN rows refused or dropped)."""
    import pandas as pd

    from thermocal.acquisition.samples import _read_parquet_frame, read_samples, write_samples

    df = _frame(n=3000)
    df["gyro_y"] *= 4000.0                       # deg/s-like: the 99.9th percentile > 35
    path = write_samples(df, tmp_path / "f.parquet")
    got, _, known = _read_parquet_frame(path)
    for g in ("gyro", "accel"):
        a = got[[f"{g}_{c}" for c in "xyz"]].to_numpy()
        assert known[g] == (True, float(np.abs(a).max()))
    with pytest.raises(SampleError, match="look like deg/s") as from_file:
        read_samples(path)
    with pytest.raises(SampleError, match="look like deg/s") as from_frame:
        validate_samples(df, str(path))
    assert str(from_file.value) == str(from_frame.value)
    df = _frame(n=3000)
    df.loc[[7, 2000], "accel_z"] = np.nan
    path = write_samples(df, tmp_path / "n.parquet")
    assert _read_parquet_frame(path)[2]["accel"][0] is False
    with pytest.raises(SampleError, match="2 rows have NaN"):
        read_samples(path)
    pd.testing.assert_frame_equal(read_samples(path, drop_nan=True),
                                  validate_samples(df, "f", drop_nan=True))
