"""How the detector does on landmarks where a robot meets them: found / wrong class / missed and false
detections per measurement, per viewing condition (issue 12's table).

    python benchmarks/conditions.py [--scenes 48] [--seed 7000] [--model DIR] [--out benchmarks/results/conditions.json]

Each condition draws fresh scenes with ``random_scene`` and only the named fields of
``SceneConfig`` changed; the same seeds for every condition. "found" = the right class within the
labelling tolerance (0.10 m and 5 deg) of the truth; "wrong class" = a detection there with another
class; "missed" = no detection there. False detections are those elsewhere, per measurement.
Every landmark scene is counted (a dish the front end never proposed is "missed").
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np
from _results import write_results

from echomark import Detector, __version__
from echomark.dsp.grids import same_place
from echomark.simulate import SceneConfig, random_scene, render

CONDITIONS = {
    "paper geometry": {},
    "bearing +/-45 deg": dict(bearing_deg=(-45.0, 45.0)),
    "elevation +/-12 deg": dict(elevation_deg=(-12.0, 12.0)),
    "range 3.0-4.5 m": dict(range_m=(3.0, 4.5), room_x_m=(7.0, 11.0), room_y_m=(6.0, 9.0)),
    "all of these, 0-38 degC, 10-95 % RH": dict(bearing_deg=(-45.0, 45.0), elevation_deg=(-12.0, 12.0),
                                                range_m=(0.5, 4.5), room_x_m=(7.0, 11.0), room_y_m=(6.0, 9.0),
                                                temperature_c=(0.0, 38.0), humidity_pct=(10.0, 95.0)),
}


def run_condition(det: Detector, config: SceneConfig, seeds) -> dict:
    found = wrong = missed = false = n = 0
    for seed in seeds:
        scene = random_scene(int(seed), config=config)
        truth = scene.truth
        landmarks = det.detect(render(scene))
        at = [lm for lm in landmarks if same_place(lm, truth)]
        n += 1
        if not at:
            missed += 1
        elif at[0].class_name == truth["class_name"]:
            found += 1
        else:
            wrong += 1
        false += len(landmarks) - (1 if at else 0)
    return dict(scenes=n, found=found / n, wrong_class=wrong / n, missed=missed / n, false_per_measurement=false / n)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=48, help="landmark scenes per condition")
    ap.add_argument("--seed", type=int, default=7000, help="first scene seed (fresh: not a training seed)")
    ap.add_argument("--model", default=None, help="model folder (default: the bundled models)")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "conditions.json"))
    args = ap.parse_args(argv)
    det = Detector(args.model)
    seeds = np.arange(args.seed, args.seed + args.scenes)
    rows, t0 = {}, time.perf_counter()
    for name, overrides in CONDITIONS.items():
        rows[name] = run_condition(det, dataclasses.replace(SceneConfig(), **overrides), seeds)
    print(f"echomark {__version__}, {args.scenes} landmark scenes per condition (seeds {seeds[0]}-{seeds[-1]}), "
          f"{time.perf_counter() - t0:.0f} s")
    print(f"{'condition':<40}{'found':>8}{'wrong':>8}{'missed':>8}{'false/meas.':>13}")
    for name, r in rows.items():
        print(f"{name:<40}{100 * r['found']:>7.0f}%{100 * r['wrong_class']:>7.0f}%{100 * r['missed']:>7.0f}%"
              f"{r['false_per_measurement']:>13.2f}")
    write_results(args.out, dict(echomark_version=__version__, model=args.model or "bundled", seeds=[int(seeds[0]),
                                 int(seeds[-1])], conditions={k: dict(v, overrides={a: list(b) for a, b in CONDITIONS[k].items()})
                                                              for k, v in rows.items()}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
