"""Envelope of beamformed band spectra: analytic-signal magnitude, 1 kHz low-pass, decimation.

The steered spectra hold only the call band, so the analytic signal can be formed directly at
a reduced rate: its samples at ``t = n q / fs`` are an inverse FFT of length ``N / q`` over the
band bins folded modulo ``N / q`` (exact, as long as the band is narrower than ``fs / q``).
The envelope is then low-passed with a zero-phase Gaussian (-3 dB at the cut-off; no ringing
and no delay, so echo ranges stay true) and resampled to the energyscape rate.
"""

from __future__ import annotations

import numba
import numpy as np
from scipy import fft as sfft


def fold_band(band_spectra: np.ndarray, first_bin: int, length: int) -> np.ndarray:
    """Place band bins (D, K) of an rfft at columns ``(first_bin + k) % length`` of a zeroed (D, length)."""
    d, k = band_spectra.shape
    if k > length:
        raise ValueError(f"band of {k} bins does not fit {length} samples")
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


def lowpass_decimate(env: np.ndarray, fs_hz: float, *, cutoff_hz: float, decimation: int,
                     workers: int = -1) -> np.ndarray:
    """Low-pass (zero-phase Gaussian, -3 dB at ``cutoff_hz``) and decimate along the last axis.

    The output has ``n // decimation`` samples at ``fs_hz / decimation``; output sample j is the
    input's time ``j * decimation / fs_hz`` (no delay). Needs ``cutoff_hz`` well below the
    output Nyquist rate (the response at the new Nyquist frequency must be negligible).
    """
    n = env.shape[-1]
    n_out = n // decimation
    fs_out = fs_hz / decimation
    spec = sfft.rfft(env, axis=-1, workers=workers)
    n_keep = n_out // 2 + 1
    f = np.arange(n_keep) * fs_hz / n
    h = gaussian_lowpass_response(f, cutoff_hz)
    if h[-1] > 1e-4:
        raise ValueError(f"cut-off {cutoff_hz} Hz too close to the output Nyquist {fs_out / 2} Hz")
    spec = spec[..., :n_keep] * h.astype(np.float32)
    return sfft.irfft(spec, n_out, axis=-1, workers=workers) * np.float32(n_out / n)


def gaussian_lowpass_taps(cutoff_hz: float, fs_hz: float, *, truncate: float = 4.5) -> np.ndarray:
    """Time-domain taps (odd length, unit sum) of the Gaussian low-pass -3 dB at ``cutoff_hz``.

    The impulse response of :func:`gaussian_lowpass_response`: a Gaussian of standard deviation
    ``sqrt(ln 2) / (2 pi cutoff)`` seconds, cut at ``truncate`` standard deviations.
    """
    sigma = np.sqrt(np.log(2.0)) / (2 * np.pi * cutoff_hz) * fs_hz
    h = int(np.ceil(truncate * sigma))
    g = np.exp(-0.5 * (np.arange(-h, h + 1) / sigma) ** 2)
    return (g / g.sum()).astype(np.float32)


@numba.njit(parallel=True, fastmath=True, cache=True)
def _abs_lowpass_at(a, taps, decimation, first, count):  # pragma: no cover - compiled
    # out[d, j] = sum_t taps[t] |a[d, (first + j) * decimation + t - h]|, indices modulo the
    # (circular) record length.
    D, L = a.shape
    h = taps.size // 2
    out = np.empty((D, count), np.float32)
    for d in numba.prange(D):
        mag = np.empty(L, np.float32)
        for t in range(L):
            v = a[d, t]
            mag[t] = np.sqrt(v.real * v.real + v.imag * v.imag)
        for j in range(count):
            c = (first + j) * decimation - h
            acc = np.float32(0.0)
            if c >= 0 and c + taps.size <= L:
                for t in range(taps.size):
                    acc += taps[t] * mag[c + t]
            else:
                for t in range(taps.size):
                    acc += taps[t] * mag[(c + t) % L]
            out[d, j] = acc
    return out


def envelope_at(folded: np.ndarray, q: int, *, taps: np.ndarray, decimation: int, first: int, count: int,
                workers: int = -1) -> np.ndarray:
    """Low-passed analytic envelope sampled at ``count`` output instants, the production path.

    ``folded`` (D, n_fft // q) as from ``DelayAndSum.beamform(fold=...)`` (overwritten); the
    analytic signal is formed at fs / q, its magnitude filtered with ``taps`` (see
    :func:`gaussian_lowpass_taps`) and evaluated at rate-fs/q indices ``(first + j) * decimation``.
    Same result as :func:`analytic_envelope` followed by :func:`lowpass_decimate`, computed only
    where the energyscape needs it.
    """
    a = sfft.ifft(folded, axis=1, workers=workers, overwrite_x=True)
    return _abs_lowpass_at(a, taps * np.float32(2.0 / q), decimation, first, count)
