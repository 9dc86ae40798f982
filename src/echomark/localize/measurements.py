"""What the sensor measures of a mapped landmark from a pose, and a fast stand-in for the detector.

A detection's horizontal range and bearing (sensor frame: x forward, y left) with their 2 x 2
covariance are what the 2D back ends use; its elevation tells a dish from its image in the floor.
A dish is also heard by way of the floor (:data:`PATHS`, :func:`path_range`): the back ends'
association takes each detection as the direct echo or as one of the floor paths. :func:`detections_from_landmarks` turns the detector's
:class:`~echomark.detect.Landmark` list into them; :func:`simulate_detections` draws them from the
map with the detector's measured error model, misses, class confusions and false detections (for
tests with known answers, and to run long paths in seconds; the rendered path goes through the
simulator and the real detector).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..detect import AZIMUTH_SIGMA_DEG, RANGE_SIGMA_M
from ..schema import CLASS_NAMES, EMPTY
from .map import LandmarkMap
from .paths import Trajectory


@dataclass(frozen=True)
class Detection:
    """One landmark detection reduced to the plane: horizontal range (m), bearing (rad, left +),
    its 2 x 2 covariance, the class, its confidence, |turn| (deg, or None), the elevation (rad,
    up +; None where the front end does not measure it) and its sigma, and whether the detector
    flagged it as another detection's ghost (heard by way of the floor, or late)."""

    range_m: float
    bearing_rad: float
    covariance: np.ndarray
    class_name: str
    confidence: float = 1.0
    turn_deg: float | None = None
    elevation_rad: float | None = None
    elevation_sigma_rad: float | None = None
    ghost: bool = False


#: elevation sigmas above this are a 2D front end's guess (it steers in azimuth only), not a measurement
MEASURED_ELEVATION_SIGMA_DEG = 2.0


def detections_from_landmarks(landmarks) -> list[Detection]:
    """The plane part of the detector's landmarks (its ``position_m`` and ``covariance_m2``), with
    their elevation (a 3D front end's) and ghost flag (a localiser that knows the sensor's height
    above the floor uses ghosts as floor-path measurements; one that does not leaves them out)."""
    out = []
    for lm in landmarks:
        if lm.position_m is None:
            continue
        x, y, z = (float(v) for v in lm.position_m)
        r = float(np.hypot(x, y))
        if r < 1e-6:
            continue
        b = float(np.arctan2(y, x))
        cov = np.asarray(lm.covariance_m2, dtype=np.float64)
        # (x, y) -> (r, b): J = [[x/r, y/r], [-y/r^2, x/r^2]]
        J = np.array([[x / r, y / r], [-y / r**2, x / r**2]])
        el = float(np.arctan2(z, r))
        up = np.array([-np.sin(el) * x / r, -np.sin(el) * y / r, np.cos(el)])  # the elevation's tangent
        el_sigma = float(np.sqrt(max(up @ cov @ up, 0.0))) / float(np.hypot(r, z))
        measured = el_sigma <= np.deg2rad(MEASURED_ELEVATION_SIGMA_DEG)
        # |turn|: the association compares magnitudes (a signed model's sign is not trusted either)
        turn = None if lm.orientation_deg is None else abs(float(lm.orientation_deg))
        out.append(Detection(r, b, J @ cov[:2, :2] @ J.T, lm.class_name, lm.confidence, turn,
                             el if measured else None, el_sigma if measured else None, bool(getattr(lm, "ghost", False))))
    return out


#: The ways a dish's echo reaches a level sensor above a floor (image method, the floor a mirror):
#: ``direct``; ``floor``: emitter -> floor -> dish -> microphones, arriving from the dish at half
#: the sum of the dish's and its floor image's distance; ``floor-image``: emitter -> dish -> floor
#: -> microphones, at that range from the image's direction; ``image``: by the floor both ways, from
#: the image at the image's distance.
PATHS = ("direct", "floor", "floor-image", "image")


def path_range(horizontal_m, path: str, *, dish_height_m: float, sensor_height_m: float):
    """The horizontal range at which the detector places a dish ``horizontal_m`` away when its
    echo comes by ``path``, and that echo's elevation (rad).

    The detector turns the echo's range (half the path's length) and direction into a position,
    so a path of length ``r + r_image`` from the dish's direction lands at
    ``D (r + r_image) / (2 r)``, where ``D`` is the horizontal distance, ``r`` the dish's distance
    and ``r_image`` its floor image's. Heights are above the floor (metres).

    >>> d, el = path_range(3.0, "floor", dish_height_m=0.8, sensor_height_m=0.5)
    >>> round(float(d), 3), round(float(np.rad2deg(el)), 2)
    (3.127, 5.71)
    >>> [round(float(path_range(3.0, p, dish_height_m=0.8, sensor_height_m=0.5)[0]), 3) for p in PATHS]
    [3.0, 3.127, 2.883, 3.0]
    """
    d = np.asarray(horizontal_m, dtype=np.float64)
    above, below = dish_height_m - sensor_height_m, dish_height_m + sensor_height_m
    r, r_image = np.hypot(d, above), np.hypot(d, below)
    if path == "direct":
        return d, np.arctan2(above, d)
    if path == "floor":
        return d * (r + r_image) / (2 * r), np.arctan2(above, d)
    if path == "floor-image":
        return d * (r + r_image) / (2 * r_image), np.arctan2(-below, d)
    if path == "image":
        return d, np.arctan2(-below, d)
    raise ValueError(f"unknown path {path!r}; one of {PATHS}")


def _path_range_scalar(d: float, path: str, above: float, below: float) -> tuple[float, float]:
    """:func:`path_range` for one horizontal distance in plain floats (``above``, ``below``: the
    dish's height minus and plus the sensor's): the association runs it for every pair of a
    detection and a mapped dish, where numpy's per-call cost is most of the time."""
    if path == "direct":
        return d, math.atan2(above, d)
    if path == "image":
        return d, math.atan2(-below, d)
    r, r_image = math.hypot(d, above), math.hypot(d, below)
    if path == "floor":
        return d * (r + r_image) / (2 * r), math.atan2(above, d)
    if path == "floor-image":
        return d * (r + r_image) / (2 * r_image), math.atan2(-below, d)
    raise ValueError(f"unknown path {path!r}; one of {PATHS}")


def direct_range(measured_m: float, path: str, *, dish_height_m: float, sensor_height_m: float) -> float:
    """The horizontal distance ``D`` whose echo by ``path`` the detector places at ``measured_m``
    (the inverse of :func:`path_range`; the factor ``path_range / D`` varies slowly with ``D``, so
    a fixed-point iteration converges in a few steps).

    >>> heights = dict(dish_height_m=0.8, sensor_height_m=0.5)
    >>> measured = float(path_range(3.0, "floor", **heights)[0])
    >>> round(direct_range(measured, "floor", **heights), 9)
    3.0
    """
    above, below = dish_height_m - sensor_height_m, dish_height_m + sensor_height_m
    d = float(measured_m)
    for _ in range(60):
        got = _path_range_scalar(d, path, above, below)[0]
        step = measured_m * d / got - d
        d += step
        if abs(step) < 1e-12:
            break
    return d


def distances_to_landmarks(world: LandmarkMap, pose, det: Detection) -> np.ndarray:
    """The horizontal distance (m) of every mapped landmark from where ``det`` places its dish
    seen from ``pose`` (x, y, yaw): for scoring against a known true pose."""
    a = pose[2] + det.bearing_rad
    seen = np.array([pose[0] + det.range_m * np.cos(a), pose[1] + det.range_m * np.sin(a)])
    return np.hypot(*(world.positions_m[:, :2] - seen).T)


def wrap_angle(a):
    """Angles (rad) into [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


def predict(pose, position_m) -> tuple[float, float]:
    """Horizontal range and bearing of a world point from a pose (x, y, yaw)."""
    dx, dy = float(position_m[0] - pose[0]), float(position_m[1] - pose[1])
    return math.hypot(dx, dy), math.atan2(dy, dx) - float(pose[2])  # plain floats: the association's inner loop


def turn_deg(pose, position_m, facing_deg) -> float:
    """|turn| of a dish seen from a pose: the angle between its axis and the line to the sensor."""
    to_sensor = math.atan2(float(pose[1] - position_m[1]), float(pose[0] - position_m[0]))
    return abs(math.degrees(wrap_angle(math.radians(facing_deg) - to_sensor)))


def default_confusion(p_correct: float = 0.9) -> np.ndarray:
    """P(reported class | true class) over the ten dishes: ``p_correct`` on the diagonal, the rest
    shared by the neighbours 5 mm either side (the classifier's typical error)."""
    n = EMPTY
    c = np.eye(n) * p_correct
    for k in range(n):
        nb = [j for j in (k - 1, k + 1) if 0 <= j < n]
        for j in nb:
            c[k, j] = (1 - p_correct) / len(nb)
    return c


@dataclass(frozen=True)
class DetectorModel:
    """The fast stand-in's behaviour: what is visible, how often it is found, and its errors."""

    range_m: tuple = (0.5, 5.0)
    bearing_deg: float = 60.0
    max_turn_deg: float = 60.0
    p_detect: float = 0.8
    p_correct_class: float = 0.9
    false_per_measurement: float = 0.02
    range_sigma_m: float = RANGE_SIGMA_M
    bearing_sigma_deg: float = AZIMUTH_SIGMA_DEG
    #: the chance that a found dish is heard only by way of the floor (the ``floor`` path: long
    #: by :func:`path_range`, from the dish's direction), as far dishes often are
    floor_echo_probability: float = 0.0
    sensor_height_m: float = 0.5
    #: a 3D front end's elevation sigma (deg); None: no elevation (a 2D front end)
    elevation_sigma_deg: float | None = None


def simulate_detections(truth: Trajectory, world: LandmarkMap, *, seed: int,
                        model: DetectorModel = DetectorModel()) -> list[list[Detection]]:
    """Detections per pose, drawn from the map as the detector would give them."""
    rng = np.random.default_rng(seed)
    paths = np.random.default_rng([seed, 1])  # floor paths and elevations: the other draws stay as they were
    conf = default_confusion(model.p_correct_class)
    sig = np.diag([model.range_sigma_m**2, np.deg2rad(model.bearing_sigma_deg) ** 2])
    out = []
    for i in range(len(truth)):
        pose = (truth.x[i], truth.y[i], truth.yaw[i])
        seen = []
        for lm in world.landmarks:
            r, b = predict(pose, lm.position_m)
            b = wrap_angle(b)
            turn = turn_deg(pose, lm.position_m, lm.facing_deg)
            if not (model.range_m[0] <= r <= model.range_m[1] and abs(np.rad2deg(b)) <= model.bearing_deg
                    and turn <= model.max_turn_deg) or rng.random() > model.p_detect:
                continue
            k = CLASS_NAMES.index(lm.class_name)
            reported = CLASS_NAMES[int(rng.choice(EMPTY, p=conf[k]))]
            noise = rng.multivariate_normal([0, 0], sig)
            path = "floor" if model.floor_echo_probability and paths.random() < model.floor_echo_probability else "direct"
            rho, el = path_range(r, path, dish_height_m=float(lm.position_m[2]), sensor_height_m=model.sensor_height_m)
            el_sigma = None if model.elevation_sigma_deg is None else float(np.deg2rad(model.elevation_sigma_deg))
            el = None if el_sigma is None else float(el) + float(paths.normal(0, el_sigma))
            seen.append(Detection(float(rho) + noise[0], b + noise[1], sig, reported, 0.9, turn + rng.normal(0, 8.0),
                                  el, el_sigma))
        for _ in range(rng.poisson(model.false_per_measurement)):
            seen.append(Detection(rng.uniform(*model.range_m), np.deg2rad(rng.uniform(-model.bearing_deg, model.bearing_deg)),
                                  sig, CLASS_NAMES[int(rng.integers(EMPTY))], 0.6, float(rng.uniform(0, 60))))
        out.append(seen)
    return out
