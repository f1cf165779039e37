"""Every command has --help; unknown input gives one clean error line."""
import argparse
import subprocess
import sys

import pytest

from pipeline.cli import build_parser, main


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
    exe = [sys.executable, "-m", "pipeline.cli"]
    proc = subprocess.run(exe + ["fit", str(tmp_path / "nope.parquet"), "-o",
                                 str(tmp_path / "c.json")], capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip().startswith("error: ") and "Traceback" not in proc.stderr
    assert proc.stderr.count("\n") == 1
