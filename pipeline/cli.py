"""``thermocal`` command line.

Each command lives in a module that exposes ``add_parser(subparsers)``; the
parser sets ``func`` to a callable taking the parsed arguments and returning
an exit status.  Bad input raises ``ValueError`` (or ``OSError``) with a
one-line message naming the file, column or setting and what to do; this
module prints it as ``error: …`` and exits 2.  Nothing else prints tracebacks
unless ``--debug`` is given.
"""
from __future__ import annotations

import argparse
import contextlib
import errno
import importlib
import logging
import os
import sys

from thermocal.pipeline.blas import BLAS_THREAD_VARIABLES, one_blas_thread  # noqa: F401

# Modules providing commands, in the order shown by --help.  They must import nothing
# heavy (no numpy/pandas/scipy, no command implementation): a command's func imports
# its implementation when it runs (see ``lazy``).  tests/test_cli_help.py checks it.
COMMAND_MODULES = [
    "thermocal.pipeline.parsers",   # simulate fit apply study stage calibrate fleet drift fetch export demo
    "thermocal.pipeline.sweep_cli",
    "thermocal.pipeline.acquire",
    "thermocal.pipeline.report_cli",
]


def lazy(target: str):
    """A command ``func`` running ``"module:function"``, imported only when the command runs."""
    module, _, name = target.partition(":")

    def run(args):
        return getattr(importlib.import_module(module), name)(args)

    run.__qualname__ = run.__name__ = name
    run.target = target
    return run


_OS_HINTS = {errno.EACCES: "; check its permissions or choose a writable folder",
             errno.EPERM: "; check its permissions or choose a writable folder",
             errno.EDQUOT: "; free some disk space (quota exceeded)",
             errno.EROFS: "; choose a writable folder",
             errno.ENOSPC: "; free some disk space",
             errno.ENOENT: "; check the path",
             errno.ENOTDIR: "; a part of the path is a file, not a folder",
             errno.EISDIR: "; give a file, not a folder",
             errno.EEXIST: "; a file is in the way of that folder"}


class _DefaultsFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Adds "(default: …)" only where the help does not already say it and it is not None."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "default" in text.lower() or action.default is None:
            return text
        return super()._get_help_string(action)


def _fix_formatters(parser: argparse.ArgumentParser) -> None:
    """Help formatting of every subcommand; ``--debug``/``-v`` accepted after it too."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sp in action.choices.values():
                if sp.formatter_class is argparse.ArgumentDefaultsHelpFormatter:
                    sp.formatter_class = _DefaultsFormatter
                for flags, help_ in ((("--debug",), "show tracebacks on errors"),
                                     (("-v", "--verbose"), "log progress to stderr")):
                    if not any(f in sp._option_string_actions for f in flags):
                        sp.add_argument(*flags, action="store_true", default=argparse.SUPPRESS,
                                        help=help_)
                _fix_formatters(sp)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="thermocal",
        description="Temperature characterisation and magnetic calibration of IMU/compass units.")
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress to stderr")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).add_parser(sub)
    _fix_formatters(parser)
    return parser


def single_threaded_blas() -> None:
    """One BLAS thread unless the user set one (thermocal.pipeline.blas); before numpy is
    imported (the commands import it lazily)."""
    one_blas_thread(keep_user=True)


# glibc's malloc: blocks up to this size come from the heap (larger ones are mapped and
# unmapped on every allocation), and up to this much free memory at the heap's top is kept
MALLOC_MMAP_THRESHOLD = 6 << 20       # (n, 3) float arrays of up to 262,144 rows
MALLOC_TRIM_THRESHOLD = 32 << 20
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3      # mallopt parameters (malloc.h)


def keep_freed_memory() -> bool:
    """Let the process reuse the memory it frees instead of handing it back at once.

    A fit allocates and frees arrays of a few MB hundreds of times; glibc's default
    (arrays above its adaptive threshold mapped, free memory above 2x that trimmed)
    returned them to the system and took them back as fresh zeroed pages: 8,500 page
    faults and 10-30 ms of system CPU per 150,000-sample unit (docs/performance.md).
    Arrays above ``MALLOC_MMAP_THRESHOLD`` (a column of 1 M rows) are still mapped, so
    large inputs keep their peak (1 M rows: 0.42 GB either way).  The user's
    ``MALLOC_*_`` variables win.
    Returns whether the setting was made (glibc only)."""
    import ctypes

    try:
        glibc = os.confstr("CS_GNU_LIBC_VERSION").startswith("glibc")
    except (AttributeError, ValueError, OSError):
        glibc = False
    if not glibc or any(v in os.environ
                        for v in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")):
        return False
    try:
        libc = ctypes.CDLL(None)
        return bool(libc.mallopt(_M_MMAP_THRESHOLD, MALLOC_MMAP_THRESHOLD)
                    and libc.mallopt(_M_TRIM_THRESHOLD, MALLOC_TRIM_THRESHOLD))
    except (OSError, AttributeError):
        return False


LONG_RECORDING_ROWS = 1 << 20   # calibrate: freed memory goes back after each step on more


def release_freed_memory() -> None:
    """Give the memory freed so far back to the system (glibc's ``malloc_trim``, Arrow's
    pool): after a step on a long recording, whose blocks of a few MB :func:`keep_freed_memory`
    keeps in the heap (5 M rows: 0.45 GB still resident when the next step starts)."""
    import ctypes

    try:
        ctypes.CDLL(None).malloc_trim(0)
    except (OSError, AttributeError):
        pass
    try:
        import pyarrow as pa

        pa.default_memory_pool().release_unused()
    except ImportError:
        pass


def main(argv: list[str] | None = None) -> int:
    single_threaded_blas()
    keep_freed_memory()            # the fit's few-MB arrays reused, not page-faulted again
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s: %(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:           # e.g. `thermocal fleet show | head`: not an error
        with contextlib.suppress(OSError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except (ValueError, OSError) as exc:   # bad input; KeyError & co. are internal errors
        if args.debug:
            raise
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        if isinstance(exc, OSError) and exc.filename and exc.strerror:
            msg = f"{exc.filename}: {exc.strerror}" + _OS_HINTS.get(exc.errno, "")
        print(f"error: {msg}", file=sys.stderr)
        return 2
    except Exception as exc:  # last resort: still one line
        if args.debug:
            raise
        print(f"error: internal error {type(exc).__name__}: {exc} (re-run with --debug and "
              "report it)", file=sys.stderr)
        return 3


if __name__ == "__main__":
    sys.exit(main())
