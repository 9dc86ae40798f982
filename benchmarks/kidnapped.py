"""The kidnapped robot on rendered measurements: global localisation with the real detector.

    python benchmarks/kidnapped.py [--paths figure8,loop,corridor] [--seeds 0] [--starts 6] [--cache DIR]
                                   [--out benchmarks/results/kidnapped.json]

For each path and seed, every pose of the 89 m drive is rendered and read by the bundled
detector (as ``echomark localize --demo`` does; cached in ``--cache`` by path, seed, length,
model and sensor height, ~2-5 min a drive on two cores: clear it after changing the detector), then the robot is dropped at ``--starts`` points along it with no idea where it is
(``Relocalizer``). Per start: whether it claimed a pose, the pose's error, the measurements, and
the measurements whose detections show >= 2 mapped dishes (placed from the true pose within
0.3 m of them; false detections and floor ghosts show none), before the claim. The same drives run against
other buildings' maps (two of loop seed 5, figure8 seed 6, corridor seed 7: those of other paths) must never
claim a pose. The issue's target: within 0.3 m after at most
10 measurements that see >= 2 landmarks.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from _results import write_results

from echomark import Detector, __version__
from echomark.localize import LocalizerConfig, OdometryModel, place_landmarks, robot_path
from echomark.localize.measurements import Detection, default_confusion, distances_to_landmarks
from echomark.localize.paths import DEMO_SENSOR_HEIGHT_M
from echomark.localize.relocalize import Relocalizer
from echomark.localize.rendered import rendered_detections
from echomark.schema import CLASS_NAMES


COLUMNS = 13  # pose, range, bearing, covariance (4), class, confidence, |turn|, elevation, its sigma, ghost


def _save(path: Path, dets) -> None:
    nan = lambda v: np.nan if v is None else v  # noqa: E731
    rows = [(i, d.range_m, d.bearing_rad, *np.asarray(d.covariance).ravel(), CLASS_NAMES.index(d.class_name),
             d.confidence, nan(d.turn_deg), nan(d.elevation_rad), nan(d.elevation_sigma_rad), float(d.ghost))
            for i, ds in enumerate(dets) for d in ds]
    np.savez(path, rows=np.array(rows, float).reshape(-1, COLUMNS), n=len(dets))


def _load(path: Path):
    with np.load(path, allow_pickle=False) as z:
        rows, n = z["rows"], int(z["n"])
    if rows.shape[1] != COLUMNS:
        raise SystemExit(f"{path}: a cache of an older benchmark ({rows.shape[1]} columns); delete it")
    dets = [[] for _ in range(n)]
    value = lambda v: None if np.isnan(v) else float(v)  # noqa: E731
    for r in rows:
        dets[int(r[0])].append(Detection(float(r[1]), float(r[2]), r[3:7].reshape(2, 2), CLASS_NAMES[int(r[7])],
                                         float(r[8]), value(r[9]), value(r[10]), value(r[11]), bool(r[12])))
    return dets


def n_dishes(truth) -> int:
    """Ten dishes, or fewer on a drive too short for them (place_landmarks puts at most one per metre)."""
    from echomark.localize.run import MIN_SPACING_M

    return max(1, min(10, int(truth.distance_m[-1] / MIN_SPACING_M + 0.05)))


def drive_detections(path: str, seed: int, cache: Path | None, detector, length_m: float = 89.0, model: str = "paper"):
    truth = robot_path(path, length_m=length_m)
    world = place_landmarks(truth, n_dishes(truth), seed=seed)
    f = None if cache is None else cache / f"{path}-{seed}-{length_m:g}m{'' if model == 'paper' else '-' + model}-h{DEMO_SENSOR_HEIGHT_M:g}-ghosts.npz"
    if f is not None and f.exists():
        return truth, world, _load(f)
    t0 = time.perf_counter()
    dets, _ = rendered_detections(truth, world, detector, seed=seed, progress=False)
    print(f"  rendered {path} seed {seed}: {len(truth)} poses in {time.perf_counter() - t0:.0f} s", flush=True)
    if f is not None:
        f.parent.mkdir(parents=True, exist_ok=True)
        _save(f, dets)
    return truth, world, dets


def dishes_seen(world, pose, dets, tolerance_m: float = 0.3) -> int:
    """How many mapped dishes a measurement's direct detections show (each placed from the true
    pose within ``tolerance_m`` of one): a false detection or a floor ghost sees no landmark."""
    seen = set()
    for d in dets:
        if d.ghost:
            continue
        dist = distances_to_landmarks(world, pose, d)
        if dist.min() <= tolerance_m:
            seen.add(int(np.argmin(dist)))
    return len(seen)


def kidnap(truth, world, dets, inc, start, class_mix: float = 0.0):
    # class_mix: the confusion assumed, blended toward uniform (the rendered detector's real
    # confusion is far broader than the default model's neighbours-only one)
    conf = (1 - class_mix) * default_confusion() + class_mix * np.full((10, 10), 0.1)
    rl = Relocalizer(world, confusion=conf, config=LocalizerConfig(sensor_height_m=DEMO_SENSOR_HEIGHT_M))
    seen2 = 0  # measurements that showed >= 2 mapped dishes (the count)
    for i in range(start, len(truth)):
        seen2 += dishes_seen(world, (truth.x[i], truth.y[i], truth.yaw[i]), dets[i]) >= 2
        pose = rl.step(None if i == start else inc[i - 1], dets[i])
        if pose is not None:
            err = float(np.hypot(pose[0] - truth.x[i], pose[1] - truth.y[i]))
            yaw = float(np.rad2deg(abs((pose[2] - truth.yaw[i] + np.pi) % (2 * np.pi) - np.pi)))
            return dict(claimed=True, error_m=err, yaw_error_deg=yaw, measurements=i - start + 1,
                        measurements_seeing_2=seen2, metres=float(truth.distance_m[i] - truth.distance_m[start]))
    return dict(claimed=False, measurements=len(truth) - start, measurements_seeing_2=seen2)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--paths", default="figure8,loop,corridor")
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--starts", type=int, default=6, help="kidnappings per drive, spread along it")
    ap.add_argument("--cache", default=None, help="folder for the rendered drives' detections")
    ap.add_argument("--length-m", type=float, default=89.0)
    ap.add_argument("--class-mix", type=float, default=0.0,
                    help="blend the assumed confusion toward uniform (0: the default model; 0.5: half uniform)")
    ap.add_argument("--model", default="robot", help="detector models: a bundle name (robot, the default; paper) or a folder")
    ap.add_argument("--out", default="benchmarks/results/kidnapped.json")
    args = ap.parse_args(argv)
    # the robot knows its sensor's height; the floor ghosts are the localiser's floor-path measurements
    det = Detector(args.model, sensor_height_m=DEMO_SENSOR_HEIGHT_M, ghosts="keep")
    cache = Path(args.cache) if args.cache else None
    rows = []
    print(f"{'path':9s} {'seed':>4s} {'start':>5s} {'claimed':>7s} {'error m':>8s} {'meas.':>6s} {'>=2 dishes':>10s} "
          f"{'metres':>7s}")
    drives = {}
    for path in args.paths.split(","):
        for seed in (int(s) for s in args.seeds.split(",")):
            truth, world, dets = drive_detections(path, seed, cache, det, args.length_m, args.model)
            drives[(path, seed)] = (truth, dets)
            inc = OdometryModel().increments(truth, seed=seed + 1)
            for k in range(args.starts):
                start = int((k + 0.25) / args.starts * len(truth) * 0.8)
                r = dict(path=path, seed=seed, start=start, **kidnap(truth, world, dets, inc, start, args.class_mix))
                rows.append(r)
                print(f"{path:9s} {seed:4d} {start:5d} {'yes' if r['claimed'] else 'no':>7s} "
                      f"{r.get('error_m', float('nan')):8.3f} {r['measurements']:6d} {r['measurements_seeing_2']:10d} "
                      f"{r.get('metres', float('nan')):7.1f}", flush=True)
    # against other buildings' maps (other paths': a map of the same path with another seed puts
    # its dishes at the same places, +/- 0.1 m, and is the same building relabelled): never a claim
    false_claims = false_tries = 0
    others = [(p, place_landmarks(t, n_dishes(t), seed=s))
              for p, s in (("loop", 5), ("figure8", 6), ("corridor", 7)) for t in [robot_path(p, length_m=args.length_m)]]
    for (path, seed), (truth, dets) in drives.items():
        inc = OdometryModel().increments(truth, seed=seed + 1)
        for k in range(args.starts):
            start = int((k + 0.25) / args.starts * len(truth) * 0.8)
            for other_path, other in others:
                if other_path != path:
                    false_tries += 1
                    false_claims += kidnap(truth, other, dets, inc, start, args.class_mix)["claimed"]
    claimed = [r for r in rows if r["claimed"]]
    within = [r for r in claimed if r["error_m"] <= 0.3]
    target = [r for r in within if r["measurements_seeing_2"] <= 10]
    summary = dict(kidnappings=len(rows), claimed=len(claimed), within_0_3_m=len(within),
                   within_0_3_m_after_at_most_10_seeing_2=len(target), false_claims_other_map=false_claims,
                   tries_other_map=false_tries,
                   median_error_m=float(np.median([r["error_m"] for r in claimed])) if claimed else None,
                   median_measurements_seeing_2=float(np.median([r["measurements_seeing_2"] for r in claimed]))
                   if claimed else None)
    print(f"\n{summary}")
    write_results(args.out, dict(version=__version__, model=args.model, class_mix=args.class_mix, rows=rows,
                                 summary=summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
