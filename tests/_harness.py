"""One in-process command under a time limit, for the fuzz suites (test_fuzz, test_robot_fuzz,
test_live_stream_fuzz): what it returned, printed, and how it failed, if it did."""

from __future__ import annotations

import signal
import time

from echomark.cli import main


class Hang(Exception):
    pass


def _alarm(signum, frame):
    raise Hang()


def run_command(argv, capsys, limit_s: int):
    """``(rc, stdout, stderr, kind of failure or None, seconds)``: ``kind`` is ``"hang"`` past
    ``limit_s`` or ``"traceback: ..."`` when anything escaped ``main`` (the oracles: nothing may)."""
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(limit_s)
    t0 = time.monotonic()
    try:
        rc, kind = main([str(a) for a in argv]), None
    except Hang:
        rc, kind = None, "hang"
    except SystemExit as exc:  # argparse: usage error, exit 2
        rc, kind = exc.code, None
    except BaseException as exc:  # noqa: BLE001 - the oracle: nothing may escape
        rc, kind = None, f"traceback: {type(exc).__name__}: {str(exc)[:200]}"
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    out = capsys.readouterr()
    return rc, out.out, out.err, kind, time.monotonic() - t0
