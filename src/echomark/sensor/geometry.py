"""Microphone-array geometry.

Axes follow the vendor: x forward (boresight), y left, z up, metres, origin at the centre
of the microphone aperture. Azimuth is positive toward +y, elevation positive toward +z.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass, field
from functools import lru_cache
from importlib import resources
from pathlib import Path

import numpy as np

from ..errors import InputError

_V3D1_RESOURCE = "ertis_v3d1_microphones.csv"


@dataclass(frozen=True)
class ArrayGeometry:
    """Positions of the microphones and of the emitter.

    Parameters
    ----------
    positions_m : array (M, 3)
        Microphone positions in metres (x forward, y left, z up). Row ``k`` is channel ``k``
        (for eRTIS sensors: PDM bit ``k``).
    enabled : array (M,) of bool, optional
        Which microphones take part in beamforming. Disabled channels stay in the recording
        (channel numbering never shifts) but get zero weight.
    emitter_m : array (3,), optional
        Emitter position; ranges are measured from it. Default: the array centre.
    name : str
        A label for reports.
    """

    positions_m: np.ndarray
    enabled: np.ndarray | None = None
    emitter_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    name: str = "custom"

    def __post_init__(self):
        pos = np.asarray(self.positions_m, dtype=np.float64)
        if pos.ndim != 2 or pos.shape[1] != 3 or pos.shape[0] < 1:
            raise InputError(
                f"microphone positions must have shape (M, 3), got {pos.shape}",
                "give one row of x, y, z in metres per microphone",
            )
        if not np.all(np.isfinite(pos)):
            raise InputError("microphone positions contain NaN or Inf", "give every microphone's x, y, z in metres")
        enabled = np.ones(pos.shape[0], bool) if self.enabled is None else np.asarray(self.enabled, bool)
        if enabled.shape != (pos.shape[0],):
            raise InputError(f"'enabled' must have one flag per microphone ({pos.shape[0]}), got {enabled.shape}",
                             "give one 1/0 flag per microphone")
        if not enabled.any():
            raise InputError("every microphone is disabled", "enable at least one channel")
        emitter = np.asarray(self.emitter_m, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(emitter)):
            raise InputError("the emitter position contains NaN or Inf", "give the emitter's x, y, z in metres")
        live = pos[enabled]
        # an array with no aperture cannot steer (every direction looks alike: confident nonsense);
        # one wider than a room is a layout in the wrong units
        aperture = float(np.max(np.ptp(live, axis=0))) if len(live) > 1 else 0.0
        if len(live) > 1 and aperture < 1e-3:
            raise InputError(f"the enabled microphones span {aperture * 1e3:.3g} mm: the array has no aperture",
                             "give each microphone its own position (x, y, z in metres; a layout CSV in mm)")
        if aperture > 10.0 or np.max(np.abs(pos)) > 100.0 or np.max(np.abs(emitter)) > 100.0:
            raise InputError(f"microphone positions span {aperture:.3g} m: not an in-air array's centimetres",
                             "give positions in metres (a layout CSV in millimetres: x_mm, y_mm, z_mm)")
        pos.setflags(write=False)
        enabled.setflags(write=False)
        emitter.setflags(write=False)
        object.__setattr__(self, "positions_m", pos)
        object.__setattr__(self, "enabled", enabled)
        object.__setattr__(self, "emitter_m", emitter)

    @property
    def n_channels(self) -> int:
        """Number of channels, enabled or not."""
        return self.positions_m.shape[0]

    @property
    def enabled_channels(self) -> np.ndarray:
        """Indices of the enabled channels."""
        return np.flatnonzero(self.enabled)

    @property
    def aperture_m(self) -> float:
        """Largest distance between two enabled microphones."""
        p = self.positions_m[self.enabled]
        d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)
        return float(d.max())

    def with_disabled(self, channels) -> "ArrayGeometry":
        """A copy with the given channels disabled (in addition to those already disabled)."""
        channels = np.atleast_1d(np.asarray(channels, dtype=int))
        if channels.size and (channels.min() < 0 or channels.max() >= self.n_channels):
            raise InputError(
                f"cannot disable channels {channels.tolist()}: valid channels are 0..{self.n_channels - 1}",
                "give channel numbers of this layout",
            )
        enabled = self.enabled.copy()
        enabled[channels] = False
        return ArrayGeometry(self.positions_m, enabled, self.emitter_m, self.name)

    @classmethod
    def from_csv(cls, path, *, name: str | None = None) -> "ArrayGeometry":
        """Read a layout from CSV.

        Two column schemas are understood (lines starting with ``#`` are comments):

        * the vendor's board layout ``channel,col0_mm,col1_mm``: col0 maps to +y, col1 to +z,
          the columns are centred on their means (the vendor's own convention);
        * explicit coordinates ``channel,x_mm,y_mm,z_mm`` (any of the three columns may be
          missing and then reads as 0), taken as they are. A blank cell in a column that is there
          is refused (naming its row and column), as is any cell that is not a number.

        An optional ``enabled`` column (1/0 or true/false) disables microphones.
        """
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as exc:
            raise InputError(f"cannot read layout file: {exc.strerror}",
                             "give a layout CSV (channel,x_mm,y_mm,z_mm) or ertis-v3d1", str(path)) from None
        except UnicodeDecodeError:
            raise InputError("the layout file is not text", "give a layout CSV (channel,x_mm,y_mm,z_mm)",
                             str(path)) from None
        try:
            return cls._parse_csv(text, source=str(path), name=name or str(path))
        except InputError as exc:
            if exc.source is None:
                raise InputError(exc.problem, exc.fix, str(path)) from None
            raise

    @classmethod
    def _parse_csv(cls, text: str, *, source: str, name: str) -> "ArrayGeometry":
        kept = [(k, ln) for k, ln in enumerate(text.splitlines(), start=1)
                if ln.strip() and not ln.lstrip().startswith("#")]
        lines = [ln for _, ln in kept]
        if len(lines) < 2:
            raise InputError("layout CSV has no data rows", "expected a header line and one row per microphone", source)
        reader = csv.DictReader(io.StringIO("\n".join(lines)))
        cols = [c.strip() for c in (reader.fieldnames or [])]
        reader.fieldnames = cols
        if "channel" not in cols:
            raise InputError(f"layout CSV needs a 'channel' column, found {cols}",
                             "the header must be channel,x_mm,y_mm,z_mm or channel,col0_mm,col1_mm", source)
        vendor = {"col0_mm", "col1_mm"} <= set(cols)
        explicit = bool({"x_mm", "y_mm", "z_mm"} & set(cols))
        if not (vendor or explicit):
            raise InputError(
                f"layout CSV columns {cols} are not understood",
                "use channel,col0_mm,col1_mm (vendor board layout) or channel,x_mm,y_mm,z_mm",
                source,
            )
        coords = ("col0_mm", "col1_mm") if vendor else tuple(k for k in ("x_mm", "y_mm", "z_mm") if k in cols)
        rows = []
        for row in reader:
            line = kept[reader.line_num - 1][0]  # the file's own line number (comments and blanks counted)
            ch = _cell(row, "channel", line, source, kind=int)
            vals = {k: _cell(row, k, line, source) for k in coords}
            # a column left out reads as 0; a cell left blank in a column that is there is a mistake
            xyz = (0.0, vals["col0_mm"], vals["col1_mm"]) if vendor else \
                tuple(vals.get(k, 0.0) for k in ("x_mm", "y_mm", "z_mm"))
            en = str(row.get("enabled", "1")).strip().lower() not in ("0", "false", "no")
            rows.append((ch, xyz, en))
        channels = sorted(r[0] for r in rows)
        if channels != list(range(len(rows))):
            raise InputError(
                "layout CSV channels must be 0..M-1, each exactly once",
                f"got {channels[:8]}{'...' if len(channels) > 8 else ''}",
                source,
            )
        rows.sort(key=lambda r: r[0])
        pos = np.array([r[1] for r in rows]) * 1e-3
        if vendor:
            pos[:, 1:] -= pos[:, 1:].mean(axis=0)
        return cls(pos, np.array([r[2] for r in rows]), name=name)

    def to_csv(self, path) -> None:
        """Write the layout as ``channel,x_mm,y_mm,z_mm,enabled``."""
        with open(path, "w", newline="") as fh:
            fh.write("channel,x_mm,y_mm,z_mm,enabled\n")
            for k, (p, en) in enumerate(zip(self.positions_m * 1e3, self.enabled)):
                fh.write(f"{k},{p[0]:.6f},{p[1]:.6f},{p[2]:.6f},{int(en)}\n")


def _cell(row: dict, key: str, line: int, source: str, *, kind=float):
    """One cell of a layout row as a number, or an error naming the line and column."""
    raw = row.get(key)
    text = "" if raw is None else str(raw).strip()
    if not text:
        raise InputError(f"layout CSV line {line}: column {key!r} is blank",
                         "give every microphone its channel number and coordinates in mm (leave out a "
                         "whole column, not a cell, for a coordinate that is 0)", source)
    try:
        return kind(text)
    except ValueError:
        what = "a whole channel number" if kind is int else "a number of mm"
        raise InputError(f"layout CSV line {line}: column {key!r} is {text[:20]!r}, not {what}",
                         "give every microphone its channel number and coordinates in mm", source) from None


def ertis_v3d1() -> ArrayGeometry:
    """The eRTIS v3D1 layout: 32 MEMS microphones, ~67 mm aperture, centred, emitter at the centre.

    Examples
    --------
    >>> g = ertis_v3d1()
    >>> g.n_channels
    32
    """
    return _ertis_v3d1()


@lru_cache(maxsize=1)
def _ertis_v3d1() -> ArrayGeometry:
    # parsed once: every recording without a layout of its own asks for it, and an ArrayGeometry
    # is frozen with read-only arrays, so one instance can be shared
    text = resources.files("echomark.sensor.data").joinpath(_V3D1_RESOURCE).read_text()
    return ArrayGeometry._parse_csv(text, source=_V3D1_RESOURCE, name="ertis-v3d1")


def load_layout(spec: str | None) -> ArrayGeometry:
    """A geometry from a CLI-style spec: ``None`` or ``"ertis-v3d1"`` for the built-in, else a CSV path."""
    if spec is None or spec == "ertis-v3d1":
        return ertis_v3d1()
    return ArrayGeometry.from_csv(spec)
