"""A localisation run: a path, a map, odometry, detections, a back end, and its errors.

>>> r = run_localization(path="loop", length_m=20.0, seed=1, backend="ekf", progress=False)
>>> r.summary["measurements"], r.summary["wrong_associations"], r.summary["ate_m"] < r.summary["odometry_ate_m"]
(285, 0, True)
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from ..detect import ELEVATION_SIGMA_3D_DEG
from ..errors import InputError
from ..schema import DISH_RADII_MM
from .backend import EkfLocalizer, GtsamLocalizer, GtsamLocalizer3D, LocalizerConfig
from .map import LandmarkMap, MapLandmark
from .measurements import DetectorModel, default_confusion, distances_to_landmarks, simulate_detections
from .metrics import ate, rpe
from .paths import OdometryModel, Trajectory, dead_reckon, robot_path

#: the demo's dishes stand at least this far apart along the path (metres)
MIN_SPACING_M = 1.0
#: the factor graph over planar poses, over 3D poses (``Pose3``, 3D landmarks), and the EKF
BACKENDS = ("gtsam", "gtsam3d", "ekf")


def place_landmarks(truth: Trajectory, n: int, *, seed: int, offset_m: float = 1.5, height_m=0.8) -> LandmarkMap:
    """``n`` dishes beside the path, evenly along it, ``offset_m`` to alternate sides, each facing
    the point of the path 3 m before it (so the robot sees it on the way in); classes assigned so that dishes near each other differ in radius by as much as the ten
    classes allow (neighbouring radii are what the classifier confuses). ``height_m``: every
    dish's centre height, or ``(low, high)`` to draw each one's uniformly (from a stream of its
    own: the dishes' places and classes stay those of the same seed at one height)."""
    d = truth.distance_m
    # closer than 1 m apart the dishes stand in each other's spots and every pose hears dozens
    # (the association's work grows with detections x dishes: tens of ms per measurement)
    most = max(1, int(d[-1] / MIN_SPACING_M + 0.05))  # the last pose falls a few mm short of the length
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= n <= most:
        raise InputError(f"{n!r} dishes along a {d[-1]:.0f} m drive; 1..{most} fit (one per {MIN_SPACING_M:g} m)",
                         "place fewer dishes (--landmarks) or drive farther (--length-m)")
    if isinstance(height_m, (tuple, list)):
        lo, hi = (float(v) for v in height_m)
        if not 0.05 <= lo <= hi <= 20:
            raise InputError(f"landmark heights {height_m!r} are not a range within 0.05..20 m", "e.g. (0.3, 2.0)")
        heights = np.random.default_rng([int(seed), 0x4E16]).uniform(lo, hi, n)
    else:
        heights = np.full(n, float(height_m))
    rng = np.random.default_rng(seed)
    at = (np.arange(n) + 0.5) / n * d[-1]
    marks = []
    for k, s in enumerate(at):
        i = min(int(np.searchsorted(d, s)), len(truth) - 1)
        side = 1 if k % 2 == 0 else -1
        for _ in range(min(len(truth), 200)):  # where the path passes a spot twice, take the other side
            nx, ny = -np.sin(truth.yaw[i]) * side, np.cos(truth.yaw[i]) * side
            spot = (truth.x[i] + offset_m * nx, truth.y[i] + offset_m * ny)
            if all(np.hypot(spot[0] - q[0][0], spot[1] - q[0][1]) > 2.0 for q in marks):
                break
            side = -side
            nx, ny = -np.sin(truth.yaw[i]) * side, np.cos(truth.yaw[i]) * side
            spot = (truth.x[i] + offset_m * nx, truth.y[i] + offset_m * ny)
            if all(np.hypot(spot[0] - q[0][0], spot[1] - q[0][1]) > 2.0 for q in marks):
                break
            i = (i + 7) % len(truth)
        nx, ny = -np.sin(truth.yaw[i]) * side, np.cos(truth.yaw[i]) * side
        p = (truth.x[i] + offset_m * nx + rng.normal(0, 0.1), truth.y[i] + offset_m * ny + rng.normal(0, 0.1), heights[k])
        before = int(np.searchsorted(d, max(s - 3.0, 0.0)))
        facing = float(np.rad2deg(np.arctan2(truth.y[before] - p[1], truth.x[before] - p[0])))
        marks.append((p, facing))
    # greedy: each next dish takes the class farthest (in radius) from the classes within 6 m of it
    classes: list[int] = []
    for k, (p, _) in enumerate(marks):
        near = [classes[j] for j in range(k) if np.hypot(marks[j][0][0] - p[0], marks[j][0][1] - p[1]) < 6.0]
        order = rng.permutation(len(DISH_RADII_MM))
        classes.append(int(max(order, key=lambda c: min([abs(c - q) for q in near] or [99]))))
    return LandmarkMap(tuple(MapLandmark(f"L{k + 1}", f"R{DISH_RADII_MM[c]:.0f}", tuple(float(v) for v in p), f)
                             for k, ((p, f), c) in enumerate(zip(marks, classes))))


#: the factor graphs' bounds: iSAM2's updates grow with the drive (each fix after a stretch of odometry
#: alone relinearises and re-solves the poses back along it, in Python factors), measured on 2 cores:
#: 250 m with 10 dishes (3,551 measurements) 14 s; 1 km with 10 dishes 45 % after 300 s, 7-9 s a
#: measurement; 1 km with 40 dishes 60 s a fix by 6,000 measurements
MAX_GRAPH_MEASUREMENTS = 5000
#: ... and the longest stretch of the drive (m) that passes no dish within :data:`HEARING_M`
MAX_BLIND_M = 20.0
HEARING_M = 5.0


def blind_stretch_m(truth: Trajectory, world: LandmarkMap) -> float:
    """The longest stretch of ``truth`` (metres driven) with no mapped dish within :data:`HEARING_M`."""
    from scipy.spatial import cKDTree

    d = truth.distance_m
    if not len(world):
        return float(d[-1])
    near = cKDTree(world.positions_m[:, :2]).query(truth.xy)[0] <= HEARING_M
    marks = np.r_[0.0, d[near], d[-1]]
    return float(np.diff(marks).max())


def check_graph_bounds(truth: Trajectory, world: LandmarkMap, backend: str) -> None:
    """Refuse (:class:`InputError`) a drive the factor-graph back ends cannot localise in bounded
    time: more than :data:`MAX_GRAPH_MEASUREMENTS` measurements, or a stretch longer than
    :data:`MAX_BLIND_M` with no dish in hearing. The EKF's cost per measurement is constant: it
    takes any drive. For a caller to run before it renders or simulates anything."""
    if backend == "ekf":
        return
    if len(truth) > MAX_GRAPH_MEASUREMENTS:
        raise InputError(f"{len(truth):,} measurements: the factor graph ({backend}) localises at most "
                         f"{MAX_GRAPH_MEASUREMENTS:,} in bounded time (its updates grow with the drive)",
                         "drive less (--length-m; measurements = length / speed * rate + 1), measure less often "
                         "(--rate-hz), or use --backend ekf")
    gap = blind_stretch_m(truth, world)
    if gap > MAX_BLIND_M:
        raise InputError(f"the drive goes {gap:.0f} m without passing within {HEARING_M:g} m of a dish ({len(world)} "
                         f"along {truth.distance_m[-1]:.0f} m): the factor graph ({backend}) takes at most "
                         f"{MAX_BLIND_M:g} m of odometry alone in bounded time",
                         "place more dishes (--landmarks, one per 25 m or closer), drive less (--length-m), "
                         "or use --backend ekf")


@dataclass
class LocalizationResult:
    truth: Trajectory
    odometry: Trajectory
    estimate: np.ndarray  # (n, 3) filtered (EKF) or smoothed (iSAM2) poses
    world: LandmarkMap
    associations: list = field(default_factory=list)  # per measurement: [(detection, landmark), ...]
    summary: dict = field(default_factory=dict)


def localize_sequence(world: LandmarkMap, start, start_cov, increments, detections, *, backend: str = "gtsam",
                      config: LocalizerConfig = LocalizerConfig(), progress: bool = True):
    """Run a back end over measurements: ``increments`` (n - 1, 3) of odometry between them and
    ``detections`` (n lists). Returns (estimate (n, 3), filtered poses, associations per
    measurement, back-end ms per measurement, the localiser)."""
    if backend not in BACKENDS:
        raise InputError(f"unknown back end {backend!r}", f"use one of {', '.join(BACKENDS)}")
    cls = {"gtsam": GtsamLocalizer, "gtsam3d": GtsamLocalizer3D, "ekf": EkfLocalizer}[backend]
    loc = cls(world, start, start_cov, confusion=default_confusion(), config=config)
    filtered, pairs_all = [], []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(detections), unit="meas", desc=f"localize ({backend})")
    t0 = time.perf_counter()
    last_fix = 0  # the last measurement with an association
    for i in range(len(detections)):
        try:
            pose, pairs = loc.step(None if i == 0 else increments[i - 1], detections[i])
        except RuntimeError as exc:  # GTSAM: the linear system is (nearly) singular
            if "ndeterminate" not in str(exc):
                raise
            if bar:
                bar.close()
            travelled = float(np.hypot(*np.asarray(increments[last_fix:i], float)[:, :2].T).sum()) if i else 0.0
            sd = float(np.sqrt(max(np.trace(np.asarray(loc.cov)[:2, :2]), 0.0)))
            raise InputError(f"the pose at measurement {i} cannot be estimated: the factor graph became singular "
                             f"after {travelled:.0f} m of odometry without a landmark association (the pose "
                             f"uncertain by {sd:.0f} m)",
                             "place the dishes closer along the drive, a few tens of metres apart at most (the "
                             "demo: more --landmarks or a shorter --length-m), or use --backend ekf") from None
        filtered.append(pose)
        pairs_all.append(pairs)
        if pairs:
            last_fix = i
        if bar:
            bar.update()
    ms = 1e3 * (time.perf_counter() - t0) / max(len(detections), 1)
    if bar:
        bar.close()
    est = loc.trajectory() if hasattr(loc, "trajectory") else np.array(filtered)
    return np.asarray(est), filtered, pairs_all, ms, loc


def path_counts(pairs_all) -> dict:
    """``floor_associations``: the associations whose detection was most probably heard by way of
    the floor (0 when the localiser does not know the sensor's height)."""
    return dict(floor_associations=int(sum(m.path != "direct" for pairs in pairs_all for m in pairs)))


def wrong_associations(pairs_all, truth_poses, world: LandmarkMap, *, tolerance_m: float = 0.5) -> int:
    """Associations whose measurement (the detection, a floor path's range taken back to the
    dish's), placed from the true pose, lies nearer another mapped dish (or farther than
    ``tolerance_m`` from its own)."""
    wrong = 0
    for pose, pairs in zip(truth_poses, pairs_all):
        for m in pairs:
            dist = distances_to_landmarks(world, pose, m.measured)
            wrong += int(np.argmin(dist) != m.landmark or dist[m.landmark] > tolerance_m)
    return wrong


def run_localization(*, path: str = "figure8", length_m: float = 89.0, speed_m_s: float = 0.5, rate_hz: float = 7.1,
                     n_landmarks: int = 10, seed: int = 0, backend: str = "gtsam", detections=None,
                     odometry: OdometryModel = OdometryModel(), detector_model: DetectorModel = DetectorModel(),
                     config: LocalizerConfig = LocalizerConfig(), world: LandmarkMap | None = None,
                     progress: bool = True) -> LocalizationResult:
    """Drive ``path``, localise against the map, and score it.

    ``detections``: per pose, a list of :class:`~echomark.localize.measurements.Detection` (e.g.
    from rendered measurements and the detector); default drawn by :func:`simulate_detections`.
    The start pose is known to 5 cm and 2 deg.
    """
    if backend not in BACKENDS:
        raise InputError(f"unknown back end {backend!r}", f"use one of {', '.join(BACKENDS)}")
    truth = robot_path(path, length_m=length_m, speed_m_s=speed_m_s, rate_hz=rate_hz)
    world = world or place_landmarks(truth, n_landmarks, seed=seed)
    check_graph_bounds(truth, world, backend)
    inc = odometry.increments(truth, seed=seed + 1)
    start = (truth.x[0], truth.y[0], truth.yaw[0])
    odo = dead_reckon(inc, start)
    if detections is None:
        if backend == "gtsam3d" and detector_model.elevation_sigma_deg is None:
            # the 3D back end is for a 3D front end: the stand-in measures elevations as it does
            detector_model = replace(detector_model, elevation_sigma_deg=ELEVATION_SIGMA_3D_DEG)
        detections = simulate_detections(truth, world, seed=seed + 2, model=detector_model)
    if len(detections) != len(truth):
        raise InputError(f"{len(detections)} measurements for {len(truth)} poses", "give one detection list per pose")
    start_cov = np.diag([0.05**2, 0.05**2, np.deg2rad(2.0) ** 2])
    est, filtered, pairs_all, ms, loc = localize_sequence(world, start, start_cov, inc, detections, backend=backend,
                                                          config=config, progress=progress)
    truth_poses = np.stack([truth.x, truth.y, truth.yaw], 1)
    summary = dict(path=path, backend=backend, seed=seed, path_m=float(truth.distance_m[-1]), measurements=len(truth),
                   landmarks=len(world), detections=int(sum(len(d) for d in detections)),
                   associations=int(sum(len(p) for p in pairs_all)),
                   wrong_associations=wrong_associations(pairs_all, truth_poses, world),
                   ate_m=ate(est[:, :2], truth.xy), ate_aligned_m=ate(est[:, :2], truth.xy, align=True),
                   odometry_ate_m=ate(odo.xy, truth.xy), odometry_ate_aligned_m=ate(odo.xy, truth.xy, align=True),
                   rpe_m=rpe(est, truth_poses),
                   filtered_ate_m=ate(np.array(filtered)[:, :2], truth.xy), ms_per_measurement=ms,
                   reacquired=int(getattr(loc, "reacquired", 0)), widened=int(getattr(loc, "widened", 0)),
                   **path_counts(pairs_all))
    summary.update(attitude_summary(loc))
    summary["warnings"] = [w for w in (reach_warning(world, odo.xy), association_warning(summary)) if w]
    return LocalizationResult(truth, odo, est, world, pairs_all, summary)


def attitude_summary(loc) -> dict:
    """A 3D back end's estimate of the sensor's height (m, median) and its roll and pitch (deg,
    medians; the floor's slope as the robot rode it): nothing for a planar back end, None where no
    detection had a measured elevation (a 2D front end: the height is unobserved)."""
    if not hasattr(loc, "trajectory3d"):
        return {}
    if not loc.factors_3d:
        return dict(sensor_height_estimate_m=None, roll_estimate_deg=None, pitch_estimate_deg=None)
    t3 = loc.trajectory3d()
    return dict(sensor_height_estimate_m=float(np.median(t3[:, 2])), roll_estimate_deg=float(np.rad2deg(np.median(t3[:, 3]))),
                pitch_estimate_deg=float(np.rad2deg(np.median(t3[:, 4]))))


def plot_localization(result: LocalizationResult, path, *, walls=()) -> None:
    """Floor plan: landmarks, the true path, odometry and the estimate; ``walls``: segments
    ``((x0, y0), (x1, y1))`` in the map frame to draw (a building's partitions, see
    :func:`~echomark.localize.rendered.partition_segments`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 6))
    t, o, e, s = result.truth, result.odometry, result.estimate, result.summary

    def ate_label(key, fmt):
        return "" if s.get(key) is None else f" (ATE {s[key]:{fmt}} m)"

    for k, (a, b) in enumerate(walls):
        ax.plot([a[0], b[0]], [a[1], b[1]], "-", color="0.45", lw=3, label="partitions" if k == 0 else None)
    if t is not None:
        ax.plot(t.x, t.y, "k-", lw=1.5, label="truth")
    ax.plot(o.x, o.y, "-", color="tab:orange", lw=1, label="odometry" + ate_label("odometry_ate_m", ".2f"))
    ax.plot(e[:, 0], e[:, 1], "-", color="tab:blue", lw=1, label="estimate" + ate_label("ate_m", ".3f"))
    for lm in result.world.landmarks:
        ax.plot(lm.position_m[0], lm.position_m[1], "s", color="tab:green")
        ax.annotate(lm.class_name, lm.position_m[:2], fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{s['path']}, {s['path_m']:.0f} m, {s['measurements']} measurements, {s['backend']}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


#: a drive that never comes this near (m) any mapped dish cannot see one (the sensor hears to ~5 m)
REACH_M = 15.0
#: fewer associations than this share of the detections is worth a warning (a few dozen detections on)
FEW_ASSOCIATIONS = 0.05


def reach_warning(world: LandmarkMap, xy, *, what: str = "the drive") -> str | None:
    """A warning when the positions ``xy`` (n, 2; the odometry placed at the start) never come
    within :data:`REACH_M` of a mapped dish, else None."""
    from scipy.spatial import cKDTree

    xy = np.asarray(xy, float).reshape(-1, 2)
    if not len(xy) or not len(world):
        return None
    d, _ = cKDTree(world.positions_m[:, :2]).query(xy)
    if float(d.min()) <= REACH_M:
        return None
    return (f"{what} never comes within {REACH_M:g} m of a mapped dish (nearest {float(d.min()):.0f} m): the map, "
            "the start (--start) or the odometry's frame is probably wrong (give the first measurement's pose in "
            "the map's frame)")


def association_warning(summary: dict) -> str | None:
    """A warning when a run associated none or very few of its detections, else None."""
    n_det, n_ass = summary.get("detections", 0), summary.get("associations", 0)
    if n_ass == 0:
        why = "no detection at all" if n_det == 0 else f"none of its {n_det} detections"
        return (f"no association in {summary.get('measurements', 0)} measurements ({why}): the estimate is "
                "odometry alone (check the map, the start and the recordings)")
    if n_det >= 20 and n_ass < FEW_ASSOCIATIONS * n_det:
        return (f"only {n_ass} of {n_det} detections associated with a mapped dish: the map, the start or the "
                "odometry's units may be wrong (check them)")
    return None
