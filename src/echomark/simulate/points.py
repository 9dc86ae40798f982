"""Ideal point reflectors: the call delayed exactly (fractional delays, frequency domain) per microphone.

The reference scene for the front end's tests and the built-in example recording: each
reflector returns a copy of the call, delayed by the exact emitter -> reflector -> microphone
path (spherical wavefronts), with an amplitude given at the array centre.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import fft as sfft

from ..dsp.grids import unit_vectors
from ..errors import InputError
from ..sensor.call import Call, speed_of_sound
from ..sensor.geometry import ArrayGeometry, ertis_v3d1
from ..sensor.recording import Recording


@dataclass(frozen=True)
class PointReflector:
    """A point reflector at (range, azimuth, elevation) from the array centre, echo amplitude at the mics."""

    range_m: float
    azimuth_deg: float
    elevation_deg: float = 0.0
    amplitude: float = 1.0

    @property
    def position_m(self) -> np.ndarray:
        return self.range_m * unit_vectors(self.azimuth_deg, self.elevation_deg)


def delayed_copies(waveform: np.ndarray, delays_s: np.ndarray, amplitudes, *, fs_hz: float, n_samples: int) -> np.ndarray:
    """Sum over sources of ``amplitude * waveform(t - delay)`` per channel: exact fractional delays.

    ``delays_s`` and ``amplitudes`` have shape (sources, channels). Returns (channels, n_samples).
    """
    delays_s = np.atleast_2d(delays_s)
    amplitudes = np.broadcast_to(np.atleast_2d(amplitudes), delays_s.shape)
    n_fft = sfft.next_fast_len(n_samples + waveform.size, real=True)
    f = sfft.rfftfreq(n_fft, 1 / fs_hz)
    spec = sfft.rfft(waveform, n_fft)
    total = np.zeros((delays_s.shape[1], f.size), np.complex128)
    for d, a in zip(delays_s, amplitudes):
        total += a[:, None] * np.exp(-2j * np.pi * f[None, :] * d[:, None])
    return sfft.irfft(total * spec, n_fft, axis=1)[:, :n_samples]


def point_reflector_recording(reflectors, *, geometry: ArrayGeometry | None = None, call: Call | None = None,
                              fs_hz: float = 450e3, n_samples: int = 16384, temperature_c: float = 20.0,
                              noise_rms: float = 0.0, seed: int | None = None) -> Recording:
    """A recording of point reflectors with optional white Gaussian noise.

    Parameters
    ----------
    reflectors : iterable of PointReflector
    noise_rms : float
        Standard deviation of independent white noise per channel (full band).
    seed : int
        Seed of the noise (required when ``noise_rms > 0``).

    Examples
    --------
    >>> rec = point_reflector_recording([PointReflector(2.0, 10.0)])
    >>> rec.signals.shape
    (32, 16384)
    """
    geometry = geometry or ertis_v3d1()
    call = call or Call.default(fs_hz)
    reflectors = list(reflectors)
    c = speed_of_sound(temperature_c)
    delays, amps = [], []
    for r in reflectors:
        if r.range_m <= 0:
            raise InputError(f"reflector range must be positive, got {r.range_m}",
                             "give each PointReflector a range_m in metres above 0, e.g. 2.0")
        p = r.position_m
        path = np.linalg.norm(p - geometry.emitter_m) + np.linalg.norm(geometry.positions_m - p, axis=1)
        delays.append(path / c)
        amps.append(np.full(geometry.n_channels, r.amplitude))
    if delays:
        x = delayed_copies(call.samples, np.array(delays), np.array(amps), fs_hz=fs_hz, n_samples=n_samples)
    else:
        x = np.zeros((geometry.n_channels, n_samples))
    if noise_rms > 0:
        if seed is None:
            raise InputError("noise needs a seed", "pass seed=")
        x = x + np.random.default_rng(seed).normal(0.0, noise_rms, x.shape)
    prov = {"generator": "point_reflectors", "seed": seed, "noise_rms": noise_rms,
            "reflectors": [vars(r) for r in reflectors]}
    return Recording(x.astype(np.float32), fs_hz, geometry, call, temperature_c, prov)
