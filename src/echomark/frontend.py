"""The front end: recording -> matched filter -> delay-and-sum -> energyscape -> echo candidates,
and, for any echo, the steered signal and its cochleogram.

>>> from echomark.frontend import FrontEnd
>>> from echomark.sensor import Recording
>>> import numpy as np
>>> fe = FrontEnd(grid="2d:181")
>>> rec = Recording(np.random.default_rng(0).standard_normal((32, 16384)) * 1e-3, 450e3)
>>> res = fe.process(rec)
>>> res.energyscape.shape
(181, 1180)
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from functools import cached_property

import numpy as np
from scipy import fft as sfft

from ._timing import stage_timer
from .dsp.beamform import DelayAndSum
from .dsp.clean import CleanConfig, hidden_candidates, subtract_point_spreads
from .dsp.envelope import EnvelopeConfig, envelope_at
from .dsp.grids import Directions, parse_grid, same_place
from .dsp.matched_filter import call_spectrum
from .dsp.peaks import (Echo, PeakConfig, SmoothingConfig, centroid_echoes, noise_floor_of, padded_neighbours,
                        peak_candidates, smooth_energyscape)
from .dsp.refine import RefineConfig, joint_directions, refine_directions
from .dsp.separate import SeparateConfig, subtract_echoes
from .dsp.sidelobes import PointSpread, SidelobeConfig, reject_sidelobes
from .errors import InputError
from .schema import FS_RANGE_HZ, same_rate
from .features.cochleogram import CochleogramConfig, cochleograms
from .features.gammatone import GammatoneBank
from .sensor.call import Call, speed_of_sound
from .sensor.directivity import Directivity
from .sensor.geometry import ArrayGeometry, ertis_v3d1
from .sensor.recording import ChannelHealth, Recording, check_channels

#: the energyscape rate is fs / 10 (45 kHz); the analytic envelope is formed at fs / q for the
#: largest q here whose rate holds the processed band (q = 6, 75 kHz, for the default 20-85 kHz)
ENERGYSCAPE_DECIMATION = 10
ENVELOPE_Q_CHOICES = (6, 5, 4, 3, 2)


@dataclass
class _Plan:
    """Everything that depends only on the recording length and the speed of sound: FFT size,
    beamformer, range axis."""

    n_samples: int
    speed_of_sound_m_s: float
    n_used: int
    n_fft: int
    das: DelayAndSum
    mf: np.ndarray  # matched-filter transfer function over the band bins
    range_m: np.ndarray
    range_index: np.ndarray  # indices into the decimated envelope


@dataclass
class FrontEndResult:
    """What the front end found in one recording.

    Attributes
    ----------
    energyscape : float32 (D, R)
        Envelope after the 1 kHz low-pass, at 45 kHz, before smoothing.
    smoothed : float32 (D, R)
        After median + Gaussian smoothing: what peaks are picked from.
    range_m : (R,)
        True range of each column (time of flight * c / 2).
    directions : Directions
    echoes : list of Echo, strongest first.
    noise_floor : float
        Median of ``smoothed``; the reference of ``snr_db``.
    health : ChannelHealth
    excluded_channels : channels left out of beamforming.
    """

    energyscape: np.ndarray
    smoothed: np.ndarray
    range_m: np.ndarray
    directions: Directions
    echoes: list[Echo]
    noise_floor: float
    health: ChannelHealth
    excluded_channels: tuple[int, ...]
    frontend: "FrontEnd" = field(repr=False)
    _band: tuple = field(repr=False)  # DelayAndSum.prepare() output
    _plan: _Plan = field(repr=False)
    _weights: np.ndarray | None = field(repr=False)
    #: why the recording gave no echoes without being looked at (e.g. every channel dead), else None
    no_echoes_because: str | None = None
    #: the band after the strongest echoes were subtracted (FrontEnd ``separate``), else None
    _residual_band: tuple | None = field(default=None, repr=False)

    def steer(self, azimuth_deg, elevation_deg=0.0, *, residual: bool = False) -> np.ndarray:
        """The matched-filtered, band-limited, beamformed signal toward one or more directions.

        Returns float32 (n_used,) for one direction, (n_directions, n_used) for arrays, at the
        recording's rate; sample n is time n / fs (range ``n c / (2 fs)``). Valid up to the range
        axis' end plus a cochleogram window. ``residual``: from the channels after the strongest
        echoes were subtracted (FrontEnd ``separate``; the echoes found there are steered so).
        """
        plan = self._plan
        if residual and self._residual_band is None:
            raise InputError("this result has no residual: its front end did not separate echoes",
                             "build the FrontEnd with separate=SeparateConfig()")
        b = plan.das.steer(self._residual_band if residual else self._band, azimuth_deg, elevation_deg)
        eq = self.frontend.equaliser
        if eq is not None:  # the sensor's colouring of echoes from these directions divided out
            from .dsp.grids import unit_vectors

            u = unit_vectors(*np.broadcast_arrays(np.atleast_1d(azimuth_deg), np.atleast_1d(elevation_deg)))
            g = eq.equaliser(plan.das.freqs_hz, u, speed_of_sound_m_s=plan.speed_of_sound_m_s)
            b = b * (g[0] if b.ndim == 1 else g)
        full = np.zeros(b.shape[:-1] + (plan.n_fft // 2 + 1,), np.complex64)
        full[..., plan.das.bins] = b
        # irfft of complex64 is float32 already: a view, no copy of the whole record
        return np.asarray(sfft.irfft(full, plan.n_fft, axis=-1, workers=-1)[..., : plan.n_used], dtype=np.float32)

    @property
    def speed_of_sound_m_s(self) -> float:
        """The speed of sound this recording was processed with (ranges and windows depend on it)."""
        return self._plan.speed_of_sound_m_s

    def _window_starts(self, ranges_m, *, check: bool = True):
        fe = self.frontend
        cfg = fe.cochleogram_config
        starts = cfg.window_start(2 * np.atleast_1d(np.asarray(ranges_m, np.float64)) / self.speed_of_sound_m_s,
                                  fe.fs_hz)
        n_valid = self._plan.n_used - fe.call.samples.size + 1  # lags with a whole call of signal after them
        bad = (starts < 0) | (starts + cfg.window_samples > n_valid)
        if not check:
            return starts, ~bad
        if bad.any():
            to_m = self.speed_of_sound_m_s / (2 * fe.fs_hz)
            lo = cfg.pre_s * fe.fs_hz * to_m
            hi = (n_valid - cfg.window_samples + cfg.pre_s * fe.fs_hz) * to_m
            raise InputError(f"range {np.asarray(ranges_m)[bad][0]:.3f} m is outside what this recording can "
                             f"window ({lo:.3f}-{hi:.3f} m)", f"give a range (--range-m) within {lo:.2f}-{hi:.2f} m")
        return starts

    def can_window(self, range_m):
        """Whether echoes at ``range_m`` (a number or an array) lie far enough inside the recording
        for a cochleogram window: a bool, or a bool array."""
        ok = self._window_starts(np.atleast_1d(range_m), check=False)[1]
        return bool(ok[0]) if np.ndim(range_m) == 0 else ok

    def echo_windows(self, echoes=None, *, range_m=None, azimuth_deg=None, elevation_deg=0.0) -> np.ndarray:
        """Steered signals windowed around echoes (see :class:`CochleogramConfig`): (n, window_samples).

        Give a list of :class:`Echo`, or arrays ``range_m``, ``azimuth_deg`` (and ``elevation_deg``).
        """
        if echoes is not None:
            range_m = [e.range_m for e in echoes]
            azimuth_deg = [e.azimuth_deg for e in echoes]
            elevation_deg = [e.elevation_deg for e in echoes]
        if range_m is None or azimuth_deg is None:
            raise InputError("give echoes, or range_m and azimuth_deg", "e.g. cochleograms(range_m=[2.0], azimuth_deg=[10.0])")
        range_m, azimuth_deg, elevation_deg = np.broadcast_arrays(np.atleast_1d(range_m), np.atleast_1d(azimuth_deg),
                                                                  np.atleast_1d(elevation_deg))
        n_win = self.frontend.cochleogram_config.window_samples
        if range_m.size == 0:
            return np.zeros((0, n_win), np.float32)
        starts = self._window_starts(range_m)
        take = starts[:, None] + np.arange(n_win)[None, :]
        hidden = np.array([bool(getattr(e, "separated", False)) for e in echoes] if echoes is not None else
                          np.zeros(range_m.size, bool))
        if not hidden.any():  # the usual case: every window from the recording's own band
            return self.steer(azimuth_deg, elevation_deg)[np.arange(range_m.size)[:, None], take]
        out = np.empty((range_m.size, n_win), np.float32)
        for flag in (False, True):  # echoes found in the residual are heard in it (FrontEnd separate)
            rows = np.flatnonzero(hidden == flag)
            if rows.size:
                sig = np.atleast_2d(self.steer(azimuth_deg[rows], elevation_deg[rows], residual=flag))
                out[rows] = sig[np.arange(rows.size)[:, None], take[rows]]
        return out

    def echo_window(self, echo: Echo | None = None, *, range_m: float | None = None,
                    azimuth_deg: float | None = None, elevation_deg: float = 0.0) -> np.ndarray:
        """The steered signal windowed around one echo: (window_samples,)."""
        if echo is not None:
            return self.echo_windows([echo])[0]
        return self.echo_windows(range_m=range_m, azimuth_deg=azimuth_deg, elevation_deg=elevation_deg)[0]

    def cochleograms(self, echoes=None, **where) -> np.ndarray:
        """Cochleograms (n, 40, 106) of several echoes, steered in one batch."""
        fe = self.frontend
        return cochleograms(self.echo_windows(echoes, **where), fs_hz=fe.fs_hz, config=fe.cochleogram_config,
                            bank=fe.gammatone_bank)

    def cochleogram(self, echo: Echo | None = None, **where) -> np.ndarray:
        """The 40 x 106 cochleogram of an echo (or of ``range_m=, azimuth_deg=, elevation_deg=``)."""
        if echo is not None:
            return self.cochleograms([echo])[0]
        return self.cochleograms(**where)[0]

    def to_dict(self) -> dict:
        """JSON-ready summary: echoes, noise floor, channel health."""
        return {
            "echoes": [e.to_dict() for e in self.echoes],
            "noise_floor": float(self.noise_floor),
            "grid": {"kind": self.directions.kind, "n_directions": len(self.directions)},
            "range_m": [float(self.range_m[0]), float(self.range_m[-1])],
            "dead_channels": list(self.health.dead),
            "clipped_channels": list(self.health.clipped),
            "excluded_channels": list(self.excluded_channels),
            **({"no_echoes_because": self.no_echoes_because} if self.no_echoes_because else {}),
        }


#: the flat keywords FrontEnd also takes, and the config field each one sets
FLAT_OPTIONS = {
    "band_margin_hz": ("envelope", "band_margin_hz"), "envelope_cutoff_hz": ("envelope", "cutoff_hz"),
    "median_bins": ("smoothing", "median_bins"), "smooth_sigma_bins": ("smoothing", "sigma_bins"),
    "smooth_sigma_deg": ("smoothing", "sigma_deg"),
    "threshold_db": ("peaks", "threshold_db"), "dynamic_range_db": ("peaks", "dynamic_range_db"),
    "peak_radius_deg": ("peaks", "peak_radius_deg"), "peak_range_m": ("peaks", "peak_range_m"),
    "max_echoes": ("peaks", "max_echoes"),
    "sidelobe_rule": ("sidelobes", "rule"), "sidelobe_margin_db": ("sidelobes", "margin_db"),
    "sidelobe_db": ("sidelobes", "level_db"), "psf_table": ("sidelobes", "table"),
}


class FrontEnd:
    """The paper's pre-processing, configured once and applied to many recordings.

    Parameters
    ----------
    geometry : ArrayGeometry, default eRTIS v3D1
    call : Call, default the eRTIS call (2.5 ms, 80 -> 25 kHz hyperbolic)
    fs_hz : float, default 450 kHz
    temperature_c : float, optional
        Air temperature for the speed of sound. Default: each recording's own
        (``Recording.temperature_c``; 20 degC for a bare array). A new temperature costs a new
        beamformer plan (about a millisecond), not a new front end.
    speed_of_sound_m_s : float, optional
        Overrides ``temperature_c``.
    grid : str or Directions, default ``"2d:181"`` (azimuth -90..90 deg); ``"3d:N"`` for the hemisphere
    range_min_m, range_max_m : float, default 0.5 and 5.0
    envelope : EnvelopeConfig
        The processed band's margin beyond the call's, and the envelope's low-pass.
    smoothing : SmoothingConfig
        Median + Gaussian smoothing (see :func:`echomark.dsp.peaks.smooth_energyscape`).
    peaks : PeakConfig
        Which peaks become candidates (see :func:`echomark.dsp.peaks.find_echoes`).
    sidelobes : SidelobeConfig
        The side-lobe test (see :mod:`echomark.dsp.sidelobes`).
    exclude_bad_channels : bool, default False
        Leave dead and clipped channels out of beamforming (they are always reported).
    cochleogram_config : CochleogramConfig
    refine : RefineConfig or None, default None
        Re-estimate each echo's direction from the steered power in a short window around it on a
        fine local grid (:mod:`echomark.dsp.refine`): what lets a coarse 3D grid keep sub-degree
        bearings, and keeps two echoes at one range from pulling each other's centroid.
    equaliser : Directivity or None, default None
        Divide the sensor's directivity (the emitter's beam, the microphones' ports) out of every
        steered echo before its cochleogram, so that an echo off the axis is classified by the
        spectrum it would have on the axis (:mod:`echomark.sensor.directivity`). The energyscape
        and the echo candidates are not changed. ``None`` leaves the echoes as they are heard.
    clean : CleanConfig or None, default None
        Also look for echoes hidden by stronger ones at their range: subtract the strongest
        candidates' point spreads from the energyscape and add the residual's clear peaks
        (:mod:`echomark.dsp.clean`). ``None``: only the energyscape's own peaks.
    separate : SeparateConfig or None, default None
        Also look for echoes hidden by stronger ones after subtracting the strongest candidates
        from the microphones' signals (:mod:`echomark.dsp.separate`): the residual is beamformed
        again; its echoes carry ``separated=True`` and are steered, refined and windowed from the
        residual. ``None``: not done.
    **options
        Any field of the configs by its flat name (:data:`FLAT_OPTIONS`, e.g. ``threshold_db=15``
        or ``sidelobe_rule="level"``), which overrides the config object's value.
    """

    def __init__(self, *, geometry: ArrayGeometry | None = None, call: Call | None = None, fs_hz: float = 450e3,
                 temperature_c: float | None = None, speed_of_sound_m_s: float | None = None,
                 grid: str | Directions = "2d:181", range_min_m: float = 0.5, range_max_m: float = 5.0,
                 envelope: EnvelopeConfig = EnvelopeConfig(), smoothing: SmoothingConfig = SmoothingConfig(),
                 peaks: PeakConfig = PeakConfig(), sidelobes: SidelobeConfig = SidelobeConfig(),
                 exclude_bad_channels: bool = False, cochleogram_config: CochleogramConfig = CochleogramConfig(),
                 refine: RefineConfig | None = None, equaliser: Directivity | None = None,
                 clean: CleanConfig | None = None, separate: SeparateConfig | None = None, **options):
        unknown = sorted(set(options) - set(FLAT_OPTIONS))
        if unknown:
            raise InputError(f"unknown front-end option(s) {unknown}",
                             f"use geometry, call, fs_hz, temperature_c, speed_of_sound_m_s, grid, range_min_m, "
                             f"range_max_m, exclude_bad_channels, the config objects, or {', '.join(FLAT_OPTIONS)}")
        configs = dict(envelope=envelope, smoothing=smoothing, peaks=peaks, sidelobes=sidelobes)
        for key, value in options.items():
            group, field_name = FLAT_OPTIONS[key]
            configs[group] = replace(configs[group], **{field_name: value})
        self.envelope, self.smoothing = configs["envelope"], configs["smoothing"]
        self.peaks, self.sidelobes = configs["peaks"], configs["sidelobes"]
        if not isinstance(fs_hz, (int, float)) or isinstance(fs_hz, bool) or not FS_RANGE_HZ[0] <= fs_hz <= FS_RANGE_HZ[1]:
            raise InputError(f"fs_hz {fs_hz!r} is not a sample rate in Hz", "e.g. fs_hz=450e3")
        self.geometry = geometry or ertis_v3d1()
        self.fs_hz = float(fs_hz)
        self.call = call or Call.default(self.fs_hz)
        if not same_rate(self.call.fs_hz, self.fs_hz):
            raise InputError(f"call sampled at {self.call.fs_hz} Hz but the front end runs at {self.fs_hz} Hz",
                             "give the call at the front end's rate (FrontEnd.for_recording does)")
        if speed_of_sound_m_s is not None:
            if not 200.0 <= float(speed_of_sound_m_s) <= 500.0:
                raise InputError(f"speed of sound {speed_of_sound_m_s} m/s is not that of air",
                                 "give 300-400 m/s, or temperature_c instead")
            self.speed_of_sound_m_s: float | None = float(speed_of_sound_m_s)
        elif temperature_c is not None:
            self.speed_of_sound_m_s = speed_of_sound(temperature_c)
        else:
            self.speed_of_sound_m_s = None  # each recording's own
        self.directions = parse_grid(grid) if isinstance(grid, str) else grid
        finite = all(isinstance(v, (int, float)) and np.isfinite(v) for v in (range_min_m, range_max_m))
        if not finite or not 0 <= range_min_m < range_max_m <= 50:
            raise InputError(f"need 0 <= range_min_m < range_max_m <= 50 m, got {range_min_m}, {range_max_m}",
                             "e.g. --range-window-m 0.5:5 (the default)")
        self.range_min_m, self.range_max_m = float(range_min_m), float(range_max_m)
        margin = self.envelope.band_margin_hz
        self.band_hz = (max(self.call.f_low_hz - margin, 0.0), min(self.call.f_high_hz + margin, self.fs_hz / 2))
        width = self.band_hz[1] - self.band_hz[0]
        fitting = [q for q in ENVELOPE_Q_CHOICES if width < 0.9 * self.fs_hz / q]
        if not fitting:
            raise InputError(f"band {self.band_hz} Hz is too wide for this front end (at most {0.45 * self.fs_hz:.0f} Hz)",
                             "use a narrower call (--call-hz) or a higher sample rate")
        self.envelope_q = fitting[0]
        self.envelope_fs_hz = self.fs_hz / ENERGYSCAPE_DECIMATION
        self.exclude_bad_channels = bool(exclude_bad_channels)
        self.cochleogram_config = cochleogram_config
        if equaliser is not None and not isinstance(equaliser, Directivity):
            raise InputError(f"equaliser must be a Directivity or None, got {type(equaliser).__name__}",
                             "e.g. equaliser=Directivity() (the eRTIS-like sensor) or SensorModel().directivity()")
        self.equaliser = equaliser
        if refine is not None and not isinstance(refine, RefineConfig):
            raise InputError(f"refine must be a RefineConfig or None, got {type(refine).__name__}",
                             "e.g. refine=RefineConfig() (1 deg steps within 3 deg)")
        self.refine = refine
        if clean is not None and not isinstance(clean, CleanConfig):
            raise InputError(f"clean must be a CleanConfig or None, got {type(clean).__name__}",
                             "e.g. clean=CleanConfig() (echoes hidden by stronger ones, echomark.dsp.clean)")
        self.clean = clean
        if separate is not None and not isinstance(separate, SeparateConfig):
            raise InputError(f"separate must be a SeparateConfig or None, got {type(separate).__name__}",
                             "e.g. separate=SeparateConfig() (strong echoes subtracted from the channels, "
                             "echomark.dsp.separate)")
        if separate is not None and refine is not None and refine.joint is not None:
            raise InputError("refine.joint and separate cannot be combined yet (the joint fit takes one band)",
                             "use RefineConfig(joint=None) with separate=SeparateConfig()")
        self.separate = separate
        self._plans: dict[tuple[int, float], _Plan] = {}

    @classmethod
    def for_recording(cls, rec: Recording, **kwargs) -> "FrontEnd":
        """A front end matching a recording's geometry, call and rate (and, unless ``temperature_c``
        or ``speed_of_sound_m_s`` is given, following each recording's temperature)."""
        return cls(geometry=rec.geometry, call=rec.call, fs_hz=rec.fs_hz, **kwargs)

    @property
    def envelope_cutoff_hz(self) -> float:
        return self.envelope.cutoff_hz

    def _speed(self, speed_of_sound_m_s: float | None = None) -> float:
        """The speed given, else the front end's own, else that of 20 degC air."""
        return float(speed_of_sound_m_s or self.speed_of_sound_m_s or speed_of_sound(20.0))

    def speed_of_sound_for(self, rec: Recording) -> float:
        """The speed of sound used for ``rec``: the front end's own, else the recording's air."""
        if self.speed_of_sound_m_s is not None:
            return self.speed_of_sound_m_s
        return speed_of_sound(rec.temperature_c)

    @cached_property
    def gammatone_bank(self) -> GammatoneBank:
        c = self.cochleogram_config
        return GammatoneBank(self.fs_hz, c.f_low_hz, c.f_high_hz, c.n_filters)

    @cached_property
    def _smoothing_kernel(self):
        return self.directions.gaussian_kernel(self.smoothing.sigma_deg)

    @cached_property
    def _neighbours(self):
        return padded_neighbours(self.directions.neighbours(self.peaks.peak_radius_deg))

    def plan(self, n_samples: int, speed_of_sound_m_s: float | None = None) -> _Plan:
        """The FFT size, beamformer and range axis for recordings of ``n_samples`` in air of
        ``speed_of_sound_m_s`` (default the front end's own, or 20 degC air). Plans are cached
        for the last few speeds (to 0.01 m/s, 0.15 mm of range at 5 m)."""
        c = round(self._speed(speed_of_sound_m_s), 2)
        key = (int(n_samples), c)
        if key in self._plans:
            return self._plans[key]
        fs = self.fs_hz
        n_call = self.call.samples.size
        post_s = (self.cochleogram_config.window_samples / fs - self.cochleogram_config.pre_s)
        guard_s = max(post_s, 0.6e-3) + 0.1e-3  # the cochleogram window and the low-pass past range_max
        n_used = min(n_samples, int(np.ceil((2 * self.range_max_m / c + guard_s) * fs)) + n_call)
        step = self.envelope_q
        # n_used already holds a call's length past the last lag needed: the circular correlation
        # is exact up to there for any n_fft >= n_used.
        n_fft = step * sfft.next_fast_len(-(-n_used // step), real=True)
        das = DelayAndSum(self.geometry, self.directions, fs_hz=fs, n_fft=n_fft, band_hz=self.band_hz,
                          speed_of_sound_m_s=c)
        mf = (call_spectrum(self.call, n_fft)[das.bins]).astype(np.complex64)
        fe = self.envelope_fs_hz
        first = int(np.ceil(2 * self.range_min_m / c * fe - 1e-9))
        last_time = (n_used - n_call) / fs
        last = int(np.floor(min(2 * self.range_max_m / c, last_time) * fe + 1e-9))
        if last <= first:
            raise InputError(f"a recording of {n_samples} samples ({n_samples / fs * 1e3:.1f} ms) does not reach "
                             f"range_min_m = {self.range_min_m} m with a {n_call / fs * 1e3:.2g} ms call",
                             "record longer, or lower the range window (--range-window-m / range_min_m)")
        idx = np.arange(first, last + 1)
        plan = _Plan(n_samples, c, n_used, n_fft, das, mf, idx * c / (2 * fe), idx)
        if len(self._plans) >= 16:  # a live thermometer: keep the latest few speeds, not all
            self._plans.pop(next(iter(self._plans)))
        self._plans[key] = plan
        return plan

    def matched_band(self, signals: np.ndarray, plan: _Plan, weights=None) -> tuple:
        """Matched-filtered channel spectra over the band bins, split for the beamformer
        (``DelayAndSum.prepare`` layout): the front end's first stage."""
        spec = sfft.rfft(np.asarray(signals[:, : plan.n_used], dtype=np.float32), plan.n_fft, axis=1, workers=-1)
        return plan.das.prepare_filtered(spec, plan.mf, weights)

    def band_spectra(self, signals: np.ndarray, plan: _Plan) -> np.ndarray:
        """Matched-filtered spectra of every channel (enabled or not) over the band bins: (n_bins, channels)."""
        spec = sfft.rfft(np.asarray(signals[:, : plan.n_used], dtype=np.float32), plan.n_fft, axis=1, workers=-1)
        return np.ascontiguousarray((spec[:, plan.das.bins] * plan.mf).T)

    def process(self, recording: Recording | np.ndarray, *, timings: dict | None = None) -> FrontEndResult:
        """Run the front end on one recording (a :class:`Recording` or an array (C, N) at ``fs_hz``).

        ``timings``, if given, receives the seconds spent in each stage (for ``benchmarks/``).
        """
        rec = recording if isinstance(recording, Recording) else Recording(recording, self.fs_hz, self.geometry,
                                                                          self.call)
        try:
            return self._process(rec, timings)
        except InputError as exc:
            if exc.source is None and rec.source is not None:  # say which recording it was
                raise InputError(exc.problem, exc.fix, rec.source) from None
            raise

    def _process(self, rec: Recording, timings: dict | None) -> FrontEndResult:
        lap = stage_timer(timings)
        if rec.n_channels != self.geometry.n_channels:
            raise InputError(f"recording has {rec.n_channels} channels, the front end's layout "
                             f"{self.geometry.n_channels}", "use the layout the recording was made with (--layout)",
                             rec.source)
        if not same_rate(rec.fs_hz, self.fs_hz):
            raise InputError(f"recording at {rec.fs_hz} Hz, front end at {self.fs_hz} Hz",
                             "build the front end for the recording (FrontEnd.for_recording)", rec.source)
        health = check_channels(rec.signals)
        enabled = set(np.flatnonzero(self.geometry.enabled).tolist())
        # a recording whose every channel is dead (silent, constant or DC) has no echoes: whatever
        # peaks it shows are the filters' transients. Clipped channels still time real echoes (a
        # saturated echo keeps its arrival) and are only reported.
        dead_all = enabled <= set(health.dead)
        weights, excluded = None, ()
        if self.exclude_bad_channels and health.bad:
            excluded = tuple(k for k in health.bad if self.geometry.enabled[k])
            weights = np.ones(rec.n_channels, np.float32)
            weights[list(excluded)] = 0.0
        plan = self.plan(rec.n_samples, self.speed_of_sound_for(rec))
        lap("validate")
        band = self.matched_band(rec.signals, plan, weights)
        lap("matched_filter")
        image, smoothed, noise, cand, echoes = self._image_echoes(band, plan, weights, lap=lap)
        if self.clean is not None and echoes:
            echoes = self._with_hidden(echoes, smoothed, plan, cand, noise)
        residual = None
        if self.separate is not None and echoes:
            echoes, residual = self._separated(echoes, band, plan, weights, noise)
        if self.refine is not None and echoes:
            echoes = self._refined(echoes, band, plan, residual)
        lap("peaks")
        because = None
        if dead_all:
            echoes, because = [], f"every channel is dead ({health.describe()}): no signal to find echoes in"
        return FrontEndResult(image, smoothed, plan.range_m, self.directions, echoes, noise, health, excluded,
                              self, band, plan, weights, because, residual)

    def _image_echoes(self, band: tuple, plan: _Plan, weights, *, noise: float | None = None, lap=None):
        """Beamform -> envelope -> smoothing -> peaks of one band: ``(image, smoothed, noise, candidates,
        echoes)``; ``noise`` given: that floor (the residual of :meth:`_separated` is measured
        against the recording's own)."""
        lap = lap or (lambda stage: None)
        folded = plan.das.beamform(band, fold=plan.n_fft // self.envelope_q)
        lap("beamform")
        image = envelope_at(folded, self.envelope_q, fs_hz=self.fs_hz, out_fs_hz=self.envelope_fs_hz,
                            cutoff_hz=self.envelope_cutoff_hz, first=int(plan.range_index[0]),
                            count=plan.range_index.size)
        lap("envelope")
        smoothed = smooth_energyscape(image, self.directions, kernel=self._smoothing_kernel, **asdict(self.smoothing))
        lap("smooth")
        if noise is None:
            noise = noise_floor_of(smoothed)
        peaks, psf_rule = self.peaks, self.sidelobes.rule == "psf"
        cand = peak_candidates(smoothed, plan.range_m, self.directions, neighbours=self._neighbours, noise_floor=noise,
                               threshold_db=peaks.threshold_db, dynamic_range_db=peaks.dynamic_range_db,
                               peak_radius_deg=peaks.peak_radius_deg, peak_range_m=peaks.peak_range_m,
                               sidelobe_db=None if psf_rule else self.sidelobes.level_db,
                               max_echoes=4 * peaks.max_echoes if psf_rule else peaks.max_echoes)
        if psf_rule:
            keep = reject_sidelobes(plan.range_m[cand[1]], cand[2], self.directions.unit[cand[0]], self.point_spread_model,
                                    speed_of_sound_m_s=plan.speed_of_sound_m_s, peak_range_m=peaks.peak_range_m,
                                    margin_db=self.sidelobes.margin_db, weights=weights, use_table=self.sidelobes.table)
            cand = tuple(a[keep][: peaks.max_echoes] for a in cand)
        echoes = centroid_echoes(smoothed, plan.range_m, self.directions, *cand, neighbours=self._neighbours,
                                 peak_range_m=peaks.peak_range_m, noise_floor=noise)
        return image, smoothed, noise, cand, echoes

    def _separated(self, echoes: list, band: tuple, plan: _Plan, weights, noise: float) -> tuple[list, tuple]:
        """``echoes`` and those found once the strongest of them are subtracted from the channels
        (:mod:`echomark.dsp.separate`), strongest first, at most ``max_echoes``; and the residual's band."""
        from dataclasses import replace as with_

        from .dsp.grids import unit_vectors

        cfg, peaks, c = self.separate, self.peaks, plan.speed_of_sound_m_s
        strong = sorted(echoes, key=lambda e: -e.strength)[: cfg.n_echoes]
        scale = band[2]
        # the whole periodic record (not cut to n_used): band spectra -> signals -> band spectra is exact
        signals = self.channel_signals(band, plan, whole=True)
        live = None if weights is None else np.asarray(weights)[plan.das.channels] > 0  # excluded channels stay silent
        where = dict(positions_m=self.geometry.positions_m[plan.das.channels], fs_hz=self.fs_hz, speed_of_sound_m_s=c,
                     band_hz=self.band_hz, config=cfg, live=live)

        def remove(x, group, calibration=None):
            u = unit_vectors([e.azimuth_deg for e in group], [e.elevation_deg for e in group])
            return subtract_echoes(x, ranges_m=[e.range_m for e in group], units=u, calibration=calibration, **where)

        def to_band(x):
            spec = sfft.rfft(x, plan.n_fft, axis=-1, workers=-1)[:, plan.das.bins]
            return np.ascontiguousarray(spec.real.T, np.float32), np.ascontiguousarray(spec.imag.T, np.float32), scale

        reach_m = cfg.reach_s * c / 2 + peaks.peak_range_m
        levels = [(e.range_m, 20 * np.log10(max(e.strength, 1e-300))) for e in strong]

        def hidden_in(rband):
            found = self._image_echoes(rband, plan, weights, noise=noise)[4]
            keep = []
            for e in found:
                over = [lv for r, lv in levels if abs(e.range_m - r) <= reach_m]  # elsewhere the residual is the record
                if over and 20 * np.log10(max(e.strength, 1e-300)) >= max(over) - cfg.depth_db and not any(
                        same_place(e, b, range_m=peaks.peak_range_m, angle_deg=cfg.min_separation_deg) for b in echoes):
                    keep.append(e)
            return keep

        residual, _, calibration = remove(signals, strong)
        rband = to_band(residual)
        new = hidden_in(rband)
        for _ in range(cfg.passes - 1):
            if not new:
                break
            # the hidden ones out first, the strong ones fitted again without them, the hidden ones back
            hidden_part = residual - remove(residual, new, calibration)[0]
            residual = remove(signals - hidden_part, strong, calibration)[0] + hidden_part
            rband = to_band(residual)
            new = hidden_in(rband)
        new = [with_(e, separated=True) for e in new]
        return sorted(echoes + new, key=lambda e: -e.strength)[: peaks.max_echoes], rband

    def channel_signals(self, band: tuple, plan: _Plan, *, whole: bool = False) -> np.ndarray:
        """The used microphones' matched-filtered, band-limited signals (M, n_used), from the
        beamformer's input (``matched_band``). ``whole``: all n_fft samples in float64, the
        periodic record whose rFFT gives the band back exactly (for :mod:`echomark.dsp.separate`)."""
        xr, xi, _ = band
        full = np.zeros((xr.shape[1], plan.n_fft // 2 + 1), np.complex128 if whole else np.complex64)
        full[:, plan.das.bins] = (xr + 1j * xi).T
        signals = sfft.irfft(full, plan.n_fft, axis=-1, workers=-1)
        return signals if whole else signals[:, : plan.n_used]

    def _with_hidden(self, echoes: list, smoothed: np.ndarray, plan: _Plan, cand: tuple, noise: float) -> list:
        """``echoes`` and those the strongest of them hid (:mod:`echomark.dsp.clean`), strongest
        first, at most ``max_echoes``."""
        from .dsp.peaks import _range_halfwidth

        peaks, units, psf = self.peaks, self.directions.unit, self.point_spread_model

        def spread_of(ds: np.ndarray) -> np.ndarray:  # (K,) direction indices -> (K, D) point spreads
            return psf.spreads(units[ds], units, speed_of_sound_m_s=plan.speed_of_sound_m_s)

        residual, parts = subtract_point_spreads(smoothed, plan.range_m, cand[0], cand[1], spread_of, config=self.clean)
        found = peak_candidates(residual, plan.range_m, self.directions, neighbours=self._neighbours, noise_floor=noise,
                                threshold_db=peaks.threshold_db + self.clean.extra_threshold_db,
                                dynamic_range_db=peaks.dynamic_range_db, peak_radius_deg=peaks.peak_radius_deg,
                                peak_range_m=peaks.peak_range_m, sidelobe_db=None, max_echoes=peaks.max_echoes)
        hd, hr, hv = hidden_candidates(residual, parts, cand[0], cand[1], found, unit=units,
                                       range_halfwidth=_range_halfwidth(plan.range_m, peaks.peak_range_m),
                                       peak_radius_deg=peaks.peak_radius_deg, config=self.clean)
        hidden = centroid_echoes(residual, plan.range_m, self.directions, hd, hr, hv, neighbours=self._neighbours,
                                 peak_range_m=peaks.peak_range_m, noise_floor=noise)
        return sorted(echoes + hidden, key=lambda e: -e.strength)[: peaks.max_echoes]

    def _refined(self, echoes: list, band: tuple, plan: _Plan, residual: tuple | None = None) -> list:
        from dataclasses import replace as with_

        from .dsp.grids import angles_of, unit_vectors

        c = plan.speed_of_sound_m_s
        units = unit_vectors([e.azimuth_deg for e in echoes], [e.elevation_deg for e in echoes])
        positions = self.geometry.positions_m[plan.das.channels]
        times = np.array([2 * e.range_m / c for e in echoes])
        hidden = np.array([e.separated for e in echoes]) if residual is not None else np.zeros(len(echoes), bool)
        new, fraction = np.empty_like(units), np.empty(len(echoes))
        signals = self.channel_signals(band, plan)
        for flag in (False, True):  # echoes found in the residual are refined in it
            rows = np.flatnonzero(hidden == flag)
            if rows.size:
                new[rows], fraction[rows] = refine_directions(
                    self.channel_signals(residual, plan) if flag else signals, positions, fs_hz=self.fs_hz,
                    speed_of_sound_m_s=c, times_s=times[rows], units=units[rows], band_hz=self.band_hz,
                    config=self.refine, elevation=self.directions.kind == "3d")
        if self.refine.joint is not None:  # echoes sharing a window fitted together, merged lobes dropped
            new, phantom = joint_directions(signals, positions, fs_hz=self.fs_hz, speed_of_sound_m_s=c, times_s=times,
                                            units=new, band_hz=self.band_hz, config=self.refine, joint=self.refine.joint,
                                            elevation=self.directions.kind == "3d")
            echoes = [e for e, p in zip(echoes, phantom) if not p]
            new, fraction = new[~phantom], fraction[~phantom]
        az, el = angles_of(new)
        if self.directions.kind != "3d":
            el = np.array([e.elevation_deg for e in echoes])
        u = unit_vectors(az, el)
        ranges = np.array([e.range_m for e in echoes])
        close = (np.abs(ranges[:, None] - ranges[None, :]) < self.peaks.peak_range_m) & \
            (u @ u.T > np.cos(np.deg2rad(self.refine.step_deg)))
        kept: list[int] = []
        for i in range(len(echoes)):  # strongest first: a weaker one refined onto a kept one is the same echo
            if not close[i, kept].any():
                kept.append(i)
        return [with_(echoes[i], azimuth_deg=float(az[i]), elevation_deg=float(el[i]), plane_wave_fraction=float(fraction[i]))
                for i in kept]

    @cached_property
    def point_spread_model(self) -> PointSpread:
        """The side-lobe test's point-spread model (same band, envelope and low-pass as the energyscape)."""
        psf = PointSpread(self.geometry, self.call, fs_hz=self.fs_hz, band_hz=self.band_hz,
                          envelope_q=self.envelope_q, envelope_fs_hz=self.envelope_fs_hz,
                          envelope_cutoff_hz=self.envelope_cutoff_hz, peak_range_m=self.peaks.peak_range_m)
        if self.directions.kind == "3d":
            psf.use_plane_table_for(self.directions.unit)
        return psf

    def point_spread(self, source_unit, target_units, *, speed_of_sound_m_s: float | None = None,
                     weights=None) -> np.ndarray:
        """Energyscape level at target directions for a lone echo from ``source_unit``, re its own peak.

        Computed through the same beamformer, envelope and low-pass as the energyscape.
        """
        return self.point_spread_model.between(source_unit, target_units, speed_of_sound_m_s=self._speed(speed_of_sound_m_s),
                                               weights=weights)


#: the recipe's stages that are on or off, and what each is built with when on (a new stage of the
#: front end is one entry here, one field of :class:`FrontEndSpec` and its keyword in :class:`FrontEnd`)
SWITCHED_STAGES = {"equaliser": Directivity, "refine": RefineConfig, "clean": CleanConfig, "separate": SeparateConfig}
#: the recipe's keys every :meth:`FrontEndSpec.to_dict` writes; the others only where they are set
CORE_KEYS = ("grid", *SWITCHED_STAGES)


@dataclass(frozen=True)
class FrontEndSpec:
    """The front end's recipe: what a dataset is made with and a model is run with (JSON-serialisable).

    One definition of the keys a dataset's config, a model's ``data_config``, a dataset merge, an
    ensemble, the :class:`~echomark.detect.Detector` and the CLI share. Validated when made
    (:class:`InputError` naming the key).

    Parameters
    ----------
    grid : str, default ``"2d:181"``
        The directions (:func:`echomark.dsp.grids.parse_grid`).
    equaliser, refine, clean, separate : bool, default False
        The stages of :data:`SWITCHED_STAGES`, on with their default configs.
    joint : bool, default False
        Refine echoes that share a window together (``RefineConfig(joint=JointConfig())``);
        implies ``refine``.
    range_min_m, range_max_m : float, default 0.5 and 5.0
        The ranges imaged.

    Examples
    --------
    >>> spec = FrontEndSpec.from_dict({"grid": "3d:500", "refine": True, "clean": None})
    >>> spec.to_dict()
    {'grid': '3d:500', 'equaliser': False, 'refine': True, 'clean': False, 'separate': False}
    >>> spec.differences(FrontEndSpec(grid="3d:500"))
    {'refine': (True, False)}
    >>> len(spec.build().directions)
    500
    """

    grid: str = "2d:181"
    equaliser: bool = False
    refine: bool = False
    joint: bool = False
    clean: bool = False
    separate: bool = False
    range_min_m: float = 0.5
    range_max_m: float = 5.0

    def __post_init__(self):
        if not isinstance(self.grid, str):
            raise InputError(f"grid must be a string like 2d:181, got {self.grid!r}", "e.g. \"grid\": \"2d:181\"")
        parse_grid(self.grid)
        for name in (*SWITCHED_STAGES, "joint"):
            if not isinstance(getattr(self, name), bool):
                raise InputError(f"{name} must be true or false, got {getattr(self, name)!r}",
                                 f"e.g. \"{name}\": true")
        if self.joint and not self.refine:  # a joint fit is a refinement: one recipe, one spelling
            object.__setattr__(self, "refine", True)
        if self.joint and self.separate:
            raise InputError("joint and separate cannot be combined yet (the joint fit takes one band)",
                             "turn joint off with separate on")
        lo, hi = self.range_min_m, self.range_max_m
        finite = all(isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) for v in (lo, hi))
        if not finite or not 0 <= lo < hi <= 50:
            raise InputError(f"range_min_m, range_max_m must hold 0 <= min < max <= 50 m, got {lo!r}, {hi!r}",
                             "e.g. \"range_min_m\": 0.5, \"range_max_m\": 5.0 (the default)")
        object.__setattr__(self, "range_min_m", float(lo))
        object.__setattr__(self, "range_max_m", float(hi))

    @classmethod
    def from_dict(cls, d: dict, *, prefix: str = "", source: str | None = None) -> "FrontEndSpec":
        """The recipe in a dataset's config, a model's ``data_config`` or its ``front_end`` section.

        Keys that are not the recipe's are ignored (those configs hold more); a key absent or
        ``None`` takes its default (older files wrote ``None`` for a switch that was off).
        ``prefix`` and ``source`` go into an error's message (``"the model's front_end."``, a path).
        """
        if not isinstance(d, dict):
            raise InputError(f"{prefix or 'the front end'} must be an object, got {d!r}",
                             "e.g. {\"grid\": \"2d:181\", \"refine\": true}", source)
        given = {k: d[k] for k in cls.__dataclass_fields__ if d.get(k) is not None}
        try:
            return cls(**given)
        except InputError as exc:
            if not prefix and source is None:
                raise
            raise InputError(prefix + exc.problem, exc.fix, source or exc.source) from None

    def to_dict(self) -> dict:
        """The recipe as JSON: :data:`CORE_KEYS` always, the other keys where not at their defaults
        (a recipe that leaves them alone reads the same whoever wrote it)."""
        d = asdict(self)
        return {k: v for k, v in d.items() if k in CORE_KEYS or v != getattr(FrontEndSpec, k)}

    def differences(self, other: "FrontEndSpec") -> dict:
        """``{key: (self's value, other's)}`` for every key in which the two recipes differ."""
        a, b = asdict(self), asdict(other)
        return {k: (a[k], b[k]) for k in a if a[k] != b[k]}

    def changed(self) -> tuple:
        """The keys not at their defaults."""
        return tuple(self.differences(FrontEndSpec()))

    def frontend_kwargs(self, keys=None) -> dict:
        """What :class:`FrontEnd` takes for this recipe; ``keys``: only for those recipe keys
        (``joint`` counts as ``refine``), e.g. the ones a caller set."""
        keys = set(asdict(self) if keys is None else keys)
        if "joint" in keys:
            keys.add("refine")
        kw = dict(grid=self.grid, range_min_m=self.range_min_m, range_max_m=self.range_max_m)
        for name, make in SWITCHED_STAGES.items():
            kw[name] = make() if getattr(self, name) else None
        if self.refine and self.joint:
            from .dsp.refine import JointConfig

            kw["refine"] = RefineConfig(joint=JointConfig())
        return {k: v for k, v in kw.items() if k in keys}

    def build(self, **kwargs) -> FrontEnd:
        """The front end of this recipe; ``kwargs`` (geometry, call, ...) go to :class:`FrontEnd` too."""
        return FrontEnd(**{**self.frontend_kwargs(), **kwargs})
