"""Ship trained runs in the package (what ``echomark.Detector()`` loads by default).

    python scripts/bundle_models.py runs/                 # copies runs/classify and runs/orient
    python scripts/bundle_models.py runs-robot/ robot     # into the "robot" bundle
    python scripts/bundle_models.py runs-robot/ robot sector:70:40:5   # and run it on this grid
    python scripts/bundle_models.py runs-robot/ robot sector:70:40:5 clean   # and look for hidden echoes
    python scripts/bundle_models.py runs-robot/ robot sector:70:40:5 clean --min-plane-wave-fraction 0.5 \
        --diffuse-min-confidence 0.9
    python scripts/bundle_models.py runs-try/ robot sector:70:40:5 clean --into /tmp/bundle-try  # a folder

Copies ``model.onnx``, ``config.json`` and ``log.csv`` (where the run has one), and the weights
without the optimizer state (``export_weights``) as ``model.safetensors``. A grid (third argument) is written to the
classifier's ``config.json`` as ``front_end.grid``: the ``Detector`` then runs that grid instead
of the training data's (the robot bundle: 5 deg apart instead of 4, as many dishes found, faster);
``clean`` (fourth argument) sets ``front_end.clean``: the detector also proposes echoes hidden by
stronger ones (``echomark.dsp.clean``). ``--min-plane-wave-fraction`` sets
``detector.min_plane_wave_fraction``: detections one plane wave explains less of are set aside
(``echomark.Detector``), unless at least ``--diffuse-min-confidence`` confident. ``--into``
writes the bundle to a folder (``Detector(folder)`` loads it) instead of the package. The configs
name their training data by file name only (a run records the path it was given, which may be a
local absolute one).
"""

import argparse
import json
import shutil
from pathlib import Path

from echomark.detect import bundled_model_dir
from echomark.models.train import export_weights

ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("runs", nargs="?", default="runs", help="folder with classify/ and orient/ runs")
ap.add_argument("bundle", nargs="?", default="paper", help="the package's bundle name (paper, robot)")
ap.add_argument("grid", nargs="?", default=None, help="the grid the detector runs the models on (front_end.grid)")
ap.add_argument("clean", nargs="?", default=None, choices=["clean"], help="clean: look for hidden echoes too")
ap.add_argument("--min-plane-wave-fraction", type=float, default=None,
                help="detector.min_plane_wave_fraction (0..1): set aside detections one plane wave explains less of")
ap.add_argument("--diffuse-min-confidence", type=float, default=None,
                help="detector.diffuse_min_confidence (0..1): diffuse detections at least this confident are kept")
ap.add_argument("--into", default=None, help="write the bundle to this folder instead of the package")
args = ap.parse_args()
rule = {k: v for k, v in (("min_plane_wave_fraction", args.min_plane_wave_fraction),
                          ("diffuse_min_confidence", args.diffuse_min_confidence)) if v is not None}
for k, v in rule.items():
    if not 0 <= v <= 1:
        ap.error(f"--{k.replace('_', '-')} must be within 0..1, got {v}")
runs = Path(args.runs)
target = Path(args.into) if args.into else bundled_model_dir(args.bundle)
for name in ("classify", "orient"):
    src, dst = runs / name, target / name
    dst.mkdir(parents=True, exist_ok=True)
    for f in ("model.onnx", "config.json", "log.csv"):
        if f == "log.csv" and not (src / f).exists():  # e.g. an ensemble of runs without their logs
            (dst / f).unlink(missing_ok=True)
            continue
        shutil.copy2(src / f, dst / f)
    export_weights(src, dst / "model.safetensors")
    cfg = json.loads((dst / "config.json").read_text())
    for where in (cfg, cfg.get("calibrated_on") or {}):
        if isinstance(where.get("data"), str):
            where["data"] = Path(where["data"]).name
    if args.grid and name == "classify":
        cfg["front_end"] = dict(grid=args.grid, **({"clean": True} if args.clean else {}),
                                why="set by scripts/bundle_models.py; see docs/robot.md")
    if rule and name == "classify":
        cfg["detector"] = dict(rule, why="set by scripts/bundle_models.py; see docs/robot.md")
    (dst / "config.json").write_text(json.dumps(cfg, indent=1))
    print(f"{dst}: " + ", ".join(f"{p.name} {p.stat().st_size / 1e6:.1f} MB" for p in sorted(dst.iterdir())))
