"""Direction refinement: each echo's direction from the steered power in a short window around
it, on a fine local grid.

The energyscape is computed on a grid whose spacing sets its cost (a 3D grid 2.5 deg apart over
+/-70 x +/-40 deg has ~1700 directions, more than the detector's time allows), and a peak's
weighted centroid on a coarse grid is pulled toward the grid's points and toward a neighbouring
echo's lobe. Here each candidate's direction is re-estimated from the microphones' matched-filtered
signals in a window of ``window_s`` around its time of flight alone: the window's channel spectra
(a short FFT after aligning the channels to the coarse direction to the nearest sample) are
steered to a local grid of ``step_deg`` spacing within ``radius_deg``, and the steered power's
peak is located by a parabola through log power (exact for a Gaussian main lobe). A neighbouring
echo at another range is outside the window; one at the same range is outside the local grid
unless it is closer than ``radius_deg``.

Steered response power over a window is the classical SRP estimator (DiBiase 2000); numba because
no library steers a few hundred arbitrary directions of a 32-channel window this cheaply.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numba
import numpy as np
from scipy import fft as sfft

from ..errors import InputError
from .grids import tangent_basis


@dataclass(frozen=True)
class RefineConfig:
    """How each echo's direction is refined (see the module docstring).

    Parameters
    ----------
    radius_deg : float, default 3.0
        The local grid reaches this far from the coarse direction (at least the coarse grid's
        half-spacing).
    step_deg : float, default 1.0
        The local grid's spacing.
    window_s : float, default 0.4e-3
        The window around the echo's time of flight, rounded up to a power-of-two number of
        samples (0.4 ms at 450 kHz: 256 samples, 0.57 ms, +/- 4.9 cm of range, the bowl's
        reverberation included).
    """

    radius_deg: float = 3.0
    step_deg: float = 1.0
    window_s: float = 0.4e-3

    def __post_init__(self):
        for name, lo, hi in (("radius_deg", 0.1, 20.0), ("step_deg", 0.05, 5.0), ("window_s", 0.05e-3, 5e-3)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or not lo <= v <= hi:
                raise InputError(f"RefineConfig {name} must be within {lo:g}..{hi:g}, got {v!r}",
                                 f"e.g. RefineConfig({name}={getattr(RefineConfig, name)})")
        if self.step_deg > self.radius_deg:
            raise InputError(f"refinement step {self.step_deg} deg exceeds its radius {self.radius_deg} deg",
                             "give step_deg <= radius_deg, e.g. step 1, radius 3")

    def offsets_deg(self) -> np.ndarray:
        n = int(np.floor(self.radius_deg / self.step_deg + 1e-9))
        return np.arange(-n, n + 1) * self.step_deg


@numba.njit(parallel=True, fastmath=True, cache=True)
def _local_power(Yr, Yi, f0, df, resid):  # pragma: no cover - compiled
    # P[c, d] = sum_k |sum_m Y[c, k, m] exp(-2j pi (f0 + k df) resid[c, d, m])|^2; the phase
    # advances over k by a complex recurrence per microphone.
    C, K, M = Yr.shape
    D = resid.shape[1]
    P = np.zeros((C, D))
    for cd in numba.prange(C * D):
        c = cd // D
        d = cd - c * D
        zr = np.empty(M)
        zi = np.empty(M)
        sr = np.empty(M)
        si = np.empty(M)
        for m in range(M):
            ph = -2 * np.pi * f0 * resid[c, d, m]
            zr[m] = np.cos(ph)
            zi[m] = np.sin(ph)
            st = -2 * np.pi * df * resid[c, d, m]
            sr[m] = np.cos(st)
            si[m] = np.sin(st)
        acc = 0.0
        for k in range(K):
            br = 0.0
            bi = 0.0
            for m in range(M):
                yr = Yr[c, k, m]
                yi = Yi[c, k, m]
                br += yr * zr[m] - yi * zi[m]
                bi += yr * zi[m] + yi * zr[m]
                a = zr[m]
                zr[m] = a * sr[m] - zi[m] * si[m]
                zi[m] = a * si[m] + zi[m] * sr[m]
            acc += br * br + bi * bi
        P[c, d] = acc
    return P


@numba.njit(parallel=True, cache=True)
def _windows(x, first, taper):  # pragma: no cover - compiled
    # seg[c, m, n] = x[m, first[c, m] + n] * taper[n], zero outside the record
    C, M = first.shape
    W = taper.size
    N = x.shape[1]
    seg = np.zeros((C, M, W), np.float32)
    for cm in numba.prange(C * M):
        c = cm // M
        m = cm - c * M
        f = first[c, m]
        for n in range(W):
            k = f + n
            if 0 <= k < N:
                seg[c, m, n] = x[m, k] * taper[n]
    return seg


@lru_cache(maxsize=8)
def _hann(n: int) -> np.ndarray:
    return np.hanning(n).astype(np.float32)


def refine_directions(signals: np.ndarray, positions_m: np.ndarray, *, fs_hz: float, speed_of_sound_m_s: float,
                      times_s, units, band_hz: tuple[float, float], config: RefineConfig = RefineConfig(),
                      elevation: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Refined directions of echoes.

    Parameters
    ----------
    signals : (M, N) float
        The microphones' matched-filtered signals (sample n at time n / fs after the call's start).
    positions_m : (M, 3)
        Their positions (the array centre at the origin).
    times_s : (C,)
        Each echo's two-way time of flight.
    units : (C, 3)
        Each echo's coarse direction.
    band_hz : the band steered.
    elevation : bool
        Refine elevation too (3D); False keeps each elevation (a 2D fan cannot measure it).

    Returns
    -------
    units : (C, 3) refined unit vectors
    power : (C,) the steered power at the best local grid point (relative)
    """
    units = np.atleast_2d(np.asarray(units, np.float64))
    times = np.atleast_1d(np.asarray(times_s, np.float64))
    C, (M, N) = units.shape[0], signals.shape
    if C == 0:
        return units.copy(), np.zeros(0)
    W = int(2 ** np.ceil(np.log2(max(config.window_s * fs_hz, 16))))
    adv0 = units @ positions_m.T / speed_of_sound_m_s  # (C, M): the wave's earlier arrival at each mic
    shift = np.rint(adv0 * fs_hz).astype(np.int64)
    start = np.rint(times * fs_hz).astype(np.int64) - W // 2
    # window m of echo c: x_m[start - shift + n], zero outside the record (the record padded by
    # W on both sides once, so that every index is valid)
    seg = _windows(np.ascontiguousarray(signals, np.float32), start[:, None] - shift, _hann(W))
    spec = sfft.rfft(seg, axis=-1, workers=-1)  # (C, M, W//2+1)
    df = fs_hz / W
    k0, k1 = int(np.ceil(band_hz[0] / df)), int(np.floor(band_hz[1] / df)) + 1
    Y = np.ascontiguousarray(np.transpose(spec[:, :, k0:k1], (0, 2, 1)))  # (C, K, M)
    offs = np.deg2rad(config.offsets_deg())
    n = offs.size
    a, b = (np.meshgrid(offs, offs, indexing="ij") if elevation else (offs[:, None], np.zeros((n, 1))))
    a, b = a.ravel(), b.ravel()
    e_az, e_el = tangent_basis(units)
    local = units[:, None, :] + a[None, :, None] * e_az[:, None, :] + b[None, :, None] * e_el[:, None, :]
    local /= np.linalg.norm(local, axis=-1, keepdims=True)  # (C, D, 3)
    resid = local @ positions_m.T / speed_of_sound_m_s - shift[:, None, :] / fs_hz  # (C, D, M)
    P = _local_power(np.ascontiguousarray(Y.real, np.float32), np.ascontiguousarray(Y.imag, np.float32),
                     float(k0 * df), float(df), np.ascontiguousarray(resid))
    shape = (n, n) if elevation else (n, 1)
    grid = np.log(np.maximum(P.reshape(C, *shape), 1e-300))
    flat = grid.reshape(C, -1).argmax(axis=1)
    i, j = np.unravel_index(flat, shape)
    rows = np.arange(C)
    step = offs[1] - offs[0] if n > 1 else 0.0

    def vertex(lm, l0, lp, ok):
        den = lm - 2 * l0 + lp
        v = np.where(ok & (den < 0), 0.5 * (lm - lp) / np.where(den < 0, den, -1.0), 0.0)
        return np.clip(v, -1.0, 1.0)

    ok_i = (i > 0) & (i < shape[0] - 1)
    im, ip = np.clip(i - 1, 0, shape[0] - 1), np.clip(i + 1, 0, shape[0] - 1)
    da = vertex(grid[rows, im, j], grid[rows, i, j], grid[rows, ip, j], ok_i)
    if elevation:
        ok_j = (j > 0) & (j < shape[1] - 1)
        jm, jp = np.clip(j - 1, 0, shape[1] - 1), np.clip(j + 1, 0, shape[1] - 1)
        db = vertex(grid[rows, i, jm], grid[rows, i, j], grid[rows, i, jp], ok_j)
        ang_b = offs[j] + db * step
    else:
        ang_b = np.zeros(C)
    ang_a = offs[i] + da * step
    u = units + ang_a[:, None] * e_az + ang_b[:, None] * e_el
    out = u / np.linalg.norm(u, axis=1, keepdims=True)
    best_power = P.reshape(C, *shape)[rows, i, j]
    return out, best_power
