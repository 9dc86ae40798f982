"""echomark's results as standard ROS 2 (Jazzy) messages, as plain dicts, without a ROS install.

Each ``*_message`` function returns the message as nested dicts in the field layout of its
``.msg`` definition, ready for ``mcap_ros2``'s writer (:mod:`echomark.ros2.mcap_log`). The
definitions come from two places: the common packages (``std_msgs``, ``geometry_msgs``,
``sensor_msgs``, ``tf2_msgs``) from the ROS 2 Jazzy type store that ``rosbags`` ships, and
``vision_msgs``, ``marine_acoustic_msgs`` and echomark's own ``echomark_msgs/msg/PdmFrame``
from the ``.msg`` files shipped in ``echomark/ros2/msg`` (rosbags' type stores lack them).

Frames (REP 103): ``ertis`` is the sensor frame of every detection and echo (x forward along
the boresight, y left, z up, origin the array centre). ``ertis_sonar`` is the frame of the
energyscape image in the convention of ``marine_acoustic_msgs`` (z forward, x up, hence y
right); the log carries the fixed rotation between them on ``/tf_static``.

>>> msg = detections_message([], stamp_s=1.5)
>>> msg["header"]["stamp"], msg["header"]["frame_id"], msg["detections"]
({'sec': 1, 'nanosec': 500000000}, 'ertis', [])
>>> "MSG: vision_msgs/ObjectHypothesisWithPose" in message_definition(DETECTIONS_TYPE)
True
"""

from __future__ import annotations

import math
from functools import lru_cache
from pathlib import Path

import numpy as np

from ..catalogue import DishShape
from ..errors import InputError

MSG_DIR = Path(__file__).parent / "msg"
SENSOR_FRAME = "ertis"
SONAR_IMAGE_FRAME = "ertis_sonar"

DETECTIONS_TYPE = "vision_msgs/msg/Detection3DArray"
ECHOES_TYPE = "sensor_msgs/msg/PointCloud2"
ENERGYSCAPE_TYPE = "marine_acoustic_msgs/msg/ProjectedSonarImage"
RAW_FRAME_TYPE = "echomark_msgs/msg/PdmFrame"
TF_TYPE = "tf2_msgs/msg/TFMessage"

#: SonarImageData.dtype codes of the encodings echomark writes
IMAGE_DTYPES = {"uint8": 0, "float32": 8}
#: the uint8 image: 0 at the noise floor (median), 255 at this many dB above it
UINT8_RANGE_DB = 60.0

#: the echo candidates' point fields: name, offset, PointField datatype (7 = FLOAT32)
ECHO_FIELDS = ("x", "y", "z", "range_m", "azimuth_deg", "elevation_deg", "snr_db", "strength")
_FLOAT32 = 7
#: rotation variance written for the dish's roll and pitch, which no echo measures (rad^2)
UNMEASURED_VARIANCE = 1e6
#: the orientation model's error (1 sigma) written as the yaw variance when the model gives one
ORIENTATION_SIGMA_DEG = 12.0


@lru_cache(maxsize=1)
def typestore():
    """rosbags' ROS 2 Jazzy type store with echomark's shipped definitions added."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for path in sorted(MSG_DIR.glob("*/*.msg")):
        types.update(get_types_from_msg(path.read_text(), f"{path.parent.name}/msg/{path.stem}"))
    store.register(types)
    return store


@lru_cache(maxsize=None)
def message_definition(typename: str) -> str:
    """The full ``ros2msg`` definition of ``typename`` with every type it uses (MCAP's schema)."""
    return typestore().generate_msgdef(typename, ros_version=2)[0]


def stamp(t_s: float) -> dict:
    """``builtin_interfaces/Time`` of a wall-clock time in seconds since 1970."""
    if not (isinstance(t_s, (int, float, np.floating, np.integer)) and math.isfinite(t_s) and t_s >= 0):
        raise InputError(f"timestamp {t_s!r} is not a time in seconds since 1970", "give time.time() at arrival")
    ns = nanoseconds(t_s)
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def nanoseconds(t_s: float) -> int:
    """Whole nanoseconds of a time in seconds (the fraction apart: t * 1e9 would lose ~100 ns in float64)."""
    sec = math.floor(t_s)
    return int(sec) * 1_000_000_000 + int(round((t_s - sec) * 1e9))


def header(t_s: float, frame_id: str = SENSOR_FRAME) -> dict:
    return {"stamp": stamp(t_s), "frame_id": frame_id}


def _quaternion_yaw(yaw_rad: float) -> dict:
    return {"x": 0.0, "y": 0.0, "z": math.sin(yaw_rad / 2), "w": math.cos(yaw_rad / 2)}


def _pose_covariance(position_cov_m2, yaw_sigma_rad: float | None) -> list:
    # 6 x 6, row-major, over (x, y, z, rot x, rot y, rot z), as geometry_msgs/PoseWithCovariance
    cov = np.zeros((6, 6))
    cov[:3, :3] = np.asarray(position_cov_m2, float) if position_cov_m2 is not None else np.eye(3) * UNMEASURED_VARIANCE
    cov[3, 3] = cov[4, 4] = UNMEASURED_VARIANCE
    cov[5, 5] = UNMEASURED_VARIANCE if yaw_sigma_rad is None else yaw_sigma_rad ** 2
    return cov.ravel().tolist()


def landmark_pose(lm) -> tuple[dict, list]:
    """The dish's pose in the sensor frame and its 6 x 6 covariance.

    Position: the rim-plane centre (``Landmark.position_m``). Orientation: the dish's axis (the
    direction its bowl opens toward) as a yaw about z: facing the sensor, turned by
    ``orientation_deg``. The bundled models give |turn| only (the sign is not observable from one
    echo); the yaw then takes the + sign and its variance covers both (the turn's own error plus
    the sign's ambiguity), so a consumer that needs the sign must not read it from here.
    """
    pos = lm.position_m
    if pos is None:
        raise InputError("the landmark has no position", "use landmarks from Detector.detect")
    facing = math.atan2(-pos[1], -pos[0])  # from the dish back to the sensor
    turn = 0.0 if lm.orientation_deg is None else math.radians(lm.orientation_deg)
    if lm.orientation_deg is None:
        sigma = None
    else:  # |turn| known: the two signs are 2 |turn| apart
        sigma = math.hypot(math.radians(ORIENTATION_SIGMA_DEG), turn)
    pose = {"position": {"x": float(pos[0]), "y": float(pos[1]), "z": float(pos[2])},
            "orientation": _quaternion_yaw(facing + turn)}
    return pose, _pose_covariance(lm.covariance_m2, sigma)


def _dish_box_size(radius_mm: float) -> dict:
    d = DishShape.paper(radius_mm)
    plate = d.plate_size_m if d.plate_size_m is not None else d.opening_radius_m + 0.010
    return {"x": float(d.depth_m + d.plate_thickness_m), "y": 2.0 * plate, "z": 2.0 * plate}


def detections_message(landmarks, *, stamp_s: float, frame_id: str = SENSOR_FRAME, frame_index: int | None = None
                       ) -> dict:
    """``vision_msgs/msg/Detection3DArray`` of one measurement's landmarks (empty when none).

    Each ``Detection3D`` lists the landmark's class hypotheses (``Landmark.hypotheses``, the most
    probable first; the detected class alone when it has none), each with the dish's pose and
    covariance (:func:`landmark_pose`); ``bbox`` is the dish and backplate; ``id`` is
    ``"<frame index>/<k>"`` (no tracking across frames).
    """
    head = header(stamp_s, frame_id)
    detections = []
    for k, lm in enumerate(landmarks):
        pose, cov = landmark_pose(lm)
        hyps = list(getattr(lm, "hypotheses", ()) or ()) or [(lm.class_name, lm.confidence)]
        results = [{"hypothesis": {"class_id": str(name), "score": float(p)},
                    "pose": {"pose": pose, "covariance": cov}} for name, p in hyps]
        detections.append({"header": head, "results": results,
                           "bbox": {"center": pose, "size": _dish_box_size(lm.radius_mm)},
                           "id": f"{'' if frame_index is None else frame_index}/{k}"})
    return {"header": head, "detections": detections}


def echo_positions(echoes) -> np.ndarray:
    """The echo candidates' positions (n, 3) in metres, sensor frame."""
    from ..dsp.grids import unit_vectors

    if not len(echoes):
        return np.zeros((0, 3))
    r = np.array([e.range_m for e in echoes])
    return unit_vectors(np.array([e.azimuth_deg for e in echoes]), np.array([e.elevation_deg for e in echoes])) * r[:, None]


def energyscape_uint8(result, *, smoothed: bool = False) -> np.ndarray:
    """The energyscape as an image (ranges, directions) of dB above the noise floor, 0 to
    :data:`UINT8_RANGE_DB` dB onto 0..255."""
    image = result.smoothed if smoothed else result.energyscape
    floor = max(float(result.noise_floor), 1e-30)
    db = 10.0 * np.log10(np.maximum(np.ascontiguousarray(image.T), 1e-30) / floor)
    return np.clip(np.round(db * (255.0 / UINT8_RANGE_DB)), 0, 255).astype(np.uint8)


def echoes_message(echoes, *, stamp_s: float, frame_id: str = SENSOR_FRAME) -> dict:
    """``sensor_msgs/msg/PointCloud2`` of the echo candidates: one point per echo.

    Fields (float32): x, y, z (the echo's position in metres), range_m, azimuth_deg,
    elevation_deg, snr_db and strength (the smoothed envelope at the peak).
    """
    n = len(echoes)
    pts = np.zeros((n, len(ECHO_FIELDS)), "<f4")
    if n:
        pts[:, :3] = echo_positions(echoes)
        pts[:, 3] = [e.range_m for e in echoes]
        pts[:, 4] = [e.azimuth_deg for e in echoes]
        pts[:, 5] = [e.elevation_deg for e in echoes]
        pts[:, 6] = [e.snr_db for e in echoes]
        pts[:, 7] = [e.strength for e in echoes]
    step = 4 * len(ECHO_FIELDS)
    return {"header": header(stamp_s, frame_id), "height": 1, "width": n,
            "fields": [{"name": name, "offset": 4 * i, "datatype": _FLOAT32, "count": 1}
                       for i, name in enumerate(ECHO_FIELDS)],
            "is_bigendian": False, "point_step": step, "row_step": step * n, "data": pts.tobytes(),
            "is_dense": True}


def energyscape_message(result, *, stamp_s: float, encoding: str = "float32", smoothed: bool = False) -> dict:
    """``marine_acoustic_msgs/msg/ProjectedSonarImage`` of a front-end result's energyscape.

    One beam per steering direction (unit vectors in ``ertis_sonar``: z forward, x up, y right),
    one row per range bin (its centre in ``ranges``). ``encoding``: ``"float32"`` (the envelope
    as is, 4 bytes a pixel: 0.86 MB for the 2D grid) or ``"uint8"`` (dB above the noise floor,
    0..:data:`UINT8_RANGE_DB` dB onto 0..255: a quarter of the size).
    """
    if encoding not in IMAGE_DTYPES:
        raise InputError(f"image encoding {encoding!r} is not one of {sorted(IMAGE_DTYPES)}",
                         "use --image-encoding float32 or uint8")
    if encoding == "float32":  # (ranges, beams): range-major, beams fastest
        image = result.smoothed if smoothed else result.energyscape
        data = np.ascontiguousarray(image.T).astype("<f4").tobytes()
    else:
        data = energyscape_uint8(result, smoothed=smoothed).tobytes()
    call = result.frontend.call
    u = result.directions.unit  # ertis (forward, left, up) -> ertis_sonar (up, right, forward)
    beams = [{"x": float(a), "y": float(-b), "z": float(c)} for c, b, a in u]
    return {"header": header(stamp_s, SONAR_IMAGE_FRAME),
            "ping_info": {"frequency": 0.5 * (call.f_low_hz + call.f_high_hz), "sound_speed": float(result.speed_of_sound_m_s),
                          "tx_beamwidths": [], "rx_beamwidths": []},
            "beam_directions": beams, "ranges": np.asarray(result.range_m, "<f4").tolist(),
            "image": {"is_bigendian": False, "dtype": IMAGE_DTYPES[encoding], "beam_count": len(u), "data": data}}


def raw_frame_message(words, *, index: int, stamp_s: float, pdm_rate_hz: float, n_channels: int = 32,
                      layout: str = "ertis_v3d1", temperature_c: float | None = None) -> dict:
    """``echomark_msgs/msg/PdmFrame``: one raw measurement (the words as little-endian bytes)."""
    w = np.ascontiguousarray(words, dtype="<u4")
    return {"header": header(stamp_s, SENSOR_FRAME), "index": int(index) & 0xFFFFFFFF, "pdm_rate_hz": float(pdm_rate_hz),
            "n_channels": int(n_channels), "layout": str(layout),
            "temperature_c": float("nan") if temperature_c is None else float(temperature_c),
            "words_le": w.tobytes()}


def static_transform_message(stamp_s: float) -> dict:
    """``tf2_msgs/msg/TFMessage``: ``ertis`` -> ``ertis_sonar`` (x up, y right, z forward).

    The sonar axes in the sensor frame are (0, 0, 1), (0, -1, 0), (1, 0, 0): a half turn about
    (1, 0, 1) / sqrt(2), the quaternion (x, y, z, w) = (1/sqrt(2), 0, 1/sqrt(2), 0).
    """
    h = math.sqrt(0.5)
    return {"transforms": [{"header": header(stamp_s, SENSOR_FRAME), "child_frame_id": SONAR_IMAGE_FRAME,
                            "transform": {"translation": {"x": 0.0, "y": 0.0, "z": 0.0},
                                          "rotation": {"x": h, "y": 0.0, "z": h, "w": 0.0}}}]}
