"""The localiser's back ends: time per measurement and error, GTSAM iSAM2 (planar and 3D poses) against the EKF.

    python benchmarks/localize.py [--paths figure8,loop,corridor] [--seeds 0,1,2] [--out benchmarks/results/localize.json]

Each run is the 89 m demo drive at 0.5 m/s and 7.1 Hz (1,264 measurements) with the detector's
error model for the detections (``--measurements simulated``: no rendering, so the timing is the
back end's alone). The EKF, run in the same process on the same data, is the baseline of every
ratio. The detector's own time is measured by ``benchmarks/detect.py`` and ``stream.py``; their sum
is the real-time budget of issue 13 (40 ms on two cores).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys

import numpy as np
from _results import write_results

from echomark import __version__
from echomark.localize import run_localization

BACKENDS = ("ekf", "gtsam", "gtsam3d")  # the EKF first: every ratio's baseline


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--paths", default="figure8,loop,corridor")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--length-m", type=float, default=89.0)
    ap.add_argument("--out", default="benchmarks/results/localize.json")
    args = ap.parse_args(argv)
    rows = []
    print(f"{'path':9s} {'seed':>4s} {'backend':>7s} {'ms/meas':>8s} {'ratio':>6s} {'ATE m':>7s} {'odometry m':>10s} "
          f"{'assoc.':>6s} {'wrong':>5s}")
    for path in args.paths.split(","):
        for seed in (int(s) for s in args.seeds.split(",")):
            base = None
            for backend in BACKENDS:
                s = run_localization(path=path, length_m=args.length_m, seed=seed, backend=backend,
                                     progress=False).summary
                base = base or s["ms_per_measurement"]
                row = dict(path=path, seed=seed, backend=backend, ms_per_measurement=s["ms_per_measurement"],
                           ratio_to_ekf=s["ms_per_measurement"] / base, ate_m=s["ate_m"],
                           odometry_ate_m=s["odometry_ate_m"], associations=s["associations"],
                           wrong_associations=s["wrong_associations"], measurements=s["measurements"])
                rows.append(row)
                print(f"{path:9s} {seed:4d} {backend:>7s} {row['ms_per_measurement']:8.3f} {row['ratio_to_ekf']:6.2f} "
                      f"{row['ate_m']:7.3f} {row['odometry_ate_m']:10.2f} {row['associations']:6d} "
                      f"{row['wrong_associations']:5d}", flush=True)
    summary = {b: dict(median_ms_per_measurement=float(np.median([r["ms_per_measurement"] for r in rows
                                                                   if r["backend"] == b])),
                       median_ratio_to_ekf=float(np.median([r["ratio_to_ekf"] for r in rows if r["backend"] == b])),
                       max_ate_m=float(max(r["ate_m"] for r in rows if r["backend"] == b)),
                       wrong_associations=int(sum(r["wrong_associations"] for r in rows if r["backend"] == b)))
               for b in BACKENDS}
    print(f"\n{summary}")
    write_results(args.out, dict(version=__version__, machine=platform.machine(), cpus=os.cpu_count(), rows=rows,
                                 summary=summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
