"""Ship trained runs in the package (what ``echomark.Detector()`` loads by default).

    python scripts/bundle_models.py runs/                 # copies runs/classify and runs/orient
    python scripts/bundle_models.py runs-robot/ robot     # into the "robot" bundle

Copies ``model.onnx``, ``config.json`` and ``log.csv``, and the weights without the optimizer
state (``export_weights``) as ``model.safetensors``.
"""

import shutil
import sys
from pathlib import Path

from echomark.detect import bundled_model_dir
from echomark.models.train import export_weights

runs = Path(sys.argv[1] if len(sys.argv) > 1 else "runs")
bundle = sys.argv[2] if len(sys.argv) > 2 else "paper"
for name in ("classify", "orient"):
    src, dst = runs / name, bundled_model_dir(bundle) / name
    dst.mkdir(parents=True, exist_ok=True)
    for f in ("model.onnx", "config.json", "log.csv"):
        shutil.copy2(src / f, dst / f)
    export_weights(src, dst / "model.safetensors")
    print(f"{dst}: " + ", ".join(f"{p.name} {p.stat().st_size / 1e6:.1f} MB" for p in sorted(dst.iterdir())))
