"""End-to-end detector latency: a vendor ``.bin`` measurement in, landmarks out.

    python benchmarks/detect.py [--repeats 40] [--model paper|DIR] [--compare-model DIR ...] [--separate]
                               [--only NAME ...] [--out benchmarks/results/detect.json]

The baseline ("default") is the ``paper`` models on the 2D fan (181 directions), as the
package's default detector was until session 11; the detector a plain ``Detector()`` runs now is
the ``robot bundle`` row. ``--model`` changes the baseline's models (and every variant's but the
robot bundle).

Scenes: simulated cluttered rooms with a landmark (``random_scene``), rendered, encoded to PDM
words and written as bare ``.bin`` files, as the sensor delivers them. Per measurement it times
reading the file, the PDM decode, the front end (matched filter -> delay-and-sum -> energyscape
-> echo candidates), the cochleograms of every candidate and the ONNX inference (classifier +
orientation), and the total from file to landmarks. Baselines in the same run, interleaved with
the default so that the machine's noise hits them alike:

* ``fir511``: the reference single-stage 511-tap PDM decoder;
* ``serial CNN``: the candidates classified in one batch on one core (``cnn_parallel=1``);
* ``direct PSF``: the side-lobe test computing every pair's point spread instead of looking it
  up in the 2D fan's table;
* ``drifting air``: the default detector, the recording's temperature 0.1 degC higher at every
  call (a robot with a live thermometer): every call needs a new beamformer plan for its speed
  of sound. The goal is at most twice the steady default.
* ``--compare-model DIR`` (repeatable): another classifier or bundle (e.g. the wider network, an
  ensemble), each on its own deployed front end, named ``compare DIRNAME``;
* ``2D refined``: the 2D fan with each echo's direction refined (``refine=RefineConfig()``);
* ``3D sector``: the real-time 3D front end, a +/-70 x +/-40 deg sector 4 deg apart with every
  echo's direction refined on a 1-deg local grid (issue 12: at most 30 ms);
* ``3D 2.5deg``: the same sector 2.5 deg apart, unrefined (the brute-force way to the same spacing);
* ``3D 1500``: the 1500-direction hemisphere the ``robot`` dataset is built with;
* ``robot bundle``: ``Detector("robot")`` as it ships: the robot models on their deployed front
  end (a 5-deg sector, refined directions, equalised echoes, CLEAN for hidden echoes), the
  detector ``echomark localize`` runs;
* ``robot separated`` (``--separate``): the same with the strongest echoes subtracted from the
  channels and the residual searched again (``separate=SeparateConfig()``, :mod:`echomark.dsp.separate`).

The goal is a median total <= 15 ms for the 2D grid on two cores, i.e. at least twice the rate
at which the sensor can deliver default 36.4 ms measurements. The machine is noisy: every figure
is a median over repeats and scenes.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _results import write_results

from echomark import Detector, __version__
from echomark.sensor.pdm import decode_pdm
from echomark.sensor.pdm_file import read_pdm_file, write_pdm_file
from echomark.simulate.sigma_delta import pcm_to_pdm
from echomark.sensor.recording import Recording
from echomark.simulate.scene import random_scene, render

STAGES = ["read", "decode", "front_end", "cochleograms", "cnn", "total"]
#: the real-time 3D grid: +/-70 deg azimuth, +/-40 deg elevation, 4 deg apart (refined to 1 deg)
SECTOR_GRID = "sector:70:40:4"


def make_bins(folder: Path, n: int) -> list:
    paths = []
    for seed in range(n):
        rec = render(random_scene(100 + seed))
        p = folder / f"scene{seed}.bin"
        write_pdm_file(p, pcm_to_pdm(rec.signals))
        paths.append((p, rec.temperature_c))
    return paths


def time_once(det: Detector, path: Path, temperature_c: float, method: str) -> dict:
    t = {}
    t0 = time.perf_counter()
    words, _ = read_pdm_file(path)
    t1 = time.perf_counter()
    pcm = decode_pdm(words, method=method)
    t2 = time.perf_counter()
    res, found, extra = det.analyse(Recording(pcm, 450e3, temperature_c=temperature_c, source=str(path)), timings=t)
    t.setdefault("cochleograms", 0.0)
    t.setdefault("cnn", 0.0)
    t.update(read=t1 - t0, decode=t2 - t1, total=time.perf_counter() - t0)
    t["n_candidates"], t["n_landmarks"] = len(extra["echoes"]), len(found)
    return t


def _variants(args) -> dict:
    """name -> (detector, PDM decode method, degC added per call); with ``--only``, the default and
    the variants named, the others never built."""
    from echomark.dsp.refine import RefineConfig
    from echomark.dsp.separate import SeparateConfig

    default = Detector(args.model)
    make = {"default": lambda: (default, "multistage", 0.0), "fir511": lambda: (default, "fir511", 0.0),
            "serial CNN": lambda: (Detector(args.model, cnn_parallel=1), "multistage", 0.0),
            "direct PSF": lambda: (Detector(args.model, psf_table=False), "multistage", 0.0),
            "drifting air": lambda: (Detector(args.model), "multistage", 0.1)}
    for i, folder in enumerate(args.compare_model or ()):
        name = f"compare {Path(folder).name}"
        make[name if name not in make else f"{name} ({i + 1})"] = lambda f=folder: (Detector(f), "multistage", 0.0)
    if not args.no_3d:
        make.update({
            "2D refined": lambda: (Detector(args.model, refine=RefineConfig()), "multistage", 0.0),
            "3D sector": lambda: (Detector(args.model, grid=SECTOR_GRID, refine=RefineConfig()), "multistage", 0.0),
            "3D 2.5deg": lambda: (Detector(args.model, grid="sector:70:40:2.5"), "multistage", 0.0),
            "3D 1500": lambda: (Detector(args.model, grid="3d:1500"), "multistage", 0.0),
            "robot bundle": lambda: (Detector("robot"), "multistage", 0.0)})
        if args.separate:
            make["robot separated"] = lambda: (Detector("robot", separate=SeparateConfig()), "multistage", 0.0)
    wanted = lambda name: not args.only or name == "default" or any(name.startswith(o) for o in args.only)  # noqa: E731
    return {name: build() for name, build in make.items() if wanted(name)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=40, help="runs per variant (spread over the scenes)")
    ap.add_argument("--scenes", type=int, default=5)
    ap.add_argument("--model", default="paper", help="the baseline's models (default: paper, the 2D ones)")
    ap.add_argument("--compare-model", action="append", default=None,
                    help="another model folder or bundle (on its own front end), timed as a variant; may be repeated")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "detect.json"))
    ap.add_argument("--no-3d", action="store_true", help="skip the refined and 3D variants")
    ap.add_argument("--separate", action="store_true",
                    help="also time the robot bundle with the strongest echoes subtracted from the channels")
    ap.add_argument("--only", action="append", default=None,
                    help="time only the variants whose name starts with this (and the default, the baseline); repeatable")
    args = ap.parse_args(argv)
    variants = _variants(args)
    with tempfile.TemporaryDirectory() as tmp:
        bins = make_bins(Path(tmp), args.scenes)
        for det, method, _ in variants.values():  # warm-up: front-end plans, PSF tables, compiled kernels
            for p, tc in bins:
                time_once(det, p, tc, method)
        calls = 0
        api, per = [], {name: {k: [] for k in STAGES} for name in variants}
        cand = {name: [] for name in variants}
        det = variants["default"][0]
        for _ in range(max(1, args.repeats // len(bins))):
            for p, tc in bins:
                # the full API call, file to landmarks, checked against the staged timing
                t0 = time.perf_counter()
                det.detect(p)
                api.append(time.perf_counter() - t0)
                calls += 1
                for name, (d, method, drift_c) in variants.items():
                    t = time_once(d, p, tc + drift_c * calls, method)
                    for k in STAGES:
                        per[name][k].append(t[k])
                    cand[name].append(t["n_candidates"])
    rows = {name: {k: 1e3 * float(np.median(v)) for k, v in stages.items()} for name, stages in per.items()}
    api_ms = 1e3 * float(np.median(api))
    print(f"echomark {__version__} detector; baseline (\"default\"): the {args.model} models on their front end (paper: the 2D fan, 181 directions); {args.scenes} simulated scenes, "
          f"median of {len(api)} runs per variant, {os.cpu_count()} cores")
    print(f"{'stage (ms)':<14}" + "".join(f"{name:>14}" for name in rows))
    for k in STAGES:
        print(f"{k:<14}" + "".join(f"{rows[name][k]:>14.2f}" for name in rows))
    base = rows["default"]["total"]
    print(f"{'x default':<14}" + "".join(f"{rows[name]['total'] / base:>14.2f}" for name in rows))
    print(f"{'candidates':<14}" + "".join(f"{np.median(cand[name]):>14.0f}" for name in rows))
    print(f"Detector.detect(path) total: {api_ms:.2f} ms (the 2D goal <= 12 ms on the development machine); a 36.4 ms measurement is processed "
          f"{36.4 / api_ms:.1f}x faster than real time")
    if "drifting air" in rows:
        print(f"a new air temperature at every call costs {rows['drifting air']['total'] / base:.2f}x a steady one "
              "(goal <= 2)")
    write_results(args.out, dict(echomark_version=__version__, python=sys.version.split()[0],
                                   machine=platform.machine(), cpu_count=os.cpu_count(), scenes=args.scenes,
                                   runs=len(api), only=args.only,  # None: every variant; else the table is partial
                                   candidates={n: float(np.median(c)) for n, c in cand.items()}, detect_api_ms=api_ms,
                                   stages_ms=rows, ratio_to_default={n: r["total"] / base for n, r in rows.items()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
