"""An ``echomark stream --mcap`` log is never lost (issue 29): flushed, recoverable, read when damaged.

The oracle:

- **SIGKILL.** ``echomark stream --source - --mcap LOG --json`` (with and without ``--raw``) is fed
  frames at 25 Hz and killed with SIGKILL about 3 s after its first processed frame. Every frame
  whose JSON line was read more than ``FLUSH_EVERY_S + SLACK_S`` before the kill has its
  results (``/echomark/landmarks``, matched by stamp) in the log that ``repair_mcap`` rewrites,
  and that log opens in mcap's seeking reader (with a summary) and in rosbags' ``AnyReader``,
  which agree on every count. With ``--raw``, ``read_raw_frames`` of the killed log gives every
  such frame's words bit for bit and warns (:class:`DamagedLogWarning`); ``echomark detect`` of
  it (cut again, in the middle of a chunk) analyses every complete frame and prints exactly one
  ``echomark: warning:`` line about the log; localize's reader does the same.
- **Cut anywhere.** A log cut at any offset (every chunk boundary, one byte either side of it,
  and points inside the header, chunks and summary) gives back exactly the frames whose chunk
  record lies wholly before the cut, in order, bit for bit; never a traceback. A cut log warns;
  the whole log does not; a cut before the first complete frame is an ``InputError``. The
  repaired copy of each cut holds the same frames and opens with the seeking reader.
- **Damaged in the middle.** A chunk with 100 flipped bytes, or a chunk length of 2^63, is
  skipped: the frames before AND after it come back (one warning says what was skipped, where),
  and the repaired log opens in the seeking reader with exactly those. Where nothing can be
  recovered (random bytes after the header; the only definition of the channels damaged in a log
  with no summary) ``repair_mcap`` is an ``InputError``, as for a magic-only file.
- **Not a file.** A named pipe or a folder is "not a regular file", never opened.
- **Never overwritten.** ``repair_mcap`` refuses an existing output and its own input, and
  leaves no partial file behind.
- **Flush.** A log open for ``flush_every_s`` holds what was written before it, on disk, without
  the writer's help.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from echomark import cli
from echomark.errors import InputError
from echomark.ros2 import TOPICS, DamagedLogWarning, McapLog, read_raw_frames, repair_mcap
from echomark.ros2.mcap_log import FLUSH_EVERY_S
from echomark.ros2.messages import nanoseconds
from echomark.sensor.pdm_file import build_serial_frame

WORDS = 32768  # the smallest legal frame: fast to send, decode and log
RATE_HZ = 25.0
RUN_S = 2.5  # processed frames before the kill
SLACK_S = 0.75  # the flush timer's tick and a loaded machine's scheduling


def _words(index: int) -> np.ndarray:
    return np.random.default_rng(index).integers(0, 2**32, WORDS, dtype=np.uint64).astype(np.uint32)


class _KilledRun:
    """One ``echomark stream`` fed from a thread, killed with SIGKILL once it has run ``RUN_S``."""

    def __init__(self, log, raw: bool):
        self.log, self.raw = log, raw
        cmd = [sys.executable, "-m", "echomark", "stream", "--source", "-", "--frame-words", str(WORDS), "--mcap",
               str(log), "--json"] + (["--raw"] if raw else [])
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        self.frames = []  # (monotonic time the JSON line was read, timestamp_s, index)
        self.t_kill = None
        self._stop = threading.Event()
        self._feeder = threading.Thread(target=self._feed, daemon=True)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._feeder.start()
        self._reader.start()

    def _feed(self):
        k = 0
        try:
            while not self._stop.is_set():
                self.proc.stdin.write(build_serial_frame(_words(k), index=k).tobytes())
                self.proc.stdin.flush()
                k += 1
                time.sleep(1 / RATE_HZ)
        except OSError:  # the process was killed
            pass

    def _read(self):
        for line in self.proc.stdout:
            rec = json.loads(line)
            if rec.get("type") != "frame":
                continue
            now = time.monotonic()
            self.frames.append((now, rec["timestamp_s"], rec["index"]))
            if now - self.frames[0][0] >= RUN_S:
                self.t_kill = time.monotonic()
                self.proc.send_signal(signal.SIGKILL)
                break

    def wait(self, timeout=60):
        self._reader.join(timeout)
        self._stop.set()
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(10)
        self.stderr = self.proc.stderr.read().decode()
        assert self.t_kill is not None, f"no frame processed: {self.stderr[-2000:]}"
        assert self.proc.returncode == -signal.SIGKILL
        return self

    def must_survive(self):
        """The frames processed long enough before the kill that their results must be on disk."""
        return [(ts, i) for t, ts, i in self.frames if t <= self.t_kill - FLUSH_EVERY_S - SLACK_S]


@pytest.fixture(scope="module")
def killed(tmp_path_factory):
    """Both runs at once, so that the start-up and the detector's warm-up are paid once."""
    d = tmp_path_factory.mktemp("killed")
    runs = {raw: _KilledRun(d / f"{'raw' if raw else 'results'}.mcap", raw) for raw in (False, True)}
    return {raw: run.wait() for raw, run in runs.items()}


def _seeking(path):
    """Per topic, the log times (s) of a log read with mcap's seeking reader (it needs the summary)."""
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes and summary.statistics
        out = {}
        for _, channel, message in reader.iter_messages():
            out.setdefault(channel.topic, []).append(message.log_time)
        assert {t: len(v) for t, v in out.items()} == {
            summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
    return out


def _rosbags_counts(path):
    from rosbags.highlevel import AnyReader

    with AnyReader([path]) as reader:
        counts = {}
        for conn, _, data in reader.messages():
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            reader.deserialize(data, conn.msgtype)  # every message decodes
    return counts


@pytest.mark.parametrize("raw", [False, True], ids=["results", "raw"])
@pytest.mark.slow
def test_sigkill_loses_at_most_the_last_second(killed, raw, tmp_path, capsys):
    run = killed[raw]
    must = run.must_survive()
    assert len(must) >= 10, run.frames  # the run was long enough to mean something
    fixed = tmp_path / "fixed.mcap"
    report = repair_mcap(run.log, fixed)
    assert not report["complete"] and report["problem"]
    times = _seeking(fixed)
    stamps = set(times[TOPICS["landmarks"]])
    missing = [i for ts, i in must if nanoseconds(ts) not in stamps]
    assert not missing, f"results of frames {missing} lost ({len(stamps)} of {len(run.frames)} kept)"
    assert len(times[TOPICS["echoes"]]) >= len(must)
    assert _rosbags_counts(fixed) == {t: len(v) for t, v in times.items()} == report["messages"]
    print(f"\nSIGKILL {'--raw' if raw else 'results only'}: {len(run.frames)} frames processed, "
          f"{len(stamps)} results recovered ({len(must)} required), {report['bytes_lost']} bytes lost at the end")
    if not raw:
        return
    with pytest.warns(DamagedLogWarning, match="not closed|ends early"):
        frames = list(read_raw_frames(run.log))
    got = {f.index for f in frames}
    assert {i for _, i in must} <= got
    assert [f.index for f in frames] == sorted(got) and all(np.array_equal(f.words, _words(f.index)) for f in frames)
    assert len(times[TOPICS["raw"]]) == len(frames)


@pytest.mark.slow
def test_detect_and_localize_read_every_complete_frame_of_a_killed_log(killed, tmp_path, capsys):
    data = killed[True].log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 5])  # in the middle of a chunk, a few frames in
    with pytest.warns(DamagedLogWarning):
        n = len(list(read_raw_frames(cut)))
    assert n >= 1
    capsys.readouterr()
    assert cli.main(["detect", str(cut), "--json"]) == 0
    out, err = capsys.readouterr()
    assert len([json.loads(line) for line in out.splitlines()]) == n
    lines = [e for e in err.splitlines() if str(cut) in e and "echomark: warning:" in e]
    assert len(lines) == 1 and "ends early" in lines[0] and "mcap-repair" in lines[0], err
    assert "Traceback" not in err
    recs = list(cli._drive_recordings(cut, None, None))  # what localize --recordings reads
    assert len(recs) == n and all(r.timestamp_s for r in recs)
    assert capsys.readouterr().err.count("echomark: warning:") == 1


def test_mcap_repair_command(killed, tmp_path, capsys):
    out = tmp_path / "fixed.mcap"
    assert cli.main(["mcap-repair", str(killed[False].log), "--out", str(out), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["messages"][TOPICS["landmarks"]] == len(_seeking(out)[TOPICS["landmarks"]])
    assert cli.main(["mcap-repair", str(killed[False].log), "--out", str(out)]) == 2  # exists: refused
    assert "exists" in capsys.readouterr().err
    before = killed[False].log.read_bytes()
    assert cli.main(["mcap-repair", str(killed[False].log), "--out", str(killed[False].log)]) == 2
    err = capsys.readouterr().err  # refused by the CLI's output check or by repair_mcap itself
    assert ("being repaired" in err or "also an input" in err) and killed[False].log.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fixed.mcap"]  # no partial file left


# -- in-process: cuts and damage -------------------------------------------------------------

N_FRAMES = 12


@pytest.fixture(scope="module")
def whole(tmp_path_factory):
    """A closed log of raw frames, one chunk each, and where each chunk record ends."""
    from mcap.reader import make_reader

    path = tmp_path_factory.mktemp("whole") / "whole.mcap"
    with McapLog(path, raw=True, flush_every_s=0) as log:  # 0: every message its own chunk
        for k in range(N_FRAMES):
            log.write_raw(_words(k), index=k, stamp_s=1000.0 + k)
    with open(path, "rb") as fh:
        ends = sorted(c.chunk_start_offset + c.chunk_length for c in make_reader(fh).get_summary().chunk_indexes)
    assert len(ends) == N_FRAMES
    return path, path.read_bytes(), ends


def _offsets(data, ends):
    rng = np.random.default_rng(0)
    points = {0, 1, 7, 8, 9, 20, len(data) - 1, len(data) - 8, len(data)}
    for e in ends:
        points |= {e - 1, e, e + 1}
    points |= set(rng.integers(0, len(data), 25).tolist())
    return sorted(p for p in points if 0 <= p <= len(data))


def test_a_log_cut_anywhere_gives_back_the_frames_before_the_cut(whole, tmp_path):
    import warnings

    from mcap.reader import make_reader

    path, data, ends = whole
    for cut in _offsets(data, ends):
        p = tmp_path / f"cut{cut}.mcap"
        p.write_bytes(data[:cut])
        expect = sum(e <= cut for e in ends)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                frames = list(read_raw_frames(p))
            except InputError as exc:
                assert expect == 0, (cut, exc)
                assert "MCAP" in str(exc) or "before any raw frame" in str(exc) or "no raw frames" in str(exc)
                continue
        assert [f.index for f in frames] == list(range(expect)), cut
        assert all(np.array_equal(f.words, _words(f.index)) for f in frames)
        damaged = [w for w in caught if issubclass(w.category, DamagedLogWarning)]
        assert len(damaged) == (cut < len(data)), (cut, [str(w.message) for w in caught])
        fixed = tmp_path / f"fixed{cut}.mcap"
        report = repair_mcap(p, fixed)
        assert report["messages"].get(TOPICS["raw"], 0) == expect and report["bytes_lost"] == cut - report["bytes_read"]
        with open(fixed, "rb") as fh:
            assert sum(1 for _ in make_reader(fh).iter_messages()) == expect
    assert [f.index for f in read_raw_frames(path)] == list(range(N_FRAMES))


def _first_chunk(data):
    """The offset of the first chunk: just after the header record."""
    return 8 + 9 + int.from_bytes(data[9:17], "little")


def _one_warning(path):
    with pytest.warns(DamagedLogWarning) as caught:
        frames = list(read_raw_frames(path))
    damaged = [str(w.message) for w in caught if issubclass(w.category, DamagedLogWarning)]
    assert len(damaged) == 1, damaged
    return [f.index for f in frames], damaged[0], frames


def _seeking_indexes(path):
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        return [round(m.log_time / 1e9 - 1000) for _, _, m in make_reader(fh).iter_messages()]


@pytest.mark.parametrize("closed", [True, False], ids=["closed", "killed"])
def test_a_damaged_chunk_in_the_middle_is_skipped(whole, tmp_path, closed):
    path, data, ends = whole
    bad = bytearray(data if closed else data[: ends[-1]])  # killed: no summary
    for i in range(ends[5] - 200, ends[5] - 100):  # 100 bytes inside frame 5's chunk
        bad[i] ^= 0xFF
    p = tmp_path / "flipped.mcap"
    p.write_bytes(bytes(bad))
    expect = [k for k in range(N_FRAMES) if k != 5]
    got, text, frames = _one_warning(p)
    assert got == expect and all(np.array_equal(f.words, _words(f.index)) for f in frames)
    assert "damaged in the middle" in text and "CRC fails" in text and "about 1 frame(s) lost" in text
    report = repair_mcap(p, tmp_path / "fixed.mcap")
    [skip] = report["skipped"]
    assert ends[4] < skip["start"] < ends[5] < skip["stop"] < ends[6] and "CRC" in skip["why"]
    assert report["messages"] == {TOPICS["raw"]: N_FRAMES - 1} and not report["complete"]
    assert report["bytes_read"] + report["bytes_skipped"] + report["bytes_lost"] == len(bad)
    assert report["bytes_lost"] == 0 and report["bytes_skipped"] == skip["stop"] - skip["start"]
    assert _seeking_indexes(tmp_path / "fixed.mcap") == expect


def test_an_absurd_chunk_length_is_skipped_or_refused(whole, tmp_path):
    path, data, ends = whole
    bad = bytearray(data)
    c0 = _first_chunk(data)
    bad[c0 + 1:c0 + 9] = (2**63).to_bytes(8, "little")
    p = tmp_path / "len.mcap"
    p.write_bytes(bytes(bad))
    # closed: the summary defines the channels that frame 0's damaged chunk held
    got, text, _ = _one_warning(p)
    assert got == list(range(1, N_FRAMES)) and "runs past the end" in text
    report = repair_mcap(p, tmp_path / "fixed.mcap")
    assert report["messages"] == {TOPICS["raw"]: N_FRAMES - 1} and report["skipped"][0]["start"] == c0
    assert _seeking_indexes(tmp_path / "fixed.mcap") == list(range(1, N_FRAMES))
    # killed: the channels were defined only in that chunk, so not one message can be written
    k = tmp_path / "killed.mcap"
    k.write_bytes(bytes(bad[: ends[-1]]))
    with pytest.raises(InputError, match="nothing in it can be recovered") as exc:
        repair_mcap(k, tmp_path / "k.mcap")
    assert f"{N_FRAMES - 1} message(s) of channels defined only in a damaged stretch" in str(exc.value)
    with pytest.raises(InputError, match="no raw frame"):
        list(read_raw_frames(k))
    (tmp_path / "magic.mcap").write_bytes(data[:8])
    for src in (k, tmp_path / "magic.mcap"):  # the same answer, exit 2, for both
        assert cli.main(["mcap-repair", str(src), "--out", str(tmp_path / "o.mcap")]) == 2
    assert not (tmp_path / "k.mcap").exists() and not (tmp_path / "o.mcap").exists()


def test_random_bytes_after_the_header(whole, tmp_path):
    path, data, ends = whole
    c0 = _first_chunk(data)
    junk = np.random.default_rng(1).bytes(200_000)
    p = tmp_path / "random.mcap"
    p.write_bytes(data[:c0] + junk)
    with pytest.raises(InputError, match="nothing in it can be recovered"):
        repair_mcap(p, tmp_path / "fixed.mcap")
    with pytest.raises(InputError, match="before any raw frame"):
        list(read_raw_frames(p))
    # the same junk between two chunks: skipped with frame 3's message index, every frame read
    q = tmp_path / "between.mcap"
    q.write_bytes(data[: ends[2]] + junk + data[ends[2]:ends[-1]])
    got, text, _ = _one_warning(q)
    assert got == list(range(N_FRAMES)) and "less than a frame" not in text
    report = repair_mcap(q, tmp_path / "between_fixed.mcap")
    assert report["messages"] == {TOPICS["raw"]: N_FRAMES} and report["skipped"][0]["start"] == ends[2]
    assert report["bytes_skipped"] > len(junk) and not (tmp_path / "fixed.mcap").exists()


def test_a_pipe_or_folder_is_not_a_log(tmp_path, capsys):
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    for src in (fifo, tmp_path):
        with pytest.raises(InputError, match="not a regular file"):
            repair_mcap(src, tmp_path / "x.mcap")
        with pytest.raises(InputError, match="not a regular file"):
            list(read_raw_frames(src))
        assert cli.main(["mcap-repair", str(src), "--out", str(tmp_path / "x.mcap")]) == 2
        assert "not a regular file" in capsys.readouterr().err
    with pytest.raises(InputError, match="no such file"):
        repair_mcap(tmp_path / "none.mcap", tmp_path / "x.mcap")
    assert not (tmp_path / "x.mcap").exists()


def test_repair_never_overwrites(whole, tmp_path):
    path, data, _ = whole
    (tmp_path / "taken.mcap").write_bytes(b"keep")
    with pytest.raises(InputError, match="exists"):
        repair_mcap(path, tmp_path / "taken.mcap")
    assert (tmp_path / "taken.mcap").read_bytes() == b"keep"
    with pytest.raises(InputError, match="being repaired"):
        repair_mcap(path, path)
    assert path.read_bytes() == data
    with pytest.raises(InputError, match="folder"):
        repair_mcap(path, tmp_path / "no" / "x.mcap")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken.mcap"]


def test_an_open_log_is_on_disk_within_its_flush_interval(tmp_path):
    path = tmp_path / "open.mcap"
    log = McapLog(path, raw=True, flush_every_s=0.2)
    try:
        log.write_raw(_words(0), index=0, stamp_s=1.0)  # far below a chunk's 1 MB
        deadline = time.monotonic() + 5
        while log.flushes == 0 and time.monotonic() < deadline:  # the timer, not a later write, flushes it
            time.sleep(0.05)
        copy = tmp_path / "copy.mcap"
        copy.write_bytes(path.read_bytes())  # what a kill now would leave
        with pytest.warns(DamagedLogWarning, match="not closed"):
            assert [f.index for f in read_raw_frames(copy)] == [0]
    finally:
        log.close()
    assert [f.index for f in read_raw_frames(path)] == [0]
    with pytest.raises(InputError, match="flush_every_s"):
        McapLog(tmp_path / "x.mcap", flush_every_s=-1)
    assert not (tmp_path / "x.mcap").exists()
    assert os.path.getsize(path) > 0
