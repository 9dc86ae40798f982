"""Front-end speed: median milliseconds per stage, and delay-and-sum against acoular.

    python benchmarks/frontend.py [--repeats 30] [--out benchmarks/results/frontend.json] [--no-acoular]

Scene: five point reflectors plus white noise in a default eRTIS recording (32 x 16,384 at
450 kHz). Per grid (2D/181, 3D/1000, 3D/2000) it times each front-end stage and the total
(PCM recording -> echoes + five cochleograms), the PDM decode of the same measurement (163,840
words), and acoular's BeamformerTime (time-domain delay-and-sum, the established Python
beamformer) on the same matched-filtered signals and the same directions, beside echomark's
delay-and-sum stage producing beamformed time signals (band spectra -> steered spectra ->
analytic signals). The machine is noisy: every figure is a median over repeats.
"""

from __future__ import annotations

import argparse
import os

# acoular's numba kernels run serially when OpenBLAS threads are live; give it its best case.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
import platform
import sys
import time

import numpy as np
from _results import write_results

from echomark import FrontEnd, __version__
from echomark.sensor.pdm import decode_pdm
from echomark.simulate.sigma_delta import pcm_to_pdm
from echomark.simulate import PointReflector, point_reflector_recording
from scipy import fft as sfft

STAGES = ["validate", "matched_filter", "beamform", "envelope", "smooth", "peaks", "cochleograms"]


def scene():
    refl = [PointReflector(r, a, e, 0.2) for r, a, e in
            [(1.0, -50, 0), (1.7, -20, 0), (2.4, 5, 0), (3.1, 30, 0), (3.9, 60, 0)]]
    return point_reflector_recording(refl, noise_rms=0.05, seed=1)


def median_ms(fn, repeats):
    fn()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return 1e3 * float(np.median(ts))


def time_frontend(fe, rec, repeats):
    fe.process(rec)
    per = {k: [] for k in STAGES + ["total"]}
    n_echoes = 0
    for _ in range(repeats):
        tim = {}
        t0 = time.perf_counter()
        res = fe.process(rec, timings=tim)
        t1 = time.perf_counter()
        res.cochleograms(res.echoes[:5])
        t2 = time.perf_counter()
        tim["cochleograms"] = t2 - t1
        for k in STAGES:
            per[k].append(tim.get(k, 0.0))
        per["total"].append(t2 - t0)
        n_echoes = len(res.echoes)
    return {k: 1e3 * float(np.median(v)) for k, v in per.items()}, n_echoes


def echomark_das_time_signals(fe, rec):
    plan = fe.plan(rec.n_samples)
    band = fe.matched_band(rec.signals, plan)

    def run():
        folded = plan.das.beamform(band, fold=plan.n_fft // fe.envelope_q)
        return sfft.ifft(folded, axis=1, workers=-1, overwrite_x=True)

    return run, plan


def acoular_das(fe, rec, plan, far_m=3.0):
    """acoular BeamformerTime on the matched-filtered channels, grid points 3 m out along the directions.

    acoular steers at points (spherical delays that include the propagation time from the point),
    so the "far field" here is 3 m: the 67 mm aperture is then within 0.2 mm of plane-wave delays.
    """
    import acoular as ac

    mf = sfft.irfft(_band_limited_mf(fe, rec, plan), plan.n_fft, axis=1)
    data = np.ascontiguousarray(mf[:, : plan.n_used].T)  # (samples, channels)
    ts = ac.TimeSamples(data=data, sample_freq=rec.fs_hz)
    mics = ac.MicGeom(pos_total=rec.geometry.positions_m.T.copy())
    grid = ac.ImportGrid(pos=(far_m * fe.directions.unit).T.copy())
    env = ac.Environment(c=fe.speed_of_sound_m_s)
    steer = ac.SteeringVector(grid=grid, mics=mics, env=env, steer_type="classic", ref=np.zeros(3))
    bf = ac.BeamformerTime(source=ts, steer=steer)

    def run():
        return np.concatenate(list(bf.result(num=4096)), axis=0)

    return run


def _band_limited_mf(fe, rec, plan):
    # the front end's matched-filtered, band-limited channel spectra as full rfft arrays
    spec = np.zeros((rec.n_channels, plan.n_fft // 2 + 1), np.complex64)
    spec[:, plan.das.bins] = fe.band_spectra(rec.signals, plan).T
    return spec


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--acoular-repeats", type=int, default=3)
    ap.add_argument("--no-acoular", action="store_true")
    ap.add_argument("--grids", default="2d:181,3d:1000,3d:2000")
    ap.add_argument("--out", default="benchmarks/results/frontend.json")
    args = ap.parse_args(argv)

    rec = scene()
    words = pcm_to_pdm(rec.signals)
    decode_ms = median_ms(lambda: decode_pdm(words), args.repeats)
    results = {"echomark_version": __version__, "python": sys.version.split()[0], "machine": platform.machine(),
               "cpu_count": os.cpu_count(), "repeats": args.repeats, "pdm_decode_ms": decode_ms,
               "pdm_words": int(words.size), "grids": {}}
    for spec in args.grids.split(","):
        fe = FrontEnd(grid=spec)
        stages, n_echoes = time_frontend(fe, rec, args.repeats)
        run, plan = echomark_das_time_signals(fe, rec)
        ours = median_ms(run, args.repeats)
        entry = {"n_directions": len(fe.directions), "stages_ms": stages, "n_echoes": n_echoes,
                 "das_time_signals_ms": ours}
        if not args.no_acoular:
            try:
                ac_run = acoular_das(fe, rec, plan)
                entry["acoular_beamformer_time_ms"] = median_ms(ac_run, args.acoular_repeats)
                entry["speedup_vs_acoular"] = entry["acoular_beamformer_time_ms"] / ours
            except ImportError:
                entry["acoular_beamformer_time_ms"] = None
        results["grids"][spec] = entry

    print(f"echomark {__version__} front end, median ms over {args.repeats} runs ({os.cpu_count()} CPUs)")
    print(f"PDM decode of {words.size} words: {decode_ms:.2f} ms")
    cols = list(results["grids"])
    print(f"{'stage':<28}" + "".join(f"{c:>12}" for c in cols))
    for k in STAGES + ["total"]:
        print(f"{k:<28}" + "".join(f"{results['grids'][c]['stages_ms'][k]:12.2f}" for c in cols))
    print(f"{'echoes found':<28}" + "".join(f"{results['grids'][c]['n_echoes']:12d}" for c in cols))
    print(f"{'DAS -> time signals':<28}" + "".join(f"{results['grids'][c]['das_time_signals_ms']:12.2f}" for c in cols))
    if not args.no_acoular:
        print(f"{'acoular BeamformerTime':<28}" + "".join(
            f"{(results['grids'][c].get('acoular_beamformer_time_ms') or float('nan')):12.1f}" for c in cols))
        print(f"{'speed-up vs acoular':<28}" + "".join(
            f"{(results['grids'][c].get('speedup_vs_acoular') or float('nan')):11.1f}x" for c in cols))
    write_results(args.out, results)


if __name__ == "__main__":
    main()
