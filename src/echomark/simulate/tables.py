"""Precomputed backscatter tables for axisymmetric scatterers (dishes, cylinders).

Iterated PO of a large dish over the whole band is too slow at scene time, so each shape's
far-field backscatter amplitude f(freq, angle) is computed once (angle between the shape's axis
and the direction to the sensor; rotational symmetry makes it the only angle) and cached as a
small NPZ. At scene time it is interpolated and combined with the exact delays and spreading of
each emitter-landmark-microphone path. ``validation/report.py`` (its ``table_rows``) measures
the error of that synthesis against the direct near-field computation (docs/validation.md).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._version import __version__
from ..errors import InputError
from .landmarks import Dish
from .po import Scatterer, backscatter_far_field, backscatter_near_field
from .surfaces import cylinder

TABLE_VERSION = 2
DEFAULT_FREQS_HZ = np.arange(15e3, 90e3 + 1, 200.0)
DEFAULT_ANGLES_DEG = np.arange(0.0, 180.0 + 0.5, 2.0)
#: dishes are seen from the front (the sensor faces them within about +/- 60 deg plus elevation)
DISH_ANGLES_DEG = np.arange(0.0, 100.0 + 0.5, 2.0)
#: a dish's echo changes with range in the sensor's near field (Fresnel zone of a 110 mm dish at
#: 50 kHz: ~3 m): its table also runs over range (interpolated linearly in 1 / r, far field last)
DISH_RANGES_M = (0.5, 0.7, 1.0, 1.4, 2.0, 2.8)


@dataclass(frozen=True)
class BackscatterTable:
    """Far-field backscatter f (m) of an axisymmetric scatterer over frequency and axis angle.

    ``f[i, j]`` at ``freqs_hz[i]`` for the sensor ``angles_deg[j]`` off the axis (the phase is
    referenced to the shape's local origin).
    """

    freqs_hz: np.ndarray
    angles_deg: np.ndarray
    f: np.ndarray  # (F, A) far field, or (F, A, R + 1): ranges_m then the far field
    meta: dict
    ranges_m: np.ndarray | None = None

    def __call__(self, freqs_hz, angle_deg, range_m: float | None = None) -> np.ndarray:
        """Interpolated f at frequencies (n,) for one angle (and range), linear in angle, 1/range and
        frequency; 0 outside the band. Without ``range_m`` (or for a far-field table): the far field."""
        a = float(np.clip(angle_deg, self.angles_deg[0], self.angles_deg[-1]))
        j = int(np.clip(np.searchsorted(self.angles_deg, a) - 1, 0, self.angles_deg.size - 2))
        w = (a - self.angles_deg[j]) / (self.angles_deg[j + 1] - self.angles_deg[j])
        f = self.f
        if f.ndim == 3:
            if range_m is None:
                f = f[:, :, -1]
            else:
                inv = np.concatenate([1.0 / self.ranges_m, [0.0]])  # decreasing
                x = float(np.clip(1.0 / range_m, 0.0, inv[0]))
                q = int(np.clip(np.searchsorted(-inv, -x) - 1, 0, inv.size - 2))
                v = (inv[q] - x) / (inv[q] - inv[q + 1])
                f = (1 - v) * f[:, :, q] + v * f[:, :, q + 1]
        col = (1 - w) * f[:, j] + w * f[:, j + 1]
        fr = np.asarray(freqs_hz, dtype=np.float64)
        re = np.interp(fr, self.freqs_hz, col.real, left=0.0, right=0.0)
        im = np.interp(fr, self.freqs_hz, col.imag, left=0.0, right=0.0)
        return re + 1j * im

    def save(self, path) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.partial.npz")  # concurrent builders do not collide
        np.savez_compressed(tmp, freqs_hz=self.freqs_hz, angles_deg=self.angles_deg, f_re=self.f.real.astype(np.float32),
                            f_im=self.f.imag.astype(np.float32), meta=np.array(json.dumps(self.meta)),
                            ranges_m=np.zeros(0) if self.ranges_m is None else np.asarray(self.ranges_m))
        os.replace(tmp, path)

    @classmethod
    def load(cls, path) -> "BackscatterTable":
        try:
            with np.load(path, allow_pickle=False) as z:
                ranges = z["ranges_m"] if "ranges_m" in z.files and z["ranges_m"].size else None
                return cls(z["freqs_hz"], z["angles_deg"], z["f_re"] + 1j * z["f_im"], json.loads(str(z["meta"])), ranges)
        except (OSError, KeyError, ValueError) as exc:
            raise InputError(f"not a backscatter table ({exc})",
                             "delete the file to have it recomputed, or load an .npz written by BackscatterTable.save",
                             source=str(path)) from None


def compute_table(scatterer: Scatterer, *, freqs_hz=DEFAULT_FREQS_HZ, angles_deg=DEFAULT_ANGLES_DEG, orders: int = 3,
                  ranges_m=None, meta: dict | None = None, progress=None) -> BackscatterTable:
    """Backscatter over frequency and angle (in the x-y plane, from the +x axis), and over range
    (monostatic near field at each of ``ranges_m``, then the far field) if ranges are given."""
    th = np.deg2rad(np.asarray(angles_deg, dtype=np.float64))
    dirs = np.stack([np.cos(th), np.sin(th), np.zeros_like(th)], axis=1)
    freqs = np.asarray(freqs_hz, dtype=np.float64)
    shape = (freqs.size, th.size) if ranges_m is None else (freqs.size, th.size, len(ranges_m) + 1)
    f = np.empty(shape, np.complex128)
    for i0 in range(0, freqs.size, 16):
        sl = slice(i0, min(i0 + 16, freqs.size))
        far = backscatter_far_field(scatterer, freqs[sl], dirs, orders=orders)
        if ranges_m is None:
            f[sl] = far
        else:
            f[sl, :, -1] = far
            for q, r in enumerate(ranges_m):
                f[sl, :, q] = backscatter_near_field(scatterer, freqs[sl], r * dirs, orders=orders)
        if progress is not None:
            progress(sl.stop, freqs.size)
    return BackscatterTable(freqs, np.asarray(angles_deg, dtype=np.float64), f,
                            dict(meta or {}, orders=orders, echomark_version=__version__, table_version=TABLE_VERSION),
                            None if ranges_m is None else np.asarray(ranges_m, dtype=np.float64))


def cache_dir() -> Path:
    """Where tables are cached: $ECHOMARK_CACHE, else ~/.cache/echomark."""
    return Path(os.environ.get("ECHOMARK_CACHE", Path.home() / ".cache" / "echomark")) / "tables"


def bundled_dir() -> Path:
    """The tables shipped in the package (every shape the default scenes use), read before the cache."""
    return Path(__file__).parent / "data" / "tables"


#: tables already read in this process (a scene needs several; reading each NPZ again is slow)
_LOADED: dict = {}
_SOURCES: dict = {}


def loaded_table_files() -> dict:
    """{file name: path} of every table this process has used (``scripts/bundle_tables.py``)."""
    return dict(_SOURCES)


def _key(meta: dict) -> str:
    return hashlib.sha256(json.dumps(meta, sort_keys=True).encode()).hexdigest()[:16]


def cached_table(kind: str, params: dict, build, *, freqs_hz=DEFAULT_FREQS_HZ, angles_deg=DEFAULT_ANGLES_DEG,
                 orders: int = 3, element_m: float = 1.5e-3, ranges_m=None) -> BackscatterTable:
    """Load a table from the cache or compute and store it; the key covers every input and the code version."""
    meta = dict(kind=kind, params=params, element_m=element_m, orders=orders, table_version=TABLE_VERSION,
                freqs=[float(freqs_hz[0]), float(freqs_hz[-1]), int(len(freqs_hz))],
                angles=[float(angles_deg[0]), float(angles_deg[-1]), int(len(angles_deg))],
                ranges=None if ranges_m is None else [float(r) for r in ranges_m])
    name = f"{kind}-{_key(meta)}.npz"
    if name in _LOADED:
        return _LOADED[name]
    for path in (bundled_dir() / name, cache_dir() / name):
        if path.exists():
            _LOADED[name] = BackscatterTable.load(path)
            _SOURCES[name] = path
            return _LOADED[name]
    table = compute_table(build(), freqs_hz=freqs_hz, angles_deg=angles_deg, orders=orders, ranges_m=ranges_m,
                          meta=meta)
    path = cache_dir() / name
    table.save(path)
    _SOURCES[name] = path
    _LOADED[name] = BackscatterTable.load(path)  # exactly what later runs will read (float32 storage)
    return _LOADED[name]


def dish_table(dish: Dish, **kw) -> BackscatterTable:
    """The (cached) table of a dish: angle from its axis."""
    element_m = kw.pop("element_m", 1.5e-3)
    kw.setdefault("angles_deg", DISH_ANGLES_DEG)
    kw.setdefault("ranges_m", DISH_RANGES_M)
    return cached_table("dish", dish.to_dict(), lambda: dish.scatterer(element_m=element_m), element_m=element_m, **kw)


def cylinder_table(radius_m: float, length_m: float, **kw) -> BackscatterTable:
    """The (cached) table of a closed cylinder: angle from its axis (90 deg = broadside)."""
    element_m = kw.pop("element_m", 1.5e-3)
    kw.setdefault("orders", 1)
    return cached_table("cylinder", dict(radius_m=radius_m, length_m=length_m),
                        lambda: Scatterer.from_surface(cylinder(radius_m, length_m, element_m=element_m)),
                        element_m=element_m, **kw)
