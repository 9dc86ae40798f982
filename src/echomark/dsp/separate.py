"""Echoes hidden by stronger ones: subtract the strong echoes from the microphones' signals, look again.

A 32-microphone array 7 cm across has a main lobe 4-12 deg wide (80-25 kHz) and side lobes
10-15 dB down: a dish 6-16 deg from a wall's or a tripod's echo at the same range, 10-30 dB
weaker, is no peak of the delay-and-sum image (``benchmarks/unproposed.py``). The envelope-image
CLEAN of :mod:`echomark.dsp.clean` subtracts a modelled point spread and is limited by how well
that model matches (a few dB). Here each strong echo is removed where it is exact: from the
channels. For an echo at range ``r`` and direction ``u``:

1. steer the matched-filtered channels at it with the near-field delays of a point at ``r u``
   (at 0.5 m the wavefront's curvature across the array is half a cycle at 80 kHz);
2. cut the steered signal to a flat window of ``half_window_s`` around its peak (a dish echo and
   its plate ring for a few tenths of a millisecond, 20-40 dB down): the echo's waveform ``s(t)``;
3. per microphone, fit the lag (within ``max_lag_s``) and complex gain with which ``s`` appears in
   that channel: the microphones' own gain and delay mismatch and the direction error of the
   candidate are absorbed there (a 1 deg error across 7 cm is a quarter cycle at 80 kHz);
4. subtract each channel's fitted copy, and take the next echo, strongest first, from the residual.

Then the residual is beamformed again and its peaks inside the subtracted windows are the hidden
echoes. A lone echo is removed to the noise (tests: 30-50 dB at 25-75 dB SNR); what stays of a
strong echo is what the plane of a per-channel lag and gain cannot model (an extended reflector
whose parts reach the microphones with different waveforms).

This is CLEAN (Hogbom 1974) in the data domain, a time-domain relative of the subtraction step of
CLEAN-SC (Sijtsma 2007) and of successive interference cancellation; numpy, because it runs on a
few short segments and no library fits per-channel lags and gains of transient wavefronts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import fft as sfft

from .peaks import _number


@dataclass(frozen=True)
class SeparateConfig:
    """How strong echoes are subtracted from the channels (see the module docstring).

    Parameters
    ----------
    n_echoes : int, default 16
        The strongest candidates subtracted, one after another.
    half_window_s : float, default 0.5 ms
        The flat half-width of each echo's time window (its ring is 20-40 dB down at 0.2-0.4 ms;
        0.15 ms leaves 20 dB of a lone echo, 0.5 ms removes it to the noise).
    taper_s : float, default 0.1 ms
        The raised-cosine edge of the window beyond the flat part.
    max_lag_s : float, default 4 us
        Each microphone's lag is searched within this of the modelled one.
    iterations : int, default 2
        Steer, fit, steer again with the fitted lags.
    min_separation_deg : float, default 3.0
        A peak of the residual within this (and the peak range) of a candidate already found is
        that candidate's remainder, not a hidden echo.
    """

    n_echoes: int = 16
    half_window_s: float = 5e-4
    taper_s: float = 1e-4
    max_lag_s: float = 4e-6
    iterations: int = 2
    min_separation_deg: float = 3.0

    def __post_init__(self):
        for name, lo, hi, whole in (("n_echoes", 1, 256, True), ("half_window_s", 2e-5, 5e-3, False),
                                    ("taper_s", 1e-6, 2e-3, False), ("max_lag_s", 0.0, 5e-5, False),
                                    ("iterations", 1, 10, True),
                                    ("min_separation_deg", 0.0, 30.0, False)):
            object.__setattr__(self, name, _number("SeparateConfig", name, getattr(self, name), lo, hi, whole=whole))

    @property
    def reach_s(self) -> float:
        """How far from an echo's time the subtraction changes the channels."""
        return self.half_window_s + self.taper_s + 2 * self.max_lag_s


#: lag search resolution before the parabolic interpolation
LAG_STEP_S = 0.25e-6


def _segment_length(config: SeparateConfig, positions_m: np.ndarray, fs_hz: float, speed_of_sound_m_s: float) -> int:
    aperture_s = 2 * float(np.max(np.linalg.norm(positions_m, axis=1))) / speed_of_sound_m_s
    need = 2 * (config.reach_s + aperture_s) * fs_hz + 64
    return int(sfft.next_fast_len(int(np.ceil(need)), real=True))


def subtract_echoes(signals: np.ndarray, positions_m: np.ndarray, *, fs_hz: float, speed_of_sound_m_s: float,
                    band_hz: tuple[float, float], ranges_m, units, config: SeparateConfig = SeparateConfig()
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The channels with the given echoes subtracted, strongest first.

    Parameters
    ----------
    signals : (M, N) float
        Matched-filtered, band-limited microphone signals; sample ``n`` is time ``n / fs_hz`` after
        the call's start (range ``n c / (2 fs)``). Periodic in N (an inverse rFFT of band spectra):
        the subtraction wraps as they do.
    positions_m : (M, 3) microphone positions, the array centre at the origin.
    fs_hz, speed_of_sound_m_s : float
    band_hz : (lo, hi) the band the signals hold.
    ranges_m : (K,) echo ranges, strongest first; ``units`` (K, 3) their directions.
    config : SeparateConfig

    Returns
    -------
    residual : float64 (M, N)
    removed_db : (K,) how much of the energy of the segment around each echo, over all channels,
        the subtraction removed (0 where a fit would have added energy, and the echo was left).

    Examples
    --------
    A point echo 1 m away (a pulse with a Hann-shaped 25-80 kHz spectrum at each microphone, each
    as early as the spherical wavefront reaches it), removed to rounding:

    >>> import numpy as np
    >>> from echomark.sensor.geometry import ertis_v3d1
    >>> pos = ertis_v3d1().positions_m
    >>> fs, c, n = 450e3, 343.0, 4096
    >>> f = np.fft.rfftfreq(n, 1 / fs)
    >>> band = np.zeros(f.size)
    >>> inside = (f > 25e3) & (f < 80e3)
    >>> band[inside] = np.hanning(inside.sum() + 2)[1:-1]
    >>> u = np.array([0.9, 0.3, np.sqrt(1 - 0.9**2 - 0.3**2)])
    >>> r = 1.0
    >>> lead = (r - np.linalg.norm(r * u - pos, axis=1)) / c     # how much earlier each mic hears it
    >>> t0 = 2 * r / c
    >>> spec = band * np.exp(-2j * np.pi * f * (t0 - lead[:, None]))
    >>> x = np.fft.irfft(spec, n)
    >>> res, removed = subtract_echoes(x, pos, fs_hz=fs, speed_of_sound_m_s=c, band_hz=(25e3, 80e3),
    ...                                ranges_m=[r], units=[u])
    >>> bool(removed[0] > 60)
    True
    """
    x = np.array(signals, dtype=np.float64)
    pos = np.asarray(positions_m, np.float64)
    M, N = x.shape
    ranges_m = np.atleast_1d(np.asarray(ranges_m, np.float64))
    units = np.atleast_2d(np.asarray(units, np.float64))
    removed = np.zeros(ranges_m.size)
    L = min(_segment_length(config, pos, fs_hz, speed_of_sound_m_s), N)
    f_all = sfft.rfftfreq(L, 1.0 / fs_hz)
    sel = np.flatnonzero((f_all >= band_hz[0]) & (f_all <= band_hz[1]))
    if sel.size == 0:
        return x, removed
    f = f_all[sel]
    t = np.arange(L) / fs_hz
    n_lag = int(round(config.max_lag_s / LAG_STEP_S))
    lags = np.arange(-n_lag, n_lag + 1) * LAG_STEP_S
    lag_phase = np.exp(-2j * np.pi * f[:, None] * lags[None, :])  # (F, lags)
    c = float(speed_of_sound_m_s)
    for k, (r, u) in enumerate(zip(ranges_m, units)):
        lead = (r - np.linalg.norm(r * u[None, :] - pos, axis=1)) / c
        i0 = int(round(2 * r / c * fs_hz)) - L // 2
        idx = (i0 + np.arange(L)) % N  # the record is periodic (see signals)
        seg = x[:, idx]
        X = sfft.rfft(seg, axis=1)[:, sel]  # (M, F)
        g = np.ones(M, np.complex128)
        tp = None
        for it in range(config.iterations):
            ph = np.exp(-2j * np.pi * f[None, :] * lead[:, None])
            # steer: undo each channel's lead (and, after a fit, its phase) and average
            Y = (X * ph * (np.conj(g) / np.maximum(np.abs(g), 1e-30))[:, None]).mean(axis=0)
            if tp is None:  # the echo's peak, within the search window around its nominal time
                an = np.zeros(L, np.complex128)
                an[sel] = Y
                env = np.abs(sfft.ifft(an))
                w0 = min(int(3e-4 * fs_hz), L // 2 - 1)
                tp = (L // 2 - w0 + int(np.argmax(env[L // 2 - w0:L // 2 + w0]))) / fs_hz
            q = np.clip((np.abs(t - tp) - config.half_window_s) / config.taper_s, 0.0, 1.0)
            window = 0.5 + 0.5 * np.cos(np.pi * q)
            full = np.zeros(L // 2 + 1, np.complex128)
            full[sel] = Y
            S = sfft.rfft(window * sfft.irfft(full, L))[sel]  # the echo's waveform, windowed
            power = float(np.sum(np.abs(S) ** 2))
            if power <= 0.0:
                break
            Z = X * np.conj(S)[None, :] * ph  # per channel: cross-spectrum at the modelled lead
            if n_lag:
                C = np.abs(Z @ lag_phase)  # (M, lags): the cross-correlation envelope near the lead
                j = np.clip(np.argmax(C, axis=1), 1, lags.size - 2)
                a, b, e = (C[np.arange(M), j + d] for d in (-1, 0, 1))
                den = a - 2 * b + e
                off = np.where(den < 0, 0.5 * (a - e) / np.where(den < 0, den, -1.0), 0.0)
                lead = lead + lags[j] + np.clip(off, -1, 1) * LAG_STEP_S
                ph = np.exp(-2j * np.pi * f[None, :] * lead[:, None])
                Z = X * np.conj(S)[None, :] * ph
            g = Z.sum(axis=1) / power
        else:
            model = g[:, None] * S[None, :] * np.conj(ph)
            full = np.zeros((M, L // 2 + 1), np.complex128)
            full[:, sel] = model
            xm = sfft.irfft(full, L, axis=1)
            before = float(np.sum(seg ** 2))
            after = float(np.sum((seg - xm) ** 2))
            if after < before:  # a fit that adds energy is no echo's: leave the channels alone
                x[:, idx] = seg - xm
                removed[k] = 10 * np.log10(before / max(after, 1e-300))
    return x, removed
