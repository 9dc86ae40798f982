"""Recordings: 32-channel PCM with its sample rate, geometry, call and provenance.

Readers for the vendor's ``.bin`` (PDM), echomark's own HDF5 format and plain NumPy arrays,
all validated at the boundary, and a check for dead and clipped channels.

HDF5 layout (``format = "echomark-recording"``, ``format_version = 1``)::

    /signals              float32 (channels, samples)
      attrs: fs_hz, temperature_c, speed_of_sound_m_s
    /geometry/positions_m float64 (channels, 3)
    /geometry/enabled     bool (channels,)
    /geometry/emitter_m   float64 (3,)
    /call/samples         float64 (n,)     attrs: description (JSON)
    /provenance           attrs: JSON-serialisable metadata (code version, creator, scene...)
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import numba
import numpy as np

from ._hdf5 import check_self_contained
from ..errors import InputError
from ..schema import FS_RANGE_HZ, same_rate
from .call import AIR_TEMPERATURE_C, DEFAULT_CALL, Call, speed_of_sound
from .geometry import ArrayGeometry, ertis_v3d1
from .pdm import N_BITS, PCM_FS_HZ, decode_pdm, read_pdm_file, stuck_bits

FORMAT_NAME = "echomark-recording"
FORMAT_VERSION = 1
#: at most this many samples in one recording (a default measurement has 32 x 16384 = 524,288):
#: sizes are checked before anything is allocated
MAX_SAMPLES = 2**28


@dataclass(frozen=True)
class ChannelHealth:
    """Per-channel diagnosis of a recording.

    ``dead``: channels with (near) zero variance or far below the others (-40 dB re median RMS);
    ``clipped``: channels with more than ``clip_fraction`` of samples at full scale;
    ``peak``: each channel's largest |sample| (all 0: the recording is all zeros), if measured.
    """

    rms: np.ndarray
    dead: tuple[int, ...]
    clipped: tuple[int, ...]
    peak: np.ndarray | None = None

    @property
    def all_zero(self) -> bool:
        """Whether every sample of every channel is 0 (known only where ``peak`` was measured)."""
        return self.peak is not None and not np.any(self.peak)

    @property
    def bad(self) -> tuple[int, ...]:
        return tuple(sorted(set(self.dead) | set(self.clipped)))

    @property
    def ok(self) -> bool:
        return not self.bad

    def describe(self) -> str:
        parts = []
        if self.dead:
            parts.append(f"dead channels {list(self.dead)}")
        if self.clipped:
            parts.append(f"clipped channels {list(self.clipped)}")
        return ", ".join(parts) if parts else "all channels healthy"


@numba.njit(fastmath=True, cache=True)
def _channel_sums(x):  # pragma: no cover - compiled
    # Sum and sum of squares per channel of the samples less the channel's first one, in one SIMD
    # pass (a max() reduction in the same loop keeps numba from vectorising it: the peaks come from
    # numpy instead). The shift leaves the variance as it is and keeps float32 sums from losing it
    # under a DC offset: a channel stuck at a constant is exactly 0, not rounding noise that
    # passed for a live channel (and gave phantom echoes).
    C, N = x.shape
    s = np.empty(C)
    s2 = np.empty(C)
    for c in range(C):
        row = x[c]
        x0 = row[0]
        a = np.float32(0.0)
        b = np.float32(0.0)
        for t in range(N):
            v = row[t] - x0
            a += v
            b += v * v
        s[c] = a
        s2[c] = b
    return s, s2


def _channel_stats(x: np.ndarray, rail: float):
    """RMS about the mean, peak |x| and the number of samples at or beyond ``rail`` (< 0: none
    counted) of each channel of a float32 (C, N) array: 0.15 ms for 32 x 16384."""
    s, s2 = _channel_sums(x)
    n = x.shape[1]
    m = s / n
    rms = np.sqrt(np.maximum(s2 / n - m * m, 0.0))
    peak = np.maximum(x.max(axis=1), -x.min(axis=1)).astype(np.float64)
    near = np.zeros(x.shape[0], np.int64)
    if rail >= 0:
        for c in np.flatnonzero(peak >= rail):  # only channels that reach the rail at all
            near[c] = np.count_nonzero(np.abs(x[c]) >= rail)
    return rms, peak, near


def check_channels(
    signals: np.ndarray,
    *,
    full_scale: float | None = 1.0,
    dead_db: float = -40.0,
    clip_fraction: float = 0.001,
) -> ChannelHealth:
    """Find dead and clipped channels.

    Parameters
    ----------
    signals : array (C, N)
    full_scale : float or None
        Level at which a channel clips. ``None``: each channel's own peak (a channel whose
        peak value is held by many samples is clipped).
    dead_db : float
        A channel whose RMS is this far below the median channel RMS is dead.
    clip_fraction : float
        Fraction of samples at (or within 0.1 % of) full scale above which a channel is clipped.
    """
    x = np.ascontiguousarray(signals, dtype=np.float32)
    rms, peak, n_near = _channel_stats(x, np.float32(0.999 * full_scale if full_scale is not None else -1.0))
    ref = np.median(rms)
    if ref == 0:
        dead = tuple(int(k) for k in np.flatnonzero(rms == 0)) if rms.max() > 0 else tuple(range(x.shape[0]))
    else:
        dead = tuple(int(k) for k in np.flatnonzero(rms < ref * 10 ** (dead_db / 20)))
    if full_scale is None:  # a channel's own peak held by many samples
        n_near = np.sum(np.abs(x) >= 0.999 * peak[:, None], axis=1)
    at_rail = n_near / x.shape[1]
    clipped = tuple(int(k) for k in np.flatnonzero((at_rail > clip_fraction) & (peak > 0)) if int(k) not in dead)
    return ChannelHealth(rms=rms, dead=dead, clipped=clipped, peak=peak)


@dataclass(frozen=True)
class Recording:
    """One measurement: signals (channels, samples) at ``fs_hz``, with what is needed to process it.

    Sample 0 is the start of the emission; ranges are measured from there. ``timestamp_s``: when
    the measurement was made (seconds since the Unix epoch, UTC), if known: stored in echomark's
    HDF5, given by the caller otherwise (a vendor ``.bin`` carries none).
    """

    signals: np.ndarray
    fs_hz: float
    geometry: ArrayGeometry = field(default_factory=ertis_v3d1)
    call: Call | None = None
    temperature_c: float = 20.0
    provenance: dict = field(default_factory=dict)
    source: str | None = None
    timestamp_s: float | None = None

    def __post_init__(self):
        src = self.source
        x = np.asarray(self.signals)
        if x.dtype.kind not in "fiu":
            raise InputError(f"signals must be real numeric samples, got dtype {x.dtype}",
                             "store float32 (or integer) samples, one row per microphone", src)
        fs = self.fs_hz
        if isinstance(fs, bool) or not isinstance(fs, (int, float, np.integer, np.floating)) or not np.isfinite(fs) \
                or not FS_RANGE_HZ[0] <= fs <= FS_RANGE_HZ[1]:
            raise InputError(f"sample rate {fs!r} Hz is not one a microphone array records at",
                             f"pass the recording's rate with --fs-hz / fs_hz= "
                             f"({FS_RANGE_HZ[0]:.0f}..{FS_RANGE_HZ[1]:.0f} Hz; "
                             "the eRTIS: 450000)", src)
        t = self.temperature_c
        if isinstance(t, bool) or not isinstance(t, (int, float, np.integer, np.floating)) or not np.isfinite(t) \
                or not AIR_TEMPERATURE_C[0] <= t <= AIR_TEMPERATURE_C[1]:
            raise InputError(f"air temperature {t!r} degC is outside {AIR_TEMPERATURE_C[0]:g}..{AIR_TEMPERATURE_C[1]:g} degC",
                             "give the air's temperature in degC with --temperature-c / temperature_c=", src)
        if x.ndim != 2:
            raise InputError(
                f"signals must have shape (channels, samples), got {x.shape}",
                "store one row per microphone",
                src,
            )
        if x.shape[1] == self.geometry.n_channels and x.shape[0] != self.geometry.n_channels:
            raise InputError(
                f"signals of shape {x.shape} look transposed (one column per microphone)",
                "pass an array of shape (channels, samples)",
                src,
            )
        if x.shape[1] < 64:
            raise InputError(f"only {x.shape[1]} samples per channel: the recording is truncated",
                             "record or save the whole measurement (16384 samples at 450 kHz by default)", src)
        if x.dtype.kind == "f" and x.dtype != np.float32:
            with np.errstate(over="ignore"):
                x = x.astype(np.float32)  # what is processed: values beyond float32 become Inf, refused below
        if x.dtype.kind == "f" and not np.all(np.isfinite(x)):
            bad = np.unique(np.nonzero(~np.isfinite(x))[0])
            raise InputError(f"signals contain NaN or Inf, or values beyond float32 (channels {bad.tolist()[:10]})",
                             "repair or drop the recording (samples are expected within +/-1 full scale)", src)
        if x.shape[0] != self.geometry.n_channels:
            raise InputError(
                f"{x.shape[0]} channels but the layout {self.geometry.name!r} has {self.geometry.n_channels} microphones",
                "pass the matching layout (--layout FILE.csv)",
                src,
            )
        if x.dtype.kind in "iu":
            x = x.astype(np.float32) / float(np.iinfo(x.dtype).max)
        object.__setattr__(self, "signals", np.ascontiguousarray(x, dtype=np.float32))
        object.__setattr__(self, "fs_hz", float(self.fs_hz))
        object.__setattr__(self, "temperature_c", float(self.temperature_c))
        ts = self.timestamp_s
        if ts is not None:
            if isinstance(ts, bool) or not isinstance(ts, (int, float, np.integer, np.floating)) or \
                    not np.isfinite(ts) or not 0 <= ts < 1e11:
                raise InputError(f"timestamp {ts!r} is not a time in seconds since 1970", "give time.time() at the "
                                 "measurement, or leave it out", src)
            object.__setattr__(self, "timestamp_s", float(ts))
        if self.call is None:
            if self.fs_hz <= 2 * DEFAULT_CALL["f_start_hz"]:
                raise InputError(f"at {self.fs_hz:.0f} Hz the default call (25-80 kHz) is above the Nyquist frequency",
                                 "pass the true rate with --fs-hz (450000 for the eRTIS), or the call with "
                                 "--call-hz / --call-file", src)
            object.__setattr__(self, "call", Call.default(self.fs_hz))
        elif not same_rate(self.call.fs_hz, self.fs_hz):
            raise InputError(f"call sampled at {self.call.fs_hz} Hz, recording at {self.fs_hz} Hz",
                             "give the call at the recording's rate", src)

    @property
    def n_channels(self) -> int:
        return self.signals.shape[0]

    @property
    def n_samples(self) -> int:
        return self.signals.shape[1]

    @property
    def duration_s(self) -> float:
        return self.n_samples / self.fs_hz

    @property
    def speed_of_sound_m_s(self) -> float:
        return speed_of_sound(self.temperature_c)

    def health(self, **kwargs) -> ChannelHealth:
        """Dead and clipped channels (see :func:`check_channels`)."""
        return check_channels(self.signals, **kwargs)

    def without_bad_channels(self, health: ChannelHealth | None = None) -> "Recording":
        """A copy whose geometry disables the dead and clipped channels."""
        health = health or self.health()
        if not health.bad:
            return self
        geometry = self.geometry.with_disabled(list(health.bad))
        return replace(self, geometry=geometry, provenance=dict(self.provenance, excluded_channels=list(health.bad)))


def save_recording(path, rec: Recording, *, compression: str | None = "gzip") -> None:
    """Write a recording in echomark's HDF5 format (atomically: a ``.partial`` file renamed when complete)."""
    import h5py

    from .._version import __version__

    path = Path(path)
    tmp = path.with_name(path.name + ".partial")
    with h5py.File(tmp, "w") as f:
        f.attrs["format"] = FORMAT_NAME
        f.attrs["format_version"] = FORMAT_VERSION
        d = f.create_dataset("signals", data=rec.signals, compression=compression)
        d.attrs["fs_hz"] = rec.fs_hz
        d.attrs["temperature_c"] = rec.temperature_c
        if rec.timestamp_s is not None:
            d.attrs["timestamp_s"] = rec.timestamp_s
        d.attrs["speed_of_sound_m_s"] = rec.speed_of_sound_m_s
        g = f.create_group("geometry")
        g.attrs["name"] = rec.geometry.name
        g["positions_m"] = rec.geometry.positions_m
        g["enabled"] = rec.geometry.enabled
        g["emitter_m"] = rec.geometry.emitter_m
        c = f.create_group("call")
        c["samples"] = rec.call.samples
        c.attrs["description"] = json.dumps(rec.call.description)
        c.attrs["f_low_hz"] = rec.call.f_low_hz
        c.attrs["f_high_hz"] = rec.call.f_high_hz
        p = f.create_group("provenance")
        p.attrs["echomark_version"] = __version__
        for k, v in rec.provenance.items():
            p.attrs[k] = json.dumps(v)
    tmp.replace(path)


def _h5_array(node, name: str, src: str, *, max_size: int, kinds: str = "fiub") -> np.ndarray:
    """A dataset of the file read safely: a dataset (not a group), self-contained (no external or
    virtual storage: those would read other files), of a numeric dtype, not larger than
    ``max_size`` elements, checked before anything is read."""
    import h5py

    obj = node.get(name)
    if obj is None:
        raise InputError(f"echomark recording lacks {name!r}", "the file is damaged or incomplete: re-save it", src)
    if not isinstance(obj, h5py.Dataset):
        raise InputError(f"{name!r} is a {type(obj).__name__}, not an array", "the file is damaged: re-save it", src)
    if obj.external or obj.is_virtual:
        raise InputError(f"{name!r} is stored outside the file (external or virtual storage)",
                         "echomark reads self-contained recordings only: re-save it with save_recording", src)
    if obj.dtype.kind not in kinds:
        raise InputError(f"{name!r} holds {obj.dtype} values, not numbers", "the file is damaged: re-save it", src)
    if obj.size > max_size:
        raise InputError(f"{name!r} has shape {obj.shape}: more than {max_size} values",
                         "give one measurement per file", src)
    return obj[()]


def _h5_number(attrs, name: str, src: str, default=None) -> float:
    v = attrs.get(name, default)
    try:
        v = np.asarray(v)
        if v.shape != () or v.dtype.kind not in "fiu":
            raise ValueError
        return float(v)
    except (TypeError, ValueError):
        raise InputError(f"attribute {name!r} is {attrs.get(name)!r}, not a number",
                         "the file is damaged: re-save it with save_recording", src) from None


def _h5_json(text, what: str, src: str, kind=dict):
    try:
        v = json.loads(text)
    except (TypeError, ValueError):
        raise InputError(f"the {what} is not valid JSON", "the file is damaged: re-save it with save_recording",
                         src) from None
    if kind is not None and not isinstance(v, kind):
        raise InputError(f"the {what} is a {type(v).__name__}, not an object", "the file is damaged: re-save it", src)
    return v


def _read_h5(path: Path) -> Recording:
    import h5py

    src = str(path)
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise InputError(f"not a readable HDF5 file ({str(exc)[:120]})", "is the file complete?", src) from None
    try:
        with f:
            if f.attrs.get("format") != FORMAT_NAME:
                raise InputError("HDF5 file is not an echomark recording (no format attribute)",
                                 "write recordings with echomark.sensor.save_recording", src)
            # before anything is read: a link or external storage would read another file
            check_self_contained(f, src, fix="re-save the recording with echomark.sensor.save_recording")
            version = _h5_number(f.attrs, "format_version", src, 0)
            if version > FORMAT_VERSION:
                raise InputError(f"recording format version {version:g} is newer than this echomark",
                                 "upgrade echomark", src)
            signals = _h5_array(f, "signals", src, max_size=MAX_SAMPLES)
            sig = f["signals"]
            fs = _h5_number(sig.attrs, "fs_hz", src)
            temperature = _h5_number(sig.attrs, "temperature_c", src, 20.0)
            timestamp = _h5_number(sig.attrs, "timestamp_s", src) if "timestamp_s" in sig.attrs else None
            g = f.get("geometry")
            if not isinstance(g, h5py.Group):
                raise InputError("echomark recording lacks its geometry", "the file is damaged: re-save it", src)
            geometry = ArrayGeometry(_h5_array(g, "positions_m", src, max_size=3 * 4096, kinds="fiu"),
                                     _h5_array(g, "enabled", src, max_size=4096),
                                     _h5_array(g, "emitter_m", src, max_size=3, kinds="fiu"),
                                     str(g.attrs.get("name", "custom")))
            c = f.get("call")
            if not isinstance(c, h5py.Group) or "description" not in c.attrs:
                raise InputError("echomark recording lacks its call", "the file is damaged: re-save it", src)
            desc = _h5_json(c.attrs["description"], "call description", src)
            call = Call.from_description(desc, fs, _h5_array(c, "samples", src, max_size=10**7, kinds="fiu"))
            prov_group = f.get("provenance")
            prov = {}
            if isinstance(prov_group, h5py.Group):
                prov = {k: _h5_json(v, f"provenance attribute {k!r}", src, kind=None)
                        for k, v in prov_group.attrs.items() if k != "echomark_version"}
                prov["echomark_version"] = str(prov_group.attrs.get("echomark_version", "?"))
    except InputError as exc:
        if exc.source is None:
            raise InputError(exc.problem, exc.fix, src) from None
        raise
    except (OSError, KeyError, TypeError, ValueError) as exc:  # h5py's own errors for a damaged file
        raise InputError(f"the recording cannot be read ({type(exc).__name__}: {str(exc)[:120]})",
                         "the file is damaged or incomplete: re-save or re-copy it", src) from None
    return Recording(signals, fs, geometry, call, temperature, prov, src, timestamp)


def _npy_header(fh, src: str):
    """(shape, dtype) of a .npy stream, checked before its data is read."""
    try:
        fmt = np.lib.format
        version = fmt.read_magic(fh)
        read = fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0
        shape, fortran, dtype = read(fh, max_header_size=10000)
    except (ValueError, OSError, EOFError) as exc:
        raise InputError(f"not a NumPy array file ({str(exc)[:120]})",
                         "save the recording with numpy.save (a (channels, samples) float array)", src) from None
    size = int(np.prod(shape, dtype=np.float64))
    if size > MAX_SAMPLES:
        raise InputError(f"the array's header asks for shape {shape}: more than {MAX_SAMPLES} samples",
                         "give one measurement per file", src)
    return shape, dtype


def _load_npy(path: Path, src: str) -> np.ndarray:
    with open(path, "rb") as fh:
        _npy_header(fh, src)  # refuses a header that asks for a huge array before it is allocated
    return np.load(path, allow_pickle=False)


def _load_npz(path: Path, src: str, fs_hz):
    import zipfile

    try:
        z = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
        raise InputError(f"not a readable .npz file ({str(exc)[:120]})", "save it with numpy.savez(signals=..., "
                         "fs_hz=...)", src) from None
    with z:
        keys = list(z.keys())
        key = "signals" if "signals" in keys else (keys[0] if len(keys) == 1 else None)
        if key is None:
            raise InputError(f"NPZ holds {keys}; cannot tell which is the recording", "name the array 'signals'", src)
        for k in {key, "fs_hz"} & set(keys):
            with z.zip.open(f"{k}.npy") as fh:
                _npy_header(fh, src)
        arr = z[key]
        if fs_hz is None and "fs_hz" in keys:
            v = z["fs_hz"]
            if v.shape != () or v.dtype.kind not in "fiu":
                raise InputError(f"fs_hz in the file is {v.dtype} of shape {v.shape}, not a number",
                                 "store the sample rate as one number (np.savez(..., fs_hz=450e3)) or pass --fs-hz", src)
            fs_hz = float(v)
    return arr, fs_hz


def load_recording(
    path,
    *,
    fs_hz: float | None = None,
    geometry: ArrayGeometry | None = None,
    call: Call | None = None,
    temperature_c: float | None = None,
    timestamp_s: float | None = None,
) -> Recording:
    """Load a recording, with the type taken from the extension.

    ``timestamp_s`` (seconds since 1970) overrides the file's own (only echomark's HDF5 has one).

    * ``.bin``: vendor PDM words (bare or one serial frame), decoded to 450 kHz;
    * ``.h5`` / ``.hdf5``: echomark recording (geometry, call and temperature from the file
      unless overridden);
    * ``.npy`` / ``.npz``: float array (channels, samples); needs ``fs_hz`` (an ``.npz`` may hold
      ``signals`` and ``fs_hz``).

    Raises :class:`echomark.errors.InputError` with the file name and a fix on bad input.
    """
    path = Path(path)
    src = str(path)
    if not path.exists():
        raise InputError("file not found", "check the path", src)
    if not path.is_file():
        raise InputError("not a regular file", "give a recording file (.bin, .h5, .npy or .npz)", src)
    ext = path.suffix.lower()
    if ext == ".bin":
        if fs_hz is not None and not same_rate(fs_hz, PCM_FS_HZ):
            raise InputError(f"a .bin decodes to {PCM_FS_HZ:.0f} Hz; --fs-hz {fs_hz} does not apply",
                             "leave --fs-hz out for .bin files", src)
        geometry = geometry or ertis_v3d1()
        if geometry.n_channels != N_BITS:
            # every PDM word carries 32 microphones: a shorter layout would silently drop the last
            # bits, a mis-wired layout would beamform with the wrong positions
            raise InputError(f"a .bin holds {N_BITS} channels (one per bit of each PDM word) but the layout "
                             f"{geometry.name!r} has {geometry.n_channels} microphones",
                             f"pass a layout with one row per PDM bit ({N_BITS} rows; mark unused ones enabled=0)",
                             src)
        words, index = read_pdm_file(path)
        pcm = decode_pdm(words, n_channels=geometry.n_channels, source=src)
        prov = {"source_format": "pdm-bin", "n_words": int(words.size)}
        stuck = np.flatnonzero(stuck_bits(words)[: geometry.n_channels])
        if stuck.size:  # decoded as silence (decode_pdm): reported as dead by check_channels
            prov["stuck_channels"] = stuck.tolist()
        if index is not None:
            prov["frame_index"] = index
        return Recording(pcm, PCM_FS_HZ, geometry, call, 20.0 if temperature_c is None else temperature_c, prov, src,
                         timestamp_s)
    if ext in (".h5", ".hdf5"):
        rec = _read_h5(path)
        if fs_hz is not None and not same_rate(fs_hz, rec.fs_hz):
            raise InputError(f"file says fs = {rec.fs_hz} Hz but --fs-hz {fs_hz} was given",
                             "leave --fs-hz out: the .h5 file records its rate", src)
        if geometry is not None or call is not None or temperature_c is not None or timestamp_s is not None:
            rec = Recording(rec.signals, rec.fs_hz, geometry or rec.geometry, call or rec.call,
                            rec.temperature_c if temperature_c is None else temperature_c, rec.provenance, src,
                            rec.timestamp_s if timestamp_s is None else timestamp_s)
        return rec
    if ext in (".npy", ".npz"):
        try:
            if ext == ".npy":
                arr = _load_npy(path, src)
            else:
                arr, fs_hz = _load_npz(path, src, fs_hz)
        except InputError:
            raise
        except (ValueError, OSError, EOFError) as exc:
            raise InputError(f"not a readable NumPy file ({str(exc)[:120]})",
                             "is the file complete? object arrays are refused", src) from None
        if fs_hz is None:
            raise InputError("the sample rate of a NumPy recording is unknown", "pass --fs-hz (e.g. --fs-hz 450000)", src)
        return Recording(arr, fs_hz, geometry or ertis_v3d1(), call, 20.0 if temperature_c is None else temperature_c,
                         {"source_format": ext[1:]}, src, timestamp_s)
    raise InputError(f"unknown recording type {ext!r}", "use .bin (vendor PDM), .h5 (echomark) or .npy/.npz", src)
