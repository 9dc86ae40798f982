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
from itertools import combinations

import numba
import numpy as np
from scipy import fft as sfft
from scipy.sparse.csgraph import connected_components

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
    joint : JointConfig, optional
        Then echoes that share a window are fitted together and merged lobes dropped
        (:func:`joint_directions`); None refines each echo alone.
    """

    radius_deg: float = 3.0
    step_deg: float = 1.0
    window_s: float = 0.4e-3
    joint: "JointConfig | None" = None

    def __post_init__(self):
        for name, lo, hi in (("radius_deg", 0.1, 20.0), ("step_deg", 0.05, 5.0), ("window_s", 0.05e-3, 5e-3)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or not lo <= v <= hi:
                raise InputError(f"RefineConfig {name} must be within {lo:g}..{hi:g}, got {v!r}",
                                 f"e.g. RefineConfig({name}={getattr(RefineConfig, name)})")
        if self.joint is not None and not isinstance(self.joint, JointConfig):
            raise InputError(f"RefineConfig joint must be a JointConfig or None, got {self.joint!r}",
                             "e.g. RefineConfig(joint=JointConfig())")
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


def _window_bins(config: RefineConfig, fs_hz: float, band_hz) -> tuple[int, int, int]:
    """The refinement window's length W (a power of two, at least ``config.window_s``) and the
    first and past-the-last FFT bins of the band in it."""
    W = int(2 ** np.ceil(np.log2(max(config.window_s * fs_hz, 16))))
    df = fs_hz / W
    return W, int(np.ceil(band_hz[0] / df)), int(np.floor(band_hz[1] / df)) + 1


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
    plane_wave_fraction : (C,) the share of the window's energy over the microphones (in the band)
        that one plane wave from the best local grid point explains: its steered power over M
        times the energy (the least-squares fit of one source, 0-1)
    """
    units = np.atleast_2d(np.asarray(units, np.float64))
    times = np.atleast_1d(np.asarray(times_s, np.float64))
    C, M = units.shape[0], signals.shape[0]
    if C == 0:
        return units.copy(), np.zeros(0)
    W, k0, k1 = _window_bins(config, fs_hz, band_hz)
    adv0 = units @ positions_m.T / speed_of_sound_m_s  # (C, M): the wave's earlier arrival at each mic
    shift = np.rint(adv0 * fs_hz).astype(np.int64)
    start = np.rint(times * fs_hz).astype(np.int64) - W // 2
    # window m of echo c: x_m[start - shift + n], zero outside the record (the record padded by
    # W on both sides once, so that every index is valid)
    seg = _windows(np.ascontiguousarray(signals, np.float32), start[:, None] - shift, _hann(W))
    spec = sfft.rfft(seg, axis=-1, workers=-1)  # (C, M, W//2+1)
    df = fs_hz / W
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
    energy = np.einsum("ckm,ckm->c", Y.conj(), Y).real * M
    return out, np.clip(best_power / np.maximum(energy, 1e-300), 0.0, 1.0)


@dataclass(frozen=True)
class JointConfig:
    """How echoes that share a refinement window are resolved together (:func:`joint_directions`).

    Parameters
    ----------
    group_deg : float, default 25.0
        Echoes closer than this in direction, and close enough in time to share a window, are
        fitted together (the array's beam is 10-17 deg wide far off the axis: beyond about twice
        that, one echo does not pull the other).
    phantom_ratio : float, default 0.1
        An echo lying between two others of its group is a merged lobe of the two (a phantom)
        when taking it out of the fit raises the residual by less than this fraction of what
        taking out either neighbour does.
    sweeps : int, default 3
        Passes of the coordinate search (each echo's direction in turn, the others held).
    """

    group_deg: float = 25.0
    phantom_ratio: float = 0.1
    sweeps: int = 3

    def __post_init__(self):
        for name, lo, hi in (("group_deg", 1.0, 90.0), ("phantom_ratio", 0.0, 1.0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or not lo <= v <= hi:
                raise InputError(f"JointConfig {name} must be within {lo:g}..{hi:g}, got {v!r}",
                                 f"e.g. JointConfig({name}={getattr(JointConfig, name)})")
        if isinstance(self.sweeps, bool) or not isinstance(self.sweeps, int) or not 1 <= self.sweeps <= 20:
            raise InputError(f"JointConfig sweeps must be a whole number 1..20, got {self.sweeps!r}",
                             "e.g. JointConfig(sweeps=3)")


#: grid levels of the joint fit's direction search: ``step_deg``, then 4x and 16x finer (0.06 deg)
_LEVELS = 3


def _residual(X: np.ndarray, A: np.ndarray) -> np.ndarray:
    """sum_k ||X_k - A_k s_k||^2 with s_k the least-squares amplitudes: X (K, M), A (..., K, M, S)
    -> (...). The normal equations, solved per bin (S is 1-4)."""
    G = np.einsum("...kms,...kmt->...kst", A.conj(), A)
    b = np.einsum("...kms,km->...ks", A.conj(), X)
    S = A.shape[-1]
    G = G + 1e-9 * np.trace(G, axis1=-2, axis2=-1).real[..., None, None] / S * np.eye(S)
    s = np.linalg.solve(G, b[..., None])[..., 0]
    explained = np.einsum("...ks,...ks->...k", b.conj(), s).real
    return float(np.sum(np.abs(X) ** 2)) - explained.sum(axis=-1)


@numba.njit(parallel=True, fastmath=True, cache=True)
def _gain_adding(Xp, Q, f0, df, r):  # pragma: no cover - compiled
    # For each candidate d with steering a_k[m] = exp(2j pi (f0 + k df) r[d, m]): the energy it
    # adds to the fit, sum_k |a^H Xp_k|^2 / (||a||^2 - ||Q_k^H a||^2); Xp (K, M) the data off the
    # fixed columns, Q (K, M, F) their orthonormal basis. The phase advances by a recurrence.
    K, M = Xp.shape
    F = Q.shape[2]
    D = r.shape[0]
    out = np.zeros(D)
    for d in numba.prange(D):
        a = np.empty(M, np.complex128)
        step = np.empty(M, np.complex128)
        for m in range(M):
            a[m] = np.exp(2j * np.pi * f0 * r[d, m])
            step[m] = np.exp(2j * np.pi * df * r[d, m])
        acc = 0.0
        for k in range(K):
            num = 0j
            for m in range(M):
                num += np.conj(a[m]) * Xp[k, m]
            proj = 0.0
            for j in range(F):
                q = 0j
                for m in range(M):
                    q += np.conj(Q[k, m, j]) * a[m]
                proj += q.real * q.real + q.imag * q.imag
            den = M - proj
            if den > 1e-9 * M:
                acc += (num.real * num.real + num.imag * num.imag) / den
            for m in range(M):
                a[m] *= step[m]
        out[d] = acc
    return out


def _residual_adding(X: np.ndarray, fixed: np.ndarray, r: np.ndarray, f0: float, df: float) -> np.ndarray:
    """The residual of :func:`_residual` for the fixed steering (K, M, F) plus each candidate
    direction (its residual delays r (D, M), bins f0 + k df), by the rank-one update of the fixed
    set's projection: per bin, R = ||X_perp||^2 - |a^H X_perp|^2 / (||a||^2 - ||Q^H a||^2), Q an
    orthonormal basis of the fixed columns and X_perp the data off them."""
    if fixed.shape[-1]:
        Q = np.linalg.qr(fixed)[0]  # (K, M, F)
        X_perp = X - np.einsum("kmf,kf->km", Q, np.einsum("kmf,km->kf", Q.conj(), X))
    else:
        Q, X_perp = np.zeros(X.shape + (0,), np.complex128), X
    gain = _gain_adding(np.ascontiguousarray(X_perp), np.ascontiguousarray(Q), float(f0), float(df),
                        np.ascontiguousarray(r, np.float64))
    return float(np.sum(np.abs(X_perp) ** 2)) - gain


class _WindowFit:
    """Plane waves fitted to one window of the microphones' signals (:func:`joint_directions`):
    the window's band spectrum X (K, M), its channels aligned to the sample on ``u0``."""

    def __init__(self, x, positions_m, u0, time_s, *, W, fs_hz, c, k0, k1, config, elevation):
        self.positions, self.fs, self.c, self.config, self.elevation = positions_m, fs_hz, c, config, elevation
        self.shift = np.rint(positions_m @ u0 / c * fs_hz).astype(np.int64)
        start = int(np.rint(time_s * fs_hz)) - W // 2
        seg = _windows(x, (start - self.shift)[None, :], _hann(W))[0]
        self.X = np.ascontiguousarray(sfft.rfft(seg, axis=-1)[:, k0:k1].T).astype(np.complex128)  # (K, M)
        self.df = fs_hz / W
        self.f = (k0 + np.arange(k1 - k0)) * self.df
        self.energy = float(np.sum(np.abs(self.X) ** 2))

    def delays(self, u):
        return np.asarray(u) @ self.positions.T / self.c - self.shift / self.fs

    def steering(self, u):  # (..., 3) -> (..., K, M)
        r = self.delays(u)
        # exp(2j pi f_k r) over the bins by a running product from f_0 in steps of df: two
        # complex exponentials per (direction, microphone) instead of one per bin (in double
        # precision: the residual is a small difference of two large energies)
        factors = np.broadcast_to(np.exp(2j * np.pi * self.df * r)[..., None, :], r.shape[:-1] + self.f.shape + r.shape[-1:]).copy()
        factors[..., 0, :] = np.exp(2j * np.pi * self.f[0] * r)
        return np.cumprod(factors, axis=-2)

    def residual(self, dirs) -> float:
        """The energy left after the least-squares fit of plane waves from ``dirs`` (S, 3)."""
        return float(_residual(self.X, np.stack([self.steering(u) for u in dirs], axis=-1)))

    def search(self, u, fixed):
        """The best direction near ``u`` with the other plane waves (their steering (K, M, F)) held."""
        cfg = self.config
        n = int(np.floor(cfg.radius_deg / cfg.step_deg + 1e-9))
        for level in range(_LEVELS):
            offs = np.arange(-n, n + 1) * np.deg2rad(cfg.step_deg) / 4 ** level
            a, b = (np.meshgrid(offs, offs, indexing="ij") if self.elevation else (offs[:, None], np.zeros((offs.size, 1))))
            e_az, e_el = tangent_basis(u)
            cand = u[None, :] + a.ravel()[:, None] * e_az + b.ravel()[:, None] * e_el
            cand /= np.linalg.norm(cand, axis=1, keepdims=True)
            u = cand[int(np.argmin(_residual_adding(self.X, fixed, self.delays(cand), self.f[0], self.df)))]
        return u

    def fit(self, dirs, sweeps: int) -> np.ndarray:
        """Coordinate search over the directions (S, 3), each in turn with the others held."""
        dirs = np.array(dirs, np.float64)
        for _ in range(sweeps):
            moved = 0.0
            for s in range(len(dirs)):
                others = [self.steering(dirs[o]) for o in range(len(dirs)) if o != s]
                fixed = np.stack(others, axis=-1) if others else np.zeros(self.X.shape + (0,), np.complex128)
                new = self.search(dirs[s], fixed)
                moved = max(moved, float(np.arccos(np.clip(new @ dirs[s], -1.0, 1.0))))
                dirs[s] = new
            if moved < np.deg2rad(self.config.step_deg) / 4 ** _LEVELS:  # settled at the finest grid's step
                break
        return dirs


def _merged_lobe(units: np.ndarray, gain: np.ndarray, ratio: float) -> int | None:
    """Of a group's directions (S, 3) and what each adds to the group's fit (S,), the one (least
    adding first) that lies between two others (within 2 deg of their great circle's arc) and
    adds less than ``ratio`` of what either of them does; None if none."""
    angle = lambda a, b: np.arccos(np.clip(a @ b, -1.0, 1.0))  # noqa: E731
    for i in np.argsort(gain):
        for j, k in combinations([m for m in range(len(units)) if m != i], 2):
            between = angle(units[i], units[j]) + angle(units[i], units[k]) <= angle(units[j], units[k]) + np.deg2rad(2.0)
            if between and gain[i] < ratio * min(gain[j], gain[k]):
                return int(i)
    return None


def joint_directions(signals: np.ndarray, positions_m: np.ndarray, *, fs_hz: float, speed_of_sound_m_s: float,
                     times_s, units, band_hz: tuple[float, float], config: RefineConfig = RefineConfig(),
                     joint: JointConfig = JointConfig(), elevation: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Directions of echoes that share a window, fitted together; merged lobes dropped.

    Two echoes at one range a few beam widths apart or less pull each other's steered power
    toward the other (each one's refined direction sits on the sum of both lobes), and when they
    are closer than about a beam width their lobes merge into one peak between them, stronger
    than either, usually with the two (found by CLEAN, :mod:`echomark.dsp.clean`) beside it. Here
    each group of such echoes is fitted as a sum of plane waves: in the window's spectrum,
    microphone m at frequency f holds sum_s S_s(f) exp(2j pi f u_s . p_m / c), the amplitudes
    S_s(f) by least squares, the directions u_s by a coordinate search (each on a local grid
    ``config.step_deg`` apart within ``config.radius_deg``, then twice on a grid four times finer)
    that minimises the residual: the deterministic maximum-likelihood estimator for several
    sources in white noise (the SAGE / alternating-projection family; Ziskind & Wax 1988). An
    echo that lies between two others of its group and explains almost nothing the two do not
    (``joint.phantom_ratio``) is their merged lobe, and is dropped. (When CLEAN proposed neither
    echo of a merged pair, the lobe has no neighbours to be explained by and stays; see
    docs/robot.md, "Echoes fitted together".)

    Parameters are those of :func:`refine_directions`; ``units`` are the echoes' refined (or
    coarse) directions, strongest echo first.

    Returns
    -------
    units : (C, 3) directions (a lone echo's unchanged)
    phantom : (C,) bool, True for merged lobes
    """
    units = np.atleast_2d(np.asarray(units, np.float64)).copy()
    times = np.atleast_1d(np.asarray(times_s, np.float64))
    W, k0, k1 = _window_bins(config, fs_hz, band_hz)
    x = np.ascontiguousarray(signals, np.float32)
    window = dict(W=W, fs_hz=fs_hz, c=speed_of_sound_m_s, k0=k0, k1=k1, config=config, elevation=elevation)
    C = units.shape[0]
    phantom = np.zeros(C, bool)
    if C < 2:
        return units, phantom
    near_t = np.abs(times[:, None] - times[None, :]) * fs_hz < W / 2
    near_u = units @ units.T > np.cos(np.deg2rad(joint.group_deg))
    # groups: connected components of the link graph
    group = connected_components(near_t & near_u, directed=False)[1]
    for g in np.unique(group):
        members = list(np.flatnonzero(group == g))
        if len(members) < 2:
            continue
        # one window for the group, aligned on the group's mean direction so that the taper
        # barely moves against the echoes
        u0 = units[members].mean(axis=0)
        wf = _WindowFit(x, positions_m, u0 / np.linalg.norm(u0), times[members].mean(), **window)
        units[members] = wf.fit(units[members], joint.sweeps)
        # merged lobes: an echo between two others that adds almost nothing to their fit
        while len(members) >= 3:
            A_all = np.stack([wf.steering(units[o]) for o in members], axis=-1)
            full = _residual(wf.X, A_all)
            gain = np.array([_residual(wf.X, np.delete(A_all, i, axis=-1)) - full for i in range(len(members))])
            dropped = _merged_lobe(units[members], gain, joint.phantom_ratio)
            if dropped is None:
                break
            phantom[members[dropped]] = True
            members.pop(dropped)
            units[members] = wf.fit(units[members], joint.sweeps)
    return units, phantom
