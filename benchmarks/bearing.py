"""Direction accuracy of the front end: isolated point echoes, and pairs of equal echoes at one
range a set angle apart (issue 12: isolated <= 0.3 deg rms, 15-deg pairs <= 1 deg).

    python benchmarks/bearing.py [--cases 40] [--separation-deg 15] [--out benchmarks/results/bearing.json]

Point reflectors (``point_reflector_recording``, white noise at 1e-3 full scale) at random
bearings within +/-60 deg (and, for 3D front ends, elevations within +/-30 deg) and ranges
1-4 m; for pairs, the second reflector ``--separation-deg`` away in azimuth at the same range.
A target's error is the angle to the nearest of the four strongest candidates; a pair whose two
targets share one candidate is "merged" (the lobes did not separate). Errors are reported over
all pairs and over the pairs within +/-30 deg of the axis, where the aperture is widest.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from _results import write_results

from echomark import __version__
from echomark.dsp.grids import separation_deg
from echomark.dsp.clean import CleanConfig
from echomark.dsp.refine import JointConfig, RefineConfig
from echomark.frontend import FrontEnd
from echomark.simulate.points import PointReflector, point_reflector_recording

FRONT_ENDS = {
    "2D fan 1 deg": dict(),
    "2D fan, refined": dict(refine=RefineConfig()),
    "3D sector 4 deg, refined": dict(grid="sector:70:40:4", refine=RefineConfig()),
    "3D sector 2.5 deg": dict(grid="sector:70:40:2.5"),
    # the robot bundle's front end: a coarser sector, refined, and CLEAN for echoes hidden by stronger ones
    "3D sector 5 deg, refined, CLEAN": dict(grid="sector:70:40:5", refine=RefineConfig(), clean=CleanConfig()),
    # echoes that share a refinement window fitted together, merged lobes dropped (joint_directions)
    "2D fan, refined, CLEAN, joint": dict(refine=RefineConfig(joint=JointConfig()), clean=CleanConfig()),
    "3D sector 5 deg, CLEAN, joint": dict(grid="sector:70:40:5", refine=RefineConfig(joint=JointConfig()),
                                          clean=CleanConfig()),
}


def rms(x) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if len(x) else float("nan")


def measure(fe: FrontEnd, cases: int, separation_deg_: float, seed: int) -> dict:
    three = fe.directions.kind == "3d"
    rng = np.random.default_rng(seed)
    iso, pair, pair_axis, merged = [], [], [], 0
    for i in range(cases):
        az, r = rng.uniform(-60, 60), rng.uniform(1, 4)
        el = rng.uniform(-30, 30) if three else 0.0
        e = fe.process(point_reflector_recording([PointReflector(r, az, el)], noise_rms=1e-3, seed=i)).echoes
        iso.append(separation_deg(e[0].azimuth_deg, e[0].elevation_deg, az, el))
        az2 = az + separation_deg_ if az + separation_deg_ <= 60 else az - separation_deg_
        es = fe.process(point_reflector_recording([PointReflector(r, az, el), PointReflector(r, az2, el)],
                                                  noise_rms=1e-3, seed=i)).echoes[:4]
        nearest = [min(range(len(es)), key=lambda k: separation_deg(es[k].azimuth_deg, es[k].elevation_deg, a, el))
                   for a in (az, az2)]
        merged += nearest[0] == nearest[1]
        errs = [separation_deg(es[k].azimuth_deg, es[k].elevation_deg, a, el) for k, a in zip(nearest, (az, az2))]
        pair += errs
        if max(abs(az), abs(az2)) <= 30:
            pair_axis += errs
    return dict(isolated_rms_deg=rms(iso), isolated_max_deg=float(max(iso)), pair_rms_deg=rms(pair),
                pair_rms_within_30_deg=rms(pair_axis), pairs_within_30_deg=len(pair_axis) // 2,
                merged_pairs=merged, cases=cases)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", type=int, default=40)
    ap.add_argument("--separation-deg", type=float, default=15.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "bearing.json"))
    args = ap.parse_args(argv)
    rows = {name: measure(FrontEnd(**kw), args.cases, args.separation_deg, args.seed) for name, kw in FRONT_ENDS.items()}
    print(f"echomark {__version__}: {args.cases} isolated echoes and {args.cases} pairs {args.separation_deg:g} deg "
          "apart per front end (deg)")
    print(f"{'front end':<34}{'isolated rms':>14}{'max':>7}{'pairs rms':>11}{'|az|<=30':>10}{'merged':>8}")
    for name, r in rows.items():
        print(f"{name:<34}{r['isolated_rms_deg']:>14.2f}{r['isolated_max_deg']:>7.2f}{r['pair_rms_deg']:>11.2f}"
              f"{r['pair_rms_within_30_deg']:>10.2f}{r['merged_pairs']:>5}/{r['cases']}")
    write_results(args.out, dict(echomark_version=__version__, separation_deg=args.separation_deg, front_ends=rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
