"""Every command has --help; unknown input gives one clean error line."""
import argparse
import subprocess
import sys

import pytest

from thermocal.pipeline.cli import build_parser, main


def _commands():
    parser = build_parser()
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return sorted(action.choices)
    return []


def test_core_commands_present():
    cmds = set(_commands())
    assert {"simulate", "fit", "apply", "demo"} <= cmds


@pytest.mark.parametrize("cmd", _commands())
def test_help(cmd, capsys):
    with pytest.raises(SystemExit) as exc:
        main([cmd, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: thermocal " + cmd)


def test_console_script_runs_without_traceback(tmp_path):
    exe = [sys.executable, "-m", "thermocal.pipeline.cli"]
    proc = subprocess.run(exe + ["fit", str(tmp_path / "nope.parquet"), "-o",
                                 str(tmp_path / "c.json")], capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip().startswith("error: ") and "Traceback" not in proc.stderr
    assert proc.stderr.count("\n") == 1


def test_fit_checks_the_output_before_fitting(tmp_path, monkeypatch, capsys):
    import thermocal.pipeline.commands as commands

    def no_fit(*a, **k):
        raise AssertionError("the fit ran although the output cannot be written")

    monkeypatch.setattr(commands, "fit_files", no_fit)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    code = main(["fit", str(tmp_path / "s.parquet"), "-o", str(blocker / "cal.json")])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("error: ") and "cal.json" in err
    assert list(tmp_path.iterdir()) == [blocker]


def test_blas_runs_one_thread_unless_the_user_says_otherwise(tmp_path, monkeypatch, capsys):
    """A multi-threaded BLAS spun its threads on the many small (n,3) products (export of
    one unit 1.28 s CPU, 0.90 s with one thread); a user's own setting is kept."""
    from thermocal.pipeline.process import BLAS_THREAD_VARIABLES

    for var in BLAS_THREAD_VARIABLES:
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("MKL_NUM_THREADS", "4")
    assert main(["fit", str(tmp_path / "nope.parquet"), "-o", str(tmp_path / "c.json")]) == 2
    import os
    assert os.environ["OPENBLAS_NUM_THREADS"] == "1" and os.environ["OMP_NUM_THREADS"] == "1"
    assert os.environ["MKL_NUM_THREADS"] == "4"


def test_pool_workers_set_every_blas_variable_the_cli_sets():
    """The pool's worker initializer set OPENBLAS/OMP only, the CLI MKL too: one list of
    variables (thermocal.pipeline.process) for both; a worker runs one thread whatever the
    parent's setting (one process per core)."""
    from thermocal.pipeline.process import BLAS_THREAD_VARIABLES

    code = ("import os\n"
            "from thermocal.pipeline.parallel import _worker_init\n"
            "_worker_init()\n"
            f"print(','.join(os.environ[v] for v in {BLAS_THREAD_VARIABLES!r}))\n")
    env = {k: v for k, v in __import__("os").environ.items() if k not in BLAS_THREAD_VARIABLES}
    env["MKL_NUM_THREADS"] = "4"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == ",".join("1" for _ in BLAS_THREAD_VARIABLES)
    assert "MKL_NUM_THREADS" in BLAS_THREAD_VARIABLES
