"""The paper's CNN on the CI preset: it learns, checkpoints are safetensors, ONNX agrees, runs resume."""

import json

import numpy as np
import pytest

import torch  # noqa: E402  (the [test] extra installs torch==2.13.0, CPU)

from echomark.cli import main  # noqa: E402
from echomark.dataset import DatasetConfig, build_dataset, load_dataset  # noqa: E402
from echomark.features.context import context_of_rows  # noqa: E402
from echomark.inference import OnnxModel  # noqa: E402
from echomark.models.calibrate import choose_offsets, fit_temperature, reliability  # noqa: E402
from echomark.models.train import load_model  # noqa: E402
from echomark.schema import EMPTY, N_CLASSES  # noqa: E402


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    out = tmp_path_factory.mktemp("train") / "small.h5"
    build_dataset(DatasetConfig.from_file("small"), out, progress=False)
    return out


def _balanced_accuracy(pred, y):
    return np.mean([np.mean(pred[y == c] == c) for c in np.unique(y)])


@pytest.mark.slow
def test_classifier_learns_well_above_chance(data, tmp_path):
    run = tmp_path / "cls"
    assert main(["train", "--data", str(data), "--task", "classify", "--out", str(run), "--epochs", "25", "--batch-size", "16",
                 "--patience", "25", "--quiet"]) == 0
    from echomark.models.cnn import LandmarkCNN
    from echomark.models.train import _load_state

    # the network fits its training data (the last epoch's weights; on 40 scenes the validation
    # split is too small for the best-by-validation checkpoint to say much)
    model = LandmarkCNN("classify")
    _load_state(run / "last.safetensors", model)
    model.eval()
    tr = load_dataset(data, split=0)
    with torch.no_grad():
        pred = model(torch.from_numpy(tr["cochleograms"])).argmax(1).numpy()
    n_classes = len(np.unique(tr["label"]))
    assert _balanced_accuracy(pred, tr["label"]) > 0.8 > 1.5 / n_classes  # chance is 1 / n_classes
    log = [r.split(",") for r in (run / "log.csv").read_text().splitlines()]
    assert log[0][:2] == ["epoch", "train_loss"] and len(log) == 26
    assert float(log[-1][1]) < 0.2 * float(log[1][1])  # the training loss fell five-fold
    _, cfg = load_model(run)
    assert cfg["task"] == "classify" and cfg["data_config"]["seed"] == 7


def test_onnx_export_matches_torch_and_runs_without_it(data, tmp_path):
    import warnings

    import onnxruntime as ort

    from echomark.models.cnn import LandmarkCNN
    from echomark.models.train import export_onnx

    with warnings.catch_warnings(record=True) as caught:  # no deprecation notices the user cannot act on
        warnings.simplefilter("always")
        export_onnx(LandmarkCNN("classify", channels=(2, 2, 2), hidden=4), tmp_path / "tiny.onnx")
    assert not [w for w in caught if issubclass(w.category, DeprecationWarning)], [str(w.message) for w in caught]

    run = tmp_path / "mt"
    assert main(["train", "--data", str(data), "--task", "multitask", "--out", str(run), "--epochs", "2",
                 "--channels", "4,8,12", "--hidden", "24", "--quiet"]) == 0
    model, cfg = load_model(run)
    assert cfg["channels"] == [4, 8, 12] and cfg["hidden"] == 24
    assert model.trunk[0].out_channels == 4 and model.fc[0].out_features == 24
    x = load_dataset(data, split=2)["cochleograms"][:5]
    with torch.no_grad():
        logits, orient = model(torch.from_numpy(x))
    sess = ort.InferenceSession(str(run / "model.onnx"), providers=["CPUExecutionProvider"])
    o_logits, o_orient = sess.run(None, {"cochleogram": x})
    assert np.allclose(o_logits, logits.numpy(), atol=1e-4) and np.allclose(o_orient, orient.numpy(), atol=1e-4)


def test_training_resumes_from_the_last_checkpoint(data, tmp_path, capsys):
    run = tmp_path / "resume"
    main(["train", "--data", str(data), "--task", "orient", "--out", str(run), "--epochs", "2", "--quiet"])
    main(["train", "--data", str(data), "--task", "orient", "--out", str(run), "--epochs", "4", "--quiet"])
    rows = (run / "log.csv").read_text().splitlines()[1:]
    assert [int(r.split(",")[0]) for r in rows] == [0, 1, 2, 3]
    assert json.loads((run / "config.json").read_text())["epochs_run"] == 4
    capsys.readouterr()
    # asked again for the same epochs: nothing to run, and it says so (not "best epoch x of 5")
    assert main(["train", "--data", str(data), "--task", "orient", "--out", str(run), "--epochs", "4", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert " of 4 " in out and "no epoch left to run" in out
    assert json.loads((run / "config.json").read_text())["epochs_run"] == 4
    assert len((run / "log.csv").read_text().splitlines()) == 5
    assert main(["train", "--data", str(data), "--task", "orient", "--out", str(run), "--epochs", "5",
                 "--channels", "4,8,8", "--quiet"]) != 0  # another network cannot resume this one
    assert "channels = [16, 32, 64], not [4, 8, 8]" in capsys.readouterr().err
    for option, value, needle in (("--lr", "0.01", "lr = 0.001, not 0.01"), ("--seed", "3", "seed = 0, not 3"),
                                  ("--batch-size", "64", "batch_size = 128, not 64")):
        assert main(["train", "--data", str(data), "--task", "orient", "--out", str(run), "--epochs", "5", option,
                     value, "--quiet"]) == 2  # another run's settings cannot resume this one
        assert needle in capsys.readouterr().err
    import os

    from echomark._runs import LOCK

    (run / LOCK).write_text(str(os.getppid()))  # another live trainer holds the folder
    assert main(["train", "--data", str(data), "--task", "orient", "--out", str(run), "--epochs", "5", "--quiet"]) == 2
    assert "another echomark run" in capsys.readouterr().err
    (run / LOCK).unlink()
    with open(run / "last.safetensors", "r+b") as fh:  # a damaged checkpoint is refused, not unpickled or crashed on
        fh.write(b"garbage" * 20)
    assert main(["train", "--data", str(data), "--task", "orient", "--out", str(run), "--epochs", "5", "--quiet"]) == 2
    assert "last.safetensors" in capsys.readouterr().err


def test_evaluate_writes_the_report(data, tmp_path, capsys):
    run = tmp_path / "mt"
    main(["train", "--data", str(data), "--task", "multitask", "--out", str(run), "--epochs", "3", "--batch-size",
          "16", "--orientation-weight", "5", "--quiet"])
    assert json.loads((run / "config.json").read_text())["orientation_weight"] == 5.0
    rep_dir = tmp_path / "report"
    assert main(["evaluate", "--data", str(data), "--model", str(run), "--out", str(rep_dir), "--split", "0"]) == 0
    rep = json.loads((rep_dir / "report.json").read_text())
    tr = load_dataset(data, split=0)
    # the report's numbers, recomputed from the ONNX model's own outputs
    model = OnnxModel(run)
    out = model.predict(tr["cochleograms"])
    y = tr["label"]
    pred = (out["logits"] + model.offsets).argmax(1)
    assert rep["n"] == len(y) and rep["accuracy"] == pytest.approx(np.mean(pred == y), abs=1e-12)
    cm = np.array(rep["confusion"])
    assert cm.shape == (N_CLASSES, N_CLASSES) and np.trace(cm) == np.sum(pred == y)
    assert np.array_equal(cm.sum(axis=1), np.bincount(y, minlength=N_CLASSES))
    lm = y != EMPTY
    rmse = np.sqrt(np.mean((out["orientation_deg"][lm] - tr["orientation_deg"][lm]) ** 2))  # the signed target
    assert rep["orientation_rmse_deg"] == pytest.approx(rmse, rel=1e-5)
    assert rep["ece"] == pytest.approx(reliability(model.probabilities(out["logits"]), y)["ece"], abs=1e-9)
    assert rep["temperature"] == json.loads((run / "config.json").read_text())["temperature"]
    assert sum(b["n"] for b in rep["reliability"]) == rep["n"]
    md = (rep_dir / "report.md").read_text()
    assert "| class | orientation RMSE (deg) |" in md  # per class, in the report too
    for name, value in rep["orientation_rmse_per_class"].items():
        assert f"| {name} | {value:.2f} |" in md
    for f in ("report.md", "confusion.png", "orientation.png", "reliability.png"):
        assert (rep_dir / f).stat().st_size > 0


def test_svm_baseline_on_spectral_features(data, tmp_path, capsys):
    from echomark.models.svm import spectral_features

    x = load_dataset(data, split=0)["cochleograms"][:3]
    assert spectral_features(x).shape == (3, 160)
    assert main(["baseline", "--data", str(data), "--out", str(tmp_path)]) == 0
    rep = json.loads((tmp_path / "baseline.json").read_text())
    te = load_dataset(data, split=2)["label"]
    n_empty = int(np.sum(te == EMPTY))
    assert rep["n_test"] == len(te)
    # the overall accuracy is the support-weighted mean of the empty and dish accuracies
    assert rep["accuracy"] == pytest.approx((n_empty * rep["empty_accuracy"] + (len(te) - n_empty)
                                             * rep["dish_accuracy"]) / len(te), abs=1e-12)
    assert rep["balanced_accuracy"] > 1.5 / len(np.unique(te))  # well above chance
    assert "SVM baseline: accuracy" in capsys.readouterr().out


def test_unsigned_orientation_target_is_recorded_and_scored(data, tmp_path):
    run = tmp_path / "ori"
    assert main(["train", "--data", str(data), "--task", "orient", "--orientation", "unsigned", "--out", str(run),
                 "--epochs", "2", "--batch-size", "16", "--quiet"]) == 0
    assert json.loads((run / "config.json").read_text())["orientation_target"] == "unsigned"
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert main(["evaluate", "--data", str(data), "--model", str(run), "--out", str(tmp_path / "rep"), "--split",
                     "0"]) == 0
    assert not [w for w in caught if "artists" in str(w.message)]  # the figure has its points and legend
    rep = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert rep["orientation_target"] == "unsigned"
    tr = load_dataset(data, split=0)
    lm = tr["label"] != EMPTY
    p, t = OnnxModel(run).predict(tr["cochleograms"][lm])["orientation_deg"], tr["orientation_deg"][lm]
    # scored against |turn|: the prediction against the magnitude, and (for every model) |p| against it
    assert rep["orientation_rmse_deg"] == pytest.approx(np.sqrt(np.mean((p - np.abs(t)) ** 2)), rel=1e-5)
    assert rep["orientation_magnitude_rmse_deg"] == pytest.approx(np.sqrt(np.mean((np.abs(p) - np.abs(t)) ** 2)),
                                                                  rel=1e-5)
    assert rep["orientation_rmse_deg"] < 2 * np.sqrt(np.mean(t**2))


def test_calibrate_refits_the_decision_rule_with_onnx_only(data, tmp_path, capsys):
    run = tmp_path / "cal"
    assert main(["train", "--data", str(data), "--task", "classify", "--out", str(run), "--epochs", "2",
                 "--prior-correction", "off", "--quiet"]) == 0
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["decision"]["prior_correction"] == "off" and not any(cfg["logit_offsets"])
    assert main(["calibrate", "--data", str(data), "--model", str(run), "--prior-correction", "on"]) == 0
    cfg = json.loads((run / "config.json").read_text())
    w, off = np.array(cfg["class_weights"]), np.array(cfg["logit_offsets"])
    assert cfg["decision"]["applied"] and np.allclose(off[w > 0], -np.log(w[w > 0])) and not off[w == 0].any()
    # the temperature is the NLL minimiser over the validation split's corrected logits
    va = load_dataset(data, split=1)
    z = OnnxModel(run).predict(va["cochleograms"])["logits"] + off
    assert cfg["temperature"] == pytest.approx(fit_temperature(z, va["label"]), rel=1e-6)
    assert cfg["calibrated_on"] == dict(data=str(data), split=1, n=len(va["label"]))
    assert "prior correction applied" in capsys.readouterr().out
    assert main(["evaluate", "--data", str(data), "--model", str(run), "--out", str(tmp_path / "rep")]) == 0
    rep = json.loads((tmp_path / "rep" / "report.json").read_text())
    te = load_dataset(data, split=2)
    plain = OnnxModel(run).predict(te["cochleograms"])["logits"].argmax(1) == te["label"]
    assert rep["prior_correction"] and rep["plain_argmax"]["accuracy"] == pytest.approx(plain.mean(), abs=1e-12)


@pytest.mark.slow
def test_a_resumed_run_has_the_weights_of_an_uninterrupted_one(data, tmp_path):
    from safetensors.numpy import load_file

    opts = ["--data", str(data), "--task", "classify", "--channels", "4,8,8", "--hidden", "16", "--batch-size", "16",
            "--precision", "fp32", "--quiet"]
    assert main(["train", *opts, "--out", str(tmp_path / "whole"), "--epochs", "4"]) == 0
    assert main(["train", *opts, "--out", str(tmp_path / "cut"), "--epochs", "2"]) == 0  # stopped after epoch 2
    assert main(["train", *opts, "--out", str(tmp_path / "cut"), "--epochs", "4"]) == 0  # and resumed
    a, b = load_file(str(tmp_path / "whole" / "last.safetensors")), load_file(str(tmp_path / "cut" / "last.safetensors"))
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_allclose(a[k], b[k], rtol=0, atol=1e-6, err_msg=k)
    losses = lambda run: [r.split(",")[1:3] for r in (tmp_path / run / "log.csv").read_text().splitlines()[1:]]  # noqa: E731
    assert losses("whole") == losses("cut")  # the same training and validation losses, epoch by epoch


def test_a_cosine_schedule_resumes_on_its_curve_and_keeps_its_length(data, tmp_path, capsys):
    """A cosine run cut short by its time limit and resumed trains as an uninterrupted one (the
    rate is a function of the step); resuming it with another --epochs would change the curve, so
    it is refused."""
    from safetensors.numpy import load_file

    opts = ["--data", str(data), "--task", "classify", "--channels", "4,8,8", "--hidden", "16", "--batch-size", "16",
            "--precision", "fp32", "--lr-schedule", "cosine", "--epochs", "3", "--quiet"]
    assert main(["train", *opts, "--out", str(tmp_path / "whole")]) == 0
    from echomark.models.train import train

    r = train(data, "classify", tmp_path / "cut", channels=(4, 8, 8), hidden=16, batch_size=16, precision="fp32",
              lr_schedule="cosine", epochs=3, time_limit_s=1e-9, progress=False)  # stops after its first epoch
    assert r["stopped_by"] == "time_limit" and r["epochs_run"] == 1
    assert main(["train", *opts, "--out", str(tmp_path / "cut")]) == 0
    a, b = load_file(str(tmp_path / "whole" / "last.safetensors")), load_file(str(tmp_path / "cut" / "last.safetensors"))
    for k in a:
        np.testing.assert_allclose(a[k], b[k], rtol=0, atol=1e-6, err_msg=k)
    assert json.loads((tmp_path / "whole" / "config.json").read_text())["lr_schedule"] == "cosine"
    capsys.readouterr()
    assert main(["train", *opts[:-3], "--epochs", "5", "--quiet", "--out", str(tmp_path / "cut")]) == 2
    assert "epochs" in capsys.readouterr().err


def test_a_context_model_takes_each_echos_direction_range_and_snr(data, tmp_path, capsys):
    """``--context``: the network's second input is wired through training, ONNX, evaluation,
    calibration and the detector, and it is used (other directions give other logits)."""
    import onnxruntime as ort

    from echomark.detect import Detector
    from echomark.errors import InputError
    from echomark.features import CONTEXT_FEATURES, context_of_rows
    from echomark.simulate import random_scene, render

    runs = {}
    for task in ("classify", "orient"):
        runs[task] = tmp_path / task
        assert main(["train", "--data", str(data), "--task", task, "--out", str(runs[task]), "--epochs", "3",
                     "--batch-size", "16", "--channels", "4,8,8", "--hidden", "16", "--context", "--quiet"]) == 0
    model, cfg = load_model(runs["classify"])
    assert cfg["context"] == list(CONTEXT_FEATURES) and model.n_context == len(CONTEXT_FEATURES)
    te = load_dataset(data, split=2)
    x, c = te["cochleograms"][:6], context_of_rows(te)[:6]
    assert c.shape == (6, 4) and np.allclose(c[:, 2], te["range_m"][:6] / 5.0)
    with torch.no_grad():
        logits = model(torch.from_numpy(x), torch.from_numpy(c)).numpy()
        turned = c.copy()
        turned[:, 0] = np.sin(np.deg2rad(50.0))  # the same echoes from 50 deg azimuth
        other = model(torch.from_numpy(x), torch.from_numpy(turned)).numpy()
    assert np.abs(logits - other).max() > 1e-3
    sess = ort.InferenceSession(str(runs["classify"] / "model.onnx"), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == ["cochleogram", "context"]
    assert np.allclose(sess.run(None, {"cochleogram": x, "context": c})[0], logits, atol=1e-4)
    onnx = OnnxModel(runs["classify"])
    assert onnx.context == CONTEXT_FEATURES
    assert np.allclose(onnx.predict_rows(te)["logits"][:6], logits, atol=1e-4)
    with pytest.raises(InputError, match="context"):
        onnx.run(x)  # a context model without its context
    with pytest.raises(InputError, match="shape"):
        onnx.run(x, c[:5])
    rep_dir = tmp_path / "rep"
    assert main(["evaluate", "--data", str(data), "--model", str(runs["classify"]), "--out", str(rep_dir)]) == 0
    rep = json.loads((rep_dir / "report.json").read_text())
    pred = (onnx.predict_rows(te)["logits"] + onnx.offsets).argmax(1)
    assert rep["accuracy"] == pytest.approx(np.mean(pred == te["label"]), abs=1e-12)
    assert main(["calibrate", "--data", str(data), "--model", str(runs["classify"])]) == 0
    det = Detector(runs["classify"], orient_model=runs["orient"], min_confidence=0.0)
    scene = random_scene(4)
    res, found, extra = det.analyse(render(scene))
    assert len(extra["echoes"]) > 5 and extra["probabilities"].shape == (len(extra["echoes"]), N_CLASSES)
    assert all(lm.orientation_deg is not None for lm in found)
    from echomark.inference import bundled_model_dir

    with pytest.raises(InputError, match="no context"):  # a context is not dropped silently either
        OnnxModel(bundled_model_dir("paper") / "classify").run(x, c)
    # a config that claims a context its ONNX graph does not take is refused
    cfg_path = runs["orient"] / "config.json"
    bad = json.loads(cfg_path.read_text())
    bad["context"] = None
    cfg_path.write_text(json.dumps(bad))
    with pytest.raises(InputError, match="inputs"):
        OnnxModel(runs["orient"])
    bad["context"] = ["sin_azimuth"]
    cfg_path.write_text(json.dumps(bad))
    with pytest.raises(InputError, match="context features"):
        OnnxModel(runs["orient"])


def test_a_plane_wave_context_model_needs_the_column_and_refined_echoes(data, tmp_path):
    """``--context plane-wave``: the network also takes each echo's plane-wave fraction. A dataset
    without the column is refused with a way out; with it the model records the five features,
    its ONNX graph takes them, and the detector feeds them from refined echoes (an unrefined front
    end measures none: refused, saying how to refine). The orientation model keeps its own set."""
    import shutil

    import h5py

    from echomark.detect import Detector
    from echomark.dsp.refine import RefineConfig
    from echomark.errors import InputError
    from echomark.features import PLANE_WAVE_FEATURES, context_of_rows
    from echomark.simulate import random_scene, render

    run = tmp_path / "pw"
    args = ["train", "--task", "classify", "--out", str(run), "--epochs", "2", "--batch-size", "16",
            "--channels", "4,8,8", "--hidden", "16", "--context", "plane-wave", "--quiet"]
    assert main([*args, "--data", str(data)]) == 2  # the small preset's 2D fan measures no plane-wave fraction
    with_pw = tmp_path / "small-pw.h5"
    shutil.copy(data, with_pw)
    with h5py.File(with_pw, "a") as f:  # a stand-in column: strong echoes are the compact ones
        snr = f["snr_db"][()]
        f["plane_wave_fraction"] = np.clip(snr / 80.0, 0.0, 1.0).astype(np.float32)
    assert main([*args, "--data", str(with_pw)]) == 0
    model, cfg = load_model(run)
    assert cfg["context"] == list(PLANE_WAVE_FEATURES) and model.n_context == 5
    te = load_dataset(with_pw, split=2)
    c = context_of_rows(te, PLANE_WAVE_FEATURES)
    assert c.shape[1] == 5 and np.allclose(c[:, 4], te["plane_wave_fraction"])
    onnx = OnnxModel(run)
    assert onnx.context == PLANE_WAVE_FEATURES and onnx.predict_rows(te)["logits"].shape == (len(c), N_CLASSES)
    rec = render(random_scene(4))
    with pytest.raises(InputError, match="refine"):
        Detector(run, min_confidence=0.0).analyse(rec)
    _, _, extra = Detector(run, min_confidence=0.0, refine=RefineConfig()).analyse(rec)
    assert len(extra["echoes"]) > 3 and all(0 <= e.plane_wave_fraction <= 1 for e in extra["echoes"])
    # a basic-context orientation model beside it gets its own four features
    orient = tmp_path / "orient"
    assert main(["train", "--data", str(data), "--task", "orient", "--out", str(orient), "--epochs", "1",
                 "--batch-size", "16", "--channels", "4,8,8", "--hidden", "16", "--context", "--quiet"]) == 0
    _, found, _ = Detector(run, orient_model=orient, min_confidence=0.0, refine=RefineConfig()).analyse(rec)
    assert all(lm.orientation_deg is not None for lm in found)


def test_a_separated_context_model_learns_from_built_flags_and_is_fed_them(tmp_path):
    """A dataset built with ``separate`` records which candidates the separation found (a
    ``separated`` column, 0/1, the same rows the front end gave); ``--context separated`` trains on
    the six features, the model's data config turns separation on in the detector, and the
    detector feeds every candidate's flag. A dataset without the column is refused."""
    from echomark.detect import Detector
    from echomark.features import SEPARATED_FEATURES, context_of_rows
    from echomark.simulate import random_scene, render
    from echomark.simulate.scene import ROBOT_SCENE, SceneConfig

    cfg = DatasetConfig(n_scenes=6, seed=5, empty_per_scene=6, grid="sector:70:40:6", refine=True, separate=True,
                        scene=dict(json.loads(json.dumps(ROBOT_SCENE))), chunk=3)
    out = tmp_path / "sep.h5"
    build_dataset(cfg, out, progress=False)
    d = load_dataset(out)
    assert set(np.unique(d["separated"])) <= {0, 1} and d["separated"].sum() > 0
    assert np.isfinite(d["plane_wave_fraction"]).all()
    c = context_of_rows(d, SEPARATED_FEATURES)
    assert c.shape == (len(d["label"]), 6) and np.array_equal(c[:, 5], d["separated"])
    run = tmp_path / "cls"
    args = ["train", "--task", "classify", "--out", str(run), "--epochs", "1", "--batch-size", "16",
            "--channels", "4,8,8", "--hidden", "16", "--context", "separated", "--quiet"]
    assert main([*args, "--data", str(out)]) == 0
    model, mcfg = load_model(run)
    assert mcfg["context"] == list(SEPARATED_FEATURES) and model.n_context == 6
    det = Detector(run, min_confidence=0.0)
    rec = render(random_scene(7001, config=SceneConfig(**ROBOT_SCENE)))
    assert det.front_end_for(rec).separate is not None
    _, _, extra = det.analyse(rec)
    assert any(e.separated for e in extra["echoes"]) and extra["probabilities"].shape[0] == len(extra["echoes"])
    plain = tmp_path / "plain.h5"
    build_dataset(DatasetConfig(**{**json.loads(json.dumps(cfg.__dict__, default=list)), "separate": False,
                                   "splits": cfg.splits}), plain, progress=False)
    assert main([*args, "--data", str(plain)]) == 2


@pytest.mark.slow
def test_shift_augmentation_is_seeded_resumable_and_recorded(data, tmp_path):
    """``--shift-frames``: the same seed gives the same weights, a resumed run those of an
    uninterrupted one, 0 is the plain run's training exactly, and the run records it."""
    from safetensors.numpy import load_file

    from echomark.errors import InputError
    from echomark.models.train import TrainConfig, shifted_frames

    opts = ["--data", str(data), "--task", "classify", "--channels", "4,8,8", "--hidden", "16", "--batch-size", "16",
            "--precision", "fp32", "--quiet"]
    assert main(["train", *opts, "--out", str(tmp_path / "plain"), "--epochs", "2"]) == 0
    assert main(["train", *opts, "--out", str(tmp_path / "zero"), "--epochs", "2", "--shift-frames", "0"]) == 0
    assert main(["train", *opts, "--out", str(tmp_path / "whole"), "--epochs", "3", "--shift-frames", "3"]) == 0
    assert main(["train", *opts, "--out", str(tmp_path / "cut"), "--epochs", "1", "--shift-frames", "3"]) == 0
    assert main(["train", *opts, "--out", str(tmp_path / "cut"), "--epochs", "3", "--shift-frames", "3"]) == 0
    w = {run: load_file(str(tmp_path / run / "last.safetensors")) for run in ("plain", "zero", "whole", "cut")}
    for k in w["plain"]:
        np.testing.assert_array_equal(w["plain"][k], w["zero"][k], err_msg=k)
        np.testing.assert_allclose(w["whole"][k], w["cut"][k], rtol=0, atol=1e-6, err_msg=k)
    assert json.loads((tmp_path / "whole" / "config.json").read_text())["shift_frames"] == 3
    # a run with another shift is another run, not a resume
    assert main(["train", *opts, "--out", str(tmp_path / "whole"), "--epochs", "4", "--shift-frames", "2"]) == 2
    # the shift moves the image and repeats its edge; out-of-range values are refused
    x = np.random.default_rng(0).random((3, 40, 106)).astype(np.float32)
    y = shifted_frames(x, np.array([0, 2, -5]))
    np.testing.assert_array_equal(y[0], x[0])
    np.testing.assert_array_equal(y[1, :, 2:], x[1, :, :-2])
    np.testing.assert_array_equal(y[1, :, :2], x[1, :, :1].repeat(2, axis=1))
    np.testing.assert_array_equal(y[2, :, :-5], x[2, :, 5:])
    for bad in (-1, 21, 1.5, True):
        with pytest.raises(InputError, match="shift_frames"):
            TrainConfig(task="classify", shift_frames=bad)
    with pytest.raises(InputError, match="shift_rows"):
        TrainConfig(task="classify", shift_frames=2, shift_rows="dishes")
    # shifting the empty rows only is another training than shifting all
    assert main(["train", *opts, "--out", str(tmp_path / "empty"), "--epochs", "3", "--shift-frames", "3",
                 "--shift-rows", "empty"]) == 0
    e = load_file(str(tmp_path / "empty" / "last.safetensors"))
    assert any(not np.array_equal(e[k], w["whole"][k]) for k in e)
    assert json.loads((tmp_path / "empty" / "config.json").read_text())["shift_rows"] == "empty"


def test_an_ensemble_averages_its_members_logits_in_one_onnx_graph(data, tmp_path, capsys):
    runs = [tmp_path / f"s{seed}" for seed in (0, 1)]
    for seed, run, channels in zip((0, 1), runs, ("4,8,12", "6,6,8")):  # members of other widths may be averaged
        assert main(["train", "--data", str(data), "--task", "classify", "--out", str(run), "--seed", str(seed),
                     "--context", "--epochs", "2", "--channels", channels, "--hidden", "24", "--quiet"]) == 0
    ens = tmp_path / "x2"
    assert main(["ensemble", "--out", str(ens), "--data", str(data), *map(str, runs)]) == 0
    assert "ensemble of 2 runs (seeds 0, 1)" in capsys.readouterr().out
    te = load_dataset(data, split=2)
    members = [OnnxModel(r).predict_rows(te)["logits"] for r in runs]
    assert not np.allclose(members[0], members[1], atol=1e-2)  # two seeds, two networks
    model = OnnxModel(ens)
    z = model.predict_rows(te)["logits"]
    assert z.shape == members[0].shape and np.allclose(z, np.mean(members, axis=0), atol=1e-4)
    cfg = model.config
    assert cfg["seed"] == [0, 1] and [m["run"] for m in cfg["ensemble"]["members"]] == ["s0", "s1"]
    assert cfg["context"] == json.loads((runs[0] / "config.json").read_text())["context"]
    # its own decision rule and temperature, fitted on the validation split's ensemble logits
    va = load_dataset(data, split=1)
    zv = model.predict_rows(va)["logits"]
    offsets, decision = choose_offsets(zv, va["label"], cfg["class_weights"], "auto")
    assert np.allclose(model.offsets, offsets) and cfg["decision"] == decision
    assert cfg["temperature"] == pytest.approx(fit_temperature(zv + offsets, va["label"]), rel=1e-6)
    assert cfg["calibrated_on"] == dict(data=str(data), split=1, n=len(va["label"]))
    assert not list(tmp_path.glob("*.partial"))
    log = (ens / "log.csv").read_text().splitlines()
    assert log[0].startswith("member,epoch,train_loss") and len(log) == 1 + 2 * 2
    assert [r.split(",")[0] for r in log[1:]] == ["s0", "s0", "s1", "s1"]
    # the safetensors weights rebuild the same network in torch
    net, _ = load_model(ens)
    ctx = torch.from_numpy(context_of_rows(te, model.context)[:4].astype(np.float32))
    with torch.no_grad():
        zt = net(torch.from_numpy(te["cochleograms"][:4]), ctx).numpy()
    assert np.allclose(zt, z[:4], atol=1e-4)
    assert [m.trunk[0].out_channels for m in net.members] == [4, 6]
    # an orientation ensemble: no decision rule to fit; its output is the members' mean too
    oris = [tmp_path / f"o{seed}" for seed in (0, 1)]
    for seed, run in zip((0, 1), oris):
        assert main(["train", "--data", str(data), "--task", "orient", "--out", str(run), "--seed", str(seed),
                     "--epochs", "1", "--channels", "4,8,12", "--hidden", "24", "--quiet"]) == 0
    capsys.readouterr()
    assert main(["ensemble", "--out", str(tmp_path / "ox"), "--data", str(data), *map(str, oris)]) == 2
    assert "no decision rule to fit" in capsys.readouterr().err and not (tmp_path / "ox").exists()
    assert main(["ensemble", "--out", str(tmp_path / "ox"), *map(str, oris)]) == 0
    assert "no decision rule" in capsys.readouterr().out
    o = [OnnxModel(r).predict(te["cochleograms"])["orientation_deg"] for r in oris]
    assert np.allclose(OnnxModel(tmp_path / "ox").predict(te["cochleograms"])["orientation_deg"], np.mean(o, axis=0),
                       atol=1e-3)


def test_an_ensemble_refuses_members_trained_differently(data, tmp_path, capsys):
    small = ["--epochs", "1", "--channels", "4,8,12", "--hidden", "24", "--quiet"]
    a, b, o = tmp_path / "a", tmp_path / "b", tmp_path / "o"
    assert main(["train", "--data", str(data), "--task", "classify", "--out", str(a), *small]) == 0
    assert main(["train", "--data", str(data), "--task", "classify", "--out", str(b), "--context", *small]) == 0
    assert main(["train", "--data", str(data), "--task", "orient", "--out", str(o), *small]) == 0
    a1 = tmp_path / "a1"  # run a's recipe with another seed: other weights
    assert main(["train", "--data", str(data), "--task", "classify", "--out", str(a1), "--seed", "1", *small]) == 0
    capsys.readouterr()
    import shutil

    def altered(name, source=a, **changes):  # a copy of a run whose config.json says something else
        run = shutil.copytree(source, tmp_path / name)
        cfg = json.loads((run / "config.json").read_text())
        for key, value in changes.items():
            where, _, sub = key.partition(".")
            (cfg[where].__setitem__(sub, value) if sub else cfg.__setitem__(key, value))
        (run / "config.json").write_text(json.dumps(cfg))
        return run

    w = json.loads((a / "config.json").read_text())["class_weights"]
    other_grid = altered("grid", **{"data_config.grid": "sector:70:40:4"})
    other_weights = altered("weights", class_weights=[1.5 * v for v in w])
    for members, needle in (([a, b], "differ in 'context'"), ([a, o], "differ in 'task'"),
                            ([a, other_grid], "differ in 'data_config.grid'"),
                            ([a, other_weights], "class weights differ by more than 10%"),
                            ([a], "at least two member runs"), ([a, a], "the same run is given twice"),
                            ([a, altered("copy")], "byte-identical weights")):
        assert main(["ensemble", "--out", str(tmp_path / "x"), *map(str, members)]) == 2
        assert needle in capsys.readouterr().err
    assert main(["ensemble", "--out", str(a), str(a), str(b)]) == 2
    assert "would overwrite one of its members" in capsys.readouterr().err
    assert main(["ensemble", "--out", str(b), str(a), str(other_grid)]) == 2  # another run is not overwritten
    assert "holds a training run, not an ensemble" in capsys.readouterr().err
    assert main(["ensemble", "--out", str(tmp_path / "x"), str(a), str(tmp_path / "nope")]) == 2
    assert "cannot read config.json" in capsys.readouterr().err
    assert not (tmp_path / "x").exists() and not list(tmp_path.glob("*.partial"))
    # other scenes through the same front end (another build: other scenes and counts, a switch an
    # older build recorded as None) may be averaged, class weights within 10 % too
    other_build = altered("build", a1, **{"data_config.n_scenes": 99, "data_config.clean": None},
                          class_weights=[1.05 * v for v in w])
    assert main(["ensemble", "--out", str(tmp_path / "x"), str(a), str(other_build)]) == 0
    assert "run `echomark calibrate`" in capsys.readouterr().out
    cfg = json.loads((tmp_path / "x" / "config.json").read_text())
    assert cfg["decision"]["copied_from"] == "a" and cfg["calibrated_on"] is None
    # an ensemble's folder may be made again, with --force; an ensemble is no member
    assert main(["ensemble", "--out", str(tmp_path / "x"), str(a), str(other_build)]) == 2
    assert "holds an ensemble already" in capsys.readouterr().err
    assert main(["ensemble", "--out", str(tmp_path / "x"), str(a), str(other_build), "--force"]) == 0
    assert main(["ensemble", "--out", str(tmp_path / "y"), str(a), str(tmp_path / "x")]) == 2
    assert "is itself an ensemble" in capsys.readouterr().err
