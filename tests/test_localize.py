"""Landmark localisation (issue 13, first part): map, paths, odometry, association, back ends,
scored on paths with known answers (detections drawn from the map with the detector's errors)."""

from dataclasses import replace

import numpy as np
import pytest

from echomark.errors import InputError
from echomark.localize import (LandmarkMap, OdometryModel, align_rigid, ate, dead_reckon, robot_path, rpe,
                               run_localization)


def test_paths_have_the_length_speed_and_rate_asked_for():
    for kind in ("figure8", "loop", "corridor"):
        p = robot_path(kind, length_m=89.0, speed_m_s=0.5, rate_hz=7.1)
        assert len(p) == int(89.0 / 0.5 * 7.1) + 1 == 1264
        step = np.hypot(np.diff(p.x), np.diff(p.y))
        off = ~np.isclose(step, 0.5 / 7.1, rtol=0.02)
        assert off.sum() <= (1 if kind == "corridor" else 0)  # the corridor's U-turn step is shorter
        assert abs(p.distance_m[-1] - 89.0) < 0.1
    with pytest.raises(InputError, match="unknown path"):
        robot_path("spiral")


def test_odometry_errors_are_what_the_model_says():
    truth = robot_path("loop", length_m=40.0)
    exact = OdometryModel(scale_error=0.0, rotation_error=0.0, noise_m_per_sqrt_m=0.0, noise_rad_per_sqrt_m=0.0,
                          slip_probability=0.0)
    inc = exact.increments(truth, seed=0)
    back = dead_reckon(inc, (truth.x[0], truth.y[0], truth.yaw[0]))
    assert np.allclose(back.xy, truth.xy, atol=1e-9)
    short = OdometryModel(scale_error=-0.05, rotation_error=0.0, noise_m_per_sqrt_m=0.0, noise_rad_per_sqrt_m=0.0,
                          slip_probability=0.0).increments(truth, seed=0)
    assert np.hypot(short[:, 0], short[:, 1]).sum() == pytest.approx(0.95 * truth.distance_m[-1], rel=1e-6)


def test_ate_and_its_alignment():
    rng = np.random.default_rng(0)
    truth = rng.normal(0, 3, (50, 2))
    a = np.deg2rad(20)
    moved = truth @ np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]]) + [1.0, -2.0]
    assert ate(moved, truth) > 1.0
    assert ate(moved, truth, align=True) < 1e-9 and np.allclose(align_rigid(moved, truth), truth)
    poses = np.concatenate([truth, np.zeros((50, 1))], 1)
    assert rpe(poses, poses, delta=5) == 0.0


def test_bad_maps_are_refused(tmp_path):
    good = {"id": "a", "class_name": "R30", "position_m": [1, 2, 0.5], "facing_deg": 0}
    for bad, match in (({"landmarks": []}, "non-empty"), ({"landmarks": [dict(good, class_name="R33")]}, "not a dish"),
                       ({"landmarks": [good, good]}, "used twice"), ({"landmarks": [dict(good, position_m=[1])]}, "position_m"),
                       ({"landmarks": [dict(good, colour="red")]}, "unknown keys")):
        with pytest.raises(InputError, match=match):
            LandmarkMap.from_dict(bad)
    m = LandmarkMap.from_dict({"landmarks": [good]})
    assert LandmarkMap.from_json(m.to_json(tmp_path / "map.json")) == m
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(InputError, match="cannot read the map"):
        LandmarkMap.from_json(tmp_path / "bad.json")


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ekf_removes_a_biased_odometry_drift_on_the_figure_eight(seed):
    """89 m figure-eight, 1264 measurements at 7.1 Hz, 10 landmarks, odometry 5 % short and turns
    10 % too large: odometry alone drifts metres; with the landmarks the ATE is a few cm and no
    association is wrong."""
    r = run_localization(path="figure8", seed=seed, backend="ekf", progress=False).summary
    assert r["measurements"] == 1264 and r["odometry_ate_m"] > 3.0
    assert r["ate_m"] < 0.15 and r["wrong_associations"] == 0 and r["associations"] > 300


def test_without_landmarks_the_estimate_is_the_odometry():
    r = run_localization(path="loop", length_m=30.0, seed=3, backend="ekf", progress=False,
                         detections=[[] for _ in range(len(robot_path("loop", length_m=30.0)))])
    assert r.summary["associations"] == 0
    assert r.summary["ate_m"] == pytest.approx(r.summary["odometry_ate_m"], rel=1e-9)


@pytest.mark.parametrize("path", ["figure8", "corridor"])
@pytest.mark.slow
def test_gtsam_smoother_estimates_the_odometry_biases(path):
    """iSAM2 with the odometry's scale errors as variables: on the demo's biased odometry the
    smoothed ATE is about 2 cm, no association is wrong, and the biases come out near the
    truth (-5 % distance, +10 % turns)."""
    pytest.importorskip("gtsam")
    from echomark.localize import GtsamLocalizer, place_landmarks, simulate_detections
    from echomark.localize.measurements import default_confusion

    r = run_localization(path=path, seed=4, backend="gtsam", progress=False).summary
    assert r["ate_m"] < 0.05 and r["wrong_associations"] == 0 and r["odometry_ate_m"] > 3.0
    truth = robot_path("figure8", length_m=30.0)
    world = place_landmarks(truth, 6, seed=1)
    inc = OdometryModel().increments(truth, seed=2)
    dets = simulate_detections(truth, world, seed=3)
    loc = GtsamLocalizer(world, (truth.x[0], truth.y[0], truth.yaw[0]), np.diag([0.05**2, 0.05**2, 0.035**2]),
                         confusion=default_confusion())
    for i in range(len(truth)):
        loc.step(None if i == 0 else inc[i - 1], dets[i])
    scale, turn = loc.biases
    assert abs(scale - (-0.05)) < 0.02 and abs(turn - 0.10) < 0.03


def test_localize_command(tmp_path, capsys):
    import json

    from echomark.cli import main

    assert main(["localize", "--demo", "--measurements", "simulated", "--length-m", "20", "--backend", "ekf",
                 "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    for key in ("ate_m", "ate_aligned_m", "odometry_ate_m", "path_m", "measurements", "associations",
                "wrong_associations", "ms_per_measurement"):
        assert key in s
    assert s["measurements"] == 285 and s["wrong_associations"] == 0 and s["ate_m"] < s["odometry_ate_m"]
    assert main(["localize", "--measurements", "simulated"]) == 2
    assert "either --demo or --recordings" in capsys.readouterr().err


@pytest.mark.slow
def test_rendered_measurements_reach_the_back_end():
    """A short rendered loop (16 m, 49 measurements, 3 dishes): the real simulator and detector
    give detections that associate with the mapped dishes, none wrongly, and the landmarks cut
    the odometry's drift."""
    from echomark import Detector
    from echomark.localize import place_landmarks
    from echomark.localize.rendered import rendered_detections

    truth = robot_path("loop", length_m=16.0, rate_hz=1.5)
    world = place_landmarks(truth, 3, seed=0)
    dets, ms = rendered_detections(truth, world, Detector(), seed=0, progress=False)
    assert len(dets) == len(truth) == 49 and sum(len(d) for d in dets) >= 10 and ms > 0
    r = run_localization(path="loop", length_m=16.0, rate_hz=1.5, seed=0, backend="ekf", detections=dets,
                         world=world, progress=False).summary
    assert r["associations"] >= 8 and r["wrong_associations"] == 0 and r["ate_m"] < 0.5 * r["odometry_ate_m"]


@pytest.mark.parametrize("backend", ["gtsam", "ekf"])
@pytest.mark.slow
def test_the_back_ends_reacquire_after_an_unobserved_turn_error(backend):
    """The corridor's turn on the spot comes out 18 deg too large before any turn has shown the
    bias. With no dish seen for 12 m after it, the linearised gate misses the next one; the
    re-acquisition (turn scales re-tried along the drive since the last fix) finds it. The
    smoother then pulls the whole drive back (ATE < 5 cm); the filter cannot mend the blind
    stretch behind it (up to 3 m off there, measured), but is within 5 cm from the re-acquisition on."""
    if backend == "gtsam":
        pytest.importorskip("gtsam")

    from echomark.localize import LocalizerConfig, place_landmarks, simulate_detections

    truth = robot_path("corridor")
    world = place_landmarks(truth, 10, seed=2)
    dets = simulate_detections(truth, world, seed=4)
    turn = int(np.argmax(np.abs(np.diff(truth.yaw)))) + 1
    dets = [[] if turn <= i < turn + 170 else d for i, d in enumerate(dets)]  # 12 m blind after the turn
    kw = dict(path="corridor", seed=2, backend=backend, detections=dets, world=world, progress=False)
    never = run_localization(**kw, config=replace(LocalizerConfig(), reacquire_yaw_sd_deg=180.0)).summary
    run = run_localization(**kw)
    r = run.summary
    assert never["ate_m"] > 1.0 and never["reacquired"] == 0
    assert r["reacquired"] >= 1 and r["wrong_associations"] == 0
    if backend == "gtsam":
        assert r["ate_m"] < 0.05
    else:
        after = slice(turn + 250, None)  # 80 measurements after the blind stretch
        err = np.hypot(run.estimate[after, 0] - truth.x[after], run.estimate[after, 1] - truth.y[after])
        assert np.sqrt(np.mean(err**2)) < 0.05 and r["ate_m"] < 0.1 * never["ate_m"]


@pytest.mark.parametrize("backend", ["gtsam", "ekf"])
def test_a_localiser_sure_of_a_wrong_pose_widens_its_gate(backend):
    """Started 0.8 m to the side while told 5 cm: every detection falls outside the gate. After ten
    measurements in a row of direct detections that associate with nothing, the gate widens
    (``lost_after_measurements``), and the drive comes back to the truth; without it the
    localiser stays lost."""
    if backend == "gtsam":
        pytest.importorskip("gtsam")
    from echomark.localize import LocalizerConfig, place_landmarks, simulate_detections
    from echomark.localize.run import localize_sequence

    truth = robot_path("loop", length_m=40.0)
    world = place_landmarks(truth, 5, seed=0)
    dets = simulate_detections(truth, world, seed=2)
    inc = OdometryModel().increments(truth, seed=1)
    start = (truth.x[0], truth.y[0] + 0.8, truth.yaw[0])
    start_cov = np.diag([0.05**2, 0.05**2, np.deg2rad(2.0) ** 2])

    def run(config):
        est, _, pairs, _, loc = localize_sequence(world, start, start_cov, inc, dets, backend=backend, config=config,
                                                  progress=False)
        late = slice(len(truth) // 2, None)
        return float(np.sqrt(np.mean((est[late, 0] - truth.x[late]) ** 2 + (est[late, 1] - truth.y[late]) ** 2))), \
            sum(map(len, pairs)), loc.widened

    never = run(LocalizerConfig(lost_after_measurements=10**9))
    widened = run(LocalizerConfig())
    assert never[0] > 1.0 and never[2] == 0
    assert widened[2] >= 1 and widened[0] < 0.05 and widened[1] > 3 * never[1], (never, widened)


def _pitched(det, pitch_deg):
    """A detection as a sensor pitched ``pitch_deg`` up (the robot level) reports it (the stand-in's
    false detections have no elevation: as they were)."""
    from echomark.dsp.grids import sensor_rotation

    if det.elevation_rad is None:
        return det
    r, b, el = det.range_m, det.bearing_rad, det.elevation_rad
    level = np.array([r * np.cos(b), r * np.sin(b), r * np.tan(el)])
    s = sensor_rotation(0.0, pitch_deg).T @ level
    rho = float(np.hypot(s[0], s[1]))
    return replace(det, range_m=rho, bearing_rad=float(np.arctan2(s[1], s[0])), elevation_rad=float(np.arctan2(s[2], rho)))


@pytest.mark.slow
def test_the_3d_back_end_estimates_the_sensor_height_and_uses_its_attitude():
    """Pose3 + 3D landmarks (dishes at 0.3-2.0 m, a 3D front end's 0.9 deg elevation sigma). Not
    told the sensor's height, the dishes' elevations give it (truth 0.5 m) with a level attitude,
    as accurate in the plane as the planar back end. A sensor pitched 3 deg down on its mount:
    told so (``sensor_pitch_deg``), the 3D back end turns the detections into the robot's level
    frame and is as good as level; the planar one takes the sensor as level and is 3x worse
    (measured 0.045 against 0.015 m)."""
    pytest.importorskip("gtsam")
    from echomark.localize import DetectorModel, LocalizerConfig, place_landmarks, simulate_detections
    from echomark.localize.run import attitude_summary, localize_sequence

    truth = robot_path("loop", length_m=40.0)
    world = place_landmarks(truth, 5, seed=0, height_m=(0.3, 2.0))
    dets = simulate_detections(truth, world, seed=2, model=DetectorModel(elevation_sigma_deg=0.9))
    inc = OdometryModel().increments(truth, seed=1)
    start = (truth.x[0], truth.y[0], truth.yaw[0])
    start_cov = np.diag([0.05**2, 0.05**2, np.deg2rad(2.0) ** 2])

    def run(backend, detections, config):
        est, _, pairs, _, loc = localize_sequence(world, start, start_cov, inc, detections, backend=backend,
                                                  config=config, progress=False)
        return ate(est[:, :2], truth.xy), sum(map(len, pairs)), attitude_summary(loc)

    planar = run("gtsam", dets, LocalizerConfig())
    level = run("gtsam3d", dets, LocalizerConfig())
    assert abs(level[2]["sensor_height_estimate_m"] - 0.5) < 0.02
    assert abs(level[2]["pitch_estimate_deg"]) < 0.2 and abs(level[2]["roll_estimate_deg"]) < 0.2
    assert level[0] < 0.03 and level[0] < 1.2 * planar[0] and level[1] == planar[1]
    pitched = [[_pitched(d, -3.0) for d in ds] for ds in dets]
    told = LocalizerConfig(sensor_height_m=0.5, sensor_pitch_deg=-3.0)
    planar_pitched = run("gtsam", pitched, told)
    told_3d = run("gtsam3d", pitched, told)
    assert told_3d[0] < 0.025 and told_3d[0] < 0.5 * planar_pitched[0], (told_3d, planar_pitched)
    assert abs(told_3d[2]["sensor_height_estimate_m"] - 0.5) < 0.02
    # a 2D front end (no elevations): horizontal factors only, the planar result, no height claimed
    flat = simulate_detections(truth, world, seed=2)
    planar_2d, in_3d = run("gtsam", flat, LocalizerConfig()), run("gtsam3d", flat, LocalizerConfig())
    assert abs(in_3d[0] - planar_2d[0]) < 0.002 and in_3d[1] == planar_2d[1]
    assert in_3d[2]["sensor_height_estimate_m"] is None


@pytest.mark.parametrize("bad", [dict(seed_every=0), dict(prune_share=1.0), dict(max_hypotheses=0),
                                 dict(min_dishes=0), dict(circle_step_deg=float("nan")), dict(reseed_after=-5)])
def test_a_relocaliser_with_a_bad_setting_says_which(bad):
    from echomark.localize import place_landmarks
    from echomark.localize.relocalize import Relocalizer

    world = place_landmarks(robot_path("loop", length_m=20.0), 3, seed=0)
    name = next(iter(bad))
    with pytest.raises(InputError, match=name):
        Relocalizer(world, **bad)


def test_reacquisition_takes_no_ghost():
    """A dish 3 m ahead and 18 deg off the dead-reckoned heading: reacquire() finds the turn
    scale that explains its direct echo, but not from the same echo flagged as a ghost (heard by
    way of the floor: its floor paths fit wrong dishes too easily, as in the rendered corridor
    of seed 3, where one fixed the pose 40 deg off)."""
    from echomark.localize import Detection, LocalizerConfig, MapLandmark
    from echomark.localize.backend import reacquire
    from echomark.localize.measurements import default_confusion

    world = LandmarkMap((MapLandmark("a", "R30", (3.0, 0.0, 0.8), 180.0),))
    # a 180 deg turn on the spot reported 10 % large (198 deg): the dish, truly dead ahead after
    # it, appears 18 deg to the left of where dead reckoning points
    increments = [(0.0, 0.0, np.deg2rad(198.0))]
    start = (0.0, 0.0, np.pi)
    det = Detection(3.0, 0.0, np.diag([0.012**2, np.deg2rad(0.8) ** 2]), "R30", 0.9, 0.0)
    cfg = LocalizerConfig(sensor_height_m=0.5)
    found = reacquire(world, start, increments, [det], scale_bias=0.0, confusion=default_confusion(), config=cfg)
    assert found is not None
    match, pose, _, turn_scale = found
    assert match.landmark == 0 and match.detection == 0
    assert abs(np.rad2deg((pose[2] + np.pi) % (2 * np.pi) - np.pi)) < 2.0 and abs(turn_scale - 0.1) < 0.03
    ghost = replace(det, ghost=True)
    assert reacquire(world, start, increments, [ghost], scale_bias=0.0, confusion=default_confusion(), config=cfg) is None
    # the direct one is found beside a ghost, and its index is its own in the list given
    found = reacquire(world, start, increments, [ghost, det], scale_bias=0.0, confusion=default_confusion(), config=cfg)
    assert found is not None and found[0].detection == 1


@pytest.mark.parametrize("path,seed", [("figure8", 0), ("corridor", 2)])
@pytest.mark.slow
def test_the_kidnapped_robot_finds_itself(path, seed):
    """Dropped 300-400 measurements into the path with no idea where: the hypotheses seeded on
    the circles around the dishes its detections could be converge to the true pose within a few
    centimetres once three dishes agree (13-20 m of driving); against another building's map it
    never claims a pose (with two dishes enough, it did, 4 of 9 paths), nor against a map whose
    dishes are all the neighbour radius of the true ones."""
    from echomark.localize import OdometryModel, place_landmarks, simulate_detections
    from echomark.localize.relocalize import Relocalizer

    truth = robot_path(path)
    world = place_landmarks(truth, 10, seed=seed)
    dets = simulate_detections(truth, world, seed=seed + 2)
    inc = OdometryModel().increments(truth, seed=seed + 1)
    start = 300 + 50 * seed

    def drive(world_map, **kw):
        rl = Relocalizer(world_map, **kw)
        for i in range(start, len(truth)):
            pose = rl.step(None if i == start else inc[i - 1], dets[i])
            if pose is not None:
                return i, pose
        return None

    i, pose = drive(world)
    assert np.hypot(pose[0] - truth.x[i], pose[1] - truth.y[i]) < 0.1
    assert abs((pose[2] - truth.yaw[i] + np.pi) % (2 * np.pi) - np.pi) < np.deg2rad(2)
    assert (i - start) * 0.5 / 7.1 < 21.0  # metres driven before it is sure
    assert drive(place_landmarks(robot_path("loop"), 10, seed=5)) is None
    # every mapped dish turned into its neighbour radius: the detections still fit the geometry
    # through the confusion matrix, but a pose no detection's own class supports is not claimed
    from dataclasses import replace

    from echomark.schema import CLASS_NAMES

    def neighbour(name):
        k = CLASS_NAMES.index(name)
        return CLASS_NAMES[k + 1 if k < 9 else k - 1]

    shifted = LandmarkMap([replace(lm, class_name=neighbour(lm.class_name)) for lm in world.landmarks])
    assert drive(shifted) is None
    wrong = drive(shifted, min_exact_share=0.0)  # without the rule it is claimed, at the right place
    assert wrong is not None and np.hypot(wrong[1][0] - truth.x[wrong[0]], wrong[1][1] - truth.y[wrong[0]]) < 0.3


# -- recorded data (--recordings --odometry) ----------------------------------------------------

def test_pose_csv_round_trips_and_bad_ones_say_what_is_wrong(tmp_path):
    import io

    from echomark.localize import read_trajectory_csv, write_trajectory_csv

    t = np.array([10.0, 10.5, 11.0])
    poses = np.array([[0.0, 0.0, 0.0], [0.5, 0.1, 0.2], [1.0, 0.3, -3.1]])
    back = read_trajectory_csv(write_trajectory_csv(tmp_path / "p.csv", t, poses))
    assert np.allclose(np.stack([back.x, back.y, back.yaw], 1), poses) and np.allclose(back.t_s, t)
    for text, match in [("", "empty"), ("t,x,y\n0,0,0\n", "no column"), ("t,x,y,yaw\n0,0,0,0\n", "at least two"),
                        ("t,x,y,yaw\n0,0,0,0\n0,1,0,0\n", "do not rise"), ("t,x,y,yaw\n0,0,0,0\n1,a,0,0\n", "line 3"),
                        ("t,x,y,yaw\n0,0,0,0\n1,nan,0,0\n", "not finite")]:
        with pytest.raises(InputError, match=match):
            read_trajectory_csv(io.StringIO(text))


def test_odometry_interpolated_at_the_measurements_gives_back_the_motion():
    from echomark.localize.recorded import interpolate_poses, relative_increments

    truth = robot_path("figure8", length_m=30.0, rate_hz=7.1)
    odo = dead_reckon(OdometryModel().increments(truth, seed=3), (truth.x[0], truth.y[0], truth.yaw[0]))
    odo = type(odo)(truth.t_s, odo.x, odo.y, odo.yaw)
    at = interpolate_poses(odo, truth.t_s)  # on the odometry's own samples: the poses themselves
    assert np.allclose(at[:, :2], odo.xy) and np.allclose(np.cos(at[:, 2] - odo.yaw), 1.0)
    again = dead_reckon(relative_increments(at), at[0])
    assert np.allclose(again.xy, odo.xy, atol=1e-9)
    mid = interpolate_poses(odo, (truth.t_s[:-1] + truth.t_s[1:]) / 2)  # half way: between the neighbours
    assert np.allclose(mid[:, :2], (odo.xy[:-1] + odo.xy[1:]) / 2)


@pytest.mark.slow
def test_a_saved_drive_localises_again_as_recorded_data_from_h5_and_from_mcap(tmp_path, capsys):
    import json

    from echomark import cli
    from echomark.localize import read_trajectory_csv

    common = ["--path", "loop", "--length-m", "12", "--rate-hz", "1.5", "--landmarks", "3", "--json"]
    assert cli.main(["localize", "--demo", *common, "--save-drive", str(tmp_path / "h5")]) == 0
    demo = json.loads(capsys.readouterr().out)
    d = tmp_path / "h5"
    # the robot's sensor height (0.5 m in the demo) lets the detector drop the dishes' floor echoes
    assert cli.main(["localize", "--recordings", str(d / "measurements"), "--map", str(d / "map.json"), "--odometry",
                     str(d / "odometry.csv"), "--truth", str(d / "truth.csv"), "--json", "--out", str(d / "est.csv"),
                     "--plot", str(d / "est.png"), "--sensor-height-m", "0.5"]) == 0
    rec = json.loads(capsys.readouterr().out)
    # the same measurements, odometry and map: the same answer as the demo that made them
    assert rec["measurements"] == demo["measurements"] and rec["associations"] == demo["associations"] > 0
    assert rec["ate_m"] == pytest.approx(demo["ate_m"], abs=1e-6) and rec["wrong_associations"] == 0
    assert rec["ate_m"] < rec["odometry_ate_m"] / 5
    est = read_trajectory_csv(d / "est.csv")
    assert len(est) == rec["measurements"] and (d / "est.png").stat().st_size > 0

    # the sensor's own format: raw PDM frames in an MCAP log (sigma-delta encoded, decoded again)
    assert cli.main(["localize", "--demo", *common, "--save-drive", str(tmp_path / "mc"), "--drive-format", "mcap"]) == 0
    capsys.readouterr()
    m = tmp_path / "mc"
    assert cli.main(["localize", "--recordings", str(m / "measurements.mcap"), "--map", str(m / "map.json"),
                     "--odometry", str(m / "odometry.csv"), "--truth", str(m / "truth.csv"), "--json",
                     "--sensor-height-m", "0.5"]) == 0
    mc = json.loads(capsys.readouterr().out)
    assert mc["measurements"] == demo["measurements"] and mc["wrong_associations"] == 0
    assert mc["associations"] > 0 and mc["ate_m"] < mc["odometry_ate_m"] / 3

    # no truth: no ATE, and it says so; recordings without --odometry are refused
    assert cli.main(["localize", "--recordings", str(d / "measurements"), "--map", str(d / "map.json"), "--odometry",
                     str(d / "odometry.csv")]) == 0
    assert "no ground truth" in capsys.readouterr().out
    assert cli.main(["localize", "--recordings", str(d / "measurements"), "--map", str(d / "map.json")]) == 2
    assert "--odometry" in capsys.readouterr().err
    assert cli.main(["localize", "--demo", "--recordings", str(d)]) == 2
    # the demo renders its sensor 0.5 m up: another height is refused, not ignored
    assert cli.main(["localize", "--demo", *common, "--sensor-height-m", "1.0"]) == 2
    assert "0.5 m up" in capsys.readouterr().err
    # the recorded data's options are refused with --demo (it simulates its sensor and air), not ignored
    assert cli.main(["localize", "--demo", *common, "--layout", "ertis-v3d1", "--temperature-c", "5"]) == 2
    err = capsys.readouterr().err
    assert "--layout, --temperature-c describe recorded data" in err and "drop --layout and --temperature-c" in err
    assert cli.main(["localize", "--demo", *common, "--odometry", str(d / "odometry.csv")]) == 2
    assert "--odometry describes recorded data" in capsys.readouterr().err
    assert cli.main(["localize", "--recordings", str(d / "measurements"), "--map", str(d / "map.json"), "--odometry",
                     str(d / "odometry.csv"), "--save-drive", str(tmp_path / "again")]) == 2
    assert "--save-drive" in capsys.readouterr().err and not (tmp_path / "again").exists()
    # ... and the demo's drive options with recorded data (they would be ignored)
    assert cli.main(["localize", "--recordings", str(d / "measurements"), "--map", str(d / "map.json"), "--odometry",
                     str(d / "odometry.csv"), "--path", "loop", "--seed", "3"]) == 2
    assert "--path, --seed set up the demo's simulated drive" in capsys.readouterr().err


# -- landmark placement from a floor plan --------------------------------------------------------

def _brute_force_best(positions, conf, together_m):
    import itertools

    from echomark.localize.placement import _pairs, _score

    sym = conf + conf.T
    pairs = _pairs(positions, together_m)
    return min(_score(np.array(c), pairs, sym) for c in itertools.product(range(10), repeat=len(positions)))


def test_placement_keeps_dishes_seen_together_apart_and_reports_the_confusion():
    from echomark.localize.measurements import default_confusion
    from echomark.localize.placement import _pairs, _score, assign_classes

    conf = default_confusion()
    rng = np.random.default_rng(4)
    pos = rng.uniform(0, 20, (30, 2))  # a hall with 30 mounts
    p = assign_classes(pos, conf, together_m=6.0, seed=1)
    d = np.hypot(*(pos[:, None] - pos[None]).transpose(2, 0, 1))
    close = [(a, b) for a in range(30) for b in range(a + 1, 30) if d[a, b] < 6.0]
    assert p.pairs_seen_together == len(close) > 30
    # no two dishes of one class stand together (the class could not tell them apart) ...
    assert all(p.classes[a] != p.classes[b] for a, b in close)
    # ... and far fewer confusable neighbours than classes drawn at random
    pairs, sym = _pairs(pos, 6.0), conf + conf.T
    random = np.median([_score(rng.integers(0, 10, 30), pairs, sym) for _ in range(50)])
    assert p.expected_confusion < 0.1 * random
    assert sum(p.per_landmark) == pytest.approx(p.expected_confusion)  # each pair, both ways
    # eleven mounts all seen together: one class must repeat (ten classes), and only one does
    ring = np.stack([np.cos(np.arange(11) / 11 * 2 * np.pi), np.sin(np.arange(11) / 11 * 2 * np.pi)], 1)
    q = assign_classes(ring, conf, together_m=6.0, seed=0)
    assert len(set(q.classes)) == 10 and q.expected_confusion > 2 * conf[0, 0]


def test_placement_is_optimal_on_small_plans_with_a_real_confusion_matrix():
    from echomark.localize.placement import assign_classes

    rng = np.random.default_rng(0)
    conf = rng.dirichlet(np.ones(10) * 0.3, size=10) * 0.3 + np.eye(10) * 0.7  # errors anywhere, not only neighbours
    pos = np.array([[0, 0], [1, 0], [0, 1], [1, 1], [5, 5]], float)
    p = assign_classes(pos, conf, together_m=2.0, seed=0)
    assert p.expected_confusion == pytest.approx(_brute_force_best(pos[:4], conf, 2.0))


def test_place_command_writes_a_map_from_a_plan_and_a_report(tmp_path, capsys):
    import json

    from echomark import cli
    from echomark.localize import LandmarkMap

    plan = {"landmarks": [{"id": f"M{k}", "position_m": [2.0 * k, 0.0, 0.8], "facing_deg": 90} for k in range(8)]}
    (tmp_path / "plan.json").write_text(json.dumps(plan))
    cm = np.eye(11) * 90 + np.eye(11, k=1) * 10  # the classifier takes each class for the next one 10 % of the time
    (tmp_path / "report.json").write_text(json.dumps({"confusion": cm.tolist()}))
    assert cli.main(["place", "--plan", str(tmp_path / "plan.json"), "--out", str(tmp_path / "map.json"),
                     "--confusion", str(tmp_path / "report.json"), "--together-m", "3", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    world = LandmarkMap.from_json(tmp_path / "map.json")
    assert [lm.id for lm in world.landmarks] == [f"M{k}" for k in range(8)] and r["expected_confusion"] == 0.0
    radii = [int(lm.class_name[1:]) for lm in world.landmarks]
    assert all(abs(a - b) != 5 for a, b in zip(radii, radii[1:]))  # neighbours on the plan, not in radius
    (tmp_path / "bad.json").write_text(json.dumps({"confusion": [[1, 2]]}))
    assert cli.main(["place", "--plan", str(tmp_path / "plan.json"), "--out", str(tmp_path / "m2.json"),
                     "--confusion", str(tmp_path / "bad.json")]) == 2
    assert "11 x 11" in capsys.readouterr().err


@pytest.mark.parametrize("dish_h,sensor_h", [(0.8, 0.5), (0.3, 1.2), (2.0, 0.4)])
def test_floor_paths_are_the_image_methods(dish_h, sensor_h):
    """Each floor path's horizontal range and elevation from its reflection point, built here
    from the geometry (the floor point on the line to the image), against `path_range`; and
    `direct_range` takes every path back to the dish's distance."""
    from echomark.localize.measurements import PATHS, direct_range, path_range

    for d in (0.3, 1.0, 2.5, 6.0):
        sensor, dish = np.array([0.0, 0.0, sensor_h]), np.array([d, 0.0, dish_h])
        image = dish * [1, 1, -1]
        t = sensor_h / (sensor_h + dish_h)
        floor_point = sensor + t * (image - sensor)
        assert abs(floor_point[2]) < 1e-12
        r = np.linalg.norm(dish - sensor)
        bounce = np.linalg.norm(floor_point - sensor) + np.linalg.norm(dish - floor_point)  # = the image's distance
        half = (r + bounce) / 2  # one leg direct, one by the floor: the detector's range
        to_dish, to_floor = (dish - sensor) / r, (floor_point - sensor) / np.linalg.norm(floor_point - sensor)
        expected = {"direct": (r, to_dish), "floor": (half, to_dish), "floor-image": (half, to_floor),
                    "image": (bounce, to_floor)}
        heights = dict(dish_height_m=dish_h, sensor_height_m=sensor_h)
        for path in PATHS:
            rng_m, u = expected[path]
            horizontal, el = path_range(d, path, **heights)
            assert abs(horizontal - rng_m * np.hypot(u[0], u[1])) < 1e-12
            assert abs(el - np.arctan2(u[2], np.hypot(u[0], u[1]))) < 1e-12
            assert abs(direct_range(float(horizontal), path, **heights) - d) < 1e-9


def test_a_dish_heard_only_by_way_of_the_floor_is_still_that_dish():
    """A dish 3 m ahead, 0.3 m above a sensor 0.5 m up, heard only by the floor path (0.127 m
    long): with the sensor's height the association takes it as that path and measures the dish's
    own distance; without it the long echo fails the gate. A ghost the detector flagged is only
    ever a floor path (left out without the height; at the direct range it fits no path)."""
    from echomark.localize import Detection, LocalizerConfig, MapLandmark, associate
    from echomark.localize.measurements import default_confusion, path_range

    world = LandmarkMap((MapLandmark("L1", "R30", (3.0, 0.0, 0.8), 180.0),))
    pose, cov = np.zeros(3), np.diag([0.01**2, 0.01**2, np.deg2rad(0.5) ** 2])
    sig = np.diag([0.012**2, np.deg2rad(0.77) ** 2])
    rho, el = path_range(3.0, "floor", dish_height_m=0.8, sensor_height_m=0.5)
    floor_echo = Detection(float(rho), 0.0, sig, "R30", 0.9, 0.0, float(el), np.deg2rad(0.77))
    known, unknown = LocalizerConfig(sensor_height_m=0.5), LocalizerConfig()
    run = lambda det, cfg: associate(pose, cov, [det], world, confusion=default_confusion(), config=cfg)  # noqa: E731
    (m,) = run(floor_echo, known)
    assert m.landmark == 0 and m.path == "floor" and abs(m.measured.range_m - 3.0) < 0.005
    assert run(floor_echo, unknown) == []
    direct = Detection(3.0, 0.0, sig, "R30", 0.9, 0.0, float(np.arctan2(0.3, 3.0)), np.deg2rad(0.77))
    (m,) = run(direct, known)
    assert m.path == "direct" and abs(m.measured.range_m - 3.0) < 0.005
    assert run(replace(floor_echo, ghost=True), unknown) == [] and run(replace(direct, ghost=True), known) == []
    assert run(replace(floor_echo, ghost=True), known)[0].path == "floor"
    # the image's elevation tells the two-bounce echo (at the dish's horizontal distance) from the direct one
    img = replace(direct, elevation_rad=float(np.arctan2(-1.3, 3.0)))
    (m,) = run(img, known)
    assert m.path == "image" and abs(m.measured.range_m - 3.0) < 0.005
    assert run(img, unknown)[0].path == "direct"  # without the height the elevation is not used
    # "empty" or an unknown class is no landmark: nothing to associate (it raised IndexError once)
    assert run(replace(direct, class_name="empty"), known) == [] and run(replace(direct, class_name="R99"), known) == []
    # a dish on the floor has no floor path; its direct echo still associates
    flat = LandmarkMap((MapLandmark("L1", "R30", (3.0, 0.0, 0.0), 180.0),))
    assert associate(pose, cov, [floor_echo], flat, confusion=default_confusion(), config=known) == []
    on_floor = replace(direct, elevation_rad=float(np.arctan2(-0.5, 3.0)))
    (m,) = associate(pose, cov, [on_floor], flat, confusion=default_confusion(), config=known)
    assert m.path == "direct" and abs(m.measured.range_m - 3.0) < 1e-9


@pytest.mark.parametrize("share", [0.5, 0.8])
def test_floor_echoes_localise_when_the_sensor_height_is_known(share):
    """Half or 80 % of the found dishes heard only by way of the floor (the stand-in's floor
    path, elevations measured to 0.77 deg): told the sensor's height, the localiser associates
    them as floor paths, none wrongly, and stays within 3 cm; without it, they fail the gate or
    pull the estimate off (measured 0.08 and 0.16 m against 0.01)."""
    from echomark.localize import LocalizerConfig
    from echomark.localize.measurements import DetectorModel

    model = DetectorModel(floor_echo_probability=share, elevation_sigma_deg=0.77)
    run = lambda h: run_localization(path="figure8", length_m=40.0, seed=3, backend="gtsam", progress=False,  # noqa: E731
                                     detector_model=model, config=LocalizerConfig(sensor_height_m=h)).summary
    known, unknown = run(0.5), run(None)
    assert known["wrong_associations"] == 0 and known["ate_m"] < 0.03
    assert known["floor_associations"] > 0.4 * share * known["detections"]
    assert unknown["floor_associations"] == 0 and unknown["ate_m"] > 4 * known["ate_m"]


def test_a_relocaliser_seeded_by_false_detections_starts_again():
    """The first three measurements with a detection hold only false ones (an R10 2 m ahead, on
    a map with no R10): every seed is wrong and, seeding from those alone, the bank never claims a
    pose; with ``reseed_after`` it starts again from later detections and finds the true one, and
    seeding on every ``seed_every`` measurements finds it sooner."""
    from echomark.localize import Detection, OdometryModel, place_landmarks, simulate_detections
    from echomark.localize.relocalize import Relocalizer

    truth = robot_path("figure8")
    world = place_landmarks(truth, 10, seed=0)
    assert "R10" not in world.class_names
    dets = simulate_detections(truth, world, seed=2)
    inc = OdometryModel().increments(truth, seed=1)
    start = 300
    fake = Detection(2.0, 0.0, np.diag([0.012**2, np.deg2rad(0.77) ** 2]), "R10", 0.9, 10.0)
    dets = [[fake] if start <= i < start + 3 else d for i, d in enumerate(dets)]

    def drive(**kw):
        rl = Relocalizer(world, **kw)
        for i in range(start, len(truth)):
            pose = rl.step(None if i == start else inc[i - 1], dets[i])
            if pose is not None:
                return i, pose, rl.reseeded
        return None

    assert drive(reseed_after=None, seed_every=None) is None
    i, pose, reseeded = drive(reseed_after=300, seed_every=None)
    assert reseeded == 1 and np.hypot(pose[0] - truth.x[i], pose[1] - truth.y[i]) < 0.1
    # seeding on from later detections (the default) finds it without starting again, sooner
    i_rolling, pose, reseeded = drive()
    assert reseeded == 0 and np.hypot(pose[0] - truth.x[i_rolling], pose[1] - truth.y[i_rolling]) < 0.1
    assert i_rolling < i - 200, (i_rolling, i)


def test_a_warehouse_aisle_has_shelves_behind_the_dishes_on_both_sides():
    """The corridor's aisle: shelf faces (walls) parallel to the path on both sides, each behind
    every dish on its side and clear of the path, in sections with cross aisles and uprights; a
    path that is not straight is refused, and so is an unknown layout."""
    from echomark.localize import place_landmarks
    from echomark.localize.rendered import aisle_shelves, building_scene

    truth = robot_path("corridor", length_m=40.0)
    world = place_landmarks(truth, 6, seed=1)
    shelves = aisle_shelves(truth, world)
    walls = [w for w in shelves if w["kind"] == "wall"]
    lateral = world.positions_m[:, 1] - truth.y.mean()  # the corridor runs along x
    for side in (1, -1):
        mine = [w for w in walls if (w["start_m"][1] - truth.y.mean()) * side > 0]
        assert len(mine) >= 3
        for w in mine:
            assert w["start_m"][1] == pytest.approx(w["end_m"][1])  # parallel to the path
            assert abs(w["start_m"][1] - truth.y.mean()) == pytest.approx(np.abs(lateral[lateral * side > 0]).max() + 0.5)
        spans = sorted((min(w["start_m"][0], w["end_m"][0]), max(w["start_m"][0], w["end_m"][0])) for w in mine)
        assert all(b[0] - a[1] == pytest.approx(1.0) for a, b in zip(spans, spans[1:]))  # cross aisles
        assert spans[0][0] < truth.x.min() and spans[-1][1] > truth.x.max()
    assert sum(w["kind"] == "leg" for w in shelves) == 2 * len(walls)
    scene = building_scene(truth, world, seed=1, layout="aisle")
    assert sum(c["kind"] == "wall" for c in scene.clutter) == len(walls)
    with pytest.raises(InputError, match="straight path"):
        aisle_shelves(robot_path("figure8", length_m=40.0), world)
    with pytest.raises(InputError, match="layout"):
        building_scene(truth, world, seed=1, layout="maze")


def test_a_building_with_rooms_has_doorways_where_the_path_passes():
    """The figure-eight's hall cut into rooms: every partition has a doorway at each place the
    path crosses it (and nowhere else), the sensor's room is the scene's room, and a dish in
    another room is heard only when the line to it passes a doorway."""
    from echomark.localize import place_landmarks
    from echomark.localize.rendered import DOOR_WIDTH_M, building_scene, scene_at, visible_through_doors

    truth = robot_path("figure8", length_m=89.0)
    world = place_landmarks(truth, 10, seed=0)
    building = building_scene(truth, world, seed=0, layout="rooms", n_rooms=3)
    walls, axis = building.truth["partitions"], building.truth["partition_axis"]
    assert axis == 0 and len(walls) == 2
    path = truth.xy + np.asarray(building.truth["shift_m"])
    for w in walls:
        side = np.sign(path[:, 0] - w["at_m"])
        crossings = path[np.flatnonzero(side[:-1] != side[1:]), 1]
        assert len(crossings) == len(w["doors"]) == 2  # a figure-eight's lobe: in and out
        for c, (lo, hi) in zip(sorted(crossings), w["doors"]):
            assert lo < c < hi and hi - lo == pytest.approx(DOOR_WIDTH_M)
        assert np.min(np.abs(world.positions_m[:, 0] + building.truth["shift_m"][0] - w["at_m"])) >= 0.6
    # straight through a doorway, through the wall beside it, over the doorway's lintel
    at, (lo, hi) = walls[0]["at_m"], walls[0]["doors"][0]
    mid = (lo + hi) / 2
    assert visible_through_doors((at - 2, mid, 0.5), (at + 2, mid, 0.5), walls, axis=0)
    assert not visible_through_doors((at - 2, mid, 0.5), (at + 2, mid + 3, 0.5), walls, axis=0)
    assert not visible_through_doors((at - 1, mid, 0.5), (at + 1, mid, 4.0), walls, axis=0)
    seen_counts = []
    for i in range(0, len(truth), 60):
        scene = scene_at(building, (truth.x[i], truth.y[i], truth.yaw[i]), sensor_height_m=0.5, seed=i)
        sensor = np.asarray(scene.sensor_position_m)
        edges = [0.0, walls[0]["at_m"], walls[1]["at_m"], building.room_m[0]]
        k = int(np.searchsorted(edges, path[i, 0]) - 1)
        assert scene.room_m[0] == pytest.approx(edges[k + 1] - edges[k]) and 0 < sensor[0] < scene.room_m[0]
        assert scene.room_m[1:] == building.room_m[1:]
        # the doorways of the partitions bounding this room are openings in its end planes
        bounding = ([walls[k - 1]] if k > 0 else []) + ([walls[k]] if k < len(walls) else [])
        assert len(scene.openings) == sum(len(w["doors"]) for w in bounding)
        assert all(o["plane"] in (0, 1) and o["hi"][1] == pytest.approx(2.1) for o in scene.openings)
        seen = scene.landmarks
        seen_counts.append(len(seen))
        # each dish kept is visible from the sensor through the doorways (world coordinates again)
        back = np.array([edges[k], 0.0, 0.0])
        for lm, _ in seen:
            assert visible_through_doors(sensor + back, np.asarray(lm["position_m"]) + back, walls, axis=0)
    assert min(seen_counts) < 10 and max(seen_counts) <= 10 and min(seen_counts) >= 1


def test_the_next_room_s_far_wall_is_heard_through_the_doorway():
    """Behind each doorway of the sensor's room, the next room's far plane (its other partition,
    or the hall's end wall) is a wall as wide as the doorway and as high, in the room's
    coordinates, less that partition's own doorway where the two overlap (it reflects nothing);
    a wall parallel to the partition echoes from the foot of the perpendicular, which passes the
    doorway exactly when the sensor stands in front of it."""
    from echomark.localize.rendered import DOOR_HEIGHT_M, next_room_walls

    walls = [{"at_m": 10.0, "doors": [(2.0, 3.2)]}, {"at_m": 20.0, "doors": [(2.5, 3.7)]}]
    edges = [0.0, 10.0, 20.0, 30.0]
    middle = next_room_walls(walls, edges, 1, axis=0, offset_m=10.0, reflection=0.8)
    assert [(w["start_m"], w["end_m"]) for w in middle] == [([-10.0, 2.0], [-10.0, 3.2]), ([20.0, 2.5], [20.0, 3.7])]
    assert all(w["kind"] == "wall" and w["height_m"] == DOOR_HEIGHT_M and w["reflection"] == 0.8 for w in middle)
    first = next_room_walls(walls, edges, 0, axis=0, offset_m=0.0, reflection=0.8)
    assert [(w["start_m"], w["end_m"]) for w in first] == [([20.0, 2.0], [20.0, 2.5])]  # the rest opens on
    across = next_room_walls(walls, edges, 2, axis=1, offset_m=20.0, reflection=0.5)
    assert [(w["start_m"], w["end_m"]) for w in across] == [([3.2, -10.0], [3.7, -10.0])]


@pytest.mark.slow
def test_a_rendered_drive_through_rooms_localises(capsys):
    """`localize --demo --building rooms` on a short corridor through two rooms (24 m there and
    back, 2 measurements a second: 97, 4 dishes): the dishes heard through the doorway and in the
    robot's own room associate, none wrongly."""
    import json

    from echomark.cli import main

    assert main(["localize", "--demo", "--path", "corridor", "--building", "rooms", "--length-m", "24", "--rate-hz", "2",
                 "--landmarks", "4", "--backend", "ekf", "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["building"] == "rooms" and s["measurements"] == 97
    assert s["associations"] >= 35 and s["wrong_associations"] == 0 and s["ate_m"] < 0.1 * s["odometry_ate_m"]  # 49; 0.020 vs 1.40 m


def test_a_building_s_partitions_are_drawn_with_their_doorways_open():
    from echomark.localize import place_landmarks
    from echomark.localize.rendered import building_scene, partition_segments

    truth = robot_path("corridor", length_m=40.0)
    world = place_landmarks(truth, 4, seed=0)
    building = building_scene(truth, world, seed=0, layout="rooms", n_rooms=2)
    (wall,) = building.truth["partitions"]
    segments = partition_segments(building)
    assert len(segments) == 2  # one doorway on the path: the wall on either side of it
    (a0, a1), (b0, b1) = segments
    x = wall["at_m"] - building.truth["shift_m"][0]
    assert a0[0] == a1[0] == b0[0] == b1[0] == pytest.approx(x)
    gap = b0[1] - a1[1]
    assert gap == pytest.approx(1.2) and a1[1] < truth.y[0] < b0[1]  # the path passes through it


def test_dishes_at_other_heights_keep_their_places_and_classes(tmp_path, capsys):
    from echomark.cli import main
    from echomark.localize import place_landmarks

    truth = robot_path("figure8", length_m=40.0)
    level = place_landmarks(truth, 6, seed=3)
    spread = place_landmarks(truth, 6, seed=3, height_m=(0.3, 2.0))
    assert level.class_names == spread.class_names
    assert np.allclose(level.positions_m[:, :2], spread.positions_m[:, :2]) and np.all(level.positions_m[:, 2] == 0.8)
    z = spread.positions_m[:, 2]
    assert np.all((z >= 0.3) & (z <= 2.0)) and np.ptp(z) > 0.5
    with pytest.raises(InputError, match="heights"):
        place_landmarks(truth, 6, seed=3, height_m=(2.0, 0.3))
    level.to_json(tmp_path / "map.json")
    assert main(["localize", "--demo", "--measurements", "simulated", "--map", str(tmp_path / "map.json"),
                 "--landmark-height-m", "0.3:2.0"]) == 2
    assert "a --map gives their heights itself" in capsys.readouterr().err
