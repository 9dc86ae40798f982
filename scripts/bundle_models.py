"""Ship trained runs in the package (what ``echomark.Detector()`` loads by default).

    python scripts/bundle_models.py runs/                 # copies runs/classify and runs/orient
    python scripts/bundle_models.py runs-robot/ robot     # into the "robot" bundle
    python scripts/bundle_models.py runs-robot/ robot sector:70:40:5   # and run it on this grid

Copies ``model.onnx``, ``config.json`` and ``log.csv``, and the weights without the optimizer
state (``export_weights``) as ``model.safetensors``. A grid (third argument) is written to the
classifier's ``config.json`` as ``front_end.grid``: the ``Detector`` then runs that grid instead
of the training data's (the robot bundle: 5 deg apart instead of 4, as many dishes found, faster).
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
for name in ("classify", "orient"):
    src, dst = runs / name, bundled_model_dir(bundle) / name
    dst.mkdir(parents=True, exist_ok=True)
    for f in ("model.onnx", "config.json", "log.csv"):
        shutil.copy2(src / f, dst / f)
    export_weights(src, dst / "model.safetensors")
    if grid and name == "classify":
        cfg = json.loads((dst / "config.json").read_text())
        cfg["front_end"] = dict(grid=grid, why="set by scripts/bundle_models.py; see docs/robot.md")
        (dst / "config.json").write_text(json.dumps(cfg, indent=1))
    print(f"{dst}: " + ", ".join(f"{p.name} {p.stat().st_size / 1e6:.1f} MB" for p in sorted(dst.iterdir())))
