"""The vendor's raw format: 1-bit PDM words, serial frames and ``.bin`` files.

A measurement is a 1-D array of little-endian ``uint32`` words, one word per PDM clock tick at
4.5 MHz; bit ``k`` (least significant first) is microphone ``k``'s 1-bit sample. A ``.bin`` file
holds the bare words; a serial frame wraps them in a header, an index and a footer
(``../shared/reference/SENSOR_FACTS.md``).

>>> import numpy as np
>>> frame = build_serial_frame(np.zeros(WORD_BLOCK, np.uint32), index=7)
>>> index, words = parse_serial_frame(frame)
>>> index, words.size
(7, 32768)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError

#: a measurement is a whole number of these blocks of words
WORD_BLOCK = 32768
#: the vendor's default measurement: 36.4 ms at 4.5 MHz
DEFAULT_WORDS = 163840
SERIAL_HEADER = 0x51534E12
SERIAL_FOOTER = 0x2F418672
N_BITS = 32
#: a .bin larger than this is not one measurement (the default is 655,360 bytes)
MAX_FILE_BYTES = 256 * 1024 * 1024


def _check_words(words, source: str | None) -> np.ndarray:
    words = np.asarray(words)
    if words.dtype.kind not in "ui" or words.dtype.itemsize != 4:
        raise InputError(f"PDM words must be 32-bit unsigned integers, got dtype {words.dtype}",
                         "give the raw uint32 words the sensor sent", source)
    if words.ndim != 1:
        raise InputError(f"PDM words must be a 1-D array, got shape {words.shape}", "give the words as one sequence",
                         source)
    if words.size == 0:
        raise InputError("the recording is empty (0 PDM words)", "check that the measurement was saved", source)
    if words.size % WORD_BLOCK:
        raise InputError(
            f"{words.size} PDM words is not a multiple of {WORD_BLOCK}: the recording is truncated or not an eRTIS "
            "measurement",
            f"a default measurement is {DEFAULT_WORDS} words ({DEFAULT_WORDS * 4} bytes)",
            source,
        )
    return words.astype("<u4", copy=False)


def encode_pdm(bits) -> np.ndarray:
    """Pack 1-bit streams (C, T) of 0/1 (C <= 32) into PDM words (T,), channel ``k`` in bit ``k``."""
    bits = np.asarray(bits)
    if bits.ndim != 2 or bits.shape[0] > N_BITS:
        raise InputError(f"bits must have shape (channels <= 32, T), got {bits.shape}",
                         "give one row of 0/1 samples per microphone")
    full = np.zeros((bits.shape[1], N_BITS), np.uint8)
    full[:, : bits.shape[0]] = bits.T != 0
    return np.packbits(full, axis=1, bitorder="little").view("<u4").ravel()


def parse_serial_frame(words, *, source: str | None = None) -> tuple[int, np.ndarray]:
    """Split a serial frame (header, index, words, footer) into ``(index, words)``."""
    w = np.asarray(words).astype("<u4", copy=False)
    if w.size < 3 or int(w[0]) != SERIAL_HEADER:
        raise InputError(f"not a serial frame: first word is not the header 0x{SERIAL_HEADER:08X}",
                         "give a whole frame as the sensor sends it (header, index, words, footer)", source)
    if int(w[-1]) != SERIAL_FOOTER:
        raise InputError(
            f"serial frame has no footer 0x{SERIAL_FOOTER:08X}: the frame is truncated",
            "re-read the frame from the serial link",
            source,
        )
    return int(w[1]), _check_words(w[2:-1], source)


def build_serial_frame(words, index: int = 0) -> np.ndarray:
    """Wrap PDM words in a serial frame."""
    words = _check_words(words, None)
    return np.concatenate([np.array([SERIAL_HEADER, index & 0xFFFFFFFF], "<u4"), words, np.array([SERIAL_FOOTER], "<u4")])


def read_pdm_file(path) -> tuple[np.ndarray, int | None]:
    """Read a vendor ``.bin``: bare PDM words, or one serial frame. Returns ``(words, index or None)``."""
    path = Path(path)
    try:
        if not path.is_file():  # a FIFO or a device would block or never end
            raise InputError("not a regular file", "give a .bin measurement file", str(path))
        size = path.stat().st_size
        if size > MAX_FILE_BYTES:
            raise InputError(f"{size} bytes is far more than one measurement ({DEFAULT_WORDS * 4} bytes by default)",
                             "give one measurement per file", str(path))
        raw = path.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read file: {exc.strerror}", "check the path and its permissions", str(path)) from None
    if len(raw) == 0:
        raise InputError("file is empty", "the measurement was not written", str(path))
    if len(raw) % 4:
        raise InputError(
            f"file size {len(raw)} bytes is not a whole number of 32-bit words: the file is truncated",
            f"copy the whole measurement ({DEFAULT_WORDS * 4} bytes by default)", str(path),
        )
    words = np.frombuffer(raw, dtype="<u4")
    if words.size >= 3 and int(words[0]) == SERIAL_HEADER and (words.size - 3) % WORD_BLOCK == 0:
        index, payload = parse_serial_frame(words, source=str(path))
        return payload, index
    return _check_words(words, str(path)), None


def write_pdm_file(path, words, *, index: int | None = None) -> None:
    """Write PDM words as a bare ``.bin`` (or a serial frame if ``index`` is given), atomically."""
    words = _check_words(words, str(path))
    data = words if index is None else build_serial_frame(words, index)
    path = Path(path)
    tmp = path.with_name(path.name + ".partial")
    tmp.write_bytes(data.astype("<u4").tobytes())
    tmp.replace(path)
