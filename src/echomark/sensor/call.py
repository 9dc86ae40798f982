"""The emitted call (FM sweeps, or a measured call from a file) and the speed of sound."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..schema import AIR_TEMPERATURE_C, same_rate  # noqa: F401 (AIR_TEMPERATURE_C: importable from here)
#: a call's duration, ms: at least a few periods of its lowest frequency, at most a whole record
CALL_MS_RANGE = (0.05, 20.0)

#: The eRTIS default call: 2.5 ms hyperbolic down-sweep 80 -> 25 kHz, 10 % Hann taper at each end.
DEFAULT_CALL = dict(f_start_hz=80e3, f_end_hz=25e3, duration_s=2.5e-3, shape="hyperbolic", taper_fraction=0.1)


def speed_of_sound(temperature_c: float = 20.0) -> float:
    """Speed of sound in dry air, m/s, from temperature (ideal gas, 331.3 m/s at 0 degC).

    Examples
    --------
    >>> round(speed_of_sound(20.0), 1)
    343.2
    """
    try:
        t = float(temperature_c)
    except (TypeError, ValueError):
        t = float("nan")
    if not np.isfinite(t) or not AIR_TEMPERATURE_C[0] <= t <= AIR_TEMPERATURE_C[1]:
        raise InputError(f"air temperature {temperature_c} degC is outside {AIR_TEMPERATURE_C[0]:g}.."
                         f"{AIR_TEMPERATURE_C[1]:g} degC", "give the air temperature in degC (--temperature-c), e.g. 20")
    return float(331.3 * np.sqrt(1.0 + t / 273.15))


def _edge_taper(n: int, taper_fraction: float) -> np.ndarray:
    """Hann ramps over the first and last ``taper_fraction`` of the samples."""
    w = np.ones(n)
    m = int(round(taper_fraction * n))
    if m > 0:
        ramp = 0.5 - 0.5 * np.cos(np.pi * (np.arange(m) + 0.5) / m)
        w[:m] = ramp
        w[n - m:] = ramp[::-1]
    return w


def fm_sweep(
    *,
    f_start_hz: float,
    f_end_hz: float,
    duration_s: float,
    fs_hz: float,
    shape: str = "hyperbolic",
    taper_fraction: float = 0.1,
) -> np.ndarray:
    """An FM sweep sampled at ``fs_hz``, amplitude 1, tapered at both ends.

    Parameters
    ----------
    f_start_hz, f_end_hz : float
        Instantaneous frequency at the start and end; either direction.
    duration_s : float
        Length of the sweep.
    fs_hz : float
        Sample rate.
    shape : {"hyperbolic", "linear"}
        ``hyperbolic``: the period 1/f is linear in time (the vendor's sweep);
        ``linear``: the frequency is linear in time.
    taper_fraction : float
        Fraction of samples at each end covered by a Hann ramp (0 to 0.5).

    Examples
    --------
    >>> s = fm_sweep(f_start_hz=80e3, f_end_hz=25e3, duration_s=2.5e-3, fs_hz=450e3)
    >>> s.shape
    (1125,)
    """
    for name, v in (("f_start_hz", f_start_hz), ("f_end_hz", f_end_hz), ("duration_s", duration_s), ("fs_hz", fs_hz)):
        if not np.isfinite(v) or v <= 0:
            raise InputError(f"{name} must be positive, got {v}", "e.g. an 80 -> 25 kHz sweep of 2.5 ms at 450 kHz")
    nyq = fs_hz / 2
    if max(f_start_hz, f_end_hz) >= nyq:
        raise InputError(f"sweep reaches {max(f_start_hz, f_end_hz):.0f} Hz, at or above Nyquist ({nyq:.0f} Hz)",
                         "lower the sweep's frequencies (--call-hz) or check the sample rate (--fs-hz)")
    if not 0 <= taper_fraction <= 0.5:
        raise InputError(f"taper_fraction must be within [0, 0.5], got {taper_fraction}", "the eRTIS call uses 0.1")
    n = int(round(duration_s * fs_hz))
    if n < 2:
        raise InputError(f"a {duration_s * 1e3:.3f} ms call at {fs_hz:.0f} Hz has fewer than two samples",
                         "give a longer call (--call-ms 2.5)")
    t = np.arange(n) / fs_hz
    f0, f1, T = float(f_start_hz), float(f_end_hz), float(duration_s)
    if shape == "linear":
        phase = 2 * np.pi * (f0 * t + 0.5 * (f1 - f0) / T * t**2)
    elif shape == "hyperbolic":
        if f0 == f1:
            phase = 2 * np.pi * f0 * t
        else:
            # 1/f(t) = a + b t  =>  phase = 2 pi / b * ln(1 + b t / a)
            a, b = 1.0 / f0, (1.0 / f1 - 1.0 / f0) / T
            phase = 2 * np.pi / b * np.log1p(b * t / a)
    else:
        raise InputError(f"unknown sweep shape {shape!r}", "use 'hyperbolic' or 'linear'")
    return np.sin(phase) * _edge_taper(n, taper_fraction)


@dataclass(frozen=True)
class Call:
    """The emitted call as sampled at the recording rate, with the band it occupies.

    Use :meth:`sweep` for a synthetic FM sweep, :meth:`default` for the eRTIS default and
    :func:`load_call` for a measured call.
    """

    samples: np.ndarray
    fs_hz: float
    f_low_hz: float
    f_high_hz: float
    description: dict

    def __post_init__(self):
        s = np.asarray(self.samples, dtype=np.float64)
        if s.ndim != 1 or s.size < 2 or not np.all(np.isfinite(s)) or not np.any(s):
            raise InputError("a call must be a finite, non-zero 1-D array of at least two samples",
                             "give the emitted call's samples")
        if not 0 < self.f_low_hz < self.f_high_hz <= self.fs_hz / 2:
            raise InputError(
                f"call band {self.f_low_hz:.0f}-{self.f_high_hz:.0f} Hz is not within (0, fs/2 = {self.fs_hz / 2:.0f}]",
                "a sweep needs two different frequencies below the Nyquist frequency (--call-hz 80000:25000)")
        s.setflags(write=False)
        object.__setattr__(self, "samples", s)

    @property
    def duration_s(self) -> float:
        return self.samples.size / self.fs_hz

    @classmethod
    def sweep(cls, *, f_start_hz, f_end_hz, duration_s, fs_hz, shape="hyperbolic", taper_fraction=0.1) -> "Call":
        """A synthetic FM sweep (see :func:`fm_sweep`)."""
        s = fm_sweep(
            f_start_hz=f_start_hz, f_end_hz=f_end_hz, duration_s=duration_s, fs_hz=fs_hz,
            shape=shape, taper_fraction=taper_fraction,
        )
        desc = dict(kind="sweep", f_start_hz=float(f_start_hz), f_end_hz=float(f_end_hz),
                    duration_s=float(duration_s), shape=shape, taper_fraction=float(taper_fraction))
        return cls(s, float(fs_hz), min(f_start_hz, f_end_hz), max(f_start_hz, f_end_hz), desc)

    @classmethod
    def default(cls, fs_hz: float = 450e3) -> "Call":
        """The eRTIS default call (2.5 ms, 80 -> 25 kHz hyperbolic, 10 % Hann taper)."""
        c = _default_call(float(fs_hz))  # every recording without a call of its own asks for it
        return cls(c.samples, c.fs_hz, c.f_low_hz, c.f_high_hz, dict(c.description))

    @classmethod
    def from_description(cls, desc: dict, fs_hz: float, samples=None) -> "Call":
        """Rebuild a call from :attr:`description` (as stored in recordings)."""
        if desc.get("kind") == "sweep":
            return cls.sweep(fs_hz=fs_hz, **{k: desc[k] for k in DEFAULT_CALL})
        if samples is None:
            raise InputError("a measured call needs its samples", "the recording's call/samples are missing: re-save it")
        return cls(np.asarray(samples), fs_hz, float(desc["f_low_hz"]), float(desc["f_high_hz"]), dict(desc))


@lru_cache(maxsize=8)
def _default_call(fs_hz: float) -> Call:
    return Call.sweep(fs_hz=fs_hz, **DEFAULT_CALL)  # samples are read-only: safe to share


def _estimate_band(samples: np.ndarray, fs_hz: float, level_db: float = -20.0) -> tuple[float, float]:
    spec = np.abs(np.fft.rfft(samples, n=max(4096, 2 * samples.size)))
    f = np.fft.rfftfreq(max(4096, 2 * samples.size), 1 / fs_hz)
    above = np.flatnonzero(spec >= spec.max() * 10 ** (level_db / 20))
    return float(max(f[above[0]], f[1])), float(f[above[-1]])


def load_call(path, *, fs_hz: float | None = None, band_hz: tuple[float, float] | None = None) -> Call:
    """Load a measured call.

    ``.npy`` (1-D float array; needs ``fs_hz``), ``.npz`` (arrays ``call`` and ``fs_hz``) or
    ``.wav``. The band defaults to where the spectrum is within 20 dB of its peak.
    """
    path = Path(path)
    ext = path.suffix.lower()
    try:
        if ext == ".npy":
            samples = np.load(path, allow_pickle=False)
        elif ext == ".npz":
            with np.load(path, allow_pickle=False) as z:
                if "call" not in z:
                    raise InputError("NPZ call file needs an array named 'call'", "save it with np.savez(path, call=..., "
                                     "fs_hz=...)", str(path))
                samples = z["call"]
                if "fs_hz" in z:
                    fs_hz = float(z["fs_hz"])
        elif ext == ".wav":
            from scipy.io import wavfile

            fs_file, samples = wavfile.read(path)
            fs_hz = float(fs_file)
            samples = samples.astype(np.float64)
        else:
            raise InputError(f"unknown call file type {ext!r}", "use .npy, .npz or .wav", str(path))
    except (OSError, ValueError, EOFError) as exc:
        if isinstance(exc, InputError):
            raise
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)[:200]
        raise InputError(f"cannot read the call file ({why})",
                         "give a measured call as a 1-D .npy, an .npz with 'call' and 'fs_hz', or a .wav",
                         str(path)) from None
    if fs_hz is None:
        raise InputError("the sample rate of a .npy call is unknown", "pass fs_hz", str(path))
    samples = np.asarray(samples, dtype=np.float64).squeeze()
    if samples.ndim != 1 or samples.size < 2 or not np.all(np.isfinite(samples)) or not samples.any():
        raise InputError("the call must be a finite, non-zero 1-D array",
                         "save the emitted call's samples as one 1-D array", str(path))
    lo, hi = band_hz if band_hz is not None else _estimate_band(samples, fs_hz)
    desc = dict(kind="measured", source=str(path), f_low_hz=float(lo), f_high_hz=float(hi))
    return Call(samples, float(fs_hz), float(lo), float(hi), desc)


def call_from_options(*, fs_hz: float, call_hz: tuple[float, float] | None = None, call_ms: float | None = None,
                      call_shape: str | None = None, call_file=None) -> Call | None:
    """The call a user describes with the command line's options, or None for "the recording's own".

    ``call_file``: a measured call (see :func:`load_call`), at ``fs_hz``. Otherwise a sweep from
    ``call_hz`` = (start, end) Hz over ``call_ms`` ms of ``call_shape``; unset parts take the eRTIS
    default (80 -> 25 kHz, 2.5 ms, hyperbolic).

    >>> call_from_options(fs_hz=450e3) is None
    True
    >>> call_from_options(fs_hz=450e3, call_ms=1.0).samples.size
    450
    """
    if call_file is not None:
        if call_hz is not None or call_ms is not None or call_shape is not None:
            raise InputError("a call file and sweep options were both given", "give --call-file or the --call-* sweep")
        call = load_call(call_file, fs_hz=fs_hz)
        if not same_rate(call.fs_hz, fs_hz):  # a .wav carries its own rate
            raise InputError(f"the call file is sampled at {call.fs_hz:.0f} Hz, the recording at {fs_hz:.0f} Hz",
                             "resample the call to the recording's rate", str(call_file))
        return call
    if call_hz is None and call_ms is None and call_shape is None:
        return None
    if call_ms is not None and not (np.isfinite(call_ms) and CALL_MS_RANGE[0] <= call_ms <= CALL_MS_RANGE[1]):
        raise InputError(f"--call-ms {call_ms}: the call's duration must be {CALL_MS_RANGE[0]:g}..{CALL_MS_RANGE[1]:g} ms",
                         "e.g. --call-ms 2.5 (the eRTIS default)")
    f0, f1 = call_hz if call_hz is not None else (DEFAULT_CALL["f_start_hz"], DEFAULT_CALL["f_end_hz"])
    if not (np.isfinite(f0) and np.isfinite(f1) and 0 < f0 < fs_hz / 2 and 0 < f1 < fs_hz / 2) or f0 == f1:
        raise InputError(f"--call-hz {f0:g}:{f1:g}: a sweep needs two different frequencies between 0 and the "
                         f"Nyquist frequency ({fs_hz / 2:.0f} Hz)", "e.g. --call-hz 80000:25000 (the eRTIS call)")
    duration_s = DEFAULT_CALL["duration_s"] if call_ms is None else call_ms * 1e-3
    return Call.sweep(f_start_hz=f0, f_end_hz=f1, duration_s=duration_s, fs_hz=fs_hz,
                      shape=call_shape or DEFAULT_CALL["shape"], taper_fraction=DEFAULT_CALL["taper_fraction"])
