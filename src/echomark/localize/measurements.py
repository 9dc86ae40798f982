"""What the sensor measures of a mapped landmark from a pose, and a fast stand-in for the detector.

A detection's horizontal range and bearing (sensor frame: x forward, y left) with their 2 x 2
covariance are what the 2D back ends use. :func:`detections_from_landmarks` turns the detector's
:class:`~echomark.detect.Landmark` list into them; :func:`simulate_detections` draws them from the
map with the detector's measured error model, misses, class confusions and false detections (for
tests with known answers, and to run long paths in seconds; the rendered path goes through the
simulator and the real detector).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..detect import AZIMUTH_SIGMA_DEG, RANGE_SIGMA_M
from ..schema import CLASS_NAMES, EMPTY
from .map import LandmarkMap
from .paths import Trajectory


@dataclass(frozen=True)
class Detection:
    """One landmark detection reduced to the plane: horizontal range (m), bearing (rad, left +),
    its 2 x 2 covariance, the class, its confidence, and |turn| (deg, or None)."""

    range_m: float
    bearing_rad: float
    covariance: np.ndarray
    class_name: str
    confidence: float = 1.0
    turn_deg: float | None = None


def detections_from_landmarks(landmarks) -> list[Detection]:
    """The plane part of the detector's landmarks (its ``position_m`` and ``covariance_m2``)."""
    out = []
    for lm in landmarks:
        if lm.position_m is None or getattr(lm, "ghost", False):
            continue
        x, y = lm.position_m[0], lm.position_m[1]
        r = float(np.hypot(x, y))
        if r < 1e-6:
            continue
        b = float(np.arctan2(y, x))
        cov_xy = np.asarray(lm.covariance_m2, dtype=np.float64)[:2, :2]
        # (x, y) -> (r, b): J = [[x/r, y/r], [-y/r^2, x/r^2]]
        J = np.array([[x / r, y / r], [-y / r**2, x / r**2]])
        # |turn|: the association compares magnitudes (a signed model's sign is not trusted either)
        turn = None if lm.orientation_deg is None else abs(float(lm.orientation_deg))
        out.append(Detection(r, b, J @ cov_xy @ J.T, lm.class_name, lm.confidence, turn))
    return out


def wrap_angle(a):
    """Angles (rad) into [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


def predict(pose, position_m) -> tuple[float, float]:
    """Horizontal range and bearing of a world point from a pose (x, y, yaw)."""
    dx, dy = position_m[0] - pose[0], position_m[1] - pose[1]
    return float(np.hypot(dx, dy)), float(np.arctan2(dy, dx) - pose[2])


def turn_deg(pose, position_m, facing_deg) -> float:
    """|turn| of a dish seen from a pose: the angle between its axis and the line to the sensor."""
    to_sensor = np.arctan2(pose[1] - position_m[1], pose[0] - position_m[0])
    return float(abs(np.rad2deg(wrap_angle(np.deg2rad(facing_deg) - to_sensor))))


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


def simulate_detections(truth: Trajectory, world: LandmarkMap, *, seed: int,
                        model: DetectorModel = DetectorModel()) -> list[list[Detection]]:
    """Detections per pose, drawn from the map as the detector would give them."""
    rng = np.random.default_rng(seed)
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
            seen.append(Detection(r + noise[0], b + noise[1], sig, reported, 0.9, turn + rng.normal(0, 8.0)))
        for _ in range(rng.poisson(model.false_per_measurement)):
            seen.append(Detection(rng.uniform(*model.range_m), np.deg2rad(rng.uniform(-model.bearing_deg, model.bearing_deg)),
                                  sig, CLASS_NAMES[int(rng.integers(EMPTY))], 0.6, float(rng.uniform(0, 60))))
        out.append(seen)
    return out
