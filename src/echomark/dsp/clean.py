"""Echoes hidden by stronger ones: subtract the strong echoes' point spreads, look again (CLEAN).

In a room the delay-and-sum energyscape of a 32-microphone array cannot show a dish 10-30 dB
below a wall's or a tripod leg's echo at the same range and a few degrees away: the dish sits on
the stronger echo's main lobe or side lobes and is no peak of its own (how often: docs/robot.md,
``benchmarks/unproposed.py``). :func:`hidden_echoes` takes the strongest candidates, one
by one, and subtracts from the energyscape what each puts at every direction (its own range
profile times its point spread, :class:`~echomark.dsp.sidelobes.PointSpread`), within a range
window around it; peaks of the residual that are clearly above both the noise floor and what the
subtracted spreads had put there are the hidden echoes.

Why amplitudes add here: the energyscape is the low-passed magnitude of the matched-filtered,
beamformed signal. Two echoes a few centimetres apart in range are compressed to pulses a few
millimetres long (the call's 55 kHz band) that do not overlap, so the magnitude of their sum is
the sum of their magnitudes before the low-pass, and the low-pass is linear. The subtraction is
exact for point echoes whose spectrum is the call's; the rest (a dish's own spectrum, the
microphones' gain and phase mismatch) is why a hidden echo must stand ``margin_db`` above the
prediction, and ``extra_threshold_db`` above the usual threshold.

This is CLEAN (Högbom 1974) on the envelope image, one pass over the strongest candidates, not
CLEAN-SC's cross-spectral form (acoular implements that in the frequency domain for stationary
sources; these echoes are transient, so the time-domain image is what there is to clean).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .peaks import _validate_fields


@dataclass(frozen=True)
class CleanConfig:
    """How hidden echoes are looked for (see the module docstring).

    Parameters
    ----------
    n_echoes : int, default 24
        The strongest candidates whose point spreads are subtracted.
    window_m : float, default 0.15
        Each subtraction covers this much range on either side of its echo (the envelope's
        low-pass and the smoothing spread an echo over about +/- 0.1 m).
    extra_threshold_db : float, default 12.0
        A hidden echo must rise this much above the noise floor beyond ``PeakConfig.threshold_db``.
    margin_db : float, default 0.0
        ... and this much above what the subtracted spreads had put at its place; lower frees a
        few more hidden dishes for twice the new candidates (docs/robot.md).
    """

    n_echoes: int = 24
    window_m: float = 0.15
    extra_threshold_db: float = 12.0
    margin_db: float = 0.0

    def __post_init__(self):
        _validate_fields(self, (("n_echoes", 1, 1000, True), ("window_m", 0.01, 1.0, False),
                                ("extra_threshold_db", 0.0, 60.0, False), ("margin_db", -20.0, 40.0, False)))


def subtract_point_spreads(image: np.ndarray, range_m: np.ndarray, cand_d, cand_r, spread_of, *,
                           config: CleanConfig = CleanConfig()) -> tuple[np.ndarray, list]:
    """The residual energyscape, and what was subtracted.

    Parameters
    ----------
    image : (D, R) energyscape (smoothed envelope amplitude)
    range_m : (R,) range of each column
    cand_d, cand_r : grid indices of the candidates, strongest first
    spread_of : callable ``d (K,) -> (K, D)``, the point spreads of echoes from direction indices
        ``d`` at every grid direction (1 at ``d`` itself)
    config : CleanConfig

    Returns
    -------
    residual : float32 (D, R), ``>= 0``
    parts : list of ``(first_column, spread (D,), profile (W,))``: echo k put
        ``spread[:, None] * profile[None, :]`` into columns ``first_column ...`` (see :func:`predicted_at`).
    """
    residual = np.array(image, dtype=np.float32)
    step = float(range_m[1] - range_m[0]) if range_m.size > 1 else 1.0
    half = max(1, int(round(config.window_m / step)))
    parts = []
    ds, rs = np.asarray(cand_d, np.int64)[: config.n_echoes], np.asarray(cand_r, np.int64)[: config.n_echoes]
    if ds.size == 0:
        return np.zeros_like(residual), parts
    spreads = np.asarray(spread_of(ds), np.float32)
    for d, r, spread in zip(ds, rs, spreads):
        lo, hi = max(0, int(r) - half), min(residual.shape[1], int(r) + half + 1)
        profile = np.maximum(residual[int(d), lo:hi], 0.0)  # its range profile: what earlier ones left of it
        block = residual[:, lo:hi]
        block -= spread[:, None] * profile[None, :]
        np.maximum(block, 0.0, out=block)
        parts.append((lo, spread, profile))
    return residual, parts


def predicted_at(parts: list, d, r) -> np.ndarray:
    """What the subtracted echoes had put at cells ``(d[i], r[i])``."""
    d, r = np.asarray(d, np.int64), np.asarray(r, np.int64)
    out = np.zeros(d.shape, np.float64)
    for lo, spread, profile in parts:
        j = r - lo
        inside = (j >= 0) & (j < profile.size)
        out[inside] += spread[d[inside]] * profile[j[inside]]
    return out


def hidden_candidates(residual: np.ndarray, parts: list, cand_d, cand_r, found, *, unit: np.ndarray,
                      range_halfwidth: int, peak_radius_deg: float, config: CleanConfig = CleanConfig()):
    """Of the residual's peaks ``found`` (``(d, r, value)`` arrays, strongest first), those inside
    a subtracted range window (elsewhere the energyscape's peaks are the candidates already, or
    side lobes the side-lobe test dropped) that stand ``config.margin_db`` above what the
    subtracted echoes had put there and are not at a candidate already."""
    d_new, r_new, v_new = (np.asarray(a) for a in found)
    if d_new.size == 0:
        return d_new, r_new, v_new
    inside = np.zeros(r_new.shape, bool)
    for lo, _, profile in parts:
        inside |= (r_new >= lo) & (r_new < lo + profile.size)
    ok = inside & (residual[d_new, r_new] > predicted_at(parts, d_new, r_new) * 10 ** (config.margin_db / 20))
    cand_d, cand_r = np.asarray(cand_d, np.int64), np.asarray(cand_r, np.int64)
    if cand_d.size:
        near_range = np.abs(r_new[:, None] - cand_r[None, :]) <= range_halfwidth
        near_dir = unit[d_new] @ unit[cand_d].T >= np.cos(np.deg2rad(peak_radius_deg))
        ok &= ~(near_range & near_dir).any(axis=1)
    return d_new[ok], r_new[ok], v_new[ok]
