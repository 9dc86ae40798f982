"""ROS 2 messages and MCAP logs (issue 14): contents checked against the detector's own numbers."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from echomark import Detector
from echomark.errors import InputError
from echomark.ros2 import DamagedLogWarning, McapLog, read_raw_frames, recordings_from_mcap
from echomark.ros2 import messages as m
from echomark.simulate import random_scene, render


@pytest.fixture(scope="module")
def analysed():
    det = Detector()
    scene = random_scene(4)  # an R50 at 2.16 m
    res, found, _ = det.analyse(render(scene))
    assert found and found[0].class_name == "R50"
    return res, found


def _rot(q):
    return Rotation.from_quat([q["x"], q["y"], q["z"], q["w"]])


def test_detection_carries_the_landmark_position_covariance_and_hypotheses(analysed):
    _, found = analysed
    lm = found[0]
    msg = m.detections_message(found, stamp_s=1700000000.25, frame_index=12)
    assert msg["header"] == {"stamp": {"sec": 1700000000, "nanosec": 250000000}, "frame_id": "ertis"}
    d = msg["detections"][0]
    assert d["id"] == "12/0"
    hyps = [(r["hypothesis"]["class_id"], r["hypothesis"]["score"]) for r in d["results"]]
    assert hyps[0] == ("R50", pytest.approx(lm.confidence)) and len(hyps) == 3
    assert [p for _, p in hyps] == sorted((p for _, p in hyps), reverse=True)
    pose = d["results"][0]["pose"]
    assert [pose["pose"]["position"][k] for k in "xyz"] == pytest.approx(lm.position_m)
    cov = np.array(pose["covariance"]).reshape(6, 6)
    assert cov[:3, :3] == pytest.approx(np.array(lm.covariance_m2))
    # the dish's axis: facing the sensor turned by |turn| (+ sign), the yaw variance covering both signs
    axis = _rot(pose["pose"]["orientation"]).apply([1.0, 0.0, 0.0])
    to_sensor = -np.array(lm.position_m) / np.linalg.norm(lm.position_m)
    to_sensor_xy = np.arctan2(to_sensor[1], to_sensor[0])
    assert np.rad2deg(np.arctan2(axis[1], axis[0]) - to_sensor_xy) == pytest.approx(lm.orientation_deg, abs=1e-6)
    assert np.sqrt(cov[5, 5]) >= np.deg2rad(lm.orientation_deg)
    # the box: the R50 dish on its plate, about 0.12 m across
    assert 0.09 < d["bbox"]["size"]["y"] < 0.15 and d["bbox"]["size"]["y"] == d["bbox"]["size"]["z"]


def test_echo_cloud_points_are_the_candidates(analysed):
    res, _ = analysed
    msg = m.echoes_message(res.echoes, stamp_s=5.0)
    pts = np.frombuffer(msg["data"], "<f4").reshape(msg["width"], -1)
    assert msg["width"] == len(res.echoes) and msg["point_step"] == 4 * pts.shape[1]
    names = [f["name"] for f in msg["fields"]]
    e = res.echoes[0]
    row = dict(zip(names, pts[0]))
    assert row["range_m"] == pytest.approx(e.range_m, rel=1e-6) and row["snr_db"] == pytest.approx(e.snr_db, rel=1e-6)
    assert np.linalg.norm(pts[:, :3], axis=1) == pytest.approx(pts[:, names.index("range_m")], rel=1e-5)
    assert m.echoes_message([], stamp_s=5.0)["width"] == 0


def test_energyscape_image_is_the_energyscape_in_the_sonar_frame(analysed):
    res, _ = analysed
    msg = m.energyscape_message(res, stamp_s=5.0)
    img = msg["image"]
    n_beams, n_ranges = res.energyscape.shape
    assert img["dtype"] == 8 and img["beam_count"] == n_beams and len(msg["ranges"]) == n_ranges
    pixels = np.frombuffer(img["data"], "<f4").reshape(n_ranges, n_beams)  # range-major, beams fastest
    assert np.array_equal(pixels.T, res.energyscape)
    beams = np.array([[b["x"], b["y"], b["z"]] for b in msg["beam_directions"]])
    # ertis_sonar: z forward (the ertis x), x up (the ertis z), y right (minus the ertis y)
    u = res.directions.unit
    assert beams[:, 2] == pytest.approx(u[:, 0]) and beams[:, 0] == pytest.approx(u[:, 2])
    assert beams[:, 1] == pytest.approx(-u[:, 1])
    # the static transform maps the sonar axes onto those ertis directions
    tf = m.static_transform_message(5.0)["transforms"][0]
    assert (tf["header"]["frame_id"], tf["child_frame_id"]) == ("ertis", "ertis_sonar")
    assert _rot(tf["transform"]["rotation"]).apply(beams) == pytest.approx(u, abs=1e-12)
    small = m.energyscape_message(res, stamp_s=5.0, encoding="uint8")
    u8 = np.frombuffer(small["image"]["data"], np.uint8).reshape(n_ranges, n_beams)
    peak_db = 10 * np.log10(res.energyscape.max() / res.noise_floor)
    assert small["image"]["dtype"] == 0 and u8.max() == min(255, round(peak_db * 255 / m.UINT8_RANGE_DB))
    with pytest.raises(InputError, match="encoding"):
        m.energyscape_message(res, stamp_s=5.0, encoding="png")


def test_raw_frames_round_trip_bit_exact_and_decode_like_the_file(tmp_path):
    from echomark.sensor.pdm import decode_pdm

    rng = np.random.default_rng(1)
    frames = [rng.integers(0, 2**32, 65536, dtype=np.uint64).astype(np.uint32) for _ in range(3)]
    path = tmp_path / "raw.mcap"
    with McapLog(path, raw=True) as log:
        for k, w in enumerate(frames):
            log.write_raw(w, index=100 + k, stamp_s=1000.0 + k, temperature_c=12.5)
    back = list(read_raw_frames(path))
    assert [f.index for f in back] == [100, 101, 102] and [f.stamp_s for f in back] == [1000.0, 1001.0, 1002.0]
    assert all(np.array_equal(f.words, w) for f, w in zip(back, frames))
    recs = list(recordings_from_mcap(path))
    assert recs[0].temperature_c == 12.5 and recs[0].timestamp_s == 1000.0 and recs[0].source.endswith("#100")
    assert np.array_equal(recs[1].signals, decode_pdm(frames[1]))


def test_bad_logs_are_refused_with_a_reason(tmp_path):
    (tmp_path / "x.mcap").write_bytes(b"hello")
    with pytest.raises(InputError, match="not an MCAP file"):
        list(read_raw_frames(tmp_path / "x.mcap"))
    with McapLog(tmp_path / "noraw.mcap"):
        pass
    with pytest.raises(InputError, match="no raw frames"):
        list(read_raw_frames(tmp_path / "noraw.mcap"))
    with pytest.raises(InputError, match="cannot write"):
        McapLog(tmp_path / "no" / "such" / "dir.mcap")
    with pytest.raises(InputError, match="image_every"):
        McapLog(tmp_path / "y.mcap", image_every=-1)
    with pytest.raises(InputError, match="since 1970"):
        m.stamp(float("nan"))


def test_cut_log_is_read_up_to_the_damage(tmp_path):
    path = tmp_path / "cut.mcap"
    with McapLog(path, raw=True, compression="none") as log:
        for k in range(24):  # 128 kB each: three 1 MB chunks
            log.write_raw(np.full(32768, k, np.uint32), index=k, stamp_s=float(k))
    data = path.read_bytes()
    (tmp_path / "cut2.mcap").write_bytes(data[: len(data) * 2 // 3])  # the writer was killed: no summary
    got = []
    with pytest.warns(DamagedLogWarning, match="ends early"):  # read to the damage, then said where it ends
        for f in read_raw_frames(tmp_path / "cut2.mcap"):
            got.append(f.index)
    assert got == list(range(len(got))) and 8 <= len(got) < 24  # the complete chunks, in order


def test_every_shipped_definition_parses_and_names_its_dependencies():
    for t in (m.DETECTIONS_TYPE, m.ECHOES_TYPE, m.ENERGYSCAPE_TYPE, m.RAW_FRAME_TYPE, m.TF_TYPE):
        text = m.message_definition(t)
        assert "MSG: std_msgs/Header" in text
    assert "MSG: geometry_msgs/PoseWithCovariance" in m.message_definition(m.DETECTIONS_TYPE)
    assert "MSG: marine_acoustic_msgs/SonarImageData" in m.message_definition(m.ENERGYSCAPE_TYPE)


# -- the ROS 2 node's conversion, on stand-ins for rclpy's generated classes ------------------

_ROSIDL = {"float64": "double", "float32": "float", "bool": "boolean", "byte": "octet", "char": "uint8"}


def _standin(typename: str):
    """A class that looks like rclpy's generated message class (fields and rosidl type strings)."""
    from rosbags.typesys.store import Nodetype

    def spell(desc):
        kind, arg = desc
        if kind == Nodetype.BASE:
            return _ROSIDL.get(arg[0], arg[0])
        if kind == Nodetype.NAME:
            return arg.replace("/msg/", "/")
        inner, n = arg
        return f"{spell(inner)}[{n}]" if kind == Nodetype.ARRAY else f"sequence<{spell(inner)}>"

    fields = {name: spell(desc) for name, desc in m.typestore().fielddefs[typename][1]}
    return type(typename.rsplit("/", 1)[-1], (), {"get_fields_and_field_types": lambda self: dict(fields)})


def _resolve(pkg, name):
    return _standin(f"{pkg}/msg/{name}")


def test_node_fills_rclpy_style_messages_from_the_dicts(analysed):
    from echomark.stream.ros2_node import to_ros

    res, found = analysed
    msg = to_ros(m.DETECTIONS_TYPE, m.detections_message(found, stamp_s=12.5, frame_index=3), resolve=_resolve)
    d = msg.detections[0]
    assert msg.header.stamp.sec == 12 and msg.header.stamp.nanosec == 500_000_000 and msg.header.frame_id == "ertis"
    assert d.results[0].hypothesis.class_id == "R50" and d.id == "3/0"
    assert d.results[0].pose.pose.position.x == pytest.approx(found[0].position_m[0])
    assert len(d.results[0].pose.covariance) == 36
    cloud = to_ros(m.ECHOES_TYPE, m.echoes_message(res.echoes, stamp_s=1.0), resolve=_resolve)
    assert cloud.data.dtype == np.uint8 and cloud.data.size == cloud.row_step == cloud.point_step * len(res.echoes)
    tf = to_ros(m.TF_TYPE, m.static_transform_message(1.0), resolve=_resolve)
    assert tf.transforms[0].child_frame_id == "ertis_sonar"
    with pytest.raises(InputError, match="no field"):
        to_ros(m.TF_TYPE, {"transforms": [], "extra": 1}, resolve=_resolve)
