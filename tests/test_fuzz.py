"""Bad and edge inputs over every command and loader, run in this process through ``cli.main``.

The oracle (``check``), for every case:
- the command ends with exit 0 and a correct result (the case's own check), or with exit 2 and
  exactly one ``echomark: error:`` line that names the file or option at fault (``needle``) and
  says how to fix it (a parenthesised part);
- never a traceback, never any other exit status, never a hang (each case has a time limit);
- never a NaN or an infinity in what it prints.

``python -m pytest tests/test_fuzz.py -q -rA`` lists each case; ``FUZZ_REPORT=1`` prints the
counts by command and by kind of failure.
"""

from __future__ import annotations

import json
import math
import os
import re
from collections import Counter
from pathlib import Path

import h5py
import numpy as np
import pytest

from echomark.cli import main

from _harness import run_command

LIMIT_S = 60


def run(argv, capsys):
    """(rc, stdout, stderr, kind of failure or None) of one in-process command."""
    return run_command(argv, capsys, LIMIT_S)[:4]


def _numbers(obj):
    if isinstance(obj, dict):
        for v in obj.values():
            yield from _numbers(v)
    elif isinstance(obj, list):
        for v in obj:
            yield from _numbers(v)
    elif isinstance(obj, float):
        yield obj


def check(case, rc, out, err, kind) -> str | None:
    """The kind of failure, or None when the case's outcome is acceptable."""
    if kind:
        return kind.split(":")[0] if kind != "hang" else "hang"
    if "Traceback" in err or "Traceback" in out:
        return "traceback"
    results = [line for line in out.splitlines() if '"error"' not in line]  # error texts may say "NaN"
    if any(re.search(r"\bnan\b|\binf\b|\bNaN\b|Infinity", line) for line in results):
        return "NaN in output"
    if rc == 2:
        lines = [line for line in err.splitlines() if line.startswith("echomark: error:")]
        usage = err.startswith("usage:") or "\nusage:" in err
        needles = (case.needle,) if isinstance(case.needle, str) else case.needle
        if usage:  # argparse refused an option: it names the option itself
            named = not needles or any(n in err for n in needles)
            return None if named else "error names the wrong thing"
        if len(lines) != 1 and not case.batch:
            return "not one error line"
        if needles and not any(n in line for line in lines for n in needles):
            return "error names the wrong thing"
        if not all(re.search(r"\(.+\)", line) for line in lines):
            return "error without a fix"
        return None
    if rc == 0:
        if case.expect_error:
            return "wrong result, exit 0"
        if case.ok is not None:
            problem = case.ok(out, err)
            if problem:
                return f"wrong result, exit 0"
        for line in out.splitlines():
            if line.startswith("{"):
                try:
                    nums = list(_numbers(json.loads(line)))
                except ValueError:
                    return "invalid JSON"
                if any(not math.isfinite(v) for v in nums):
                    return "NaN in output"
        return None
    return f"exit status {rc}"


class Case:
    def __init__(self, name, argv, needle=None, *, expect_error=True, ok=None, batch=False):
        self.name, self.argv, self.needle = name, argv, needle
        self.expect_error, self.ok, self.batch = expect_error, ok, batch
        self.command = argv[0] if argv[0] != "dataset" else "dataset build"

    def __repr__(self):
        return self.name


# -- the corpus ------------------------------------------------------------------------------

def _h5(path: Path, good: Path, mutate):
    import shutil

    shutil.copy(good, path)
    with h5py.File(path, "r+") as f:
        mutate(f)
    return path


def build_corpus(d: Path) -> list[Case]:
    """Write the bad files into ``d`` and return the cases."""
    cases: list[Case] = []
    assert main(["example", str(d / "good.h5")]) == 0
    assert main(["example", str(d / "good.bin")]) == 0
    good_h5, good_bin = d / "good.h5", d / "good.bin"
    rng = np.random.default_rng(0)
    add = lambda *a, **k: cases.append(Case(*a, **k))  # noqa: E731

    # .npy recordings
    npy = {
        "npy_1d": np.zeros(16384, np.float32),
        "npy_3d": np.zeros((2, 32, 16384), np.float32),
        "npy_31ch": np.zeros((31, 16384), np.float32),
        "npy_short": rng.standard_normal((32, 100)).astype(np.float32),
        "npy_nan": np.full((32, 16384), np.nan, np.float32),
        "npy_inf": np.full((32, 16384), np.inf, np.float32),
        "npy_overflow64": np.full((32, 16384), 1e300),
        "npy_complex": np.zeros((32, 16384), np.complex64),
        "npy_bool": np.zeros((32, 16384), bool),
        "npy_str": np.array([["a"] * 10] * 32),
        "npy_empty": np.zeros((32, 0), np.float32),
        "npy_transposed": rng.standard_normal((16384, 32)).astype(np.float32),
    }
    for name, arr in npy.items():
        np.save(d / f"{name}.npy", arr)
        add(name, ["echoes", d / f"{name}.npy", "--fs-hz", "450000", "--json"], f"{name}.npy")
    (d / "npy_magic.npy").write_bytes(b"not a numpy file at all" * 10)
    add("npy_bad_magic", ["echoes", d / "npy_magic.npy", "--fs-hz", "450000"], "npy_magic.npy")
    # a small header that asks for a huge array
    hdr = b"{'descr': '<f4', 'fortran_order': False, 'shape': (32, 1000000000000), }"
    hdr = hdr + b" " * (118 - len(hdr)) + b"\n"
    (d / "npy_huge.npy").write_bytes(b"\x93NUMPY\x01\x00" + len(hdr).to_bytes(2, "little") + hdr + b"\0" * 64)
    add("npy_huge_header", ["echoes", d / "npy_huge.npy", "--fs-hz", "450000"], "npy_huge.npy")
    (d / "truncated.npy").write_bytes((d / "npy_1d.npy").read_bytes()[:200])
    add("npy_truncated", ["echoes", d / "truncated.npy", "--fs-hz", "450000"], "truncated.npy")
    add("npy_no_fs", ["echoes", d / "npy_short.npy"], "--fs-hz")
    good_pcm = rng.standard_normal((32, 16384)).astype(np.float32) * 1e-3
    np.save(d / "pcm.npy", good_pcm)
    for fs in ("100", "0", "-450000", "nan", "inf", "1e12"):
        add(f"fs_hz_{fs}", ["echoes", d / "pcm.npy", "--fs-hz", fs], "fs")

    # .npz recordings
    np.savez(d / "npz_vector_fs.npz", signals=good_pcm, fs_hz=np.array([450e3, 1.0]))
    np.savez(d / "npz_string_fs.npz", signals=good_pcm, fs_hz=np.array("fast"))
    np.savez(d / "npz_nan_fs.npz", signals=good_pcm, fs_hz=np.array(np.nan))
    np.savez(d / "npz_two.npz", a=good_pcm, b=good_pcm)
    np.savez(d / "npz_empty.npz")
    for name in ("npz_vector_fs", "npz_string_fs", "npz_nan_fs", "npz_two", "npz_empty"):
        add(name, ["echoes", d / f"{name}.npz"], f"{name}.npz")

    # .h5 recordings
    h5cases = {
        "h5_signals_group": lambda f: (f.__delitem__("signals"), f.create_group("signals")),
        "h5_fs_string": lambda f: f["signals"].attrs.__setitem__("fs_hz", "fast"),
        "h5_fs_nan": lambda f: f["signals"].attrs.__setitem__("fs_hz", np.nan),
        "h5_temperature_huge": lambda f: f["signals"].attrs.__setitem__("temperature_c", 1e6),
        "h5_call_json": lambda f: f["call"].attrs.__setitem__("description", "{not json"),
        "h5_call_list": lambda f: f["call"].attrs.__setitem__("description", "[1, 2]"),
        "h5_provenance_json": lambda f: f["provenance"].attrs.__setitem__("seed", "{broken"),
        "h5_no_geometry": lambda f: f.__delitem__("geometry"),
        "h5_positions_nan": lambda f: f["geometry/positions_m"].__setitem__(slice(None), np.nan),
        "h5_positions_one_point": lambda f: f["geometry/positions_m"].__setitem__(slice(None), 0.0),
        "h5_positions_shape": lambda f: (f["geometry"].__delitem__("positions_m"),
                                         f["geometry"].create_dataset("positions_m", data=np.zeros((5, 2)))),
        "h5_format_version": lambda f: f.attrs.__setitem__("format_version", 99),
        "h5_signals_1d": lambda f: (f.__delitem__("signals"), f.create_dataset("signals", data=np.zeros(10)),
                                    f["signals"].attrs.__setitem__("fs_hz", 450e3)),
        "h5_signals_string": lambda f: (f.__delitem__("signals"),
                                        f.create_dataset("signals", data=np.array([b"x"] * 4)),
                                        f["signals"].attrs.__setitem__("fs_hz", 450e3)),
    }
    for name, mutate in h5cases.items():
        _h5(d / f"{name}.h5", good_h5, mutate)
        add(name, ["echoes", d / f"{name}.h5", "--json"], f"{name}.h5")
    # a corrupt chunk: flip bytes in the middle of the compressed signals
    raw = bytearray(good_h5.read_bytes())
    mid = len(raw) // 2
    raw[mid:mid + 400] = bytes(400)
    (d / "h5_corrupt.h5").write_bytes(bytes(raw))
    add("h5_corrupt_chunk", ["echoes", d / "h5_corrupt.h5", "--json"], "h5_corrupt.h5")
    # external storage: the "signals" are another file on disk
    secret = d / "secret.txt"
    secret.write_bytes(b"password=hunter2\n" * 200000)
    with h5py.File(d / "h5_external.h5", "w") as f:
        f.attrs["format"], f.attrs["format_version"] = "echomark-recording", 1
        s = f.create_dataset("signals", shape=(32, 16384), dtype="<f4", external=[(str(secret), 0, 32 * 16384 * 4)])
        s.attrs["fs_hz"] = 450e3
        with h5py.File(good_h5, "r") as g:
            for k in ("geometry", "call", "provenance"):
                g.copy(k, f)
    add("h5_external_storage", ["echoes", d / "h5_external.h5", "--json"], "h5_external.h5")
    (d / "h5_garbage.h5").write_bytes(b"\x89HDF\r\n\x1a\n" + bytes(rng.integers(0, 255, 3000, dtype=np.uint8)))
    add("h5_garbage", ["echoes", d / "h5_garbage.h5"], "h5_garbage.h5")
    with h5py.File(d / "h5_huge_dims.h5", "w") as f:
        f.attrs["format"], f.attrs["format_version"] = "echomark-recording", 1
        s = f.create_dataset("signals", shape=(32, 10**11), dtype="<f4", chunks=(1, 1024))
        s.attrs["fs_hz"] = 450e3
    add("h5_huge_dims", ["echoes", d / "h5_huge_dims.h5"], "h5_huge_dims.h5")

    # .bin recordings
    (d / "empty.bin").write_bytes(b"")
    (d / "odd.bin").write_bytes(b"\0" * 1001)
    (d / "short.bin").write_bytes(b"\0" * 4000)
    (d / "random.bin").write_bytes(bytes(rng.integers(0, 255, 131072 * 4, dtype=np.uint8)))
    (d / "ones.bin").write_bytes(b"\xff" * 131072 * 4)
    for name in ("empty", "odd", "short"):
        add(f"bin_{name}", ["echoes", d / f"{name}.bin"], f"{name}.bin")
    os.mkfifo(d / "fifo.bin")
    add("bin_fifo", ["echoes", d / "fifo.bin"], "fifo.bin")
    (d / "zero.bin").symlink_to("/dev/zero")
    add("bin_dev_zero", ["echoes", d / "zero.bin"], "zero.bin")
    no_echoes = lambda out, err: None if json.loads(out)["echoes"] == [] else "phantom echoes"  # noqa: E731
    add("bin_random_bits", ["echoes", d / "random.bin", "--json"], "random.bin", expect_error=False)
    add("bin_all_ones", ["echoes", d / "ones.bin", "--json"], "ones.bin", expect_error=False, ok=no_echoes)
    add("missing_file", ["echoes", d / "nope.h5"], "nope.h5")
    add("unknown_extension", ["echoes", d / "secret.txt"], "secret.txt")
    add("directory_as_file", ["echoes", d], str(d))

    # degenerate recordings that are readable
    for name, arr in (("zeros", np.zeros((32, 16384), np.float32)), ("ones", np.ones((32, 16384), np.float32)),
                      ("dc", np.full((32, 16384), 0.3, np.float32))):
        np.save(d / f"deg_{name}.npy", arr)
        add(f"degenerate_{name}", ["echoes", d / f"deg_{name}.npy", "--fs-hz", "450000", "--json"],
            f"deg_{name}.npy", expect_error=False, ok=no_echoes)

    # layouts
    layouts = {
        "layout_binary": bytes(rng.integers(0, 255, 500, dtype=np.uint8)),
        "layout_31rows": "channel,x_mm,y_mm,z_mm\n" + "".join(f"{k},0,{k},{k % 5}\n" for k in range(31)),
        "layout_nan": "channel,x_mm,y_mm,z_mm\n" + "".join(f"{k},0,nan,{k}\n" for k in range(32)),
        "layout_one_point": "channel,x_mm,y_mm,z_mm\n" + "".join(f"{k},0,0,0\n" for k in range(32)),
        "layout_duplicate_channel": "channel,x_mm,y_mm,z_mm\n" + "".join(f"{k // 2},0,{k},{k % 7}\n" for k in range(32)),
        "layout_no_columns": "a,b\n1,2\n",
        "layout_empty": "",
        "layout_huge_mm": "channel,x_mm,y_mm,z_mm\n" + "".join(f"{k},0,{k * 1e9},{k}\n" for k in range(32)),
    }
    for name, content in layouts.items():
        p = d / f"{name}.csv"
        p.write_bytes(content if isinstance(content, bytes) else content.encode())
        add(name, ["echoes", good_h5, "--layout", p, "--json"], f"{name}.csv")
        add(f"detect_{name}", ["detect", good_h5, "--layout", p, "--json"], f"{name}.csv", batch=True)
    add("layout_missing", ["echoes", good_h5, "--layout", d / "no_layout.csv"], "no_layout.csv")

    # call options
    for name, opts in {"call_ms_0": ["--call-ms", "0"], "call_ms_neg": ["--call-ms", "-1"],
                       "call_ms_nan": ["--call-ms", "nan"], "call_ms_huge": ["--call-ms", "1e6"],
                       "call_hz_nyquist": ["--call-hz", "300000:25000"], "call_hz_zero": ["--call-hz", "0:25000"],
                       "call_hz_same": ["--call-hz", "40000:40000"], "call_hz_text": ["--call-hz", "fast"],
                       "call_hz_nan": ["--call-hz", "nan:25000"], "call_shape_bad": ["--call-shape", "square"]}.items():
        add(name, ["echoes", good_h5, *opts], opts[0])
    np.save(d / "call_zeros.npy", np.zeros(1000))
    np.save(d / "call_2d.npy", np.zeros((3, 1000)))
    np.save(d / "call_nan.npy", np.full(1000, np.nan))
    (d / "call_text.wav").write_text("RIFF not really")
    for name in ("call_zeros.npy", "call_2d.npy", "call_nan.npy", "call_text.wav"):
        add(f"call_file_{name}", ["echoes", good_h5, "--call-file", d / name], name)
    add("call_file_missing", ["echoes", good_h5, "--call-file", d / "nocall.npy"], "nocall.npy")

    # front-end numbers
    for name, opts in {"temp_huge": ["--temperature-c", "1e6"], "temp_abs0": ["--temperature-c", "-300"],
                       "temp_nan": ["--temperature-c", "nan"], "temp_inf": ["--temperature-c", "inf"],
                       "grid_huge": ["--grid", "3d:1000000"], "grid_2d_1": ["--grid", "2d:1"],
                       "grid_kind": ["--grid", "4d:5"], "grid_text": ["--grid", "3d:abc"], "grid_empty": ["--grid", ""],
                       "grid_neg": ["--grid", "2d:-5"],
                       "range_reversed": ["--range-window-m", "5:0.5"], "range_neg": ["--range-window-m", "-1:3"],
                       "range_nan": ["--range-window-m", "nan:3"], "range_huge": ["--range-window-m", "0.5:1e9"],
                       "range_text": ["--range-window-m", "near:far"]}.items():
        opt = opts[0] if opts[0] != "--temperature-c" else "temperature"
        add(name, ["echoes", good_h5, *opts], opt)
        add(f"detect_{name}", ["detect", good_h5, *opts], opt, batch=True)

    # outputs
    add("image_unwritable", ["image", good_h5, "--out", "/nonexistent/dir/x.png"], "/nonexistent/dir")
    add("image_no_suffix", ["image", good_h5, "--out", d / "imgfile"], None, expect_error=False,
        ok=lambda out, err: None if (d / "imgfile.png").exists() and "imgfile.png" in out else "wrong name")
    add("image_jpg", ["image", good_h5, "--out", d / "x.jpg"], "x.jpg")
    add("cochleogram_bad_ext", ["cochleogram", good_h5, "--range-m", "2", "--azimuth-deg", "10", "--out", d / "c.txt"],
        "c.txt")
    add("cochleogram_range_outside", ["cochleogram", good_h5, "--range-m", "50", "--azimuth-deg", "10", "--out",
                                      d / "c.npy"], "range")
    add("cochleogram_range_nan", ["cochleogram", good_h5, "--range-m", "nan", "--azimuth-deg", "10", "--out",
                                  d / "c.npy"], "range")
    add("cochleogram_az_nan", ["cochleogram", good_h5, "--range-m", "2", "--azimuth-deg", "nan", "--out",
                               d / "c.npy"], "azimuth")
    add("example_bad_ext", ["example", d / "x.wav"], "x.wav")
    add("example_unwritable", ["example", "/nonexistent/dir/x.h5"], "/nonexistent/dir")

    # detect: batches and models
    add("detect_batch_mixed", ["detect", good_bin, d / "h5_positions_nan.h5", d / "npy_1d.npy", good_h5, "--json"],
        None, batch=True, expect_error=True,
        ok=None)
    add("detect_min_conf_2", ["detect", good_h5, "--min-confidence", "2"], "--min-confidence")
    add("detect_min_conf_nan", ["detect", good_h5, "--min-confidence", "nan"], "--min-confidence")
    add("detect_model_missing", ["detect", good_h5, "--model", d / "nomodel"], "nomodel")
    add("detect_plot_unwritable", ["detect", good_h5, "--plot", "/nonexistent/dir/p.png"], "/nonexistent/dir")
    bundled = Path(__import__("echomark.inference", fromlist=["x"]).bundled_model_dir())
    add("detect_orient_as_model", ["detect", good_h5, "--model", bundled / "orient"], "orient")
    add("detect_classifier_as_orient", ["detect", good_h5, "--model", bundled / "classify", "--orient-model",
                                        bundled / "classify"], "classify")
    for name, change in model_mutations().items():
        run_dir = d / "models" / name
        _copy_run(bundled / "classify", run_dir)
        change(run_dir)
        add(f"model_{name}", ["detect", good_h5, "--model", run_dir], name)

    # ts
    for name, opts in {"ts_element_0": ["--dish-radius-mm", "20", "--element-mm", "0"],
                       "ts_freq_tiny_step": ["--dish-radius-mm", "20", "--freq-khz", "20:80:1e-9"],
                       "ts_incidence_nan": ["--dish-radius-mm", "20", "--incidence-deg", "nan"],
                       "ts_sphere_0": ["--sphere-radius-mm", "0"], "ts_sphere_neg": ["--sphere-radius-mm", "-5"],
                       "ts_sphere_huge": ["--sphere-radius-mm", "5000"], "ts_orders_0": ["--dish-radius-mm", "20", "--orders", "0"],
                       "ts_dish_nan": ["--dish-radius-mm", "nan"], "ts_cut_2": ["--dish-radius-mm", "20", "--cut", "2"],
                       "ts_mesh_missing": ["--mesh", d / "nomesh.stl"], "ts_mesh_garbage": ["--mesh", d / "layout_binary.csv"],
                       "ts_temp_nan": ["--dish-radius-mm", "20", "--temperature-c", "nan"]}.items():
        argv = ["ts", *opts]
        if "--freq-khz" not in opts:
            argv += ["--freq-khz", "40:41:1"]
        needle = {"ts_element_0": "element", "ts_freq_tiny_step": "freq", "ts_incidence_nan": "incidence",
                  "ts_orders_0": "orders", "ts_mesh_missing": "nomesh.stl", "ts_mesh_garbage": "layout_binary.csv",
                  "ts_temp_nan": "temperature", "ts_cut_2": "cut"}.get(name, "radius")
        add(name, argv, needle)

    # simulate
    for name, opts in {"sim_seed_neg": ["--seed", "-1"], "sim_scenes_0": ["--scenes", "0"],
                       "sim_scenes_neg": ["--scenes", "-5"], "sim_workers_0": ["--workers", "0"],
                       "sim_scheduler_bad": ["--scheduler", "local:x"], "sim_empty_5": ["--empty-fraction", "5"],
                       "sim_empty_nan": ["--empty-fraction", "nan"]}.items():
        base = {"--seed": "1", "--scenes": "1"}
        for k in range(0, len(opts), 2):
            base[opts[k]] = opts[k + 1]
        argv = ["simulate", "--out", d / f"sim_{name}"] + [x for kv in base.items() for x in kv]
        needle = {"sim_seed_neg": "seed", "sim_scenes_0": "scenes", "sim_scenes_neg": "scenes", "sim_workers_0": "workers",
                  "sim_scheduler_bad": "scheduler", "sim_empty_5": "empty", "sim_empty_nan": "empty"}[name]
        add(name, argv, needle)
    add("sim_remote_scheduler", ["simulate", "--out", d / "sim_remote", "--seed", "1", "--scenes", "1", "--scheduler",
                                 "tcp://203.0.113.5:8786"], "--allow-remote-scheduler")
    add("sim_unwritable", ["simulate", "--out", "/proc/nope/sim", "--seed", "1", "--scenes", "1"], "/proc/nope")

    # dataset configs
    configs = {"cfg_list": "[1, 2]", "cfg_null": "null", "cfg_n_string": '{"n_scenes": "4"}',
               "cfg_unknown_scene": '{"n_scenes": 2, "scene": {"colour": 1}}',
               "cfg_scene_type": '{"n_scenes": 2, "scene": {"range_m": "far"}}',
               "cfg_empty_5": '{"n_scenes": 2, "empty_fraction": 5}',
               "cfg_tol_neg": '{"n_scenes": 2, "label_range_m": -1}',
               "cfg_tol_nan": '{"n_scenes": 2, "label_angle_deg": NaN}',
               "cfg_splits": '{"n_scenes": 2, "splits": [1.5, -0.25, -0.25]}',
               "cfg_chunk_0": '{"n_scenes": 2, "chunk": 0}', "cfg_grid": '{"n_scenes": 2, "grid": "5d:3"}',
               "cfg_seed_neg": '{"n_scenes": 2, "seed": -3}', "cfg_not_json": "{n_scenes: 2",
               "cfg_scene_null": '{"n_scenes": 2, "scene": null}', "cfg_n_huge": '{"n_scenes": 1e12}',
               "cfg_empty_per_scene_float": '{"n_scenes": 2, "empty_per_scene": 2.5}'}
    for name, text in configs.items():
        (d / f"{name}.json").write_text(text)
        add(name, ["dataset", "build", "--config", d / f"{name}.json", "--out", d / f"{name}.h5", "--quiet"],
            f"{name}.json")
    add("cfg_missing", ["dataset", "build", "--config", d / "nocfg.json", "--out", d / "x.h5"], "nocfg.json")
    add("dataset_workers_0", ["dataset", "build", "--config", "small", "--out", d / "w0.h5", "--workers", "0"], "workers")
    add("dataset_unwritable", ["dataset", "build", "--config", "small", "--out", "/proc/nope/x.h5"], "/proc/nope")

    # train / evaluate / calibrate on bad data and options
    (d / "notdata.h5").write_bytes(b"garbage")
    for name, opts in {"train_epochs_0": ["--epochs", "0"], "train_lr_nan": ["--lr", "nan"],
                       "train_batch_0": ["--batch-size", "0"], "train_patience_0": ["--patience", "0"],
                       "train_hidden_0": ["--hidden", "0"], "train_time_neg": ["--time-limit-min", "-1"],
                       "train_channels": ["--channels", "4,0,8"], "train_weight_neg": ["--orientation-weight", "-1"]}.items():
        needle = opts[0].lstrip("-").replace("-", "_").split("_")[0]
        add(name, ["train", "--data", good_h5, "--task", "classify", "--out", d / name, *opts], needle)
    add("train_data_garbage", ["train", "--data", d / "notdata.h5", "--task", "classify", "--out", d / "t1"],
        "notdata.h5")
    add("train_data_recording", ["train", "--data", good_h5, "--task", "classify", "--out", d / "t2"], "good.h5")
    add("evaluate_data_garbage", ["evaluate", "--data", d / "notdata.h5", "--model", bundled / "classify", "--out",
                                  d / "ev"], "notdata.h5")
    add("evaluate_model_missing", ["evaluate", "--data", d / "notdata.h5", "--model", d / "nomodel", "--out", d / "ev"],
        "nomodel")
    add("calibrate_orient", ["calibrate", "--data", d / "notdata.h5", "--model", bundled / "orient"], "orient")
    add("baseline_garbage", ["baseline", "--data", d / "notdata.h5"], "notdata.h5")
    # datasets damaged or written by something else: refused when loaded, naming what is wrong
    assert main(["dataset", "build", "--config", "small", "--out", str(d / "small.h5"), "--quiet"]) == 0
    n = 149  # rows of the small preset's build

    def replace_column(name, data):
        return lambda f: (f.__delitem__(name), f.create_dataset(name, data=data))

    bad_data = {
        "ds_no_labels": (lambda f: f.__delitem__("label"), "label"),
        "ds_label_oob": (lambda f: f["label"].__setitem__(0, 99), "labels"),
        "ds_label_neg": (lambda f: f["label"].__setitem__(0, -5), "labels"),
        "ds_split_oob": (lambda f: f["split"].__setitem__(slice(None), 7), "split"),
        "ds_cochleogram_nan": (lambda f: [f["cochleograms"].__setitem__(int(np.flatnonzero(f["split"][()] == k)[0]), np.nan)
                                          for k in (0, 1, 2)], "holds NaN"),  # a row in every split
        "ds_rows_mismatch": (replace_column("range_m", np.zeros(10, np.float32)), "range_m"),
        "ds_config_json": (lambda f: f.attrs.__setitem__("config", "{broken"), "config"),
        "ds_class_names": (lambda f: f.attrs.__setitem__("class_names", '"R10,R20"'), "class_names"),
        "ds_cochleogram_2d": (replace_column("cochleograms", np.zeros((n, 40), np.float32)), "cochleograms"),
    }
    for name, (mutate, needle) in bad_data.items():
        _h5(d / f"{name}.h5", d / "small.h5", mutate)
        add(f"evaluate_{name}", ["evaluate", "--data", d / f"{name}.h5", "--model", bundled / "classify", "--out",
                                 d / f"ev_{name}"], needle)
        add(f"train_{name}", ["train", "--data", d / f"{name}.h5", "--task", "classify", "--epochs", "1", "--out",
                              d / f"tr_{name}"], needle)
        add(f"baseline_{name}", ["baseline", "--data", d / f"{name}.h5"], needle)
    _h5(d / "ds_no_val.h5", d / "small.h5", lambda f: f["split"].__setitem__(slice(None), 0))
    add("baseline_ds_no_test", ["baseline", "--data", d / "ds_no_val.h5"], ("test split", "ds_no_val.h5"))
    _h5(d / "ds_cochleogram_shape.h5", d / "small.h5", replace_column("cochleograms", np.zeros((n, 40, 50), np.float32)))
    add("train_ds_cochleogram_shape", ["train", "--data", d / "ds_cochleogram_shape.h5", "--task", "classify",
                                       "--epochs", "1", "--out", d / "tr_shape"], "40 x 106")
    _h5(d / "ds_turn_nan.h5", d / "small.h5", lambda f: f["orientation_deg"].__setitem__(slice(None), np.nan))
    add("train_ds_turn_nan", ["train", "--data", d / "ds_turn_nan.h5", "--task", "orient", "--epochs", "1", "--out",
                              d / "tr_turn"], "orientation_deg")

    # logs and stream sources that hold no frame
    (d / "cut.mcap").write_bytes(b"\x89MCAP0\r\n" + bytes(50))  # the magic, then the file ends
    add("mcap_cut", ["detect", d / "cut.mcap", "--json"], "cut.mcap")
    add("stream_bare_bin", ["stream", "--source", good_bin], ("no sensor frame", "good.bin"))
    add("stream_refused_tcp", ["stream", "--source", "tcp://127.0.0.1:9"], "tcp://127.0.0.1:9")

    # dish, demo
    for name, opts in {"dish_0": ["--radius-mm", "0"], "dish_nan": ["--radius-mm", "nan"],
                       "dish_huge": ["--radius-mm", "1e6"], "dish_cut_0": ["--radius-mm", "20", "--cut", "0"],
                       "dish_cut_big": ["--radius-mm", "20", "--cut", "1.5"],
                       "dish_element_0": ["--radius-mm", "20", "--element-mm", "0"]}.items():
        argv = ["dish", *opts, "--out", d / f"{name}.stl"]
        if "--radius-mm" not in opts:
            argv += ["--radius-mm", "20"]
        add(name, argv, {"dish_cut_0": "cut", "dish_cut_big": "cut", "dish_element_0": "element"}.get(name, "radius"))
    add("dish_bad_ext", ["dish", "--radius-mm", "20", "--out", d / "dish.xyz"], "dish.xyz")
    add("demo_seed_neg", ["demo", "--seed", "-1", "--out", d / "demo.png"], "seed")
    add("demo_unwritable", ["demo", "--seed", "1", "--out", "/nonexistent/dir/demo.png"], "/nonexistent/dir")
    return cases


def model_mutations():
    def cfg_edit(fn):
        def change(run):
            p = run / "config.json"
            p.write_text(json.dumps(fn(json.loads(p.read_text()))))
        return change

    def write(name, data):
        def change(run):
            (run / name).write_bytes(data) if isinstance(data, bytes) else (run / name).write_text(data)
        return change

    return {
        "onnx_garbage": write("model.onnx", b"garbage" * 100),
        "onnx_empty": write("model.onnx", b""),
        "config_list": write("config.json", "[1, 2, 3]"),
        "config_not_json": write("config.json", "{oops"),
        "fs_fast": cfg_edit(lambda c: dict(c, fs_hz="fast")),
        "temperature_nan": cfg_edit(lambda c: dict(c, temperature=float("nan"))),
        "temperature_neg": cfg_edit(lambda c: dict(c, temperature=-1)),
        "temperature_tiny": cfg_edit(lambda c: dict(c, temperature=1e-300)),
        "names_reversed": cfg_edit(lambda c: dict(c, class_names=c["class_names"][-2::-1] + ["empty"])),
        "names_12": cfg_edit(lambda c: dict(c, class_names=c["class_names"] + ["R60"])),
        "names_wrong": cfg_edit(lambda c: dict(c, class_names=["a"] * 10 + ["empty"])),
        "task_dance": cfg_edit(lambda c: dict(c, task="dance")),
        "offsets_short": cfg_edit(lambda c: dict(c, logit_offsets=[0.0, 1.0])),
        "offsets_nan": cfg_edit(lambda c: dict(c, logit_offsets=[float("nan")] * 11)),
        "scale_zero": cfg_edit(lambda c: dict(c, orientation_scale_deg=0)),
    }


def _copy_run(src: Path, dst: Path):
    import shutil

    dst.mkdir(parents=True, exist_ok=True)
    for f in ("model.onnx", "config.json"):
        shutil.copy(src / f, dst / f)


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    d = tmp_path_factory.mktemp("fuzz")
    return build_corpus(d)


def test_the_corpus_is_large_enough(corpus):
    assert len(corpus) >= 200


# -- generated inputs (hypothesis): option values and file contents, same oracle -------------

from hypothesis import HealthCheck, assume, example, given, settings, strategies as st  # noqa: E402

_NUMBER_TEXT = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(min_value=-10**15, max_value=10**15).map(str),
    st.sampled_from(["", "abc", "1e309", "-0", "0x10", "1,2", " 5", "nan", "-inf", "1e-320"]))
_OPTIONS = ["--fs-hz", "--temperature-c", "--call-ms", "--min-confidence"]
_PAIRS = ["--call-hz", "--range-window-m"]
_GENERATED = settings(max_examples=40, deadline=None, derandomize=True, database=None,
                      suppress_health_check=list(HealthCheck))


def _run_generated(name, argv, needle, capsys, *, expect_error=False):
    case = Case(name, argv, needle, expect_error=expect_error, batch=argv[0] == "detect")
    rc, out, err, kind = run(argv, capsys)
    problem = check(case, rc, out, err, kind)
    assert problem is None, f"{problem}: {argv}: {(err or out)[-400:]}"


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    d = tmp_path_factory.mktemp("gen")
    assert main(["example", str(d / "r.h5")]) == 0
    return d / "r.h5"


@_GENERATED
@given(option=st.sampled_from(_OPTIONS), value=_NUMBER_TEXT, command=st.sampled_from(["echoes", "detect"]))
@pytest.mark.slow
def test_generated_numbers_for_every_numeric_option(recording, capsys, option, value, command):
    if option == "--min-confidence" and command == "echoes":
        command = "detect"
    argv = [command, recording, f"{option}={value}"]
    if option == "--fs-hz":
        argv[1] = recording.with_suffix(".npy")
        if not argv[1].exists():
            np.save(argv[1], h5py.File(recording, "r")["signals"][()])
    _run_generated("generated", argv, (option, Path(argv[1]).name), capsys)


@_GENERATED
@given(option=st.sampled_from(_PAIRS), a=_NUMBER_TEXT, b=_NUMBER_TEXT)
def test_generated_pairs_for_the_range_and_call_options(recording, capsys, option, a, b):
    _run_generated("generated", ["echoes", recording, f"{option}={a}:{b}", "--json"], (option, recording.name), capsys)


@_GENERATED
@given(kind=st.sampled_from(["2d", "3d", "4d", "", "2D"]), n=st.integers(min_value=-5, max_value=10**7))
@pytest.mark.slow
def test_generated_grids(recording, capsys, kind, n):
    _run_generated("generated", ["echoes", recording, f"--grid={kind}:{n}", "--json"], "--grid", capsys)


@_GENERATED
@given(data=st.binary(min_size=0, max_size=4096), ext=st.sampled_from([".bin", ".h5", ".npy", ".npz", ".csv"]))
def test_generated_file_contents(tmp_path_factory, recording, capsys, data, ext):
    p = tmp_path_factory.mktemp("bytes") / f"junk{ext}"
    p.write_bytes(data)
    if ext == ".csv":
        argv, needle = ["echoes", recording, "--layout", p], p.name
    else:
        argv, needle = ["echoes", p, "--json"] + (["--fs-hz", "450000"] if ext == ".npy" else []), p.name
    _run_generated("generated", argv, needle, capsys, expect_error=True)


_JSON = st.recursive(st.none() | st.booleans() | st.floats() | st.integers() | st.text(max_size=8),
                     lambda children: st.lists(children, max_size=3) | st.dictionaries(st.text(max_size=8), children,
                                                                                          max_size=3), max_leaves=6)


@settings(max_examples=40, deadline=None, derandomize=True, database=None, suppress_health_check=list(HealthCheck))
@given(overrides=st.dictionaries(st.sampled_from(["n_scenes", "seed", "empty_fraction", "empty_per_scene",
                                                  "label_range_m", "label_angle_deg", "splits", "grid", "scene",
                                                  "chunk"]), _JSON, min_size=1, max_size=3))
@example(overrides={"seed": 3})  # generated overrides are nearly always refused: these two build
@example(overrides={"n_scenes": 2, "empty_per_scene": 1})
def test_generated_dataset_configs(tmp_path_factory, capsys, overrides):
    import json as _json

    d = tmp_path_factory.mktemp("cfg")
    cfg = {"n_scenes": 1, "chunk": 1, "scene": {"n_legs": [0, 1], "n_boxes": [0, 1], "n_points": [0, 2],
                                                "n_wall_points": [0, 2]}, **overrides}
    # a valid but large build is not what this test is about (and not CI-sized)
    assume(not (isinstance(cfg["n_scenes"], int) and cfg["n_scenes"] > 3))
    assume(not (isinstance(cfg.get("empty_per_scene"), int) and cfg["empty_per_scene"] > 50))
    (d / "c.json").write_text(_json.dumps(cfg, allow_nan=True))  # _JSON draws only what JSON holds
    argv = ["dataset", "build", "--config", d / "c.json", "--out", d / "out.h5", "--quiet"]
    case = Case("generated", argv, "c.json", expect_error=False)
    rc, out, err, kind = run(argv, capsys)
    assert check(case, rc, out, err, kind) is None, (cfg, err[-400:], kind)
    if rc == 0:  # a config it accepted built the dataset it asked for, and that dataset loads
        from echomark.dataset import load_dataset
        from echomark.schema import EMPTY

        data = load_dataset(d / "out.h5")
        built, n = data["config"], data["config"]["n_scenes"]
        assert n == cfg["n_scenes"] and set(data["scene"].tolist()) <= set(range(n)), (cfg, built)
        # every landmark is one row of its class or listed as missed, never both, never twice
        landmark_rows = int(np.count_nonzero(data["label"] != EMPTY))
        assert landmark_rows + len(data["missed_landmark_scenes"]) == data["n_landmarks"], (cfg, built)
        empties = np.bincount(data["scene"][data["label"] == EMPTY], minlength=n)
        assert empties.max(initial=0) <= built["empty_per_scene"], (cfg, built)


def test_every_bad_input_gets_a_clear_error_or_a_correct_result(corpus, capsys):
    failures, by_command = [], Counter()
    for case in corpus:
        rc, out, err, kind = run(case.argv, capsys)
        problem = check(case, rc, out, err, kind)
        by_command[case.command] += 1
        if problem:
            failures.append((case.command, problem, case.name, (err or out)[-300:].replace("\n", " | ")))
    if os.environ.get("FUZZ_REPORT"):
        print("\ncases by command:", dict(by_command))
        print("failures by kind:", dict(Counter(f[1] for f in failures)))
        print("failures by command:", dict(Counter(f[0] for f in failures)))
    assert not failures, "\n".join(f"{c}: {k}: {n}: {e}" for c, k, n, e in failures)
