"""The landmark map: which dish stands where, facing which way (JSON in and out).

A map is a list of landmarks in the world frame (metres, z up; yaw counter-clockwise from +x):

.. code-block:: json

    {"landmarks": [{"id": "L1", "class_name": "R30", "position_m": [2.0, 1.5, 0.8], "facing_deg": 180.0}]}

``facing_deg`` is the yaw of the dish's axis (the direction its bowl opens toward).

>>> m = LandmarkMap.from_dict({"landmarks": [{"id": "a", "class_name": "R30", "position_m": [1, 2, 0.5],
...                                          "facing_deg": 90}]})
>>> m.landmarks[0].position_m, len(m)
((1.0, 2.0, 0.5), 1)
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..schema import CLASS_NAMES, EMPTY


#: how far from the map's origin a landmark may stand (metres): farther is a unit or typing error
MAX_COORDINATE_M = 100_000.0


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def json_number(value, field: str, lo: float, hi: float, source, fix: str) -> float:
    """A number read from JSON as a float within ``lo..hi``, else :class:`InputError` naming
    ``field`` (JSON integers have no size limit: a huge one cannot become a float at all)."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    try:
        x = float(value) if ok else math.nan
    except OverflowError:
        x = math.nan
    if not (math.isfinite(x) and lo <= x <= hi):
        raise InputError(f"{field} must be a number within {lo:g}..{hi:g}, got {_short(value)}", fix, source)
    return x


@dataclass(frozen=True)
class MapLandmark:
    """One mapped dish: an id, its class (``R10`` .. ``R55``), its rim-plane centre and facing."""

    id: str
    class_name: str
    position_m: tuple
    facing_deg: float = 0.0

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class LandmarkMap:
    """The landmarks a robot localises against."""

    landmarks: tuple

    def __len__(self) -> int:
        return len(self.landmarks)

    @property
    def positions_m(self) -> np.ndarray:
        """(n, 3) world positions."""
        return np.array([lm.position_m for lm in self.landmarks], dtype=np.float64).reshape(-1, 3)

    @property
    def class_names(self) -> list[str]:
        return [lm.class_name for lm in self.landmarks]

    def to_dict(self) -> dict:
        return {"landmarks": [lm.to_dict() for lm in self.landmarks]}

    def to_json(self, path) -> Path:
        path = Path(path)
        path.write_text(json.dumps(self.to_dict(), indent=1))
        return path

    @classmethod
    def from_dict(cls, raw, *, source: str | None = None) -> "LandmarkMap":
        example = '{"landmarks": [{"id": "L1", "class_name": "R30", "position_m": [2, 1.5, 0.8], "facing_deg": 180}]}'
        if not isinstance(raw, dict) or not isinstance(raw.get("landmarks"), list) or not raw["landmarks"]:
            raise InputError("a map is an object with a non-empty list \"landmarks\"", f"e.g. {example}", source)
        dishes = CLASS_NAMES[:EMPTY]
        out, seen = [], set()
        for k, item in enumerate(raw["landmarks"]):
            where = f"landmark {k}"
            if not isinstance(item, dict):
                raise InputError(f"{where} is not an object", f"e.g. {example}", source)
            unknown = set(item) - {"id", "class_name", "position_m", "facing_deg"}
            if unknown:
                raise InputError(f"{where} has unknown keys {sorted(unknown)}",
                                 "the keys are id, class_name, position_m, facing_deg", source)
            ident = str(item.get("id", k))
            if ident in seen:
                raise InputError(f"{where}: id {ident!r} is used twice", "give every landmark its own id", source)
            seen.add(ident)
            name = item.get("class_name")
            if name not in dishes:
                raise InputError(f"{where}: class {name!r} is not a dish class", f"use one of {', '.join(dishes)}", source)
            pos = item.get("position_m")
            if not (isinstance(pos, (list, tuple)) and len(pos) in (2, 3)):
                raise InputError(f"{where}: position_m must be [x, y] or [x, y, z] in metres, got {_short(pos)}",
                                 "e.g. \"position_m\": [2.0, 1.5, 0.8]", source)
            xyz = tuple(json_number(v, f"{where}: position_m", -MAX_COORDINATE_M, MAX_COORDINATE_M, source,
                                    'e.g. "position_m": [2.0, 1.5, 0.8]') for v in pos) + ((0.0,) if len(pos) == 2 else ())
            facing = json_number(item.get("facing_deg", 0.0), f"{where}: facing_deg", -360.0, 360.0, source,
                                 'e.g. "facing_deg": 90, in degrees counter-clockwise from +x')
            out.append(MapLandmark(ident, name, xyz, facing))
        return cls(tuple(out))

    @classmethod
    def from_json(cls, path) -> "LandmarkMap":
        from .._json import read_json

        path = Path(path)
        try:
            raw = read_json(path, fix="give a map JSON file like docs/localize.md shows")
        except InputError as exc:
            _name_the_field(path)
            raise InputError(f"cannot read the map ({exc.problem})", exc.fix, exc.source) from None
        return cls.from_dict(raw, source=str(path))


def _name_the_field(path: Path) -> None:
    """Where :func:`~echomark._json.read_json` refused a number (NaN, 1e400, 400 digits), raise the
    map's own error naming the landmark and field that holds it; else return (the refusal stands).

    The file is parsed again with each refused number kept as its text, which the map's checks
    refuse by field (such a number in a field that takes text, an id, leaves the refusal as it was)."""
    from .._json import MAX_ABS_FLOAT, MAX_INT_DIGITS

    def real(token: str):
        v = float(token)
        return v if math.isfinite(v) and abs(v) <= MAX_ABS_FLOAT else token

    def whole(token: str):
        return int(token) if len(token.lstrip("-")) <= MAX_INT_DIGITS else token

    try:
        raw = json.loads(path.read_text(encoding="utf-8-sig"), parse_int=whole, parse_float=real, parse_constant=str)
    except (OSError, ValueError, RecursionError):  # not JSON at all, or nested too deeply: the refusal stands
        return
    LandmarkMap.from_dict(raw, source=str(path))
