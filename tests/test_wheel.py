"""The wheel: one `thermocal` package in site-packages, usable from outside the checkout.

Builds the wheel (`pip wheel --no-deps`, no network: the build uses the running
environment's setuptools), installs it with `--no-deps --no-index` into a fresh
venv whose dependencies come from this environment's site-packages (a .pth
file; that folder's own .pth files, the editable install among them, are not
run), then, from a folder outside the checkout: nothing generic at the top of
site-packages, the Python API imports from the wheel, the package data is
there, and `thermocal demo --quick --units 1` runs end to end.
"""
import os
import shutil
import subprocess
import sys
import sysconfig
import venv
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
GENERIC = {"acquisition", "models", "pipeline", "reports", "tests", "bench", "docs"}


def _run(cmd, **kw):
    proc = subprocess.run(cmd, capture_output=True, text=True, **kw)
    assert proc.returncode == 0, f"{cmd}: exit {proc.returncode}\n{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}"
    return proc


def _build_tools_missing() -> str | None:
    try:
        import setuptools
        import wheel  # noqa: F401
    except ImportError as exc:
        return f"{exc.name} is not installed"
    if int(setuptools.__version__.split(".")[0]) < 68:
        return f"setuptools {setuptools.__version__} < 68"
    return None


@pytest.fixture(scope="module")
def wheel_env(tmp_path_factory):
    missing = _build_tools_missing()
    if missing:       # an environment installed before the test extra named them
        if os.environ.get("CI") == "true":
            pytest.fail(f"cannot build the wheel offline: {missing}; pip install -e '.[test]'")
        pytest.skip(f"cannot build the wheel offline: {missing}; run make install")
    tmp = tmp_path_factory.mktemp("wheel")
    # build from a copy: setuptools builds in the source folder (build/, *.egg-info), and a
    # stale build/ there could put files into the wheel that the checkout no longer has
    src = tmp / "src"
    shutil.copytree(REPO, src, ignore=shutil.ignore_patterns(
        ".git", ".venv", "build", "*.egg-info", "__pycache__", ".pytest_cache", "demo", "out",
        "data", ".dvc"))
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
          "-w", str(tmp / "dist"), str(src)], cwd=tmp)
    whl = next((tmp / "dist").glob("thermocal-*.whl"))
    env_dir = tmp / "venv"
    venv.EnvBuilder(with_pip=False).create(env_dir)
    py = env_dir / "bin" / "python"
    site = Path(_run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"]
                     ).stdout.strip())
    (site / "thermocal-test-deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    _run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "--no-index",
          "-q", str(whl)], cwd=tmp)
    outside = tmp / "elsewhere"
    outside.mkdir()
    return {"whl": whl, "py": py, "bin": env_dir / "bin", "site": site, "cwd": outside}


def test_wheel_holds_one_package(wheel_env):
    names = zipfile.ZipFile(wheel_env["whl"]).namelist()
    tops = {n.split("/")[0] for n in names}
    assert not tops & GENERIC, tops
    assert {n for n in tops if not n.endswith(".dist-info")} == {"thermocal"}
    for data in ("thermocal/dvc.yaml", "thermocal/params.yaml", "thermocal/acquisition/thermocal.dbc",
                 "thermocal/acquisition/sim/simulator.py", "thermocal/pipeline/firmware/thermocal_apply.c"):
        assert data in names, data
    installed = {p.name for p in wheel_env["site"].iterdir()}
    assert "thermocal" in installed and not installed & GENERIC, sorted(installed)


def test_api_imports_from_the_wheel_outside_the_checkout(wheel_env):
    code = ("import thermocal, json\n"
            "from thermocal.pipeline import config\n"
            "print(json.dumps({'file': thermocal.__file__, 'fit': callable(thermocal.fit),"
            " 'cal': thermocal.Calibration.__name__, 'err': thermocal.FitError.__mro__[1].__name__,"
            " 't_ref': thermocal.load_params()['fit']['t_ref_c'],"
            " 'params': sorted(thermocal.load_params(config.Path(thermocal.__file__).parent / 'params.yaml'))}))")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = _run([str(wheel_env["py"]), "-c", code], cwd=wheel_env["cwd"], env=env).stdout
    import json
    d = json.loads(out.strip().splitlines()[-1])
    assert d["file"].startswith(str(wheel_env["site"])), d["file"]
    assert d["fit"] and d["cal"] == "Calibration" and d["err"] == "ValueError"
    assert d["t_ref"] == 25.0 and "acceptance" in d["params"]


def test_demo_runs_from_the_wheel(wheel_env):
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    # the wheel's console script first; dvc (a dependency) from this environment
    env["PATH"] = os.pathsep.join([str(wheel_env["bin"]), str(Path(sys.executable).parent),
                                   env.get("PATH", "")])
    env.update(DVC_NO_ANALYTICS="1", MPLBACKEND="Agg")
    exe = wheel_env["bin"] / "thermocal"
    assert exe.exists()
    assert _run([str(exe), "--help"], cwd=wheel_env["cwd"], env=env).stdout.startswith("usage: thermocal")
    proc = _run([str(exe), "demo", "--quick", "--units", "1", "--out", "demo"],
                cwd=wheel_env["cwd"], env=env, timeout=600)
    rows = [ln for ln in proc.stdout.splitlines() if ln.startswith("SIM0001")]
    assert rows and " pass " in rows[-1], proc.stdout[-2000:]
    assert (wheel_env["cwd"] / "demo" / "out" / "cal" / "SIM0001.json").exists()


def _read_only(folder: Path):
    """A command prefix that runs a command with ``folder`` read-only (a read-only bind
    mount in a private mount namespace: root ignores permission bits), or None."""
    if os.geteuid() != 0:
        return []                         # the caller removes the write bits instead
    if not shutil.which("unshare"):
        return None
    probe = subprocess.run(["unshare", "-m", "true"], capture_output=True)
    if probe.returncode != 0:
        return None
    return ["unshare", "-m", "sh", "-c", 'mount --bind "$1" "$1" && mount -o remount,bind,ro '
            '"$1" && shift && exec "$@"', "sh", str(folder)]


def test_fit_runs_from_a_read_only_install(wheel_env, tmp_path):
    """A magnetometer fit's compiled kernels from a read-only site-packages: numba's user cache (~/.cache/numba)
    takes the machine code; with no writable folder at all they are compiled in memory
    (one warning line) — the fit runs either way and nothing is written into the package."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "NUMBA_CACHE_DIR")}
    env["PATH"] = os.pathsep.join([str(wheel_env["bin"]), str(Path(sys.executable).parent),
                                   env.get("PATH", "")])
    exe = str(wheel_env["bin"] / "thermocal")
    import numpy as np      # a magnetometer's x y z text file: the fit compiles a few kernels

    rng = np.random.default_rng(1)
    v = rng.normal(size=(600, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    soft = np.array([[1.05, 0.02, 0.0], [0.02, 0.97, 0.01], [0.0, 0.01, 1.0]])
    np.savetxt(tmp_path / "mag.txt", v @ soft.T * 48.0 + [12.0, -7.0, 3.0], fmt="%.4f")
    samples = str(tmp_path / "mag.txt")
    pkg = wheel_env["site"] / "thermocal"
    prefix = _read_only(pkg)
    if prefix is None:
        pytest.skip("cannot make the package folder read-only here (no mount namespace)")
    home = tmp_path / "home"
    home.mkdir()
    before = sorted(pkg.rglob("*.nb[ic]"))     # the demo test's run cached its kernels here
    locked = [pkg] if prefix == [] else []
    try:
        for p in locked:                       # not root: take the write bits away
            for d, _, _ in os.walk(p):
                os.chmod(d, 0o555)
        for case, h in (("user cache", home), ("nothing writable", pkg)):
            out = tmp_path / f"{case.replace(' ', '-')}.json"
            proc = _run(prefix + [exe, "fit", samples, "-o", str(out)], cwd=tmp_path,
                        env={**env, "HOME": str(h)}, timeout=600)
            assert out.exists() and "PASS" in proc.stdout, (case, proc.stdout[-2000:])
            warned = "not cached on disk" in proc.stderr
            assert warned == (case == "nothing writable"), (case, proc.stderr[-2000:])
    finally:
        for p in locked:
            for d, _, _ in os.walk(p):
                os.chmod(d, 0o755)
    assert sorted(pkg.rglob("*.nb[ic]")) == before, "cache files written into the package"
    assert list((home / ".cache" / "numba").rglob("*.nbi")), "nothing in the user cache"
