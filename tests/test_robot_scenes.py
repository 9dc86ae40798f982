"""Scenes as a robot meets landmarks: several dishes, any bearing and height, poles and walls,
pitch and roll, the floor's ghost, a randomised sensor."""

import numpy as np
import pytest

from echomark.dataset.build import label_echoes, match_landmarks
from echomark.errors import InputError
from echomark.frontend import FrontEnd
from echomark.simulate.scene import (MIN_LANDMARK_SEPARATION_M, ROBOT_SCENE, Scene, SceneConfig, SensorModel,
                                     random_scene, render, scene_truth, sensor_rotation, truth_landmarks)

ROBOT = SceneConfig(**ROBOT_SCENE)


def test_paper_scenes_do_not_depend_on_the_robot_fields():
    """The robot fields draw from their own stream: the paper's first landmark, room and clutter
    are the same whatever they say."""
    paper = random_scene(5)
    more = random_scene(5, config=SceneConfig(n_landmarks=(3, 3), noise_excess_db=(0.0, 10.0)))
    assert more.landmark == paper.landmark and more.clutter == paper.clutter and more.room_m == paper.room_m
    assert len(more.more_landmarks) == 2 and not paper.more_landmarks
    assert paper.sensor == {} and "snr_dba" in more.sensor
    assert "landmarks" not in paper.truth and len(more.truth["landmarks"]) == 3


def test_robot_scenes_hold_what_they_promise():
    kinds, counts = set(), []
    for seed in range(40):
        s = random_scene(seed, config=ROBOT)
        marks = truth_landmarks(s.truth)
        counts.append(len(marks))
        pos = np.array([lm["position_m"] for lm, _ in s.landmarks])
        if len(pos) > 1:
            d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)[np.triu_indices(len(pos), 1)]
            assert d.min() >= MIN_LANDMARK_SEPARATION_M
        R = sensor_rotation(s.sensor_yaw_deg, s.sensor_pitch_deg, s.sensor_roll_deg)
        for (lm, mount), t in zip(s.landmarks, marks):
            kinds.add(mount.get("kind", "tripod"))
            local = R.T @ (np.asarray(lm["position_m"]) - s.sensor_position_m)
            assert np.linalg.norm(local) == pytest.approx(t["range_m"])
            assert 0.5 <= t["range_m"] <= 5.0 + 0.02 and -60.0 <= t["orientation_deg"] <= 60.0
            assert np.all(np.asarray(lm["position_m"]) > 0) and np.all(np.asarray(lm["position_m"]) < s.room_m)
            if mount.get("kind") == "wall":  # the plate's back on a side wall, its axis the wall's normal
                ax = mount["plane"] // 2
                at = 0.0 if mount["plane"] % 2 == 0 else s.room_m[ax]
                assert abs(lm["position_m"][ax] - at) < 0.05 and abs(abs(lm["axis"][ax]) - 1) < 1e-12
            else:
                assert abs(lm["tilt_deg"]) <= 15.0
        assert abs(s.sensor_pitch_deg) <= 10 and abs(s.sensor_roll_deg) <= 10
    assert kinds == {"tripod", "pole", "wall"}
    assert min(counts) == 1 and max(counts) == 4


def test_pitch_and_roll_keep_the_drawn_bearing_and_elevation_in_the_sensor_frame():
    cfg = SceneConfig(bearing_deg=(30.0, 30.0), elevation_deg=(-12.0, -12.0), sensor_pitch_deg=(8.0, 8.0),
                      sensor_roll_deg=(-9.0, -9.0))
    t = random_scene(21, config=cfg).truth
    assert t["azimuth_deg"] == pytest.approx(30.0, abs=1e-9) and t["elevation_deg"] == pytest.approx(-12.0, abs=1e-9)


def test_bad_robot_fields_are_refused():
    for bad in (dict(n_landmarks=(0, 2)), dict(n_landmarks=(3, 2)), dict(wall_fraction=0.7, pole_fraction=0.5),
                dict(tilt_deg=(-50.0, 0.0))):
        with pytest.raises(InputError):
            SceneConfig(**bad)


def test_every_landmark_is_labelled_once():
    s = random_scene(101, config=ROBOT)
    res = FrontEnd(grid="3d:1500").process(render(s))
    which = match_landmarks(res.echoes, s.truth, range_m=0.1, angle_deg=5.0)
    labels = label_echoes(res.echoes, s.truth, range_m=0.1, angle_deg=5.0)
    marks = truth_landmarks(s.truth)
    hit = which[which >= 0]
    assert len(hit) == len(set(hit.tolist())) >= 2  # each matched landmark takes one candidate
    assert [labels[i] for i in np.flatnonzero(which >= 0)] == [marks[j]["class_index"] for j in hit]
    assert np.all(labels[which < 0] == 10)


def _dish_over_floor(floor: bool) -> Scene:
    s_pos = np.array([3.0, 5.0, 1.0])
    lm = np.array([5.0, 5.0, 0.8])
    to = (s_pos - lm) / np.linalg.norm(s_pos - lm)
    axis = np.array([to[0], to[1], 0.0]) / np.hypot(to[0], to[1])
    scene = Scene(seed=2, room_m=(30.0, 10.0, 8.0), wall_reflection=0.9, sensor_position_m=tuple(s_pos),
                  sensor_yaw_deg=0.0, sensor_pitch_deg=0.0, temperature_c=20.0, humidity_pct=50.0,
                  source_level_db=105.0,
                  landmark=dict(class_index=8, radius_mm=50.0, tolerance_mm=0.0, position_m=lm.tolist(),
                                orientation_deg=0.0, axis=axis.tolist()),
                  mount=dict(kind="wall", plane=0), clutter=[], floor_multipath=floor)
    scene.truth = scene_truth(scene)
    return scene


def test_the_floor_makes_a_ghost_at_the_mirrored_elevation():
    """A dish 2 m ahead, 0.2 m below the sensor (1 m up): by way of the floor its echo also
    arrives from the dish's image under the floor, at elevation -atan(1.8 / 2) = -42 deg and the
    mean range of the two legs, (|E - P| + |P' - M|) / 2 = 2.35 m."""
    fe = FrontEnd(grid="3d:3000")
    quiet = SensorModel(gain_mismatch_db=0.0, delay_mismatch_s=0.0)
    ghost_el = -np.rad2deg(np.arctan2(1.8, 2.0))
    ghost_r = (np.hypot(2.0, 0.2) + np.hypot(2.0, 1.8)) / 2
    found = {}
    for floor in (False, True):
        res = fe.process(render(_dish_over_floor(floor), quiet))
        found[floor] = [e for e in res.echoes if abs(e.range_m - ghost_r) < 0.1 and abs(e.elevation_deg - ghost_el) < 4
                        and abs(e.azimuth_deg) < 5]
        direct = [e for e in res.echoes if abs(e.range_m - np.hypot(2.0, 0.2)) < 0.1 and abs(e.azimuth_deg) < 3]
        assert direct and abs(direct[0].elevation_deg + np.rad2deg(np.arctan2(0.2, 2.0))) < 2.0
    assert not found[False] and found[True]
    assert found[True][0].snr_db > 20


def test_the_floor_image_echoes_by_itself_at_its_own_distance():
    """Two bounces (emitter -> floor -> dish -> floor -> microphones): the image's monostatic echo,
    from the image (-42 deg) at its distance hypot(2, 1.8) = 2.69 m (plus the bowl's offset, as
    the direct echo's). Weaker than the one-bounce echo from the image by a second reflection, by
    the emitter's beam 42 deg down instead of 6 deg, and by the dish seen 42 deg off its axis
    instead of 24 deg: 10-20 dB, not 0 (a missing path) and not 30 (a wrong factor)."""
    quiet = SensorModel(gain_mismatch_db=0.0, delay_mismatch_s=0.0)
    bowl = 2.062 - np.hypot(2.0, 0.2)  # the direct echo's offset, measured without the floor
    res = FrontEnd(grid="3d:3000").process(render(_dish_over_floor(True), quiet))
    near = lambda r, el: [e for e in res.echoes if abs(e.range_m - r) < 0.03 and abs(e.elevation_deg - el) < 3  # noqa: E731
                          and abs(e.azimuth_deg) < 3]
    image = near(np.hypot(2.0, 1.8) + bowl, -42.0)
    one_bounce = near((np.hypot(2.0, 0.2) + np.hypot(2.0, 1.8)) / 2 + bowl, -42.0)
    assert image and one_bounce
    assert 10.0 < one_bounce[0].snr_db - image[0].snr_db < 20.0
    quiet_res = FrontEnd(grid="3d:3000").process(render(_dish_over_floor(False), quiet))
    assert not [e for e in quiet_res.echoes if abs(e.range_m - image[0].range_m) < 0.05 and e.elevation_deg < -30]


def test_a_scene_renders_with_its_own_sensor():
    s = random_scene(7, config=ROBOT)
    model = s.sensor_model()
    assert 49.0 <= model.snr_dba <= 64.0 and 0.02 <= model.direct_path_gain <= 0.25
    assert np.array_equal(render(s).signals, render(s, model).signals)
    assert not np.array_equal(render(s).signals, render(s, SensorModel()).signals)
    paper = random_scene(7)
    assert paper.sensor == {} and np.array_equal(render(paper).signals, render(paper, SensorModel()).signals)


def test_the_floor_ghost_is_recognised_as_one():
    """Both floor paths of the dish over the floor (previous test): the mirrored one is flagged by
    its geometry alone, the one from the dish's own direction (same floor range) through it; the
    dish itself is not. With the sensor's height known, anything under the floor is a ghost, the
    second path is found without the first, and a wrong height does not fit."""
    from echomark.detect import Landmark, floor_ghosts, landmark_position

    res = FrontEnd(grid="3d:3000").process(render(_dish_over_floor(True), SensorModel(gain_mismatch_db=0.0,
                                                                                      delay_mismatch_s=0.0)))
    as_landmark = lambda e: Landmark("R50", 50.0, e.range_m, e.azimuth_deg, e.elevation_deg, None, 0.9, e.snr_db,  # noqa: E731
                                     False, position_m=tuple(landmark_position(e.range_m, e.azimuth_deg,
                                                                               e.elevation_deg, 50.0)[0]))
    direct = next(e for e in res.echoes if abs(e.range_m - np.hypot(2.0, 0.2)) < 0.1 and abs(e.azimuth_deg) < 3)
    ghost = next(e for e in res.echoes if abs(e.range_m - 2.35) < 0.1 and e.elevation_deg < -35)
    second = next(e for e in res.echoes if abs(e.range_m - 2.35) < 0.1 and abs(e.elevation_deg + 5.7) < 4)
    others = [e for e in res.echoes[:10] if e not in (direct, ghost, second)]
    image = next(e for e in res.echoes if abs(e.range_m - 2.74) < 0.05 and e.elevation_deg < -35)
    others = [e for e in others if e is not image]
    flags = floor_ghosts([as_landmark(e) for e in [direct, ghost, second, image] + others])
    assert flags[:4] == [False, True, True, True]
    assert floor_ghosts([as_landmark(direct), as_landmark(image)]) == [False, True]  # by geometry alone
    assert floor_ghosts([as_landmark(ghost)]) == [False]  # alone it cannot be told by geometry
    assert floor_ghosts([as_landmark(ghost)], sensor_height_m=1.0) == [True]
    assert floor_ghosts([as_landmark(direct)], sensor_height_m=1.0) == [False]
    assert floor_ghosts([as_landmark(direct), as_landmark(second)], sensor_height_m=1.0) == [False, True]
    # a floor 2.5 m down: the echo at -1.6 m is above it, and it is not that floor's image either
    assert floor_ghosts([as_landmark(direct), as_landmark(ghost)], sensor_height_m=2.5) == [False, False]


def test_the_dish_s_floor_echo_from_its_own_direction_is_dropped_in_the_rendered_hall():
    """Seen in the kidnapped-robot runs: in the localisation demo's hall (sensor 0.5 m up) an R30
    2.18 m away was reported twice, the second 0.19 m behind and 5 deg above the first (its
    floor echo from its own direction, the direct echo's elevation pulled down by its floor
    paths). With the sensor height known it is flagged a ghost and dropped; 4 deg of elevation
    tolerance (before) missed it."""
    from echomark import Detector
    from echomark.detect import floor_ghosts, late_echoes
    from echomark.localize import place_landmarks, robot_path
    from echomark.localize.rendered import building_scene, scene_at

    truth = robot_path("figure8", length_m=89.0)
    building = building_scene(truth, place_landmarks(truth, 10, seed=0), seed=0)
    i = 42
    scene = scene_at(building, (truth.x[i], truth.y[i], truth.yaw[i]), sensor_height_m=0.5, seed=i)
    dish = next(t for t in scene.truth["landmarks"] if t["range_m"] < 3)
    assert dish["class_name"] == "R30" and dish["range_m"] == pytest.approx(2.18, abs=0.01)
    rec = render(scene)
    # every detection, the diffuse ones too (the floor paths' echoes are; the bundle sets them aside)
    kept = Detector("robot", sensor_height_m=0.5, ghosts="keep", min_plane_wave_fraction=0.0).detect(rec)
    at_dish = [lm for lm in kept if abs(lm.azimuth_deg - dish["azimuth_deg"]) < 4 and lm.class_name == "R30"]
    direct = min(at_dish, key=lambda lm: abs(lm.range_m - dish["range_m"]))
    late = next(lm for lm in at_dish if 0.1 < lm.range_m - direct.range_m < 0.25 and lm.elevation_deg > direct.elevation_deg)
    image = next(lm for lm in at_dish if abs(lm.range_m - dish["image_range_m"]) < 0.05)  # the two-bounce echo
    assert abs(direct.range_m - dish["range_m"]) < 0.05 and 4.0 < late.elevation_deg - direct.elevation_deg < 7.0
    assert image.elevation_deg < -25
    assert [lm.ghost for lm in (direct, late, image)] == [False, True, True]
    assert floor_ghosts([direct, late], sensor_height_m=0.5, elevation_tol_deg=4.0) == [False, False]
    # without the sensor's height: the image gives the floor, and so the late echo's range; and
    # without the image the late echo is still the dish's, from its direction (late_echoes)
    assert floor_ghosts([direct, late, image]) == [False, True, True]
    assert floor_ghosts([direct, late]) == [False, False] and late_echoes([direct, late]) == [False, True]
    for det in (Detector("robot", sensor_height_m=0.5), Detector("robot")):
        left = [lm.range_m for lm in det.detect(rec) if abs(lm.azimuth_deg - dish["azimuth_deg"]) < 4]
        assert direct.range_m in left and late.range_m not in left and image.range_m not in left


def test_the_floor_test_works_in_the_level_frame_of_a_pitched_sensor():
    """A dish 2 m ahead at the sensor's height, the floor 1 m below: its echo by way of the floor
    from its own direction comes at half the sum of its and its image's distance. Seen by a
    sensor pitched 10 deg, that echo is taken for another dish unless the detector is told the
    attitude; told, it is the dish's floor echo. Bad attitudes are refused."""
    from dataclasses import replace

    import numpy as np
    import pytest

    from echomark import Detector
    from echomark.detect import Landmark, floor_ghosts
    from echomark.dsp.grids import angles_of, unit_vectors
    from echomark.errors import InputError
    from echomark.simulate.scene import sensor_rotation

    r_floor = (2.0 + np.hypot(2.0, 2.0)) / 2
    dish = Landmark("R50", 50.0, 2.0, 0.0, 0.0, None, 0.99, 60.0, False, position_m=(2.0, 0.0, 0.0))
    late = Landmark("R50", 50.0, r_floor, 0.0, 0.0, None, 0.9, 40.0, False, position_m=(r_floor, 0.0, 0.0))
    R = sensor_rotation(0.0, 10.0, 0.0)  # sensor -> level

    def seen_pitched(lm):
        az, el = angles_of(R.T @ unit_vectors(lm.azimuth_deg, lm.elevation_deg).reshape(3))
        return replace(lm, azimuth_deg=float(az), elevation_deg=float(el), position_m=tuple(R.T @ np.array(lm.position_m)))

    seen = [seen_pitched(dish), seen_pitched(late)]
    assert seen[0].elevation_deg == pytest.approx(-10.0)
    assert floor_ghosts([dish, late], sensor_height_m=1.0) == [False, True]  # level: known
    assert floor_ghosts(seen, sensor_height_m=1.0) == [False, False]
    assert floor_ghosts(seen, sensor_height_m=1.0, sensor_pitch_deg=10.0) == [False, True]
    det = Detector(sensor_height_m=1.0, sensor_pitch_deg=10.0, sensor_roll_deg=-3.0)
    assert (det.sensor_pitch_deg, det.sensor_roll_deg) == (10.0, -3.0)
    with pytest.raises(InputError, match="sensor_pitch_deg"):
        Detector(sensor_pitch_deg=90.0)
    with pytest.raises(InputError, match="sensor_roll_deg"):
        Detector(sensor_roll_deg="level")
