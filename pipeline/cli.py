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

from thermocal.pipeline.process import keep_freed_memory, one_blas_thread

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


def main(argv: list[str] | None = None) -> int:
    one_blas_thread(keep_user=True)    # before numpy is imported (commands import it lazily)
    parser = build_parser()
    args = parser.parse_args(argv)
    keep_freed_memory()            # the fit's few-MB arrays reused, not page-faulted again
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
