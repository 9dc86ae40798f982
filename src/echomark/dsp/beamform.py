"""Far-field delay-and-sum beamforming in the frequency domain, with exact fractional delays.

A plane wave from unit direction ``u`` reaches microphone ``m`` (at ``p_m``) earlier than the
array centre by ``a_m = p_m . u / c``. Delaying channel ``m`` by ``a_m`` aligns it with the
centre; in the frequency domain that is a factor ``exp(-2j pi f a_m)`` at every bin, exact for
any fractional delay (the vendor rounds delays to whole samples at 450 kHz).

Only the call band is processed (beamforming outside it would add noise and cost). The steered
spectra ``B[d, k] = (1/M) sum_m X[m, k] exp(-2j pi f_k a_dm)`` are computed by a numba kernel that
walks the frequency bins with a complex phase recurrence (one multiply per bin instead of a
sine and a cosine) and vectorises over microphones; this is the stage no library provides at
this speed (acoular's time-domain beamformer is the peer; see ``benchmarks/frontend.py``).
Directions whose delays are opposite (the azimuths +a and -a of the 2D fan in front of the
planar eRTIS array) share one pass: their phases are complex conjugates.
"""

from __future__ import annotations

import numba
import numpy as np

from ..errors import InputError
from ..sensor.geometry import ArrayGeometry
from .grids import Directions


@numba.njit(parallel=True, fastmath=True, cache=True)
def _das_band(xr, xi, z0r, z0i, sr, si, scale, out, first, pos, neg):  # pragma: no cover - compiled
    # xr, xi: (K, M) float32 band spectra; z0, s: (D, M) phase at the first bin and per-bin step.
    # Bin k goes to out[d, (first + k) % L]; the rest of out is zeroed (see dsp.envelope).
    # Directions go in pairs whose advances are opposite (az and -az of a fan in front of a planar
    # array): the phases of one are the conjugates of the other's, so one pass over the bins, with
    # the same four products per microphone, gives both. z0, s are the pos direction's; neg[p] < 0:
    # pos[p] has no partner and only its own sum is written.
    K, M = xr.shape
    L = out.shape[1]
    for p in numba.prange(pos.size):
        d, e = pos[p], neg[p]
        for j in range(L):
            out[d, j] = 0
            if e >= 0:
                out[e, j] = 0
        zr = z0r[d].copy()
        zi = z0i[d].copy()
        stepr = sr[d]
        stepi = si[d]
        j = first
        for k in range(K):
            a1 = np.float32(0.0)
            a2 = np.float32(0.0)
            a3 = np.float32(0.0)
            a4 = np.float32(0.0)
            for m in range(M):
                a = xr[k, m]
                b = xi[k, m]
                c = zr[m]
                f = zi[m]
                a1 += a * c
                a2 += b * f
                a3 += a * f
                a4 += b * c
                zr[m] = c * stepr[m] - f * stepi[m]
                zi[m] = c * stepi[m] + f * stepr[m]
            out[d, j] = complex((a1 - a2) * scale, (a3 + a4) * scale)
            if e >= 0:
                out[e, j] = complex((a1 + a2) * scale, (a4 - a3) * scale)
            j += 1
            if j == L:
                j = 0


def opposite_pairs(advance_s: np.ndarray, tol_s: float = 1e-12) -> tuple[np.ndarray, np.ndarray]:
    """Directions whose advances are opposite, ``advance_s[neg] == -advance_s[pos]`` (to ``tol_s``):
    ``(pos, neg)`` index arrays covering every direction once, ``neg = -1`` where a direction has
    no partner (a direction with zero advances is its own partner and is listed alone)."""
    from scipy.spatial import cKDTree

    adv = np.asarray(advance_s, np.float64)
    dist, partner = cKDTree(adv).query(-adv, distance_upper_bound=tol_s)
    pos, neg, done = [], [], np.zeros(len(adv), bool)
    for d in range(len(adv)):
        if done[d]:
            continue
        e = int(partner[d]) if np.isfinite(dist[d]) else -1
        if e == d or e < 0 or done[e]:
            e = -1
        pos.append(d)
        neg.append(e)
        done[d] = True
        if e >= 0:
            done[e] = True
    return np.array(pos, np.int64), np.array(neg, np.int64)


@numba.njit(parallel=True, cache=True)
def _filter_split(spec, k0, h, channels, weights):  # pragma: no cover - compiled
    # (C, bins) rfft -> real and imaginary (K, M) of spec[channels, k0 + k] * h[k] * weights[m].
    K = h.size
    M = channels.size
    xr = np.empty((K, M), np.float32)
    xi = np.empty((K, M), np.float32)
    for k in numba.prange(K):
        hk = h[k]
        for m in range(M):
            v = spec[channels[m], k0 + k] * hk * weights[m]
            xr[k, m] = v.real
            xi[k, m] = v.imag
    return xr, xi


class DelayAndSum:
    """Band-limited, far-field delay-and-sum beamformer for one FFT size.

    Parameters
    ----------
    geometry : ArrayGeometry
        Only enabled microphones are summed.
    directions : Directions
    fs_hz : float
    n_fft : int
        FFT length of the channel spectra.
    band_hz : (float, float)
        Frequencies processed; bins outside are dropped.
    speed_of_sound_m_s : float

    Attributes
    ----------
    bins : slice of rfft bins processed; ``freqs_hz`` their frequencies.
    """

    def __init__(self, geometry: ArrayGeometry, directions: Directions, *, fs_hz: float, n_fft: int,
                 band_hz: tuple[float, float], speed_of_sound_m_s: float):
        lo, hi = band_hz
        if not 0 <= lo < hi <= fs_hz / 2:
            raise InputError(f"band {lo:.0f}-{hi:.0f} Hz is not within 0..fs/2",
                             f"give band_hz as (lo, hi) with 0 <= lo < hi <= {fs_hz / 2:.0f} Hz, e.g. (20000, 85000)")
        df = fs_hz / n_fft
        k0, k1 = int(np.ceil(lo / df)), int(np.floor(hi / df)) + 1
        self.geometry = geometry
        self.directions = directions
        self.fs_hz = float(fs_hz)
        self.n_fft = int(n_fft)
        self.bins = slice(k0, k1)
        self.freqs_hz = np.arange(k0, k1) * df
        self.channels = geometry.enabled_channels
        self.speed_of_sound_m_s = float(speed_of_sound_m_s)
        self.advance_s = directions.unit @ geometry.positions_m[self.channels].T / speed_of_sound_m_s  # (D, M)
        z0 = np.exp(-2j * np.pi * self.freqs_hz[0] * self.advance_s)
        step = np.exp(-2j * np.pi * df * self.advance_s)
        self._z0r, self._z0i = z0.real.astype(np.float32), z0.imag.astype(np.float32)
        self._sr, self._si = step.real.astype(np.float32), step.imag.astype(np.float32)
        # a symmetric fan (or hemisphere) in front of a planar array: half the work, see _das_band
        self._pos, self._neg = opposite_pairs(self.advance_s)

    @property
    def n_bins(self) -> int:
        return self.freqs_hz.size

    def prepare(self, band_spectra, channel_weights=None) -> tuple[np.ndarray, np.ndarray, float]:
        """Split band spectra (n_bins, n_channels) into the kernel's input: real, imaginary, scale.

        ``channel_weights`` (n_channels,) of 0/1 excludes channels (e.g. dead ones); the sum is
        normalised by the number of channels used.
        """
        x = np.asarray(band_spectra)
        if x.shape != (self.n_bins, self.geometry.n_channels):
            raise InputError(f"band spectra must have shape (bins, channels) = {(self.n_bins, self.geometry.n_channels)}, "
                             f"got {x.shape}", "pass the spectra of every channel of the geometry over the bins, "
                             "e.g. np.fft.rfft(signals, n_fft)[:, beamformer.bins].T")
        if self.channels.size != self.geometry.n_channels:
            x = x[:, self.channels]
        scale = 1.0 / self.channels.size
        if channel_weights is not None:
            w = np.asarray(channel_weights, np.float32)[self.channels]
            if not w.any():
                raise InputError("every enabled channel has zero weight",
                                 "give at least one enabled channel a weight of 1, or pass channel_weights=None")
            x = x * w
            scale = 1.0 / float(w.sum())
        return np.ascontiguousarray(x.real, np.float32), np.ascontiguousarray(x.imag, np.float32), scale

    def prepare_filtered(self, spectra, transfer, channel_weights=None) -> tuple[np.ndarray, np.ndarray, float]:
        """Like :meth:`prepare` for ``spectra[:, bins] * transfer``, in one pass.

        ``spectra`` is a full rfft (n_channels, n_fft // 2 + 1); ``transfer`` (n_bins,) a filter,
        e.g. the matched filter. Saves the intermediate band array of the two-step path.
        """
        w = np.ones(self.channels.size, np.float32)
        scale = 1.0 / self.channels.size
        if channel_weights is not None:
            w = np.asarray(channel_weights, np.float32)[self.channels]
            if not w.any():
                raise InputError("every enabled channel has zero weight",
                                 "give at least one enabled channel a weight of 1, or pass channel_weights=None")
            scale = 1.0 / float(w.sum())
        xr, xi = _filter_split(spectra, self.bins.start, np.asarray(transfer, np.complex64), self.channels, w)
        return xr, xi, scale

    def beamform(self, band_spectra, channel_weights=None, *, fold: int | None = None) -> np.ndarray:
        """Steered spectra for every direction.

        Parameters
        ----------
        band_spectra : complex array (n_bins, n_channels), or the tuple from :meth:`prepare`
            Channel spectra over :attr:`bins` (all channels of the geometry, in order).
        channel_weights : array (n_channels,), optional
            0/1 weights, e.g. to exclude dead channels.
        fold : int, optional
            Return (D, fold) with bin ``k`` of the rfft at column ``k % fold`` and zeros elsewhere:
            the input of :func:`echomark.dsp.envelope.analytic_envelope` (saves a copy).

        Returns
        -------
        complex64 array (D, n_bins), or (D, fold)
        """
        xr, xi, scale = band_spectra if isinstance(band_spectra, tuple) else self.prepare(band_spectra, channel_weights)
        if fold is None:
            out = np.empty((len(self.directions), self.n_bins), np.complex64)
            first = 0
        else:
            if fold < self.n_bins:
                raise InputError(f"cannot fold {self.n_bins} bins into {fold}",
                                 f"give fold >= {self.n_bins}, e.g. n_fft = {self.n_fft}")
            out = np.empty((len(self.directions), fold), np.complex64)
            first = self.bins.start % fold
        _das_band(xr, xi, self._z0r, self._z0i, self._sr, self._si, np.float32(scale), out, first,
                        self._pos, self._neg)
        return out

    def steer(self, band_spectra, azimuth_deg, elevation_deg=0.0, channel_weights=None) -> np.ndarray:
        """Steered spectra toward any directions (not only the grid's).

        ``azimuth_deg`` and ``elevation_deg`` are scalars or equal-length arrays; returns
        (n_bins,) for a scalar direction, else (n_directions, n_bins), complex64.
        """
        from .grids import unit_vectors

        scalar = np.ndim(azimuth_deg) == 0 and np.ndim(elevation_deg) == 0
        az, el = np.broadcast_arrays(np.atleast_1d(azimuth_deg), np.atleast_1d(elevation_deg))
        out = self.steer_advances(band_spectra, self.advances(unit_vectors(az, el)), channel_weights)
        return out[0] if scalar else out

    def advances(self, unit) -> np.ndarray:
        """How much earlier (s) a plane wave from each unit vector (n, 3) reaches each used mic: (n, M)."""
        return np.atleast_2d(unit) @ self.geometry.positions_m[self.channels].T / self.speed_of_sound_m_s

    def steer_advances(self, band_spectra, advance_s, channel_weights=None) -> np.ndarray:
        """Delay-and-sum with explicit per-microphone advances (n, M): (n, n_bins) complex64."""
        xr, xi, scale = band_spectra if isinstance(band_spectra, tuple) else self.prepare(band_spectra, channel_weights)
        adv = np.atleast_2d(advance_s)
        z0 = np.exp(-2j * np.pi * self.freqs_hz[0] * adv)
        step = np.exp(-2j * np.pi * (self.fs_hz / self.n_fft) * adv)
        out = np.empty((adv.shape[0], self.n_bins), np.complex64)
        alone = np.full(adv.shape[0], -1, np.int64)
        _das_band(xr, xi, z0.real.astype(np.float32), z0.imag.astype(np.float32), step.real.astype(np.float32),
                        step.imag.astype(np.float32), np.float32(scale), out, 0, np.arange(adv.shape[0]), alone)
        return out
