"""Steering-direction grids: the 2D azimuth fan and the equal-area frontal hemisphere."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy import sparse
from scipy.spatial import cKDTree

from ..errors import InputError
from ..schema import LABEL_ANGLE_DEG, LABEL_RANGE_M


def unit_vectors(azimuth_deg, elevation_deg) -> np.ndarray:
    """Unit vectors (..., 3) for azimuth (toward +y) and elevation (toward +z), x forward."""
    az = np.deg2rad(np.asarray(azimuth_deg, dtype=np.float64))
    el = np.deg2rad(np.asarray(elevation_deg, dtype=np.float64))
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)


def tangent_basis(unit) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors along increasing azimuth and along increasing elevation at each direction
    (n, 3) -> two (n, 3) arrays; with the direction itself, an orthonormal frame."""
    unit = np.atleast_2d(np.asarray(unit, dtype=np.float64))
    az = np.arctan2(unit[:, 1], unit[:, 0])
    el = np.arcsin(np.clip(unit[:, 2], -1, 1))
    e_az = np.stack([-np.sin(az), np.cos(az), np.zeros_like(az)], axis=1)
    e_el = np.stack([-np.sin(el) * np.cos(az), -np.sin(el) * np.sin(az), np.cos(el)], axis=1)
    return e_az, e_el


def separation_deg(azimuth_a_deg, elevation_a_deg, azimuth_b_deg, elevation_b_deg) -> float:
    """The angle (deg) between two directions."""
    c = unit_vectors(azimuth_a_deg, elevation_a_deg) @ unit_vectors(azimuth_b_deg, elevation_b_deg)
    return float(np.rad2deg(np.arccos(np.clip(c, -1.0, 1.0))))


def same_place(a, b, *, range_m: float = LABEL_RANGE_M, angle_deg: float = LABEL_ANGLE_DEG) -> bool:
    """Whether two positions (anything with ``range_m``, ``azimuth_deg``, ``elevation_deg``, as
    attributes or keys) lie within ``range_m`` and ``angle_deg`` of each other: the dataset's
    labelling rule, also used to match detections to the truth and to merge duplicates."""
    get = lambda o, k: o[k] if isinstance(o, dict) else getattr(o, k)  # noqa: E731
    return (abs(get(a, "range_m") - get(b, "range_m")) <= range_m and
            separation_deg(get(a, "azimuth_deg"), get(a, "elevation_deg"), get(b, "azimuth_deg"),
                           get(b, "elevation_deg")) <= angle_deg)


def angles_of(u) -> tuple[np.ndarray, np.ndarray]:
    """(azimuth_deg, elevation_deg) of vectors (..., 3)."""
    u = np.asarray(u, dtype=np.float64)
    u = u / np.linalg.norm(u, axis=-1, keepdims=True)
    return np.rad2deg(np.arctan2(u[..., 1], u[..., 0])), np.rad2deg(np.arcsin(np.clip(u[..., 2], -1, 1)))


@dataclass(frozen=True)
class Directions:
    """A set of steering directions.

    Attributes
    ----------
    azimuth_deg, elevation_deg : arrays (D,)
    kind : "2d" or "3d"
    spacing_deg : typical angular distance between neighbouring directions
    """

    azimuth_deg: np.ndarray
    elevation_deg: np.ndarray
    kind: str
    spacing_deg: float

    def __len__(self) -> int:
        return self.azimuth_deg.size

    def __getitem__(self, index) -> "Directions":
        """A subset of the directions (same kind and nominal spacing)."""
        return Directions(np.atleast_1d(self.azimuth_deg[index]), np.atleast_1d(self.elevation_deg[index]), self.kind,
                          self.spacing_deg)

    @cached_property
    def unit(self) -> np.ndarray:
        """Unit vectors (D, 3)."""
        return unit_vectors(self.azimuth_deg, self.elevation_deg)

    @cached_property
    def _tree(self) -> cKDTree:
        return cKDTree(self.unit)

    def neighbours(self, radius_deg: float) -> list[np.ndarray]:
        """For each direction, the indices of the directions within ``radius_deg`` (itself included)."""
        chord = 2 * np.sin(np.deg2rad(radius_deg) / 2)
        return [np.asarray(n, dtype=np.intp) for n in self._tree.query_ball_point(self.unit, chord + 1e-12)]

    def gaussian_kernel(self, sigma_deg: float) -> sparse.csr_matrix:
        """Row-normalised sparse Gaussian weights over angular distance (cut at 3 sigma)."""
        if sigma_deg <= 0:
            return sparse.identity(len(self), format="csr", dtype=np.float32)
        pairs = self._tree.query_pairs(2 * np.sin(np.deg2rad(3 * sigma_deg) / 2), output_type="ndarray")
        i = np.concatenate([pairs[:, 0], pairs[:, 1], np.arange(len(self))])
        j = np.concatenate([pairs[:, 1], pairs[:, 0], np.arange(len(self))])
        cosang = np.clip(np.einsum("ij,ij->i", self.unit[i], self.unit[j]), -1, 1)
        ang = np.rad2deg(np.arccos(cosang))
        w = np.exp(-0.5 * (ang / sigma_deg) ** 2)
        k = sparse.csr_matrix((w, (i, j)), shape=(len(self), len(self)))
        k = sparse.diags(1.0 / np.asarray(k.sum(axis=1)).ravel()) @ k
        return k.astype(np.float32).tocsr()


def fan_2d(n: int = 181, *, azimuth_min_deg: float = -90.0, azimuth_max_deg: float = 90.0,
           elevation_deg: float = 0.0) -> Directions:
    """A fan of ``n`` azimuths (both ends included) at one elevation.

    Examples
    --------
    >>> fan_2d(181).azimuth_deg[[0, 90, 180]].tolist()
    [-90.0, 0.0, 90.0]
    """
    if n < 2:
        raise InputError(f"a 2D fan needs at least 2 directions, got {n}",
                         "use --grid 2d:N with N >= 2, e.g. 2d:181 (or 3d:N with N >= 10)")
    az = np.linspace(azimuth_min_deg, azimuth_max_deg, n)
    return Directions(az, np.full(n, float(elevation_deg)), "2d", float(az[1] - az[0]))


def hemisphere_3d(n: int = 1000) -> Directions:
    """``n`` directions covering the frontal hemisphere (x > 0) with equal area each.

    A Fibonacci lattice around the x axis: x is spaced uniformly in (0, 1) (by Archimedes'
    hat-box theorem, equal steps in x enclose equal areas), the angle about x advances by the
    golden angle. Every direction represents 2 pi / n steradians.
    """
    if n < 10:
        raise InputError(f"a 3D grid needs at least 10 directions, got {n}",
                         "use --grid 3d:N with N >= 10, e.g. 3d:1000 (or 2d:N with N >= 2)")
    i = np.arange(n)
    x = (i + 0.5) / n
    psi = i * np.pi * (3.0 - np.sqrt(5.0))
    rho = np.sqrt(1 - x**2)
    u = np.stack([x, rho * np.cos(psi), rho * np.sin(psi)], axis=1)
    az, el = angles_of(u)
    return Directions(az, el, "3d", float(np.rad2deg(np.sqrt(2 * np.pi / n))))


def sector_3d(azimuth_max_deg: float = 70.0, elevation_max_deg: float = 40.0, spacing_deg: float = 2.5) -> Directions:
    """Directions within +/-``azimuth_max_deg`` and +/-``elevation_max_deg``, no two neighbours more
    than ``spacing_deg`` apart: rows of constant elevation ``spacing_deg`` apart, each row's
    azimuths ``spacing_deg / cos(elevation)`` apart (so that they are ``spacing_deg`` apart on the
    sphere), both ends of every row and column included.

    >>> d = sector_3d(70, 40, 2.5)
    >>> d.kind, len(d), float(d.elevation_deg.max()), float(d.azimuth_deg.min())
    ('3d', 1739, 40.0, -70.0)
    """
    if not (0 < azimuth_max_deg < 90 and 0 <= elevation_max_deg < 90 and 0.1 <= spacing_deg <= 30):
        raise InputError(f"sector {azimuth_max_deg} x {elevation_max_deg} deg at {spacing_deg} deg is not a grid",
                         "use --grid sector:AZ:EL:STEP with 0 < AZ < 90, 0 <= EL < 90, 0.1 <= STEP <= 30, e.g. sector:70:40:2.5")
    n_el = int(np.ceil(2 * elevation_max_deg / spacing_deg)) + 1
    rows_el = np.linspace(-elevation_max_deg, elevation_max_deg, n_el) if n_el > 1 else np.zeros(1)
    az, el = [], []
    for e in rows_el:
        step = spacing_deg / np.cos(np.deg2rad(abs(e)))
        n_az = int(np.ceil(2 * azimuth_max_deg / step)) + 1
        row = np.linspace(-azimuth_max_deg, azimuth_max_deg, n_az)
        az.append(row)
        el.append(np.full(n_az, e))
    return Directions(np.concatenate(az), np.concatenate(el), "3d", float(spacing_deg))


#: the most directions a grid may have: 0.05 deg steps for the fan, ~1 deg for the hemisphere
#: (beyond, delay-and-sum alone would take seconds per measurement)
MAX_DIRECTIONS = {"2d": 3601, "3d": 50000}


def parse_grid(spec: str) -> Directions:
    """``"2d:181"``, ``"3d:1000"`` or ``"sector:70:40:2.5"`` -> :class:`Directions`.

    >>> len(parse_grid("3d:500")), len(parse_grid("sector:70:40:5"))
    (500, 459)
    """
    if str(spec).lower().startswith("sector:"):
        try:
            az, el, step = (float(v) for v in str(spec).split(":")[1:])
        except ValueError:
            raise InputError(f"grid {spec!r} is not understood",
                             "use --grid sector:AZ:EL:STEP (degrees), e.g. sector:70:40:2.5") from None
        d = sector_3d(az, el, step)
        if len(d) > MAX_DIRECTIONS["3d"]:
            raise InputError(f"grid {spec!r} has more than {MAX_DIRECTIONS['3d']} directions", "use a larger STEP")
        return d
    try:
        kind, n = str(spec).lower().split(":")
        n = int(n)
    except ValueError:
        raise InputError(f"grid {spec!r} is not understood",
                         "use --grid 2d:N (azimuth fan, e.g. 2d:181), 3d:N (hemisphere, e.g. 3d:1000) or "
                         "sector:AZ:EL:STEP (e.g. sector:70:40:5)") from None
    if kind not in MAX_DIRECTIONS:
        raise InputError(f"grid kind {kind!r} is not understood",
                         "use --grid 2d:N, 3d:N or sector:AZ:EL:STEP, e.g. 2d:181 or sector:70:40:5")
    if n > MAX_DIRECTIONS[kind]:
        raise InputError(f"grid {spec!r} has more than {MAX_DIRECTIONS[kind]} directions",
                         f"use --grid {kind}:N with N <= {MAX_DIRECTIONS[kind]}")
    return fan_2d(n) if kind == "2d" else hemisphere_3d(n)


def _rot_z(deg):
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def _rot_y(deg):
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1.0, 0], [-np.sin(a), 0, np.cos(a)]])


def _rot_x(deg):
    a = np.deg2rad(deg)
    return np.array([[1.0, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def sensor_rotation(yaw_deg, pitch_deg, roll_deg=0.0) -> np.ndarray:
    """Sensor-to-world rotation: yaw about z (toward +y), pitch up (toward +z), then roll about the
    sensor's forward axis (its left side up for positive roll). Here, not in the simulator, so that
    the detector levels its detections (:func:`echomark.detect.floor_ghosts`) without loading it."""
    return _rot_z(yaw_deg) @ _rot_y(-pitch_deg) @ _rot_x(roll_deg)
