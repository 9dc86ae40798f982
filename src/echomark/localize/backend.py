"""Back ends: a factor graph solved incrementally with GTSAM's iSAM2 (optional dependency,
``pip install -e ".[localize]"``), and an EKF baseline; both with the same data association.

The state is the robot's planar pose (x, y, yaw). Odometry increments are between-factors (an
EKF prediction); each associated detection is a bearing-range factor to its mapped landmark
with the detector's covariance and a Huber loss (an EKF update after a chi-square gate).

Data association (:func:`associate`): each detection is compared with every mapped landmark the
classifier could have mistaken it for (the confusion matrix, not the top class alone), by the
Mahalanobis distance of its range and bearing from the prediction under the pose's covariance,
and by its |turn| (either sign of the dish's turn, as one echo cannot tell it). A detection
whose best two candidates are both plausible is left out rather than guessed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from ..dsp.grids import sensor_rotation
from ..errors import InputError
from ..schema import CLASS_NAMES
from .map import LandmarkMap
from .measurements import (PATHS, Detection, _path_range_scalar, default_confusion, direct_range, predict,
                           turn_deg, wrap_angle)


@dataclass(frozen=True)
class LocalizerConfig:
    """Gates, noise and robustness shared by the back ends."""

    gate_chi2: float = 9.21  # 99 % for two degrees of freedom
    min_class_probability: float = 0.02
    ambiguity_margin: float = 4.0  # a second candidate within this cost of the best: ambiguous
    turn_gate_deg: float = 30.0
    odometry_scale_sigma: float = 0.06  # per metre driven (covers a 5 % scale error)
    odometry_rotation_sigma: float = 0.12  # per radian turned (covers a 10 % rotation error)
    odometry_floor: tuple = (0.003, 0.003, 0.002)  # m, m, rad per step
    landmark_sigma_m: float = 0.01
    huber_k: float = 1.345
    measurement_inflation: float = 2.0  # the detector's sigmas times this (clutter, model error)
    #: re-acquisition (GtsamLocalizer): tried when nothing associates and the yaw sd exceeds this
    reacquire_yaw_sd_deg: float = 8.0
    reacquire_iterations: int = 10
    #: after this many measurements in a row whose direct detections none associated, the gate
    #: widens by ``lost_position_sd_m`` and ``lost_yaw_deg`` (:func:`widened_association`): a pose
    #: pulled off by a biased detection, then dead reckoned on a wrong scale estimate, can be
    #: sure of itself and 0.7 m off (measured: rendered corridor, seed 5, a small dish's late echo
    #: taken for it at the start; 40 clean detections of the next dish then fell outside the
    #: gate, ATE 7.1 m)
    lost_after_measurements: int = 10
    lost_position_sd_m: float = 0.5
    lost_yaw_deg: float = 4.0
    #: the sensor's height above the floor (m): with it a detection may be a dish heard by way of
    #: the floor (:data:`~echomark.localize.measurements.PATHS`); without it only direct echoes
    #: are used and the detector's ghosts are left out
    sensor_height_m: float | None = None
    #: the prior that an echo the detector did not flag as a ghost came by the floor: in the
    #: rendered hall about half the associations are (far dishes); with 0.2 a drive where 80 %
    #: are (the stand-in, `DetectorModel(floor_echo_probability=0.8)`) took the mixtures toward
    #: the direct echo and drifted (ATE 0.10-0.14 m against 0.01-0.02 with 0.5)
    floor_path_prior: float = 0.5
    #: the sensor's attitude on the robot (deg; as ``Detector(sensor_pitch_deg=, sensor_roll_deg=)``:
    #: pitch up, roll left side up): the 3D back end turns each detection into the robot's level
    #: frame with it; the planar back ends take the sensor as level
    sensor_pitch_deg: float = 0.0
    sensor_roll_deg: float = 0.0
    floor_path_sigma_m: float = 0.02  # a floor path's range: the floor's and the heights' errors
    elevation_model_sigma_deg: float = 3.5  # floor paths within the range resolution pull it; pitch
    elevation_gate_chi2: float = 6.63  # 99 % for one degree of freedom


def odometry_sigmas(inc, cfg: LocalizerConfig) -> np.ndarray:
    """The odometry's random-walk sigmas (forward m, left m, turn rad) for one increment, once
    its two biases are taken out (both back ends carry the biases as states)."""
    f, l, t = inc
    step = float(np.hypot(f, l))
    return np.array([0.02 * step + cfg.odometry_floor[0], 0.02 * step + cfg.odometry_floor[1],
                     0.01 * abs(t) + 0.01 * step + cfg.odometry_floor[2]])


def compose(pose, inc) -> np.ndarray:
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return np.array([pose[0] + c * inc[0] - s * inc[1], pose[1] + s * inc[0] + c * inc[1], pose[2] + inc[2]])


def measurement_jacobian(pose, position_m) -> np.ndarray:
    dx, dy = position_m[0] - pose[0], position_m[1] - pose[1]
    q = dx * dx + dy * dy
    r = np.sqrt(q)
    return np.array([[-dx / r, -dy / r, 0.0], [dy / q, -dx / q, -1.0]])


@dataclass(frozen=True)
class Match:
    """One association: detection ``detection`` (its index) is mapped landmark ``landmark``, heard
    most probably by ``path`` (:data:`~echomark.localize.measurements.PATHS`); ``measured`` is the
    detection as a direct measurement of it (a floor path's range taken back to the dish's
    horizontal distance; where two paths fit, their moment-matched mixture)."""

    detection: int
    landmark: int
    path: str
    measured: Detection


def _path_priors(det: Detection, config: LocalizerConfig) -> dict[str, float]:
    """The paths a detection may have come by, and their prior probabilities."""
    if config.sensor_height_m is None:
        return {} if det.ghost else {"direct": 1.0}
    floor = {p: 1.0 / (len(PATHS) - 1) for p in PATHS[1:]}
    if det.ghost:  # the detector has heard the same dish another way: not the direct echo
        return floor
    return {"direct": 1.0 - config.floor_path_prior, **{p: v * config.floor_path_prior for p, v in floor.items()}}


_CLASS_INDEX = {name: i for i, name in enumerate(CLASS_NAMES)}


def associate(pose, pose_cov, detections: list[Detection], world: LandmarkMap, *, confusion: np.ndarray,
              config: LocalizerConfig = LocalizerConfig()) -> list[Match]:
    """The detections' mapped landmarks: at most one detection per landmark.

    Each detection is tried against every landmark its class could be (by ``confusion``) and, when
    the sensor's height above the floor is known (``config.sensor_height_m``), by every path of
    :data:`~echomark.localize.measurements.PATHS`: a far dish is often heard only by way of the
    floor, 0.1-0.2 m long, and the detector rightly calls that echo the dish. A path fits when its
    predicted range and bearing pass the chi-square gate and, for a front end that measures
    elevation, its predicted elevation (the dish's or its floor image's) is within the elevation
    gate. A landmark's cost is the negative log of its paths' summed likelihoods.
    """
    # In plain floats, with what depends on the pose alone computed once per landmark: the
    # relocaliser runs this for each of its hypotheses (some 150 a measurement), with a few
    # detections and a dozen landmarks, where numpy's per-call cost on 2 x 2 arrays was most of
    # the time (np.linalg.solve: 60 % of a kidnapped-robot run).
    infl2 = config.measurement_inflation**2
    el_model2 = np.deg2rad(config.elevation_model_sigma_deg) ** 2
    n_dishes = confusion.shape[1]  # "empty" (and anything else outside it) has no landmark to be
    pose_cov = np.asarray(pose_cov, np.float64)
    sensor_h = config.sensor_height_m or 0.0
    lm_class = [_CLASS_INDEX[lm.class_name] for lm in world.landmarks]
    geometry: dict[int, tuple] = {}  # landmark -> horizontal range, bearing, H P H^T (4 floats)
    pairs = []
    for d_i, det in enumerate(detections):
        reported = _CLASS_INDEX.get(det.class_name, n_dishes)
        if reported >= n_dishes:
            continue
        priors = _path_priors(det, config)
        if not priors:
            continue
        (r00, r01), (r10, r11) = (np.asarray(det.covariance, np.float64) * infl2).tolist()
        el_var = None if det.elevation_rad is None or config.sensor_height_m is None else \
            det.elevation_sigma_rad**2 * infl2 + el_model2
        costs = []
        for j, lm in enumerate(world.landmarks):
            p_class = float(confusion[lm_class[j], reported])
            if p_class < config.min_class_probability:
                continue
            if j not in geometry:
                r, b = predict(pose, lm.position_m)
                hph = (0.0, 0.0, 0.0, 0.0)
                if r >= 0.2:
                    H = measurement_jacobian(pose, lm.position_m)
                    hph = tuple((H @ pose_cov @ H.T).ravel().tolist())
                geometry[j] = (r, b, *hph)
            r, b, h00, h01, h10, h11 = geometry[j]
            if r < 0.2:
                continue
            if det.turn_deg is not None and abs(det.turn_deg - turn_deg(pose, lm.position_m, lm.facing_deg)) > \
                    config.turn_gate_deg:
                continue
            s00, s01, s10, s11 = h00 + r00, h01 + r01, h10 + r10, h11 + r11
            nu_b = wrap_angle(det.bearing_rad - b)
            dish_h = float(lm.position_m[2])
            above, below = dish_h - sensor_h, dish_h + sensor_h
            fits = []  # (likelihood weight, path, the dish's horizontal range by that path)
            for path, prior in priors.items():
                if path != "direct" and dish_h <= 0:
                    continue  # a dish on (or under) the floor has no floor path
                rho, el = _path_range_scalar(r, path, above, below)
                a = s00 if path == "direct" else s00 + config.floor_path_sigma_m**2
                det_s = a * s11 - s01 * s10
                nu_r = det.range_m - rho
                d2 = (s11 * nu_r * nu_r - (s01 + s10) * nu_r * nu_b + a * nu_b * nu_b) / det_s
                if d2 > config.gate_chi2:
                    continue
                if el_var is not None:
                    e2 = (det.elevation_rad - el) ** 2 / el_var
                    if e2 > config.elevation_gate_chi2:
                        continue
                    d2 += e2
                range_m = det.range_m if path == "direct" else direct_range(
                    det.range_m, path, dish_height_m=dish_h, sensor_height_m=sensor_h)
                fits.append((prior * math.exp(-0.5 * d2) / math.sqrt(det_s), path, range_m))
            if not fits:
                continue
            total = sum(w for w, _, _ in fits)
            ref = math.sqrt(s00 * s11 - s01 * s10)  # a direct fit with prior 1 costs its d2, as without paths
            cost = -2 * math.log(total * ref) - 2 * math.log(p_class)
            w = np.array([f[0] for f in fits]) / total
            ranges = np.array([f[2] for f in fits])
            by_floor = np.array([f[1] != "direct" for f in fits])
            mean = float(w @ ranges)
            # the mixture's spread, and the floor paths' own range error where they carry weight
            spread = float(w @ (ranges - mean) ** 2) + float(w[by_floor].sum()) * config.floor_path_sigma_m**2
            cov = det.covariance.copy()
            cov[0, 0] += spread / infl2  # the back ends inflate a measurement's covariance by infl2
            measured = replace(det, range_m=mean, covariance=cov)
            costs.append((cost, j, fits[int(np.argmax(w))][1], measured))
        if not costs:
            continue
        costs.sort(key=lambda c: c[0])
        if len(costs) > 1 and costs[1][0] - costs[0][0] < config.ambiguity_margin:
            continue  # two landmarks explain it about equally well: better no factor than a wrong one
        pairs.append((costs[0][0], d_i, *costs[0][1:]))
    used, out = set(), []
    for _, d_i, j, path, measured in sorted(pairs, key=lambda p: p[0]):
        if j not in used:
            used.add(j)
            out.append(Match(d_i, j, path, measured))
    return out


def lost(matches: list, detections: list[Detection], yaw_var: float, config: LocalizerConfig) -> bool:
    """When a back end tries :func:`reacquire`: nothing associates though something was detected,
    and the yaw is uncertain by more than ``reacquire_yaw_sd_deg``."""
    return not matches and bool(detections) and np.sqrt(yaw_var) > np.deg2rad(config.reacquire_yaw_sd_deg)


def associate_direct(pose, pose_cov, detections: list[Detection], world: LandmarkMap, *, confusion: np.ndarray,
                     config: LocalizerConfig = LocalizerConfig()) -> list[Match]:
    """:func:`associate` over the direct detections only (the ghosts, the dishes the detector has
    heard another way, left out), each match's index into ``detections`` itself: for the ways
    back after the pose is lost, where a ghost fits a wrong dish by its floor paths too easily."""
    direct = [k for k, d in enumerate(detections) if not d.ghost]
    found = associate(pose, pose_cov, [detections[k] for k in direct], world, confusion=confusion, config=config)
    return [replace(m, detection=direct[m.detection]) for m in found]


def widened_association(pose, pose_cov, detections: list[Detection], world: LandmarkMap, *, confusion: np.ndarray,
                         config: LocalizerConfig = LocalizerConfig()) -> tuple[list[Match], np.ndarray]:
    """Association for a localiser that has stopped explaining its detections
    (``config.lost_after_measurements``): its direct detections (not the ghosts, as
    :func:`reacquire`) against the pose covariance widened by ``lost_position_sd_m`` and
    ``lost_yaw_deg``, still with the ambiguity test. Returns the matches and the widened covariance."""
    extra = np.diag([config.lost_position_sd_m**2, config.lost_position_sd_m**2, np.deg2rad(config.lost_yaw_deg) ** 2])
    cov = np.asarray(pose_cov, np.float64) + extra
    return associate_direct(pose, cov, detections, world, confusion=confusion, config=config), cov


def _central_jacobians(residual, args, dims, eps: float = 1e-6) -> list[np.ndarray]:
    """Central-difference Jacobians of ``residual(*args)`` with respect to each argument: a GTSAM
    manifold value, moved along its tangent space by ``retract``, or a numpy vector; ``dims``
    their tangent sizes. For the Python factors no stock GTSAM factor provides (see their
    docstrings)."""
    out = []
    for i, (a, n) in enumerate(zip(args, dims)):
        cols = []
        for d in range(n):
            dv = np.zeros(n)
            dv[d] = eps
            plus, minus = list(args), list(args)
            if isinstance(a, np.ndarray):
                plus[i], minus[i] = a + dv, a - dv
            else:
                plus[i], minus[i] = a.retract(dv), a.retract(-dv)
            cols.append((residual(*plus) - residual(*minus)) / (2 * eps))
        out.append(np.stack(cols, axis=1))
    return out


class _Unexplained:
    """Counts the measurements in a row with direct detections of a dish class and no association."""

    def __init__(self):
        self.run = 0

    def update(self, matches: list, detections: list[Detection]) -> None:
        if matches:
            self.run = 0
        elif any(not d.ghost and d.class_name in CLASS_NAMES for d in detections):
            self.run += 1


def reacquire(world: LandmarkMap, start_pose, increments, detections: list[Detection], *, scale_bias: float,
              confusion: np.ndarray, config: LocalizerConfig = LocalizerConfig()):
    """Association after a large unobserved turn error: ``(match, pose, its covariance, turn scale
    error)`` for one detection, or None.

    Since the last landmark fix (``start_pose``, then ``increments``) the pose's uncertainty is
    dominated by one unknown, the turn scale error (a 180 deg turn on the spot, 10 % off, is 18
    deg), and the poses it makes lie on a curve the linearised covariance cannot hold. So the
    drive is dead reckoned again for turn scales across +/-3 sigma of their prior, and a
    detection is associated when exactly one mapped landmark explains it for some turn scale;
    the pose and turn scale that explain it best come with it.
    """
    cfg = config
    travelled = float(sum(np.hypot(f, l) for f, l, _ in increments))
    pos_var = (0.05 + cfg.odometry_scale_sigma * 0.5 * travelled) ** 2
    cov = np.diag([pos_var, pos_var, np.deg2rad(2.0) ** 2])
    best: dict[tuple[int, int], tuple] = {}  # (detection, landmark) -> (d2, match, pose, turn scale)
    for k in np.linspace(-3 * cfg.odometry_rotation_sigma, 3 * cfg.odometry_rotation_sigma, 49):
        pose = np.asarray(start_pose, np.float64).copy()
        for f, l, t in increments:
            pose = compose(pose, (f / (1 + scale_bias), l / (1 + scale_bias), t / (1 + k)))
        # from the direct detections only, as the relocaliser seeds (measured: rendered corridor,
        # seed 3, after the end turn a ghost R10 that was an R35 by the floor fixed the pose 1.5 m
        # and 40 deg off, and the drive never recovered: ATE 12.6 m)
        for m in associate_direct(pose, cov, detections, world, confusion=confusion,
                                  config=replace(cfg, ambiguity_margin=0.0)):
            det, lm = m.measured, world.landmarks[m.landmark]
            r, b = predict(pose, lm.position_m)
            nu = np.array([det.range_m - r, wrap_angle(det.bearing_rad - b)])
            H = measurement_jacobian(pose, lm.position_m)
            d2 = float(nu @ np.linalg.solve(H @ cov @ H.T + det.covariance * cfg.measurement_inflation**2, nu))
            key = (m.detection, m.landmark)
            if key not in best or d2 < best[key][0]:
                best[key] = (d2, m, pose, float(k))
    out = []
    for d_i in sorted({d for d, _ in best}):
        options = sorted((v[0], j) for (d, j), v in best.items() if d == d_i)
        if len(options) == 1 or options[1][0] - options[0][0] > cfg.ambiguity_margin:
            out.append(best[(d_i, options[0][1])])
    if not out:
        return None
    _, m, pose, k = min(out, key=lambda o: o[0])
    return m, pose, cov, k


class EkfLocalizer:
    """Extended Kalman filter over (x, y, yaw) and the odometry's two biases, with the mapped
    landmarks known.

    Odometry errors are mostly systematic (a wheel radius off by a few per cent, a turn rate off
    by ten): treated as white noise they would leave the filter sure of a pose that has drifted
    out of every gate. So the state carries the distance scale ``s`` and the turn scale ``k``
    (reported = true x (1 + bias)), with priors of ``odometry_scale_sigma`` and
    ``odometry_rotation_sigma``, and the landmarks estimate them. When nothing associates and the
    yaw is uncertain, :func:`reacquire` re-tries the turn scale since the last fix, as the factor
    graph does, and the filter restarts from what explains the detection.
    """

    name = "ekf"

    def __init__(self, world: LandmarkMap, start, start_cov, *, confusion=None, config: LocalizerConfig = LocalizerConfig(),
                 reacquire: bool = True):
        self.world, self.config, self.reacquires = world, config, reacquire
        self.confusion = default_confusion() if confusion is None else np.asarray(confusion)
        self.x = np.concatenate([np.asarray(start, np.float64), [0.0, 0.0]])
        self.P = np.zeros((5, 5))
        self.P[:3, :3] = np.asarray(start_cov, np.float64)
        self.P[3, 3], self.P[4, 4] = config.odometry_scale_sigma**2, config.odometry_rotation_sigma**2
        self._increments: list = []
        self._fix = (0, self.x[:3].copy())  # the last pose a landmark fixed: (index, pose)
        self.reacquired = 0
        self.widened = 0  # associations made through the widened gate
        self._unexplained = _Unexplained()

    def step(self, increment, detections: list[Detection]) -> tuple[np.ndarray, list[Match]]:
        cfg = self.config
        if increment is not None:
            self._increments.append(np.asarray(increment, np.float64))
            fm, lm_, tm = increment
            s, k = self.x[3], self.x[4]
            f, l, t = fm / (1 + s), lm_ / (1 + s), tm / (1 + k)
            c, sn = np.cos(self.x[2]), np.sin(self.x[2])
            F = np.eye(5)
            F[0, 2], F[1, 2] = -sn * f - c * l, c * f - sn * l
            # d(position)/ds through f and l; d(yaw)/dk through t
            F[0, 3] = -(c * f - sn * l) / (1 + s)
            F[1, 3] = -(sn * f + c * l) / (1 + s)
            F[2, 4] = -t / (1 + k)
            G = np.zeros((5, 3))
            G[:3, :3] = np.array([[c, -sn, 0], [sn, c, 0], [0, 0, 1.0]])
            white = np.diag(odometry_sigmas((f, l, t), cfg) ** 2)
            self.x[:3] = compose(self.x[:3], (f, l, t))
            self.P = F @ self.P @ F.T + G @ white @ G.T
        pose, P3 = self.x[:3], self.P[:3, :3]
        matches = associate(pose, P3, detections, self.world, confusion=self.confusion, config=cfg)
        if self.reacquires and lost(matches, detections, self.P[2, 2], cfg):
            start_i, start_pose = self._fix
            found = reacquire(self.world, start_pose, self._increments[start_i:], detections,
                              scale_bias=float(self.x[3]), confusion=self.confusion, config=cfg)
            if found is not None:
                # the filter restarts from the pose and turn scale that explain the detection
                m, pose, cov, k = found
                self.x[:3], self.x[4] = pose, k
                self.P[:3, :] = self.P[:, :3] = 0.0
                self.P[:3, :3] = cov
                self.P[4, 4] = (6 * cfg.odometry_rotation_sigma / 48) ** 2  # the turn scales' grid step
                matches = [m]
                self.reacquired += 1
        if not matches and self._unexplained.run >= cfg.lost_after_measurements:
            matches, cov = widened_association(self.x[:3], self.P[:3, :3], detections, self.world,
                                               confusion=self.confusion, config=cfg)
            if matches:  # the filter was surer than it had reason to be: it takes the widened covariance
                self.P[:3, :3] = cov
                self.widened += len(matches)
        self._unexplained.update(matches, detections)
        for m in matches:
            det, lm = m.measured, self.world.landmarks[m.landmark]
            r, b = predict(self.x[:3], lm.position_m)
            nu = np.array([det.range_m - r, wrap_angle(det.bearing_rad - b)])
            H = np.zeros((2, 5))
            H[:, :3] = measurement_jacobian(self.x[:3], lm.position_m)
            S = H @ self.P @ H.T + det.covariance * cfg.measurement_inflation**2
            K = self.P @ H.T @ np.linalg.inv(S)
            self.x = self.x + K @ nu
            self.P = (np.eye(5) - K @ H) @ self.P
        if matches:
            self._fix = (len(self._increments), self.x[:3].copy())
        return self.x[:3].copy(), matches

    @property
    def biases(self) -> tuple[float, float]:
        """The estimated odometry distance and turn scale errors."""
        return float(self.x[3]), float(self.x[4])


class GtsamLocalizer:
    """iSAM2 over the pose graph: odometry factors, robust bearing-range factors to the mapped
    landmarks (each a variable with a tight prior at its mapped position), and, as in the EKF,
    the odometry's distance and turn scale errors as variables.

    The biases are a chain of variables ``b_i`` (a random walk, nearly constant), and each
    odometry factor between ``x_{i-1}`` and ``x_i`` corrects its increment by ``b_{i-1}``
    (a Python ``CustomFactor``, with numerical Jacobians: no stock GTSAM factor scales an odometry
    increment by an estimated factor). A chain rather than one shared bias variable keeps
    iSAM2's updates local: every odometry factor would otherwise hang on one variable.
    """

    name = "gtsam"
    _pose_dim = 3  # the pose's tangent size (Pose2)

    def __init__(self, world: LandmarkMap, start, start_cov, *, confusion=None, config: LocalizerConfig = LocalizerConfig()):
        try:
            import gtsam
        except ImportError:
            raise InputError("the factor-graph back end needs GTSAM", "pip install -e \".[localize]\" (or gtsam), "
                             "or use the EKF back end (--backend ekf)") from None
        self.gtsam, self.world, self.config = gtsam, world, config
        self.confusion = default_confusion() if confusion is None else np.asarray(confusion)
        self.isam = gtsam.ISAM2(gtsam.ISAM2Params())
        self.i = 0
        self.pose = np.asarray(start, np.float64).copy()
        self.cov = np.asarray(start_cov, np.float64).copy()
        self.bias = np.zeros(2)
        self._landmarks_in: set = set()
        self._increments: list = []
        self._fix = (0, self.pose.copy())  # the last pose a landmark fixed: (index, pose)
        self.reacquired = 0
        self.widened = 0  # associations made through the widened gate
        self._unexplained = _Unexplained()
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        X, B = gtsam.symbol("x", 0), gtsam.symbol("b", 0)
        self._start_prior(graph, values, X)
        graph.add(gtsam.PriorFactorVector(B, np.zeros(2), gtsam.noiseModel.Diagonal.Sigmas(
            np.array([config.odometry_scale_sigma, config.odometry_rotation_sigma]))))
        values.insert(B, np.zeros(2))
        self.isam.update(graph, values)

    def _start_prior(self, graph, values, X) -> None:
        g = self.gtsam
        graph.add(g.PriorFactorPose2(X, g.Pose2(*self.pose), g.noiseModel.Gaussian.Covariance(self.cov)))
        values.insert(X, g.Pose2(*self.pose))

    def _pose_value(self, pose):
        """The graph's value for a planar pose guess (x, y, yaw)."""
        return self.gtsam.Pose2(*pose)

    def _measurement_factor(self, X, L, m: Match):
        g, cfg = self.gtsam, self.config
        det = m.measured
        cov_br = (det.covariance * cfg.measurement_inflation**2)[::-1, ::-1]  # (bearing, range) order
        noise = g.noiseModel.Robust.Create(g.noiseModel.mEstimator.Huber.Create(cfg.huber_k),
                                           g.noiseModel.Gaussian.Covariance(cov_br))
        return g.BearingRangeFactor2D(X, L, g.Rot2.fromAngle(det.bearing_rad), det.range_m, noise)

    def _odometry_noise(self, increment):
        return self.gtsam.noiseModel.Diagonal.Sigmas(odometry_sigmas(increment, self.config))

    def _corrected_increment(self, f: float, l: float, t: float):
        """The odometry increment with the biases taken out, as the graph's pose type."""
        return self.gtsam.Pose2(f, l, t)

    def _pose_at(self, values, key):
        return values.atPose2(key)

    def _odometry_factor(self, k0, k1, kb, increment, noise):
        g = self.gtsam
        f, l, t = (float(v) for v in increment)
        dim = self._pose_dim

        def residual(p0, p1, b):
            corrected = self._corrected_increment(f / (1 + b[0]), l / (1 + b[0]), t / (1 + b[1]))
            return type(corrected).Logmap(corrected.between(p0.between(p1)))

        def error(this, values, H):
            p0, p1, b = self._pose_at(values, k0), self._pose_at(values, k1), values.atVector(kb)
            if H is not None:
                H[0], H[1], H[2] = _central_jacobians(residual, (p0, p1, b), (dim, dim, 2))
            return residual(p0, p1, b)

        return g.CustomFactor(noise, [k0, k1, kb], error)

    def _landmark(self, j, graph, values):
        g = self.gtsam
        L = g.symbol("l", j)
        if j not in self._landmarks_in:
            p = g.Point2(*self.world.landmarks[j].position_m[:2])
            graph.add(g.PriorFactorPoint2(L, p, g.noiseModel.Isotropic.Sigma(2, self.config.landmark_sigma_m)))
            values.insert(L, p)
            self._landmarks_in.add(j)
        return L

    def step(self, increment, detections: list[Detection]) -> tuple[np.ndarray, list[Match]]:
        g, cfg = self.gtsam, self.config
        if increment is not None:
            prev, prev_b, self.i = g.symbol("x", self.i), g.symbol("b", self.i), self.i + 1
            X, B = g.symbol("x", self.i), g.symbol("b", self.i)
            graph, values = g.NonlinearFactorGraph(), g.Values()
            f, l, t = increment
            graph.add(self._odometry_factor(prev, X, prev_b, increment, self._odometry_noise(increment)))
            graph.add(g.BetweenFactorVector(prev_b, B, np.zeros(2), g.noiseModel.Diagonal.Sigmas(np.array([1e-4, 1e-4]))))
            self._increments.append(np.asarray(increment, np.float64))
            s, k = self.bias
            guess = compose(self.pose, (f / (1 + s), l / (1 + s), t / (1 + k)))
            values.insert(X, self._pose_value(guess))
            values.insert(B, self.bias.copy())
            self.isam.update(graph, values)
            self._read(X, B)
        X, B = g.symbol("x", self.i), g.symbol("b", self.i)
        matches = associate(self.pose, self.cov, detections, self.world, confusion=self.confusion, config=cfg)
        relocated = False
        if lost(matches, detections, self.cov[2, 2], cfg):
            matches = self._reacquire(detections)
            relocated = bool(matches)
        if not matches and self._unexplained.run >= cfg.lost_after_measurements:
            matches, _ = widened_association(self.pose, self.cov, detections, self.world, confusion=self.confusion,
                                             config=cfg)
            relocated = bool(matches)
            self.widened += len(matches)
        self._unexplained.update(matches, detections)
        if matches:
            graph, values = g.NonlinearFactorGraph(), g.Values()
            for m in matches:
                graph.add(self._measurement_factor(X, self._landmark(m.landmark, graph, values), m))
            self.isam.update(graph, values)
            for _ in range(cfg.reacquire_iterations if relocated else 0):
                self.isam.update()  # the trajectory swings far: let Gauss-Newton relinearise and converge
            self._read(X, B)
            self._fix = (self.i, self.pose.copy())
        return self.pose.copy(), matches

    def _reacquire(self, detections: list[Detection]) -> list[Match]:
        """:func:`reacquire` over the drive since the last landmark fix."""
        start_i, start_pose = self._fix
        found = reacquire(self.world, start_pose, self._increments[start_i:self.i], detections,
                          scale_bias=float(self.bias[0]), confusion=self.confusion, config=self.config)
        if found is None:
            return []
        self.reacquired += 1
        return [found[0]]

    def _read(self, X, B) -> None:
        est = self.isam.calculateEstimatePose2(X)
        self.pose = np.array([est.x(), est.y(), est.theta()])
        # GTSAM's Pose2 marginal is in the pose's own (body) frame; the gate works in the world's
        c, s = np.cos(self.pose[2]), np.sin(self.pose[2])
        to_world = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        self.cov = to_world @ self.isam.marginalCovariance(X) @ to_world.T
        self.bias = np.asarray(self.isam.calculateEstimateVector(B), dtype=np.float64)

    @property
    def biases(self) -> tuple[float, float]:
        """The estimated odometry distance and turn scale errors (latest)."""
        return float(self.bias[0]), float(self.bias[1])

    def trajectory(self) -> np.ndarray:
        """The smoothed estimate of every pose so far: (n, 3)."""
        est = self.isam.calculateEstimate()
        return np.array([[p.x(), p.y(), p.theta()] for p in
                         (est.atPose2(self.gtsam.symbol("x", k)) for k in range(self.i + 1))])



class GtsamLocalizer3D(GtsamLocalizer):
    """iSAM2 over 3D poses (``Pose3``: the sensor's position and attitude) and 3D landmarks: the
    back end for landmarks at other heights than the sensor's, on floors that need not be level.

    Each direct-path association is a factor on the dish's position in the sensor frame (the
    detection's range, bearing and elevation with their covariance; a Huber loss); a detection
    without a measured elevation (a 2D front end), or one the association took as a floor path,
    constrains only the horizontal range and bearing, as in :class:`GtsamLocalizer`. Odometry is
    planar (forward, left, turn, corrected by the same estimated biases) with a random walk of
    ``floor_slope_sigma_deg`` in roll and pitch and ``floor_step_sigma_m`` in height per
    ``floor_step_m`` driven (a shorter step counts as one; a longer one by the square root of
    its length over it): the floor as the sensor rides on it. The start's height is
    ``config.sensor_height_m`` (1 cm); when that is unknown, 0.5 m with a 1 m sigma, and the
    dishes' elevations estimate it. The association and the re-acquisition work on the planar
    part of the pose, as in the planar back end.
    """

    name = "gtsam3d"
    _pose_dim = 6  # Pose3
    factors_3d = 0  # associations with a measured elevation: without any, height and attitude are the priors
    #: the floor as the robot sees it between two measurements: slope change (deg) and step (m)
    floor_slope_sigma_deg: float = 0.05
    floor_step_sigma_m: float = 0.0005
    #: ... over a step of this length (the demo's 0.5 m/s at 7.1 Hz); over longer ones, a random walk per metre
    floor_step_m: float = 0.5 / 7.1
    #: the sensor's roll and pitch at the start (deg): its mounting, unknown to a few degrees
    start_attitude_sigma_deg: float = 5.0

    def _start_prior(self, graph, values, X) -> None:
        g, cfg = self.gtsam, self.config
        x, y, yaw = self.pose
        z, z_sd = (cfg.sensor_height_m, 0.01) if cfg.sensor_height_m is not None else (0.5, 1.0)
        start = g.Pose3(g.Rot3.Yaw(yaw), g.Point3(x, y, z))
        # tangent order (roll, pitch, yaw, x, y, z), in the body frame: the planar covariance
        # (world frame, x y yaw) turned into it
        c, sn = np.cos(yaw), np.sin(yaw)
        to_body = np.array([[c, sn], [-sn, c]])
        cov = np.zeros((6, 6))
        cov[0, 0] = cov[1, 1] = np.deg2rad(self.start_attitude_sigma_deg) ** 2
        cov[2, 2] = self.cov[2, 2]
        cov[3:5, 3:5] = to_body @ self.cov[:2, :2] @ to_body.T
        cov[2, 3:5] = cov[3:5, 2] = to_body @ self.cov[:2, 2]
        cov[5, 5] = z_sd**2
        graph.add(g.PriorFactorPose3(X, start, g.noiseModel.Gaussian.Covariance(cov)))
        values.insert(X, start)
        self.pose3 = start

    def _pose_value(self, pose):
        """A planar guess on the latest pose's height and attitude."""
        g = self.gtsam
        r = self.pose3.rotation()
        return g.Pose3(g.Rot3.Ypr(pose[2], r.pitch(), r.roll()), g.Point3(pose[0], pose[1], self.pose3.z()))

    def _odometry_noise(self, increment):
        f, l, t = odometry_sigmas(increment, self.config)
        # the floor's random walk is per step of the demo's drive (0.07 m) and grows as the square
        # root of longer steps: held to one step's sigma over metres, the height and attitude were
        # so stiff against the pose that iSAM2's system went singular (5 m steps, measured)
        walk = np.sqrt(max(float(np.hypot(increment[0], increment[1])), self.floor_step_m) / self.floor_step_m)
        slope = np.deg2rad(self.floor_slope_sigma_deg) * walk
        return self.gtsam.noiseModel.Diagonal.Sigmas(np.array([slope, slope, t, f, l, self.floor_step_sigma_m * walk]))

    def _corrected_increment(self, f: float, l: float, t: float):
        g = self.gtsam
        return g.Pose3(g.Rot3.Yaw(t), g.Point3(f, l, 0.0))

    def _pose_at(self, values, key):
        return values.atPose3(key)

    def _landmark(self, j, graph, values):
        g = self.gtsam
        L = g.symbol("l", j)
        if j not in self._landmarks_in:
            p = np.asarray(self.world.landmarks[j].position_m, np.float64)
            graph.add(g.PriorFactorPoint3(L, p, g.noiseModel.Isotropic.Sigma(3, self.config.landmark_sigma_m)))
            values.insert(L, p)
            self._landmarks_in.add(j)
        return L

    def _measurement_factor(self, X, L, m: Match):
        g, cfg = self.gtsam, self.config
        det = m.measured
        infl2 = cfg.measurement_inflation**2
        huber = g.noiseModel.mEstimator.Huber.Create(cfg.huber_k)
        r, b = det.range_m, det.bearing_rad
        if det.elevation_rad is not None and m.path == "direct":
            self.factors_3d += 1
            el = det.elevation_rad
            seen = np.array([r * np.cos(b), r * np.sin(b), r * np.tan(el)])
            # (horizontal range, bearing, elevation) -> (x, y, z) in the sensor frame
            J = np.array([[np.cos(b), -r * np.sin(b), 0.0], [np.sin(b), r * np.cos(b), 0.0],
                          [np.tan(el), 0.0, r / np.cos(el) ** 2]])
            rbe = np.zeros((3, 3))
            rbe[:2, :2] = det.covariance
            rbe[2, 2] = det.elevation_sigma_rad**2
            # the sensor's frame -> the robot's level frame (its mounting attitude)
            mount = sensor_rotation(0.0, cfg.sensor_pitch_deg, cfg.sensor_roll_deg)
            seen = mount @ seen
            noise = g.noiseModel.Robust.Create(huber, g.noiseModel.Gaussian.Covariance(
                mount @ J @ rbe @ J.T @ mount.T * infl2))

            def error(this, values, H):
                H_pose, H_point = np.zeros((3, 6), order="F"), np.zeros((3, 3), order="F")
                q = values.atPose3(X).transformTo(values.atPoint3(L), H_pose, H_point)
                if H is not None:
                    H[0], H[1] = H_pose, H_point
                return q - seen

            return g.CustomFactor(noise, [X, L], error)
        noise = g.noiseModel.Robust.Create(huber, g.noiseModel.Gaussian.Covariance(det.covariance * infl2))

        # in the robot's yaw frame, horizontally: the pose's height, roll and pitch play no part
        # (a 2D front end cannot see them; through a tilted frame they would trade against the
        # dish's height and wander, measured: the height estimate went to -0.5 m)
        def horizontal(pose, point):
            d = np.asarray(point) - np.asarray(pose.translation())
            yaw = pose.rotation().yaw()
            c, sn = np.cos(yaw), np.sin(yaw)
            return np.array([c * d[0] + sn * d[1], -sn * d[0] + c * d[1]])

        def residual(pose, point):
            q = horizontal(pose, point)
            return np.array([float(np.hypot(q[0], q[1])) - r, float(wrap_angle(np.arctan2(q[1], q[0]) - b))])

        def planar(this, values, H):
            pose, point = values.atPose3(X), values.atPoint3(L)
            if H is not None:
                H[0], H[1] = _central_jacobians(residual, (pose, point), (6, 3))
            return residual(pose, point)

        return g.CustomFactor(noise, [X, L], planar)

    def _read(self, X, B) -> None:
        est = self.isam.calculateEstimatePose3(X)
        self.pose3 = est
        yaw = est.rotation().yaw()
        self.pose = np.array([est.x(), est.y(), yaw])
        # the planar marginal: (x, y, yaw) of the body-frame 6 x 6 (roll, pitch, yaw, x, y, z), to the world
        m = self.isam.marginalCovariance(X)
        idx = [3, 4, 2]
        c, sn = np.cos(yaw), np.sin(yaw)
        to_world = np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]])
        self.cov = to_world @ m[np.ix_(idx, idx)] @ to_world.T
        self.bias = np.asarray(self.isam.calculateEstimateVector(B), dtype=np.float64)

    def trajectory(self) -> np.ndarray:
        """The smoothed estimate of every pose so far, planar: (n, 3) x, y, yaw."""
        return self.trajectory3d()[:, [0, 1, 5]]

    def trajectory3d(self) -> np.ndarray:
        """The smoothed estimate of every pose so far: (n, 6) x, y, z (m), roll, pitch, yaw (rad)."""
        est = self.isam.calculateEstimate()
        out = []
        for k in range(self.i + 1):
            p = est.atPose3(self.gtsam.symbol("x", k))
            r = p.rotation()
            out.append([p.x(), p.y(), p.z(), r.roll(), r.pitch(), r.yaw()])
        return np.array(out)
