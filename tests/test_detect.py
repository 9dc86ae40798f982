"""The detector with the bundled models: landmarks in simulated scenes, nothing in noise, the CLI."""

import json

import numpy as np
import pytest

from echomark import Detector, Landmark, Recording
from echomark.cli import main
from echomark.detect import bundled_model_dir
from echomark.errors import InputError
from echomark.sensor.pdm_file import write_pdm_file
from echomark.simulate.sigma_delta import pcm_to_pdm
from echomark.simulate.scene import random_scene, render

SEEDS = list(range(500, 512))


@pytest.fixture(scope="module")
def det():
    return Detector()  # the default: the robot bundle


@pytest.fixture(scope="module")
def paper():
    return Detector("paper")


@pytest.fixture(scope="module")
def scenes():
    return [random_scene(s) for s in SEEDS]


def _match(found, truth):
    return [lm for lm in found if abs(lm.range_m - truth["range_m"]) <= 0.10
            and abs(lm.azimuth_deg - truth["azimuth_deg"]) <= 5]


def _scenes_made(data_config: dict) -> list:
    """What a dataset was made of, whatever code version built it: each source's scenes and seed,
    and the front end (grid, equaliser, refinement)."""
    sources = data_config.get("sources") or [dict(config=data_config)]
    return [(s["config"]["n_scenes"], s["config"]["seed"], s["config"].get("grid"), bool(s["config"].get("equaliser")),
             bool(s["config"].get("refine"))) for s in sources]


def test_the_default_bundle_is_the_robot_one_and_the_paper_one_stays_by_name():
    assert bundled_model_dir() == bundled_model_dir("robot") != bundled_model_dir("paper")
    assert Detector().classifier.path == Detector("robot").classifier.path
    with pytest.raises(InputError, match="no bundled models named"):
        bundled_model_dir("papr")


@pytest.mark.parametrize("name", ["robot", "paper"])
def test_bundled_models_are_there_and_small(name):
    root = bundled_model_dir(name)
    total = 0
    for run in ("classify", "orient"):
        members = len((json.loads((root / run / "config.json").read_text()).get("ensemble") or {}).get("members", [0]))
        for f in ("model.onnx", "model.safetensors", "config.json"):
            size = (root / run / f).stat().st_size
            assert size / members < 4e6  # each network small (an ensemble is several)
            total += size
    assert total < 16e6  # what the package carries for one bundle
    cfg = json.loads((root / "classify" / "config.json").read_text())
    assert cfg["task"] == "classify" and cfg["data_config"]["n_scenes"] >= 1000
    # the decision rule it ships is the prior correction of its own training's class weights
    w, off = np.array(cfg["class_weights"]), np.array(cfg["logit_offsets"])
    assert cfg["decision"]["applied"] and np.allclose(off[w > 0], -np.log(w[w > 0]))
    ori = json.loads((root / "orient" / "config.json").read_text())
    assert ori["task"] == "orient" and ori["orientation_target"] == "unsigned"
    # both trained on the same scenes, made by a recorded code version (the robot bundle's
    # orientation network on an earlier build of them, before CLEAN and the plane-wave fraction)
    assert cfg["data_code_version"].startswith("0.") and ori["data_code_version"].startswith("0.")
    if name == "paper":
        assert ori["data_config"] == cfg["data_config"]
    else:
        assert _scenes_made(ori["data_config"]) == _scenes_made(cfg["data_config"]) == [
            (12000, 3, "sector:70:40:4", True, True), (4000, 21, "sector:70:40:4", True, True)]


def test_the_paper_models_find_and_classify_landmarks_in_paper_scenes(paper, scenes):
    det = paper
    found_right_place, right_class, orient_err, false_alarms = 0, 0, [], 0
    for scene in scenes:
        t = scene.truth
        res, found, extra = det.analyse(render(scene))
        # each landmark's confidence is its candidate's calibrated probability of the class named
        probs = extra["probabilities"]
        for lm in found:
            i = next(k for k, e in enumerate(extra["echoes"]) if e.range_m == lm.range_m and e.azimuth_deg == lm.azimuth_deg)
            assert isinstance(lm, Landmark) and lm.confidence == pytest.approx(float(probs[i].max()), rel=1e-6)
            assert det.class_names[int(probs[i].argmax())] == lm.class_name
        hit = _match(found, t)
        false_alarms += len(found) - (1 if hit else 0)
        if hit:
            found_right_place += 1
            right_class += hit[0].class_name == t["class_name"]
            # the bundled orientation network gives |turn| (the sign is not observable, see README)
            orient_err.append(hit[0].orientation_deg - abs(t["orientation_deg"]))
    n = len(scenes)
    # on 40 such scenes (seeds 500-539) the bundled models (retrained after the image-source and
    # speed-of-sound fixes) find 38, name 37 right, |turn| RMSE 7.2 deg, 1 false detection
    # (flagged low confidence); on these 12: 12 found, 11 right, 6.9 deg, 0 false
    assert found_right_place >= n - 1
    assert right_class >= 0.75 * n
    assert np.sqrt(np.mean(np.square(orient_err))) < 12
    assert false_alarms <= 0.25 * n


def test_the_default_robot_models_find_landmarks_in_robot_scenes(det):
    """Dishes at any bearing, height and range, 1-4 a scene. On robot scenes 600-619 (55 dishes)
    the bundle finds 31 with the right class within 0.10 m / 5 deg, names 3 wrong, and makes
    18 false detections in the 20 measurements (benchmarks/conditions.py: 61 % found, 0.67 false
    per measurement over 200 such scenes); the paper models find 1."""
    from echomark.dsp.grids import same_place
    from echomark.simulate import SceneConfig
    from echomark.simulate.scene import ROBOT_SCENE, truth_landmarks

    found = right = n = false = 0
    for seed in range(600, 620):
        scene = random_scene(seed, config=SceneConfig(**ROBOT_SCENE))
        got = det.detect(render(scene))
        used = set()
        for t in truth_landmarks(scene.truth):
            n += 1
            hit = [i for i, lm in enumerate(got) if same_place(lm, t) and i not in used]
            if hit:
                used.add(hit[0])
                found += 1
                right += got[hit[0]].class_name == t["class_name"]
        false += len(got) - len(used)
    assert n == 55
    assert right >= 28 and found <= right + 6 and false <= 22


def test_noise_only_and_garbage_recordings_give_no_landmarks(det, tmp_path):
    rng = np.random.default_rng(0)
    noise = Recording((1e-3 * rng.standard_normal((32, 16384))).astype(np.float32), 450e3)
    assert det.detect(noise) == []
    assert det.detect(Recording(np.zeros((32, 16384), np.float32), 450e3)) == []
    garbage = tmp_path / "garbage.bin"
    rng.integers(0, 2**32, 163840, dtype=np.uint32).tofile(garbage)  # random PDM bits: full-scale white noise
    assert det.detect(garbage) == []


def test_detect_stream_and_confidence_marking(scenes):
    strict = Detector(min_confidence=1.0)
    recs = [render(s) for s in scenes[:3]]
    out = list(strict.detect_stream(iter(recs)))
    assert len(out) == 3 and sum(len(f) for f in out) >= 1
    assert all(lm.low_confidence == (lm.confidence < 1.0) for found in out for lm in found)
    lenient = Detector(min_confidence=0.0)
    assert not any(lm.low_confidence for lm in lenient.detect(recs[0]))
    with pytest.raises(InputError):
        Detector(min_confidence=1.5)
    with pytest.raises(InputError, match="model folder"):
        Detector("/nonexistent/model")


def test_candidates_split_across_cores_give_the_same_answer(det, scenes):
    serial = Detector(cnn_parallel=1)
    rec = render(scenes[1])
    _, found_a, a = det.analyse(rec)
    _, found_b, b = serial.analyse(rec)
    assert len(a["echoes"]) >= 8  # enough candidates for the split to happen
    _, found_c, c = Detector(cnn_parallel=4).analyse(rec)  # more batches than the default pool has threads
    # the same numbers up to the batch size's effect on ONNX Runtime's kernels
    for other, found in ((b, found_b), (c, found_c)):
        assert np.allclose(a["probabilities"], other["probabilities"], rtol=0, atol=1e-5)
        assert [(lm.class_name, lm.range_m, lm.azimuth_deg) for lm in found_a] == \
            [(lm.class_name, lm.range_m, lm.azimuth_deg) for lm in found]
    with pytest.raises(InputError, match="cnn_parallel"):
        Detector(cnn_parallel=0)


def test_cli_detect_json_on_a_vendor_bin_and_a_bad_file(tmp_path, scenes, capsys):
    rec = render(scenes[0])
    write_pdm_file(tmp_path / "m.bin", pcm_to_pdm(rec.signals))
    (tmp_path / "bad.bin").write_bytes(b"\x00" * 1000)
    capsys.readouterr()
    code = main(["detect", str(tmp_path / "m.bin"), str(tmp_path / "bad.bin"), "--json", "--temperature-c",
                 f"{rec.temperature_c}", "--plot", str(tmp_path / "det.png")])
    assert code == 2  # one file failed, the other was processed
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert len(lines) == 2 and "error" in lines[1] and lines[1]["landmarks"] == []
    lms = lines[0]["landmarks"]
    keys = {"class_name", "radius_mm", "range_m", "azimuth_deg", "elevation_deg", "orientation_deg", "confidence",
            "snr_db", "low_confidence", "position_m", "covariance_m2", "timestamp_s", "ghost", "hypotheses",
            "plane_wave_fraction"}
    assert all(set(lm) == keys for lm in lms)
    assert _match([Landmark(**lm) for lm in lms], scenes[0].truth)
    assert (tmp_path / "det_000.png").read_bytes()[:4] == b"\x89PNG"


def test_demo_prints_truth_and_detection(tmp_path, capsys):
    assert main(["demo", "--seed", "3", "--out", str(tmp_path / "demo.png")]) == 0
    out = capsys.readouterr().out
    assert "truth:" in out and "detected:" in out and "verdict:" in out
    assert (tmp_path / "demo.png").read_bytes()[:4] == b"\x89PNG"


def test_the_robot_demo_names_every_landmark(tmp_path, capsys):
    """`demo --scene robot`: every true landmark on its own line, a verdict for each (seed 7:
    four dishes, all found with the right class, no false detection), the rerun command."""
    assert main(["demo", "--seed", "7", "--scene", "robot", "--out", str(tmp_path / "demo.png")]) == 0
    out = capsys.readouterr().out
    truth = out[out.index("truth:"):out.index("detected:")].strip().splitlines()
    assert [next(w for w in line.split() if w[0] == "R" and w[1:].isdigit()) for line in truth] == ["R50", "R55", "R55", "R40"]
    assert "R50 correct; R55 correct; R55 correct; R40 correct; 23 echo candidates" in out
    assert "rerun with --seed 7 --scene robot" in out and (tmp_path / "demo.png").stat().st_size > 10_000
    assert main(["demo", "--scene", "maze"]) == 2


def test_the_models_decision_offsets_are_applied_and_validated(tmp_path, scenes):
    import shutil

    bundle = tmp_path / "bundle"
    shutil.copytree(bundled_model_dir(), bundle)
    cfg_path = bundle / "classify" / "config.json"
    cfg = json.loads(cfg_path.read_text())
    assert cfg["decision"]["applied"] and len(cfg["logit_offsets"]) == 11  # the bundled rule: prior-corrected
    rec = render(scenes[0])
    assert Detector(bundle).detect(rec)  # the dish is found as shipped
    cfg["logit_offsets"] = [-50.0] * 10 + [0.0]  # everything is empty
    cfg_path.write_text(json.dumps(cfg))
    assert Detector(bundle).detect(rec) == []
    cfg["logit_offsets"] = [0.0] * 3
    cfg_path.write_text(json.dumps(cfg))
    with pytest.raises(InputError, match="logit_offsets"):
        Detector(bundle)


@pytest.mark.parametrize("name", ["robot", "paper"])
@pytest.mark.slow
def test_landmark_positions_refer_to_the_rim_and_their_covariance_fits_the_errors(name, det, paper):
    """On fresh scenes (not those the bowl offset and error model were measured on, 2000-2149):
    the position of a dish found with the right class (the bowl offset is the class's) is the
    rim-plane centre the truth refers to, and the covariance is neither far too tight nor far too
    loose (squared Mahalanobis distances of a 3-D Gaussian: mean 3, 95 % below 7.81)."""
    from echomark.dsp.grids import unit_vectors
    from echomark.sensor import Recording

    det = det if name == "robot" else paper
    d2, radial = [], []
    for seed in range(3000, 3040):
        scene = random_scene(seed)
        t = scene.truth
        rec = render(scene)
        rec = Recording(rec.signals, rec.fs_hz, rec.geometry, rec.call, rec.temperature_c, rec.provenance,
                        timestamp_s=1.7e9 + seed)
        hit = _match(det.detect(rec), t)
        if not hit or hit[0].class_name != t["class_name"]:
            continue
        lm = hit[0]
        assert lm.timestamp_s == 1.7e9 + seed
        truth = t["range_m"] * unit_vectors(t["azimuth_deg"], t["elevation_deg"]).reshape(3)
        err = np.array(lm.position_m) - truth
        d2.append(float(err @ np.linalg.solve(np.array(lm.covariance_m2), err)))
        radial.append(float(err @ truth / np.linalg.norm(truth)))
    assert len(d2) >= 30
    assert abs(np.median(radial)) < 0.01  # the bowl offset removed: no range bias left (it was up to 5 cm)
    assert 0.3 < np.mean(d2) < 8 and np.mean(np.array(d2) < 7.81) >= 0.8


def test_the_robot_bundle_runs_the_front_end_it_was_trained_with():
    """Detector("robot"), the default: the bundled robot models, with the sector grid, direction
    refinement and equaliser of their training data; the paper models run the 2D fan."""
    from echomark import Detector
    from echomark.dsp.refine import RefineConfig
    from echomark.sensor.directivity import Directivity
    from echomark.simulate import SceneConfig, random_scene, render
    from echomark.simulate.scene import ROBOT_SCENE

    robot = Detector("robot")
    assert robot.classifier.config["data_config"]["grid"] == "sector:70:40:4"  # trained on, and run on:
    assert robot.front_end_for(render(random_scene(1))).directions.spacing_deg == 5.0
    rec = render(random_scene(101, config=SceneConfig(**ROBOT_SCENE)))
    fe = robot.front_end_for(rec)
    assert fe.directions.kind == "3d" and isinstance(fe.refine, RefineConfig) and isinstance(fe.equaliser, Directivity)
    assert Detector("paper").front_end_for(rec).directions.kind == "2d"
    found = robot.detect(rec)
    # the grid's +/-40 deg plus the refinement's 3 deg reach
    assert all(-43.5 <= lm.elevation_deg <= 43.5 and not lm.ghost for lm in found)
    # the scene's R50, 1.82 m away at 52 deg azimuth and -11 deg elevation, far off the axis
    t = next(t for t in rec.provenance["truth"]["landmarks"] if t["class_name"] == "R50")
    assert (round(t["range_m"], 2), round(t["azimuth_deg"]), round(t["elevation_deg"])) == (1.82, 52, -11)
    assert any(lm.class_name == "R50" and not lm.low_confidence and abs(lm.range_m - t["range_m"]) < 0.1
               and abs(lm.azimuth_deg - t["azimuth_deg"]) < 2 and abs(lm.elevation_deg - t["elevation_deg"]) < 2
               for lm in found)
    # an explicit option overrides the training data's
    assert Detector("robot", grid="2d:181").front_end_for(rec).directions.kind == "2d"
    # the robot bundle looks for hidden echoes (front_end.clean); clean=None turns it off
    from echomark.dsp.clean import CleanConfig

    assert isinstance(fe.clean, CleanConfig)
    assert Detector("robot", clean=None).front_end_for(rec).clean is None


def test_the_demo_verdict_does_not_depend_on_the_truth_s_order():
    """One detection between two dishes of a robot scene: it is the one whose class it names,
    whichever order the truth lists them in; the other is missed."""
    from echomark.demo import verdict

    r10 = dict(class_index=0, class_name="R10", range_m=2.0, azimuth_deg=0.0, elevation_deg=0.0)
    r15 = dict(class_index=1, class_name="R15", range_m=2.02, azimuth_deg=1.0, elevation_deg=0.0)
    lm = Landmark("R15", 15.0, 2.01, 0.5, 0.0, None, 0.9, 40.0, False)
    assert verdict([lm], dict(r10, landmarks=[r10, r15])) == "R10 missed; R15 correct"
    assert verdict([lm], dict(r15, landmarks=[r15, r10])) == "R15 correct; R10 missed"
    assert verdict([lm], r10) == "found at the right place but called R15"
    assert verdict([], dict(class_index=-1)) == "no landmark in the scene, none detected"


def test_cli_detect_takes_the_sensor_s_attitude(tmp_path, capsys):
    path = tmp_path / "m.bin"
    assert main(["example", str(path)]) == 0
    capsys.readouterr()
    assert main(["detect", str(path), "--sensor-height-m", "0.5", "--sensor-pitch-deg", "8", "--sensor-roll-deg", "-4",
                 "--json"]) == 0
    assert "landmarks" in json.loads(capsys.readouterr().out.splitlines()[0])
    assert main(["detect", str(path), "--sensor-pitch-deg", "75"]) == 2
    assert "--sensor-pitch-deg" in capsys.readouterr().err


def test_a_model_s_config_turns_the_separation_of_hidden_echoes_on_and_says_when_it_is_wrong(tmp_path):
    """``data_config.separate`` (the data was made so) and ``front_end.separate`` (the model is
    run so) reach the front end; a value that is not a boolean names the file."""
    import shutil

    from echomark.dsp.separate import SeparateConfig

    bundle = tmp_path / "bundle"
    shutil.copytree(bundled_model_dir("robot"), bundle)
    cfg_path = bundle / "classify" / "config.json"
    cfg = json.loads(cfg_path.read_text())
    rec = render(random_scene(1))
    assert Detector(bundle).front_end_for(rec).separate is None
    cfg["data_config"]["separate"] = True
    cfg_path.write_text(json.dumps(cfg))
    assert isinstance(Detector(bundle).front_end_for(rec).separate, SeparateConfig)
    assert Detector(bundle, separate=None).front_end_for(rec).separate is None  # the caller's word wins
    cfg["front_end"] = {**cfg.get("front_end", {}), "separate": False}
    cfg_path.write_text(json.dumps(cfg))
    assert Detector(bundle).front_end_for(rec).separate is None
    cfg["front_end"]["separate"] = "yes"
    cfg_path.write_text(json.dumps(cfg))
    with pytest.raises(InputError, match="front_end.separate must be true or false"):
        Detector(bundle)


def test_detections_one_plane_wave_does_not_explain_are_set_aside(det, paper, tmp_path):
    """The robot bundle sets aside detections one plane wave explains less than half of, unless
    they are at least 90 % confident (chosen on robot, target and paper-geometry scenes 9000-9199).
    Robot scene 7061: an R40 on a wall (found, 97 % of its echo one plane wave) and three
    false R40s (11-33 %: one 99 % confident below the floor, one its late echo, one in the
    clutter; no confidence threshold removes the first). ``min_plane_wave_fraction=0.5``
    reports the dish alone and lists the other three as diffuse; a model's config sets the
    default and a bad value names what is wrong."""
    import shutil

    from echomark.dsp.grids import same_place
    from echomark.simulate import SceneConfig

    assert (det.min_plane_wave_fraction, det.diffuse_min_confidence) == (0.5, 0.9)
    from echomark.simulate.scene import ROBOT_SCENE, truth_landmarks

    scene = random_scene(7061, config=SceneConfig(**ROBOT_SCENE))
    truth = next(t for t in truth_landmarks(scene.truth) if t["class_name"] == "R40")
    rec = render(scene)
    everything = Detector(min_plane_wave_fraction=0.0, diffuse_min_confidence=1.0, ghosts="keep")
    _, kept_all, extra_all = everything.analyse(rec)
    assert extra_all["diffuse"] == []
    fractions = sorted(lm.plane_wave_fraction for lm in kept_all)
    assert len(kept_all) == 4 and fractions[-1] > 0.9 and fractions[-2] < 0.4
    strict = Detector(min_plane_wave_fraction=0.5, diffuse_min_confidence=1.0, ghosts="keep")
    _, kept, extra = strict.analyse(rec)
    assert len(kept) == 1 and same_place(kept[0], truth) and kept[0].class_name == truth["class_name"] == "R40"
    assert len(extra["diffuse"]) == 3 and all(lm.plane_wave_fraction < 0.5 for lm in extra["diffuse"])
    assert max(lm.confidence for lm in extra["diffuse"]) > 0.95
    # a diffuse detection confident enough is reported all the same
    lenient = Detector(min_plane_wave_fraction=0.5, diffuse_min_confidence=0.9, ghosts="keep")
    _, kept_lenient, extra_lenient = lenient.analyse(rec)
    assert len(kept_lenient) == 2 and len(extra_lenient["diffuse"]) == 2
    assert min(lm.confidence for lm in kept_lenient) > 0.95 > max(lm.confidence for lm in extra_lenient["diffuse"])
    # the echo's own fraction, as the front end measured it
    (echo,) = [e for e in extra["echoes"] if e.range_m == kept[0].range_m and e.azimuth_deg == kept[0].azimuth_deg]
    assert kept[0].plane_wave_fraction == pytest.approx(echo.plane_wave_fraction)
    # the paper models' 2D front end does not refine directions: nothing to judge, nothing set aside
    assert paper.min_plane_wave_fraction == 0.0
    # the model's config gives the default; the caller's value wins
    bundle = tmp_path / "bundle"
    shutil.copytree(bundled_model_dir("robot"), bundle)
    cfg_path = bundle / "classify" / "config.json"
    cfg = json.loads(cfg_path.read_text())
    del cfg["detector"]
    cfg_path.write_text(json.dumps(cfg))
    assert Detector(bundle).min_plane_wave_fraction == 0.0 and Detector(bundle).diffuse_min_confidence is None
    cfg["detector"] = {"min_plane_wave_fraction": 0.4, "diffuse_min_confidence": 0.8}
    cfg_path.write_text(json.dumps(cfg))
    assert Detector(bundle).min_plane_wave_fraction == 0.4 and Detector(bundle).diffuse_min_confidence == 0.8
    assert Detector(bundle, min_plane_wave_fraction=0.0).min_plane_wave_fraction == 0.0
    cfg["detector"] = {"min_plane_wave_fraction": 1.5}
    cfg_path.write_text(json.dumps(cfg))
    with pytest.raises(InputError, match="detector.min_plane_wave_fraction must be a fraction"):
        Detector(bundle)
    for bad in (-0.1, 2, True, "0.5"):
        with pytest.raises(InputError, match="min_plane_wave_fraction must be a fraction"):
            Detector(min_plane_wave_fraction=bad)
        with pytest.raises(InputError, match="diffuse_min_confidence must be a fraction"):
            Detector(diffuse_min_confidence=bad)


def test_bundle_models_script_writes_the_front_end_and_detector_rule(tmp_path, monkeypatch, capsys):
    """``scripts/bundle_models.py RUNS robot GRID clean --min-plane-wave-fraction F
    --diffuse-min-confidence C --into DIR``: a bundle a Detector loads with that grid, CLEAN and
    rule; a fraction outside 0..1 is refused."""
    import runpy
    from pathlib import Path

    script = str(Path(__file__).resolve().parents[1] / "scripts" / "bundle_models.py")
    runs, out = bundled_model_dir("robot"), tmp_path / "bundle"
    argv = ["bundle_models.py", str(runs), "robot", "sector:70:40:6", "clean", "--min-plane-wave-fraction", "0.4",
            "--diffuse-min-confidence", "0.8", "--into", str(out)]
    monkeypatch.setattr("sys.argv", argv)
    runpy.run_path(script, run_name="__main__")
    cfg = json.loads((out / "classify" / "config.json").read_text())
    assert cfg["front_end"]["grid"] == "sector:70:40:6" and cfg["front_end"]["clean"] is True
    assert cfg["detector"]["min_plane_wave_fraction"] == 0.4 and cfg["detector"]["diffuse_min_confidence"] == 0.8
    d = Detector(out)
    assert (d.min_plane_wave_fraction, d.diffuse_min_confidence) == (0.4, 0.8)
    assert d._front_end_kwargs["grid"] == "sector:70:40:6"
    assert (out / "orient" / "model.onnx").read_bytes() == (runs / "orient" / "model.onnx").read_bytes()
    monkeypatch.setattr("sys.argv", argv[:5] + ["--min-plane-wave-fraction", "1.5", "--into", str(tmp_path / "x")])
    with pytest.raises(SystemExit):
        runpy.run_path(script, run_name="__main__")
    assert "must be within 0..1" in capsys.readouterr().err
