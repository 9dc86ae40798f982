"""Decoding the vendor's 1-bit PDM at 4.5 MHz to 450 kHz PCM: the decimation filters and their
kernels. (The words and files themselves: :mod:`echomark.sensor.pdm_file`; the encoder a
simulation needs: :mod:`echomark.simulate.sigma_delta`.)

Decoding (:func:`decode_pdm`): each bit stream (0/1 read as -1/+1) is low-pass filtered and
decimated by 10. Two decoders are kept:

* ``"multistage"`` (default): a sixth-order CIC (sinc^6, 25 integer taps) decimating by 5 to
  900 kHz, then a 31-tap minimax FIR decimating by 2 that also undoes the CIC droop. Flat to
  +/-0.01 dB over 0-100 kHz, >= 96 dB rejection of everything that aliases into 0-110 kHz; about
  6x fewer multiply-adds than the reference, most of them in integer arithmetic.
* ``"fir511"`` (the reference): one 511-tap Kaiser FIR at 4.5 MHz (-1 dB at 90 kHz, -6 dB at
  100 kHz, >= 82 dB stop band from 124 kHz).

Both filters are centred (odd length, zero phase), so PCM sample ``n`` is the signal at exactly
``n / 450 kHz`` after the first PDM tick: no delay. Beyond the record's ends the signal is taken
as 0 (the filter taps there are dropped).
"""

from __future__ import annotations

from functools import lru_cache

import numba
import numpy as np
from scipy import signal

from ..errors import InputError
from ..schema import PCM_FS_HZ, PDM_FS_HZ  # noqa: F401 (importable from here, where they always were)

DECIMATION = 10
assert PDM_FS_HZ / DECIMATION == PCM_FS_HZ  # the decoder's filters are designed for this ratio
# The file format (words, serial frames, .bin files) lives in pdm_file; its names stay
# importable from here, where they always were.
from .pdm_file import (DEFAULT_WORDS, N_BITS, SERIAL_FOOTER, SERIAL_HEADER, WORD_BLOCK,  # noqa: E402,F401
                       _check_words, build_serial_frame, encode_pdm, parse_serial_frame, read_pdm_file,
                       write_pdm_file)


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


# ---------------------------------------------------------------------------------------------
# The multistage decoder (the default).
#
# Design. Decimating 4.5 MHz -> 450 kHz only has to keep out what folds onto the band that is
# used (0-110 kHz, the front end processes 20-85 kHz); the single 511-tap FIR spends most of its
# taps on a 48 kHz wide transition band at the full rate. Split in two:
#
# stage 1, 4.5 MHz -> 900 kHz (decimate by 5): a sixth-order CIC, i.e. a 5-sample boxcar
#   convolved six times: 25 integer taps summing to 5^6 = 15625. Its response
#   (sin(5 pi f / fs) / (5 sin(pi f / fs)))^6 has sixfold zeros exactly at the multiples of
#   900 kHz, the centres of the bands that fold onto 0-110 kHz at 900 kHz: >= 100 dB over
#   900 kHz*m +/- 110 kHz. Being integer it is exact, and on bits it is a handful of byte adds
#   and 16-bit multiply-adds per output (a remez FIR with the same stop bands needs ~29-37 float
#   taps: 1.5-2x the stage-1 time). Its droop (-1.0 dB at 100 kHz) is undone by stage 2.
# stage 2, 900 kHz -> 450 kHz (decimate by 2): a 31-tap linear-phase FIR, designed as a
#   minimax (linear program) problem: |H_cic G - 1| <= 0.01 dB over 0-100 kHz (droop
#   compensation), |H_cic G| <= 1 + 0.01 dB over the 100-225 kHz transition, stop band
#   225-450 kHz as deep as possible (82.6 dB), unit DC gain. Its stop band starting at the output
#   Nyquist frequency keeps the whole output band (0-225 kHz) free of aliases (>= 86 dB overall).
#
# The cascade is one linear-phase FIR of 25 + 5 * 30 = 175 taps at 4.5 MHz, centred, sampled
# every 10 ticks (`decoder_impulse_response`); the kernel computes exactly that, with the same
# treatment of the record's ends as `_fir_decimate_bits` (signal 0 beyond the ends), so the
# output has ceil(T / 10) samples and the same time alignment as "fir511".
# Cost per output sample and channel: 2 stage-1 outputs x 13 integer multiply-adds (taps paired
# by symmetry) + 16 float multiply-adds, against 511 float multiply-adds for "fir511".

DECODE_METHODS = ("multistage", "fir511")
CIC_ORDER = 6
STAGE1_DECIMATION = 5
STAGE2_DECIMATION = DECIMATION // STAGE1_DECIMATION
STAGE2_TAPS = 31
STAGE2_PASS_HZ = 100e3
STAGE2_STOP_HZ = 225e3
STAGE2_RIPPLE_DB = 0.01

_NC = N_BITS  # the kernel always decodes all 32 bits (vectorised over them), then keeps n_channels
_K1 = CIC_ORDER * (STAGE1_DECIMATION - 1) + 1  # 25
_H1 = (_K1 - 1) // 2
_K2 = STAGE2_TAPS
_H2 = (_K2 - 1) // 2
_BLOCK = 256  # output samples per parallel work item


def _cic_int_taps() -> np.ndarray:
    h = np.ones(1, np.int64)
    for _ in range(CIC_ORDER):
        h = np.convolve(h, np.ones(STAGE1_DECIMATION, np.int64))
    return h


_CIC_INT = _cic_int_taps().astype(np.int32)  # frozen into the kernel as constants
_CIC_SUM = int(_CIC_INT.sum())  # 15625
_CIC_CUM = np.concatenate([[0], np.cumsum(_CIC_INT)]).astype(np.int32)
#: byte -> its 8 bits as 8 bytes of a uint64 (little-endian host): a word's 32 bits in 4 loads
_BYTE_BITS = np.array([sum(((b >> i) & 1) << (8 * i) for i in range(8)) for b in range(256)], np.uint64)


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def _cic_response(f_hz) -> np.ndarray:
    """Zero-phase amplitude response of the (normalised, centred) stage-1 CIC at 4.5 MHz."""
    x = np.pi * np.asarray(f_hz, dtype=np.float64) / PDM_FS_HZ
    s = np.sin(x)
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.where(np.abs(s) < 1e-12, 1.0, np.sin(STAGE1_DECIMATION * x) / (STAGE1_DECIMATION * s))
    return r**CIC_ORDER


@lru_cache(maxsize=1)
def cic_filter() -> np.ndarray:
    """Stage 1 of the multistage decoder: the 25-tap sinc^6 FIR at 4.5 MHz, unit DC gain, read-only."""
    return _readonly((_CIC_INT / _CIC_SUM).astype(np.float32))


@lru_cache(maxsize=1)
def compensation_filter() -> np.ndarray:
    """Stage 2 of the multistage decoder: the 31-tap FIR at 900 kHz, unit DC gain, read-only.

    Minimax design (a linear program, solved by HiGHS): over 0-100 kHz the cascade with the CIC
    stays within +/-0.01 dB of 1, over 100-225 kHz it stays below 1 + 0.01 dB, and the largest
    gain over 225-450 kHz (which folds onto 0-225 kHz at 450 kHz) is minimised; DC gain is 1.
    """
    from scipy.optimize import linprog

    fs2 = PDM_FS_HZ / STAGE1_DECIMATION
    half = _H2
    fp = np.linspace(0.0, STAGE2_PASS_HZ, 401)
    ft = np.linspace(STAGE2_PASS_HZ, STAGE2_STOP_HZ, 201)
    fst = np.linspace(STAGE2_STOP_HZ, fs2 / 2, 401)

    def basis(f):  # zero-phase response = basis @ a, with taps g[half +/- j] = a[j]
        return np.cos(2 * np.pi * np.outer(f, np.arange(half + 1)) / fs2) * np.r_[1.0, np.full(half, 2.0)]

    ap = basis(fp) * _cic_response(fp)[:, None]
    at = basis(ft) * _cic_response(ft)[:, None]
    ast = basis(fst)
    dp = 10 ** (STAGE2_RIPPLE_DB / 20) - 1
    zp, zt, ones = np.zeros((fp.size, 1)), np.zeros((ft.size, 1)), np.ones((fst.size, 1))
    a_ub = np.vstack([np.hstack([ap, zp]), np.hstack([-ap, zp]), np.hstack([at, zt]),
                      np.hstack([ast, -ones]), np.hstack([-ast, -ones])])
    b_ub = np.r_[np.full(fp.size, 1 + dp), np.full(fp.size, dp - 1), np.full(ft.size, 1 + dp), np.zeros(2 * fst.size)]
    a_eq = np.r_[basis([0.0])[0], 0.0][None, :]
    cost = np.r_[np.zeros(half + 1), 1.0]
    res = linprog(cost, A_ub=a_ub, b_ub=b_ub, A_eq=a_eq, b_eq=[1.0],
                  bounds=[(None, None)] * (half + 1) + [(0, None)], method="highs")
    if res.status != 0:  # pragma: no cover - a fixed, feasible problem
        raise RuntimeError(f"stage-2 filter design failed: {res.message}")
    a = res.x[: half + 1]
    g = np.r_[a[:0:-1], a]
    return _readonly((g / g.sum()).astype(np.float32))


@lru_cache(maxsize=2)
def decoder_impulse_response(method: str = "multistage") -> np.ndarray:
    """The decoder as one centred (odd-length) FIR at 4.5 MHz, sampled every 10 ticks; float64, read-only.

    For ``"multistage"`` this is the CIC convolved with the stage-2 taps spread out by 5 (175
    taps); for ``"fir511"``, `decimation_filter()`. ``scipy.signal.freqz(h, fs=4.5e6)`` gives the
    decoder's frequency response before the decimation by 10.
    """
    method = _check_method(method)
    if method == "fir511":
        return _readonly(decimation_filter().astype(np.float64))
    g = compensation_filter().astype(np.float64)
    up = np.zeros(STAGE1_DECIMATION * (g.size - 1) + 1)
    up[::STAGE1_DECIMATION] = g
    return _readonly(np.convolve(up, _CIC_INT / _CIC_SUM))


def _check_method(method) -> str:
    if not isinstance(method, str) or method not in DECODE_METHODS:
        raise InputError(
            f"unknown PDM decoding method {method!r}",
            "use one of " + ", ".join(repr(m) for m in DECODE_METHODS) + f" (default {DECODE_METHODS[0]!r})",
        )
    return method


@numba.njit(parallel=True, fastmath=True, cache=True)
def _cic_fir_decimate_words(words, n_ch, g):  # pragma: no cover - compiled
    # words: (T,) uint32, bit c = channel c; g: stage-2 taps / 15625 (float32, K2 of them).
    # Stage 1 on the bits b in {0, 1}: x = 2b - 1, so sum h x = 2 sum h b - sum h over the valid
    # taps; with integer CIC taps, s = 2 * acc - corr is an exact integer (|s| <= 15625).
    T = words.size
    n_out = (T + DECIMATION - 1) // DECIMATION
    out = np.empty((n_ch, n_out), np.float32)
    n_blk = (n_out + _BLOCK - 1) // _BLOCK
    for blk in numba.prange(n_blk):
        n0 = blk * _BLOCK
        nb = min(_BLOCK, n_out - n0)
        nr = STAGE2_DECIMATION * (nb - 1) + _K2  # stage-1 rows m0 .. m0 + nr - 1 (900 kHz)
        m0 = STAGE2_DECIMATION * n0 - _H2
        t0 = STAGE1_DECIMATION * m0 - _H1  # first tick any of them reads
        nt = STAGE1_DECIMATION * (nr - 1) + _K1
        # unpack the block's words: bb[r, c] = bit c of word t0 + r (0 beyond the record)
        bb = np.empty((nt, _NC), np.uint8)
        bb64 = bb.view(np.uint64)
        for r in range(nt):
            t = t0 + r
            if 0 <= t < T:
                w = words[t]
                bb64[r, 0] = _BYTE_BITS[w & 255]
                bb64[r, 1] = _BYTE_BITS[(w >> 8) & 255]
                bb64[r, 2] = _BYTE_BITS[(w >> 16) & 255]
                bb64[r, 3] = _BYTE_BITS[(w >> 24) & 255]
            else:
                bb64[r, 0] = 0
                bb64[r, 1] = 0
                bb64[r, 2] = 0
                bb64[r, 3] = 0
        # stage 1: CIC at 4.5 MHz, every 5th tick; symmetric taps paired, byte and integer sums
        s = np.empty((nr, _NC), np.float32)
        for i in range(nr):
            q = STAGE1_DECIMATION * i
            tw = t0 + q  # first tick of row i's window
            if tw >= 0 and tw + _K1 <= T:
                corr = _CIC_SUM
            else:
                lo = min(max(0, -tw), _K1)
                hi = max(min(_K1, T - tw), lo)
                corr = _CIC_CUM[hi] - _CIC_CUM[lo]
            for c in range(_NC):
                acc = _CIC_INT[_H1] * bb[q + _H1, c]
                for k in range(_H1):
                    acc += _CIC_INT[k] * np.uint8(bb[q + k, c] + bb[q + _K1 - 1 - k, c])
                s[i, c] = np.float32(np.int32(2 * acc - corr))
        # stage 2: FIR at 900 kHz, every 2nd row, symmetric taps paired
        o = np.empty((nb, _NC), np.float32)
        for i in range(nb):
            q = STAGE2_DECIMATION * i
            for c in range(_NC):
                acc2 = g[_H2] * s[q + _H2, c]
                for j in range(_H2):
                    acc2 += g[j] * (s[q + j, c] + s[q + _K2 - 1 - j, c])
                o[i, c] = acc2
        for c in range(n_ch):
            for i in range(nb):
                out[c, n0 + i] = o[i, c]
    return out


def unpack_bits(words: np.ndarray, n_channels: int = N_BITS) -> np.ndarray:
    """PDM words (T,) -> bits (T, n_channels) uint8, column ``k`` = bit ``k``."""
    w = np.ascontiguousarray(words, dtype="<u4")
    bits = np.unpackbits(w.view(np.uint8).reshape(-1, 4), axis=1, bitorder="little")
    return bits[:, :n_channels]


@lru_cache(maxsize=1)
def _stage2_kernel_taps() -> np.ndarray:
    # the stage-2 taps with the CIC's 1/15625 folded in (stage 1 hands over integers)
    return _readonly((compensation_filter().astype(np.float64) / _CIC_SUM).astype(np.float32))


def stuck_bits(words) -> np.ndarray:
    """The bits (channels) of PDM words that never change: bool (32,), ``True`` where every word
    has the same value in that bit. A live modulator toggles its bit constantly (about half the
    ticks are 1 even in silence); one that holds it is a dead link, an unpowered microphone or a
    stuck modulator.

    >>> stuck_bits(np.full(32768, 0b101, np.uint32))[:4].tolist()
    [True, True, True, True]
    """
    w = np.asarray(words, dtype="<u4")
    changed = np.bitwise_or.reduce(w) ^ np.bitwise_and.reduce(w)  # 1 where some word differs in that bit
    return ((int(changed) >> np.arange(N_BITS)) & 1) == 0


def decode_pdm(words, *, n_channels: int = N_BITS, method: str = "multistage", source: str | None = None) -> np.ndarray:
    """Decode PDM words to PCM at 450 kHz.

    Each microphone's bit stream (0/1 read as -1/+1) is low-pass filtered and decimated by 10.
    Both methods are centred, zero-phase FIRs: PCM sample ``n`` is the signal at ``n / 450 kHz``
    after the first tick (no delay), and beyond the record's ends the signal is taken as 0.

    ``"multistage"`` (default)
        Sixth-order CIC (25 integer taps, sinc^6) at 4.5 MHz decimating by 5, then a 31-tap
        minimax FIR at 900 kHz decimating by 2 that undoes the CIC droop; together one 175-tap
        FIR (`decoder_impulse_response`). Pass band 0-100 kHz flat to +/-0.01 dB (-3 dB at
        140 kHz); everything that would alias into 0-110 kHz is rejected by >= 96 dB, into the
        whole 0-225 kHz output band by >= 86 dB. Per output sample and channel it costs 26
        integer + 16 float multiply-adds (symmetric taps paired) against 511 float ones: ~15x
        faster on one core. It is the default because it fits the real-time budget and is flat
        over the whole call band (the 80-25 kHz sweep; 20-85 kHz is processed). The price: it
        keeps the modulator's rising noise at 80-150 kHz that ``"fir511"`` cuts, so the 0-100 kHz
        SNR of a sigma-delta-modulated tone is ~1 dB lower (51.0 vs 51.9 dB; over 20-90 kHz both
        give 55 dB) and the broadband noise floor is ~2x higher.
    ``"fir511"`` (the reference)
        One 511-tap Kaiser FIR (beta 8.6, cut-off 100 kHz) at 4.5 MHz (`decimation_filter`).
        Flat to +/-0.001 dB up to 76 kHz, -0.03 dB at 80 kHz, -1.0 dB at 90 kHz, -6 dB at
        100 kHz; >= 82 dB stop band from 124 kHz, >= 103 dB rejection of what aliases into
        0-110 kHz. Kept as the reference; it rolls off the top of the call band.

    The two agree to ~60 dB where both are flat (20-75 kHz); above ~78 kHz they differ by
    the reference's roll-off.

    A channel whose bit never changes (:func:`stuck_bits`: a dead link or a stuck modulator)
    decodes to 0: it carries no signal. Its constant +/-1 would otherwise meet the zero taken
    beyond the record's ends in a full-scale step at either end, which the matched filter turns
    into a strong phantom echo; as 0 it is a dead channel to :func:`~echomark.sensor.recording.check_channels`.

    Parameters
    ----------
    words : array of uint32, shape (T,)
        One word per 4.5 MHz tick; T a multiple of 32,768.
    n_channels : int
        How many bits (microphones) to decode, from bit 0.
    method : {"multistage", "fir511"}
        The decoder; see above.
    source : str, optional
        Named in error messages (the file the words came from).

    Returns
    -------
    pcm : float32 array (n_channels, ceil(T / 10)), C-contiguous
        Full scale is +/-1.

    Raises
    ------
    InputError
        If the words are not a 1-D, non-empty, 32-bit array of whole 32,768-word blocks, if
        ``n_channels`` is outside 1..32 or ``method`` is unknown.

    Examples
    --------
    >>> import numpy as np
    >>> decode_pdm(np.zeros(32768, np.uint32)).shape
    (32, 3277)
    >>> decode_pdm(np.zeros(32768, np.uint32), n_channels=4, method="fir511").shape
    (4, 3277)
    """
    method = _check_method(method)
    words = _check_words(words, source)
    if not 1 <= n_channels <= N_BITS:
        raise InputError(f"n_channels must be within 1..32, got {n_channels}",
                         "a PDM word carries 32 microphones: give a layout of at most 32", source)
    if method == "multistage":
        pcm = _cic_fir_decimate_words(np.ascontiguousarray(words), n_channels, _stage2_kernel_taps())
    else:
        bits = unpack_bits(words, n_channels)
        h = decimation_filter()
        hcum = np.concatenate([[0.0], np.cumsum(h, dtype=np.float64)]).astype(np.float32)
        n_out = -(-words.size // DECIMATION)
        pcm = np.ascontiguousarray(_fir_decimate_bits(bits, (2 * h).astype(np.float32), hcum, DECIMATION, n_out).T)
    pcm[stuck_bits(words)[:n_channels]] = 0.0
    return pcm


