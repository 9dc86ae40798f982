"""PDM -> PCM decode speed: the multistage decoder (default) against the 511-tap reference.

    python benchmarks/pdm.py [--repeats 30] [--threads 1,all] [--out benchmarks/results/pdm.json]

Input: one default eRTIS measurement, 163,840 random PDM words (32 microphones, 4.5 MHz),
decoded to 32 x 16,384 PCM samples at 450 kHz. Each method is warmed up (compilation, filter
design), then timed over ``--repeats`` runs, the two methods alternating run by run so that
both see the same machine load; the figure is the median. Timed once per numba thread count in
``--threads`` ("all" = every core). On a machine shared with other jobs the multi-threaded
figures suffer most (a thread waiting for a core stalls the whole parallel loop): compare the
ratio within a row, and prefer the one-thread row for the per-core cost.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import numba
import numpy as np
from _results import write_results

from echomark import __version__
from echomark.sensor.pdm import DECODE_METHODS, DEFAULT_WORDS, decode_pdm


def random_measurement(n_words=DEFAULT_WORDS, seed=0):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 2**32, n_words, dtype=np.uint64).astype(np.uint32)


def time_methods(words, methods, repeats):
    """Median ms per decode for each method; runs alternate between the methods."""
    for m in methods:  # warm-up: compile (or load the cache) and design the filters
        decode_pdm(words, method=m)
        decode_pdm(words, method=m)
    ts = {m: [] for m in methods}
    for r in range(repeats):
        order = methods if r % 2 == 0 else methods[::-1]
        for m in order:
            t = time.perf_counter()
            decode_pdm(words, method=m)
            ts[m].append(time.perf_counter() - t)
    return {m: {"median_ms": 1e3 * float(np.median(v)), "min_ms": 1e3 * float(np.min(v)),
                "p90_ms": 1e3 * float(np.percentile(v, 90))} for m, v in ts.items()}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--threads", default="1,all", help="comma-separated numba thread counts ('all' = every core)")
    ap.add_argument("--out", default="benchmarks/results/pdm.json")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error("--repeats must be >= 1")

    words = random_measurement()
    methods = list(DECODE_METHODS)  # ("multistage", "fir511")
    max_threads = numba.config.NUMBA_NUM_THREADS
    counts = [max_threads if c.strip() == "all" else min(int(c), max_threads) for c in args.threads.split(",")]
    results = {"echomark_version": __version__, "python": sys.version.split()[0], "numba": numba.__version__,
               "machine": platform.machine(), "cpu_count": os.cpu_count(), "repeats": args.repeats,
               "pdm_words": int(words.size), "n_channels": 32, "pcm_samples": -(-int(words.size) // 10),
               "runs": []}
    try:
        for n_threads in counts:
            numba.set_num_threads(n_threads)
            res = time_methods(words, methods, args.repeats)
            results["runs"].append({"threads": n_threads, "methods": res,
                                    "speedup": res["fir511"]["median_ms"] / res["multistage"]["median_ms"]})
    finally:
        numba.set_num_threads(max_threads)
    results["threading_layer"] = numba.threading_layer()

    print(f"echomark {__version__} PDM decode of {words.size} words (32 ch -> {results['pcm_samples']} samples), "
          f"median ms over {args.repeats} runs ({os.cpu_count()} CPUs, numba {results['threading_layer']})")
    print(f"{'threads':>8}{'multistage ms':>16}{'fir511 ms':>12}{'speed-up':>10}")
    for run in results["runs"]:
        ms, ref = run["methods"]["multistage"]["median_ms"], run["methods"]["fir511"]["median_ms"]
        print(f"{run['threads']:>8d}{ms:16.2f}{ref:12.2f}{run['speedup']:9.1f}x")
    write_results(args.out, results)


if __name__ == "__main__":
    main()
