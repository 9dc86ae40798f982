"""Bad, huge and misleading inputs to the robot commands (``place``, ``localize``, ``ensemble``),
run in this process through ``cli.main`` where a command can be run in a second or two, else
through the library call the command makes.

The oracle (``check``), for every command case:
- the command ends with exit 0 and a correct result (the case's own check, which includes the
  ``echomark: warning:`` lines an input that looks wrong must give), or with exit 2 and exactly
  one ``echomark: error:`` line that names the file or option at fault and says how to fix it
  (a parenthesised part); argparse's own refusals name the option;
- never a traceback, never another exit status, never a hang (SIGALRM: ``LIMIT_S`` per case);
- never a NaN or an infinity in a JSON line printed.
Library cases: a result that is right by hand-worked numbers, or an ``InputError`` naming the
field; the size bounds of ``place``: the time and memory of a large sparse plan.
"""

from __future__ import annotations

import json
import math
import re
import time
import tracemalloc
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest


from _harness import run_command
from echomark.errors import InputError

LIMIT_S = 15
BIG = "9" * 400  # a JSON integer no float can hold


def run(argv, capsys, limit_s: int = LIMIT_S):
    """(rc, stdout, stderr, kind of failure or None) of one in-process command."""
    return run_command(argv, capsys, limit_s)[:4]


def check(rc, out, err, kind, *, needle=None, ok=None) -> str | None:
    """The failure, or None when the outcome is acceptable (see the module docstring)."""
    if kind:
        return kind
    if "Traceback" in err or "Traceback" in out:
        return "traceback"
    for line in out.splitlines():
        if line.startswith("{"):
            nums = []

            def walk(v):
                if isinstance(v, dict):
                    [walk(x) for x in v.values()]
                elif isinstance(v, list):
                    [walk(x) for x in v]
                elif isinstance(v, float):
                    nums.append(v)

            walk(json.loads(line))
            if not all(math.isfinite(v) for v in nums):
                return "NaN in output"
    if rc == 2:
        if needle is None:
            return f"exit 2, expected a result: {err[-300:]}"
        if err.startswith("usage:") or "\nusage:" in err:
            return None if needle in err else "usage error names the wrong thing"
        lines = [line for line in err.splitlines() if line.startswith("echomark: error:")]
        if len(lines) != 1:
            return f"{len(lines)} error lines"
        if needle not in lines[0]:
            return f"error does not name {needle!r}: {lines[0]}"
        return None if re.search(r"\(.+\)", lines[0]) else "error without a fix"
    if rc == 0:
        if needle is not None and ok is None:
            return "exit 0, expected an error"
        return ok(out, err) if ok else None
    return f"exit status {rc}"


def _plan(path: Path, positions, extra: str = "") -> Path:
    marks = [{"id": f"M{k}", "position_m": [float(x), float(y), 0.8]} for k, (x, y) in enumerate(positions)]
    path.write_text(json.dumps({"landmarks": marks}) if not extra else extra)
    return path


def _warnings(err: str) -> list[str]:
    return [line for line in err.splitlines() if line.startswith("echomark: warning:")]


# -- place -----------------------------------------------------------------------------------------

def _per_dish_is_a_probability(out, err):
    r = json.loads(out)
    if not all(0.0 <= q <= 1.0 + 1e-12 for q in r["per_landmark"]) or r["max_per_landmark"] > 1.0 + 1e-12:
        return f"per-dish figure beyond 1: {r['max_per_landmark']}"
    return None


def test_place_cases(tmp_path, capsys):
    rng = np.random.default_rng(3)
    big_int = _plan(tmp_path / "big.json", [], '{"landmarks": [{"id": "a", "position_m": [1, %s]}]}' % BIG)
    inf_face = _plan(tmp_path / "inf.json", [], '{"landmarks": [{"id": "a", "position_m": [1, 2], "facing_deg": 1e400}]}')
    far = _plan(tmp_path / "far.json", [], '{"landmarks": [{"id": "a", "position_m": [1e9, 2]}]}')
    deep = _plan(tmp_path / "deep.json", [], "[" * 100_000 + "]" * 100_000)
    conf_big = tmp_path / "report.json"
    conf_big.write_text('{"confusion": [[%s]]}' % BIG)
    dense = _plan(tmp_path / "dense.json", rng.uniform(0, 3, (400, 2)))  # every mount sees every other
    crowded = _plan(tmp_path / "crowded.json", rng.uniform(0, 3, (2100, 2)))  # 2.2 million pairs
    cases = [
        ("400-digit integer", ["--plan", big_int], "big.json", None),
        ("infinite facing", ["--plan", inf_face], "facing_deg", None),
        ("a mount 10^9 m out", ["--plan", far], "position_m", None),
        ("400-digit confusion count", ["--plan", dense, "--confusion", conf_big], "report.json", None),
        ("a plan nested 100,000 deep", ["--plan", deep], "deep.json", None),
        ("a confusion nested 100,000 deep", ["--plan", dense, "--confusion", deep], "deep.json", None),
        ("too many pairs", ["--plan", crowded], "--together-m", None),
        ("400 mounts in 3 x 3 m", ["--plan", dense, "--json"], None, _per_dish_is_a_probability),
    ]
    failures = []
    for k, (name, argv, needle, ok) in enumerate(cases):
        t0 = time.perf_counter()
        res = run(["place", *argv, "--out", tmp_path / f"out{k}.json"], capsys)
        problem = check(*res, needle=needle, ok=ok)
        if problem:
            failures.append((name, problem))
        if name.startswith("400 mounts"):
            assert time.perf_counter() - t0 < 10  # was minutes (a full re-score per swap)
    assert not failures, failures


def test_place_per_dish_figure_is_a_probability_by_hand():
    """Mount 0 sees mounts 1, 2 (both R15) and 3 (R10, its own class); under the default
    confusion (90 % right, the rest to the neighbouring radii) a detection of an R10 is reported
    R15 with 0.1 and R10 with 0.9: P(taken for a dish seen with it) = 0.1 + 0.9 = 1.0, not the
    sum over neighbours 0.1 + 0.1 + 0.9 = 1.1 (the "110 %"). Mount 1 sees only mount 0:
    C[R15, R10] = 0.05."""
    from echomark.localize.measurements import default_confusion
    from echomark.localize.placement import _exposure, _neighbours

    pairs = np.array([[0, 1], [0, 2], [0, 3]])
    indptr, indices = _neighbours(4, pairs)
    per = _exposure(np.array([0, 1, 1, 0]), indptr, indices, default_confusion())
    assert per == pytest.approx([1.0, 0.05, 0.05, 0.9])


def test_place_probabilities_stay_below_one_and_the_search_stays_good():
    from echomark.localize.measurements import default_confusion
    from echomark.localize.placement import _pairs, _score, assign_classes

    conf = default_confusion()
    pos = np.random.default_rng(1).uniform(0, 2, (40, 2))  # 40 mounts together: classes repeat
    p = assign_classes(pos, conf, together_m=6.0, seed=0)
    assert max(p.per_landmark) <= 1.0 + 1e-12 and p.pairs_seen_together == 40 * 39 // 2
    counts = np.bincount(p.classes, minlength=10)
    assert counts.max() - counts.min() <= 1  # all seen together: the classes spread evenly
    pairs, sym = _pairs(pos, 6.0), conf + conf.T
    assert p.expected_confusion == pytest.approx(_score(np.array(p.classes), pairs, sym))


def test_kd_tree_pairs_are_the_dense_ones():
    from echomark.localize.placement import _pairs

    rng = np.random.default_rng(7)
    pos = rng.uniform(0, 30, (300, 3))
    d = np.hypot(*(pos[:, None, :2] - pos[None, :, :2]).transpose(2, 0, 1))
    i, j = np.nonzero(np.triu(d < 4.0, k=1))
    dense = {(int(a), int(b)) for a, b in zip(i, j)}
    got = _pairs(pos, 4.0)
    assert len(got) == len(dense) > 100 and {(int(a), int(b)) for a, b in got} == dense


def test_place_on_a_large_sparse_plan_is_bounded_in_time_and_memory():
    from echomark.localize.placement import MAX_MOUNTS, _neighbours, _pairs, assign_classes

    pos = np.random.default_rng(0).uniform(0, 700, (10_000, 2))  # one mount per 49 m^2
    tracemalloc.start()
    pairs = _pairs(pos, 6.0)
    _neighbours(len(pos), pairs)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 50e6  # a dense distance matrix alone would be 1.6 GB
    t0 = time.perf_counter()
    p = assign_classes(pos, together_m=6.0, restarts=2)
    assert time.perf_counter() - t0 < 8 and max(p.per_landmark) <= 1.0
    with pytest.raises(InputError, match="at most"):
        assign_classes(np.zeros((MAX_MOUNTS + 1, 2)))


# -- localize --------------------------------------------------------------------------------------

def test_localize_cases(tmp_path, capsys):
    demo = ["localize", "--demo", "--measurements", "simulated", "--length-m", "15", "--backend", "ekf", "--json"]
    big = tmp_path / "big.json"
    big.write_text('{"landmarks": [{"id": "a", "class_name": "R30", "position_m": [%s, 1, 0.5]}]}' % BIG)
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    far = tmp_path / "far.json"  # a map 50 m off the drive
    far.write_text(json.dumps({"landmarks": [{"id": "a", "class_name": "R30", "position_m": [60, 30, 0.8]},
                                             {"id": "b", "class_name": "R45", "position_m": [70, 30, 0.8]}]}))

    def warns_far(out, err):
        w = _warnings(err)
        if not any("never comes within" in line for line in w) or not any("no association" in line for line in w):
            return f"no warning for a map far off: {w}"
        return None

    def quiet(out, err):
        return f"warnings on a good run: {_warnings(err)}" if _warnings(err) else None

    cases = [
        ("400-digit map coordinate", [*demo, "--map", big], "big.json", None),
        ("map 50 m away", [*demo, "--map", far], None, warns_far),
        ("a good drive", demo, None, quiet),
        ("beyond --length-m's bound", [*demo[:-3], "--length-m", "10000"], "--length-m", None),
        ("one measurement", [*demo, "--length-m", "1", "--speed-m-s", "10", "--rate-hz", "0.1"], "--length-m", None),
        ("ten million measurements", [*demo, "--length-m", "1000", "--speed-m-s", "0.01", "--rate-hz", "100"],
         "--length-m", None),
        ("200 dishes on 2 m", [*demo, "--length-m", "2", "--landmarks", "200"], "--landmarks", None),
        ("a map nested 100,000 deep", [*demo, "--map", deep], "deep.json", None),
    ]
    failures = []
    for name, argv, needle, ok in cases:
        problem = check(*run(argv, capsys), needle=needle, ok=ok)
        if problem:
            failures.append((name, problem))
    assert not failures, failures


def test_a_drive_too_long_between_landmarks_is_an_error_not_a_gtsam_exception():
    """Ten dishes along 10 km: 1.7 km of odometry alone leave the pose uncertain by ~800 m and
    iSAM2's system singular (it was ``IndeterminateSystemException``)."""
    pytest.importorskip("gtsam")
    from echomark.localize import OdometryModel, place_landmarks, robot_path, simulate_detections
    from echomark.localize.run import localize_sequence

    # the back end itself: run_localization refuses such a drive before any work (the next test)
    truth = robot_path("figure8", length_m=10000.0, speed_m_s=10.0, rate_hz=2.0)
    world = place_landmarks(truth, 10, seed=0)
    start = (truth.x[0], truth.y[0], truth.yaw[0])
    with pytest.raises(InputError, match="cannot be estimated"):
        localize_sequence(world, start, np.diag([0.05**2, 0.05**2, np.deg2rad(2.0) ** 2]),
                          OdometryModel().increments(truth, seed=1), simulate_detections(truth, world, seed=2),
                          backend="gtsam", progress=False)


def test_demo_drives_the_factor_graph_cannot_finish_are_refused_before_any_work(capsys):
    """1 km with 10 dishes (one per 100 m) ran for minutes (45 % after 300 s, 7-9 s a measurement):
    refused at once, as a drive of more measurements than the graph takes; the EKF takes it."""
    pytest.importorskip("gtsam")
    demo = ["localize", "--demo", "--measurements", "simulated", "--json"]
    for argv, needle in (([*demo, "--length-m", "1000"], "--length-m"),
                         ([*demo, "--length-m", "350", "--landmarks", "9"], "--landmarks"),
                         ([*demo, "--length-m", "150", "--landmarks", "3", "--backend", "gtsam3d"], "--landmarks")):
        t0 = time.perf_counter()
        assert check(*run(argv, capsys), needle=needle) is None, argv
        assert time.perf_counter() - t0 < 3


def test_the_3d_factor_graph_takes_long_steps():
    """5 m between measurements (10 m/s at 2 Hz): the floor's random walk, held to one 0.07 m
    step's sigma, made iSAM2's system singular six measurements in."""
    pytest.importorskip("gtsam")
    from echomark.localize import run_localization

    s = run_localization(path="figure8", length_m=300.0, speed_m_s=10.0, rate_hz=2.0, n_landmarks=60,
                         backend="gtsam3d", progress=False).summary
    assert s["measurements"] == 61 and s["ate_m"] < 0.1 * s["odometry_ate_m"]  # 0.11 against 25.8 m


class _NoDetector:
    def detect(self, rec):
        return []


def _recorded(world, odometry_rows, times, **kw):
    from echomark.localize import localize_recorded
    from echomark.localize.paths import Trajectory

    a = np.asarray(odometry_rows, float)
    odo = Trajectory(a[:, 0], a[:, 1], a[:, 2], a[:, 3])
    recs = [SimpleNamespace(timestamp_s=t, source=f"r{k}.h5") for k, t in enumerate(times)]
    return localize_recorded(world, recs, odo, _NoDetector(), backend="ekf", progress=False, **kw).summary


def test_recorded_inputs_that_look_wrong_are_warned_about():
    from echomark.localize import LandmarkMap

    world = LandmarkMap.from_dict({"landmarks": [{"id": "a", "class_name": "R30", "position_m": [2, 1, 0.8]}]})
    t = np.arange(0, 20, 0.1)
    straight = np.stack([t, 0.2 * t, np.zeros_like(t), np.zeros_like(t)], 1)
    s = _recorded(world, straight, t[::5][1:-1])
    assert not any("never comes" in w or "degrees" in w or "outside" in w for w in s["warnings"])
    assert any("no association" in w for w in s["warnings"])  # nothing is detected by this detector
    # yaw logged in degrees: a turn of 90 deg over 2 s
    deg = straight.copy()
    deg[:, 3] = np.clip(t * 45.0, 0, 90)
    assert any("looks like degrees" in w for w in _recorded(world, deg, t[::5][1:-1])["warnings"])
    unwrapped = straight.copy()  # radians, unwrapped past 2 pi after turning on the spot: no warning
    unwrapped[:, 3] = t * 0.8
    assert not any("degrees" in w for w in _recorded(world, unwrapped, t[::5][1:-1])["warnings"])
    # a start 1 km off the map
    s = _recorded(world, straight, t[::5][1:-1], start=(1000.0, 0.0, 0.0))
    assert any(re.search(r"never comes within 15 m .*nearest 99\d m", w) for w in s["warnings"])
    # recordings outside the odometry's span: counted and warned; none inside: refused
    s = _recorded(world, straight, np.r_[t[::5][1:-1], 50.0, 60.0])
    assert s["outside_odometry"] == 2 and any("2 of 40 recordings fall outside" in w for w in s["warnings"])
    with pytest.raises(InputError, match="fall within the odometry"):
        _recorded(world, straight, [100.0, 200.0])


def test_odometry_and_map_numbers_are_bounded(tmp_path):
    from echomark.localize import LandmarkMap, read_trajectory_csv

    csv = tmp_path / "odo.csv"
    csv.write_text("timestamp_s,x_m,y_m,yaw_rad\n0,0,0,0\n1,1e300,0,0\n")
    with pytest.raises(InputError, match="x_m") as e:
        read_trajectory_csv(csv)
    assert "odo.csv" in str(e.value)
    bad = tmp_path / "map.json"
    for text, field in (('[%s, 1]' % BIG, "position_m"), ('[1, 1], "facing_deg": -1e400', "facing_deg"),
                        ('[1, "2"]', "position_m"), ('[1, true]', "position_m")):
        bad.write_text('{"landmarks": [{"id": "a", "class_name": "R30", "position_m": %s}]}' % text)
        with pytest.raises(InputError, match=field) as e:
            LandmarkMap.from_json(bad)
        assert "map.json" in str(e.value)


# -- ensemble --------------------------------------------------------------------------------------

def _member(src: Path, dest: Path, nudge: float | None) -> Path:
    import shutil

    shutil.copytree(src, dest)
    if nudge is not None:  # other weights: a member trained apart
        from safetensors import safe_open
        from safetensors.numpy import load_file, save_file

        with safe_open(str(dest / "model.safetensors"), framework="np") as f:
            meta = f.metadata()
        t = load_file(str(dest / "model.safetensors"))
        k = sorted(t)[0]
        t[k] = t[k] + np.asarray(nudge, t[k].dtype)
        save_file(t, str(dest / "model.safetensors"), metadata=meta)
    return dest


def test_ensemble_cases(tmp_path, capsys):
    import echomark

    run_dir = Path(echomark.__file__).parent / "bundles" / "paper" / "classify"
    a = _member(run_dir, tmp_path / "a", None)
    copy = _member(run_dir, tmp_path / "copy", None)
    damaged = _member(run_dir, tmp_path / "damaged", 0.01)
    (damaged / "model.safetensors").write_bytes((damaged / "model.safetensors").read_bytes()[:900])
    cases = [
        ("byte-identical members", [a, copy], "byte-identical"),
        ("a damaged model.safetensors", [a, damaged], "damaged/model.safetensors"),
        ("one run twice", [a, copy, tmp_path / "copy" / ".." / "a"], f"{tmp_path / 'copy' / '..' / 'a'}: the same run "
         f"is given twice: members 1 and 3 (as {a} too)"),
    ]
    failures = []
    for name, members, needle in cases:
        problem = check(*run(["ensemble", "--out", tmp_path / "x", *members], capsys), needle=needle)
        if problem:
            failures.append((name, problem))
    assert not failures, failures
    assert not (tmp_path / "x").exists() and not list(tmp_path.glob("*.partial"))


def test_an_ensemble_rebuilt_keeps_what_a_user_left_in_its_folder(tmp_path):
    from echomark.models.ensemble import _replace_own_files

    out, built = tmp_path / "x", tmp_path / "x.1.partial"
    out.mkdir()
    built.mkdir()
    for name in ("model.onnx", "config.json", "log.csv"):
        (out / name).write_text("old")
    (out / "notes.md").write_text("mine")
    for name in ("model.onnx", "config.json", "model.safetensors"):
        (built / name).write_text("new")
    _replace_own_files(built, out)
    assert {p.name: p.read_text() for p in out.iterdir()} == {
        "model.onnx": "new", "config.json": "new", "model.safetensors": "new", "notes.md": "mine"}
    assert not built.exists()


# -- recorded data: time order, truth coverage, units, encodings -----------------------------------

def _straight_drive():
    from echomark.localize import LandmarkMap

    world = LandmarkMap.from_dict({"landmarks": [{"id": "a", "class_name": "R30", "position_m": [2, 1, 0.8]}]})
    t = np.arange(0, 20, 0.1)
    return world, t, np.stack([t, 0.2 * t, np.zeros_like(t), np.zeros_like(t)], 1)


def test_recordings_at_one_time_are_in_order_and_share_a_pose():
    """Frames that arrive in one read of a stream share a timestamp (``stream --mcap --raw``):
    they are two measurements at one odometry pose; only a time that goes back is refused."""
    from echomark.localize import localize_recorded
    from echomark.localize.paths import Trajectory

    world, t, straight = _straight_drive()
    times = [1.0, 1.5, 1.5, 1.5, 2.0, 2.5]
    odo = Trajectory(*straight.T)
    recs = [SimpleNamespace(timestamp_s=v, source=f"r{k}.h5") for k, v in enumerate(times)]
    r = localize_recorded(world, recs, odo, _NoDetector(), backend="ekf", progress=False)
    assert r.summary["measurements"] == 6 and r.t_s.tolist() == times
    assert np.allclose(r.estimate[1], r.estimate[2]) and np.allclose(r.estimate[2], r.estimate[3])
    back = [SimpleNamespace(timestamp_s=v, source=f"r{k}.h5") for k, v in enumerate([1.0, 1.5, 1.5, 1.25])]
    with pytest.raises(InputError, match=r"r3\.h5: recordings out of time order: 1\.25 s comes after 1\.5 s") as e:
        localize_recorded(world, back, odo, _NoDetector(), backend="ekf", progress=False)
    assert "0.25 s earlier" in str(e.value)


def test_truth_that_covers_part_of_the_drive_scores_that_part_and_says_so():
    from echomark.localize.paths import Trajectory

    world, t, straight = _straight_drive()
    times = np.arange(1.0, 10.0)  # 9 measurements over 8 s
    part = straight[(t >= 0.0) & (t <= 2.05)]  # the truth logged over the first 2 s only
    s = _recorded(world, straight, times, truth=Trajectory(*part.T, source="truth.csv"))
    assert s["truth_measurements"] == 2
    assert any(w.startswith("truth.csv: the truth covers 2 of 9 measurements") and "over those 2 only" in w
               for w in s["warnings"])
    assert s["ate_m"] == pytest.approx(0.0, abs=1e-9)  # odometry = truth where both are logged
    assert s["rpe_m"] is None  # two poses: no motion over 10 steps to compare
    json.dumps(s, allow_nan=False)
    covered = _recorded(world, straight, times, truth=Trajectory(*straight.T, source="truth.csv"))
    assert covered["truth_measurements"] == 9 and not any("covers" in w for w in covered["warnings"])
    one = straight[t <= 1.05]
    with pytest.raises(InputError, match=r"truth\.csv: the truth covers 1 of 9 measurements"):
        _recorded(world, straight, times, truth=Trajectory(*one.T, source="truth.csv"))


def test_odometry_in_millimetres_is_warned_about():
    world, t, straight = _straight_drive()
    mm = straight.copy()
    mm[:, 1:3] *= 1000.0
    s = _recorded(world, mm, t[::5][1:-1])
    assert any(w.startswith("odometry: x_m, y_m move at 200 m/s") and "millimetres" in w for w in s["warnings"])
    cm = straight.copy()
    cm[:, 1:3] *= 100.0
    assert any("centimetres" in w for w in _recorded(world, cm, t[::5][1:-1])["warnings"])
    jump = straight.copy()  # metres with one glitch (a row 0.5 m off): no unit warning
    jump[50, 1] += 0.5
    assert not any("move at" in w for w in _recorded(world, jump, t[::5][1:-1])["warnings"])
    parked = straight.copy()  # millimetres, parked 90 % of the time: still warned
    parked[:, 1] = np.clip(t - 18.0, 0, None) * 200.0
    assert any("millimetres" in w for w in _recorded(world, parked, t[::5][1:-1])["warnings"])


def test_odometry_csv_with_a_byte_order_mark(tmp_path):
    from echomark.localize import read_trajectory_csv

    csv = tmp_path / "odo.csv"
    csv.write_text("timestamp_s,x_m,y_m,yaw_rad\n0,0,0,0\n1,1,0,0\n", encoding="utf-8-sig")
    assert read_trajectory_csv(csv).x.tolist() == [0.0, 1.0]
    import io

    assert read_trajectory_csv(io.StringIO("\ufefftimestamp_s,x_m,y_m,yaw_rad\n0,0,0,0\n1,1,0,0\n")).x.tolist() == [0, 1]


def test_confusion_reports_hold_counts_only(tmp_path, capsys):
    from echomark.localize.placement import confusion_from_report

    plan = _plan(tmp_path / "plan.json", [(0, 0), (2, 0), (4, 0)])
    good = np.eye(11, dtype=int) * 9 + 1
    report = tmp_path / "report.json"
    for value, why in (("true", "is true, not a count"), ('"3"', 'is "3", not a count'), ("null", "is null"),
                       ("-1", "is -1"), ("NaN", "NaN"), ("1e400", "1e400")):
        rows = [[str(v) for v in r] for r in good.tolist()]
        rows[2][5] = value
        report.write_text('{"confusion": [%s]}' % ", ".join("[%s]" % ", ".join(r) for r in rows))
        with pytest.raises(InputError, match=re.escape(why)) as e:
            confusion_from_report(report)
        assert "report.json" in str(e.value)
        assert check(*run(["place", "--plan", plan, "--confusion", report, "--out", tmp_path / "o.json"], capsys),
                     needle="report.json") is None
    report.write_text(json.dumps({"confusion": good.tolist()}))
    assert confusion_from_report(report).shape == (10, 10)
    report.write_text(json.dumps({"confusion": good.tolist()[:10]}))
    with pytest.raises(InputError, match="10 rows"):
        confusion_from_report(report)
