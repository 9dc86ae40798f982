"""Serial frames out of a byte stream: find them, check them, resynchronise, count what is lost.

The eRTIS sends each measurement as header ``0x51534E12``, a ``uint32`` index, the PDM words and
footer ``0x2F418672`` (little endian). A frame carries no length: it comes from the sensor's
settings (``frame_words``, 163,840 by default). A frame is taken when a header is followed by a
footer exactly where the length puts it; otherwise the parser skips to the next header and
counts the bytes it skipped. Bytes flipped inside the words cannot be seen (the frame has no
checksum); flipped in the header, the index or the footer they cost that frame, and the index
gap says so.

>>> import numpy as np
>>> from echomark.sensor.pdm_file import build_serial_frame
>>> frames = [build_serial_frame(np.full(32768, k, np.uint32), index=k).tobytes() for k in range(4)]
>>> stream = frames[0] + frames[1][:1000] + frames[2] + b"noise" + frames[3]
>>> parser = FrameParser(frame_words=32768)
>>> [(f.index, f.missing_before) for f in parser.feed(stream)]
[(0, 0), (2, 1), (3, 0)]
>>> parser.stats.skipped_bytes, parser.stats.missing_frames
(1005, 1)
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from ..errors import InputError
from ..sensor.pdm_file import DEFAULT_WORDS, SERIAL_FOOTER, SERIAL_HEADER, WORD_BLOCK

HEADER_BYTES = SERIAL_HEADER.to_bytes(4, "little")
FOOTER_BYTES = SERIAL_FOOTER.to_bytes(4, "little")
#: an index this far past the expected one is a restart or a damaged index, not lost frames
MAX_INDEX_GAP = 100_000


@dataclass
class FramingStats:
    """What the parser saw. ``missing_frames`` counts frames the index gaps say were never
    received (damaged, cut short or lost on the link); ``index_jumps`` counts indices that went
    backwards or jumped by more than :data:`MAX_INDEX_GAP` (a sensor restart), which are not
    counted as missing; ``damaged_indices`` counts single frames whose index was damaged."""

    frames: int = 0
    bytes_in: int = 0
    skipped_bytes: int = 0
    resyncs: int = 0
    missing_frames: int = 0
    index_jumps: int = 0
    #: frames whose index was damaged (it jumped, and the next frame continued from before it)
    damaged_indices: int = 0
    #: bytes of an unfinished frame thrown away at the end of the stream or a reconnection
    truncated_bytes: int = 0
    gaps: list = field(default_factory=list)  # (last index, next index) of the latest gaps, at most 100

    def to_dict(self) -> dict:
        d = asdict(self)
        d["gaps"] = [list(g) for g in self.gaps]
        return d


@dataclass(frozen=True)
class Frame:
    """One frame: its index, its words (``uint32``), the frames missing just before it, and whether
    the frame before it turned out to have a damaged index (its index and gap were wrong; the
    counts have been corrected)."""

    index: int
    words: np.ndarray
    missing_before: int = 0
    previous_index_damaged: bool = False


def check_frame_words(frame_words) -> int:
    if isinstance(frame_words, bool) or not isinstance(frame_words, (int, np.integer)) or frame_words <= 0 \
            or frame_words % WORD_BLOCK:
        raise InputError(f"frame length {frame_words!r} words is not a positive multiple of {WORD_BLOCK}",
                         f"give the sensor's measurement length in words (--frame-words; default {DEFAULT_WORDS})")
    return int(frame_words)


class FrameParser:
    """Incremental frame parser: :meth:`feed` it bytes as they arrive, it returns whole frames.

    Memory is bounded: it holds at most one frame's bytes plus the latest chunk.
    """

    def __init__(self, *, frame_words: int = DEFAULT_WORDS):
        self.frame_words = check_frame_words(frame_words)
        self.frame_bytes = 4 * (self.frame_words + 3)
        self.stats = FramingStats()
        self._buf = bytearray()
        self._last_index: int | None = None
        self._prev_index: int | None = None
        self._provisional = 0
        self._jumped = False
        self._skipping = False

    def _skip(self, n: int) -> None:
        if n <= 0:
            return
        self.stats.skipped_bytes += n
        if not self._skipping:
            self.stats.resyncs += 1
            self._skipping = True

    def _account(self, index: int) -> int:
        # A jump followed by an index that continues from before it was one damaged index (a
        # flipped byte), not lost frames: the provisional gap is taken back. The damaged frame
        # itself has gone out with its wrong index and gap (it cannot be known until the next one).
        prev, last = self._prev_index, self._last_index
        self._prev_index, self._last_index = last, index
        if last is None:
            return 0
        step = (index - last) & 0xFFFFFFFF  # the sensor's counter wraps at 2^32
        jumped, self._jumped = self._jumped, False
        if step == 1:
            self._provisional = 0
            return 0
        if 1 < step <= MAX_INDEX_GAP:
            self.stats.missing_frames += step - 1
            self.stats.gaps = (self.stats.gaps + [(last, index)])[-100:]
            self._provisional = step - 1
            return step - 1
        back = None if prev is None else (index - prev) & 0xFFFFFFFF
        if back is not None and 2 <= back <= MAX_INDEX_GAP:
            self.stats.damaged_indices += 1
            if jumped:  # that jump was the damaged index, not a restart
                self.stats.index_jumps -= 1
            if self._provisional:
                self.stats.missing_frames -= self._provisional
                self.stats.gaps = self.stats.gaps[:-1]
            self._provisional = back - 2
            if back > 2:
                self.stats.missing_frames += back - 2
                self.stats.gaps = (self.stats.gaps + [(prev, index)])[-100:]
            self._prev_index = prev  # the damaged index is no reference for the next frame
            return back - 2
        self.stats.index_jumps += 1
        self._provisional = 0
        self._jumped = True
        return 0

    def feed(self, data) -> list[Frame]:
        """Add bytes; return the frames completed by them, in order."""
        buf = self._buf
        buf += data
        self.stats.bytes_in += len(data)
        fb = self.frame_bytes
        pos, out = 0, []
        while len(buf) - pos >= 4:
            if buf[pos:pos + 4] != HEADER_BYTES:
                j = buf.find(HEADER_BYTES, pos + 1)
                if j < 0:  # keep 3 bytes that may start a header
                    keep = max(pos, len(buf) - 3)
                    self._skip(keep - pos)
                    pos = keep
                    break
                self._skip(j - pos)
                pos = j
                continue
            if len(buf) - pos < fb:
                break  # wait for the rest
            if buf[pos + fb - 4:pos + fb] != FOOTER_BYTES:
                # a damaged frame (or a header pattern inside the words): look for the next header
                j = buf.find(HEADER_BYTES, pos + 1)
                j = len(buf) - 3 if j < 0 else j
                self._skip(j - pos)
                pos = j
                continue
            index = int.from_bytes(buf[pos + 4:pos + 8], "little")
            words = np.frombuffer(buf, "<u4", count=self.frame_words, offset=pos + 8).copy()  # one copy
            self._skipping = False
            damaged_before = self.stats.damaged_indices
            missing = self._account(index)
            out.append(Frame(index, words, missing, self.stats.damaged_indices != damaged_before))
            self.stats.frames += 1
            pos += fb
        del buf[:pos]
        return out

    def reset(self) -> None:
        """The stream broke (a reconnection): drop the unfinished frame, counting its bytes."""
        self.stats.truncated_bytes += len(self._buf)
        self._buf.clear()
        self._skipping = False

    def finish(self) -> None:
        """The stream ended: count what is left of an unfinished frame."""
        self.reset()
