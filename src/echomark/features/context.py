"""An echo's context: where it came from and how strong it is, as a network's second input.

A steered echo's spectrum is coloured by the emitter's and microphones' directivity, by the air
over its range and by the noise under it. A network given only the cochleogram must learn those
from the image; given the echo's direction, range and SNR as well, it can learn the dish's part
of the spectrum apart from them (issue 12: a dish 25 deg off the axis was called empty). The
features are plain numbers scaled to about -1..1 so that no input dominates the first layer.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError

#: the context features, in order: sin(azimuth), sin(elevation), range / 5 m, SNR / 60 dB
CONTEXT_FEATURES = ("sin_azimuth", "sin_elevation", "range_per_5m", "snr_per_60db")
N_CONTEXT = len(CONTEXT_FEATURES)
#: the scales of range and SNR in the context (about the largest ranges and SNRs the sensor gives)
CONTEXT_RANGE_M, CONTEXT_SNR_DB = 5.0, 60.0
#: what each echo's context is computed from: the fields of a front-end echo, the columns of a dataset
ECHO_FIELDS = ("range_m", "azimuth_deg", "elevation_deg", "snr_db")


def echo_context(range_m, azimuth_deg, elevation_deg, snr_db) -> np.ndarray:
    """The context (N, :data:`N_CONTEXT`) float32 of N echoes.

    Parameters
    ----------
    range_m, azimuth_deg, elevation_deg, snr_db : array_like (N,)
        Each echo's range, direction (sensor frame) and SNR, as the front end reports them.

    >>> echo_context([2.5], [30.0], [0.0], [45.0]).round(3).tolist()
    [[0.5, 0.0, 0.5, 0.75]]
    """
    cols = [np.atleast_1d(np.asarray(v, dtype=np.float64)) for v in (range_m, azimuth_deg, elevation_deg, snr_db)]
    n = cols[0].shape
    if any(c.ndim != 1 or c.shape != n for c in cols):
        raise InputError(f"range, azimuth, elevation and SNR must be 1-D arrays of one length, got shapes "
                         f"{[c.shape for c in cols]}", "give one value per echo")
    if not all(np.isfinite(c).all() for c in cols):
        raise InputError("an echo's range, direction or SNR is not finite", "drop echoes with NaN or inf fields")
    r, az, el, snr = cols
    return np.stack([np.sin(np.deg2rad(az)), np.sin(np.deg2rad(el)), r / CONTEXT_RANGE_M, snr / CONTEXT_SNR_DB], axis=1).astype(np.float32)


def context_of_echoes(echoes) -> np.ndarray:
    """:func:`echo_context` of front-end echoes (objects with ``range_m``, ``azimuth_deg``,
    ``elevation_deg``, ``snr_db``)."""
    return echo_context(*([getattr(e, k) for e in echoes] for k in ECHO_FIELDS))


def context_of_rows(data: dict) -> np.ndarray:
    """:func:`echo_context` of a dataset's rows (``range_m``, ``azimuth_deg``, ``elevation_deg``,
    ``snr_db`` columns, as :func:`echomark.dataset.load_dataset` gives them)."""
    missing = [k for k in ECHO_FIELDS if k not in data]
    if missing:
        raise InputError(f"the dataset lacks the column(s) {', '.join(missing)} a context model needs",
                         "rebuild it with `echomark dataset build`")
    return echo_context(*(data[k] for k in ECHO_FIELDS))
