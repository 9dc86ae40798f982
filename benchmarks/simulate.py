"""Simulator speed: full measurements per second per core, once the backscatter tables exist.

    python benchmarks/simulate.py [--scenes 20] [--classes 20,30] [--out benchmarks/results/simulate.json]

Each measurement: 32 microphones, 16,384 samples (36.4 ms), a dish on its tripod, the room's
walls, floor and ceiling (image sources of orders 1-2) and random clutter (SceneConfig
defaults). Timed with numba on one thread (per core); table building, a one-time cost cached
on disk, is timed separately; PDM encoding for the vendor format too. Medians.
"""

from __future__ import annotations

import argparse
import os
import time

import numba
import numpy as np
from _results import write_results

from echomark import __version__
from echomark.simulate.sigma_delta import pcm_to_pdm
from echomark.simulate.landmarks import Dish
from echomark.simulate.scene import SceneConfig, random_scene, render
from echomark.simulate.tables import dish_table


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=20)
    ap.add_argument("--classes", default="20,30", help="dish radii in mm to draw from")
    ap.add_argument("--out", default="benchmarks/results/simulate.json")
    args = ap.parse_args(argv)
    classes = tuple(float(c) for c in args.classes.split(","))
    t_tables = {}
    for r in classes:
        t = time.perf_counter()
        dish_table(Dish.paper(r))
        t_tables[r] = time.perf_counter() - t
    cfg = SceneConfig(classes_mm=classes)
    scenes = [random_scene(1000 + i, config=cfg) for i in range(args.scenes)]
    render(scenes[0])  # compile, build the mount's cylinder tables
    numba.set_num_threads(1)
    times, paths = [], []
    for s in scenes:
        t = time.perf_counter()
        rec = render(s)
        times.append(time.perf_counter() - t)
        paths.append(rec.provenance["n_paths"])
    t = time.perf_counter()
    pcm_to_pdm(rec.signals)
    pdm_ms = 1e3 * (time.perf_counter() - t)
    ms = 1e3 * float(np.median(times))
    res = dict(echomark_version=__version__, scenes=args.scenes, classes_mm=classes, render_ms_median=ms,
               scenes_per_s_per_core=1e3 / ms, paths_median=float(np.median(paths)), pdm_encode_ms=pdm_ms,
               table_s={str(k): v for k, v in t_tables.items()}, cpu_count=os.cpu_count())
    print(f"echomark {__version__} simulator, {args.scenes} scenes, numba on 1 thread")
    print(f"{'render (32 ch, 36.4 ms)':<32}{ms:10.1f} ms median  -> {1e3 / ms:.1f} measurements/s/core")
    print(f"{'propagation paths per scene':<32}{np.median(paths):10.0f}")
    print(f"{'PDM encode (1-bit, 4.5 MHz)':<32}{pdm_ms:10.1f} ms")
    for k, v in t_tables.items():
        print(f"{'table R=%g mm (cached after)' % k:<32}{v:10.1f} s")
    write_results(args.out, res)


if __name__ == "__main__":
    main()
