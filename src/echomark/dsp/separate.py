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

from .peaks import _validate_fields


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
    calibration_echoes : int, default 6
        The microphones' own lag and gain (their mismatch: a property of the array, not of an
        echo) are the median of free per-channel fits to this many of the strongest echoes (at
        least three; fewer: none assumed). Each echo is then fitted with four numbers only (a
        common lag, a direction correction, one gain), so that a weaker echo in its window is not
        absorbed into it.
    passes : int, default 2
        Subtracting a strong echo also subtracts what a weaker one in its window puts in its beam,
        and leaves a mirrored lobe of the weaker one on the strong one's other side. From the
        second pass on, the echoes found in the residual are subtracted first and the strong ones
        fitted again without them (alternating projection, as in SAGE); their residual is looked
        at again.
    depth_db : float, default 40
        A hidden echo must be within this of the strongest echo subtracted at its range: further
        down lie the subtraction's own leftovers (a dish's echo rings 40-45 dB down beyond the window).
    """

    n_echoes: int = 16
    half_window_s: float = 5e-4
    taper_s: float = 1e-4
    max_lag_s: float = 4e-6
    iterations: int = 2
    min_separation_deg: float = 3.0
    calibration_echoes: int = 6
    passes: int = 2
    depth_db: float = 40.0

    def __post_init__(self):
        _validate_fields(self, (("n_echoes", 1, 256, True), ("half_window_s", 2e-5, 5e-3, False),
                                ("taper_s", 1e-6, 2e-3, False), ("max_lag_s", 0.0, 5e-5, False),
                                ("iterations", 1, 10, True), ("min_separation_deg", 0.0, 30.0, False),
                                ("calibration_echoes", 0, 64, True), ("passes", 1, 4, True),
                                ("depth_db", 0.0, 80.0, False)))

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
                    band_hz: tuple[float, float], ranges_m, units, config: SeparateConfig = SeparateConfig(),
                    calibration: tuple | None = None, live=None) -> tuple[np.ndarray, np.ndarray, tuple]:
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
    calibration : (lag_s (M,), gain (M,)), optional
        The microphones' own lag and gain, e.g. from an earlier call on the same recording;
        default: estimated from the strongest ``config.calibration_echoes`` echoes given.
    live : (M,) bool, optional
        The channels to fit and subtract from (default all): one left out of beamforming (dead,
        clipped) is left as it is.

    Returns
    -------
    residual : float64 (M, N)
    removed_db : (K,) how much of the energy of the segment around each echo, over all channels,
        the subtraction removed (0 where a fit would have added energy, and the echo was left).
    calibration : (lag_s, gain) used (zeros and ones when fewer than three echoes were given)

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
    >>> res, removed, _ = subtract_echoes(x, pos, fs_hz=fs, speed_of_sound_m_s=c, band_hz=(25e3, 80e3),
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
    fit = _Fitter(config, pos, fs_hz, speed_of_sound_m_s, band_hz, N, live)
    if fit.sel.size == 0 or ranges_m.size == 0:
        return x, removed, (fit.lag_cal, fit.gain_cal)
    if calibration is not None:
        fit.lag_cal, fit.gain_cal = (np.asarray(a, np.float64) for a in calibration)
    else:  # the array's own per-microphone lag and gain (mismatch), the median over the strongest echoes
        fit.calibrate(x, ranges_m[: config.calibration_echoes], units[: config.calibration_echoes])
    fit.gain_cal = np.where(fit.live, fit.gain_cal, 0.0)
    for k, (r, u) in enumerate(zip(ranges_m, units)):
        idx, seg, model = fit.model(x, r, u)
        if model is None:
            continue
        before = float(np.sum(seg ** 2))
        after = float(np.sum((seg - model) ** 2))
        if after < before:  # a fit that adds energy is no echo's: leave the channels alone
            x[:, idx] = seg - model
            removed[k] = 10 * np.log10(before / max(after, 1e-300))
    return x, removed, (fit.lag_cal, fit.gain_cal)


class _Fitter:
    """One recording's segments, lag search and array calibration (see :func:`subtract_echoes`)."""

    def __init__(self, config: SeparateConfig, pos: np.ndarray, fs_hz: float, c: float, band_hz, n: int, live=None):
        self.config, self.pos, self.fs, self.c, self.N = config, pos, float(fs_hz), float(c), n
        self.L = L = min(_segment_length(config, pos, fs_hz, c), n)
        f_all = sfft.rfftfreq(L, 1.0 / fs_hz)
        self.sel = np.flatnonzero((f_all >= band_hz[0]) & (f_all <= band_hz[1]))
        self.f = f_all[self.sel]
        self.t = np.arange(L) / fs_hz
        n_lag = int(round(config.max_lag_s / LAG_STEP_S))
        self.lags = np.arange(-n_lag, n_lag + 1) * LAG_STEP_S
        lag_phase = np.exp(-2j * np.pi * self.f[:, None] * self.lags[None, :])  # (F, lags)
        self.lag_phase_parts = np.ascontiguousarray(lag_phase.real), np.ascontiguousarray(lag_phase.imag)
        # lags linear in the microphone position (a direction error) and a common one: 4 unknowns
        self.design = np.column_stack([np.ones(len(pos)), pos])
        self.lag_cal = np.zeros(len(pos))
        self.gain_cal = np.ones(len(pos))
        self.live = np.ones(len(pos), bool) if live is None else np.asarray(live, bool)

    def _nominal_lead(self, r, u):
        """How much earlier (s) each microphone hears a point at range r, direction u, than the centre."""
        return (r - np.linalg.norm(r * u[None, :] - self.pos, axis=1)) / self.c

    def _segment(self, x, r):
        i0 = int(round(2 * r / self.c * self.fs)) - self.L // 2
        idx = (i0 + np.arange(self.L)) % self.N  # the record is periodic (see subtract_echoes)
        seg = x[:, idx]
        return idx, seg, sfft.rfft(seg, axis=1)[:, self.sel]

    def _channel_lags(self, Z):
        """Each channel's lag (s) at the peak of its cross-correlation envelope with the template."""
        lags = self.lags
        if lags.size < 3:
            return np.zeros(Z.shape[0])
        # |Z @ lag_phase| as four real products: numpy's complex product of these small arrays is 5x slower
        Er, Ei = self.lag_phase_parts
        Zr, Zi = np.ascontiguousarray(Z.real), np.ascontiguousarray(Z.imag)
        C = np.hypot(Zr @ Er - Zi @ Ei, Zr @ Ei + Zi @ Er)  # (M, lags)
        j = np.clip(np.argmax(C, axis=1), 1, lags.size - 2)
        rows = np.arange(Z.shape[0])
        a, b, e = C[rows, j - 1], C[rows, j], C[rows, j + 1]
        den = a - 2 * b + e
        off = np.where(den < 0, 0.5 * (a - e) / np.where(den < 0, den, -1.0), 0.0)
        return lags[j] + np.clip(off, -1, 1) * LAG_STEP_S

    def _fit(self, X, r, u, *, free: bool):
        """Template and per-channel model of the echo at range r, direction u in segment spectra X.

        ``free``: every channel's lag and complex gain fitted (calibration); else the calibrated
        array with a lag plane (common lag + direction error) and one complex gain."""
        cfg, f = self.config, self.f
        lead = self._nominal_lead(r, u) + self.lag_cal
        gain = np.where(self.live, self.gain_cal, 0.0).astype(np.complex128)
        ph = np.exp(-2j * np.pi * f[None, :] * lead[:, None])
        tp, S = None, None
        for _ in range(cfg.iterations):
            # steer: undo each channel's lead and gain, average over the channels that hear anything
            live = np.abs(gain) > 1e-6 * np.max(np.abs(gain))
            inverse = np.where(live, 1.0 / np.where(live, gain, 1.0), 0.0)
            Y = (X * ph * inverse[:, None]).sum(axis=0) / max(int(live.sum()), 1)
            if tp is None:  # the echo's peak, near its nominal time
                an = np.zeros(self.L, np.complex128)
                an[self.sel] = Y
                env = np.abs(sfft.ifft(an))
                w0 = min(int(3e-4 * self.fs), self.L // 2 - 1)
                tp = (self.L // 2 - w0 + int(np.argmax(env[self.L // 2 - w0:self.L // 2 + w0]))) / self.fs
            q = np.clip((np.abs(self.t - tp) - cfg.half_window_s) / cfg.taper_s, 0.0, 1.0)
            full = np.zeros(self.L // 2 + 1, np.complex128)
            full[self.sel] = Y
            S = sfft.rfft((0.5 + 0.5 * np.cos(np.pi * q)) * sfft.irfft(full, self.L))[self.sel]
            power = float(np.sum(np.abs(S) ** 2))
            if power <= 0.0:
                return None, None, None
            Z = X * np.conj(S)[None, :] * ph  # per channel: cross-spectrum at the modelled lead
            tau = self._channel_lags(Z)
            if not free:  # only the plane of lags: a weaker echo in the window cannot be absorbed
                coef, *_ = np.linalg.lstsq(self.design[self.live], tau[self.live], rcond=None)
                tau = self.design @ coef
            lead = lead + tau
            ph = np.exp(-2j * np.pi * f[None, :] * lead[:, None])
            z = (X * np.conj(S)[None, :] * ph).sum(axis=1) / power  # per-channel complex gain
            if free:
                gain = np.where(self.live, z, 0.0)
            else:
                cal = self.gain_cal
                gain = cal * (np.sum(cal * z) / np.sum(cal * cal))
        return S, lead, gain

    def calibrate(self, x, ranges_m, units):
        """The per-channel lag and gain common to the strongest echoes (at least three), from
        free fits: the microphones' mismatch, not any one echo's."""
        if len(ranges_m) < 3:
            return
        lags, gains = [], []
        for r, u in zip(ranges_m, units):
            _, _, X = self._segment(x, r)
            S, lead, gain = self._fit(X, r, u, free=True)
            if S is None:
                continue
            extra = lead - self._nominal_lead(r, u)
            live = self.live
            coef, *_ = np.linalg.lstsq(self.design[live], extra[live], rcond=None)  # its direction error and time
            lags.append(np.where(live, extra - self.design @ coef, 0.0))
            mag = np.abs(gain)
            if np.mean(mag[self.live]) > 0:
                gains.append(mag / np.mean(mag[self.live]))
        if len(lags) >= 3 and len(gains) >= 3:
            self.lag_cal = np.median(lags, axis=0)
            self.gain_cal = np.median(gains, axis=0)

    def model(self, x, r, u):
        """``(indices, segment, model)`` of the echo at r, u in the current signals ``x``."""
        idx, seg, X = self._segment(x, r)
        S, lead, gain = self._fit(X, r, u, free=False)
        if S is None:
            return idx, seg, None
        full = np.zeros((len(self.pos), self.L // 2 + 1), np.complex128)
        full[:, self.sel] = gain[:, None] * S[None, :] * np.exp(2j * np.pi * self.f[None, :] * lead[:, None])
        return idx, seg, sfft.irfft(full, self.L, axis=1)
