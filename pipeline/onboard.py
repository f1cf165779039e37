"""The on-board fit's C side and its files: test vectors, host and Cortex-M4F builds, qemu
runs; the unit's starting point (export) and the calibration the unit produced (apply).

``thermocal_fit.c`` is checked against the vectors the Python twin
(:mod:`thermocal.models.linearised`) wrote under ``tests/vectors/onboard_fit``:
:func:`write_c_vectors` turns them into ``tc_fit_vectors.h``, :func:`build_host`
/ :func:`build_arm` compile ``tc_fit_selftest.c`` with it, :func:`run_selftest`
runs the result (natively or under ``qemu-system-arm -M mps2-an386`` with
semihosting) and :func:`parse_selftest` reads its lines back.

Files (docs/embedded-fit.md): :func:`fit_start_files` makes ``<unit>_fit_start.h`` /
``.json`` (the factory magnetometer calibration and the acceptance limits the unit starts
from); :func:`read_onboard_record` reads the 132-byte record (or its JSON form) the unit
writes with ``tc_fit_record``; :func:`field_calibration` makes the field calibration
(the factory calibration with the unit's magnetometer result) that ``thermocal apply
--onboard`` applies and ``--save-calibration`` stores for the fleet store.
"""
from __future__ import annotations

import hashlib
import json
import math
import shutil
import struct
import subprocess
import zlib
from datetime import datetime, timezone
from pathlib import Path

FIRMWARE = Path(__file__).resolve().parent / "firmware"
MCU = FIRMWARE / "mcu"
VECTOR_DIR = Path(__file__).resolve().parents[1] / "tests" / "vectors" / "onboard_fit"
MODEL_CODE = {"3": 3, "9": 9, "12": 12, "classic": 1}
ARM_CFLAGS = ["-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16",
              "-Os", "-fno-math-errno", "-ffunction-sections", "-fdata-sections", "-DTC_REAL=float",
              "-fsingle-precision-constant", "-std=c99", "-Wall", "-Wextra"]
QEMU_MACHINE = "mps2-an386"
TICK_HZ = 25_000_000              # MPS2 peripheral clock (CMSDK timer 0)
FIELDS = ("status", "failed_checks", "iterations", "ox", "oy", "oz",
          *(f"m{i}" for i in range(9)), "field_ut", "has_dip", "dip_deg", "dip_std_deg",
          "residual_rms_ut", "condition", "coverage", "thickness", "n", "n_accel",
          "t_add", "t_solve")


class ToolchainMissing(RuntimeError):
    """A compiler or emulator is not installed; the message names it and the package."""


def load_vectors(directory: Path = VECTOR_DIR) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(directory.glob("*.json"))]


def _num(x) -> str:
    if x is None or not math.isfinite(float(x)):
        return "0"
    return repr(float(x))


def write_c_vectors(vectors: list[dict], path: Path) -> Path:
    """``tc_fit_vectors.h``: the vectors' inputs as C arrays (TC_REAL) and the TC_VECS table."""
    lines = ["/* written by thermocal.pipeline.onboard.write_c_vectors: do not edit */"]
    rows = []
    for k, v in enumerate(vectors):
        mag = v["input"]["mag_ut"]
        lines.append(f"static const TC_REAL tc_v{k}_mag[] = {{" +
                     ",".join(_num(x) for r in mag for x in r) + "};")
        acc = v["input"].get("accel")
        if acc is not None:
            lines.append(f"static const TC_REAL tc_v{k}_acc[] = {{" +
                         ",".join(_num(x) for r in acc for x in r) + "};")
        st = v["input"].get("start")
        if st:
            lim = st["limits"]
            start = ("{{" + ",".join(_num(x) for x in st["offset_ut"]) + "},{" +
                     ",".join(_num(x) for r in st["matrix"] for x in r) + "}," +
                     _num(st["field_ut"]) + ",{" +
                     ",".join(_num(lim[k2]) for k2 in ("field_min_ut", "field_max_ut",
                                                        "offset_max_ut", "condition_max",
                                                        "residual_max_frac", "coverage_min",
                                                        "dip_std_max_deg")) + "}}")
        else:
            start = "{{0, 0, 0}, {0, 0, 0, 0, 0, 0, 0, 0, 0}, 0, {0, 0, 0, 0, 0, 0, 0}}"
        rows.append(f'    {{"{v["name"]}", {MODEL_CODE[str(v["model"])]}, {int(bool(st))}, {start}, '
                    f'{len(mag)}, tc_v{k}_mag, {"tc_v%d_acc" % k if acc is not None else "0"}, '
                    f'"{(st or {}).get("base_run_id") or "0123456789abcdef"}"}},')
    lines.append("static const tc_vec_t TC_VECS[] = {")
    lines += rows
    lines.append("};")
    lines.append(f"#define TC_NVECS {len(vectors)}")
    path.write_text("\n".join(lines) + "\n")
    return path


def _run(cmd: list[str], timeout: float, what: str) -> subprocess.CompletedProcess:
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except FileNotFoundError:
        raise ToolchainMissing(f"{cmd[0]} not found") from None
    except subprocess.TimeoutExpired:
        raise RuntimeError(f"{what}: no result within {timeout:.0f} s") from None
    if p.returncode != 0:
        raise RuntimeError(f"{what} failed (exit {p.returncode}): {p.stderr.strip()[:2000]}")
    return p


def host_compiler() -> str | None:
    return shutil.which("cc") or shutil.which("gcc")


def _tag(extra) -> str:
    return "".join(e.replace("-D", "_").lower() for e in extra)


def build_host(vectors: list[dict], out: Path, real: str = "double",
               extra: tuple[str, ...] = ()) -> Path:
    """Host build of the self-test with the vectors; ``real`` "double" or "float"; ``extra``
    preprocessor flags (e.g. ``-DTC_FIT_NO_CLASSIC``)."""
    cc = host_compiler()
    if cc is None:
        raise ToolchainMissing("no host C compiler (cc/gcc); install gcc")
    out.mkdir(parents=True, exist_ok=True)
    write_c_vectors(vectors, out / "tc_fit_vectors.h")
    exe = out / f"tc_fit_selftest_{real}{_tag(extra)}"
    flags = ["-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-ffp-contract=off"]
    if real == "float":
        flags += ["-DTC_REAL=float"]
    flags += list(extra)
    _run([cc, *flags, f"-I{FIRMWARE}", f"-I{out}", str(FIRMWARE / "tc_fit_selftest.c"),
          str(FIRMWARE / "thermocal_fit.c"), str(FIRMWARE / "thermocal_fit_record.c"), "-lm",
          "-o", str(exe)], 120, "host C build")
    return exe


def arm_toolchain_missing() -> str | None:
    """None when the Cortex-M build and qemu run can be done, else why not (one line)."""
    need = {"arm-none-eabi-gcc": "gcc-arm-none-eabi", "arm-none-eabi-size": "binutils-arm-none-eabi",
            "qemu-system-arm": "qemu-system-arm"}
    miss = [f"{exe} (Debian package {pkg})" for exe, pkg in need.items() if not shutil.which(exe)]
    if miss:
        return "not installed: " + ", ".join(miss) + "; .ci/run installs them"
    probe = subprocess.run(["arm-none-eabi-gcc", "-print-file-name=rdimon.specs"],
                           capture_output=True, text=True)
    if probe.returncode != 0 or not Path(probe.stdout.strip()).is_absolute():
        return "newlib semihosting (rdimon.specs) missing: install libnewlib-arm-none-eabi"
    return None


def build_arm(vectors: list[dict], out: Path, extra: tuple[str, ...] = ()) -> Path:
    """Cortex-M4F (single precision, hard float) ELF of the self-test for qemu mps2-an386."""
    why = arm_toolchain_missing()
    if why:
        raise ToolchainMissing(why)
    out.mkdir(parents=True, exist_ok=True)
    write_c_vectors(vectors, out / "tc_fit_vectors.h")
    elf = out / f"tc_fit_selftest{_tag(extra)}_m4f.elf"
    objs = []
    for name in ("thermocal_fit", "thermocal_fit_record"):
        objs.append(out / f"{name}{_tag(extra)}_m4f.o")
        _run(["arm-none-eabi-gcc", *ARM_CFLAGS, *extra, "-c", f"-I{FIRMWARE}",
              str(FIRMWARE / f"{name}.c"), "-o", str(objs[-1])], 120, "Cortex-M4F build")
    _run(["arm-none-eabi-gcc", *ARM_CFLAGS, *extra, "-DTC_HAVE_CLOCK", "--specs=rdimon.specs",
          "-Wl,--gc-sections", "-T", str(MCU / "mps2_an386.ld"), f"-I{FIRMWARE}", f"-I{out}",
          str(MCU / "startup_mps2.c"), str(FIRMWARE / "tc_fit_selftest.c"), *map(str, objs),
          "-lm", "-o", str(elf)], 180, "Cortex-M4F link")
    return elf


def build_arm_object(name: str, out: Path, extra: tuple[str, ...] = ()) -> Path:
    """One firmware source compiled for the Cortex-M4F (the flags of :func:`build_arm`)."""
    why = arm_toolchain_missing()
    if why:
        raise ToolchainMissing(why)
    out.mkdir(parents=True, exist_ok=True)
    obj = out / f"{name}{_tag(extra)}_m4f.o"
    _run(["arm-none-eabi-gcc", *ARM_CFLAGS, *extra, "-c", f"-I{FIRMWARE}",
          str(FIRMWARE / f"{name}.c"), "-o", str(obj)], 120, "Cortex-M4F build")
    return obj


def arm_sizes(obj: Path) -> dict:
    """arm-none-eabi-size (Berkeley) of one object: text, data, bss [bytes]."""
    p = _run(["arm-none-eabi-size", str(obj)], 30, "arm-none-eabi-size")
    text, data, bss = (int(x) for x in p.stdout.splitlines()[1].split()[:3])
    return {"text": text, "data": data, "bss": bss}


def arm_symbol_sizes(path: Path) -> dict[str, int]:
    """Code symbols (functions) of an object or ELF and their sizes [bytes], largest first
    (``arm-none-eabi-nm --size-sort -S``)."""
    p = _run(["arm-none-eabi-nm", "--size-sort", "-S", str(path)], 30, "arm-none-eabi-nm")
    out = {}
    for line in p.stdout.splitlines():
        f = line.split()
        if len(f) == 4 and f[2] in "tTrR":
            out[f[3]] = int(f[1], 16)
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))


def run_selftest(exe: Path, qemu: bool = False, timeout: float = 300) -> str:
    if not qemu:
        return _run([str(exe)], timeout, "C self-test").stdout
    cmd = ["qemu-system-arm", "-M", QEMU_MACHINE, "-nographic", "-monitor", "none",
           "-serial", "none", "-semihosting-config", "enable=on,target=native",
           "-icount", "shift=0", "-kernel", str(exe)]
    return _run(cmd, timeout, "qemu-system-arm self-test").stdout


def parse_selftest(text: str) -> dict:
    """{"vectors": {name: {field: value}}, "sizeof_state": int, "calib": (insns, ticks)}."""
    out: dict = {"vectors": {}, "records": {}, "sizeof_state": None, "calib": None}
    for line in text.splitlines():
        p = line.split()
        if not p:
            continue
        if p[0] == "record" and len(p) == 3:
            out["records"][p[1]] = bytes.fromhex(p[2])
        elif p[0] == "sizeof_state":
            out["sizeof_state"] = int(p[1])
        elif p[0] == "calib_insns":
            out["calib"] = (int(p[1]), int(p[2]))
        elif len(p) == len(FIELDS) + 1:
            vals = {}
            for k, x in zip(FIELDS, p[1:]):
                vals[k] = int(x) if k in ("status", "failed_checks", "iterations", "has_dip", "n",
                                          "n_accel", "t_add", "t_solve") else float(x)
            out["vectors"][p[0]] = vals
    return out


# ============================================================================ unit files
START_FORMAT = "thermocal.fit-start"
RECORD_FORMAT = "thermocal.onboard-fit"
RECORD_BYTES = 132
RECORD_MAGIC = b"TCF1"
RECORD_VERSION = 1
_RECORD = struct.Struct("<4sHBBHHII16s16s19fI")
_FLOATS = ("offset_ut", 3), ("matrix", 9), ("field_ut", 1), ("dip_deg", 1), \
    ("dip_std_deg", 1), ("residual_rms_ut", 1), ("condition", 1), ("coverage", 1), \
    ("thickness", 1)
MODEL_NAME = {v: k for k, v in MODEL_CODE.items()}
LIMIT_KEYS = ("field_min_ut", "field_max_ut", "offset_max_ut", "condition_max",
              "residual_max_frac", "coverage_min", "dip_std_max_deg")


def fit_start(cal, run_id: str) -> dict:
    """The unit's starting point: the factory magnetometer calibration at t_ref and the
    acceptance limits (thermocal's, as the factory fit used them)."""
    from thermocal.models.linearised import default_limits
    m = cal.mag
    if m is None:
        raise ValueError(f"unit {cal.unit_id}: the calibration has no magnetometer part; "
                         "no on-board fit start to export")
    h = [float(r[0]) for r in m.offset_poly]
    lim = default_limits()
    return {"format": START_FORMAT, "version": 1, "unit_id": cal.unit_id,
            "base_run_id": run_id, "t_ref_c": float(m.t_ref_c), "offset_ut": h,
            "matrix": [[float(x) for x in r] for r in m.matrix], "field_ut": float(m.field_ut),
            "limits": lim,
            "note": "offsets at t_ref_c; the on-board fit has no temperature terms"}


def fit_start_header(start: dict, ident: str) -> str:
    """``<unit>_fit_start.h``: ``static const tc_fit_start_t TC_FIT_START`` (thermocal_fit.h)."""
    num = lambda v: repr(float(v))                                   # noqa: E731
    lim = ", ".join(num(start["limits"][k]) for k in LIMIT_KEYS)
    return "\n".join([
        f"/* thermocal export: starting point of the on-board magnetometer fit for unit "
        f"{start['unit_id']}", f" * (factory calibration run {start['base_run_id']}, offsets at "
        f"{start['t_ref_c']:g} degC). See docs/embedded-fit.md. */",
        f"#ifndef TC_FIT_START_{ident}_H", f"#define TC_FIT_START_{ident}_H",
        '#include "thermocal_fit.h"',
        f'#define TC_FIT_START_UNIT "{start["unit_id"][:16]}"',
        f'#define TC_FIT_START_RUN "{start["base_run_id"][:16]}"',
        "static const tc_fit_start_t TC_FIT_START = {",
        "    {" + ", ".join(num(v) for v in start["offset_ut"]) + "},",
        "    {" + ", ".join(num(v) for r in start["matrix"] for v in r) + "},",
        f"    {num(start['field_ut'])},",
        "    {" + lim + "}};  /* field_min/max_ut, offset_max_ut, condition_max, "
        "residual_max_frac, coverage_min, dip_std_max_deg */",
        "#endif", ""])


def fit_start_files(cal, ident: str, run_id: str) -> dict[str, str]:
    """``{<ident>_fit_start.h: text, <ident>_fit_start.json: text}`` for the export."""
    st = fit_start(cal, run_id)
    return {f"{ident}_fit_start.h": fit_start_header(st, ident),
            f"{ident}_fit_start.json": json.dumps(st, indent=2, allow_nan=False) + "\n"}


def _record_error(path, what: str) -> ValueError:
    return ValueError(f"{path}: {what}; expected the {RECORD_BYTES}-byte record of "
                      "tc_fit_record or its JSON form (docs/embedded-fit.md)")


def decode_record(raw: bytes, path="record") -> dict:
    """The 132-byte record → dict (status and check names as in models.linearised)."""
    from thermocal.models.linearised import CHECKS, STATUS
    if len(raw) != RECORD_BYTES:
        raise _record_error(path, f"{len(raw)} bytes")
    f = _RECORD.unpack(raw)
    if f[0] != RECORD_MAGIC:
        raise _record_error(path, "no TCF1 magic at the start")
    if f[-1] != zlib.crc32(raw[:128]):
        raise _record_error(path, "CRC-32 mismatch (damaged in transfer)")
    if f[1] > RECORD_VERSION:
        raise ValueError(f"{path}: record version {f[1]} is newer than {RECORD_VERSION}; "
                         "upgrade thermocal")
    if f[2] not in MODEL_NAME or f[3] >= len(STATUS):
        raise _record_error(path, f"model {f[2]} / status {f[3]} unknown")
    vals = list(f[10:29])
    rec = {"format": RECORD_FORMAT, "version": int(f[1]), "model": MODEL_NAME[f[2]],
           "status": STATUS[f[3]],
           "failed_checks": [c for i, c in enumerate(CHECKS) if f[4] >> i & 1],
           "iterations": int(f[5]), "n": int(f[6]), "n_accel": int(f[7]),
           "unit_id": f[8].split(b"\0")[0].decode("ascii", "replace"),
           "base_run_id": f[9].split(b"\0")[0].decode("ascii", "replace")}
    k = 0
    for name, n in _FLOATS:
        v = vals[k:k + n]
        rec[name] = v if n > 1 else v[0]
        k += n
    rec["matrix"] = [rec["matrix"][0:3], rec["matrix"][3:6], rec["matrix"][6:9]]
    if not math.isfinite(rec["dip_deg"]):
        rec["dip_deg"] = rec["dip_std_deg"] = None
    return rec


def read_onboard_record(path) -> dict:
    """Read the unit's result: the binary record, or JSON with the same keys."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise ValueError(f"{path}: on-board fit record not found") from None
    if raw[:4] == RECORD_MAGIC:
        rec = decode_record(raw, path)
    else:
        try:
            rec = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError):
            raise _record_error(path, "neither a TCF1 record nor JSON") from None
        if not isinstance(rec, dict) or rec.get("format") != RECORD_FORMAT:
            raise _record_error(path, f"JSON without \"format\": \"{RECORD_FORMAT}\"")
        for k in ("model", "status", "offset_ut", "matrix", "field_ut"):
            if k not in rec:
                raise _record_error(path, f"JSON key '{k}' missing")
    rec["sha256"] = hashlib.sha256(raw).hexdigest()
    return rec


def field_calibration(factory, rec: dict, source) -> "object":
    """The factory calibration with the magnetometer part the unit computed on board.

    Models 3, 9 and classic give a symmetric matrix in the magnetometer's own axes: the
    factory matrix's rotation (its polar factor) is kept in front of it.  Refused (one
    line) when the record is for another unit or holds no solution."""
    import copy

    import numpy as np

    from thermocal.models.magnetic import MagCalibration, _sqrtm_inv_sym
    from thermocal.models import qc_result
    if rec.get("unit_id") and rec["unit_id"] != factory.unit_id[:16]:
        raise ValueError(f"{source}: record of unit {rec['unit_id']}, calibration of "
                         f"{factory.unit_id}; apply it with that unit's factory calibration")
    F = rec.get("field_ut")
    if rec["status"] in ("degenerate", "no_accel") or not (F is not None and math.isfinite(F)
                                                          and F > 0):
        raise ValueError(f"{source}: the unit's fit has no solution (status {rec['status']}); "
                         "recalibrate on the unit")
    A = np.asarray(rec["matrix"], float)
    if rec["model"] != "12" and factory.mag is not None:
        F = np.asarray(factory.mag.matrix, float)
        A = (F @ _sqrtm_inv_sym(F)) @ A
    reasons = [f"on-board fit status {rec['status']}"] if rec["status"] != "ok" else []
    reasons += [f"on-board check failed: {c}" for c in rec.get("failed_checks") or []]
    t_ref = factory.mag.t_ref_c if factory.mag is not None else factory.t_ref_c
    mag = MagCalibration(method=f"onboard{rec['model']}", matrix=A.tolist(),
                         offset_poly=[[float(v)] for v in rec["offset_ut"]], t_ref_c=t_ref,
                         field_ut=float(rec["field_ut"]), dip_deg=rec.get("dip_deg"),
                         residual_rms_ut=float(rec.get("residual_rms_ut") or float("nan")),
                         coverage={"direction_cells_fraction": rec.get("coverage"),
                                   "field_direction_fraction": rec.get("coverage")},
                         qc=qc_result(reasons, warnings=[], checks={}),
                         stats={"onboard": {k: v for k, v in rec.items() if k != "sha256"},
                                "iterations": rec.get("iterations"),
                                "converged": rec["status"] != "not_converged"})
    cal = copy.deepcopy(factory)
    cal.mag = mag
    prov = dict(factory.provenance or {})
    prov.update(source="onboard", base_run_id=rec.get("base_run_id") or "",
                onboard={"path": str(source), "sha256": rec["sha256"]},
                created_utc=datetime.now(timezone.utc).isoformat(timespec="microseconds"))
    cal.provenance = prov
    return cal
