"""The side-lobe test: is an energyscape peak an echo of its own, or a side lobe of a stronger one?

Delay-and-sum with a sparse 32-element array, followed by the 1 kHz envelope, leaves side lobes
only 6-12 dB below the main lobe, so a level rule alone either drops real weak echoes or keeps
side lobes. :class:`PointSpread` predicts the energyscape a lone echo from one direction puts at
other directions (computed through the same beamformer, envelope and low-pass as the
energyscape); :func:`reject_sidelobes` keeps a candidate only if it exceeds what the stronger,
already kept echoes at a similar range predict there.

The point spread of a plane wave depends on the pair of directions only through the microphones'
relative advances ``p_m . (u_target - u_source) / c``. For a planar array in the y-z plane and
directions at zero elevation (the 2D fan) that is ``y_m (sin az_t - sin az_s) / c``: one number.
:class:`PointSpread` tabulates it once as a function of ``(sin az_t - sin az_s) * c_ref / c`` so
that the same table serves every speed of sound (every air temperature). For 3D grids the
relative advances are ``(y_m d_y + z_m d_z) / c`` with ``d = u_target - u_source``: a function of
two numbers, tabulated on a plane (:meth:`PointSpread.plane_table`, 0.01 apart, read bilinearly;
the point spread is even in ``d``, so half the plane is stored).

>>> import numpy as np
>>> from echomark.dsp.sidelobes import PointSpread
>>> from echomark.sensor import Call, ertis_v3d1
>>> psf = PointSpread(ertis_v3d1(), Call.default(450e3), fs_hz=450e3, band_hz=(20e3, 85e3), envelope_q=6,
...                   envelope_fs_hz=45e3, envelope_cutoff_hz=1e3)
>>> level = psf.between(np.array([1.0, 0, 0]), np.array([[1.0, 0, 0]]), speed_of_sound_m_s=343.2)
>>> round(float(level[0]), 6)  # an echo's point spread at its own direction is its peak
1.0
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy import fft as sfft

from ..errors import InputError
from ..sensor.call import Call
from ..sensor.geometry import ArrayGeometry
from .beamform import DelayAndSum
from .grids import Directions
from .envelope import envelope_at, fold_band

#: the speed of sound the table's abscissa refers to (20 degC); any other speed is a rescaling
REFERENCE_SPEED_M_S = 343.2
#: the table spans |sin difference| * c_ref / c <= this: every pair of directions (<= 2) down to
#: c = 2 / 2.4 * 343 = 286 m/s (-70 degC)
TABLE_SPAN = 2.4
#: table step, in the same units: some 200 points across the main lobe's half-power width, so
#: linear interpolation stays within 0.1 % of the direct computation (tested)
TABLE_STEP = 1e-3
#: the 3D (plane) table's step: ~20 points across the main lobe's half-power width
PLANE_TABLE_STEP = 0.01
_PLANE_TABLES: dict = {}


@dataclass(frozen=True)
class SidelobeConfig:
    """How the front end tells side lobes from echoes.

    rule : "psf" (default) or "level"
        ``"psf"``: a candidate is a side lobe when it is no more than ``margin_db`` above what the
        stronger echoes at a similar range put there through their point spreads
        (:func:`reject_sidelobes`). ``"level"``: the cruder rule of
        :func:`echomark.dsp.peaks.find_echoes`, anything ``level_db`` below a stronger candidate
        at a similar range.
    table : for the 2D fan in front of a planar array, look the point spreads up in
        :attr:`PointSpread.sine_table` (False computes each pair: the same result, slower).
    """

    rule: str = "psf"
    margin_db: float = 3.0
    level_db: float = 8.0
    table: bool = True

    def __post_init__(self):
        if self.rule not in ("psf", "level"):
            raise InputError(f"SidelobeConfig.rule must be 'psf' or 'level', got {self.rule!r}",
                             "use rule='psf' (point-spread test, the default) or rule='level'")
        for name, hi in (("margin_db", 40.0), ("level_db", 60.0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or not 0 <= v <= hi:
                raise InputError(f"SidelobeConfig.{name} must be a number within 0..{hi:g} dB, got {v!r}",
                                 f"give {name} in dB within 0..{hi:g}, e.g. the default {getattr(type(self), name):g}")
        object.__setattr__(self, "table", bool(self.table))


class PointSpread:
    """The energyscape level a lone echo puts at other directions, relative to its own peak.

    Parameters
    ----------
    geometry : ArrayGeometry
    call : Call
    fs_hz : float
    band_hz : (float, float)
        The band the front end beamforms.
    envelope_q, envelope_fs_hz, envelope_cutoff_hz
        The front end's envelope decimation, energyscape rate and low-pass (see
        :func:`echomark.dsp.envelope.envelope_at`).
    peak_range_m : float, default 0.05
        The peak of the point spread is searched within this range of the echo's own.
    """

    def __init__(self, geometry: ArrayGeometry, call: Call, *, fs_hz: float, band_hz: tuple[float, float],
                 envelope_q: int, envelope_fs_hz: float, envelope_cutoff_hz: float, peak_range_m: float = 0.05):
        self.geometry = geometry
        self.envelope_q = int(envelope_q)
        self.envelope_fs_hz = float(envelope_fs_hz)
        self.envelope_cutoff_hz = float(envelope_cutoff_hz)
        self.fs_hz = float(fs_hz)
        # A compressed pulse needs only a few milliseconds of time axis: its own short FFT (same
        # band, same filters) is ~8x cheaper than the recording's.
        q = self.envelope_q
        n_fft = q * sfft.next_fast_len(-(-int(np.ceil(4e-3 * fs_hz + call.samples.size)) // q), real=True)
        # the beamformer is only used with explicit advances: its own speed of sound is unused
        self._das = DelayAndSum(geometry, Directions(np.zeros(1), np.zeros(1), "2d", 1.0), fs_hz=fs_hz, n_fft=n_fft,
                                band_hz=band_hz, speed_of_sound_m_s=REFERENCE_SPEED_M_S)
        self._index = n_fft // (4 * round(fs_hz / envelope_fs_hz))  # the pulse a quarter into the record
        s = call.samples
        pulse = np.abs(sfft.rfft(s, n_fft)[self._das.bins]) ** 2 / np.dot(s, s)
        pulse = pulse * np.exp(-2j * np.pi * self._das.freqs_hz * self._index / self.envelope_fs_hz)
        self._band = np.repeat(pulse[:, None], geometry.n_channels, axis=1).astype(np.complex64)
        # the peak is searched within +/- peak_range_m (at the reference speed: the peak sits at
        # the centre, the window's exact width does not matter)
        self._half_window = int(np.ceil(peak_range_m * 2 / REFERENCE_SPEED_M_S * self.envelope_fs_hz))
        self._positions = geometry.positions_m[geometry.enabled_channels]

    def advances(self, units: np.ndarray, speed_of_sound_m_s: float) -> np.ndarray:
        """Per-microphone advances (n, M) of plane waves from unit vectors (n, 3)."""
        return np.atleast_2d(units) @ self._positions.T / float(speed_of_sound_m_s)

    def of_advances(self, relative_advance_s: np.ndarray, weights=None) -> np.ndarray:
        """Point-spread levels (n,) for relative advances (n, M) of target minus source."""
        das = self._das
        adv = np.vstack([np.atleast_2d(relative_advance_s), np.zeros((1, self._positions.shape[0]))])
        steered = das.steer_advances(das.prepare(self._band, weights), adv)
        w = self._half_window
        env = envelope_at(fold_band(steered, das.bins.start, das.n_fft // self.envelope_q), self.envelope_q,
                          fs_hz=self.fs_hz, out_fs_hz=self.envelope_fs_hz, cutoff_hz=self.envelope_cutoff_hz,
                          first=self._index - w, count=2 * w + 1)
        peak = env.max(axis=1)
        return peak[:-1] / peak[-1]

    def between(self, source_unit, target_units, *, speed_of_sound_m_s: float, weights=None) -> np.ndarray:
        """Levels at ``target_units`` (n, 3) of a lone echo from ``source_unit`` (3,), re its own peak."""
        c = speed_of_sound_m_s
        return self.of_advances(self.advances(target_units, c) - self.advances(source_unit, c), weights)

    def spreads(self, source_units, target_units, *, speed_of_sound_m_s: float) -> np.ndarray:
        """Levels (K, D) at ``target_units`` (D, 3) of lone echoes from each of ``source_units``
        (K, 3), re their own peaks: from :attr:`sine_table` for a planar array's fan at zero
        elevation, from :meth:`plane_table` for other directions, else computed."""
        src, tgt, c = np.atleast_2d(source_units), np.atleast_2d(target_units), float(speed_of_sound_m_s)
        if self.planar and max(np.abs(src[:, 2]).max(), np.abs(tgt[:, 2]).max()) <= 1e-12:
            return np.interp((tgt[None, :, 1] - src[:, None, 1]) * (REFERENCE_SPEED_M_S / c), *self.sine_table)
        if self.planar:
            d = np.stack([(tgt[None, :, 1] - src[:, None, 1]).ravel(), (tgt[None, :, 2] - src[:, None, 2]).ravel()], axis=1)
            level = self.plane_lookup(d, c)
            if level is not None:
                return level.reshape(len(src), len(tgt))
        return np.stack([self.between(u, tgt, speed_of_sound_m_s=c) for u in src])

    @property
    def planar(self) -> bool:
        """Whether every enabled microphone lies in the y-z plane (x = 0): the 2D fan's table applies."""
        return bool(np.max(np.abs(self._positions[:, 0])) <= 1e-9)

    @cached_property
    def sine_table(self) -> tuple[np.ndarray, np.ndarray]:
        """``(s, level)``: the point spread against ``s = (sin az_t - sin az_s) * c_ref / c`` for
        directions at zero elevation in front of a planar array (see the module docstring)."""
        s = np.arange(-TABLE_SPAN, TABLE_SPAN + TABLE_STEP / 2, TABLE_STEP)
        adv = np.outer(s, self._positions[:, 1]) / REFERENCE_SPEED_M_S
        level = np.concatenate([self.of_advances(a) for a in np.array_split(adv, 4)])
        return s, level

    def plane_table(self, span_y: float, span_z: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(dy, dz, level)``: the point spread of a planar array against ``d * c_ref / c`` for
        ``0 <= dy <= span_y`` and ``|dz| <= span_z`` (the other half by symmetry), computed once
        per array, call and spans (shared by every front end of the process; ~1 s)."""
        step = PLANE_TABLE_STEP
        span_y, span_z = (float(np.ceil(v / 0.1) * 0.1) for v in (span_y, span_z))
        key = (self._key, span_y, span_z)
        if key not in _PLANE_TABLES:
            dy = np.arange(0.0, span_y + step / 2, step)
            dz = np.arange(-span_z, span_z + step / 2, step)
            gy, gz = np.meshgrid(dy, dz, indexing="ij")
            adv = (np.outer(gy.ravel(), self._positions[:, 1]) + np.outer(gz.ravel(), self._positions[:, 2])) \
                / REFERENCE_SPEED_M_S
            level = np.concatenate([self.of_advances(a) for a in np.array_split(adv, max(1, adv.shape[0] // 2000))])
            if len(_PLANE_TABLES) >= 4:
                _PLANE_TABLES.pop(next(iter(_PLANE_TABLES)))
            _PLANE_TABLES[key] = (dy, dz, level.reshape(gy.shape).astype(np.float32))
        return _PLANE_TABLES[key]

    def plane_lookup(self, d_yz: np.ndarray, speed_of_sound_m_s: float) -> np.ndarray | None:
        """Point-spread levels for direction differences ``d_yz`` (n, 2) from :meth:`plane_table`
        (bilinear), or None when some lie beyond the spans the table was built for."""
        d = np.asarray(d_yz, np.float64) * (REFERENCE_SPEED_M_S / float(speed_of_sound_m_s))
        d = np.where(d[:, :1] < 0, -d, d)  # even: PSF(-d) = PSF(d)
        span_y, span_z = self._plane_spans
        if d.size and (d[:, 0].max() > span_y or np.abs(d[:, 1]).max() > span_z):
            return None
        dy, dz, level = self.plane_table(span_y, span_z)
        fy = d[:, 0] / PLANE_TABLE_STEP
        fz = (d[:, 1] + dz[-1]) / PLANE_TABLE_STEP
        iy = np.clip(np.floor(fy).astype(np.int64), 0, dy.size - 2)
        iz = np.clip(np.floor(fz).astype(np.int64), 0, dz.size - 2)
        wy, wz = fy - iy, fz - iz
        return ((1 - wy) * (1 - wz) * level[iy, iz] + wy * (1 - wz) * level[iy + 1, iz]
                + (1 - wy) * wz * level[iy, iz + 1] + wy * wz * level[iy + 1, iz + 1])

    def use_plane_table_for(self, units: np.ndarray) -> None:
        """Size the plane table for a grid's directions (any pair of them, air down to -30 degC)."""
        u = np.asarray(units)
        margin = REFERENCE_SPEED_M_S / 313.0  # c at -30 degC
        self._plane_spans = (min(2.4, (u[:, 1].max() - u[:, 1].min()) * margin + 0.02),
                             min(2.4, (u[:, 2].max() - u[:, 2].min()) * margin + 0.02))

    _plane_spans = (2.4, 2.4)

    @cached_property
    def _key(self) -> tuple:
        import hashlib

        h = hashlib.sha1(np.ascontiguousarray(self._positions).tobytes())
        h.update(np.ascontiguousarray(self._band[:, 0]).tobytes())
        return (h.hexdigest(), self.fs_hz, self.envelope_q, self.envelope_fs_hz, self.envelope_cutoff_hz,
                self._das.n_fft, self._das.bins.start, self._das.bins.stop, self._half_window)


def reject_sidelobes(range_m: np.ndarray, strength: np.ndarray, units: np.ndarray, psf: PointSpread, *,
                     speed_of_sound_m_s: float, peak_range_m: float, margin_db: float, weights=None,
                     use_table: bool = True) -> np.ndarray:
    """Keep-mask over echo candidates sorted strongest first.

    A candidate is a side lobe when it is no more than ``margin_db`` above the sum of the point
    spreads of the stronger candidates kept before it within ``peak_range_m`` of its range (side
    lobes of several echoes at one range add up, coherently at worst).

    ``use_table``: look the point spreads up in :attr:`PointSpread.sine_table` where the layout
    and directions allow (planar array, zero elevation, no channel weights); else compute them.
    """
    n = range_m.size
    alive = np.ones(n, bool)
    if n < 2:
        return alive
    c = float(speed_of_sound_m_s)
    near_pairs = np.triu(np.abs(range_m[:, None] - range_m[None, :]) <= peak_range_m, k=1)
    adv = psf.advances(units, c)
    margin = 10 ** (margin_db / 20)
    predicted = np.zeros(n)
    tabulated = use_table and weights is None and psf.planar and np.max(np.abs(units[:, 2])) <= 1e-12
    ii, jj = np.nonzero(near_pairs)
    plane = None
    if use_table and weights is None and psf.planar and not tabulated and ii.size:
        plane = psf.plane_lookup(np.stack([units[jj, 1] - units[ii, 1], units[jj, 2] - units[ii, 2]], axis=1), c)
    batch = tabulated or plane is not None or near_pairs.sum() <= 128  # all point spreads at once
    if batch:
        spread = np.zeros((n, n))
        if ii.size and tabulated:
            spread[ii, jj] = np.interp((units[jj, 1] - units[ii, 1]) * (REFERENCE_SPEED_M_S / c), *psf.sine_table)
        elif plane is not None:
            spread[ii, jj] = plane
        elif ii.size:
            spread[ii, jj] = psf.of_advances(adv[jj] - adv[ii], weights)
    for i in range(n):
        if strength[i] <= predicted[i] * margin:
            alive[i] = False
            continue
        if batch:
            predicted += strength[i] * spread[i]
        else:  # many candidates (3D grids): only for the echoes that survive, as they come
            near = np.flatnonzero(near_pairs[i] & alive)
            if near.size:
                predicted[near] += strength[i] * psf.of_advances(adv[near] - adv[i], weights)
    return alive
