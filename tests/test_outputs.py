"""Nothing a user has is overwritten or lost: one output rule for every command, checked before work.

The oracle, for every case (run in this process through ``cli.main``, as ``tests/test_fuzz.py``):
- an output that exists already is refused with exit 2 and one ``echomark: error:`` line naming it
  and saying ``--force``, and its bytes are unchanged; with ``--force`` the command replaces it;
- an output that is one of the command's inputs is refused even with ``--force``, the input unchanged;
- a plain file given where a folder is wanted is said to be a file;
- a Dask scheduler that is not a loopback address is refused without ``--allow-remote-scheduler``,
  whatever its name starts with;
- ``sensor-sim --pool-file`` never serves a pool other than the one its options ask for, and a file
  that is not a pool is said to be one, without numpy's advice to unpickle;
- an operating-system error names the address or file and its cause (a busy port says so).
"""

from __future__ import annotations

import hashlib
import json
import socket
from pathlib import Path

import numpy as np
import pytest

from echomark.cli import _is_loopback_host, main


def run(argv, capsys):
    rc = main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def one_error(err: str, needle: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.startswith("echomark: error:")]
    assert len(lines) == 1, err
    assert needle in lines[0] and "(" in lines[0], lines[0]
    assert "Traceback" not in err
    return lines[0]


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("rec") / "point.h5"
    assert main(["example", str(path)]) == 0
    return path


def _cases(rec: Path, d: Path):
    """(argv, output path) of a command whose output exists, for every command with a file output."""
    plan = d / "plan.json"
    plan.write_text(json.dumps({"landmarks": [{"id": "a", "position_m": [0, 0, 1], "facing_deg": 0}]}))
    return [
        (["image", rec, "--out", d / "img.png"], d / "img.png"),
        (["cochleogram", rec, "--range-m", "1.2", "--azimuth-deg", "-30", "--out", d / "c.npy"], d / "c.npy"),
        (["example", d / "ex.h5"], d / "ex.h5"),
        (["dish", "--radius-mm", "20", "--out", d / "dish.stl"], d / "dish.stl"),
        (["detect", rec, "--plot", d / "det.png"], d / "det.png"),
        (["place", "--plan", plan, "--out", d / "map.json"], d / "map.json"),
        (["stream", "--source", rec, "--mcap", d / "log.mcap"], d / "log.mcap"),
        (["stream", "--source", rec, "--view-save", d / "view.rrd"], d / "view.rrd"),
        (["localize", "--demo", "--measurements", "simulated", "--out", d / "est.csv"], d / "est.csv"),
        (["localize", "--demo", "--measurements", "simulated", "--plot", d / "loc.png"], d / "loc.png"),
        (["demo", "--seed", "1", "--out", d / "demo.png"], d / "demo.png"),
        (["dataset", "merge", "--out", d / "merged.h5", rec, rec], d / "merged.h5"),
    ]


def test_every_existing_output_is_refused_untouched(recording, tmp_path, capsys):
    for argv, out in _cases(recording, tmp_path):
        out.write_bytes(b"a user's file")
        before = digest(out)
        rc, _, err = run(argv, capsys)
        assert rc == 2, (argv, err)
        line = one_error(err, out.name)
        assert "exists already" in line, line
        assert ("--force" in line) == (argv[0] != "dataset"), line  # merge has no --force: its output must be new
        assert digest(out) == before, argv


def test_folder_outputs_refuse_the_files_they_would_replace(recording, tmp_path, capsys):
    (tmp_path / "report.json").write_text("{}")
    rc, _, err = run(["evaluate", "--data", recording, "--model", recording.parent, "--out", tmp_path], capsys)
    assert rc == 2 and "report.json" in one_error(err, str(tmp_path))
    drive = tmp_path / "drive"
    drive.mkdir()
    (drive / "map.json").write_text("{}")
    rc, _, err = run(["localize", "--demo", "--measurements", "simulated", "--save-drive", drive], capsys)
    assert rc == 2 and "map.json" in one_error(err, "drive")
    assert (drive / "map.json").read_text() == "{}"


def test_force_replaces_and_the_file_appears_only_complete(tmp_path, capsys):
    out = tmp_path / "ex.npy"
    out.write_bytes(b"old")
    rc, _, err = run(["example", out, "--force"], capsys)
    assert rc == 0, err
    signals = np.load(out, allow_pickle=False)
    assert signals.shape[0] == 32 and np.isfinite(signals).all()
    assert not list(tmp_path.glob("*.partial*"))  # written beside, renamed when complete


def test_an_input_is_never_an_output_even_with_force(recording, tmp_path, capsys):
    before = digest(recording)
    for argv in (["image", recording, "--out", recording, "--force"],
                 ["stream", "--source", recording, "--mcap", recording, "--force"],
                 ["cochleogram", recording, "--range-m", "1", "--azimuth-deg", "0", "--out", recording, "--force"]):
        rc, _, err = run(argv, capsys)
        assert rc == 2, argv
        line = one_error(err, recording.name)
        assert "input" in line or "PNG" in line, line
    assert digest(recording) == before
    plan = tmp_path / "plan.json"
    plan.write_text(json.dumps({"landmarks": [{"id": "a", "position_m": [0, 0, 1], "facing_deg": 0}]}))
    rc, _, err = run(["place", "--plan", plan, "--out", plan, "--force"], capsys)
    assert rc == 2 and "also an input" in one_error(err, "plan.json")
    # the same file by another name (a hard link) is still the input
    alias = tmp_path / "alias.h5"
    alias.hardlink_to(recording)
    rc, _, err = run(["stream", "--source", recording, "--mcap", alias, "--force"], capsys)
    assert rc == 2 and "also an input" in one_error(err, "alias.h5")
    assert digest(recording) == before


def test_a_plain_file_given_as_a_folder_is_said_to_be_a_file(recording, tmp_path, capsys):
    f = tmp_path / "plain"
    f.write_text("x")
    for argv in (["evaluate", "--data", recording, "--model", tmp_path, "--out", f],
                 ["simulate", "--scenes", "1", "--seed", "0", "--out", f],
                 ["image", recording, "--out", f / "img.png"]):
        rc, _, err = run(argv, capsys)
        assert rc == 2 and "is a file, not a folder" in one_error(err, "plain"), argv


@pytest.mark.parametrize("host, loopback", [
    ("127.0.0.1", True), ("127.3.2.1", True), ("::1", True), ("[::1]", True), ("localhost", True),
    ("localhost.attacker.example", False), ("127.0.0.1.nip.io", False), ("localhost:evil", False),
    ("10.0.0.1", False), ("0.0.0.0", False), ("", False), ("::ffff:8.8.8.8", False)])
def test_the_loopback_test_reads_addresses_not_prefixes(host, loopback):
    assert _is_loopback_host(host) is loopback


@pytest.mark.parametrize("address", ["tcp://localhost.attacker.example:8786", "tcp://127.0.0.1.nip.io:8786",
                                     "127.0.0.1.evil.example:8786", "tls://[fe80::1]:8786"])
def test_a_remote_scheduler_needs_the_flag(address, tmp_path, capsys):
    rc, _, err = run(["simulate", "--scenes", "1", "--seed", "0", "--out", tmp_path / "sim", "--quiet",
                      "--scheduler", address], capsys)
    assert rc == 2
    assert "--allow-remote-scheduler" in one_error(err, "not on this machine")
    assert not (tmp_path / "sim" / "manifest.json").exists()


def test_pool_files_that_are_not_pools(tmp_path, capsys):
    np.save(tmp_path / "plain.npy", np.zeros(3))
    np.save(tmp_path / "pickled.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    (tmp_path / "garbage.npz").write_bytes(b"PK\x03\x04 not really a zip")
    np.savez(tmp_path / "other.npz", words=np.zeros((1, 32768), np.uint32))
    for name, needle in [("plain.npy", "plain array"), ("pickled.npy", "not a frame pool"),
                         ("garbage.npz", "not a frame pool"), ("other.npz", "no config, truths")]:
        rc, _, err = run(["sensor-sim", "--port", "0", "--pool-file", tmp_path / name, "--frames", "1",
                          "--quiet"], capsys)
        assert rc == 2, name
        line = one_error(err, name)
        assert needle in line and "pickle" not in line.split(name, 1)[1], line


def test_a_cached_pool_is_served_only_for_the_options_it_was_made_with(tmp_path, capsys):
    from echomark.stream.sensor_sim import FramePool

    pool = tmp_path / "pool.npz"
    words = np.zeros((2, 32768), np.uint32)
    FramePool(words, [{}, {}], dict(seed=0, scene="paper", empty_fraction=0.25, n_frames=2)).save(pool)
    for extra, wrong in [(["--pool", "3"], "n_frames 2, not 3"), (["--pool", "2", "--seed", "5"], "seed 0, not 5"),
                         (["--pool", "2", "--scene", "robot"], "scene 'paper', not 'robot'")]:
        rc, _, err = run(["sensor-sim", "--port", "0", "--pool-file", pool, "--frames", "1", "--quiet", *extra], capsys)
        assert rc == 2 and wrong in one_error(err, "pool.npz"), extra


def test_a_busy_port_is_named_with_its_cause(capsys):
    with socket.create_server(("127.0.0.1", 0)) as busy:
        port = busy.getsockname()[1]
        rc, _, err = run(["sensor-sim", "--port", port, "--pool", "1", "--frames", "1", "--quiet"], capsys)
    assert rc == 2
    line = one_error(err, f"127.0.0.1:{port}")
    assert "another program listens on that port" in line and "?" not in line.split(":")[2]


def test_a_source_that_gives_nothing_leaves_no_empty_log(tmp_path, capsys, monkeypatch):
    from echomark.stream.live import LiveDetector

    monkeypatch.setattr(LiveDetector, "warm_up", lambda self, *a, **k: None)  # latency only; not what is tested
    with socket.create_server(("127.0.0.1", 0)) as s:
        port = s.getsockname()[1]  # closed below: nothing listens there when the stream connects
    log = tmp_path / "run.mcap"
    rc, _, err = run(["stream", "--source", f"tcp://127.0.0.1:{port}", "--mcap", log], capsys)
    assert rc == 2 and "connection refused" in one_error(err, f"127.0.0.1:{port}")
    assert "no log written" in err and not log.exists()


def test_two_outputs_of_one_command_never_share_a_path(recording, tmp_path, capsys):
    both = tmp_path / "both.out"
    (tmp_path / "sd").mkdir()  # a drive folder (empty): --out may name a file in it, but not one it writes
    for argv in (["stream", "--source", recording, "--mcap", both, "--view-save", both],
                 ["localize", "--demo", "--measurements", "simulated", "--out", tmp_path / "same.png",
                  "--plot", tmp_path / "same.png"],
                 ["localize", "--demo", "--measurements", "simulated", "--save-drive", tmp_path / "sd",
                  "--out", tmp_path / "sd" / "odometry.csv"]):
        rc, _, err = run(argv, capsys)
        assert rc == 2 and "two outputs" in one_error(err, str(tmp_path)), argv
    assert not both.exists() and not (tmp_path / "same.png").exists() and not any((tmp_path / "sd").iterdir())


def test_outputs_that_are_no_files(recording, tmp_path, capsys):
    import os

    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)  # opening it to write would wait for a reader for ever
    rc, _, err = run(["stream", "--source", recording, "--mcap", fifo, "--force"], capsys)
    assert rc == 2 and "not a regular file" in one_error(err, "fifo")
    rc, _, err = run(["stream", "--source", recording, "--mcap", "-"], capsys)
    assert rc == 2 and "names no file" in one_error(err, "-")
    # a serial: source is the file after the prefix: never the output, even with --force
    frames = tmp_path / "frames.bin"
    frames.write_bytes(b"\x00" * 64)
    rc, _, err = run(["stream", "--source", f"serial:{frames}", "--mcap", frames, "--force"], capsys)
    assert rc == 2 and "also an input" in one_error(err, "frames.bin")
    assert frames.read_bytes() == b"\x00" * 64


def test_force_keeps_the_old_log_until_a_new_one_has_something(tmp_path, capsys, monkeypatch):
    from echomark.stream.live import LiveDetector

    monkeypatch.setattr(LiveDetector, "warm_up", lambda self, *a, **k: None)
    log = tmp_path / "keep.mcap"
    log.write_bytes(b"a user's earlier log")
    with socket.create_server(("127.0.0.1", 0)) as s:
        port = s.getsockname()[1]
    rc, _, err = run(["stream", "--source", f"tcp://127.0.0.1:{port}", "--mcap", log, "--force"], capsys)
    assert rc == 2 and log.read_bytes() == b"a user's earlier log"
    assert not [p for p in tmp_path.iterdir() if p != log]  # no partial log left beside it


def test_a_stall_limit_below_one_frame_is_refused(capsys):
    rc, _, err = run(["stream", "--source", "tcp://127.0.0.1:9", "--frame-words", "32768",
                      "--stall-bytes", "10"], capsys)
    assert rc == 2 and "less than one frame (131084 bytes" in one_error(err, "--stall-bytes")
