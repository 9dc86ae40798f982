"""Dataset building on the CI preset: labels, splits by scene, resumability, provenance."""

import json

import numpy as np
import pytest

from echomark.dataset import DatasetConfig, build_dataset, label_echoes, load_dataset
from echomark.dataset.build import EMPTY
from echomark.dsp.peaks import Echo
from echomark.errors import InputError


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds") / "small.h5"
    cfg = DatasetConfig.from_file("small")
    build_dataset(cfg, out, progress=False)
    return cfg, out


def test_labels_splits_and_shapes(small):
    cfg, out = small
    d = load_dataset(out)
    n = len(d["label"])
    assert d["cochleograms"].shape == (n, 40, 106) and d["cochleograms"].dtype == np.float32
    lm = d["label"] < EMPTY
    # most non-empty scenes yield their landmark, labelled with its class, orientation within +/-60
    n_scenes_lm = len(np.unique(d["scene"][lm]))
    assert n_scenes_lm >= 0.7 * cfg.n_scenes * (1 - cfg.empty_fraction)
    # every landmark scene either gave its landmark's row or is listed as missed by the front end
    assert n_scenes_lm + len(d["missed_landmark_scenes"]) == d["n_landmark_scenes"]
    assert not set(d["missed_landmark_scenes"]) & set(d["scene"][lm].tolist())
    assert set(np.unique(d["label"][lm])) <= {0, 1} and np.all(np.abs(d["orientation_deg"][lm]) <= 60)
    assert np.all(np.isnan(d["orientation_deg"][~lm]))
    # no scene in two splits, and all three splits used
    for s in np.unique(d["scene"]):
        assert len(np.unique(d["split"][d["scene"] == s])) == 1
    assert set(np.unique(d["split"])) == {0, 1, 2}
    assert json.loads(json.dumps(d["config"]))["seed"] == cfg.seed


def test_build_resumes_and_is_deterministic(small, tmp_path, monkeypatch):
    import dataclasses

    import echomark.dataset.build as build

    cfg, out = small
    ref = load_dataset(out)
    again = tmp_path / "again.h5"
    real, done = build._process_chunk, []

    def interrupted(*args):  # the build is stopped (Ctrl-C) after two chunks
        if len(done) == 2:
            raise KeyboardInterrupt
        done.append(args[1])
        return real(*args)

    monkeypatch.setattr(build, "_process_chunk", interrupted)
    with pytest.raises(KeyboardInterrupt):
        build_dataset(cfg, again, progress=False)
    parts = tmp_path / "again.h5.parts"
    assert len(list(parts.glob("chunk_*.npz"))) == 2 and not again.exists()
    assert not (parts / "echomark-run.lock").exists()  # the interrupted run released its lock
    monkeypatch.undo()
    # another config cannot resume into these chunks
    with pytest.raises(InputError, match="seed = 7, not 8"):
        build_dataset(dataclasses.replace(cfg, seed=8), again, progress=False)
    build_dataset(cfg, again, progress=False)
    d = load_dataset(again)
    assert np.array_equal(d["cochleograms"], ref["cochleograms"]) and np.array_equal(d["label"], ref["label"])
    assert not parts.exists()  # removed once the dataset is complete
    assert build_dataset(cfg, again, progress=False) == again  # done: returned as it is
    with pytest.raises(InputError, match="another config"):
        build_dataset(dataclasses.replace(cfg, empty_per_scene=2), again, progress=False)


def test_a_second_build_into_the_same_place_is_refused(tmp_path):
    import os

    from echomark._runs import LOCK

    parts = tmp_path / "x.h5.parts"
    parts.mkdir()
    (parts / LOCK).write_text(str(os.getppid()))  # a live process holds the lock
    with pytest.raises(InputError, match="another echomark run"):
        build_dataset(DatasetConfig.from_file("small"), tmp_path / "x.h5", progress=False)
    (parts / LOCK).write_text("999999999")  # a dead one: the stale lock is taken over
    cfg = DatasetConfig(n_scenes=2, chunk=1, scene={"classes_mm": [10], "n_points": [0, 2]})
    build_dataset(cfg, tmp_path / "x.h5", progress=False)
    assert (tmp_path / "x.h5").exists()


def test_labelling_rule():
    truth = dict(class_index=3, range_m=2.0, azimuth_deg=10.0, elevation_deg=0.0)
    echoes = [Echo(1.0, 10.0, 0.0, 1.0, 30.0), Echo(2.05, 12.0, 0.0, 0.5, 25.0), Echo(2.02, 9.0, 0.0, 0.3, 20.0),
              Echo(2.0, 30.0, 0.0, 0.2, 15.0)]
    labels = label_echoes(echoes, truth, range_m=0.1, angle_deg=5.0)
    assert labels.tolist() == [EMPTY, 3, EMPTY, EMPTY]  # only the strongest match takes the class
    assert label_echoes(echoes, dict(class_index=-1), range_m=0.1, angle_deg=5.0).tolist() == [EMPTY] * 4


def test_bad_configs(tmp_path):
    with pytest.raises(InputError, match="splits"):
        DatasetConfig(splits=(0.5, 0.5, 0.5))
    (tmp_path / "c.json").write_text('{"n_scenes": 5, "colour": "blue"}')
    with pytest.raises(InputError, match="unknown config keys"):
        DatasetConfig.from_file(tmp_path / "c.json")


def test_ranges_are_measured_in_each_scene_s_own_air(small):
    """Training and inference agree on the speed of sound: a landmark's range residual does not
    follow the error a fixed 20 degC would make (r (c_20 / c_T - 1), up to 5 cm here)."""
    from echomark.sensor.call import speed_of_sound
    from echomark.simulate.batch import scene_seed
    from echomark.simulate.scene import random_scene

    cfg, out = small
    d = load_dataset(out)
    rows = np.flatnonzero(d["label"] < EMPTY)
    truth = np.array([random_scene(scene_seed(cfg.seed, int(d["scene"][i])), config=cfg.scene_config()).truth["range_m"]
                      for i in rows])
    c_t = np.array([speed_of_sound(t) for t in d["temperature_c"][rows]])
    fixed_air_error = truth * (speed_of_sound(20.0) / c_t - 1)
    residual = d["range_m"][rows] - truth
    assert np.ptp(fixed_air_error) > 0.02  # the scenes' air differs enough to tell
    slope = np.polyfit(fixed_air_error, residual, 1)[0]
    assert abs(slope) < 0.3, slope  # 1.0 when every scene is processed at 20 degC


@pytest.mark.slow
def test_a_dask_cluster_builds_the_same_dataset(small, tmp_path, capsys):
    from echomark.cli import main

    cfg, out = small
    ref = load_dataset(out)
    assert main(["dataset", "build", "--config", "small", "--out", str(tmp_path / "d.h5"), "--scheduler", "local:2",
                 "--quiet"]) == 0
    d = load_dataset(tmp_path / "d.h5")
    # the same rows, labels and splits. The cochleograms agree to 2e-3 of their 0-1 scale, not
    # bitwise: on a fresh install some worker processes compile the fastmath kernels while others
    # load numba's cached build, and the two differ in the last bits. That moves an echo by
    # nanometres and a cochleogram's dB-scaled values by up to ~1e-3 (7.5e-4 seen in CI).
    for k in ("label", "split", "scene"):
        assert np.array_equal(d[k], ref[k]), k
    np.testing.assert_allclose(d["cochleograms"], ref["cochleograms"], rtol=0, atol=2e-3)
    assert np.mean(np.abs(d["cochleograms"] - ref["cochleograms"])) < 1e-5
    assert main(["dataset", "build", "--config", "small", "--out", str(tmp_path / "e.h5"), "--scheduler",
                 "tcp://198.51.100.7:8786"]) == 2  # not this machine's: refused unless asked
    assert "--allow-remote-scheduler" in capsys.readouterr().err


def test_a_robot_dataset_labels_every_landmark_and_leaves_out_floor_ghosts(tmp_path):
    """Robot scenes (several dishes, the floor's ghost) on a coarse 3D grid: every dish row sits at
    one of its scene's landmarks, no row at a ghost, and the ghosts left out are counted."""
    import h5py

    from echomark.dataset.build import GHOST_TOLERANCE, at_floor_ghost
    from echomark.dsp.grids import same_place
    from echomark.simulate.scene import ROBOT_SCENE, SceneConfig, random_scene, truth_landmarks
    from echomark.simulate.batch import _is_empty, scene_seed

    scene = dict(ROBOT_SCENE, n_points=[0, 3], n_wall_points=[0, 5], n_legs=[0, 1], n_boxes=[0, 1])
    cfg = DatasetConfig(n_scenes=8, seed=5, chunk=4, grid="sector:70:40:5", scene=scene, equaliser=True,
                        drop_floor_ghosts=True, refine=True, empty_per_scene=50, splits=(0.5, 0.25, 0.25))
    out = build_dataset(cfg, tmp_path / "robot.h5", progress=False)
    d = load_dataset(out)
    assert d["config"]["equaliser"] and d["config"]["refine"]
    n_marks = 0
    for i in np.unique(d["scene"]):
        s = random_scene(scene_seed(cfg.seed, int(i)), empty=_is_empty(cfg.seed, int(i), cfg.empty_fraction),
                         config=SceneConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in scene.items()}))
        marks = truth_landmarks(s.truth)
        n_marks += len(marks)
        rows = np.flatnonzero(d["scene"] == i)
        for r in rows:
            e = dict(range_m=d["range_m"][r], azimuth_deg=d["azimuth_deg"][r], elevation_deg=d["elevation_deg"][r])
            # a dish row may lie near its own late echo from the dish's direction; no empty row is a ghost
            assert d["label"][r] != 10 or not at_floor_ghost(e, s.truth)
            if d["label"][r] != 10:
                assert any(same_place(e, t) and t["class_index"] == d["label"][r] for t in marks)
    assert GHOST_TOLERANCE == (0.15, 8.0)
    with h5py.File(out) as f:
        assert f.attrs["n_floor_ghosts_dropped"] >= 1
        assert f.attrs["n_landmarks"] >= n_marks  # the scenes without rows have landmarks too


def test_a_merge_keeps_every_row_its_split_and_its_scene(small, tmp_path, capsys):
    """Two builds with the same front end merge into one: rows in order, splits kept, the second
    source's scenes offset past the first's (no scene in two splits), every source recorded;
    another front end, a repeated source or an existing output are refused."""
    import h5py

    from echomark.cli import main
    from echomark.dataset import merge_datasets

    cfg, a = small
    b = build_dataset(DatasetConfig(**{**json.loads(json.dumps(cfg.__dict__, default=list)), "n_scenes": 12, "seed": 8,
                                       "splits": (0.5, 0.25, 0.25)}), tmp_path / "b.h5", progress=False)
    da, db = load_dataset(a), load_dataset(b)
    assert main(["dataset", "merge", "--out", str(tmp_path / "m.h5"), str(a), str(b)]) == 0
    assert f"small.h5 {len(da['label'])}, b.h5 {len(db['label'])}" in capsys.readouterr().out
    m = load_dataset(tmp_path / "m.h5")
    n = len(da["label"])
    assert len(m["label"]) == n + len(db["label"])
    for k in ("label", "split", "range_m", "azimuth_deg", "elevation_deg", "snr_db"):
        np.testing.assert_array_equal(m[k], np.concatenate([da[k], db[k]]), err_msg=k)
    np.testing.assert_array_equal(m["orientation_deg"][n:], db["orientation_deg"])
    np.testing.assert_array_equal(m["cochleograms"][n:], db["cochleograms"])
    np.testing.assert_array_equal(m["scene"][:n], da["scene"])
    np.testing.assert_array_equal(m["scene"][n:], db["scene"] + cfg.n_scenes)  # offset by the first's 40 scenes
    assert not set(m["scene"][:n]) & set(m["scene"][n:])
    for s in np.unique(m["scene"]):
        assert len(set(m["split"][m["scene"] == s])) == 1
    src = m["config"]["sources"]
    assert [(s["file"], s["rows"], s["scene_offset"]) for s in src] == [("small.h5", n, 0), ("b.h5", len(db["label"]), 40)]
    assert m["config"]["grid"] == "2d:181" and m["config"]["n_scenes"] == 52 and src[1]["config"]["seed"] == 8
    assert m["n_landmarks"] == da["n_landmarks"] + db["n_landmarks"]
    assert sorted(m["missed_landmark_scenes"]) == sorted(da["missed_landmark_scenes"] +
                                                         [s + 40 for s in db["missed_landmark_scenes"]])
    # a column only one source has (a refined front end's plane-wave fraction) is left out, and said
    with h5py.File(b, "a") as f:
        f["plane_wave_fraction"] = np.full(len(db["label"]), 0.9, np.float32)
    assert main(["dataset", "merge", "--out", str(tmp_path / "m2.h5"), str(a), str(b)]) == 0
    assert "plane_wave_fraction left out" in capsys.readouterr().err
    assert "plane_wave_fraction" not in load_dataset(tmp_path / "m2.h5")
    import shutil

    merged = merge_datasets([b, shutil.copy(b, tmp_path / "b2.h5")], tmp_path / "m3.h5")
    assert np.all(load_dataset(merged)["plane_wave_fraction"] == np.float32(0.9))  # kept where every source has it
    # a merge of a merge offsets past all of its scenes
    merge_datasets([tmp_path / "m.h5", b], tmp_path / "mm.h5")
    assert load_dataset(tmp_path / "mm.h5")["scene"].max() == db["scene"].max() + 52
    c = build_dataset(DatasetConfig(**{**json.loads(json.dumps(cfg.__dict__, default=list)), "n_scenes": 4,
                                       "grid": "2d:91", "splits": (1.0, 0.0, 0.0)}), tmp_path / "c.h5", progress=False)
    with pytest.raises(InputError, match="grid='2d:91' vs '2d:181'"):
        merge_datasets([a, c], tmp_path / "x.h5")
    assert not (tmp_path / "x.h5").exists() and not (tmp_path / "x.h5.partial").exists()
    with pytest.raises(InputError, match="named twice"):
        merge_datasets([a, a], tmp_path / "x.h5")
    with pytest.raises(InputError, match="output exists"):
        merge_datasets([a, b], tmp_path / "m.h5")
    with pytest.raises(InputError, match="two or more"):
        merge_datasets([a], tmp_path / "x.h5")
    with h5py.File(tmp_path / "junk.h5", "w") as f:
        f["x"] = 1
    assert main(["dataset", "merge", "--out", str(tmp_path / "x.h5"), str(a), str(tmp_path / "junk.h5")]) == 2
    assert "not an echomark dataset" in capsys.readouterr().err


def test_every_preset_loads_and_the_robot_models_presets_share_a_front_end():
    """Each bundled preset is a valid config; robot and paper3d (merged into the robot models'
    training data) have the same front end and labelling, so merge_datasets accepts them."""
    from echomark.dataset.build import PRESETS
    from echomark.dataset.merge import SHARED_KEYS, _shared

    cfgs = {name: json.loads(json.dumps(DatasetConfig.from_file(name).__dict__, default=list)) for name in PRESETS}
    assert {"paper", "small", "ood", "robot", "paper3d"} <= set(cfgs)
    assert all(_shared(cfgs["robot"], k) == _shared(cfgs["paper3d"], k) for k in SHARED_KEYS)
    assert cfgs["paper3d"]["scene"] == {} and cfgs["paper3d"]["n_scenes"] == 4000 and cfgs["paper3d"]["seed"] != cfgs["robot"]["seed"]


def test_a_copy_of_the_robot_preset_may_name_its_scenes(tmp_path):
    """The robot preset says ``"scene": "ROBOT_SCENE"``; a copy of it with another seed (more
    data from the same distribution) loads to the same scenes, and another name is refused."""
    from importlib import resources

    raw = json.loads(resources.files("echomark.dataset.presets").joinpath("robot.json").read_text())
    assert raw["scene"] == "ROBOT_SCENE"
    path = tmp_path / "robot-seed4.json"
    path.write_text(json.dumps(dict(raw, seed=4, n_scenes=10)))
    mine, preset = DatasetConfig.from_file(path), DatasetConfig.from_file("robot")
    assert mine.scene == preset.scene and mine.scene_config() == preset.scene_config()
    assert (mine.seed, mine.n_scenes, mine.grid) == (4, 10, preset.grid)
    path.write_text(json.dumps(dict(raw, scene="ROBOT")))
    with pytest.raises(InputError, match="ROBOT_SCENE"):
        DatasetConfig.from_file(path)
