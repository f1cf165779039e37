"""The rooms' import rules (docs/architecture.md), checked on every module's imports.

Each module is parsed with ``ast``; every ``import`` / ``from … import`` anywhere in
it (module level or inside a function) counts.  A failure names the module, the
line and the rule it breaks.
"""
import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ROOMS = ("acquisition", "models", "pipeline", "reports")
# pipeline modules allowed to import the simulated rig: the one place that reads
# simulator truth, and the CLI's simulate / demo / study / --simulate / --virtual paths
PIPELINE_SIM_USERS = {"thermocal.pipeline.truth", "thermocal.pipeline.commands",
                      "thermocal.pipeline.demo", "thermocal.pipeline.study",
                      "thermocal.pipeline.acquire", "thermocal.pipeline.sweep_cli"}
MODEL_FITTING = ("thermocal.models.magnetic", "thermocal.models.thermal",
                 "thermocal.models.accel", "thermocal.models.calibration",
                 "thermocal.models.segmentation")


def _modules():
    for room in ROOMS:
        for path in sorted((REPO / room).rglob("*.py")):
            rel = path.relative_to(REPO).with_suffix("")
            parts = ["thermocal", *rel.parts]
            is_pkg = parts[-1] == "__init__"
            if is_pkg:
                parts = parts[:-1]
            yield ".".join(parts), is_pkg, path


def _imports(name: str, is_pkg: bool, path: Path):
    """(absolute module imported, line, at module level) for every import in the file."""
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    package = name if is_pkg else name.rpartition(".")[0]
    top = {id(n) for n in tree.body}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, node.lineno, id(node) in top
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            yield mod, node.lineno, id(node) in top
            for a in node.names:            # `from . import x` may import submodule x
                yield f"{mod}.{a.name}", node.lineno, id(node) in top


ALL = [(n, p, path) for n, p, path in _modules()]


def _inside(mod: str, prefix: str) -> bool:
    return mod == prefix or mod.startswith(prefix + ".")


def _rule_breaks(name: str, mod: str) -> str | None:
    if not _inside(mod, "thermocal") or mod == "thermocal.__version__":
        return None
    if name == "thermocal.models.constants":
        return "models/constants.py is the bottom of the graph: it imports nothing of thermocal"
    if _inside(name, "thermocal.models"):
        if not _inside(mod, "thermocal.models"):
            return "models/ imports only models/ (pure numerics)"
    elif _inside(name, "thermocal.acquisition.sim"):
        if any(_inside(mod, f"thermocal.{r}") for r in ("pipeline", "reports")):
            return "the simulated rig never imports pipeline/ or reports/"
    elif _inside(name, "thermocal.acquisition"):
        if _inside(mod, "thermocal.acquisition.sim"):
            return "real acquisition code never imports the simulated rig (acquisition/sim/)"
        if any(_inside(mod, f"thermocal.{r}") for r in ("pipeline", "reports")):
            return "acquisition/ never imports pipeline/ or reports/"
    elif _inside(name, "thermocal.reports"):
        if _inside(mod, "thermocal.pipeline"):
            return "reports/ render saved results: they never import pipeline/"
        if any(_inside(mod, m) for m in MODEL_FITTING) or _inside(mod, "thermocal.acquisition.sim"):
            return "reports/ compute nothing: no model fitting, no simulator"
    elif _inside(name, "thermocal.pipeline"):
        if _inside(mod, "thermocal.acquisition.sim") and name not in PIPELINE_SIM_USERS:
            return ("only pipeline/truth.py and the CLI's simulated paths import the simulated "
                    "rig; read simulator truth through thermocal.pipeline.truth")
    return None


def test_the_module_list_is_complete():
    names = {n for n, _, _ in ALL}
    assert {"thermocal.models.constants", "thermocal.acquisition.recorder",
            "thermocal.acquisition.sim.virtual_rig", "thermocal.pipeline.cli",
            "thermocal.reports.unit_report"} <= names


@pytest.mark.parametrize("name,is_pkg,path", ALL, ids=[n for n, _, _ in ALL])
def test_imports_follow_the_rooms(name, is_pkg, path):
    breaks = [f"{path.relative_to(REPO)}:{line}: imports {mod}: {why}"
              for mod, line, _ in _imports(name, is_pkg, path)
              for why in [_rule_breaks(name, mod)] if why]
    assert not breaks, "\n".join(breaks)


@pytest.mark.parametrize("name,is_pkg,path", ALL, ids=[n for n, _, _ in ALL])
def test_no_module_level_posix_only_imports(name, is_pkg, path):
    """fcntl/termios/pwd at module level stop the CLI from starting on Windows."""
    bad = [f"{path.relative_to(REPO)}:{line}: module-level import {mod}"
           for mod, line, top in _imports(name, is_pkg, path)
           if top and mod.split(".")[0] in ("fcntl", "termios", "pwd", "grp", "resource")]
    assert not bad, "\n".join(bad)


def test_the_checker_sees_a_broken_rule(tmp_path):
    """The rules are not vacuous: a recorder importing the simulator is caught."""
    f = tmp_path / "recorder.py"
    f.write_text("def f():\n    from .sim.can_node import start_virtual_units\n")
    found = [(m, _rule_breaks("thermocal.acquisition.recorder", m))
             for m, _, _ in _imports("thermocal.acquisition.recorder", False, f)]
    assert any(why and "simulated rig" in why for _, why in found)
    g = tmp_path / "unit_report.py"
    g.write_text("from thermocal.models.magnetic import fit_magnetic\nimport fcntl\n")
    found = [(_rule_breaks("thermocal.reports.unit_report", m), top)
             for m, _, top in _imports("thermocal.reports.unit_report", False, g)]
    assert any(w and "compute nothing" in w for w, _ in found)


HEAVY = ("numpy", "pandas", "scipy", "matplotlib", "pyarrow", "can", "cantools", "pymodbus")


def _commands():
    import argparse

    from thermocal.pipeline.cli import build_parser

    for action in build_parser()._actions:
        if isinstance(action, argparse._SubParsersAction):
            return sorted(action.choices)
    return []


def test_cli_help_imports_nothing_heavy():
    """`thermocal --help` and `thermocal CMD --help` load no numpy/pandas/scipy and no
    command implementation (their time: bench/bench_cli.py)."""
    import subprocess
    import sys

    code = ("import sys\nfrom thermocal.pipeline.cli import main\n"
            "for argv in [['--help']] + [[c, '--help'] for c in sys.argv[1:]]:\n"
            "    try:\n        main(argv)\n    except SystemExit:\n        pass\n"
            f"heavy = sorted(m for m in {HEAVY!r} if m in sys.modules)\n"
            "impl = sorted(m for m in sys.modules if m.startswith('thermocal.') and m not in "
            "ALLOWED)\nprint('HEAVY', heavy, impl, file=sys.stderr)\n")
    allowed = ["thermocal", "thermocal.pipeline", "thermocal.pipeline.cli",
               "thermocal.pipeline.parsers", "thermocal.pipeline.sweep_cli",
               "thermocal.pipeline.acquire", "thermocal.pipeline.report_cli",
               "thermocal.pipeline.process"]       # BLAS threads, allocator (imports os)
    code = f"ALLOWED = {allowed!r}\n" + code
    proc = subprocess.run([sys.executable, "-c", code, *_commands()], capture_output=True,
                          text=True, timeout=120)
    line = [x for x in proc.stderr.splitlines() if x.startswith("HEAVY")][-1]
    assert line == "HEAVY [] []", line


def test_lazy_commands_name_real_functions():
    """Every lazily imported command resolves to a function of its module."""
    import argparse
    import importlib

    from thermocal.pipeline.cli import build_parser

    def funcs(parser):
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for sp in action.choices.values():
                    f = sp.get_default("func")
                    if f is not None:
                        yield f
                    yield from funcs(sp)

    targets = [f.target for f in funcs(build_parser()) if hasattr(f, "target")]
    assert len(targets) >= 10
    for t in targets:
        module, _, name = t.partition(":")
        assert callable(getattr(importlib.import_module(module), name)), t


def test_reading_commands_do_not_load_the_loop_compiler():
    """numba (models/compiled.py) is loaded by the fitting modules only: the fleet store,
    the reports and the models' package itself start without it (fleet show ≤ 0.5 s)."""
    import subprocess
    import sys

    code = ("import sys\nimport thermocal.models, thermocal.pipeline.fleet, "
            "thermocal.pipeline.cli, thermocal.reports\n"
            "print('numba' in sys.modules, 'thermocal.models.compiled' in sys.modules)\n"
            "import thermocal.models.compiled\nprint('numba' in sys.modules)\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert proc.stdout.split() == ["False", "False", "True"], proc.stderr
