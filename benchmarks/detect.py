"""End-to-end detector latency: a vendor ``.bin`` measurement in, landmarks out.

    python benchmarks/detect.py [--repeats 40] [--model DIR] [--out benchmarks/results/detect.json]

Scenes: simulated cluttered rooms with a landmark (``random_scene``), rendered, encoded to PDM
words and written as bare ``.bin`` files, as the sensor delivers them. Per measurement it times
reading the file, the PDM decode, the front end (matched filter -> delay-and-sum -> energyscape
-> echo candidates), the cochleograms of every candidate and the ONNX inference (classifier +
orientation), and the total from file to landmarks. Baseline in the same run: the same pipeline
with the reference single-stage 511-tap PDM decoder. The goal is a median total <= 15 ms for
the 2D grid on two cores, i.e. at least twice the rate at which the sensor can deliver default
36.4 ms measurements. The machine is noisy: every figure is a median over repeats and scenes.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from echomark import Detector, __version__
from echomark.sensor.pdm import decode_pdm, pcm_to_pdm, read_pdm_file, write_pdm_file
from echomark.sensor.recording import Recording
from echomark.simulate.scene import random_scene, render

STAGES = ["read", "decode", "front_end", "cochleograms", "cnn", "total"]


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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=40)
    ap.add_argument("--scenes", type=int, default=5)
    ap.add_argument("--model", default=None)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "detect.json"))
    args = ap.parse_args(argv)
    det = Detector(args.model)
    with tempfile.TemporaryDirectory() as tmp:
        bins = make_bins(Path(tmp), args.scenes)
        # the full API call, file to landmarks, checked against the staged timing below
        api = []
        for p, tc in bins:
            det.detect(Recording(decode_pdm(read_pdm_file(p)[0]), 450e3, temperature_c=tc))  # warm-up
        for _ in range(max(1, args.repeats // len(bins))):
            for p, tc in bins:
                t0 = time.perf_counter()
                det.detect(p)
                api.append(time.perf_counter() - t0)
        rows = {}
        for method in ("multistage", "fir511"):
            per = {k: [] for k in STAGES}
            cand = []
            for p, tc in bins:
                time_once(det, p, tc, method)  # warm-up (front-end plan for this temperature)
            for _ in range(max(1, args.repeats // len(bins))):
                for p, tc in bins:
                    t = time_once(det, p, tc, method)
                    for k in STAGES:
                        per[k].append(t[k])
                    cand.append(t["n_candidates"])
            rows[method] = {k: 1e3 * float(np.median(v)) for k, v in per.items()}
            rows[method]["candidates"] = float(np.median(cand))
    base, fast = rows["fir511"], rows["multistage"]
    print(f"echomark {__version__} detector, 2D grid (181 directions), {args.scenes} simulated scenes, "
          f"median of {len(api)} runs, {os.cpu_count()} cores")
    print(f"{'stage (ms)':<16}{'multistage decode':>20}{'511-tap decode':>18}")
    for k in STAGES:
        print(f"{k:<16}{fast[k]:>20.2f}{base[k]:>18.2f}")
    print(f"{'candidates':<16}{fast['candidates']:>20.0f}{base['candidates']:>18.0f}")
    api_ms = 1e3 * float(np.median(api))
    print(f"Detector.detect(path) total: {api_ms:.2f} ms; speed-up of the multistage decode path "
          f"{base['total'] / fast['total']:.2f}x; a 36.4 ms measurement is processed {36.4 / api_ms:.1f}x faster "
          "than real time")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(dict(echomark_version=__version__, python=sys.version.split()[0],
                                   machine=platform.machine(), cpu_count=os.cpu_count(), scenes=args.scenes,
                                   runs=len(api), detect_api_ms=api_ms, multistage=fast, fir511=base,
                                   speedup=base["total"] / fast["total"]), indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
