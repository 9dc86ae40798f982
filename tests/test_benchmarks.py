"""The benchmark scripts the README quotes run (on one scene, a few repeats: a smoke test, not a timing)."""

import importlib.util
import json
import sys

import numpy as np
import pytest
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
#: each runs a benchmark end to end (seconds to a minute): outside the fast subset
pytestmark = pytest.mark.slow


def _script(name):
    sys.path.insert(0, str(BENCH))  # for their shared _results module
    try:
        spec = importlib.util.spec_from_file_location(f"bench_{name}", BENCH / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
    finally:
        sys.path.remove(str(BENCH))
    return mod


def test_conditions_benchmark_runs_and_writes_its_table(tmp_path, capsys):
    out = tmp_path / "c.json"
    assert _script("conditions").main(["--scenes", "1", "--by-class", "--operating-points", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "per true class" in printed and "keeping detections of at least" in printed
    res = json.loads(out.read_text())
    assert set(res["conditions"]) == set(_script("conditions").CONDITIONS)
    for row in res["conditions"].values():
        assert row["scenes"] == 1 and row["landmarks"] >= 1
        assert abs(row["found"] + row["wrong_class"] + row["missed"] - 1) < 1e-12
        assert 0 <= row["not_proposed"] <= row["missed"]  # a landmark with no candidate is missed
        assert all(p["proposed"] for p in row["per_landmark"] if p["outcome"] != "missed")
        found = [p for p in row["per_landmark"] if p["outcome"] == "found"]
        assert row["errors"]["n"] == len(found)
        # every landmark lands in exactly one of the per-class columns
        for name, b in row["by_class"].items():
            mine = [p for p in row["per_landmark"] if p["class_name"] == name]
            assert b["n"] == len(mine) == b["found"] + b["wrong"] + b["called_empty"] + b["dropped"] + b["not_proposed"]
            assert b["found"] == sum(p["outcome"] == "found" for p in mine)
        if found:  # the rms over the found landmarks' errors, each within the labelling rule
            err = np.array([p["range_error_m"] for p in found])
            assert row["errors"]["range_error_m"]["rms"] == pytest.approx(np.sqrt(np.mean(err**2)))
            assert all(abs(p["range_error_m"]) < 0.10 and abs(p["azimuth_error_deg"]) < 5 for p in found)
        # demanding no confidence is the table itself; demanding more keeps fewer of each
        points = row["operating_points"]
        assert points[0]["min_confidence"] == 0 and points[0]["found"] == row["found"]
        assert points[0]["wrong_class"] == row["wrong_class"]
        assert points[0]["false_per_measurement"] == row["false_per_measurement"] == len(row["false_confidences"])
        for a, b in zip(points, points[1:]):
            assert b["found"] <= a["found"] and b["false_per_measurement"] <= a["false_per_measurement"]
        assert points[-1]["found"] == sum(p["outcome"] == "found" and p["confidence"] >= 0.99 for p in found) / row["landmarks"]


def test_detector_benchmark_runs_every_variant(tmp_path, capsys):
    out = tmp_path / "d.json"
    assert _script("detect").main(["--repeats", "1", "--scenes", "1", "--separate", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert {"default", "fir511", "serial CNN", "direct PSF", "drifting air", "2D refined", "3D sector", "3D 2.5deg",
            "3D 1500", "robot bundle", "robot separated"} <= set(res["stages_ms"])
    assert set(res["candidates"]) == set(res["stages_ms"])
    assert res["ratio_to_default"]["default"] == 1.0


def test_bearing_benchmark_runs_every_front_end(tmp_path, capsys):
    out = tmp_path / "b.json"
    assert _script("bearing").main(["--cases", "1", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert set(res["front_ends"]) == set(_script("bearing").FRONT_ENDS)
    for row in res["front_ends"].values():
        assert row["cases"] == 1 and row["isolated_rms_deg"] < 1.5


def test_stream_benchmark_runs_and_reads_everything_back(tmp_path, capsys):
    out = tmp_path / "s.json"
    assert _script("stream").main(["--frames", "8", "--frames-3d", "3", "--pool", "1", "--rates-3d", "27.5",
                                   "--repeats", "1", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert set(res["variants"]) == {"2D", "2D + image + raw", "3D robot @ 27.5 Hz"}
    for row in res["variants"].values():
        assert row["all_read_back"] and row["frames"] == row["processed"] + row["dropped"] + row["failed"]
        assert row["latency_ms"]["count"] == row["processed"] and row["processed"] >= 1
    assert res["variants"]["2D"]["frames"] == 8


def test_kidnapped_benchmark_runs(tmp_path, capsys):
    out = tmp_path / "k.json"
    assert _script("kidnapped").main(["--paths", "loop", "--starts", "1", "--length-m", "5", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["summary"]["kidnappings"] == 1 and len(res["rows"]) == 1
    assert res["summary"]["tries_other_map"] == 2  # the figure8 and corridor maps, not the same path's


def test_localize_benchmark_runs_both_back_ends(tmp_path, capsys):
    out = tmp_path / "l.json"
    assert _script("localize").main(["--paths", "loop", "--seeds", "0", "--length-m", "10", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert [r["backend"] for r in res["rows"]] == ["ekf", "gtsam", "gtsam3d"] and res["rows"][0]["ratio_to_ekf"] == 1.0
    assert all(r["ate_m"] < r["odometry_ate_m"] for r in res["rows"])


def test_unproposed_benchmark_names_what_hides_a_dish(tmp_path, capsys):
    """Robot scene 7003: an R10 0.76 m away, 37 deg up, on a tripod whose legs reach the sensor's
    height (0.21 m): without CLEAN their echoes, 10-20 deg away and 7-18 cm nearer, hide it, and
    alone it is proposed; the robot bundle's front end (with CLEAN) proposes it."""
    out = tmp_path / "u.json"
    assert _script("unproposed").main(["--scenes", "1", "--seed", "7003", "--no-clean", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["landmarks"] == 1 and res["unproposed"] == 1 and res["clean"] is False
    row = res["rows"][0]
    assert row["class_name"] == "R10" and row["mount"] == "tripod"
    assert "own mount" in row["freed_by"] and "all of these" in row["freed_by"]
    assert "room reflections" not in row["freed_by"] and "clutter" not in row["freed_by"]
    assert "1 of 1 landmarks never proposed" in capsys.readouterr().out
    assert _script("unproposed").main(["--scenes", "1", "--seed", "7003", "--out", str(out)]) == 0
    assert json.loads(out.read_text())["unproposed"] == 0


def test_unproposed_benchmark_with_the_channels_separated(tmp_path):
    """Robot scene 7021: an R10 on a wall 1.53 m away at -39 deg, beside an echo 17 dB stronger
    29 deg away at its range (6 mm nearer) and one 22 dB stronger 12 cm nearer; the robot
    bundle's front end (CLEAN on the envelope) does not propose it, with the strongest echoes
    subtracted from the channels it does."""
    out = tmp_path / "u.json"
    assert _script("unproposed").main(["--scenes", "1", "--seed", "7021", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["unproposed"] >= 1 and res["separate"] is False
    assert any(r["class_name"] == "R10" and r["mount"] == "wall" for r in res["rows"])
    assert _script("unproposed").main(["--scenes", "1", "--seed", "7021", "--separate", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["separate"] is True and not any(r["class_name"] == "R10" for r in res["rows"])


def test_conditions_benchmark_tells_the_sensor_height_and_runs_clean(tmp_path):
    """`conditions.py --clean --sensor-height` (docs quote both): the flags reach the detector and
    the results say so."""
    out = tmp_path / "c.json"
    assert _script("conditions").main(["--scenes", "1", "--empty", "1", "--only", "robot", "--model", "robot",
                                       "--clean", "--sensor-height", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["sensor_height_told"] is True and "CleanConfig" in res["front_end"]["clean"]
    assert list(res["conditions"]) == ["robot scenes (1-4 dishes, poles, walls, floor)"]
    assert _script("conditions").main(["--scenes", "1", "--empty", "0", "--only", "robot", "--separate",
                                       "--out", str(out)]) == 0
    assert "SeparateConfig" in json.loads(out.read_text())["front_end"]["separate"]
