"""Run the detector on a live stream of frames, in real time, counting everything that is lost.

Two threads: a reader (source -> :class:`~echomark.stream.framing.FrameParser` -> a bounded
queue) and the caller's thread, which decodes, detects and hands each result to the sinks.
Reading never waits for processing: when the queue is full the oldest unprocessed frame is
dropped and reported (``drop="oldest"``, the default for live sources); a file is read no faster
than it is processed (``drop="none"``), since nothing is lost by waiting for it.

Every frame the reader completes is accounted for exactly once: processed, dropped because
processing fell behind, or failed (its error reported). Frames that never arrived whole are
counted from the index gaps (:class:`~echomark.stream.framing.FramingStats`).

Watchdogs end (or, with ``reconnect``, restart) a connection that has given no frame for
``stall_timeout_s`` seconds (a peer that stopped, even in the middle of a frame) or has sent
``stall_bytes`` bytes without one (garbage, headers without footers, ``/dev/zero``); a reader
stuck inside a blocking call (a FIFO nobody writes to) is given up by the processing side. So
no source makes a run hang.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from ..errors import EchomarkError, InputError
from ..sensor.pdm_file import DEFAULT_WORDS
from .framing import FrameParser
from .sources import Source, SourceError, open_source

#: back-off between reconnection attempts: doubles from the first to the last
BACKOFF_S = (0.1, 5.0)
DROP_POLICIES = ("oldest", "none")
#: no frame for this long ends (or restarts) a connection
STALL_TIMEOUT_S = 10.0
#: this many frames' worth of bytes without a frame ends (or restarts) a connection (the first
#: frame of a connection may start anywhere: one frame's worth of skipped bytes is normal)
STALL_FRAMES = 4
#: a reader stuck this long past the stall timeout inside one call is given up (beyond the
#: 5 s a TCP connect may take)
BLOCKED_GRACE_S = 6.0
#: more than this fraction of frames dropped: processing is behind, the summary says what to try
BEHIND_FRACTION = 0.05
BEHIND_HINT = ("processing is behind: try --model paper, a coarser --grid, or fewer other jobs on the cores "
               "(or accept the drops)")


def stall_error(problem: str, *, frameless: bool) -> SourceError:
    """What a watchdog says when it ends a connection."""
    if frameless:
        fix = ("check that --frame-words is the sensor's setting and that the source sends eRTIS serial frames "
               "(header 0x51534E12 ... footer 0x2F418672); --stall-bytes sets the limit")
    else:
        fix = ("check that the sender is running and sending; --stall-timeout-s sets the limit, --reconnect "
               "reconnects")
    return SourceError(problem, fix)


@dataclass(frozen=True)
class FrameArrival:
    """A frame as it arrived: host wall clock (seconds since 1970) and monotonic clock."""

    index: int
    stamp_s: float
    arrived_s: float
    words: np.ndarray
    missing_before: int = 0
    previous_index_damaged: bool = False


class LatencyHistogram:
    """Latencies in 0.1 ms bins up to 10 s (flat memory however long the run): count, median, percentiles."""

    BIN_MS = 0.1

    def __init__(self, max_ms: float = 10_000.0):
        self.counts = np.zeros(int(max_ms / self.BIN_MS) + 1, np.int64)
        self.n = 0
        self.max_ms = 0.0

    def add(self, ms: float) -> None:
        self.counts[min(int(ms / self.BIN_MS), self.counts.size - 1)] += 1
        self.n += 1
        self.max_ms = max(self.max_ms, ms)

    def percentile(self, q: float) -> float | None:
        if not self.n:
            return None
        k = int(np.searchsorted(np.cumsum(self.counts), q / 100.0 * self.n, side="left"))
        return (k + 0.5) * self.BIN_MS

    def to_dict(self) -> dict:
        pct = {f"p{q}_ms": (None if self.percentile(q) is None else round(self.percentile(q), 2)) for q in (50, 90, 99)}
        return dict(count=self.n, median_ms=pct["p50_ms"], **pct, max_ms=round(self.max_ms, 2))


@dataclass
class StreamStats:
    """Counts of one run. ``received`` = ``processed`` + ``dropped`` + ``failed`` (+ frames still
    queued when the run was stopped, ``unprocessed``)."""

    received: int = 0
    processed: int = 0
    dropped: int = 0
    failed: int = 0
    unprocessed: int = 0
    reconnects: int = 0
    #: connection attempts that failed (refused, unresolvable, ...), with --reconnect
    failed_attempts: int = 0
    #: connections ended by a watchdog (no frame in time, or bytes without a frame)
    stalls: int = 0
    disconnected_s: float = 0.0
    framing: dict = field(default_factory=dict)
    latency: LatencyHistogram = field(default_factory=LatencyHistogram)
    wall_s: float = 0.0
    ended_because: str = ""
    #: why the reader stopped early (the source could not be opened, or it failed), else None
    error: Exception | None = None

    @property
    def dropped_fraction(self) -> float:
        return self.dropped / self.received if self.received else 0.0

    @property
    def behind_hint(self) -> str | None:
        """What to try when processing fell behind (more than 5 % of the frames dropped), else None."""
        return BEHIND_HINT if self.dropped_fraction > BEHIND_FRACTION else None

    def to_dict(self) -> dict:
        return dict(received=self.received, processed=self.processed, dropped=self.dropped, failed=self.failed,
                    unprocessed=self.unprocessed, missing=self.framing.get("missing_frames", 0),
                    dropped_fraction=round(self.dropped_fraction, 4), behind_hint=self.behind_hint,
                    reconnects=self.reconnects, failed_attempts=self.failed_attempts, stalls=self.stalls,
                    disconnected_s=round(self.disconnected_s, 3),
                    framing=self.framing, latency=self.latency.to_dict(), wall_s=round(self.wall_s, 3),
                    rate_hz=round(self.received / self.wall_s, 3) if self.wall_s > 0 else None,
                    ended_because=self.ended_because)


class FrameReader(threading.Thread):
    """The reading side: a thread that fills a bounded queue with whole frames.

    ``on_frame(arrival)`` (optional) is called on this thread for every frame as it arrives
    (e.g. to log the raw words), before it is queued. ``stall_timeout_s`` and ``stall_bytes``
    (None: :data:`STALL_FRAMES` frames' worth; 0 or None timeout: no watchdog) end a connection
    that gives no frame; ``reconnect_limit`` failed connection attempts in a row end the run.
    """

    def __init__(self, source: Source, *, frame_words: int = DEFAULT_WORDS, queue_frames: int = 2,
                 drop: str = "oldest", reconnect: bool = False, max_frames: int | None = None, on_frame=None,
                 stall_timeout_s: float | None = STALL_TIMEOUT_S, stall_bytes: int | None = None,
                 reconnect_limit: int | None = None, backoff_s: tuple = BACKOFF_S):
        super().__init__(name="echomark-reader", daemon=True)
        if drop not in DROP_POLICIES:
            raise InputError(f"drop policy {drop!r} is not one of {DROP_POLICIES}", "use --drop oldest or none")
        if not isinstance(queue_frames, int) or queue_frames < 1:
            raise InputError(f"queue length {queue_frames!r} is not a whole number >= 1", "give --queue-frames 2")
        self.source, self.parser = source, FrameParser(frame_words=frame_words)
        self.queue_frames, self.drop, self.reconnect, self.max_frames = queue_frames, drop, reconnect, max_frames
        self.on_frame = on_frame
        self.stall_timeout_s = stall_timeout_s or None
        self.stall_bytes = STALL_FRAMES * self.parser.frame_bytes if stall_bytes is None else (stall_bytes or None)
        self.reconnect_limit, self.backoff_s = reconnect_limit, backoff_s
        self._queue: deque[FrameArrival] = deque()
        #: what the processing side must report, in order: ("dropped", arrival), ("reconnected", seconds),
        #: ("reconnecting", {attempt, delay_s, reason, limit}), ("stalled", {reason, action})
        self._notices: deque = deque()
        self._cond = threading.Condition()
        self._halt = threading.Event()
        self.received = self.dropped = self.reconnects = self.failed_attempts = self.stalls = 0
        self.disconnected_s = 0.0
        self.error: Exception | None = None
        self.ended_because = ""
        self.done = False
        #: when the reader entered the call it is in (open or read), None between calls
        self._in_call_since: float | None = None
        #: the reader was given up, stuck in a call (see :meth:`_blocked`)
        self.abandoned = False

    # -- the reading thread ------------------------------------------------------------------
    def _call(self, fn):
        self._in_call_since = time.monotonic()
        try:
            return fn()
        finally:
            self._in_call_since = None

    def run(self) -> None:
        backoff, lost_at, failed = self.backoff_s[0], None, 0
        can_retry = self.reconnect and self.source.reconnectable
        try:
            while not self._halt.is_set():
                try:
                    self._call(self.source.open)
                except EchomarkError as exc:  # a bad file or option: no retry mends it
                    self.error, self.ended_because = exc, f"cannot open the source: {exc}"
                    return
                except ConnectionError as exc:
                    failed += 1
                    self.failed_attempts += self.source.reconnectable  # opening stdin is no connection attempt
                    if not can_retry:
                        self.error, self.ended_because = exc, f"cannot open the source: {exc}"
                        return
                    if self.reconnect_limit is not None and failed >= self.reconnect_limit:
                        self.error = exc
                        self.ended_because = (f"cannot open the source: gave up after {failed} failed connection "
                                              f"attempt(s) (--reconnect-limit {self.reconnect_limit}): {exc}")
                        return
                    self._notice(("reconnecting", dict(attempt=failed + 1, delay_s=round(backoff, 3),
                                                       reason=str(exc), limit=self.reconnect_limit)))
                    self._halt.wait(backoff)
                    backoff = min(2 * backoff, self.backoff_s[1])
                    continue
                if lost_at is not None:
                    gap = time.monotonic() - lost_at
                    self.reconnects += 1
                    self.disconnected_s += gap
                    self._notice(("reconnected", gap))
                before = self.received
                why, exc, stalled = self._read_until_closed()
                self.source.close()
                self.parser.reset()
                if stalled:
                    self.stalls += 1
                    self._notice(("stalled", dict(reason=str(exc), action="reconnecting" if can_retry else "ending")))
                if why == "stopped" or not can_retry:
                    self.ended_because = self.ended_because or why
                    # a watchdog's end is an error; so is a connection lost before any frame came
                    if exc is not None and (stalled or self.received == 0):
                        self.error = exc
                    return
                # a connection that gave no frame was no success: it counts towards the limit (a peer
                # that accepts and never sends would otherwise be retried forever)
                if self.received > before:
                    failed, backoff = 0, self.backoff_s[0]
                else:
                    failed += 1
                    if self.reconnect_limit is not None and failed >= self.reconnect_limit:
                        self.error = exc or SourceError(f"{why} before a frame", "check the sender")
                        self.ended_because = (f"gave up after {failed} connection(s) in a row without a frame "
                                              f"(--reconnect-limit {self.reconnect_limit}): {why}")
                        return
                lost_at = time.monotonic()
                self._notice(("reconnecting", dict(attempt=failed + 1, delay_s=round(backoff, 3),
                                                   reason="the connection stalled" if stalled else why,
                                                   limit=self.reconnect_limit)))
                self._halt.wait(backoff)
                backoff = min(2 * backoff, self.backoff_s[1])
            self.ended_because = self.ended_because or "stopped"
        except Exception as exc:  # never let the reader die silently: the processing side reports it
            self.error, self.ended_because = exc, f"reader failed: {type(exc).__name__}: {exc}"
        finally:
            self.parser.finish()
            try:
                self.source.close()
            except Exception:  # closing a broken source must not hide why it broke
                pass
            with self._cond:
                self.done = True
                self._cond.notify_all()

    def _read_until_closed(self) -> tuple[str, Exception | None, bool]:
        """Read one connection until it ends: (why, the error if any, whether a watchdog ended it)."""
        last_frame, frameless = time.monotonic(), 0
        while not self._halt.is_set():
            try:
                data = self._call(self.source.read)
            except ConnectionError as exc:
                return f"connection lost: {exc}", exc, False
            now = time.monotonic()
            if data:
                stamp = time.time()
                frames = self.parser.feed(data)
                frameless = 0 if frames else frameless + len(data)
                for f in frames:
                    self._put(FrameArrival(f.index, stamp, now, f.words, f.missing_before, f.previous_index_damaged))
                    if self.max_frames is not None and self.received >= self.max_frames:
                        self.ended_because = f"{self.max_frames} frames received"
                        self._halt.set()
                        return "stopped", None, False
                if frames:
                    last_frame = time.monotonic()
            elif data is not None:
                return "the source closed", None, False
            if self.stall_bytes and frameless >= self.stall_bytes:
                exc = stall_error(f"{frameless} bytes without a frame (--frame-words {self.parser.frame_words})",
                                  frameless=True)
                return f"stalled: {exc}", exc, True
            if self.stall_timeout_s and now - last_frame >= self.stall_timeout_s:
                partial = len(self.parser._buf)
                what = f" ({partial} bytes of an unfinished frame)" if partial else ""
                exc = stall_error(f"no frame for {now - last_frame:.1f} s{what}", frameless=False)
                return f"stalled: {exc}", exc, True
        return "stopped", None, False

    def _notice(self, item) -> None:
        with self._cond:
            self._notices.append(item)
            self._cond.notify_all()

    def _put(self, arrival: FrameArrival) -> None:
        if self.on_frame is not None:
            self.on_frame(arrival)
        with self._cond:
            if self.drop == "none":
                while len(self._queue) >= self.queue_frames and not self._halt.is_set():
                    self._cond.wait(0.1)
            elif len(self._queue) >= self.queue_frames:
                old = self._queue.popleft()
                self.dropped += 1
                self._notices.append(("dropped", FrameArrival(old.index, old.stamp_s, old.arrived_s,
                                                              np.empty(0, np.uint32), old.missing_before,
                                                              old.previous_index_damaged)))
            self._queue.append(arrival)
            self.received += 1
            self._cond.notify_all()

    def _blocked(self) -> bool:
        """Whether the reader has been stuck in one call (open or read) far past the stall timeout:
        the source blocks without a timeout of its own. It is then given up (the thread is a daemon)."""
        since = self._in_call_since
        if self.stall_timeout_s is None or since is None:
            return False
        waited = time.monotonic() - since
        if waited < self.stall_timeout_s + BLOCKED_GRACE_S:
            return False
        self.error = SourceError(f"the source gave nothing for {waited:.0f} s: it blocks (a FIFO nobody writes "
                                 "to, or a device that does not answer)",
                                 "check that the sender is running; --stall-timeout-s sets the limit")
        self.ended_because = f"stalled: {self.error}"
        self.stalls += 1
        self.abandoned = True
        self._halt.set()
        return True

    # -- the processing side -----------------------------------------------------------------
    def events(self):
        """What to handle next, in order, until the reader has ended and everything is handed out:
        ``("frame", FrameArrival)``, ``("dropped", FrameArrival)`` (words empty), ``("reconnected",
        seconds)``, ``("reconnecting", dict)`` or ``("stalled", dict)``."""
        while True:
            with self._cond:
                while not self._notices and not self._queue and not self.done:
                    self._cond.wait(0.2)
                    if self._blocked():
                        self._notices.append(("stalled", dict(reason=str(self.error), action="ending")))
                        self.done = True
                if self._notices:
                    item = self._notices.popleft()
                elif self._queue:
                    item = ("frame", self._queue.popleft())
                    self._cond.notify_all()
                else:
                    return
            yield item

    def stop(self) -> None:
        self._halt.set()
        with self._cond:
            self._cond.notify_all()

    def pending(self) -> int:
        with self._cond:
            return len(self._queue)


def default_drop_policy(source: Source) -> str:
    """``"none"`` for a regular file (it waits), ``"oldest"`` for everything live (sockets, serial
    ports, standard input, FIFOs)."""
    return "none" if source.kind == "file" and not getattr(source, "live", True) else "oldest"


def run_stream(source, handle, *, frame_words: int = DEFAULT_WORDS, drop: str | None = None, queue_frames: int = 2,
               reconnect: bool = False, max_frames: int | None = None, on_frame=None, stop=None,
               stall_timeout_s: float | None = STALL_TIMEOUT_S, stall_bytes: int | None = None,
               reconnect_limit: int | None = None, backoff_s: tuple = BACKOFF_S) -> StreamStats:
    """Read frames from ``source`` and call ``handle(kind, item)`` for each event, on this thread.

    ``kind`` is ``"frame"`` (item: a :class:`FrameArrival`), ``"dropped"``, ``"reconnected"``,
    ``"reconnecting"`` or ``"stalled"`` (see :meth:`FrameReader.events`; the watchdog and
    reconnection options are :class:`FrameReader`'s). ``handle`` returns False when it failed on
    the frame (it must not raise for a bad frame), else True or the frame's latency in ms (arrival
    to result, when it does more after the result, such as logging; True: the latency is taken on
    its return). Returns the run's :class:`StreamStats`; a
    ``KeyboardInterrupt`` (Ctrl-C) ends the run like the source ending (``ended_because ==
    "interrupted"``), so that the caller can close its files. ``stop`` (a ``threading.Event``),
    if given, is checked before every event and ends the run the same way once set: a signal
    handler that sets it as well as raising ``KeyboardInterrupt`` ends the run even where library
    code caught the exception.
    """
    src = open_source(source) if isinstance(source, str) else source
    reader = FrameReader(src, frame_words=frame_words, queue_frames=queue_frames,
                         drop=drop or default_drop_policy(src), reconnect=reconnect, max_frames=max_frames,
                         on_frame=on_frame, stall_timeout_s=stall_timeout_s, stall_bytes=stall_bytes,
                         reconnect_limit=reconnect_limit, backoff_s=backoff_s)
    stats = StreamStats()
    t0 = time.monotonic()
    reader.start()
    try:
        for kind, item in reader.events():
            if stop is not None and stop.is_set():
                raise KeyboardInterrupt
            if kind == "frame":
                ok = handle(kind, item)
                if ok is False:
                    stats.failed += 1
                else:
                    stats.processed += 1
                    # a handler that logs after its result says when the result was ready
                    stats.latency.add(ok if isinstance(ok, float) else (time.monotonic() - item.arrived_s) * 1e3)
            else:
                handle(kind, item)
    except KeyboardInterrupt:
        reader.ended_because = "interrupted"
    finally:
        reader.stop()
        reader.join(timeout=0.1 if reader.abandoned else 2.0)  # a stuck reader will not end: do not wait
        stats.received, stats.dropped = reader.received, reader.dropped
        stats.unprocessed = reader.pending()
        stats.reconnects, stats.disconnected_s = reader.reconnects, reader.disconnected_s
        stats.failed_attempts, stats.stalls = reader.failed_attempts, reader.stalls
        stats.framing = reader.parser.stats.to_dict()
        stats.wall_s = time.monotonic() - t0
        stats.ended_because = reader.ended_because
        stats.error = reader.error
    return stats
