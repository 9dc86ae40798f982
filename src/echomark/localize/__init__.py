"""Landmark-based localisation: a map of dishes, robot paths with odometry, data association, and
two back ends (GTSAM iSAM2 factor graph, EKF), scored by ATE and RPE.

>>> from echomark.localize import run_localization
>>> r = run_localization(path="corridor", length_m=16.0, seed=2, backend="ekf", progress=False)
>>> r.summary["ate_m"] < 0.1
True
"""

from .backend import EkfLocalizer, GtsamLocalizer, GtsamLocalizer3D, LocalizerConfig, associate
from .map import LandmarkMap, MapLandmark
from .measurements import Detection, DetectorModel, detections_from_landmarks, simulate_detections
from .metrics import align_rigid, ate, rpe
from .paths import OdometryModel, Trajectory, dead_reckon, robot_path
from .relocalize import Relocalizer
from .placement import Placement, assign_classes, place, read_floor_plan
from .recorded import localize_recorded, read_trajectory_csv, write_trajectory_csv
from .run import place_landmarks, plot_localization, run_localization

__all__ = ["Placement", "assign_classes", "place", "read_floor_plan", "Detection", "DetectorModel", "EkfLocalizer", "GtsamLocalizer", "GtsamLocalizer3D", "LandmarkMap", "LocalizerConfig",
           "MapLandmark", "OdometryModel", "Relocalizer", "Trajectory", "align_rigid", "associate", "ate", "dead_reckon",
           "detections_from_landmarks", "localize_recorded", "place_landmarks", "plot_localization",
           "read_trajectory_csv", "robot_path", "rpe", "run_localization", "simulate_detections",
           "write_trajectory_csv"]
