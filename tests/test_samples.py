"""The samples contract: reading, validation and clear one-line errors."""
import json

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from thermocal.acquisition.samples import (SampleError, atomic_output, read_samples, read_units,
                                 write_samples)
from thermocal.acquisition.sim.simulator import simulate_unit
from thermocal.pipeline.cli import main


@pytest.fixture()
def small(tmp_path):
    df, _ = simulate_unit({"duration_s": 60.0, "unit_id": "U1"}, seed=3)
    return df


def run_cli(argv, capsys):
    code = main(argv)
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def test_roundtrip_units_in_schema(small, tmp_path):
    path = write_samples(small, tmp_path / "a.parquet")
    back = read_samples(path)
    pd.testing.assert_frame_equal(back, small, check_dtype=False)
    units = read_units(path)
    assert units["gyro_x"] == "rad/s" and units["accel_z"] == "m/s^2" and units["mag_y"] == "uT"
    assert units["temp_c"] == "degC"
    meta = pq.read_schema(path).metadata
    assert json.loads(meta[b"thermocal.units"])["time_s"] == "s"


def test_csv_accepted(small, tmp_path):
    small.to_csv(tmp_path / "a.csv", index=False)
    back = read_samples(tmp_path / "a.csv")
    assert np.allclose(back["gyro_x"], small["gyro_x"])


def test_sensor_group_absent_is_fine_extra_columns_kept(small, tmp_path):
    df = small.drop(columns=["gyro_x", "gyro_y", "gyro_z"]).assign(extra=1.0)
    back = read_samples(write_samples(df, tmp_path / "a.parquet"))
    assert "extra" in back and "gyro_x" not in back


BAD = {
    "missing column": (lambda df: df.drop(columns=["mag_y"]), "mag_y"),
    "missing unit_id": (lambda df: df.drop(columns=["unit_id"]), "unit_id"),
    "accel in g": (lambda df: df.assign(**{c: df[c] / 9.80665 for c in
                                           ["accel_x", "accel_y", "accel_z"]}), "look like g"),
    "nan rows": (lambda df: df.assign(gyro_y=df["gyro_y"].where(df.index != 5)), "NaN"),
    "non-monotonic time": (lambda df: df.assign(time_s=df["time_s"].where(
        df.index != 10, 0.0)), "not strictly increasing at row 10"),
    "gyro in deg/s": (lambda df: df.assign(**{c: np.degrees(df[c]) for c in
                                              ["gyro_x", "gyro_y", "gyro_z"]}), "rad/s"),
    "accel not m/s²": (lambda df: df.assign(**{c: df[c] * 0.45 for c in
                                               ["accel_x", "accel_y", "accel_z"]}),
                       "not about 9.81"),
    "empty unit_id": (lambda df: df.assign(unit_id=df["unit_id"].where(df.index != 4, None)),
                      "'unit_id' is empty in 1 rows \\(first at row 4\\)"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_one_line_error(case, small, tmp_path, capsys):
    mutate, needle = BAD[case]
    path = tmp_path / "bad.parquet"
    mutate(small).to_parquet(path)
    with pytest.raises(SampleError, match=needle):
        read_samples(path)
    code, out, err = run_cli(["fit", str(path), "-o", str(tmp_path / "cal.json")], capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and str(path) in lines[0]
    assert "Traceback" not in err
    assert not (tmp_path / "cal.json").exists()


@pytest.mark.parametrize("layout", ["pandas", "row groups", "numeric unit id", "nulls",
                                    "sensor nulls", "sensor nulls, row groups"])
def test_parquet_reader_gives_what_pandas_gives(layout, small, tmp_path):
    """The column-by-column reader (dictionary text, Arrow buffers) returns the frame that
    pd.read_parquet + validation returns, whatever the file's layout."""
    import pyarrow as pa

    from thermocal.acquisition.samples import validate_samples

    df = small.assign(chamber_c=20.0)
    if layout == "numeric unit id":
        df = df.assign(unit_id=7)
    if layout == "nulls":
        df.loc[[5, 9], "chamber_c"] = np.nan
    if layout.startswith("sensor nulls"):      # a null in one of a sensor's columns
        df.loc[[5, 1500], "gyro_y"] = np.nan
    path = tmp_path / "a.parquet"
    table = pa.Table.from_pandas(df, preserve_index=False)
    pq.write_table(table, path, row_group_size=700 if layout not in ("pandas", "sensor nulls")
                   else None)
    drop = "nulls" in layout
    got = read_samples(path, drop_nan=drop)
    want = validate_samples(pd.read_parquet(path), drop_nan=drop)
    pd.testing.assert_frame_equal(got, want, check_exact=True)
    assert got["unit_id"].map(type).eq(str).all()
    assert len(got) == len(df) - (2 if drop else 0)


def test_empty_and_corrupt_files(tmp_path, small, capsys):
    empty = tmp_path / "empty.parquet"
    empty.write_bytes(b"")
    with pytest.raises(SampleError, match="empty"):
        read_samples(empty)
    good = write_samples(small, tmp_path / "good.parquet")
    corrupt = tmp_path / "corrupt.parquet"
    corrupt.write_bytes(good.read_bytes()[: len(good.read_bytes()) // 2])
    with pytest.raises(SampleError, match="corrupt"):
        read_samples(corrupt)
    empty_csv = tmp_path / "empty.csv"
    empty_csv.write_text("time_s,unit_id,gyro_x,gyro_y,gyro_z\n")
    with pytest.raises(SampleError, match="no rows"):
        read_samples(empty_csv)
    for p in (empty, corrupt, empty_csv, tmp_path / "missing.parquet"):
        code, _, err = run_cli(["fit", str(p), "-o", str(tmp_path / "c.json")], capsys)
        assert code == 2 and err.count("\n") == 1 and err.startswith("error: ")


def test_nan_rows_can_be_dropped(small, tmp_path):
    df = small.copy()
    df.loc[[3, 4], "mag_x"] = np.nan
    path = tmp_path / "n.parquet"
    df.to_parquet(path)
    assert len(read_samples(path, drop_nan=True)) == len(df) - 2


def test_atomic_output_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out.txt"
    with pytest.raises(RuntimeError):
        with atomic_output(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("boom")
    assert not target.exists()
    assert list(tmp_path.iterdir()) == []


def test_written_float_columns_are_required_and_keep_nan(small, tmp_path):
    """write_samples stores float columns as required Parquet fields (no definition levels
    to decode), a NaN as a NaN (from_pandas would make it a null); text stays optional.
    The frame read back is the frame written, NaN included, also when only a later chunk
    of write_samples_chunks has NaN; and pandas reads it as it read the nullable files."""
    from thermocal.acquisition.samples import write_samples_chunks

    df = small.assign(chamber_c=20.0)
    df.loc[[3, 700], "mag_x"] = np.nan
    df.loc[[9], "chamber_c"] = np.inf
    path = write_samples(df, tmp_path / "a.parquet")
    fields = {f.name: f for f in pq.read_schema(path)}
    assert all(not fields[c].nullable for c in df.columns if c != "unit_id")
    assert fields["unit_id"].nullable
    pq_schema = pq.ParquetFile(path).schema
    assert pq_schema.column(list(df.columns).index("mag_x")).max_definition_level == 0
    back = read_samples(path, validate=False)
    pd.testing.assert_frame_equal(back, df, check_exact=True)
    pd.testing.assert_frame_equal(pd.read_parquet(path), df, check_exact=True)
    old = tmp_path / "old.parquet"             # what the nullable writer gave
    pq.write_table(pa.Table.from_pandas(df, preserve_index=False), old)
    pd.testing.assert_frame_equal(read_samples(old, validate=False), back, check_exact=True)
    pd.testing.assert_frame_equal(read_samples(old, drop_nan=True),
                                  read_samples(path, drop_nan=True), check_exact=True)

    clean = small.copy()                        # NaN only in the second chunk
    parts = [clean.iloc[:1000], df[clean.columns].iloc[1000:]]
    parts[1].loc[[1200], "accel_z"] = np.nan
    chunked = write_samples_chunks(iter(parts), tmp_path / "c.parquet")
    want = pd.concat(parts, ignore_index=True)
    pd.testing.assert_frame_equal(read_samples(chunked, validate=False), want,
                                  check_exact=True)
    assert not any(f.nullable for f in pq.read_schema(chunked) if f.name != "unit_id")


def test_sensor_columns_read_as_views_of_one_array(small, tmp_path):
    """A sensor's three columns come back as strided views of one C-contiguous (n, 3)
    array (the fit takes it without a copy), in a file of several row groups too."""
    import pyarrow as pa

    from thermocal.models.calibration import sensor_array

    path = tmp_path / "g.parquet"
    pq.write_table(pa.Table.from_pandas(small, preserve_index=False), path, row_group_size=999)
    for p in (path, write_samples(small, tmp_path / "w.parquet")):
        back = read_samples(p)
        for cols in (["gyro_x", "gyro_y", "gyro_z"], ["accel_x", "accel_y", "accel_z"],
                     ["mag_x", "mag_y", "mag_z"]):
            a = sensor_array(back, cols, copy=False)
            assert a is not None and a.flags.c_contiguous
            np.testing.assert_array_equal(a, small[cols].to_numpy())
