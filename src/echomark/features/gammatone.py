"""Gammatone filter bank on the ERB-rate scale (Glasberg & Moore), as in the common MATLAB bank.

* ERB-rate: ``E(f) = 21.4 log10(1 + 0.00437 f)``; centre frequencies equally spaced in E, both
  ends included, in ascending order.
* Bandwidth: ``b = 1.019 * ERB(fc)`` with ``ERB(f) = 24.7 (1 + 0.00437 f)``.
* Each filter is the 4th-order gammatone realised as a cascade of four second-order sections:
  the impulse-invariant digitisation of Slaney (Apple TR #35, 1993), whose four sections share
  the poles ``exp((-2 pi b +/- 2j pi fc) / fs)`` and differ in their zeros. The gain is set so
  that the response at ``fc`` is exactly 0 dB.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numba
import numpy as np

from ..errors import InputError

ERB_Q = 1 / 0.00437  # Glasberg & Moore: ERB(f) = 24.7 (1 + f / 228.8...)
ERB_MIN_HZ = 24.7
ERB_RATE_SCALE = 21.4
BANDWIDTH_FACTOR = 1.019


def erb_rate(f_hz):
    """ERB-rate (number of ERBs below f): ``21.4 log10(1 + 0.00437 f)``."""
    return ERB_RATE_SCALE * np.log10(1 + 0.00437 * np.asarray(f_hz, dtype=np.float64))


def erb_rate_inverse(e):
    return (10 ** (np.asarray(e, dtype=np.float64) / ERB_RATE_SCALE) - 1) / 0.00437


def erb_bandwidth(f_hz):
    """Equivalent rectangular bandwidth ``24.7 (1 + 0.00437 f)`` in Hz."""
    return ERB_MIN_HZ * (1 + 0.00437 * np.asarray(f_hz, dtype=np.float64))


def erb_centre_frequencies(f_low_hz: float, f_high_hz: float, n: int) -> np.ndarray:
    """``n`` centre frequencies equally spaced on the ERB-rate scale, both ends included, ascending.

    Examples
    --------
    >>> fc = erb_centre_frequencies(20e3, 110e3, 40)
    >>> float(fc[0]), float(fc[-1])
    (20000.0, 110000.0)
    """
    if not 0 < f_low_hz < f_high_hz or n < 2:
        raise InputError(f"need 0 < f_low < f_high and n >= 2, got {f_low_hz}, {f_high_hz}, {n}",
                         "give 0 < f_low_hz < f_high_hz and n >= 2, e.g. 20000, 110000 and 40")
    fc = erb_rate_inverse(np.linspace(erb_rate(f_low_hz), erb_rate(f_high_hz), n))
    fc[0], fc[-1] = f_low_hz, f_high_hz  # exact ends despite rounding
    return fc


def _slaney_sos(fc: float, fs: float) -> np.ndarray:
    """Four second-order sections (4, 6) of one gammatone filter, gain 1 at fc."""
    T = 1.0 / fs
    B = 2 * np.pi * BANDWIDTH_FACTOR * erb_bandwidth(fc)
    arg = 2 * np.pi * fc * T
    decay = np.exp(B * T)
    cos_term = 2 * T * np.cos(arg) / decay
    sin_term = 2 * T * np.sin(arg) / decay
    r_plus, r_minus = np.sqrt(3 + 2**1.5), np.sqrt(3 - 2**1.5)
    a1 = [-(cos_term + r_plus * sin_term) / 2, -(cos_term - r_plus * sin_term) / 2,
          -(cos_term + r_minus * sin_term) / 2, -(cos_term - r_minus * sin_term) / 2]
    den = [1.0, -2 * np.cos(arg) / decay, np.exp(-2 * B * T)]
    sos = np.array([[T, a, 0.0, *den] for a in a1])
    z = np.exp(1j * arg)
    h = np.prod([(s[0] + s[1] / z + s[2] / z**2) / (s[3] + s[4] / z + s[5] / z**2) for s in sos])
    sos[:, :3] /= np.abs(h) ** 0.25  # spread the normalisation over the sections
    return sos


@numba.njit(fastmath=True, inline="always", cache=True)
def _cascade_step(coef, s1, s2, v):  # pragma: no cover - compiled
    # One sample through every filter's cascade (direct form II transposed); v: input -> output.
    S, F = coef.shape[0], coef.shape[2]
    for s in range(S):
        for f in range(F):
            xin = v[f]
            y = coef[s, 0, f] * xin + s1[s, f]
            s1[s, f] = coef[s, 1, f] * xin - coef[s, 3, f] * y + s2[s, f]
            s2[s, f] = coef[s, 2, f] * xin - coef[s, 4, f] * y
            v[f] = y


@numba.njit(fastmath=True, cache=True)
def _bank_filter(x, coef):  # pragma: no cover - compiled
    # x: (n,) float64; coef: (S, 5, F) = b0, b1, b2, a1, a2 of section s for every filter, laid
    # out so that the innermost loop runs over filters (SIMD across the bank).
    S, F = coef.shape[0], coef.shape[2]
    n = x.size
    out = np.empty((F, n), np.float64)
    s1 = np.zeros((S, F))
    s2 = np.zeros((S, F))
    v = np.empty(F)
    for t in range(n):
        xt = x[t]
        for f in range(F):
            v[f] = xt
        _cascade_step(coef, s1, s2, v)
        for f in range(F):
            out[f, t] = v[f]
    return out


@numba.njit(parallel=True, cache=True)
def _bank_filter_many(x, coef):  # pragma: no cover - compiled
    out = np.empty((x.shape[0], coef.shape[2], x.shape[1]))
    for b in numba.prange(x.shape[0]):
        out[b] = _bank_filter(x[b], coef)
    return out


@numba.njit(parallel=True, fastmath=True, cache=True)
def _bank_half_frame_energy(x, coef, hop, w):  # pragma: no cover - compiled
    # Filter each row of x (B, n) and accumulate the squared output into frames of 2 * hop samples
    # with 50 % overlap and weights w (2 * hop,): out (B, F, n // hop - 1). The filtered signals
    # are never stored: at this size memory traffic, not arithmetic, is what costs.
    # Runs in the precision of x and coef (float32 twice as wide in SIMD as float64).
    B, n = x.shape
    S, F = coef.shape[0], coef.shape[2]
    n_blocks = n // hop
    out = np.zeros((B, F, n_blocks - 1))
    for b in numba.prange(B):
        s1 = np.zeros((S, F), x.dtype)
        s2 = np.zeros((S, F), x.dtype)
        v = np.empty(F, x.dtype)
        first = np.zeros((n_blocks, F), x.dtype)  # filters innermost: the accumulation below is SIMD too
        second = np.zeros((n_blocks, F), x.dtype)
        for t in range(n_blocks * hop):
            blk = t // hop
            o = t - blk * hop
            xt = x[b, t]
            for f in range(F):
                v[f] = xt
            _cascade_step(coef, s1, s2, v)
            wa = w[o]
            wb = w[hop + o]
            for f in range(F):
                e = v[f] * v[f]
                first[blk, f] += wa * e
                second[blk, f] += wb * e
        for f in range(F):
            for i in range(n_blocks - 1):
                out[b, f, i] = first[i, f] + second[i + 1, f]
    return out


@dataclass(frozen=True)
class GammatoneBank:
    """A gammatone filter bank.

    Parameters
    ----------
    fs_hz : float
    f_low_hz, f_high_hz : float
        Lowest and highest centre frequency (both included).
    n_filters : int

    Examples
    --------
    >>> bank = GammatoneBank(fs_hz=450e3)
    >>> bank.sos.shape
    (40, 4, 6)
    """

    fs_hz: float = 450e3
    f_low_hz: float = 20e3
    f_high_hz: float = 110e3
    n_filters: int = 40

    def __post_init__(self):
        if self.f_high_hz >= self.fs_hz / 2:
            raise InputError(f"highest centre frequency {self.f_high_hz} Hz is not below Nyquist "
                             f"({self.fs_hz / 2} Hz)",
                             f"give f_high_hz below {self.fs_hz / 2:g} Hz, e.g. 110000 at fs_hz 450000, "
                             "or raise fs_hz")

    @cached_property
    def centre_frequencies_hz(self) -> np.ndarray:
        return erb_centre_frequencies(self.f_low_hz, self.f_high_hz, self.n_filters)

    @cached_property
    def bandwidths_hz(self) -> np.ndarray:
        """1.019 ERB(fc): the gammatone bandwidth parameter b."""
        return BANDWIDTH_FACTOR * erb_bandwidth(self.centre_frequencies_hz)

    @cached_property
    def sos(self) -> np.ndarray:
        """Second-order sections (n_filters, 4, 6) in scipy's [b0 b1 b2 a0 a1 a2] layout."""
        return np.stack([_slaney_sos(fc, self.fs_hz) for fc in self.centre_frequencies_hz])

    @cached_property
    def _coef(self) -> np.ndarray:
        sos = self.sos
        return np.ascontiguousarray(sos[:, :, [0, 1, 2, 4, 5]].transpose(1, 2, 0))

    def filter(self, x) -> np.ndarray:
        """Filter a 1-D signal through every filter (from rest): (n_filters, n)."""
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 1:
            raise InputError(f"gammatone filtering takes a 1-D signal, got shape {x.shape}",
                             "pass one signal as a 1-D array; use filter_many for signals (B, n)")
        return _bank_filter(np.ascontiguousarray(x), self._coef)

    def half_overlap_frame_energy(self, x, *, hop: int, weights, dtype=np.float64) -> np.ndarray:
        """Filter signals (B, n) and return weighted frame energies (B, n_filters, n // hop - 1).

        Frames are ``2 * hop`` samples with 50 % overlap; ``weights`` (2 * hop,) weight the squared
        output within a frame. Equivalent to :meth:`filter_many` then framing, without storing the
        filtered signals. ``dtype``: the filters' arithmetic, float64 or float32 (1.5x faster; the
        cochleograms it gives differ by < 1e-4 of their 0..1 scale, see tests/test_gammatone.py).
        """
        dtype = np.dtype(dtype)
        if dtype not in (np.float32, np.float64):
            raise InputError(f"dtype must be float32 or float64, got {dtype}", "pass dtype=np.float32 or np.float64")
        x = np.ascontiguousarray(x, dtype=dtype)
        w = np.asarray(weights, dtype=dtype)
        if x.ndim != 2 or w.shape != (2 * hop,):
            raise InputError(f"need signals (B, n) and 2 * hop weights, got {x.shape} and {w.shape}",
                             f"pass x as a 2-D array (B, n) and weights of length 2 * hop = {2 * hop}")
        return _bank_half_frame_energy(x, self._coef.astype(dtype, copy=False), int(hop), w)

    def filter_many(self, x) -> np.ndarray:
        """Filter several signals (B, n), in parallel: (B, n_filters, n)."""
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2:
            raise InputError(f"filter_many takes signals of shape (B, n), got {x.shape}",
                             "pass signals as rows of a 2-D array; use filter for a single 1-D signal")
        return _bank_filter_many(np.ascontiguousarray(x), self._coef)
