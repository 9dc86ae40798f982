"""Scenes, rendering and the batch simulator, on small landmarks and sparse rooms (CI-sized)."""

import json

import numpy as np
import pytest

from echomark import FrontEnd
from echomark.errors import InputError
from echomark.sensor import load_recording
from echomark.simulate.batch import simulate_dataset
from echomark.simulate.scene import Scene, SceneConfig, SensorModel, random_scene, render, scene_truth

SMALL = SceneConfig(classes_mm=(10, 15), n_legs=(0, 1), n_boxes=(0, 1), n_points=(0, 3))


def _clean_scene(radius_mm=15.0, range_m=1.5, gamma=0.0):
    """A landmark alone in a large room, the sensor facing it."""
    s_pos = np.array([2.0, 5.0, 1.2])
    lm = s_pos + np.array([range_m, 0.0, 0.0])
    axis = np.array([-np.cos(np.deg2rad(gamma)), -np.sin(np.deg2rad(gamma)), 0.0])
    scene = Scene(seed=1, room_m=(30.0, 10.0, 8.0), wall_reflection=0.9, sensor_position_m=tuple(s_pos),
                  sensor_yaw_deg=0.0, sensor_pitch_deg=0.0, temperature_c=20.0, humidity_pct=50.0,
                  source_level_db=105.0,
                  landmark=dict(class_index=1, radius_mm=radius_mm, tolerance_mm=0.0, position_m=lm.tolist(),
                                orientation_deg=gamma, axis=axis.tolist()),
                  mount=dict(head_m=(lm - axis * 0.03 - [0, 0, 0.05]).tolist(), head_radius_m=0.03,
                             head_length_m=0.06),
                  clutter=[])
    scene.truth = scene_truth(scene)
    return scene


def test_scenes_and_recordings_are_deterministic_per_seed():
    a, b = random_scene(11, config=SMALL), random_scene(11, config=SMALL)
    assert a.to_dict() == b.to_dict()
    assert random_scene(12, config=SMALL).to_dict() != a.to_dict()
    ra, rb = render(a), render(b)
    assert np.array_equal(ra.signals, rb.signals)
    assert ra.provenance["truth"] == a.truth


def test_truth_is_the_landmark_seen_from_the_sensor():
    s = random_scene(5, config=SceneConfig(classes_mm=(10,), bearing_deg=(-20.0, -20.0), elevation_deg=(5.0, 5.0)))
    t = s.truth
    assert t["azimuth_deg"] == pytest.approx(-20.0, abs=1e-6) and t["elevation_deg"] == pytest.approx(5.0, abs=1e-6)
    assert 0.5 <= t["range_m"] <= 3.0 and -60 <= t["orientation_deg"] <= 60
    e = random_scene(5, empty=True, config=SMALL)
    assert e.landmark is None and e.truth["class_index"] == -1


def test_front_end_finds_the_simulated_landmark():
    scene = _clean_scene()
    rec = render(scene)
    res = FrontEnd().process(rec)
    t = scene.truth
    near = [e for e in res.echoes if abs(e.range_m - t["range_m"]) < 0.05 and abs(e.azimuth_deg) < 3]
    assert near, res.echoes[:5]
    # the strongest echo near the landmark is the landmark (+ its mount), far above the noise
    assert near[0].snr_db > 30


def test_sensor_noise_matches_the_datasheet_level():
    sensor = SensorModel()
    # -26 dBFS/Pa and 64 dB(A) SNR: -90 dBFS over 20 kHz, flat density over 225 kHz
    expected = 10 ** (-90 / 20) / np.sqrt(2) * np.sqrt(225e3 / 20e3)
    assert sensor.noise_rms == pytest.approx(expected)
    rec = render(_clean_scene(range_m=2.5))
    # after the floor echo (7 ms + the 2.5 ms call, 1.2 m below) and before the landmark (14.6 ms)
    quiet = rec.signals[:, int(10e-3 * 450e3):int(12.5e-3 * 450e3)]
    assert np.median(np.std(quiet, axis=1)) == pytest.approx(sensor.noise_rms, rel=0.1)


def test_batch_is_resumable_and_does_not_depend_on_workers(tmp_path):
    a = simulate_dataset(tmp_path / "a", n_scenes=3, seed=4, workers=1, empty_fraction=0.5, config=SMALL,
                         progress=False)
    first = load_recording(tmp_path / "a" / "scene_000001.h5").signals
    (tmp_path / "a" / "scene_000001.h5").unlink()
    (tmp_path / "a" / "scene_000002.h5.partial").write_bytes(b"half a file")
    b = simulate_dataset(tmp_path / "a", n_scenes=3, seed=4, workers=2, empty_fraction=0.5, config=SMALL,
                         progress=False)
    assert not list((tmp_path / "a").glob("*.partial"))
    assert np.array_equal(load_recording(tmp_path / "a" / "scene_000001.h5").signals, first)
    assert [s["truth"] for s in a["scenes"]] == [s["truth"] for s in b["scenes"]]
    man = json.loads((tmp_path / "a" / "manifest.json").read_text())
    assert man["n_scenes"] == 3 and len(man["scenes"]) == 3


def test_bin_output_decodes_and_carries_its_truth(tmp_path):
    m = simulate_dataset(tmp_path, n_scenes=1, seed=2, fmt="bin", empty_fraction=0.0, config=SMALL, progress=False)
    rec = load_recording(tmp_path / "scene_000000.bin")
    assert rec.signals.shape == (32, 16384)
    side = json.loads((tmp_path / "scene_000000.json").read_text())
    assert side["truth"] == m["scenes"][0]["truth"]


@pytest.mark.parametrize("kw, needle", [(dict(n_scenes=0), "scenes"), (dict(fmt="wav"), "format"),
                                        (dict(empty_fraction=1.5), "empty"), (dict(workers=0), "workers")])
def test_bad_batch_arguments(tmp_path, kw, needle):
    args = dict(n_scenes=1, seed=0, progress=False, config=SMALL)
    args.update(kw)
    with pytest.raises(InputError, match=needle):
        simulate_dataset(tmp_path, **args)


@pytest.mark.slow
def test_dask_cluster_writes_shards_and_joins_their_manifests(tmp_path):
    local = simulate_dataset(tmp_path / "local", n_scenes=4, seed=9, empty_fraction=0.5, config=SMALL, progress=False)
    dist = simulate_dataset(tmp_path / "dask", n_scenes=4, seed=9, empty_fraction=0.5, config=SMALL, progress=False,
                            scheduler="local:2")
    assert sorted(p.name for p in (tmp_path / "dask").iterdir()) == ["echomark-run.json", "manifest.json", "shard_000",
                                                                     "shard_001"]
    assert json.loads((tmp_path / "dask" / "shard_001" / "manifest.json").read_text())["shard"] == "shard_001"
    assert [s["truth"] for s in dist["scenes"]] == [s["truth"] for s in local["scenes"]]
    f = dist["scenes"][3]["file"]
    assert f.startswith("shard_001/")
    assert np.array_equal(load_recording(tmp_path / "dask" / f).signals,
                          load_recording(tmp_path / "local" / "scene_000003.h5").signals)


def test_impossible_poses_and_sensors_are_refused():
    with pytest.raises(InputError, match="behind"):
        SceneConfig(bearing_deg=(80.0, 120.0))
    with pytest.raises(InputError, match="range"):
        SceneConfig(range_m=(-1.0, 2.0))
    with pytest.raises(InputError, match="radius"):
        SensorModel(emitter_radius_m=0.0)


def test_microphone_directivity_and_emitter_response_shape_the_echo():
    scene = _clean_scene()
    flat = render(scene).signals
    tilted = render(scene, SensorModel(emitter_response_db=((15e3, 90e3), (0.0, -12.0)))).signals
    # the emitter loses up to 12 dB toward 90 kHz: every echo is weaker, the noise is not
    assert np.std(tilted[:, 4000:7000]) < np.std(flat[:, 4000:7000])
    # an on-axis landmark is unchanged by the microphones' directivity (0 deg off their axis)
    directive = render(scene, SensorModel(mic_port_radius_m=0.5e-3)).signals
    sl = slice(int(8.5e-3 * 450e3), int(10e-3 * 450e3))
    assert np.allclose(np.std(directive[:, sl]), np.std(flat[:, sl]), rtol=0.05)


def test_class_index_is_the_paper_class_for_a_subset_of_radii():
    cfg = SceneConfig(classes_mm=(30.0,))
    assert random_scene(3, config=cfg).truth["class_index"] == 4  # R30 is the fifth class


def test_each_room_image_source_is_rendered_once_with_the_image_method_amplitude():
    from echomark.simulate.scene import SceneRenderer

    scene = _clean_scene()
    scene.landmark = None
    scene.room_m = (3.0, 2.5, 2.4)  # small enough for every corner to arrive inside the record
    scene.sensor_position_m = (1.1, 1.3, 1.0)
    scene.mount = dict(head_m=[2.9, 2.4, 2.3], head_radius_m=0.01, head_length_m=0.02)
    r = SceneRenderer(scene)
    images = r.room_images()
    orders = [len(seq) for seq, _ in images]
    assert orders.count(1) == 6 and orders.count(2) == 12  # 3 x 4 corners: x-y, x-z, y-z edges
    positions = np.array([img for _, img in images])
    assert len(np.unique(positions.round(9), axis=0)) == 18
    # the corner x=0, y=0: the emitter mirrored in both planes, one path of amplitude R^2 / L
    E = r.emitter
    corner = np.array([-E[0], -E[1], E[2]])
    L = np.linalg.norm(r.mics - corner, axis=1)
    at_corner = [k for k, tau in enumerate(r.paths.tau) if np.allclose(tau, L / r.c, rtol=0, atol=1e-12)]
    assert len(at_corner) == 1
    k = at_corner[0]
    np.testing.assert_allclose(r.paths.A[k], 1 / L, rtol=1e-12)
    d = r.mics.mean(axis=0) - corner
    d[:2] *= -1
    expected_F = 0.9**2 * r.emitter_directivity(d) * np.exp(-r.alpha_np * L.mean())
    np.testing.assert_allclose(r.paths.F[k], expected_F, rtol=1e-12)


def test_a_folder_of_one_seed_refuses_another_and_a_second_writer(tmp_path, capsys):
    import os

    from echomark._runs import LOCK
    from echomark.cli import main

    out = tmp_path / "sim"
    assert main(["simulate", "--scenes", "2", "--out", str(out), "--seed", "11", "--quiet"]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert main(["simulate", "--scenes", "2", "--out", str(out), "--seed", "12", "--quiet"]) == 2
    assert "seed = 11, not 12" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # nothing touched
    # more scenes of the same seed resume into it
    assert main(["simulate", "--scenes", "3", "--out", str(out), "--seed", "11", "--quiet"]) == 0
    assert all((out / n).read_bytes() == b for n, b in before.items() if n.startswith("scene_"))
    (out / LOCK).write_text(str(os.getppid()))  # another live run holds the folder
    assert main(["simulate", "--scenes", "3", "--out", str(out), "--seed", "11", "--quiet"]) == 2
    assert "another echomark run" in capsys.readouterr().err


def test_a_killed_simulation_resumes_to_the_same_files(tmp_path):
    """SIGKILL in the middle of a run: the rerun gives the same scenes as an uninterrupted run."""
    import signal
    import subprocess
    import sys
    import time

    whole, cut = tmp_path / "whole", tmp_path / "cut"
    simulate_dataset(whole, n_scenes=6, seed=5, config=SMALL, progress=False)
    code = (f"from echomark.simulate.batch import simulate_dataset; from echomark.simulate.scene import SceneConfig; "
            f"simulate_dataset({str(cut)!r}, n_scenes=6, seed=5, progress=False, "
            f"config=SceneConfig(classes_mm=(10, 15), n_legs=(0, 1), n_boxes=(0, 1), n_points=(0, 3)))")
    proc = subprocess.Popen([sys.executable, "-c", code])
    deadline = time.time() + 120
    while time.time() < deadline and len(list(cut.glob("scene_*.h5"))) < 2:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert len(list(cut.glob("scene_*.h5"))) < 6  # it really was cut short
    simulate_dataset(cut, n_scenes=6, seed=5, config=SMALL, progress=False)  # the stale lock is taken over
    for i in range(6):
        a, b = load_recording(whole / f"scene_{i:06d}.h5"), load_recording(cut / f"scene_{i:06d}.h5")
        assert np.array_equal(a.signals, b.signals) and a.provenance["truth"] == b.provenance["truth"]
    assert not list(cut.glob("*.partial"))


def test_a_wall_echoes_as_the_rooms_own_plane_and_only_where_its_specular_point_lies_on_it():
    """A 10 x 8 m wall 2 m ahead (clutter kind "wall") in an otherwise anechoic room gives the
    recording that the room's own end wall, 2 m ahead with the same reflection, gives: the same
    samples over its echo (the image method either way). Moved aside so that the specular point
    falls off it, it gives nothing."""
    s_pos = (3.0, 10.0, 4.0)

    def scene(room_m, reflection, clutter):
        return Scene(seed=1, room_m=room_m, wall_reflection=reflection, sensor_position_m=s_pos, sensor_yaw_deg=0.0,
                     sensor_pitch_deg=0.0, temperature_c=20.0, humidity_pct=50.0, source_level_db=105.0,
                     landmark=None, mount=dict(kind="wall"), clutter=clutter)  # no mount

    wall = dict(kind="wall", start_m=[5.0, 5.0], end_m=[5.0, 15.0], height_m=8.0, reflection=0.8)
    room_end = render(scene((5.0, 20.0, 8.0), 0.8, []), noise_seed=4).signals
    partition = render(scene((30.0, 20.0, 8.0), 0.0, [wall]), noise_seed=4).signals
    aside = render(scene((30.0, 20.0, 8.0), 0.0, [dict(wall, start_m=[5.0, 11.0], end_m=[5.0, 15.0])]),
                   noise_seed=4).signals
    nothing = render(scene((30.0, 20.0, 8.0), 0.0, []), noise_seed=4).signals
    c = 343.2
    window = slice(int(3.5 / c * 450e3), int(5.2 / c * 450e3))  # the 4 m path and the 2.5 ms call
    echo = room_end[:, window] - nothing[:, window]
    assert np.abs(echo).max() > 100 * np.abs(nothing[:, window]).std()
    # equal to float32 rounding of the two sums (the room has its other, far planes besides): -100 dB
    assert np.abs(partition[:, window] - room_end[:, window]).max() < 1e-5 * np.abs(echo).max()
    assert np.array_equal(aside, nothing)


def test_a_doorway_in_a_room_plane_reflects_nothing():
    """The image method with an opening: the wall's echo straight ahead is gone when a doorway
    is cut where the path meets it, and only the paths that reflect there go (the corner path
    to the floor meets the wall at its foot, below the door's lower edge here)."""
    import dataclasses

    from echomark.simulate.scene import SceneRenderer

    scene = dataclasses.replace(random_scene(3), clutter=[], sensor_position_m=(2.0, 2.0, 1.0), sensor_yaw_deg=0.0,
                                sensor_pitch_deg=0.0)
    lx = scene.room_m[0]
    r = SceneRenderer(scene)
    (b,) = r.bounce_points((1,))
    assert b == pytest.approx([lx, 2.0, 1.0])  # straight ahead, on the far wall
    first, second = r.bounce_points((0, 1))
    assert first[0] == pytest.approx(0.0) and second[0] == pytest.approx(lx)
    door = dict(plane=1, lo=[1.4, 0.2], hi=[2.6, 2.1])
    holed = SceneRenderer(dataclasses.replace(scene, openings=[door]))
    assert holed._through_an_opening((1,)) and holed._through_an_opening((0, 1))
    assert not holed._through_an_opening((1, 4))  # at the wall's foot, z = 0 < 0.2
    assert not holed._through_an_opening((3,)) and not r._through_an_opening((1,))
    # the far wall's echo, 2 (Lx - 2) away, is in the recording without the doorway, not with it
    from echomark.simulate.scene import render

    def level_at(rec, distance_m):
        x = rec.signals.mean(axis=0)
        i = int(round(distance_m / 343.0 * rec.fs_hz))
        return float(np.abs(x[i - 200:i + 1400]).max())  # the 2.5 ms call starts at the echo's arrival

    wall_m = 2 * (lx - 2.0)
    assert level_at(render(dataclasses.replace(scene, openings=[door]), noise_seed=1), wall_m) < \
        0.5 * level_at(render(scene, noise_seed=1), wall_m)


def test_a_scene_seed_must_be_a_whole_number():
    """random_scene is the simulator's entry point: a negative or fractional seed is refused with
    what to give, not numpy's SeedSequence error."""
    for bad in (-1, 1.5, "7", True, None):
        with pytest.raises(InputError, match="whole number >= 0"):
            random_scene(bad)
    assert random_scene(np.int64(7)).truth == random_scene(7).truth
