"""Smoothing of the energyscape and weighted-centroid peak detection: the echo candidates.

Threshold rule (documented in the README): the noise floor is the median of the smoothed
energyscape over all directions and ranges (echoes occupy a small fraction of the image, so
the median is the level of noise plus diffuse clutter). A candidate is a local maximum over
``+/- peak_radius_deg`` in angle and ``+/- peak_range_m`` in range that is at least
``threshold_db`` above the noise floor, within ``dynamic_range_db`` (60 dB) of the image's
maximum (which matters only for noise-free data), and, unless ``sidelobe_db`` is None, not more
than ``sidelobe_db`` below a stronger candidate at a similar range (``+/- peak_range_m``): a crude
side-lobe test (delay-and-sum with this sparse array leaves side lobes 6-12 dB down). The front
end replaces it by a point-spread-function test (see ``FrontEnd(sidelobe_rule=...)``).
Its position is the weighted centroid of the samples above half its height in that
neighbourhood: range and unit direction, averaged with weights (value - peak / 2).
``snr_db`` is the peak over the noise floor.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numba
import numpy as np
from scipy import sparse

from ..errors import InputError
from .grids import Directions, angles_of


def _number(cls_name: str, name: str, value, lo: float, hi: float, *, whole: bool = False, odd: bool = False):
    """``value`` as a float (or int) within [lo, hi], else an InputError naming the field."""
    ok = not isinstance(value, bool) and isinstance(value, (int, float, np.integer, np.floating)) and \
        np.isfinite(value) and lo <= value <= hi and (not whole or float(value).is_integer()) and \
        (not odd or int(value) % 2 == 1)
    if not ok:
        kind = "an odd whole number" if odd else "a whole number" if whole else "a number"
        raise InputError(f"{cls_name}.{name} must be {kind} within {lo:g}..{hi:g}, got {value!r}",
                         f"set {name} to {kind} from {lo:g} to {hi:g}, or leave it at its default")
    return int(value) if whole else float(value)


def _validate_fields(config, table) -> None:
    """Check and normalise a frozen config's numeric fields: ``table`` of ``(name, lo, hi, whole)``
    (see :func:`_number`; errors name the config's class)."""
    for name, lo, hi, whole in table:
        object.__setattr__(config, name, _number(type(config).__name__, name, getattr(config, name), lo, hi, whole=whole))


@dataclass(frozen=True)
class SmoothingConfig:
    """Median + Gaussian smoothing of the energyscape (see :func:`smooth_energyscape`).

    >>> SmoothingConfig(median_bins=4)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    echomark.errors.InputError: SmoothingConfig.median_bins must be an odd whole number within 1..101, got 4 (...)
    """

    median_bins: int = 5
    sigma_bins: float = 2.0
    sigma_deg: float = 1.0

    def __post_init__(self):
        object.__setattr__(self, "median_bins", _number("SmoothingConfig", "median_bins", self.median_bins, 1, 101,
                                                        whole=True, odd=True))
        object.__setattr__(self, "sigma_bins", _number("SmoothingConfig", "sigma_bins", self.sigma_bins, 0, 50))
        object.__setattr__(self, "sigma_deg", _number("SmoothingConfig", "sigma_deg", self.sigma_deg, 0, 30))


@dataclass(frozen=True)
class PeakConfig:
    """Which energyscape peaks become echo candidates (see :func:`find_echoes`).

    threshold_db : above the noise floor (the smoothed energyscape's median)
    dynamic_range_db : within this much of the image's maximum (matters only for noise-free data)
    peak_radius_deg, peak_range_m : the neighbourhood a peak is the maximum of, and its centroid's
    max_echoes : at most this many candidates, strongest first
    """

    threshold_db: float = 12.0
    dynamic_range_db: float = 60.0
    peak_radius_deg: float = 6.0
    peak_range_m: float = 0.05
    max_echoes: int = 64

    def __post_init__(self):
        _validate_fields(self, (("threshold_db", 0, 120, False), ("dynamic_range_db", 1, 200, False),
                                ("peak_radius_deg", 0.1, 90, False), ("peak_range_m", 0.001, 1.0, False),
                                ("max_echoes", 1, 10000, True)))


_PEAKS = PeakConfig()
_SMOOTHING = SmoothingConfig()
#: the "level" side-lobe rule's default: drop a candidate this far below a stronger one at its range
LEVEL_SIDELOBE_DB = 8.0


@dataclass(frozen=True)
class Echo:
    """An echo candidate found in the energyscape.

    ``plane_wave_fraction``: with refined directions, the share (0-1) of the echo's energy across
    the microphones, in the refinement window, that one plane wave from its direction explains
    (:func:`echomark.dsp.refine.refine_directions`): near 1 for a compact reflector heard alone,
    lower where several echoes overlap in the window or the sound comes from a spread of
    directions. None when directions are not refined.

    ``separated``: found only after the strongest echoes were subtracted from the channels
    (:mod:`echomark.dsp.separate`); it is steered and windowed from that residual.
    """

    range_m: float
    azimuth_deg: float
    elevation_deg: float
    strength: float
    snr_db: float
    plane_wave_fraction: float | None = None
    separated: bool = False

    def to_dict(self) -> dict:
        return {k: (v if isinstance(v, bool) or v is None else float(v)) for k, v in asdict(self).items()}


@numba.njit(inline="always")
def _med5(a, b, c, d, e):  # pragma: no cover - compiled
    # Branch-free median of five: the median of e and the middle two of the pairs' min/max.
    f = max(min(a, b), min(c, d))
    g = min(max(a, b), max(c, d))
    return max(min(e, f), min(max(e, f), g))


@numba.njit(parallel=True, fastmath=True, cache=True)
def _median_gauss_rows(x, k, taps):  # pragma: no cover - compiled
    # Per row: running median of odd length k (edges replicated), then correlation with the
    # symmetric taps (edges replicated). Fused and branch-free for k = 5 because
    # scipy.ndimage's generic median filter is ~20x slower for these tiny windows.
    n_rows, n = x.shape
    h = k // 2
    g = taps.size // 2
    out = np.empty_like(x)
    for i in numba.prange(n_rows):
        pad = np.empty(n + 2 * h, x.dtype)
        for j in range(n + 2 * h):
            pad[j] = x[i, min(max(j - h, 0), n - 1)]
        med = np.empty(n + 2 * g, x.dtype)
        if k == 5:
            for j in range(n):
                med[g + j] = _med5(pad[j], pad[j + 1], pad[j + 2], pad[j + 3], pad[j + 4])
        elif k == 1:
            for j in range(n):
                med[g + j] = pad[j]
        else:
            buf = np.empty(k, x.dtype)
            for j in range(n):
                for t in range(k):
                    v = pad[j + t]
                    p = t
                    while p > 0 and buf[p - 1] > v:  # insertion sort of k values
                        buf[p] = buf[p - 1]
                        p -= 1
                    buf[p] = v
                med[g + j] = buf[h]
        for j in range(g):
            med[j] = med[g]
            med[n + g + j] = med[n + g - 1]
        acc = np.zeros(n, x.dtype)  # tap by tap over the row: contiguous multiply-adds (SIMD)
        for t in range(taps.size):
            w = taps[t]
            src = med[t:t + n]
            for j in range(n):
                acc[j] += w * src[j]
        out[i] = acc
    return out


@numba.njit(parallel=True, fastmath=True, cache=True)
def _sparse_rows(indptr, indices, data, x):  # pragma: no cover - compiled
    # (CSR matrix) @ x for a dense (D, R) x, rows in parallel; scipy's product is single-threaded.
    out = np.zeros((indptr.size - 1, x.shape[1]), x.dtype)
    for i in numba.prange(indptr.size - 1):
        row = out[i]
        for q in range(indptr[i], indptr[i + 1]):
            w = data[q]
            src = x[indices[q]]
            for j in range(x.shape[1]):
                row[j] += w * src[j]
    return out


def smooth_energyscape(image: np.ndarray, directions: Directions, *, median_bins: int = _SMOOTHING.median_bins,
                       sigma_bins: float = _SMOOTHING.sigma_bins, sigma_deg: float = _SMOOTHING.sigma_deg,
                       kernel=None) -> np.ndarray:
    """Median filter along range, then Gaussian smoothing along range and across directions.

    The median (``median_bins`` range bins, odd) removes impulsive outliers; the Gaussian in
    range has ``sigma_bins`` (cut at 3 sigma); the Gaussian in angle (``sigma_deg``) uses the
    angular distance between directions, so the same code serves the 2D fan and unstructured 3D
    grids. ``kernel`` may pass a precomputed ``directions.gaussian_kernel(sigma_deg)``.
    """
    if median_bins < 1 or median_bins % 2 == 0:
        raise InputError(f"median_bins must be odd and positive, got {median_bins}", "e.g. median_bins=5")
    if sigma_bins > 0:
        g = int(np.ceil(3 * sigma_bins))
        taps = np.exp(-0.5 * (np.arange(-g, g + 1) / sigma_bins) ** 2)
        taps = (taps / taps.sum()).astype(np.float32)
    else:
        taps = np.ones(1, np.float32)
    out = _median_gauss_rows(np.ascontiguousarray(image, dtype=np.float32), int(median_bins), taps)
    if sigma_deg > 0:
        k = kernel if kernel is not None else directions.gaussian_kernel(sigma_deg)
        k = sparse.csr_matrix(k)  # a no-op for the grids' own kernels (CSR already)
        out = _sparse_rows(k.indptr, k.indices, np.asarray(k.data, np.float32), out)
    return out


@numba.njit(parallel=True, cache=True)
def _candidate_mask(img, thr, neighbours, w):  # pragma: no cover - compiled
    # Local maxima along range above thr that nothing within +/- w range bins in the angular
    # neighbourhood exceeds; directions in parallel.
    n_dir, n = img.shape
    mask = np.zeros((n_dir, n), np.bool_)
    for d in numba.prange(n_dir):
        for j in range(1, n - 1):
            v = img[d, j]
            if v <= thr or v < img[d, j - 1] or v < img[d, j + 1]:
                continue
            ok = True
            lo = max(0, j - w)
            hi = min(n, j + w + 1)
            for q in range(neighbours.shape[1]):
                row = neighbours[d, q]
                for jj in range(lo, hi):
                    if img[row, jj] > v:
                        ok = False
                        break
                if not ok:
                    break
            mask[d, j] = ok
    return mask


def _candidates(img, thr, neighbours, w):
    """(direction, range) indices of the candidate maxima, in row-major order."""
    # flatnonzero + divmod: 15x faster than a 2D nonzero, same row-major order
    d, r = np.divmod(np.flatnonzero(_candidate_mask(img, thr, neighbours, w)), img.shape[1])
    return d.astype(np.int64), r.astype(np.int64)


@numba.njit(cache=True)
def _subsample_median(flat, step):  # pragma: no cover - compiled
    # numba's median is a quickselect, O(n) and the same value as np.median (the mean of the two
    # middle values for an even count); np.sort and np.median vary with numpy's SIMD dispatch.
    return np.median(flat[::step])


def noise_floor_of(image: np.ndarray) -> float:
    """Median of the image, from a regular subsample of at most ~40k values (fast, unbiased enough).

    >>> noise_floor_of(np.arange(12, dtype=np.float32).reshape(3, 4))
    5.5
    """
    flat = np.ascontiguousarray(image, dtype=np.float32).ravel()
    step = max(1, flat.size // 40000)
    return float(_subsample_median(flat, step))


@numba.njit(cache=True)
def _suppress(cd, cr, vals, unit, w, cos_radius, sidelobe_ratio, max_keep):  # pragma: no cover - compiled
    # Greedy non-maximum suppression over candidates sorted strongest first: drop one within
    # (angle radius, +/- w bins) of a kept one, or (if sidelobe_ratio > 0) below ratio x a kept one
    # within +/- w bins.
    keep = np.zeros(cd.size, np.bool_)
    kept = np.empty(cd.size, np.int64)
    n_kept = 0
    for i in range(cd.size):
        ok = True
        for q in range(n_kept):
            j = kept[q]
            if abs(cr[i] - cr[j]) > w:
                continue
            dot = unit[cd[i], 0] * unit[cd[j], 0] + unit[cd[i], 1] * unit[cd[j], 1] + unit[cd[i], 2] * unit[cd[j], 2]
            if dot >= cos_radius or vals[i] < vals[j] * sidelobe_ratio:
                ok = False
                break
        if ok:
            keep[i] = True
            kept[n_kept] = i
            n_kept += 1
            if n_kept >= max_keep:
                break
    return keep


def peak_candidates(image: np.ndarray, range_m: np.ndarray, directions: Directions, *,
                    threshold_db: float = _PEAKS.threshold_db, sidelobe_db: float | None = LEVEL_SIDELOBE_DB,
                    dynamic_range_db: float = _PEAKS.dynamic_range_db, peak_radius_deg: float = _PEAKS.peak_radius_deg,
                    peak_range_m: float = _PEAKS.peak_range_m, max_echoes: int = _PEAKS.max_echoes,
                    neighbours: np.ndarray | None = None, noise_floor: float | None = None):
    """Peaks of a (smoothed) energyscape as grid indices, strongest first, before centroiding.

    Returns ``(direction_index, range_index, value)`` arrays; see :func:`find_echoes`.
    """
    image = np.asarray(image, dtype=np.float32)
    if noise_floor is None:
        noise_floor = noise_floor_of(image)
    floor = max(noise_floor, float(np.finfo(np.float32).tiny))
    w = _range_halfwidth(range_m, peak_range_m)
    thr = max(floor * 10 ** (threshold_db / 20), float(image.max()) * 10 ** (-dynamic_range_db / 20))
    if neighbours is None:
        neighbours = padded_neighbours(directions.neighbours(peak_radius_deg))
    cand_d, cand_r = _candidates(image, np.float32(thr), neighbours, w)
    vals = image[cand_d, cand_r]
    order = np.argsort(-vals, kind="stable")
    cand_d, cand_r, vals = cand_d[order], cand_r[order], vals[order]
    ratio = 0.0 if sidelobe_db is None else 10 ** (-sidelobe_db / 20)
    keep = _suppress(cand_d, cand_r, vals, directions.unit, w, np.cos(np.deg2rad(peak_radius_deg)), ratio,
                     max_echoes)
    return cand_d[keep], cand_r[keep], vals[keep]


def _range_halfwidth(range_m, peak_range_m) -> int:
    dr = float(range_m[1] - range_m[0]) if range_m.size > 1 else 1.0
    return max(1, int(round(peak_range_m / dr)))


@numba.njit(cache=True)
def _centroids(image, range_m, unit, cand_d, cand_r, vals, neighbours, w):  # pragma: no cover - compiled
    # For each peak: weights max(value - peak / 2, 0) over its angular neighbours (each counted
    # once) and +/- w range bins; their range centroid and weighted sum of unit vectors.
    n = cand_d.size
    n_rng = image.shape[1]
    rng = np.empty(n)
    vec = np.zeros((n, 3))
    K = neighbours.shape[1]
    for i in range(n):
        d, r, half = cand_d[i], cand_r[i], 0.5 * vals[i]
        lo, hi = max(0, r - w), min(n_rng, r + w + 1)
        col = np.zeros(hi - lo)
        for q in range(K):
            row = neighbours[d, q]
            dup = False
            for p in range(q):
                if neighbours[d, p] == row:
                    dup = True
                    break
            if dup:
                continue
            tot = 0.0
            for j in range(lo, hi):
                v = np.float64(image[row, j]) - half
                if v > 0:
                    col[j - lo] += v
                    tot += v
            for c in range(3):
                vec[i, c] += tot * unit[row, c]
        num = 0.0
        den = 0.0
        for j in range(lo, hi):
            num += col[j - lo] * range_m[j]
            den += col[j - lo]
        rng[i] = num / den if den > 0 else np.nan  # only if vals were not taken from the image
    return rng, vec


def centroid_echoes(image: np.ndarray, range_m: np.ndarray, directions: Directions, cand_d, cand_r, vals, *,
                    neighbours: np.ndarray, peak_range_m: float, noise_floor: float) -> list[Echo]:
    """Weighted-centroid positions (weights: value minus half the peak) of peaks from :func:`peak_candidates`."""
    w = _range_halfwidth(range_m, peak_range_m)
    floor = max(noise_floor, float(np.finfo(np.float32).tiny))
    vals = np.asarray(vals, np.float64)
    if vals.size == 0:
        return []
    rng, vec = _centroids(np.ascontiguousarray(image, np.float32), np.asarray(range_m, np.float64),
                          np.ascontiguousarray(directions.unit, np.float64), np.asarray(cand_d, np.int64),
                          np.asarray(cand_r, np.int64), vals, np.asarray(neighbours, np.int64), w)
    az, el = angles_of(vec)
    snr = 20 * np.log10(vals / floor)
    return [Echo(float(r), float(a), float(e), float(v), float(q))
            for r, a, e, v, q in zip(rng.tolist(), az.tolist(), el.tolist(), vals.tolist(), snr.tolist())]


def find_echoes(image: np.ndarray, range_m: np.ndarray, directions: Directions, *,
                threshold_db: float = _PEAKS.threshold_db, sidelobe_db: float | None = LEVEL_SIDELOBE_DB,
                dynamic_range_db: float = _PEAKS.dynamic_range_db, peak_radius_deg: float = _PEAKS.peak_radius_deg,
                peak_range_m: float = _PEAKS.peak_range_m, max_echoes: int = _PEAKS.max_echoes,
                neighbours: np.ndarray | None = None, noise_floor: float | None = None) -> list[Echo]:
    """Weighted-centroid peaks of a (smoothed) energyscape (D, R), strongest first.

    See the module docstring for the rule. ``neighbours`` may pass a precomputed
    ``padded_neighbours(directions.neighbours(peak_radius_deg))``.
    """
    if noise_floor is None:
        noise_floor = noise_floor_of(np.asarray(image))
    if neighbours is None:
        neighbours = padded_neighbours(directions.neighbours(peak_radius_deg))
    d, r, v = peak_candidates(image, range_m, directions, threshold_db=threshold_db, sidelobe_db=sidelobe_db,
                              dynamic_range_db=dynamic_range_db, peak_radius_deg=peak_radius_deg,
                              peak_range_m=peak_range_m, max_echoes=max_echoes, neighbours=neighbours,
                              noise_floor=noise_floor)
    return centroid_echoes(np.asarray(image, np.float32), range_m, directions, d, r, v, neighbours=neighbours,
                           peak_range_m=peak_range_m, noise_floor=noise_floor)


def padded_neighbours(neighbours: list[np.ndarray]) -> np.ndarray:
    """Neighbour lists as one (D, K) array, short rows padded with the direction itself."""
    k = max(len(n) for n in neighbours)
    out = np.empty((len(neighbours), k), np.intp)
    for d, n in enumerate(neighbours):
        out[d, : len(n)] = n
        out[d, len(n):] = d
    return out
