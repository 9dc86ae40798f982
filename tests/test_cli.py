import json

import numpy as np
import pytest

from echomark.cli import main


@pytest.fixture(scope="module")
def example(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    assert main(["example", str(d / "scene.h5")]) == 0
    return d


def test_echoes_json_lists_the_example_reflectors(example, capsys):
    capsys.readouterr()
    assert main(["echoes", str(example / "scene.h5"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    echoes = out["echoes"]
    assert {"range_m", "azimuth_deg", "elevation_deg", "strength", "snr_db"} <= set(echoes[0])
    got = sorted((round(e["range_m"], 2), round(e["azimuth_deg"])) for e in echoes)
    assert got == [(1.2, -30), (2.0, 10), (3.1, 35)]
    assert [e["strength"] for e in echoes] == sorted([e["strength"] for e in echoes], reverse=True)
    assert all(e["plane_wave_fraction"] is None for e in echoes)  # measured only with refined directions
    for flag in ("--refine", "--joint"):  # the example's three reflectors are far apart: the joint fit changes nothing
        assert main(["echoes", str(example / "scene.h5"), "--json", flag]) == 0
        refined = json.loads(capsys.readouterr().out)["echoes"]
        assert sorted((round(e["range_m"], 2), round(e["azimuth_deg"])) for e in refined) == got
        assert all(e["plane_wave_fraction"] > 0.9 for e in refined)
    # three far-apart reflectors hide nothing: separating the channels adds no echo
    assert main(["echoes", str(example / "scene.h5"), "--json", "--refine", "--separate"]) == 0
    separated = json.loads(capsys.readouterr().out)["echoes"]
    assert sorted((round(e["range_m"], 2), round(e["azimuth_deg"])) for e in separated) == got
    assert not any(e["separated"] for e in separated)
    assert main(["echoes", str(example / "scene.h5"), "--joint", "--separate"]) == 2
    assert "joint and separate" in capsys.readouterr().err


def test_vendor_bin_with_a_custom_call_flag_and_3d_grid(tmp_path, capsys):
    assert main(["example", str(tmp_path / "m.bin")]) == 0
    capsys.readouterr()
    assert main(["echoes", str(tmp_path / "m.bin"), "--call-hz", "80000:25000", "--call-ms", "2.5",
                 "--grid", "3d:1500", "--json"]) == 0
    echoes = json.loads(capsys.readouterr().out)["echoes"]
    assert any(abs(e["range_m"] - 2.0) < 0.01 and abs(e["azimuth_deg"] - 10) < 2 and abs(e["elevation_deg"]) < 2
               for e in echoes)


def test_image_and_cochleogram_outputs(example):
    assert main(["image", str(example / "scene.h5"), "--out", str(example / "img.png")]) == 0
    assert (example / "img.png").read_bytes()[:4] == b"\x89PNG"
    assert main(["cochleogram", str(example / "scene.h5"), "--range-m", "2.0", "--azimuth-deg", "10",
                 "--out", str(example / "c.npy")]) == 0
    c = np.load(example / "c.npy", allow_pickle=False)
    assert c.shape == (40, 106) and c.dtype == np.float32
    assert main(["cochleogram", str(example / "scene.h5"), "--range-m", "2.0", "--azimuth-deg", "10",
                 "--out", str(example / "c.png")]) == 0


def test_bad_input_is_a_one_line_error_not_a_traceback(tmp_path, capsys):
    (tmp_path / "t.bin").write_bytes(b"\0" * 1000)
    assert main(["echoes", str(tmp_path / "t.bin")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("echomark: error:") and "t.bin" in err and "Traceback" not in err
    np.save(tmp_path / "x.npy", np.zeros((32, 5000), np.float32))
    assert main(["echoes", str(tmp_path / "x.npy")]) == 2
    assert "--fs-hz" in capsys.readouterr().err


def test_dead_channel_is_reported(tmp_path, capsys):
    from echomark.simulate import PointReflector, point_reflector_recording

    rec = point_reflector_recording([PointReflector(2.0, 0.0, 0.0, 0.1)], noise_rms=0.01, seed=0)
    x = rec.signals.copy()
    x[3] = 0
    np.save(tmp_path / "d.npy", x)
    assert main(["echoes", str(tmp_path / "d.npy"), "--fs-hz", "450000", "--json", "--exclude-bad-channels"]) == 0
    cap = capsys.readouterr()
    out = json.loads(cap.out)
    assert out["dead_channels"] == [3] and out["excluded_channels"] == [3]
    assert "dead channels [3]" in cap.err


def test_ts_json_for_a_sphere_matches_the_modal_series(capsys):
    assert main(["ts", "--sphere-radius-mm", "20", "--freq-khz", "40:80:20", "--incidence-deg", "0", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["freq_hz"] == [40e3, 60e3, 80e3]
    assert np.allclose(out["ts_db"], out["exact_ts_db"], atol=0.5)
    assert np.allclose(out["ts_db"], 20 * np.log10(0.01), atol=0.5)  # geometric limit a / 2


def test_ts_dish_alone_and_bad_arguments(capsys):
    assert main(["ts", "--dish-radius-mm", "10", "--no-backplate", "--freq-khz", "30:40:10", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["object"]["backplate"] is None and len(out["ts_db"]) == 2 and out["orders"] == 3
    assert main(["ts", "--dish-radius-mm", "10", "--cut", "1.5", "--freq-khz", "30:40:10"]) == 2
    assert "--cut" in capsys.readouterr().err
    assert main(["ts", "--mesh", "/nonexistent.stl", "--freq-khz", "30:40:10"]) == 2


def test_dish_export_for_printing(tmp_path, capsys):
    from echomark.simulate.surfaces import Surface

    assert main(["dish", "--radius-mm", "10", "--element-mm", "1.0", "--out", str(tmp_path / "d.stl")]) == 0
    s = Surface.load(tmp_path / "d.stl")
    span = s.vertices.max(axis=0) - s.vertices.min(axis=0)
    assert span[1] == pytest.approx(2 * 0.0194, abs=0.002)  # the round plate: opening radius + 10 mm
    assert main(["dish", "--radius-mm", "10", "--out", str(tmp_path / "d.txt")]) == 2


def test_printed_angles_have_no_negative_zero_and_help_names_a_default_once():
    from types import SimpleNamespace

    from echomark.cli._common import _landmark_line
    from echomark.cli import build_parser

    lm = SimpleNamespace(class_name="R30", radius_mm=30.0, range_m=1.5, azimuth_deg=-0.04, elevation_deg=-0.02,
                         orientation_deg=-0.01, confidence=0.9, snr_db=20.0, low_confidence=False, ghost=False)
    line = _landmark_line(lm)
    assert "azimuth   +0.0 deg" in line and "elevation  +0.0 deg" in line and "orientation  +0.0 deg" in line
    assert "-0.0" not in line
    lm.azimuth_deg = -0.06  # a real negative angle keeps its sign
    assert "azimuth   -0.1 deg" in _landmark_line(lm)
    sub = next(a for a in build_parser()._actions if hasattr(a, "choices") and a.choices and "localize" in a.choices)
    text = sub.choices["localize"].format_help()
    options = text[text.index("options:"):]
    model_help = " ".join(options[options.index("--model MODEL"):].split("--min-confidence")[0].split())
    assert model_help.count("default") == 1 and "(default: robot," in model_help, model_help


def test_evaluate_names_its_report_without_a_doubled_slash(tmp_path, capsys, monkeypatch):
    import echomark.models.evaluate as ev

    monkeypatch.setattr(ev, "evaluate", lambda model, data, out, split: {"n": 3, "accuracy": 1.0, "empty_accuracy": None})
    assert main(["evaluate", "--data", str(tmp_path / "d.h5"), "--model", str(tmp_path), "--out",
                 f"{tmp_path}/rep/"]) == 0
    out = capsys.readouterr().out
    assert f"wrote {tmp_path}/rep/report.json and report.md" in out and "//" not in out
