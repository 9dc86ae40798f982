"""The live sensor: framing, sources, the real-time runner, the sensor simulator, faults (issue 14)."""

from __future__ import annotations

import io
import json
import os
import sys
import threading
import time
import tracemalloc

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from echomark import cli
from echomark.errors import InputError
from echomark.sensor.pdm_file import build_serial_frame
from echomark.stream import FaultPlan, FrameParser, FramePool, SensorSimulator, render_pool, run_stream
from echomark.stream.framing import HEADER_BYTES
from echomark.stream.sources import CHUNK_BYTES, open_source

SMALL = 32768  # words per frame in the framing tests: the smallest legal frame


def _frame(index: int, words: int = SMALL, fill: int | None = None) -> bytes:
    rng = np.random.default_rng(index)
    w = rng.integers(0, 2**32, words, dtype=np.uint64).astype(np.uint32) if fill is None else np.full(words, fill,
                                                                                                       np.uint32)
    return build_serial_frame(w, index=index).tobytes()


def _feed_in_chunks(parser, data: bytes, seed: int = 0):
    rng = np.random.default_rng(seed)
    out, i = [], 0
    while i < len(data):
        n = int(rng.integers(1, 200_000))
        out += parser.feed(data[i:i + n])
        i += n
    return out


# -- framing --------------------------------------------------------------------------------

def test_clean_stream_in_any_chunking_gives_every_frame_bit_exact():
    frames = [_frame(k) for k in range(6)]
    parser = FrameParser(frame_words=SMALL)
    out = _feed_in_chunks(parser, b"".join(frames))
    assert [f.index for f in out] == list(range(6))
    for f, raw in zip(out, frames):
        assert f.words.tobytes() == raw[8:-4]
    s = parser.stats
    assert (s.frames, s.skipped_bytes, s.resyncs, s.missing_frames, s.index_jumps) == (6, 0, 0, 0, 0)


def test_removed_bytes_cost_one_frame_and_the_gap_says_so():
    frames = [_frame(k) for k in range(5)]
    damaged = frames[2][:1000] + frames[2][1016:]  # 16 bytes gone from the middle of frame 2
    parser = FrameParser(frame_words=SMALL)
    out = parser.feed(b"".join(frames[:2] + [damaged] + frames[3:]))
    assert [(f.index, f.missing_before) for f in out] == [(0, 0), (1, 0), (3, 1), (4, 0)]
    assert parser.stats.skipped_bytes == len(damaged)
    assert parser.stats.resyncs == 1 and parser.stats.missing_frames == 1 and parser.stats.gaps == [(1, 3)]


@pytest.mark.parametrize("where, lost", [(0, True), (2, True), (5, False), (100, False), (-1, True)])
def test_flipped_byte_in_header_or_footer_loses_the_frame_in_the_index_or_words_does_not(where, lost):
    frames = [bytearray(_frame(k)) for k in range(4)]
    frames[1][where] ^= 0xFF
    parser = FrameParser(frame_words=SMALL)
    out = parser.feed(b"".join(frames))
    if lost:  # header (bytes 0-3) or footer (the last 4)
        assert [f.index for f in out] == [0, 2, 3] and parser.stats.missing_frames == 1
    elif where < 8:  # the index: received, its index damaged, nothing counted missing, the next frame says so
        assert len(out) == 4 and out[1].index != 1
        assert parser.stats.missing_frames == 0 and parser.stats.damaged_indices == 1
        assert [f.previous_index_damaged for f in out] == [False, False, True, False]
    else:  # inside the words: received with the damage (a frame has no checksum)
        assert [f.index for f in out] == [0, 1, 2, 3]
        assert out[1].words.tobytes() == bytes(frames[1][8:-4])


def test_cut_frame_garbage_and_a_truncated_end_are_counted():
    a, b, c = _frame(0), _frame(1), _frame(2)
    parser = FrameParser(frame_words=SMALL)
    out = parser.feed(b"xyz" + a + b[: len(b) // 2] + c + c[:100])
    parser.finish()
    assert [(f.index, f.missing_before) for f in out] == [(0, 0), (2, 1)]
    assert parser.stats.skipped_bytes == 3 + len(b) // 2
    assert parser.stats.truncated_bytes == 100


def test_index_wraps_and_restarts_are_not_counted_as_lost_frames():
    parser = FrameParser(frame_words=SMALL)
    out = parser.feed(b"".join(_frame(i, fill=0) for i in (2**32 - 2, 2**32 - 1, 0, 1)) +
                      b"".join(_frame(i, fill=0) for i in (0, 1)))  # wraps at 2^32, then the sensor restarts
    assert [f.index for f in out] == [2**32 - 2, 2**32 - 1, 0, 1, 0, 1]
    assert parser.stats.missing_frames == 0 and parser.stats.index_jumps == 1


def test_header_pattern_inside_the_words_does_not_break_sync():
    words = np.zeros(SMALL, np.uint32)
    words[100] = int.from_bytes(HEADER_BYTES, "little")  # a false header inside frame 0
    data = build_serial_frame(words, index=0).tobytes() + _frame(1)
    parser = FrameParser(frame_words=SMALL)
    assert [f.index for f in parser.feed(data)] == [0, 1]


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 7 * (SMALL * 4 + 12)), st.integers(1, 64)), max_size=6),
       st.sampled_from([-1, 1]), st.integers(0, 2**31))
def test_any_bytes_removed_or_inserted_never_crash_and_every_frame_given_is_an_original(edits, sign, seed):
    # all removals or all insertions: a removal and an insertion in one frame that keep its length
    # give a frame with its header, index and footer intact and other words, which no parser can
    # tell from the original (a frame has no checksum)
    edits = [(at, sign * n) for at, n in edits]
    originals = [_frame(k) for k in range(7)]
    data = bytearray(b"".join(originals))
    rng = np.random.default_rng(seed)
    for at, n in sorted(edits, reverse=True):
        at = min(at, len(data))
        if n < 0:
            del data[at:at - n]
        else:
            data[at:at] = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
    parser = FrameParser(frame_words=SMALL)
    out = _feed_in_chunks(parser, bytes(data), seed)
    parser.finish()
    for f in out:  # whatever is given out is a whole original frame
        assert f.words.tobytes() == originals[f.index][8:-4]
    if out:
        idx = [f.index for f in out]
        assert idx == sorted(idx)
        assert len(out) + parser.stats.missing_frames == idx[-1] - idx[0] + 1
    assert parser.stats.bytes_in == len(data)


def test_frame_length_is_validated():
    for bad in (0, 1000, -32768, 2.5, True):
        with pytest.raises(InputError, match="multiple of 32768"):
            FrameParser(frame_words=bad)


# -- sources ----------------------------------------------------------------------------------

@pytest.mark.parametrize("spec, match", [("tcp://nohost", "tcp://HOST:PORT"), ("tcp://h:99999", "tcp://HOST:PORT"),
                                         ("udp://h:1", "unknown scheme"), ("/no/such/file.bin", "no such file"),
                                         ("serial:", "names no device"), ("", "no source")])
def test_bad_sources_say_what_is_wrong(spec, match):
    with pytest.raises(InputError, match=match):
        open_source(spec)


def test_serial_source_reads_frames_through_pyserial():
    src = open_source("serial:loop://")
    src.open()
    try:
        # a loop-back port: what is written is read (its buffer is small: write from another thread)
        threading.Thread(target=src._handle.write, args=(_frame(0) + _frame(1),), daemon=True).start()
        parser, out, t0 = FrameParser(frame_words=SMALL), [], time.monotonic()
        # pyserial's loop:// queues and reads byte by byte (seconds for two frames on a loaded machine):
        # the deadline only ends a broken read, the loop ends when both frames are in
        while len(out) < 2 and time.monotonic() - t0 < 30:
            data = src.read()
            if data:
                out += parser.feed(data)
        assert [f.index for f in out] == [0, 1]
    finally:
        src.close()


def test_stdin_source(monkeypatch):
    r, w = os.pipe()
    data = _frame(0) + _frame(1) + _frame(2)

    def write():
        with os.fdopen(w, "wb") as fh:
            fh.write(data)

    threading.Thread(target=write).start()
    monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(os.fdopen(r, "rb")))
    seen = []
    stats = run_stream("-", lambda kind, item: seen.append(item.index) or True, frame_words=SMALL, drop="none")
    assert seen == [0, 1, 2] and stats.received == 3 and stats.ended_because == "the source closed"


# -- the runner and the simulator --------------------------------------------------------------

@pytest.fixture(scope="module")
def pool():
    """Two pre-rendered default frames: a landmark scene and an empty one."""
    p = render_pool(2, seed=23, empty_fraction=0.5)
    assert [t["class_name"] for t in p.truths] == ["R55", "empty"]
    return FramePool(p.words, p.truths, p.config)


@pytest.fixture(scope="module")
def small_pool(pool):
    """The same frames cut to one 32,768-word block (fast to send, for the runner's tests)."""
    return FramePool(pool.words[:, :SMALL].copy(), pool.truths, pool.config)


def test_a_stop_flag_ends_the_run_even_when_the_interrupt_was_swallowed(small_pool):
    """``run_stream(stop=event)``: a signal handler sets the event as well as raising
    KeyboardInterrupt; if library code catches the exception (here the handler itself does), the
    run still ends at the next frame, as interrupted."""
    import threading

    sim = SensorSimulator(small_pool, rate_hz=50.0)  # until stopped
    sim.start()
    stop, seen = threading.Event(), []

    def handle(kind, item):
        seen.append(item.index)
        if len(seen) == 3:
            stop.set()
            try:
                raise KeyboardInterrupt  # what the handler raises, swallowed on its way up
            except KeyboardInterrupt:
                pass
        return True

    try:
        stats = run_stream(sim.address, handle, frame_words=SMALL, stop=stop)
    finally:
        sim.stop()
    assert stats.ended_because == "interrupted" and len(seen) == 3


def test_sensor_simulator_sends_the_pool_at_its_rate_with_counting_indices(small_pool):
    sim = SensorSimulator(small_pool, rate_hz=50.0, frames=10)
    sim.start()
    seen = []
    stats = run_stream(sim.address, lambda kind, item: seen.append((item.index, item.words.copy())) or True,
                       frame_words=SMALL)
    assert stats.received == 10 and stats.processed == 10 and stats.dropped == 0
    idx = [i for i, _ in seen]
    # one frame per period: indices only rise, and the only gaps are frames the simulated sensor
    # itself counted as late (a loaded machine; it then skips them, as the real sensor does)
    gaps = np.diff(idx) - 1
    assert (gaps >= 0).all() and gaps.sum() == sim.stats.late_frames
    for k, (_, words) in enumerate(seen):  # the pool in the order sent
        assert np.array_equal(words, small_pool.words[k % 2])
    assert 9 / 50 * 0.8 < stats.wall_s < 9 / 50 * 3 + 1.0


def test_a_sender_faster_than_the_processor_drops_the_oldest_and_counts_every_frame(small_pool):
    sim = SensorSimulator(small_pool, rate_hz=0, frames=40)  # flat out
    sim.start()
    done, dropped = [], []

    def slow(kind, item):
        if kind == "dropped":
            dropped.append(item.index)
            return False
        time.sleep(0.02)
        done.append(item.index)
        return True

    stats = run_stream(sim.address, slow, frame_words=SMALL, queue_frames=2)
    assert stats.received == 40 and stats.dropped > 0
    assert stats.processed + stats.dropped + stats.failed + stats.unprocessed == stats.received
    assert sorted(done + dropped) == list(range(40))  # each frame exactly once: processed or reported dropped
    assert set(done).isdisjoint(dropped) and done == sorted(done)


def test_hangups_reconnect_and_the_gap_is_counted(small_pool):
    sim = SensorSimulator(small_pool, rate_hz=100.0, frames=15, faults=FaultPlan(hangup_every=5))
    sim.start()
    events = []
    stats = run_stream(sim.address, lambda kind, item: events.append(kind) or kind == "frame", frame_words=SMALL,
                       reconnect=True, max_frames=15)
    assert stats.received == 15 and stats.reconnects == 2 and events.count("reconnected") == 2
    # the simulated sensor went on measuring while the reader reconnected (>= 0.1 s back-off at 100 Hz):
    # two gaps of several frames; on a loaded machine the sensor may also fall a frame or two behind
    # within a connection (it then skips them, as the real one does), counted as its late frames
    missing = [b - a - 1 for a, b in stats.framing["gaps"]]
    assert len([m for m in missing if m >= 5]) == 2 and stats.framing["missing_frames"] >= 2 * 5
    assert sum(m for m in missing if m < 5) <= sim.stats.late_frames
    assert stats.disconnected_s >= 0.2


def test_without_reconnect_a_hangup_ends_the_run(small_pool):
    sim = SensorSimulator(small_pool, rate_hz=100.0, frames=15, faults=FaultPlan(hangup_every=5))
    sim.start()
    stats = run_stream(sim.address, lambda kind, item: True, frame_words=SMALL)
    sim.stop()
    assert stats.received == 5 and stats.ended_because == "the source closed"


def test_faulty_link_loses_only_the_damaged_frames(small_pool):
    faults = FaultPlan(drop_bytes_every=4, cut_every=7, seed=3)
    sim = SensorSimulator(small_pool, rate_hz=0, frames=30, faults=faults)
    sim.start()
    seen = []
    stats = run_stream(sim.address, lambda kind, item: seen.append(item.index) or True, frame_words=SMALL, drop="none")
    damaged = {k for k in range(30) if k % 4 == 0 and k or k % 7 == 0 and k}
    assert seen == [k for k in range(30) if k not in damaged]
    # damaged frames at the end have no later index to show the gap; all the others are counted
    assert stats.framing["missing_frames"] == len(damaged)
    runs = sum(1 for k in damaged if k - 1 not in damaged)  # neighbouring damaged frames: one resync
    assert stats.framing["resyncs"] == runs == 8


def test_nothing_listening_is_an_error_not_a_hang():
    stats = run_stream("tcp://127.0.0.1:9", lambda kind, item: True)
    assert stats.received == 0 and "cannot open the source" in stats.ended_because


def test_ctrl_c_ends_the_run_with_final_counts(small_pool):
    sim = SensorSimulator(small_pool, rate_hz=200.0, frames=50)
    sim.start()
    n = []

    def interrupt_at_third(kind, item):
        n.append(item.index)
        if len(n) == 3:
            raise KeyboardInterrupt
        return True

    stats = run_stream(sim.address, interrupt_at_third, frame_words=SMALL)
    sim.stop()
    assert stats.ended_because == "interrupted" and stats.processed == 2 and len(n) == 3


def test_memory_stays_flat_over_a_long_run(small_pool):
    sim = SensorSimulator(small_pool, rate_hz=0, frames=600)
    sim.start()
    marks = {}

    def handle(kind, item):
        if item.index in (100, 599):
            marks[item.index] = tracemalloc.get_traced_memory()[0]
        return True

    tracemalloc.start()
    try:
        run_stream(sim.address, handle, frame_words=SMALL, drop="none")
    finally:
        tracemalloc.stop()
    # 500 frames of 128 kB passed between the marks; what stays must be a tiny fraction of that
    assert marks[599] - marks[100] < 2 * CHUNK_BYTES


def test_frame_pool_round_trips_without_pickles(tmp_path, small_pool):
    path = tmp_path / "pool.npz"
    small_pool.save(path)
    back = FramePool.load(path)
    assert np.array_equal(back.words, small_pool.words) and back.truths == small_pool.truths
    (tmp_path / "bad.npz").write_bytes(b"not a pool")
    with pytest.raises(InputError, match="not a frame pool"):
        FramePool.load(tmp_path / "bad.npz")


# -- end to end: the CLI on the simulator, the log read back --------------------------------

def test_stream_cli_detects_the_pool_logs_mcap_and_the_log_replays(pool, tmp_path, capsys):
    from rosbags.highlevel import AnyReader

    sim = SensorSimulator(pool, rate_hz=0, frames=6)  # flat out; --drop none: the reader keeps pace by waiting
    sim.start()
    log = tmp_path / "run.mcap"
    rc = cli.main(["stream", "--source", sim.address, "--json", "--mcap", str(log), "--raw", "--image-every", "2",
                   "--drop", "none"])
    assert rc == 0
    lines = [json.loads(s) for s in capsys.readouterr().out.splitlines()]
    frames = [r for r in lines if r["type"] == "frame"]
    summary = lines[-1]
    assert summary["type"] == "summary" and summary["received"] == 6 and summary["processed"] == 6
    assert [f["index"] for f in frames] == list(range(6))
    truth = pool.truths[0]
    for f in frames[0::2]:  # the landmark scene: its dish, at its range
        best = [lm for lm in f["landmarks"] if not lm["low_confidence"]]
        assert best and best[0]["class_name"] == truth["class_name"]
        assert abs(best[0]["range_m"] - truth["range_m"]) < 0.10
        assert best[0]["timestamp_s"] == f["timestamp_s"]
    assert all(not [lm for lm in f["landmarks"] if not lm["low_confidence"]] for f in frames[1::2])  # empty scene
    assert summary["mcap"]["messages"] == {"landmarks": 6, "echoes": 6, "energyscape": 3, "raw": 6, "tf_static": 1}

    # every message reads back with rosbags (its definitions from the log) ...
    counts = {}
    with AnyReader([log]) as reader:
        for conn, _, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            if conn.topic == "/echomark/landmarks":
                assert msg.header.frame_id == "ertis"
    assert counts == {"/echomark/landmarks": 6, "/echomark/echoes": 6, "/echomark/energyscape": 3,
                      "/echomark/raw": 6, "/tf_static": 1}
    # ... and with mcap-ros2-support's decoder
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(log, "rb") as fh:
        decoded = list(make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages())
    assert len(decoded) == 22

    # the log replays: `echomark detect` on it finds what the live run found, frame for frame
    assert cli.main(["detect", str(log), "--json"]) == 0
    replay = [json.loads(s) for s in capsys.readouterr().out.splitlines()]
    assert len(replay) == 6
    for live, again in zip(frames, replay):
        assert [lm["class_name"] for lm in again["landmarks"]] == [lm["class_name"] for lm in live["landmarks"]]
        assert [lm["range_m"] for lm in again["landmarks"]] == pytest.approx([lm["range_m"] for lm in live["landmarks"]])


def test_stream_cli_reads_a_file_of_frames_with_damage(pool, tmp_path, capsys):
    path = tmp_path / "frames.bin"
    a = build_serial_frame(pool.words[0], index=7).tobytes()
    b = build_serial_frame(pool.words[1], index=8).tobytes()
    c = build_serial_frame(pool.words[0], index=9).tobytes()
    path.write_bytes(a + b[:5000] + c)
    assert cli.main(["stream", "--source", str(path), "--json"]) == 0
    lines = [json.loads(s) for s in capsys.readouterr().out.splitlines()]
    assert [(r["index"], r["missing_before"]) for r in lines if r["type"] == "frame"] == [(7, 0), (9, 1)]
    assert lines[-1]["missing"] == 1 and lines[-1]["framing"]["skipped_bytes"] == 5000


def test_stream_cli_refuses_bad_options(capsys):
    assert cli.main(["stream", "--source", "udp://x:1"]) == 2
    assert "unknown scheme" in capsys.readouterr().err
    assert cli.main(["stream", "--source", "-", "--frame-words", "1000"]) == 2
    assert cli.main(["stream", "--source", "tcp://127.0.0.1:9"]) == 2
    err = capsys.readouterr().err
    assert "cannot open the source" in err and "listening there?" in err  # what to check, not only what failed


def test_stream_cli_says_when_a_source_holds_no_frame(small_pool, tmp_path, capsys):
    """A vendor .bin measurement (bare PDM words, no serial framing) or a frame of another
    --frame-words is no frame: exit 2 with the reason, not a summary of 0 frames and exit 0."""
    bare = tmp_path / "scene.bin"
    small_pool.words[0].tofile(bare)
    assert cli.main(["stream", "--source", str(bare)]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith(f"echomark: error: {bare}: no sensor frame in it") and "echomark detect" in err
    framed = tmp_path / "framed.bin"
    framed.write_bytes(build_serial_frame(small_pool.words[0], index=0).tobytes() * 2)
    assert cli.main(["stream", "--source", str(framed)]) == 2  # the default --frame-words is not this pool's
    assert "--frame-words" in capsys.readouterr().err
    assert cli.main(["stream", "--source", str(framed), "--frame-words", str(SMALL), "--json"]) == 0
    assert [json.loads(s)["type"] for s in capsys.readouterr().out.splitlines()].count("frame") == 2
    assert cli.main(["detect", "/no/such/log.mcap"]) == 2


def test_stream_cli_live_view_to_a_rerun_file(small_pool, pool, tmp_path, capsys):
    pytest.importorskip("rerun")  # the [view] extra (in the test extra, so this runs in CI)
    sim = SensorSimulator(pool, rate_hz=0, frames=4)
    sim.start()
    out = tmp_path / "view.rrd"
    assert cli.main(["stream", "--source", sim.address, "--drop", "none", "--view-save", str(out),
                     "--view-image-every", "2"]) == 0
    assert "4 frames received, 4 processed" in capsys.readouterr().err
    assert out.stat().st_size > 100_000  # two energyscape images (214 kB each before compression) and the points


def test_view_needs_a_destination():
    pytest.importorskip("rerun")
    from echomark.stream.view import RerunView

    with pytest.raises(InputError, match="somewhere to go"):
        RerunView(spawn=False)


def test_sensor_sim_along_a_robot_path_serves_the_drive(tmp_path):
    from echomark.stream.sensor_sim import render_path_pool

    pool = render_path_pool(3, path="loop", seed=1, length_m=16.0)
    poses = np.array([t["pose"] for t in pool.truths])
    step = np.hypot(*np.diff(poses[:, :2], axis=0).T)
    assert np.allclose(step, 0.5 / 27.5, rtol=0.05)  # one sensor period of driving at 0.5 m/s apart
    assert len(pool.config["map"]["landmarks"]) == 10 and all(len(t["landmarks"]) == 10 for t in pool.truths)
    pool.save(tmp_path / "path.npz")
    assert FramePool.load(tmp_path / "path.npz").config["path"] == "loop"
    with pytest.raises(InputError, match="figure8, loop or corridor"):
        render_path_pool(2, path="spiral")


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
@pytest.mark.slow
def test_ctrl_c_or_sigterm_closes_the_log_cleanly(small_pool, tmp_path, sig):
    import signal
    import subprocess

    from echomark.ros2 import read_raw_frames

    sim = SensorSimulator(small_pool, rate_hz=20.0)  # until stopped
    sim.start()
    log = tmp_path / "run.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "echomark", "stream", "--source", sim.address, "--frame-words",
                             str(SMALL), "--mcap", str(log), "--raw", "--json"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        lines = []
        while len(lines) < 5:  # a few frames processed
            line = proc.stdout.readline()
            assert line, proc.stderr.read()
            lines.append(json.loads(line))
        proc.send_signal(getattr(signal, sig))
        out, err = proc.communicate(timeout=30)
    finally:
        sim.stop()
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    summary = json.loads(out.splitlines()[-1])
    assert summary["type"] == "summary" and summary["ended_because"] == "interrupted"
    frames = list(read_raw_frames(log))  # the log was finished: its summary is there, every frame reads back
    assert len(frames) == summary["received"] >= 5


def test_drop_policy_waits_for_files_and_drops_for_live_sources(tmp_path):
    from echomark.stream.runner import default_drop_policy

    (tmp_path / "f.bin").write_bytes(_frame(0))
    os.mkfifo(tmp_path / "fifo")
    assert default_drop_policy(open_source(str(tmp_path / "f.bin"))) == "none"
    assert default_drop_policy(open_source(str(tmp_path / "fifo"))) == "oldest"
    assert default_drop_policy(open_source("-")) == "oldest"
    assert default_drop_policy(open_source("tcp://127.0.0.1:5000")) == "oldest"
