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
from . import messages as m

TOPICS = {"landmarks": "/echomark/landmarks", "echoes": "/echomark/echoes",
          "energyscape": "/echomark/energyscape", "raw": "/echomark/raw", "tf_static": "/tf_static"}
TOPIC_TYPES = {"landmarks": m.DETECTIONS_TYPE, "echoes": m.ECHOES_TYPE, "energyscape": m.ENERGYSCAPE_TYPE,
               "raw": m.RAW_FRAME_TYPE, "tf_static": m.TF_TYPE}
PDM_RATE_HZ = 4.5e6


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
    """

    def __init__(self, path, *, raw: bool = False, image_every: int = 0, image_encoding: str = "float32",
                 compression: str = "zstd"):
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
        self.path = Path(path)
        try:
            self._file = open(self.path, "wb")
        except OSError as exc:
            raise InputError(f"cannot write the log: {exc.strerror}", "check the folder exists and is writable",
                             str(self.path)) from None
        self._writer = Writer(self._file, compression=kinds[compression])
        self._schemas = {k: self._writer.register_msgdef(t, m.message_definition(t)) for k, t in TOPIC_TYPES.items()}
        self.raw, self.image_every, self.image_encoding = raw, image_every, image_encoding
        self.counts = {k: 0 for k in TOPICS}
        #: seconds spent building and encoding: detections + echoes, the image, raw frames
        self.seconds = {"detections": 0.0, "energyscape": 0.0, "raw": 0.0}
        self._frames = 0
        self._tf_written = False
        self._lock = threading.Lock()
        self.closed = False

    def _write(self, kind: str, message: dict, stamp_s: float) -> None:
        with self._lock:  # raw frames are logged from the reading thread, results from the processing one
            if self.closed:
                return
            self._writer.write_message(TOPICS[kind], self._schemas[kind], message, log_time=m.nanoseconds(stamp_s),
                                       publish_time=m.nanoseconds(stamp_s), sequence=self.counts[kind])
            self.counts[kind] += 1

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


def _open_reader(path):
    from mcap.reader import make_reader

    path = Path(path)
    if not path.is_file():
        raise InputError("no such file", "give an .mcap log written by `echomark stream --mcap`", str(path))
    fh = open(path, "rb")
    head = fh.read(8)
    fh.seek(0)
    if head != b"\x89MCAP0\r\n":
        fh.close()
        raise InputError("not an MCAP file (no MCAP magic at its start)", "give an .mcap log", str(path))
    return fh, make_reader(fh)


def read_raw_frames(path):
    """The raw frames of a log, in the order they were written (a generator).

    A log whose writer was killed has no summary: it is read from the start, and every frame in
    a complete chunk comes back before the error that says where it ends.
    """
    import struct

    from mcap.exceptions import McapError
    from mcap.reader import NonSeekingReader

    # a cut file: the mcap reader raises struct.error (or EOFError) where a record's bytes run out
    damaged = (McapError, struct.error, EOFError)
    store = m.typestore()
    n = 0

    def frames(reader):
        nonlocal n
        for schema, channel, message in reader.iter_messages(topics=[TOPICS["raw"]], log_time_order=False):
            try:
                msg = store.deserialize_cdr(message.data, m.RAW_FRAME_TYPE)
            except Exception as exc:  # noqa: BLE001 - any decoding failure of one message is the file's fault
                raise InputError(f"raw frame message {n + 1} cannot be decoded ({type(exc).__name__}: {str(exc)[:80]})",
                                 "re-record the log; the frames before it were read", str(path)) from None
            words = np.frombuffer(msg.words_le.tobytes(), "<u4").copy()
            stamp_s = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
            t = float(msg.temperature_c)
            n += 1
            yield RawFrame(int(msg.index), stamp_s, words, None if np.isnan(t) else t, msg.layout)

    fh, reader = _open_reader(path)
    try:
        try:
            yield from frames(reader)
        except damaged as exc:
            if n:  # damage after frames were given out: they cannot be taken back
                raise InputError(f"the log is damaged after {n} raw frames: {exc or type(exc).__name__}",
                                 "re-record it; the frames before the damage were read", str(path)) from None
            fh.seek(0)
            try:
                yield from frames(NonSeekingReader(fh))
            except damaged as exc2:
                raise InputError(f"the log ends early (damaged or its writer was killed) after {n} raw frames: "
                                 f"{exc2 or type(exc2).__name__}", "the frames before the damage were read",
                                 str(path)) from None
        if n == 0:
            raise InputError(f"the log has no raw frames (topic {TOPICS['raw']})",
                             "record with `echomark stream --mcap LOG --raw` to replay a log", str(path))
    finally:
        fh.close()


def recordings_from_mcap(path, *, geometry=None, temperature_c: float | None = None):
    """Each raw frame of a log decoded into a :class:`~echomark.sensor.recording.Recording`
    (timestamped with its arrival; the temperature logged with it unless ``temperature_c`` is given)."""
    from ..sensor.geometry import ertis_v3d1
    from ..sensor.pdm import PCM_FS_HZ, decode_pdm
    from ..sensor.recording import Recording

    geometry = geometry or ertis_v3d1()
    for f in read_raw_frames(path):
        temp = temperature_c if temperature_c is not None else (f.temperature_c if f.temperature_c is not None else 20.0)
        src = f"{path}#{f.index}"
        yield Recording(decode_pdm(f.words, n_channels=geometry.n_channels, source=src), PCM_FS_HZ, geometry=geometry,
                        temperature_c=temp, source=src, timestamp_s=f.stamp_s)
