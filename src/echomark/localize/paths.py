"""Robot paths (figure-eight, loop, corridor there-and-back) sampled as the sensor fires, and the
odometry a wheeled robot would report along them.

>>> p = robot_path("loop", length_m=20.0, speed_m_s=0.5, rate_hz=5.0)
>>> round(float(p.distance_m[-1]), 1), p.x.size
(20.0, 201)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError

#: how high the simulated robot carries its sensor (the array centre above the floor), metres
DEMO_SENSOR_HEIGHT_M = 0.5

PATHS = ("figure8", "loop", "corridor")
#: the most poses a drive may have (the factor graph takes about 20 ms a measurement at 14,000)
MAX_POSES = 20_000


@dataclass(frozen=True)
class Trajectory:
    """Poses (world frame) at the measurement times: ``t_s``, ``x``, ``y``, ``yaw`` (radians)."""

    t_s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    #: the file it was read from, for messages (None: simulated or computed)
    source: str | None = field(default=None, compare=False)

    def __len__(self) -> int:
        return self.x.size

    @property
    def xy(self) -> np.ndarray:
        return np.stack([self.x, self.y], axis=1)

    @property
    def distance_m(self) -> np.ndarray:
        """Distance travelled at each pose."""
        return np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(self.x), np.diff(self.y)))])


def _curve(kind: str, s: np.ndarray, size_m: float) -> np.ndarray:
    """Unscaled points of a closed (or there-and-back) curve at parameter s in [0, 1]."""
    a = 2 * np.pi * s
    if kind == "figure8":  # lemniscate of Gerono: two lobes through the origin
        return np.stack([size_m * np.sin(a), size_m * np.sin(a) * np.cos(a)], axis=1)
    if kind == "loop":  # a rounded rectangle (superellipse), 2:1
        c, sn = np.cos(a), np.sin(a)
        return np.stack([size_m * np.sign(c) * np.abs(c) ** 0.5, 0.5 * size_m * np.sign(sn) * np.abs(sn) ** 0.5], axis=1)
    if kind == "corridor":  # out along x and straight back (the robot turns on the spot at the far end)
        out = np.minimum(2 * s, 2 - 2 * s)
        return np.stack([size_m * out, np.zeros_like(s)], axis=1)
    raise InputError(f"unknown path {kind!r}", f"use one of {', '.join(PATHS)}")


def robot_path(kind: str = "figure8", *, length_m: float = 89.0, speed_m_s: float = 0.5,
               rate_hz: float = 7.1, origin_m=(0.0, 0.0)) -> Trajectory:
    """Poses every ``1 / rate_hz`` s along a path of ``length_m`` driven at ``speed_m_s``.

    The curve is scaled to the length, resampled at equal distances, and the heading is the
    tangent's. The corridor turns on the spot at its far end (the heading flips over one step).
    """
    for name, v, lo, hi in (("length_m", length_m, 1.0, 10000.0), ("speed_m_s", speed_m_s, 0.01, 10.0),
                            ("rate_hz", rate_hz, 0.1, 100.0)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or not lo <= v <= hi:
            raise InputError(f"{name} must be within {lo:g}..{hi:g}, got {v!r}", f"e.g. {name}=... (see robot_path)")
    s = np.linspace(0.0, 1.0, 20001)
    pts = _curve(kind, s, 1.0)
    seg = np.hypot(*np.diff(pts, axis=0).T)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    pts = pts * (length_m / arc[-1])
    arc = arc * (length_m / arc[-1])
    n = int(np.floor(length_m / speed_m_s * rate_hz + 1e-9)) + 1
    if not 2 <= n <= MAX_POSES:
        raise InputError(f"a drive of {length_m:g} m at {speed_m_s:g} m/s and {rate_hz:g} Hz is {n:,} measurement(s); "
                         f"2..{MAX_POSES:,} can be localised",
                         "change --length-m, --speed-m-s or --rate-hz: measurements = length / speed * rate + 1")
    d = np.linspace(0.0, (n - 1) * speed_m_s / rate_hz, n)
    x = np.interp(d, arc, pts[:, 0]) + origin_m[0]
    y = np.interp(d, arc, pts[:, 1]) + origin_m[1]
    ahead = np.interp(np.minimum(d + 0.05, arc[-1]), arc, pts[:, 0]) + origin_m[0] - x, \
        np.interp(np.minimum(d + 0.05, arc[-1]), arc, pts[:, 1]) + origin_m[1] - y
    yaw = np.arctan2(ahead[1], ahead[0])
    yaw[-1] = yaw[-2]
    return Trajectory(d / speed_m_s, x, y, np.unwrap(yaw))


@dataclass(frozen=True)
class OdometryModel:
    """A wheeled robot's odometry errors.

    scale_error : the distance it reports is (1 + scale_error) times the true one (-0.05: 5 % short)
    rotation_error : its turns are (1 + rotation_error) times the true ones (+0.10: 10 % too much)
    noise_m_per_sqrt_m, noise_rad_per_sqrt_m : random walk per square-root metre travelled
    slip_probability, slip_m : a wheel slip now and then: that step's distance is off by up to ``slip_m``
    """

    scale_error: float = -0.05
    rotation_error: float = 0.10
    noise_m_per_sqrt_m: float = 0.01
    noise_rad_per_sqrt_m: float = 0.005
    slip_probability: float = 0.01
    slip_m: float = 0.03

    def increments(self, truth: Trajectory, *, seed: int) -> np.ndarray:
        """Reported motion between consecutive poses, in the robot's frame: (n - 1, 3) of
        (forward m, left m, turn rad)."""
        rng = np.random.default_rng(seed)
        dx, dy = np.diff(truth.x), np.diff(truth.y)
        c, s = np.cos(truth.yaw[:-1]), np.sin(truth.yaw[:-1])
        fwd, left = c * dx + s * dy, -s * dx + c * dy
        turn = np.diff(truth.yaw)
        step = np.hypot(fwd, left)
        sq = np.sqrt(np.maximum(step, 1e-12))
        fwd = fwd * (1 + self.scale_error) + rng.normal(0, self.noise_m_per_sqrt_m, fwd.size) * sq
        left = left * (1 + self.scale_error) + rng.normal(0, self.noise_m_per_sqrt_m, left.size) * sq * 0.3
        turn = turn * (1 + self.rotation_error) + rng.normal(0, self.noise_rad_per_sqrt_m, turn.size) * sq
        slips = rng.random(fwd.size) < self.slip_probability
        fwd = fwd + slips * rng.uniform(-self.slip_m, self.slip_m, fwd.size)
        return np.stack([fwd, left, turn], axis=1)


def dead_reckon(increments: np.ndarray, start: tuple) -> Trajectory:
    """Poses from a start (x, y, yaw) and robot-frame increments (n - 1, 3); times are indices."""
    x, y, yaw = [start[0]], [start[1]], [start[2]]
    for f, l, t in increments:
        c, s = np.cos(yaw[-1]), np.sin(yaw[-1])
        x.append(x[-1] + c * f - s * l)
        y.append(y[-1] + s * f + c * l)
        yaw.append(yaw[-1] + t)
    n = len(x)
    return Trajectory(np.arange(n, dtype=float), np.array(x), np.array(y), np.array(yaw))


def yaw_unit_warning(traj: Trajectory, *, name: str = "odometry") -> str | None:
    """A warning when a pose log's yaw looks like degrees, else None.

    Radians stay within +-pi (wrapped) or change by small steps (unwrapped); a yaw in degrees
    goes beyond 2 pi *and* turns faster than pi rad/s, or jumps by about 360 where it wraps."""
    yaw = np.asarray(traj.yaw, float)
    if yaw.size < 2 or np.max(np.abs(yaw)) <= 2 * np.pi + 0.1:
        return None
    step = np.abs(np.diff(yaw))
    rate = step / np.maximum(np.diff(np.asarray(traj.t_s, float)), 1e-9)
    if step.max() <= np.pi and np.percentile(rate, 99) <= np.pi:
        return None
    return (f"{name}: yaw_rad reaches {np.max(np.abs(yaw)):.1f} and turns by up to {step.max():.1f} per row "
            f"({np.percentile(rate, 99):.1f} rad/s): it looks like degrees (write radians: yaw_rad = yaw_deg * pi / 180)")


#: faster than this (m/s, between rows) no ground robot drives: the log's positions are in another unit
MAX_GROUND_SPEED_M_S = 5.0


def speed_unit_warning(traj: Trajectory, *, name: str = "odometry") -> str | None:
    """A warning when a pose log's x_m, y_m move implausibly fast for a ground robot (the
    positions are probably millimetres or centimetres), else None.

    Both the log's mean speed (distance over duration) and the median speed of the rows that move
    must exceed :data:`MAX_GROUND_SPEED_M_S`: a log in metres with one jump or one pair of rows
    stamped a millisecond apart passes, and one in millimetres whose robot stands still most of the
    time does not."""
    t = np.asarray(traj.t_s, float)
    if t.size < 2 or t[-1] <= t[0]:
        return None
    step = np.hypot(np.diff(np.asarray(traj.x, float)), np.diff(np.asarray(traj.y, float)))
    dt = np.diff(t)
    moving = (step > 0) & (dt > 0)
    if not moving.any():
        return None
    mean = float(step.sum() / (t[-1] - t[0]))
    median = float(np.median(step[moving] / dt[moving]))
    if min(mean, median) <= MAX_GROUND_SPEED_M_S:
        return None
    # a robot at 0.1..2 m/s logged in millimetres reads 100..2000 "m/s", in centimetres 10..200
    unit, factor = ("millimetres", 1000) if median >= 100 else ("centimetres", 100)
    return (f"{name}: x_m, y_m move at {median:.3g} m/s (median between rows; {mean:.3g} on average), faster than "
            f"any ground robot ({MAX_GROUND_SPEED_M_S:g} m/s): they look like {unit} (write metres: "
            f"x_m = x / {factor}, y_m = y / {factor})")
