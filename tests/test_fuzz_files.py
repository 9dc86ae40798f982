"""Bad input files that used to give silent wrong results, and HDF5 files that reach other files,
run in this process through ``cli.main``.

The oracle (``outcome``), for every case:
- the command ends with exit 0 and the correct result the case asserts (e.g. a constant PDM
  stream gives 0 echoes and a dead-channel warning naming all 32 channels), or with exit 2 and
  exactly one ``echomark: error:`` line that names the file at fault and says how to fix it (a
  parenthesised part), and the case asserts what that line blames;
- never a traceback, never any other exit status, never a hang (a time limit per case);
- never a NaN or an infinity in what it prints, nor a Python warning from numpy.

Classes: a layout that does not fit a ``.bin`` (28 rows) or has a blank coordinate; constant PDM
words (dead links); meshes with no area or not meshes at all; out-of-range numbers in a dataset
config; ``image`` of an all-zero recording; a model config whose class list does not fit its
network; a resumed ``dataset build`` with a damaged chunk; HDF5 links, external storage and
virtual datasets in recordings and datasets (echomark reads self-contained files only).
"""

from __future__ import annotations

import json
import re
import shutil
import signal
from dataclasses import asdict
from pathlib import Path

import h5py
import numpy as np
import pytest

from echomark.cli import main

LIMIT_S = 30


class Hang(Exception):
    pass


def _alarm(signum, frame):
    raise Hang()


def outcome(argv, capsys) -> tuple[int, str, str]:
    """``(rc, stdout, stderr)`` of one in-process command, after the checks every case shares."""
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(LIMIT_S)
    try:
        rc = main([str(a) for a in argv])
    except Hang:
        pytest.fail(f"hang: {argv}")
    except SystemExit as exc:  # argparse: a refused option, exit 2
        rc = exc.code
    except BaseException as exc:  # noqa: BLE001 - the oracle: nothing may escape
        pytest.fail(f"traceback: {type(exc).__name__}: {str(exc)[:300]}: {argv}")
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    out, err = capsys.readouterr()
    assert "Traceback" not in out + err, err[-600:]
    assert "RuntimeWarning" not in err, err[-600:]  # numpy's warnings leaking
    results = [line for line in out.splitlines() if '"error"' not in line]
    assert not any(re.search(r"\bnan\b|\binf\b|\bNaN\b|Infinity", line) for line in results), out[-600:]
    assert rc in (0, 2), (rc, err[-600:])
    if rc == 2:
        lines = [line for line in err.splitlines() if line.startswith("echomark: error:")]
        assert len(lines) == 1, err[-600:]
        assert re.search(r"\(.+\)", lines[0]), lines[0]
    return rc, out, err


def refused(argv, capsys, *needles) -> str:
    """The error line of a command that must be refused, naming every one of ``needles``."""
    rc, out, err = outcome(argv, capsys)
    assert rc == 2, f"accepted: {argv}: {out[-400:]}"
    line = next(line for line in err.splitlines() if line.startswith("echomark: error:"))
    for n in needles:
        assert n in line, (n, line)
    return line


@pytest.fixture(scope="module")
def d(tmp_path_factory):
    d = tmp_path_factory.mktemp("files")
    assert main(["example", str(d / "good.h5")]) == 0
    assert main(["example", str(d / "good.bin")]) == 0
    return d


def _layout(rows: int, blank: tuple[int, str] | None = None) -> str:
    lines = ["channel,x_mm,y_mm,z_mm"]
    for k in range(rows):
        cells = {"x_mm": "0", "y_mm": str(k * 2), "z_mm": str(k % 5)}
        if blank and blank[0] == k:
            cells[blank[1]] = ""
        lines.append(f"{k},{cells['x_mm']},{cells['y_mm']},{cells['z_mm']}")
    return "\n".join(lines) + "\n"


# -- layouts --------------------------------------------------------------------------------

def test_a_28_microphone_layout_is_refused_for_a_bin_as_for_an_npy(d, capsys):
    (d / "l28.csv").write_text(_layout(28))
    refused(["echoes", d / "good.bin", "--layout", d / "l28.csv"], capsys, "good.bin", "l28.csv", "28", "32")
    np.save(d / "pcm.npy", h5py.File(d / "good.h5", "r")["signals"][()])
    refused(["echoes", d / "pcm.npy", "--fs-hz", "450000", "--layout", d / "l28.csv"], capsys, "l28.csv", "28")


@pytest.mark.parametrize("schema", ["explicit", "vendor"])
def test_a_blank_layout_coordinate_is_refused_naming_its_line_and_column(d, capsys, schema):
    if schema == "explicit":
        text, column = "# a comment line\n" + _layout(32, blank=(3, "y_mm")), "y_mm"
        line = 6  # the comment, the header, then channels 0..3
    else:
        rows = [f"{k},{'' if k == 3 else k * 2},{k % 5}" for k in range(32)]
        text, column, line = "channel,col0_mm,col1_mm\n" + "\n".join(rows) + "\n", "col0_mm", 5
    p = d / f"blank_{schema}.csv"
    p.write_text(text)
    refused(["echoes", d / "good.h5", "--layout", p], capsys, p.name, f"line {line}", repr(column), "blank")


def test_a_layout_without_a_coordinate_column_still_reads_it_as_zero(d, capsys):
    text = "channel,y_mm,z_mm\n" + "".join(f"{k},{k * 2},{k % 5}\n" for k in range(32))
    (d / "no_x.csv").write_text(text)
    rc, out, _ = outcome(["echoes", d / "good.h5", "--layout", d / "no_x.csv", "--json"], capsys)
    assert rc == 0 and json.loads(out)["echoes"]


# -- constant PDM words: dead links, not echoes ----------------------------------------------

@pytest.mark.parametrize("word", [0, 0xFFFFFFFF, 0x0000FFFF])
def test_constant_pdm_words_are_dead_channels_with_no_phantom_echo(d, capsys, word):
    p = d / f"const_{word:08x}.bin"
    np.full(163840, word, "<u4").tofile(p)  # the default measurement length (the phantom was at 2.46 m)
    rc, out, err = outcome(["echoes", p, "--json"], capsys)
    res = json.loads(out)
    assert rc == 0 and res["echoes"] == [], res["echoes"]
    assert res["dead_channels"] == list(range(32)) and res["clipped_channels"] == []
    warning = next(line for line in err.splitlines() if line.startswith("echomark: warning:"))
    assert p.name in warning and "dead channels" in warning and str(list(range(32))) in warning


def test_one_stuck_bit_is_one_dead_channel_and_the_echoes_stay(d, capsys):
    words = np.fromfile(d / "good.bin", "<u4") & np.uint32(~(1 << 5) & 0xFFFFFFFF)
    words.tofile(d / "stuck5.bin")
    rc, out, err = outcome(["echoes", d / "stuck5.bin", "--json", "--exclude-bad-channels"], capsys)
    res = json.loads(out)
    assert rc == 0 and res["dead_channels"] == [5] and res["excluded_channels"] == [5]
    found = sorted(round(e["range_m"], 1) for e in res["echoes"][:3])
    assert found == [1.2, 2.0, 3.1], res["echoes"][:3]  # the example's reflectors


# -- meshes ----------------------------------------------------------------------------------

def test_a_mesh_whose_vertices_coincide_is_refused_as_having_no_area(d, capsys):
    tri = "facet normal 0 0 1\nouter loop\nvertex 1 1 1\nvertex 1 1 1\nvertex 1 1 1\nendloop\nendfacet\n"
    (d / "point.stl").write_text("solid p\n" + tri * 3 + "endsolid p\n")
    refused(["ts", "--mesh", d / "point.stl", "--freq-khz", "40:41:1"], capsys, "point.stl", "no area")


@pytest.mark.parametrize("name, data", [
    ("garbage.stl", bytes(np.random.default_rng(1).integers(0, 256, 500, dtype=np.uint8))),
    ("latin1.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n# caf\xe9\nf 1 2 3\n".encode("latin-1")),
])
def test_a_garbage_mesh_is_not_a_readable_mesh_and_no_missing_module(d, capsys, name, data):
    (d / name).write_bytes(data)
    line = refused(["ts", "--mesh", d / name, "--freq-khz", "40:41:1"], capsys, name, "not a readable mesh")
    assert "charset" not in line and "Module" not in line, line


# -- dataset configs -------------------------------------------------------------------------

@pytest.mark.parametrize("scene, needle", [
    ({"n_legs": [-3, -1]}, "scene.n_legs"),
    ({"n_boxes": [2, 2]}, "scene.n_boxes"),
    ({"n_points": [0.5, 3]}, "scene.n_points"),
    ({"humidity_pct": [-5, 50]}, "scene.humidity_pct"),
    ({"wall_reflection": [0.5, 3.0]}, "scene.wall_reflection"),
    ({"tolerance_mm": 10**400}, "scene.tolerance_mm"),
])
def test_dataset_config_numbers_out_of_range_are_refused_naming_the_key(d, capsys, scene, needle):
    p = d / f"cfg_{needle}.json"
    p.write_text(json.dumps({"n_scenes": 1, "chunk": 1, "scene": scene}))
    line = refused(["dataset", "build", "--config", p, "--out", d / f"{p.stem}.h5", "--quiet"], capsys, p.name, needle)
    assert len(line) < 400, line  # a 400-digit value is shown cut short
    assert not (d / f"{p.stem}.h5").exists()


def test_a_resumed_build_rebuilds_a_damaged_chunk_and_says_so(d, capsys):
    from echomark.dataset.build import DatasetConfig, _process_chunk

    cfg = {"n_scenes": 2, "chunk": 1, "empty_fraction": 0.0,
           "scene": {"n_legs": [0, 1], "n_boxes": [0, 1], "n_points": [0, 2], "n_wall_points": [0, 2]}}
    (d / "resume.json").write_text(json.dumps(cfg))
    parts = d / "resume.h5.parts"
    parts.mkdir()
    good = parts / "chunk_00000.npz"
    _process_chunk(asdict(DatasetConfig.from_file(d / "resume.json")), [0], str(good))
    shutil.copy(good, parts / "chunk_00001.npz")
    raw = good.read_bytes()
    (parts / "chunk_00001.npz").write_bytes(raw[: len(raw) // 2])  # cut: BadZipFile
    rc, out, err = outcome(["dataset", "build", "--config", d / "resume.json", "--out", d / "resume.h5",
                            "--quiet"], capsys)
    assert rc == 0, err[-600:]
    texts = [ln for ln in err.splitlines() if ln.startswith("echomark: warning:")]  # one line each, on stderr
    assert any("chunk_00001.npz: damaged chunk (BadZipFile" in t and "rebuilding it" in t for t in texts), texts
    assert not any("chunk_00000.npz" in t for t in texts)  # the sound chunk is kept
    with h5py.File(d / "resume.h5", "r") as f:
        assert sorted(set(f["scene"][()].tolist())) == [0, 1]  # the rebuilt chunk's scene is there


# -- image of an all-zero recording ----------------------------------------------------------

def test_image_of_an_all_zero_recording_is_a_defined_blank_image_with_a_warning(d, capsys, monkeypatch):
    import echomark.plotting as plotting

    np.save(d / "zeros.npy", np.zeros((32, 16384), np.float32))
    drawn = []
    real = plotting._plt

    def spy():  # the values handed to matplotlib: finite, at the bottom of the scale
        plt = real()
        orig = plt.Axes.pcolormesh

        def pcolormesh(self, *a, **k):
            drawn.append(np.asarray(a[2]))
            return orig(self, *a, **k)

        monkeypatch.setattr(plt.Axes, "pcolormesh", pcolormesh)
        return plt

    monkeypatch.setattr(plotting, "_plt", spy)
    rc, out, err = outcome(["image", d / "zeros.npy", "--fs-hz", "450000", "--out", d / "zeros.png"], capsys)
    assert rc == 0 and (d / "zeros.png").stat().st_size > 0
    assert "echomark: warning: " in err and "the recording is all zeros" in err and "UserWarning" not in err
    assert "dead channels" in err
    assert drawn and np.all(np.isfinite(drawn[0])) and np.all(drawn[0] == -40.0)


# -- model configs ---------------------------------------------------------------------------

def test_twelve_class_names_for_an_eleven_output_network_blame_the_model_config(d, capsys):
    from echomark.inference import bundled_model_dir

    run = d / "m12"
    run.mkdir()
    for f in ("model.onnx", "config.json"):
        shutil.copy(bundled_model_dir() / "classify" / f, run / f)
    cfg = json.loads((run / "config.json").read_text())
    cfg["class_names"] = cfg["class_names"][:-1] + ["R60", "empty"]  # eleven dishes + empty
    (run / "config.json").write_text(json.dumps(cfg))
    for argv in (["detect", d / "good.h5", "--model", run],
                 ["evaluate", "--data", d / "good.h5", "--model", run, "--out", d / "ev12"]):
        line = refused(argv, capsys, "config.json", "12 classes", "11 class outputs")
        assert "dataset" not in line, line


# -- HDF5: nothing outside the file is read --------------------------------------------------

def _copy_h5(d: Path, name: str, mutate) -> Path:
    p = d / name
    shutil.copy(d / "good.h5", p)
    with h5py.File(p, "r+") as f:
        mutate(f)
    return p


def _other(d: Path) -> Path:
    p = d / "other.h5"
    if not p.exists():
        with h5py.File(d / "good.h5", "r") as g, h5py.File(p, "w") as o:
            o["signals"] = g["signals"][()]
            o["positions_m"] = g["geometry/positions_m"][()]
    return p


def _external_signals(f, other):
    del f["signals"]
    f["signals"] = h5py.ExternalLink(str(other), "/signals")


def _external_positions(f, other):
    del f["geometry/positions_m"]
    f["geometry/positions_m"] = h5py.ExternalLink(str(other), "/positions_m")


def _soft_outside(f, other):
    f["elsewhere"] = h5py.ExternalLink(str(other), "/")
    del f["signals"]
    f["signals"] = h5py.SoftLink("/elsewhere/signals")


def _soft_inside(f, other):
    f.move("geometry", "geometry_real")
    f["geometry"] = h5py.SoftLink("/geometry_real")


def _unused_external(f, other):
    f["provenance/extra"] = h5py.ExternalLink("/etc/passwd", "/x")


def _external_storage(f, other):
    pos = f["geometry/positions_m"][()]
    raw = other.with_suffix(".raw")
    raw.write_bytes(pos.astype("<f8").tobytes())
    del f["geometry/positions_m"]
    f["geometry"].create_dataset("positions_m", shape=pos.shape, dtype="<f8", external=[(str(raw), 0, pos.nbytes)])


def _virtual(f, other):
    attrs = dict(f["signals"].attrs)
    layout = h5py.VirtualLayout(shape=(32, 16384), dtype="<f4")
    layout[:] = h5py.VirtualSource(str(other), "signals", shape=(32, 16384))
    del f["signals"]
    ds = f.create_virtual_dataset("signals", layout)
    for k, v in attrs.items():
        ds.attrs[k] = v


@pytest.mark.parametrize("mutate, needle", [
    (_external_signals, "'signals' is an external link"),
    (_external_positions, "'geometry/positions_m' is an external link"),
    (_soft_outside, "external link"),  # the soft link's target, or the link it runs through
    (_soft_inside, "'geometry' is a soft link"),
    (_unused_external, "'provenance/extra' is an external link"),
    (_external_storage, "'geometry/positions_m' is stored outside the file"),
    (_virtual, "'signals' is stored outside the file"),
], ids=lambda v: v.__name__.strip("_") if callable(v) else None)
def test_a_recording_that_reaches_another_file_is_refused(d, capsys, mutate, needle):
    p = _copy_h5(d, f"h5{mutate.__name__}.h5", lambda f: mutate(f, _other(d)))
    line = refused(["echoes", p, "--json"], capsys, p.name, needle, "self-contained")
    assert "re-save" in line


def test_a_dataset_that_reaches_another_file_is_refused(d, capsys):
    p = d / "ds_link.h5"
    with h5py.File(p, "w") as f:
        f.attrs["format"] = "echomark-dataset"
        f.attrs["config"], f.attrs["class_names"] = "{}", json.dumps(["R10", "empty"])
        f["label"] = h5py.ExternalLink(str(_other(d)), "/signals")
    for argv in (["baseline", "--data", p], ["train", "--data", p, "--task", "classify", "--out", d / "tr_link"]):
        refused(argv, capsys, "ds_link.h5", "'label' is an external link", "self-contained")
