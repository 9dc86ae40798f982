"""The vendor's raw format: 1-bit PDM words at 4.5 MHz, and their decoding to 450 kHz PCM.

A measurement is a 1-D array of little-endian ``uint32`` words, one word per PDM clock tick;
bit ``k`` (least significant first) is microphone ``k``'s 1-bit sample. A ``.bin`` file holds
the bare words; a serial frame wraps them in a header, an index and a footer.

Decoding: each bit stream (0/1 read as -1/+1) is low-pass filtered with a 511-tap Kaiser FIR
(-6 dB at 100 kHz, ~86 dB stop band) and decimated by 10. The filter is centred (odd length),
so PCM sample ``n`` is the signal at exactly ``n / 450 kHz`` after the first PDM tick: no delay.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numba
import numpy as np
from scipy import signal

from ..errors import InputError

PDM_FS_HZ = 4.5e6
DECIMATION = 10
PCM_FS_HZ = PDM_FS_HZ / DECIMATION
WORD_BLOCK = 32768
DEFAULT_WORDS = 163840
SERIAL_HEADER = 0x51534E12
SERIAL_FOOTER = 0x2F418672
N_BITS = 32


@lru_cache(maxsize=4)
def decimation_filter(n_taps: int = 511, cutoff_hz: float = 100e3) -> np.ndarray:
    """The PDM -> PCM low-pass FIR (Kaiser window, beta 8.6), unit DC gain, read-only."""
    h = signal.firwin(n_taps, cutoff_hz, fs=PDM_FS_HZ, window=("kaiser", 8.6))
    h = h.astype(np.float32)
    h.setflags(write=False)
    return h


@numba.njit(parallel=True, fastmath=True, cache=True)
def _fir_decimate_bits(bits, h2, hcum, decim, n_out):  # pragma: no cover - compiled
    # bits: (T, C) uint8 in {0,1}; y = sum h (2b - 1) = sum (2h) b - sum h over the valid taps.
    T, C = bits.shape
    K = h2.size
    half = (K - 1) // 2
    out = np.empty((n_out, C), np.float32)
    for n in numba.prange(n_out):
        centre = n * decim
        k_lo = max(0, half - centre)
        k_hi = min(K, T + half - centre)
        acc = np.zeros(C, np.float32)
        for k in range(k_lo, k_hi):
            w = h2[k]
            row = centre + k - half
            for c in range(C):
                acc[c] += w * bits[row, c]
        corr = hcum[k_hi] - hcum[k_lo]
        for c in range(C):
            out[n, c] = acc[c] - corr
    return out


def _check_words(words, source: str | None) -> np.ndarray:
    words = np.asarray(words)
    if words.dtype.kind not in "ui" or words.dtype.itemsize != 4:
        raise InputError(f"PDM words must be 32-bit unsigned integers, got dtype {words.dtype}", source=source)
    if words.ndim != 1:
        raise InputError(f"PDM words must be a 1-D array, got shape {words.shape}", source=source)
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


def unpack_bits(words: np.ndarray, n_channels: int = N_BITS) -> np.ndarray:
    """PDM words (T,) -> bits (T, n_channels) uint8, column ``k`` = bit ``k``."""
    w = np.ascontiguousarray(words, dtype="<u4")
    bits = np.unpackbits(w.view(np.uint8).reshape(-1, 4), axis=1, bitorder="little")
    return bits[:, :n_channels]


def decode_pdm(words, *, n_channels: int = N_BITS, source: str | None = None) -> np.ndarray:
    """Decode PDM words to PCM at 450 kHz.

    Parameters
    ----------
    words : array of uint32, shape (T,)
        One word per 4.5 MHz tick; T a multiple of 32,768.
    n_channels : int
        How many bits (microphones) to decode, from bit 0.

    Returns
    -------
    pcm : float32 array (n_channels, T // 10)
        Full scale is +/-1.

    Examples
    --------
    >>> import numpy as np
    >>> decode_pdm(np.zeros(32768, np.uint32)).shape
    (32, 3277)
    """
    words = _check_words(words, source)
    if not 1 <= n_channels <= N_BITS:
        raise InputError(f"n_channels must be within 1..32, got {n_channels}")
    bits = unpack_bits(words, n_channels)
    h = decimation_filter()
    hcum = np.concatenate([[0.0], np.cumsum(h, dtype=np.float64)]).astype(np.float32)
    n_out = -(-words.size // DECIMATION)
    pcm = _fir_decimate_bits(bits, (2 * h).astype(np.float32), hcum, DECIMATION, n_out)
    return np.ascontiguousarray(pcm.T)


def encode_pdm(bits) -> np.ndarray:
    """Pack 1-bit streams (C, T) of 0/1 (C <= 32) into PDM words (T,), channel ``k`` in bit ``k``."""
    bits = np.asarray(bits)
    if bits.ndim != 2 or bits.shape[0] > N_BITS:
        raise InputError(f"bits must have shape (channels <= 32, T), got {bits.shape}")
    full = np.zeros((bits.shape[1], N_BITS), np.uint8)
    full[:, : bits.shape[0]] = bits.T != 0
    return np.packbits(full, axis=1, bitorder="little").view("<u4").ravel()


#: noise-transfer-function zero of the modulator; placed inside the band (not at DC) it lowers
#: the in-band (0-100 kHz) quantisation noise by ~3 dB over the plain (1 - z^-1)^2.
SDM_ZERO_HZ = 60e3


@numba.njit(cache=True)
def _sdm2(x, c1):  # pragma: no cover - compiled
    # Second-order error-feedback modulator: y = x + (1 - c1 z^-1 + z^-2) e, c1 = 2 cos(theta_zero).
    C, T = x.shape
    out = np.empty((C, T), np.uint8)
    for c in range(C):
        e1 = 0.0
        e2 = 0.0
        for t in range(T):
            w = x[c, t] - c1 * e1 + e2
            y = 1.0 if w >= 0.0 else -1.0
            e2 = e1
            e1 = y - w
            out[c, t] = 1 if y > 0 else 0
    return out


def sigma_delta_modulate(x) -> np.ndarray:
    """Second-order sigma-delta modulation of signals at the PDM rate (1-bit, as in a digital MEMS mic).

    Error-feedback structure with noise transfer function ``1 - 2 cos(w0) z^-1 + z^-2``, its zero
    pair at 60 kHz; a 0.5 full-scale tone decodes with about 52 dB SNR over 0-100 kHz.

    Parameters
    ----------
    x : array (C, T) or (T,)
        Signals at 4.5 MHz, full scale +/-1; keep peaks below about 0.7 for stability.

    Returns
    -------
    bits : uint8 array (C, T) of 0/1 (1 = +1).
    """
    x = np.atleast_2d(np.asarray(x, dtype=np.float64))
    if not np.all(np.isfinite(x)):
        raise InputError("cannot modulate NaN or Inf")
    peak = np.abs(x).max(initial=0.0)
    if peak > 0.9:
        raise InputError(f"peak {peak:.2f} overloads the 1-bit modulator", "scale the signal below 0.7 full scale")
    return _sdm2(np.ascontiguousarray(x), 2.0 * np.cos(2 * np.pi * SDM_ZERO_HZ / PDM_FS_HZ))


def pcm_to_pdm(pcm, *, fs_hz: float = PCM_FS_HZ) -> np.ndarray:
    """PCM at 450 kHz (C, N) -> PDM words: interpolate by 10, then sigma-delta modulate.

    The stream is padded with silence to a whole number of 32,768-word blocks (N = 16,384 gives
    exactly the default 163,840 words).
    """
    if fs_hz != PCM_FS_HZ:
        raise InputError(f"PDM encoding needs PCM at {PCM_FS_HZ:.0f} Hz, got {fs_hz}")
    pcm = np.atleast_2d(np.asarray(pcm, dtype=np.float64))
    up = signal.resample_poly(pcm, DECIMATION, 1, axis=1)
    pad = -up.shape[1] % WORD_BLOCK
    if pad:
        up = np.pad(up, ((0, 0), (0, pad)))
    return encode_pdm(sigma_delta_modulate(up))


def parse_serial_frame(words, *, source: str | None = None) -> tuple[int, np.ndarray]:
    """Split a serial frame (header, index, words, footer) into ``(index, words)``."""
    w = np.asarray(words).astype("<u4", copy=False)
    if w.size < 3 or int(w[0]) != SERIAL_HEADER:
        raise InputError(f"not a serial frame: first word is not the header 0x{SERIAL_HEADER:08X}", source=source)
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
        raw = path.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read file: {exc.strerror}", source=str(path)) from None
    if len(raw) == 0:
        raise InputError("file is empty", "the measurement was not written", str(path))
    if len(raw) % 4:
        raise InputError(
            f"file size {len(raw)} bytes is not a whole number of 32-bit words: the file is truncated",
            source=str(path),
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
