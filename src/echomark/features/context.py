"""An echo's context: where it came from and how strong it is, as a network's second input.

A steered echo's spectrum is coloured by the emitter's and microphones' directivity, by the air
over its range and by the noise under it. A network given only the cochleogram must learn those
from the image; given the echo's direction, range and SNR as well, it can learn the dish's part
of the spectrum apart from them (without them, off-axis dishes were called empty). The
features are plain numbers scaled to about -1..1 so that no input dominates the first layer.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError

#: the context features, in order: sin(azimuth), sin(elevation), range / 5 m, SNR / 60 dB
CONTEXT_FEATURES = ("sin_azimuth", "sin_elevation", "range_per_5m", "snr_per_60db")
N_CONTEXT = len(CONTEXT_FEATURES)
#: the same and the echo's plane-wave fraction (:class:`echomark.dsp.peaks.Echo`, 0-1): how much
#: of its energy over the microphones one direction explains. A dish heard alone is one compact
#: reflector; most empty candidates are not (overlapping clutter, side-lobe residues, diffuse
#: walls; the numbers are in docs/robot.md).
PLANE_WAVE_FEATURES = CONTEXT_FEATURES + ("plane_wave_fraction",)
#: the same and whether the echo was found only once stronger ones were subtracted from the
#: channels (0 or 1; :mod:`echomark.dsp.separate`): such candidates are mostly clutter the strong
#: echoes hid (legs, boxes, wall points), and a network told so can demand more of them
SEPARATED_FEATURES = PLANE_WAVE_FEATURES + ("separated",)
#: the feature sets a model may name in its config.json, by the name ``echomark train --context`` takes
CONTEXT_SETS = {"basic": CONTEXT_FEATURES, "plane-wave": PLANE_WAVE_FEATURES, "separated": SEPARATED_FEATURES}
#: the scales of range and SNR in the context (about the largest ranges and SNRs the sensor gives)
CONTEXT_RANGE_M, CONTEXT_SNR_DB = 5.0, 60.0
#: what each echo's context is computed from: the fields of a front-end echo, the columns of a dataset
ECHO_FIELDS = ("range_m", "azimuth_deg", "elevation_deg", "snr_db")


def context_set(features) -> tuple:
    """The known feature set ``features`` names (a set's name or its feature list), as a tuple."""
    if isinstance(features, str) and features in CONTEXT_SETS:
        return CONTEXT_SETS[features]
    t = tuple(features) if isinstance(features, (list, tuple)) else None
    if t not in CONTEXT_SETS.values():
        raise InputError(f"{features!r} is not one of this version's context feature sets",
                         f"use one of {', '.join(CONTEXT_SETS)} ({'; '.join(', '.join(v) for v in CONTEXT_SETS.values())})")
    return t


def echo_context(range_m, azimuth_deg, elevation_deg, snr_db, plane_wave_fraction=None, separated=None) -> np.ndarray:
    """The context (N, :data:`N_CONTEXT`) float32 of N echoes, (N, N_CONTEXT + 1) with their
    plane-wave fractions, (N, N_CONTEXT + 2) with those and whether each was separated.

    Parameters
    ----------
    range_m, azimuth_deg, elevation_deg, snr_db : array_like (N,)
        Each echo's range, direction (sensor frame) and SNR, as the front end reports them.
    plane_wave_fraction : array_like (N,), optional
        Each echo's plane-wave fraction (0-1), for a ``plane-wave`` context.
    separated : array_like (N,) of bool, optional
        Each echo's ``Echo.separated``, for a ``separated`` context (needs the plane-wave fraction).

    >>> echo_context([2.5], [30.0], [0.0], [45.0]).round(3).tolist()
    [[0.5, 0.0, 0.5, 0.75]]
    >>> echo_context([2.5], [30.0], [0.0], [45.0], [0.5]).round(3).tolist()
    [[0.5, 0.0, 0.5, 0.75, 0.5]]
    >>> echo_context([2.5], [30.0], [0.0], [45.0], [0.5], [True]).round(3).tolist()
    [[0.5, 0.0, 0.5, 0.75, 0.5, 1.0]]
    """
    if separated is not None and plane_wave_fraction is None:
        raise InputError("a separated context also takes the plane-wave fraction", "give both, or neither")
    values = (range_m, azimuth_deg, elevation_deg, snr_db) + (() if plane_wave_fraction is None else (plane_wave_fraction,))
    cols = [np.atleast_1d(np.asarray(v, dtype=np.float64)) for v in values]
    n = cols[0].shape
    if any(c.ndim != 1 or c.shape != n for c in cols):
        raise InputError(f"range, azimuth, elevation and SNR (and plane-wave fraction) must be 1-D arrays of one "
                         f"length, got shapes {[c.shape for c in cols]}", "give one value per echo")
    if not all(np.isfinite(c).all() for c in cols):
        raise InputError("an echo's range, direction, SNR or plane-wave fraction is not finite",
                         "drop echoes with NaN or inf fields (a plane-wave context needs refined directions)")
    r, az, el, snr = cols[:4]
    out = [np.sin(np.deg2rad(az)), np.sin(np.deg2rad(el)), r / CONTEXT_RANGE_M, snr / CONTEXT_SNR_DB]
    if plane_wave_fraction is not None:
        if ((cols[4] < 0) | (cols[4] > 1)).any():
            raise InputError("a plane-wave fraction lies outside 0..1", "give Echo.plane_wave_fraction as measured")
        out.append(cols[4])
    if separated is not None:
        flag = np.atleast_1d(np.asarray(separated, dtype=np.float64))
        if flag.shape != n or not np.isin(flag, (0.0, 1.0)).all():
            raise InputError("the separated flags must be one 0/1 (or bool) per echo", "give Echo.separated of each echo")
        out.append(flag)
    return np.stack(out, axis=1).astype(np.float32)


def context_of_echoes(echoes, features=CONTEXT_FEATURES) -> np.ndarray:
    """:func:`echo_context` of front-end echoes (objects with ``range_m``, ``azimuth_deg``,
    ``elevation_deg``, ``snr_db``, and ``plane_wave_fraction`` for the ``plane-wave`` set)."""
    features = context_set(features)
    base = [[getattr(e, k) for e in echoes] for k in ECHO_FIELDS]
    if features in (PLANE_WAVE_FEATURES, SEPARATED_FEATURES):
        pw = [getattr(e, "plane_wave_fraction", None) for e in echoes]
        if any(v is None for v in pw):
            raise InputError("this model takes each echo's plane-wave fraction, which only a front end with refined "
                             "directions measures", "run the detector with refine=RefineConfig() (the robot "
                             "bundle's front end does)")
        if features == SEPARATED_FEATURES:
            return echo_context(*base, pw, [bool(getattr(e, "separated", False)) for e in echoes])
        return echo_context(*base, pw)
    return echo_context(*base)


def context_of_rows(data: dict, features=CONTEXT_FEATURES) -> np.ndarray:
    """:func:`echo_context` of a dataset's rows (``range_m``, ``azimuth_deg``, ``elevation_deg``,
    ``snr_db`` and, for the ``plane-wave`` set, ``plane_wave_fraction`` columns, as
    :func:`echomark.dataset.load_dataset` gives them)."""
    features = context_set(features)
    need = ECHO_FIELDS + features[len(CONTEXT_FEATURES):]  # plane_wave_fraction, separated: columns of those names
    missing = [k for k in need if k not in data]
    if missing:
        raise InputError(f"the dataset lacks the column(s) {', '.join(missing)} a context model needs",
                         "rebuild it with `echomark dataset build` (plane-wave fractions need a preset with "
                         "refined directions, e.g. robot; separated flags a config with \"separate\": true)")
    return echo_context(*(data[k] for k in need))
