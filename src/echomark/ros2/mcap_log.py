"""MCAP logs of echomark's results (ROS 2 messages, CDR), written with ``mcap`` + ``mcap-ros2-support``.

Topics (all stamped with the host's wall clock at the frame's arrival, the ROS convention):

=========================  ======================================  =====================================
topic                      type                                    what
=========================  ======================================  =====================================
``/echomark/landmarks``    ``vision_msgs/msg/Detection3DArray``     every processed frame, even when empty
``/echomark/echoes``       ``sensor_msgs/msg/PointCloud2``          the echo candidates, every processed frame
``/echomark/energyscape``  ``marine_acoustic_msgs/msg/ProjectedSonarImage``  every ``image_every``-th frame
``/echomark/raw``          ``echomark_msgs/msg/PdmFrame``           every received frame, if ``raw=True``
``/tf_static``             ``tf2_msgs/msg/TFMessage``               once: ``ertis`` -> ``ertis_sonar``
=========================  ======================================  =====================================

A log with raw frames replays: :func:`read_raw_frames` and :func:`recordings_from_mcap` (which
``echomark detect log.mcap`` uses) give them back bit for bit.

>>> import tempfile, numpy as np
>>> from pathlib import Path
>>> path = Path(tempfile.mkdtemp()) / "log.mcap"
>>> with McapLog(path, raw=True) as log:
...     log.write_raw(np.arange(32768, dtype=np.uint32), index=3, stamp_s=10.0)
>>> [(f.index, f.stamp_s, f.words[:3].tolist()) for f in read_raw_frames(path)]
[(3, 10.0, [0, 1, 2])]
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..schema import PDM_FS_HZ
from . import messages as m

TOPICS = {"landmarks": "/echomark/landmarks", "echoes": "/echomark/echoes",
          "energyscape": "/echomark/energyscape", "raw": "/echomark/raw", "tf_static": "/tf_static"}
TOPIC_TYPES = {"landmarks": m.DETECTIONS_TYPE, "echoes": m.ECHOES_TYPE, "energyscape": m.ENERGYSCAPE_TYPE,
               "raw": m.RAW_FRAME_TYPE, "tf_static": m.TF_TYPE}
PDM_RATE_HZ = PDM_FS_HZ  # what the raw frames record as their rate
#: seconds between flushes of a log being written (see :class:`McapLog`)
FLUSH_EVERY_S = 1.0


class McapLog:
    """An MCAP log being written; a context manager (closing it writes the summary).

    Parameters
    ----------
    path : output ``.mcap``
    raw : bool, default False
        Also log every received frame's PDM words (``/echomark/raw``, 0.66 MB a frame before
        compression), so that the log can be replayed.
    image_every : int, default 0
        Log the energyscape of every ``image_every``-th processed frame (0: never).
    image_encoding : "float32" or "uint8"
        See :func:`echomark.ros2.messages.energyscape_message`.
    compression : "zstd", "lz4" or "none"
    flush_every_s : float, default 1.0
        The longest a message waits in memory: the chunk in progress is closed and written, and the
        file flushed, this often (and whenever a chunk reaches 1 MB), so that a killed writer loses
        at most the last ``flush_every_s`` of the log. 0 writes every message as it comes
        (one chunk each: larger, slower logs).

    Notes
    -----
    A log is an MCAP file from its first moment (the header is flushed when it opens). Until
    :meth:`close` writes the summary, the seeking readers (``mcap.reader.make_reader`` on a
    file, rosbags) cannot open it; :func:`read_raw_frames` reads it from the start, and
    :func:`echomark.ros2.repair_mcap` rewrites what is complete of it as a whole log.
    """

    def __init__(self, path, *, raw: bool = False, image_every: int = 0, image_encoding: str = "float32",
                 compression: str = "zstd", flush_every_s: float = FLUSH_EVERY_S):
        from mcap.writer import CompressionType
        from mcap_ros2.writer import Writer

        if image_encoding not in m.IMAGE_DTYPES:
            raise InputError(f"image encoding {image_encoding!r} is not one of {sorted(m.IMAGE_DTYPES)}",
                             "use float32 or uint8")
        if not isinstance(image_every, int) or image_every < 0:
            raise InputError(f"image_every must be a whole number >= 0, got {image_every!r}",
                             "0 logs no image, 1 every frame, 10 every tenth")
        kinds = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        if compression not in kinds:
            raise InputError(f"compression {compression!r} is not one of {sorted(kinds)}", "use zstd (the default)")
        if (not isinstance(flush_every_s, (int, float)) or isinstance(flush_every_s, bool)
                or not 0 <= flush_every_s <= 3600):
            raise InputError(f"flush_every_s must be a number of seconds in 0..3600, got {flush_every_s!r}",
                             "1 (the default) loses at most the last second of a killed log")
        self.path = Path(path)
        try:
            self._file = open(self.path, "wb")
        except OSError as exc:
            raise InputError(f"cannot write the log: {exc.strerror}", "check the folder exists and is writable",
                             str(self.path)) from None
        self._writer = Writer(self._file, compression=kinds[compression])
        # mcap's own Writer.flush() (mcap >= 1.2) closes the chunk in progress, writes it with its
        # message index and flushes the file: a flushed log is a valid MCAP up to that point with no
        # summary, so nothing written before a flush is lost if the process is killed. The ROS 2
        # writer keeps the mcap writer in ``_writer`` and has no flush of its own.
        self._mcap = self._writer._writer
        self._schemas = {k: self._writer.register_msgdef(t, m.message_definition(t)) for k, t in TOPIC_TYPES.items()}
        self.flush_every_s = float(flush_every_s)
        self._file.flush()  # the header: the file is an MCAP (with no message yet) from now on
        self._unflushed = 0
        self._flushed_at = time.monotonic()
        self.raw, self.image_every, self.image_encoding = raw, image_every, image_encoding
        self.counts = {k: 0 for k in TOPICS}
        #: seconds spent building and encoding: detections + echoes, the image, raw frames
        self.seconds = {"detections": 0.0, "energyscape": 0.0, "raw": 0.0}
        self._frames = 0
        self._tf_written = False
        self._lock = threading.Lock()
        self.closed = False
        #: chunks written by a flush (rather than by reaching 1 MB or by close)
        self.flushes = 0
        # a timer thread flushes a quiet log too (a source that stalls must not hold the last
        # results in memory); writes flush when they find the interval over
        self._stop = threading.Event()
        self._flusher = None
        if self.flush_every_s > 0:
            self._flusher = threading.Thread(target=self._flush_loop, name="echomark-mcap-flush", daemon=True)
            self._flusher.start()

    def _flush_locked(self) -> None:
        self._mcap.flush()
        self._unflushed = 0
        self._flushed_at = time.monotonic()
        self.flushes += 1

    def _flush_loop(self) -> None:
        while not self._stop.wait(min(self.flush_every_s / 4, 0.25)):
            with self._lock:
                if self.closed:
                    return
                if self._unflushed and time.monotonic() - self._flushed_at >= self.flush_every_s:
                    self._flush_locked()

    def flush(self) -> None:
        """Write the chunk in progress and flush the file now (the log stays open)."""
        with self._lock:
            if not self.closed and self._unflushed:
                self._flush_locked()

    def _write(self, kind: str, message: dict, stamp_s: float) -> None:
        with self._lock:  # raw frames are logged from the reading thread, results from the processing one
            if self.closed:
                return
            self._writer.write_message(TOPICS[kind], self._schemas[kind], message, log_time=m.nanoseconds(stamp_s),
                                       publish_time=m.nanoseconds(stamp_s), sequence=self.counts[kind])
            self.counts[kind] += 1
            self._unflushed += 1
            if time.monotonic() - self._flushed_at >= self.flush_every_s:
                self._flush_locked()

    def _check_open(self):
        if self.closed:
            raise InputError("the log is closed", "open a new McapLog", str(self.path))

    def write_result(self, *, stamp_s: float, landmarks, result, index: int | None = None) -> None:
        """Log one processed frame: its landmarks, its echo candidates and (every ``image_every``
        frames) its energyscape. ``result``: the frame's :class:`~echomark.frontend.FrontEndResult`."""
        self._check_open()
        if not self._tf_written:
            self._write("tf_static", m.static_transform_message(stamp_s), stamp_s)
            self._tf_written = True
        t0 = time.perf_counter()
        self._write("landmarks", m.detections_message(landmarks, stamp_s=stamp_s, frame_index=index), stamp_s)
        self._write("echoes", m.echoes_message(result.echoes, stamp_s=stamp_s), stamp_s)
        t1 = time.perf_counter()
        self.seconds["detections"] += t1 - t0
        if self.image_every and self._frames % self.image_every == 0:
            self._write("energyscape", m.energyscape_message(result, stamp_s=stamp_s, encoding=self.image_encoding),
                        stamp_s)
            self.seconds["energyscape"] += time.perf_counter() - t1
        self._frames += 1

    def write_raw(self, words, *, index: int, stamp_s: float, temperature_c: float | None = None,
                  n_channels: int = 32, layout: str = "ertis_v3d1") -> None:
        """Log one received frame's PDM words (if the log was opened with ``raw=True``)."""
        self._check_open()
        if not self.raw:
            return
        t0 = time.perf_counter()
        self._write("raw", m.raw_frame_message(words, index=index, stamp_s=stamp_s, pdm_rate_hz=PDM_RATE_HZ,
                                               n_channels=n_channels, layout=layout, temperature_c=temperature_c),
                    stamp_s)
        self.seconds["raw"] += time.perf_counter() - t0

    def close(self) -> None:
        """Write the summary and close the file (idempotent)."""
        self._stop.set()
        with self._lock:
            if self.closed:
                return
            self.closed = True
            try:
                self._writer.finish()
            finally:
                self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


@dataclass(frozen=True)
class RawFrame:
    """A raw measurement read back from a log."""

    index: int
    stamp_s: float
    words: np.ndarray
    temperature_c: float | None
    layout: str


class DamagedLogWarning(UserWarning):
    """A log ends early or holds a damaged record: the frames before it were read."""


def read_raw_frames(path, *, on_damage=None):
    """The raw frames of a log, in the order they were written (a generator).

    The log is read from its start, chunk by chunk, so a log whose writer was killed (no
    summary) or whose file was cut or damaged gives back every frame of its complete chunks: a
    damaged chunk is skipped and reading goes on at the next valid one (see
    :func:`echomark.ros2.repair.scan_records`). Where it ends early or was damaged, ``on_damage``
    is called once, after the last frame, with a sentence saying where and how much was lost
    (default: a :class:`DamagedLogWarning`).

    Raises
    ------
    InputError
        The file is not an MCAP log, or it holds no raw frame (none logged, or the damage comes
        before the first).
    """
    import warnings

    from .repair import ScanState, open_log, scan_records
    from mcap.records import Channel, Message

    store = m.typestore()
    fh, size = open_log(path)
    state = ScanState(size=size)
    n, undecodable, raw_channels = 0, 0, set()
    try:
        for r in scan_records(fh, state):
            if isinstance(r, Channel) and r.topic == TOPICS["raw"]:
                raw_channels.add(r.id)
            if not (isinstance(r, Message) and r.channel_id in raw_channels):
                continue
            try:
                msg = store.deserialize_cdr(r.data, m.RAW_FRAME_TYPE)
                words = np.frombuffer(msg.words_le.tobytes(), "<u4").copy()
            except Exception:  # noqa: BLE001 - a message that checks but does not decode: skip it, count it
                undecodable += 1
                continue
            stamp_s = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
            t = float(msg.temperature_c)
            n += 1
            yield RawFrame(int(msg.index), stamp_s, words, None if np.isnan(t) else t, msg.layout)
    finally:
        fh.close()
    if n == 0:
        if state.skipped or state.orphans:
            raise InputError(f"no raw frame of the log can be read: {state.damage()}",
                             "nothing in it can be replayed; re-record it", str(path))
        if state.problem:
            raise InputError(f"the log ends early before any raw frame: {state.problem}",
                             "nothing in it can be replayed; re-record it", str(path))
        raise InputError(f"the log has no raw frames (topic {TOPICS['raw']})",
                         "record with `echomark stream --mcap LOG --raw` to replay a log", str(path))
    if state.problem or state.skipped or state.orphans or undecodable:
        # bytes per frame of what was read: how many frames the lost bytes were, about
        per_frame = state.read_bytes / n

        def about(nbytes):
            k = round(nbytes / per_frame) if per_frame else 0
            return f"about {k} frame(s)" if k else "less than a frame"

        parts = [f"{n} raw frame(s) read"]
        if state.skipped:
            parts.append(f"the log is damaged in the middle ({about(state.skipped_bytes)} lost): "
                         + state.skipped_text())
        if state.orphans:
            parts.append(f"{state.orphans} message(s) of channels defined only in a damaged stretch are lost")
        if state.problem and not state.lost_bytes:
            parts.append("the log was not closed by its writer (killed?), so it has no summary"
                         + ("" if state.skipped or state.orphans else ": that is all it holds")
                         + " (what came after its last flush is lost)")
        elif state.problem:
            parts.append(f"the log ends early at byte {state.end:,} of {size:,}: {state.problem}; "
                         f"the last {state.lost_bytes:,} bytes lost ({about(state.lost_bytes)})")
        if undecodable:
            parts.append(f"{undecodable} raw frame message(s) do not decode and were skipped")
        text = f"{path}: " + "; ".join(parts) + f" (`echomark mcap-repair {path} --out FIXED.mcap` rewrites it whole)"
        if on_damage is None:
            warnings.warn(text, DamagedLogWarning, stacklevel=2)
        else:
            on_damage(text)


def recordings_from_mcap(path, *, geometry=None, temperature_c: float | None = None, on_damage=None):
    """Each raw frame of a log decoded into a :class:`~echomark.sensor.recording.Recording`
    (timestamped with its arrival; the temperature logged with it unless ``temperature_c`` is given).
    A damaged log is read as :func:`read_raw_frames` does (``on_damage`` is passed on)."""
    from ..sensor.geometry import ertis_v3d1
    from ..sensor.pdm import PCM_FS_HZ, decode_pdm
    from ..sensor.recording import Recording

    geometry = geometry or ertis_v3d1()
    for f in read_raw_frames(path, on_damage=on_damage):
        temp = temperature_c if temperature_c is not None else (f.temperature_c if f.temperature_c is not None else 20.0)
        src = f"{path}#{f.index}"
        yield Recording(decode_pdm(f.words, n_channels=geometry.n_channels, source=src), PCM_FS_HZ, geometry=geometry,
                        temperature_c=temp, source=src, timestamp_s=f.stamp_s)
