"""The microphones' side of PDM: sigma-delta modulation of simulated signals to 1-bit streams at
4.5 MHz, and PCM to vendor PDM words (what ``echomark simulate --format bin`` writes).

>>> import numpy as np
>>> words = pcm_to_pdm(np.zeros((32, 16384)))
>>> words.size, words.dtype.str
(163840, '<u4')
"""

from __future__ import annotations

import numba
import numpy as np
from scipy import signal

from ..errors import InputError
from ..sensor.pdm import DECIMATION, PCM_FS_HZ, PDM_FS_HZ
from ..sensor.pdm_file import WORD_BLOCK, encode_pdm


#: noise-transfer-function zero of the modulator; placed inside the band (not at DC) it lowers
#: the in-band (0-100 kHz) quantisation noise by ~3 dB over the plain (1 - z^-1)^2.
SDM_ZERO_HZ = 60e3


@numba.njit(cache=True)
def _sdm2(x, c1):  # pragma: no cover - compiled
    # Second-order error-feedback modulator: y = x + (1 - c1 z^-1 + z^-2) e, c1 = 2 cos(theta_zero).
    C, T = x.shape
    out = np.empty((C, T), np.uint8)
    for c in range(C):
        e1 = 0.0
        e2 = 0.0
        for t in range(T):
            w = x[c, t] - c1 * e1 + e2
            y = 1.0 if w >= 0.0 else -1.0
            e2 = e1
            e1 = y - w
            out[c, t] = 1 if y > 0 else 0
    return out


def sigma_delta_modulate(x) -> np.ndarray:
    """Second-order sigma-delta modulation of signals at the PDM rate (1-bit, as in a digital MEMS mic).

    Error-feedback structure with noise transfer function ``1 - 2 cos(w0) z^-1 + z^-2``, its zero
    pair at 60 kHz; a 0.5 full-scale tone decodes with about 52 dB SNR over 0-100 kHz.

    Parameters
    ----------
    x : array (C, T) or (T,)
        Signals at 4.5 MHz, full scale +/-1; keep peaks below about 0.7 for stability.

    Returns
    -------
    bits : uint8 array (C, T) of 0/1 (1 = +1).
    """
    x = np.atleast_2d(np.asarray(x, dtype=np.float64))
    if not np.all(np.isfinite(x)):
        raise InputError("cannot modulate NaN or Inf", "replace or remove non-finite samples before modulating")
    peak = np.abs(x).max(initial=0.0)
    if peak > 0.9:
        raise InputError(f"peak {peak:.2f} overloads the 1-bit modulator", "scale the signal below 0.7 full scale")
    return _sdm2(np.ascontiguousarray(x), 2.0 * np.cos(2 * np.pi * SDM_ZERO_HZ / PDM_FS_HZ))


#: the 1-bit modulator's stable range (full scale): louder peaks are clipped before encoding
MODULATOR_LIMIT = 0.7


def clipped_pcm_to_pdm(pcm) -> tuple[np.ndarray, bool]:
    """:func:`pcm_to_pdm` of PCM at 450 kHz clipped to +/-:data:`MODULATOR_LIMIT` first (a
    simulated direct burst can exceed it); returns ``(words, whether anything was clipped)``."""
    x = np.asarray(pcm)
    clipped = bool(np.abs(x).max(initial=0.0) > MODULATOR_LIMIT)
    return pcm_to_pdm(np.clip(x, -MODULATOR_LIMIT, MODULATOR_LIMIT) if clipped else x), clipped


def pcm_to_pdm(pcm, *, fs_hz: float = PCM_FS_HZ) -> np.ndarray:
    """PCM at 450 kHz (C, N) -> PDM words: interpolate by 10, then sigma-delta modulate.

    The stream is padded with silence to a whole number of 32,768-word blocks (N = 16,384 gives
    exactly the default 163,840 words).
    """
    if fs_hz != PCM_FS_HZ:
        raise InputError(f"PDM encoding needs PCM at {PCM_FS_HZ:.0f} Hz, got {fs_hz}",
                         f"resample the PCM to {PCM_FS_HZ:.0f} Hz and pass fs_hz={PCM_FS_HZ:.0f}")
    pcm = np.atleast_2d(np.asarray(pcm, dtype=np.float64))
    up = signal.resample_poly(pcm, DECIMATION, 1, axis=1)
    pad = -up.shape[1] % WORD_BLOCK
    if pad:
        up = np.pad(up, ((0, 0), (0, pad)))
    return encode_pdm(sigma_delta_modulate(up))


