"""The ``echomark`` command line: a thin layer over the library (each command parses its
options, calls one library function and prints what it returned).

Bad input ends with one line ``echomark: error: FILE: what is wrong (how to fix it)`` and exit
status 2.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

from .._version import __version__
from ..errors import EchomarkError
from . import datasets, detection, live, localization, physics, recordings, training
from ._common import _Help, _Parser
from ._common import _is_loopback_host, _output  # noqa: F401 (reached for as echomark.cli.X)
from .localization import _drive_recordings  # noqa: F401


#: the commands whose outputs an existing file may be replaced by, with --force (the others'
#: outputs are resumable run folders, or must not exist)
_REPLACES = frozenset({"image", "cochleogram", "dish", "evaluate", "baseline", "detect", "place", "stream",
                       "localize", "demo", "example", "mcap-repair", "ensemble"})


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="echomark", description=__doc__, formatter_class=_Help)
    p.add_argument("--version", action="version", version=f"echomark {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=_Parser)

    def command(name, help_text, func):
        c = sub.add_parser(name, help=help_text, description=help_text, formatter_class=_Help)
        c.set_defaults(func=func)
        if name in _REPLACES:
            c.add_argument("--force", action="store_true", help="replace output files that exist already "
                           "(unset: an existing file is refused; an input is never overwritten)")
        return c

    # one module per group of commands, each adding its own (the order of `echomark --help`)
    recordings.add_parsers(command, sub)
    physics.add_parsers(command, sub)
    datasets.add_parsers(command, sub)
    training.add_parsers(command, sub)
    detection.add_parsers(command, sub)
    live.add_parsers(command, sub)
    localization.add_parsers(command, sub)
    return p


#: commands that run numba kernels (the first run in a fresh install compiles them)
_COMPILING = {"echoes", "image", "cochleogram", "ts", "simulate", "dataset", "detect", "demo", "example", "localize",
              "stream", "sensor-sim"}


def _kernels_cached() -> bool:
    """Whether numba has cached echomark's kernels (their index files exist) in this install."""
    import os

    root = Path(os.environ["NUMBA_CACHE_DIR"]) if os.environ.get("NUMBA_CACHE_DIR") else Path(__file__).parents[1]
    return any(root.rglob("*_das_band*.nbi"))


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """A warning as the command line's other messages: one ``echomark: warning:`` line, no source line."""
    print(f"echomark: warning: {message}", file=sys.stderr)


def main(argv=None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # --help, --version (0) or a refused option (2, its error line printed)
        return int(exc.code or 0)
    if args.command in _COMPILING and not _kernels_cached():
        print("echomark: compiling the signal-processing kernels once for this install (20-40 s; cached after)",
              file=sys.stderr)
    from .._threads import tune_openmp_spin

    tune_openmp_spin()  # before the first parallel stage (see echomark._threads)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("default")
            warnings.showwarning = _show_warning
            return args.func(args)
    except EchomarkError as exc:
        _close_progress_bars()
        print(f"echomark: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a file, address or port the user named could not be used
        _close_progress_bars()
        print(f"echomark: error: {_os_error_message(exc, args)}", file=sys.stderr)
        return 2


def _close_progress_bars() -> None:
    """End a progress bar an error interrupted, so that the error is a line of its own (a bar on a
    pipe or file ends in a carriage return, not a newline)."""
    tqdm = sys.modules.get("tqdm")
    for bar in list(getattr(getattr(tqdm, "tqdm", None), "_instances", ()) or ()):
        try:
            bar.close()
        except Exception:  # noqa: BLE001 - a bar that cannot close must not hide the error
            pass


def _os_error_message(exc: OSError, args) -> str:
    """``WHERE: what (how to fix it)`` for an operating-system error, by its cause."""
    import errno
    import socket

    address = ":".join(str(getattr(args, k)) for k in ("host", "port") if getattr(args, k, None) is not None)
    if isinstance(exc, socket.gaierror) or exc.errno in (socket.EAI_NONAME, socket.EAI_AGAIN, socket.EAI_FAIL):
        return f"{address or '?'}: cannot resolve the host name ({exc.strerror or exc}) (check --host, or give an IP address)"
    fixes = {errno.EADDRINUSE: (address, "another program listens on that port: stop it, or choose another --port; "
                                "0 picks a free one"),
             errno.EADDRNOTAVAIL: (address, "that address is not one of this machine's: check --host"),
             errno.ECONNREFUSED: (address, "nothing listens there: start the sensor or its simulator first"),
             errno.ENOSPC: (exc.filename, "the disk is full: free space, or write to another disk"),
             errno.EDQUOT: (exc.filename, "the disk quota is used up: free space, or write elsewhere"),
             errno.EROFS: (exc.filename, "the file system is read-only: write elsewhere"),
             errno.EACCES: (exc.filename, "permission denied: check the path and its permissions"),
             errno.EPIPE: (exc.filename, "the reader of the output went away")}
    where, fix = fixes.get(exc.errno, (exc.filename, "check the path and its permissions"))
    where = where or exc.filename or address or getattr(args, "command", None) or "?"
    return f"{where}: {exc.strerror or exc} ({fix})"
