"""User-level acceptance checks: CLI error messages and output files (fast)."""
from __future__ import annotations

import os
import re
import stat

import pytest

from thermocal.pipeline.cli import main
from thermocal.pipeline.config import load_params

GOOD = (
    "fit: {t_ref_c: 25.0, drop_nan: false}\n"
    "thermal: {orders: [1, 2, 3], limits: {residual_rms: 5.0e-4}}\n"
    "mag: {method: auto, outlier_sigma: 4.0, limits: {field_min_ut: 15}}\n"
    "tables: {grid_step_c: 1.0, interp_tolerance: {gyro: 1.0e-5}}\n"
    "acceptance: {min_temp_span_c: 20.0, require_model_qc: true}\n"
    "report: {pdf: false}\nfleet: {partition: date, batch: ''}\n"
    "parallel: {workers: auto, scheduler: null}\n"
)


def test_repo_params_and_good_settings_load(tmp_path):
    from pathlib import Path
    load_params(Path(__file__).resolve().parents[1] / "params.yaml")
    p = tmp_path / "params.yaml"
    p.write_text(GOOD)
    assert load_params(p)["mag"]["outlier_sigma"] == 4.0


@pytest.mark.parametrize("text, named", [
    ("mag: {outlier_sigm: 4.0}\n", "'mag.outlier_sigm'"),
    ("thermal: {selecton: cv}\n", "'thermal.selecton'"),
    ("segmentation: {window: 0.5}\n", "'segmentation.window'"),
    ("accel: {prior_sigma: 1}\n", "'accel.prior_sigma'"),
    ("fit: {drop_nans: true}\n", "'fit.drop_nans'"),
    ("tables: {grid_step: 1}\n", "'tables.grid_step'"),
    ("acceptance: {heading_rms_max: 1}\n", "'acceptance.heading_rms_max'"),
    ("magg: {method: auto}\n", "'magg'"),
    ("thermal: {limits: {residual_rmss: 1.0}}\n", "'thermal.limits.residual_rmss'"),
    ("thermal: {t_ref_c: 20}\n", "'thermal.t_ref_c'"),
    ("fit: {t_ref_c: abc}\n", "'fit.t_ref_c'"),
    ("thermal: {orders: three}\n", "'thermal.orders'"),
    ("thermal: {limits: {residual_rms: big}}\n", "'thermal.limits.residual_rms'"),
    ("mag: {max_points: lots}\n", "'mag.max_points'"),
    ("tables: {grid_step_c: fine}\n", "'tables.grid_step_c'"),
])
def test_params_typo_or_wrong_type_names_the_setting(tmp_path, capsys, text, named):
    p = tmp_path / "params.yaml"
    p.write_text(text)
    with pytest.raises(ValueError, match=named.replace(".", r"\.")):
        load_params(p)
    # through the CLI: one 'error:' line, exit 2, no traceback/internal error
    assert main(["fit", str(tmp_path / "none.parquet"), "-o", str(tmp_path / "c.json"),
                 "--params", str(p)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and named in err and "internal error" not in err
    assert len(err.strip().splitlines()) == 1


def test_outputs_get_the_usual_file_mode_not_0600(tmp_path):
    from thermocal.acquisition.samples import write_json_atomic
    mask = os.umask(0o022)
    os.umask(mask)
    out = tmp_path / "x.json"
    write_json_atomic(out, {"a": 1})
    assert stat.S_IMODE(out.stat().st_mode) == 0o666 & ~mask


def _all_parsers(parser):
    import argparse
    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sp in action.choices.values():
                yield from _all_parsers(sp)


def test_help_never_contradicts_its_own_default_text():
    from thermocal.pipeline.cli import build_parser
    for p in _all_parsers(build_parser()):
        text = " ".join(p.format_help().split())
        assert "(default: None)" not in text, p.prog
        assert not re.search(r"\([^()]*default[^()]*\) \(default:", text), p.prog


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "internal error" not in err, err
    assert len(err.strip().splitlines()) == 1, err
    return err


def test_output_errors_name_the_file_asked_for_not_a_temp_name(tmp_path, capsys):
    from thermocal.acquisition.samples import write_json_atomic
    (tmp_path / "afile").write_text("x")
    with pytest.raises(OSError) as exc:
        write_json_atomic(tmp_path / "afile" / "c.json", {})
    assert exc.value.filename == str(tmp_path / "afile" / "c.json")
    with pytest.raises(IsADirectoryError) as exc:
        write_json_atomic(tmp_path, {})
    assert exc.value.filename == str(tmp_path)
    assert list(tmp_path.glob(".*.tmp")) == []
    assert main(["simulate", "-o", str(tmp_path / "afile"), "--units", "1",
                 "--duration", "5"]) == 2
    err = _one_error_line(capsys)
    assert f"error: {tmp_path / 'afile'}" in err and "is a file, not a folder" in err
    assert "[Errno" not in err and ".tmp" not in err


@pytest.mark.skipif(os.geteuid() == 0, reason="root can write read-only folders")
def test_unwritable_output_folder(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    rec = tmp_path / "r.csv"
    rec.write_text("time_s,unit_id,gyro_x,gyro_y,gyro_z\n0,U,0,0,0\n")
    try:
        from thermocal.acquisition.samples import write_json_atomic
        with pytest.raises(PermissionError) as exc:
            write_json_atomic(ro / "c.json", {})
        assert exc.value.filename == str(ro / "c.json")
    finally:
        ro.chmod(0o755)


def test_samples_path_is_a_folder(tmp_path, capsys):
    assert main(["fit", str(tmp_path), "-o", str(tmp_path / "c.json")]) == 2
    assert "is a folder; pass the samples files" in _one_error_line(capsys)


def test_simulated_units_that_finished_are_not_flagged_silent(tmp_path, capsys):
    rig = tmp_path / "rig.yaml"
    rig.write_text(f"interface: virtual\nchannel: qa-{os.getpid()}\nunits: {{0: Q1}}\n"
                   "simulate: {units: 1, duration_s: 2, speed: 20}\n")
    out = tmp_path / "acq"
    assert main(["acquire", "--rig", str(rig), "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "Q1" in text and "SILENT" not in text
    events = (out / "events.jsonl").read_text()
    assert '"silent"' not in events


def test_ingest_refuses_a_samples_csv_as_a_can_log(tmp_path, capsys):
    rec = tmp_path / "samples.csv"
    rec.write_text("time_s,unit_id,gyro_x,gyro_y,gyro_z\n0,U,0,0,0\n")
    assert main(["ingest", str(rec), "-o", str(tmp_path / "ing")]) == 2
    assert "is a samples table" in _one_error_line(capsys)
    other = tmp_path / "other.csv"
    other.write_text("a,b\n1,2\n")
    assert main(["ingest", str(other), "-o", str(tmp_path / "ing")]) == 2
    assert "not a python-can CSV log" in _one_error_line(capsys)


def test_chamber_sim_on_a_busy_port_is_a_clean_error():
    import socket
    from thermocal.acquisition.sim.chamber_sim import ChamberSimServer
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        sim = ChamberSimServer("generic", host="127.0.0.1", port=port)
        try:
            with pytest.raises(OSError, match=f"127.0.0.1:{port}: cannot listen.*--port"):
                sim.start()
        finally:
            sim.close()


def test_debug_and_verbose_accepted_after_the_command(tmp_path, capsys):
    from thermocal.acquisition.samples import SampleError
    missing = str(tmp_path / "none.parquet")
    assert main(["fit", missing, "-o", str(tmp_path / "c.json"), "-v"]) == 2
    assert "file not found" in _one_error_line(capsys)
    with pytest.raises(SampleError):        # --debug re-raises, wherever it is given
        main(["fit", missing, "-o", str(tmp_path / "c.json"), "--debug"])


def test_apply_with_arguments_swapped_says_so(tmp_path, capsys):
    rec = tmp_path / "r.parquet"
    rec.write_bytes(b"PAR1")
    assert main(["apply", str(rec), str(tmp_path / "cal.json"), "-o", str(tmp_path / "o.parquet")]) == 2
    assert "check the order of the arguments" in _one_error_line(capsys)


def test_nan_hint_names_the_pipeline_setting_too(tmp_path, capsys):
    raw = tmp_path / "raw" / "U1"
    raw.mkdir(parents=True)
    (raw / "r.csv").write_text("time_s,unit_id,gyro_x,gyro_y,gyro_z\n0,U1,0,,0\n1,U1,0,0,0\n")
    p = tmp_path / "params.yaml"
    p.write_text("fit: {drop_nan: true}\n")
    from thermocal.acquisition.samples import SampleError, read_samples
    with pytest.raises(SampleError, match=r"--drop-nan \(fit\.drop_nan: true in params\.yaml"):
        read_samples(raw / "r.csv")
    assert len(read_samples(raw / "r.csv", drop_nan=True)) == 1


def test_samples_output_named_csv_is_refused_not_parquet_in_disguise(tmp_path):
    import pandas as pd
    from thermocal.acquisition.samples import SampleError, write_samples
    df = pd.DataFrame({"time_s": [0.0, 1.0], "unit_id": ["U", "U"]})
    with pytest.raises(SampleError, match=r"written as Parquet; name the output o\.parquet"):
        write_samples(df, tmp_path / "o.csv")
    assert not (tmp_path / "o.csv").exists()
    write_samples(df, tmp_path / "o.parquet")


def test_incomplete_calibration_names_the_missing_key_once_quoted(tmp_path, capsys):
    cal = tmp_path / "c.json"
    cal.write_text('{"format": "thermocal.calibration", "version": 1}')
    assert main(["export", str(cal), "-o", str(tmp_path / "e")]) == 2
    err = _one_error_line(capsys)
    assert "unit_id is missing" in err and err.count("unit_id") == 1 and "''" not in err


@pytest.mark.parametrize("text, named", [
    ("steps:\n  - {setpoint_c: abc, soak_s: 10}\n", "step 1: setpoint_c must be a number"),
    ("steps:\n  - {setpoint_c: 30, soak_s: long}\n", "step 1: soak_s must be a number"),
    ("stability: {pv_tolerance_c: tight}\nsteps:\n  - {setpoint_c: 30}\n",
     "stability.pv_tolerance_c must be a number"),
    ("poll_s: often\nsteps:\n  - {setpoint_c: 30}\n", "poll_s must be a number"),
])
def test_sweep_profile_wrong_type_names_the_setting(tmp_path, text, named):
    from thermocal.acquisition.sweep import Profile
    p = tmp_path / "p.yaml"
    p.write_text(text)
    with pytest.raises(ValueError, match=named):
        Profile.load(p)


@pytest.mark.parametrize("text, named", [
    ("units: [U1]\nchamber: {port: abc}\n", "chamber: setting 'port' must be a number"),
    ("units: [U1]\nsafety: {safe_setpoint_c: warm}\n",
     "safety: setting 'safe_setpoint_c' must be a number"),
    ("units: [U1]\nsafety: {safe_stop: 3}\n", "setting 'safe_stop' must be true or false"),
    ("units:\n  - {id: U1, rated_temp_c: [-40, hot]}\n", r"rated_temp_c must be \[low, high\]"),
])
def test_sweep_rig_wrong_type_names_the_setting(tmp_path, text, named):
    from thermocal.acquisition.sweep import Rig
    p = tmp_path / "rig.yaml"
    p.write_text(text)
    with pytest.raises(ValueError, match=named):
        Rig.load(p)


def test_ctrl_c_during_parallel_units_stops_promptly(tmp_path):
    """SIGINT reaches the parent and its worker processes; the pool must not hang: the
    units would sleep 6 x 600 s on 2 workers, the run ends at the Ctrl-C (the 120 s
    timeout is a safety net, not a threshold)."""
    import subprocess
    import sys
    from pathlib import Path
    code = (
        "import os, signal, threading, time\n"
        # a shell's background job inherits SIGINT ignored: Python then installs no
        # KeyboardInterrupt handler (the test is about the pool, not the shell)
        "signal.signal(signal.SIGINT, signal.default_int_handler)\n"
        "from thermocal.pipeline.parallel import run_units\n"
        "threading.Timer(1.0, lambda: os.killpg(0, signal.SIGINT)).start()\n"
        "try:\n"
        "    run_units(time.sleep, [600] * 6, workers=2)\n"
        "except KeyboardInterrupt:\n"
        "    print('interrupted')\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120, cwd=Path(__file__).resolve().parents[1],
                          start_new_session=True)
    assert "interrupted" in proc.stdout, proc.stderr


def test_fleet_show_and_export_of_a_missing_store_are_errors(tmp_path, capsys):
    missing = str(tmp_path / "nostore")
    assert main(["fleet", "show", missing]) == 2
    assert "fleet store not found" in _one_error_line(capsys)
    assert main(["fleet", "export", missing, "-o", str(tmp_path / "f.csv")]) == 2
    assert "fleet store not found" in _one_error_line(capsys)
    assert not (tmp_path / "f.csv").exists()


@pytest.mark.parametrize("opts, named", [(["--units", "0"], "--units 0"),
                                         (["--rate", "0"], "--rate 0: must be > 0"),
                                         (["--duration", "-5"], "--duration -5: must be > 0")])
def test_simulate_rejects_nonsense_counts_and_rates(tmp_path, capsys, opts, named):
    assert main(["simulate", "-o", str(tmp_path / "s"), *opts]) == 2
    assert named in _one_error_line(capsys)
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize("step", [0.0, -1.0])
def test_table_grid_step_must_be_positive(tmp_path, step):
    from thermocal.pipeline.exports import export_unit
    with pytest.raises(ValueError, match="grid_step_c .* must be > 0"):
        export_unit(object(), tmp_path / "e", {"tables": {"grid_step_c": step}})
    assert not (tmp_path / "e").exists()
