"""Bad live sources for ``echomark stream``, run in this process through ``cli.main`` (issue 29).

Each case is a source that misbehaves: a loopback TCP peer started in a thread (one that stops
in the middle of a frame, sends garbage forever, sends headers without footers, resets the
connection, or a port that refuses), standard input that is ``/dev/zero`` or closed, a FIFO
nobody writes to, frames whose PDM words are all zero or have a stuck microphone, and options
that would be ignored.

The oracle (``check``), for every case:
- the command ends with exit 0 and a correct result (the case's own assertions on the JSON
  summary's counts), or with exit 2 and exactly one ``echomark: error:`` line that names the
  source or option at fault (``needle``) and says how to fix it (a parenthesised part);
- never a traceback, never any other exit status;
- never a hang: each case has a SIGALRM time limit, and a stalled source ends within its
  watchdog's timeout plus a stated slack (the ``elapsed`` assertions).

The watchdogs are set small (``--stall-timeout-s 0.4``, a few hundred kB for ``--stall-bytes``)
and frames are the smallest legal ones (32,768 words), so that the file runs in seconds.
"""

from __future__ import annotations

import json
import os
import re
import socket
import struct
import threading

import numpy as np
import pytest


from _harness import run_command
from echomark.sensor.pdm_file import build_serial_frame
from echomark.stream import live, runner
from echomark.stream.framing import HEADER_BYTES

WORDS = 32768
FRAME_BYTES = 4 * (WORDS + 3)
LIMIT_S = 15
STALL = ["--stall-timeout-s", "0.4"]
BASE = ["--frame-words", str(WORDS), "--json"]


@pytest.fixture(autouse=True)
def _no_warm_up(monkeypatch):
    # the warm-up only keeps the first frames from being dropped; 1.7 s a run is too much here
    monkeypatch.setattr(live.LiveDetector, "warm_up", lambda self, frame_words=None: None)


def run(argv, capsys):
    """(rc, stdout, stderr, kind of failure or None, seconds) of one in-process command."""
    return run_command(argv, capsys, LIMIT_S)


def check(rc, out, err, kind, needle=None) -> None:
    assert kind is None, kind
    assert "Traceback" not in err + out
    errors = [line for line in err.splitlines() if line.startswith("echomark: error:")]
    if rc == 0:
        assert not errors, errors
        return
    assert rc == 2, (rc, err)
    assert len(errors) == 1, err
    assert needle is None or needle in errors[0], errors[0]
    assert re.search(r"\(.+\)$", errors[0]), errors[0]


def summary(out) -> dict:
    records = [json.loads(line) for line in out.splitlines()]
    assert records and records[-1]["type"] == "summary"
    return records[-1]


def records(out, kind) -> list[dict]:
    return [r for r in map(json.loads, out.splitlines()) if r["type"] == kind]


def frame(index: int, *, fill=None, stuck_bit=None) -> bytes:
    words = np.random.default_rng(index).integers(0, 2**32, WORDS, dtype=np.uint64).astype(np.uint32)
    if fill is not None:
        words[:] = fill
    if stuck_bit is not None:
        words &= np.uint32(~(1 << stuck_bit) & 0xFFFFFFFF)
    return build_serial_frame(words, index=index).tobytes()


class Peer(threading.Thread):
    """A loopback TCP server: each accepted connection is handed to ``behave(conn)``; after
    ``connections`` of them the listening socket is closed (later connections are refused)."""

    def __init__(self, behave, connections: int = 1):
        super().__init__(daemon=True)
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.address = f"tcp://127.0.0.1:{self.sock.getsockname()[1]}"
        self.behave, self.connections = behave, connections
        self.done = threading.Event()
        self.start()

    def run(self):
        for k in range(self.connections):
            conn, _ = self.sock.accept()
            if k == self.connections - 1:  # refuse from now on (a listener would queue connections)
                self.sock.close()
            try:
                self.behave(conn, self.done)
            except OSError:  # the reader went away: the case is over
                pass
            finally:
                conn.close()

    def stop(self):
        self.done.set()


def _silent_after(data: bytes):
    def behave(conn, done):
        conn.sendall(data)
        done.wait(LIMIT_S)  # then nothing more, connection open
    return behave


def _forever(chunk_of):
    def behave(conn, done):
        k = 0
        while not done.is_set():
            conn.sendall(chunk_of(k))
            k += 1
    return behave


# -- watchdogs ---------------------------------------------------------------------------------

def test_a_peer_that_stops_in_the_middle_of_a_frame_ends_the_run_at_the_timeout(capsys):
    peer = Peer(_silent_after(frame(0) + frame(1) + frame(2)[:50_000]))
    try:
        rc, out, err, kind, elapsed = run(["stream", "--source", peer.address, *BASE, *STALL], capsys)
    finally:
        peer.stop()
    check(rc, out, err, kind, needle=f"{peer.address}: no frame for")
    s = summary(out)
    assert (s["received"], s["processed"], s["stalls"]) == (2, 2, 1)
    assert "50000 bytes of an unfinished frame" in err and "--stall-timeout-s" in err
    assert records(out, "stalled")[0]["action"] == "ending" and "warning" in err
    assert elapsed < 0.4 + 4.0  # the timeout, plus the first frame's processing and slack


def test_a_stall_with_reconnect_reconnects_then_gives_up_at_the_limit(capsys):
    peer = Peer(_silent_after(frame(0)), connections=1)  # then the port refuses
    try:
        rc, out, err, kind, elapsed = run(["stream", "--source", peer.address, *BASE, *STALL, "--reconnect",
                                           "--reconnect-limit", "2"], capsys)
    finally:
        peer.stop()
    check(rc, out, err, kind, needle="connection refused")
    s = summary(out)
    assert (s["received"], s["stalls"], s["failed_attempts"]) == (1, 1, 2)
    assert records(out, "stalled")[0]["action"] == "reconnecting"
    attempts = records(out, "reconnecting")
    assert [(a["attempt"], a["delay_s"]) for a in attempts] == [(1, 0.1), (2, 0.2)]
    assert "gave up after 2 failed connection attempt(s)" in s["ended_because"]
    assert elapsed < 0.4 + 0.1 + 0.2 + 4.0


def test_garbage_forever_ends_at_the_byte_limit(capsys):
    rng = np.random.default_rng(0)
    peer = Peer(_forever(lambda k: rng.bytes(65536).replace(HEADER_BYTES, b"....")))
    try:
        rc, out, err, kind, elapsed = run(["stream", "--source", peer.address, *BASE, "--stall-bytes", "300000"],
                                          capsys)
    finally:
        peer.stop()
    check(rc, out, err, kind, needle="bytes without a frame")
    s = summary(out)
    assert s["received"] == 0 and s["stalls"] == 1 and s["framing"]["skipped_bytes"] >= 300_000 - 3
    assert "--stall-bytes" in err and elapsed < 3.0


def test_headers_without_footers_end_at_the_byte_limit(capsys):
    # a header, an index and a frame's words with no footer, over and over: each looks like a frame start
    body = HEADER_BYTES + struct.pack("<I", 7) + bytes(4 * WORDS)
    peer = Peer(_forever(lambda k: body))
    try:
        rc, out, err, kind, elapsed = run(["stream", "--source", peer.address, *BASE], capsys)  # default limit
    finally:
        peer.stop()
    check(rc, out, err, kind, needle="bytes without a frame")
    s = summary(out)
    assert s["received"] == 0 and s["framing"]["bytes_in"] >= runner.STALL_FRAMES * FRAME_BYTES
    assert s["framing"]["bytes_in"] < runner.STALL_FRAMES * FRAME_BYTES + 4 * (1 << 20)  # stopped near the limit
    assert elapsed < 3.0


def test_stdin_of_dev_zero_ends_at_the_byte_limit(capsys, monkeypatch):
    with open("/dev/zero", "rb") as zero:
        monkeypatch.setattr("sys.stdin", zero)
        rc, out, err, kind, elapsed = run(["stream", "--source", "-", *BASE], capsys)
    check(rc, out, err, kind, needle="-: ")
    s = summary(out)
    assert s["framing"]["bytes_in"] < 8 * FRAME_BYTES + (1 << 20) and elapsed < 3.0


def test_a_fifo_nobody_writes_to_is_given_up(capsys, monkeypatch, tmp_path):
    fifo = tmp_path / "frames.fifo"
    os.mkfifo(fifo)
    monkeypatch.setattr(runner, "BLOCKED_GRACE_S", 0.4)
    try:
        rc, out, err, kind, elapsed = run(["stream", "--source", fifo, *BASE, *STALL], capsys)
    finally:  # let the reader thread stuck in open() go
        os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
    check(rc, out, err, kind, needle="it blocks")
    assert summary(out)["stalls"] == 1 and elapsed < 0.4 + 0.4 + 2.0


# -- clear errors ------------------------------------------------------------------------------

def test_a_refusing_port_with_reconnect_says_each_attempt_and_stops_at_the_limit(capsys):
    sock = socket.create_server(("127.0.0.1", 0))
    address = f"tcp://127.0.0.1:{sock.getsockname()[1]}"
    sock.close()  # nothing listens there now
    rc, out, err, kind, elapsed = run(["stream", "--source", address, *BASE, "--reconnect", "--reconnect-limit", "3"],
                                      capsys)
    check(rc, out, err, kind, needle=f"{address}: connection refused")
    assert [(a["attempt"], a["delay_s"]) for a in records(out, "reconnecting")] == [(2, 0.1), (3, 0.2)]
    assert err.count("echomark: warning:") == 2 and "(attempt 3 of 3)" in err and "listening there?" in err
    assert summary(out)["failed_attempts"] == 3 and elapsed < 0.1 + 0.2 + 2.0


def test_a_connection_reset_is_reported_as_a_reset(capsys):
    def reset(conn, done):
        conn.sendall(frame(0)[:1000])
        conn.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))  # close -> RST
    peer = Peer(reset)
    rc, out, err, kind, elapsed = run(["stream", "--source", peer.address, *BASE], capsys)
    check(rc, out, err, kind, needle="connection reset by the peer")
    assert "no sensor frame" not in err and elapsed < 3.0


def test_an_unresolvable_host_says_so(capsys):
    rc, out, err, kind, _ = run(["stream", "--source", "tcp://no-such-host.invalid:5555", *BASE], capsys)
    check(rc, out, err, kind, needle="cannot resolve host 'no-such-host.invalid'")


@pytest.mark.parametrize("stdin", ["none", "closed"])
def test_a_closed_stdin_says_so(capsys, monkeypatch, stdin):
    fh = open(os.devnull, "rb")
    fh.close()
    monkeypatch.setattr("sys.stdin", None if stdin == "none" else fh)
    rc, out, err, kind, _ = run(["stream", "--source", "-", *BASE], capsys)
    check(rc, out, err, kind, needle="-: standard input is closed")
    assert "NoneType" not in err


# -- stream health -----------------------------------------------------------------------------

def test_all_zero_pdm_frames_are_flagged_once_not_processed(capsys, tmp_path):
    path = tmp_path / "frames.bin"
    path.write_bytes(frame(0) + b"".join(frame(k, fill=0) for k in (1, 2, 3)) + frame(4))
    rc, out, err, kind, _ = run(["stream", "--source", path, *BASE], capsys)
    check(rc, out, err, kind)
    s = summary(out)
    assert (s["received"], s["processed"], s["failed"]) == (5, 2, 3)
    assert s["health"]["blank_frames"] == 3 and s["health"]["latest"] == "all channels healthy"
    health = records(out, "health")
    assert [(h["index"], h["blank"], h["ok"]) for h in health] == [(1, True, False), (4, False, True)]
    assert [r["index"] for r in records(out, "blank")] == [1, 2, 3]
    assert [r["index"] for r in records(out, "frame")] == [0, 4]
    assert err.count("blank frame") == 1  # reported when it appears, not every frame


def test_a_stuck_microphone_is_reported_once_and_in_the_summary(capsys, tmp_path):
    path = tmp_path / "frames.bin"
    path.write_bytes(b"".join(frame(k, stuck_bit=5) for k in range(3)))
    rc, out, err, kind, _ = run(["stream", "--source", path, *BASE], capsys)
    check(rc, out, err, kind)
    s = summary(out)
    assert s["processed"] == 3 and s["health"]["frames_with_bad_channels"] == 3
    # a stuck bit decodes to silence (dead to the front end): reported once, as the stuck channel it is
    assert s["health"]["dead_channels"] == [] and s["health"]["stuck_channels"] == [5]
    assert len(records(out, "health")) == 1 and err.count("stuck channels [5]") == 2  # the warning, the summary


def test_a_slow_processor_gets_the_drop_rate_and_a_hint(capsys):
    peer = Peer(_silent_after(b"".join(frame(k) for k in range(40))))
    try:
        rc, out, err, kind, _ = run(["stream", "--source", peer.address, *BASE, "--frames", "40",
                                     "--queue-frames", "1"], capsys)
    finally:
        peer.stop()
    check(rc, out, err, kind)
    s = summary(out)
    assert s["received"] == 40 and s["processed"] + s["dropped"] + s["failed"] + s["unprocessed"] == 40
    assert s["dropped_fraction"] == round(s["dropped"] / 40, 4) > 0.05
    assert "--model paper" in s["behind_hint"] and "% dropped" in err and "--model paper" in err


# -- options that would be ignored ------------------------------------------------------------

@pytest.mark.parametrize("argv, needle", [
    (["--raw"], "--raw: applies to the MCAP log only"),
    (["--image-every", "2"], "--image-every: applies to the MCAP log only"),
    (["--reconnect-limit", "2"], "--reconnect-limit"),
    (["--reconnect"], "--reconnect: a file or standard input cannot be reopened"),
])
def test_options_without_effect_are_refused(capsys, tmp_path, argv, needle):
    path = tmp_path / "frames.bin"
    path.write_bytes(frame(0))
    rc, out, err, kind, elapsed = run(["stream", "--source", path, *BASE, *argv], capsys)
    check(rc, out, err, kind, needle=needle)
    assert rc == 2 and elapsed < 2.0


def test_view_save_into_a_missing_folder_is_refused_before_any_work(capsys, tmp_path):
    path = tmp_path / "frames.bin"
    path.write_bytes(frame(0))
    rc, out, err, kind, elapsed = run(["stream", "--source", path, *BASE, "--view-save",
                                       tmp_path / "no" / "view.rrd"], capsys)
    check(rc, out, err, kind, needle=str(tmp_path / "no"))
    assert rc == 2 and out == "" and elapsed < 2.0


def test_view_on_a_headless_machine_warns_and_keeps_the_summary(capsys, monkeypatch, tmp_path):
    pytest.importorskip("rerun")
    for var in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setattr("sys.platform", "linux")
    path = tmp_path / "frames.bin"
    path.write_bytes(frame(0) + frame(1))
    rc, out, err, kind, elapsed = run(["stream", "--source", path, *BASE, "--view"], capsys)
    check(rc, out, err, kind)
    assert rc == 0 and summary(out)["processed"] == 2 and "no display" in err and elapsed < 5.0
