"""Ship trained runs in the package (what ``echomark.Detector()`` loads by default).

    python scripts/bundle_models.py runs/                 # copies runs/classify and runs/orient
    python scripts/bundle_models.py runs-robot/ robot     # into the "robot" bundle
    python scripts/bundle_models.py runs-robot/ robot sector:70:40:5   # and run it on this grid
    python scripts/bundle_models.py runs-robot/ robot sector:70:40:5 clean   # and look for hidden echoes

Copies ``model.onnx``, ``config.json`` and ``log.csv``, and the weights without the optimizer
state (``export_weights``) as ``model.safetensors``. A grid (third argument) is written to the
classifier's ``config.json`` as ``front_end.grid``: the ``Detector`` then runs that grid instead
of the training data's (the robot bundle: 5 deg apart instead of 4, as many dishes found, faster);
``clean`` (fourth argument) sets ``front_end.clean``: the detector also proposes echoes hidden by
stronger ones (``echomark.dsp.clean``). The configs name their training data by file name only
(a run records the path it was given, which may be a local absolute one).
"""

import json
import shutil
import sys
from pathlib import Path

from echomark.detect import bundled_model_dir
from echomark.models.train import export_weights

runs = Path(sys.argv[1] if len(sys.argv) > 1 else "runs")
bundle = sys.argv[2] if len(sys.argv) > 2 else "paper"
grid = sys.argv[3] if len(sys.argv) > 3 else None
clean = len(sys.argv) > 4 and sys.argv[4] == "clean"
if len(sys.argv) > 4 and not clean:
    sys.exit(f"the fourth argument may only be 'clean', got {sys.argv[4]!r}")
for name in ("classify", "orient"):
    src, dst = runs / name, bundled_model_dir(bundle) / name
    dst.mkdir(parents=True, exist_ok=True)
    for f in ("model.onnx", "config.json", "log.csv"):
        shutil.copy2(src / f, dst / f)
    export_weights(src, dst / "model.safetensors")
    cfg = json.loads((dst / "config.json").read_text())
    for where in (cfg, cfg.get("calibrated_on") or {}):
        if isinstance(where.get("data"), str):
            where["data"] = Path(where["data"]).name
    if grid and name == "classify":
        cfg["front_end"] = dict(grid=grid, **({"clean": True} if clean else {}),
                                why="set by scripts/bundle_models.py; see docs/robot.md")
    (dst / "config.json").write_text(json.dumps(cfg, indent=1))
    print(f"{dst}: " + ", ".join(f"{p.name} {p.stat().st_size / 1e6:.1f} MB" for p in sorted(dst.iterdir())))
