"""The cochleogram of one echo: gammatone band energies in time frames, a 40 x 106 image.

Window, framing, compression and normalisation (defaults; all in :class:`CochleogramConfig`):

* window: the steered, matched-filtered signal from ``pre_s`` = 0.5 ms before the echo's time
  of flight (``2 r / c``) to 1.64 ms after it (963 samples at 450 kHz: the echo and the
  reverberation inside the dish), with 5 % Tukey ramps; filters start from rest;
* framing: 106 frames of 18 samples (40 us), hop 9 samples (20 us, 50 % overlap), Hann-weighted
  mean of the squared filter output;
* compression: ``10 log10(energy)``;
* normalisation: relative to the image's maximum, floored at ``-floor_db`` = -60 dB and mapped
  to [0, 1] (1 = the strongest cell). Absolute level is dropped on purpose: it depends on range,
  source level and aim, not on the landmark.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.signal import windows

from ..errors import InputError
from .gammatone import GammatoneBank


@dataclass(frozen=True)
class CochleogramConfig:
    """How a cochleogram is cut and scaled (see the module docstring)."""

    n_filters: int = 40
    f_low_hz: float = 20e3
    f_high_hz: float = 110e3
    n_frames: int = 106
    frame_samples: int = 18
    hop_samples: int = 9
    pre_s: float = 0.5e-3
    taper_fraction: float = 0.05
    floor_db: float = 60.0

    @property
    def window_samples(self) -> int:
        return (self.n_frames - 1) * self.hop_samples + self.frame_samples

    def window_start(self, echo_time_s, fs_hz: float):
        """Index of the window's first sample for an echo arriving at ``echo_time_s`` (a number, or
        an array for many echoes); halves round to even, as ``round`` does."""
        s = np.rint((np.asarray(echo_time_s, dtype=np.float64) - self.pre_s) * fs_hz).astype(int)
        return int(s) if s.ndim == 0 else s


@lru_cache(maxsize=8)
def _frame_weights(frame_samples: int) -> np.ndarray:
    w = windows.hann(frame_samples, sym=False)
    return w / w.sum()


@lru_cache(maxsize=8)
def _taper(n: int, fraction: float) -> np.ndarray:
    return windows.tukey(n, fraction)


def frame_energy(y: np.ndarray, cfg: CochleogramConfig) -> np.ndarray:
    """Hann-weighted mean square of ``y`` (..., F, n) in ``cfg.n_frames`` frames: (..., F, n_frames)."""
    w = _frame_weights(cfg.frame_samples)
    p = y * y
    hop, n_frames = cfg.hop_samples, cfg.n_frames
    if cfg.frame_samples == 2 * hop:  # 50 % overlap: weight each hop block once per half-window
        blocks = p[..., : (n_frames + 1) * hop].reshape(*p.shape[:-1], n_frames + 1, hop)
        return blocks[..., :-1, :] @ w[:hop] + blocks[..., 1:, :] @ w[hop:]
    starts = np.arange(n_frames) * hop
    idx = starts[:, None] + np.arange(cfg.frame_samples)[None, :]
    return p[..., idx] @ w


def compress(energy: np.ndarray, floor_db: float) -> np.ndarray:
    """dB re each image's maximum (the last two axes), floored at -floor_db and mapped to [0, 1].

    An all-zero image maps to zeros.
    """
    peak = energy.max(axis=(-2, -1), keepdims=True)
    # float32 and in place, one array: this runs on every candidate of every measurement. The
    # ratios are floored at 10 ** (-floor_db / 10) = 1e-6 and float32 holds them to 1e-7 relative.
    rel = (np.asarray(energy, np.float64) / np.where(peak > 0, peak, 1.0)).astype(np.float32)
    np.maximum(rel, np.float32(10 ** (-floor_db / 10)), out=rel)
    np.log10(rel, out=rel)
    rel *= np.float32(10 / floor_db)
    rel += np.float32(1.0)
    out = np.maximum(rel, np.float32(0.0), out=rel)  # the floor is exactly 0 (float32 log10 misses by 1e-7)
    out[np.broadcast_to(peak <= 0, out.shape)] = 0.0
    return out


def cochleograms(windows, *, fs_hz: float, config: CochleogramConfig = CochleogramConfig(),
                 bank: GammatoneBank | None = None) -> np.ndarray:
    """Cochleograms (B, n_filters, n_frames) of several windows (B, window_samples), filtered in parallel."""
    x = np.asarray(windows)
    if x.ndim != 2 or x.shape[1] != config.window_samples:
        raise InputError(f"cochleogram windows must have shape (B, {config.window_samples}), got {x.shape}",
                         f"stack windows of exactly {config.window_samples} samples as rows of a 2-D array, "
                         "or use a config whose window_samples matches")
    if not np.all(np.isfinite(x)):
        raise InputError("cochleogram window contains NaN or Inf",
                         "replace the non-finite samples or leave that window out")
    # each window scaled to a peak of 1 before float32 filtering: the image is relative to its own
    # maximum anyway, and this keeps squared filter outputs far from float32's under- and overflow
    peak = np.abs(x).max(axis=1, keepdims=True) if len(x) else np.ones((0, 1))
    x = (x / np.where(peak > 0, peak, 1.0)).astype(np.float32)
    if bank is None:
        bank = GammatoneBank(fs_hz, config.f_low_hz, config.f_high_hz, config.n_filters)
    if len(x) == 0:
        return np.zeros((0, config.n_filters, config.n_frames), np.float32)
    x = x * _taper(x.shape[1], config.taper_fraction).astype(np.float32)
    if config.frame_samples == 2 * config.hop_samples:
        # float32 filtering: on every candidate of every measurement, and indistinguishable here
        energy = bank.half_overlap_frame_energy(x, hop=config.hop_samples, weights=_frame_weights(config.frame_samples),
                                                dtype=np.float32)[..., : config.n_frames]
    else:
        energy = frame_energy(bank.filter_many(x), config)
    return compress(energy, config.floor_db)


def cochleogram(window, *, fs_hz: float, config: CochleogramConfig = CochleogramConfig(),
                bank: GammatoneBank | None = None) -> np.ndarray:
    """Cochleogram (n_filters, n_frames) float32 of a windowed echo signal.

    Parameters
    ----------
    window : array (config.window_samples,)
        The echo signal (e.g. from :meth:`echomark.frontend.FrontEndResult.echo_window`).
    fs_hz : float
    config : CochleogramConfig
    bank : GammatoneBank, optional
        A prebuilt bank matching ``fs_hz`` and ``config`` (saves building it per call).

    Examples
    --------
    >>> import numpy as np
    >>> x = np.random.default_rng(0).standard_normal(CochleogramConfig().window_samples)
    >>> cochleogram(x, fs_hz=450e3).shape
    (40, 106)
    """
    x = np.asarray(window)
    if x.shape != (config.window_samples,):
        raise InputError(f"cochleogram window must have {config.window_samples} samples, got shape {x.shape}",
                         f"pass a 1-D window of {config.window_samples} samples, or a config whose window_samples "
                         "matches; use cochleograms() for several")
    return cochleograms(x[None], fs_hz=fs_hz, config=config, bank=bank)[0]
