"""Envelope of beamformed band spectra: analytic-signal magnitude, 1 kHz low-pass, decimation.

The steered spectra hold only the call band, so the analytic signal can be formed directly at
a reduced rate: its samples at ``t = n q / fs`` are an inverse FFT of length ``N / q`` over the
band bins folded modulo ``N / q`` (exact, as long as the band is narrower than ``fs / q``).
The envelope is then low-passed with a zero-phase Gaussian (-3 dB at the cut-off; no ringing
and no delay, so echo ranges stay true) and resampled to the energyscape rate.
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from functools import lru_cache

import numba
import numpy as np
from scipy import fft as sfft

from ..errors import InputError


@dataclass(frozen=True)
class EnvelopeConfig:
    """The band the front end processes and the envelope's low-pass.

    band_margin_hz : processed band = the call's band widened by this on each side
    cutoff_hz : -3 dB frequency of the envelope's zero-phase Gaussian low-pass
    """

    band_margin_hz: float = 5e3
    cutoff_hz: float = 1e3

    def __post_init__(self):
        for name, lo, hi in (("band_margin_hz", 0.0, 50e3), ("cutoff_hz", 10.0, 20e3)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or not lo <= v <= hi:
                raise InputError(f"EnvelopeConfig.{name} must be a number within {lo:g}..{hi:g} Hz, got {v!r}",
                                 f"give {name} in Hz within {lo:g}..{hi:g}, e.g. the default "
                                 f"{getattr(type(self), name):g}")


def fold_band(band_spectra: np.ndarray, first_bin: int, length: int) -> np.ndarray:
    """Place band bins (D, K) of an rfft at columns ``(first_bin + k) % length`` of a zeroed (D, length)."""
    d, k = band_spectra.shape
    if k > length:
        raise InputError(f"band of {k} bins does not fit {length} samples", "use a longer FFT or a narrower band")
    y = np.zeros((d, length), np.complex64)
    start = first_bin % length
    head = min(k, length - start)  # the band folds into at most two contiguous runs
    y[:, start:start + head] = band_spectra[:, :head]
    y[:, : k - head] = band_spectra[:, head:]
    return y


def analytic_envelope(folded: np.ndarray, q: int, *, workers: int = -1) -> np.ndarray:
    """Magnitude of the analytic signal at rate fs / q from folded band spectra (D, n_fft // q).

    ``folded`` is what :func:`fold_band` (or ``DelayAndSum.beamform(fold=...)``) returns; it is
    overwritten. Returns float32 (D, n_fft // q); sample n is time ``n q / fs``.
    """
    a = sfft.ifft(folded, axis=1, workers=workers, overwrite_x=True)
    return np.abs(a) * np.float32(2.0 / q)


def gaussian_lowpass_response(freqs_hz: np.ndarray, cutoff_hz: float) -> np.ndarray:
    """Zero-phase Gaussian low-pass magnitude, -3 dB (power 1/2) at ``cutoff_hz``."""
    return np.exp(-0.5 * np.log(2.0) * (np.asarray(freqs_hz) / cutoff_hz) ** 2)


def lowpass_decimate(env: np.ndarray, fs_hz: float, *, cutoff_hz: float, out_fs_hz: float,
                     workers: int = -1) -> np.ndarray:
    """Low-pass (zero-phase Gaussian, -3 dB at ``cutoff_hz``) and resample along the last axis (FFT).

    The reference path. The output has ``n * out_fs_hz / fs_hz`` samples (must be whole); output
    sample j is the input's time ``j / out_fs_hz`` (no delay). Needs ``cutoff_hz`` well below the
    output Nyquist rate (the response there must be negligible).
    """
    n = env.shape[-1]
    n_out = int(round(n * out_fs_hz / fs_hz))
    if abs(n_out - n * out_fs_hz / fs_hz) > 1e-9:
        raise InputError(f"{n} samples at {fs_hz} Hz is not a whole number at {out_fs_hz} Hz",
                         "use an output rate that divides the input rate")
    spec = sfft.rfft(env, axis=-1, workers=workers)
    n_keep = min(n_out // 2 + 1, spec.shape[-1])
    f = np.arange(n_keep) * fs_hz / n
    h = gaussian_lowpass_response(f, cutoff_hz)
    if h[-1] > 1e-4:
        raise InputError(f"cut-off {cutoff_hz} Hz too close to the output Nyquist {out_fs_hz / 2} Hz",
                         "lower the cut-off (the default is 1 kHz)")
    spec = spec[..., :n_keep] * h.astype(np.float32)
    return sfft.irfft(spec, n_out, axis=-1, workers=workers) * np.float32(n_out / n)


def gaussian_lowpass_taps(cutoff_hz: float, fs_hz: float, *, phases: int = 1, truncate: float = 4.5) -> np.ndarray:
    """Taps (phases, odd length) of the Gaussian low-pass -3 dB at ``cutoff_hz``, each row of unit sum.

    The impulse response of :func:`gaussian_lowpass_response`, a Gaussian of standard deviation
    ``sqrt(ln 2) / (2 pi cutoff)`` seconds cut at ``truncate`` standard deviations, sampled at
    ``fs_hz`` with the output instant ``p / phases`` of a sample after the centre tap (row p), for
    resampling by a rational factor.
    """
    sigma = np.sqrt(np.log(2.0)) / (2 * np.pi * cutoff_hz) * fs_hz
    h = int(np.ceil(truncate * sigma)) + 1
    n = np.arange(-h, h + 1)[None, :] - np.arange(phases)[:, None] / phases
    g = np.exp(-0.5 * (n / sigma) ** 2)
    return (g / g.sum(axis=1, keepdims=True)).astype(np.float32)


@numba.njit(parallel=True, fastmath=True, cache=True)
def _abs_lowpass_at(a, taps, num, den, first, count):  # pragma: no cover - compiled
    # out[d, j] = sum_t taps[p, t] |a[d, b + t - h]|, with b + p / den = (first + j) num / den the
    # output instant in input samples; indices modulo the (circular) record length.
    D, L = a.shape
    T = taps.shape[1]
    h = T // 2
    out = np.empty((D, count), np.float32)
    for d in numba.prange(D):
        mag = np.empty(L, np.float32)
        for t in range(L):
            v = a[d, t]
            mag[t] = np.sqrt(v.real * v.real + v.imag * v.imag)
        for j in range(count):
            pos = (first + j) * num
            b = pos // den
            p = pos - b * den
            c = b - h
            acc = np.float32(0.0)
            if c >= 0 and c + T <= L:
                for t in range(T):
                    acc += taps[p, t] * mag[c + t]
            else:
                for t in range(T):
                    acc += taps[p, t] * mag[(c + t) % L]
            out[d, j] = acc
    return out


@numba.njit(parallel=True, fastmath=True, cache=True)
def _abs_lowpass_polyphase(a, taps, num, den, first, count):  # pragma: no cover - compiled
    # Same result as _abs_lowpass_at, arranged for SIMD. Output j = p + den m (phase p) sits at
    # input sample base_p + num m with the fractional offset of tap row fp, the same for every m,
    # so for each tap t the sum over m is a contiguous multiply-add, once the (circularly
    # extended) magnitude is stored as num interleaved columns: mt[r, s] = |a|[lo + num s + r].
    D, L = a.shape
    T = taps.shape[1]
    h = T // 2
    lo = (first * num) // den - h
    hi = ((first + count - 1) * num) // den - h + T
    n_ext = hi - lo
    n_cols = n_ext // num + 2
    out = np.empty((D, count), np.float32)
    for d in numba.prange(D):
        mt = np.zeros((num, n_cols), np.float32)
        for s in range(n_cols):
            for r in range(num):
                i = lo + num * s + r
                if i - lo >= n_ext:
                    break
                if i < 0:  # the record is circular
                    i += L
                elif i >= L:
                    i -= L
                v = a[d, i]
                mt[r, s] = np.sqrt(v.real * v.real + v.imag * v.imag)
        for p in range(min(den, count)):
            pos = (first + p) * num
            base = pos // den
            fp = pos - base * den
            c0 = base - h - lo
            n_m = (count - p + den - 1) // den
            acc = np.zeros(n_m, np.float32)
            t = 0
            while t + 4 <= T:  # four taps per pass over acc: a quarter of the loads and stores
                c = c0 + t
                s0 = mt[c % num, c // num: c // num + n_m]  # views: the loop indexes from 0 and vectorises
                s1 = mt[(c + 1) % num, (c + 1) // num: (c + 1) // num + n_m]
                s2 = mt[(c + 2) % num, (c + 2) // num: (c + 2) // num + n_m]
                s3 = mt[(c + 3) % num, (c + 3) // num: (c + 3) // num + n_m]
                w0, w1, w2, w3 = taps[fp, t], taps[fp, t + 1], taps[fp, t + 2], taps[fp, t + 3]
                for m in range(n_m):
                    acc[m] += w0 * s0[m] + w1 * s1[m] + w2 * s2[m] + w3 * s3[m]
                t += 4
            while t < T:
                c = c0 + t
                src = mt[c % num, c // num: c // num + n_m]
                w = taps[fp, t]
                for m in range(n_m):
                    acc[m] += w * src[m]
                t += 1
            for m in range(n_m):
                out[d, p + den * m] = acc[m]
    return out


def envelope_at(folded: np.ndarray, q: int, *, fs_hz: float, out_fs_hz: float, cutoff_hz: float, first: int,
                count: int, workers: int = -1) -> np.ndarray:
    """Low-passed analytic envelope at ``count`` instants ``(first + j) / out_fs_hz``: the production path.

    ``folded`` (D, n_fft // q) as from ``DelayAndSum.beamform(fold=...)`` (overwritten). The
    analytic signal is formed at ``fs_hz / q``, its magnitude filtered by the Gaussian low-pass
    (-3 dB at ``cutoff_hz``) and evaluated only at the output instants (rational resampling,
    ``fs_hz / q / out_fs_hz`` must be a ratio of small integers). Same result as
    :func:`analytic_envelope` then :func:`lowpass_decimate`, at a fraction of the cost.
    """
    ratio = Fraction(fs_hz / q / out_fs_hz).limit_denominator(64)
    if abs(float(ratio) - fs_hz / q / out_fs_hz) > 1e-9 * float(ratio):
        raise InputError(f"envelope rate {fs_hz / q} Hz is not a small rational multiple of {out_fs_hz} Hz",
                         "use a sample rate that is a simple multiple of the energyscape rate (e.g. 450 kHz)")
    taps = _lowpass_taps(float(cutoff_hz), float(fs_hz / q), int(ratio.denominator)) * np.float32(2.0 / q)
    a = sfft.ifft(folded, axis=1, workers=workers, overwrite_x=True)
    num, den, first, count = int(ratio.numerator), int(ratio.denominator), int(first), int(count)
    h, n = taps.shape[1] // 2, a.shape[1]
    if count > 0 and (first * num) // den - h > -n and ((first + count - 1) * num) // den + h < 2 * n:
        return _abs_lowpass_polyphase(a, taps, num, den, first, count)
    return _abs_lowpass_at(a, taps, num, den, first, count)  # instants far outside the record


@lru_cache(maxsize=16)
def _lowpass_taps(cutoff_hz: float, fs_hz: float, phases: int) -> np.ndarray:
    return gaussian_lowpass_taps(cutoff_hz, fs_hz, phases=phases)
