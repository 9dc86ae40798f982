"""How the detector does on landmarks where a robot meets them: found / wrong class / missed and false
detections per measurement, per viewing condition (issue 12's table), and how many of the
landmarks the front end never proposed as an echo candidate ("not proposed": missed before any
classifier sees them).

    python benchmarks/conditions.py [--scenes 48] [--seed 7000] [--model DIR] [--grid G] [--refine] [--joint] [--clean]
                                    [--separate | --no-separate]
                                    [--sensor-height] [--min-plane-wave-fraction F]
                                    [--diffuse-min-confidence C] [--by-class] [--operating-points]
                                    [--only NAME] [--plot found.png] [--out benchmarks/results/conditions.json]

Each condition draws fresh scenes with ``random_scene`` and only the named fields of
``SceneConfig`` changed; the same seeds for every condition. Every landmark of every scene is
counted (a robot scene has up to four): "found" = a detection of the right class within the
labelling tolerance (0.10 m and 5 deg) of it; "wrong class" = a detection there with another
class; "missed" = no detection there (a dish the front end never proposed is missed too). False
detections are those near no landmark: per landmark scene, and per empty scene (``--empty``
of them per condition, the sensor anywhere in the same rooms). Detections flagged as floor
ghosts are dropped by the detector, as a robot gets them. ``--plot`` draws "found" against the
landmarks' bearing, elevation and range; ``--by-class`` prints, per true class, where the misses
were lost (not proposed, called empty, or called a dish and dropped as a ghost).
``--operating-points`` prints found and false detections against the confidence a robot would
demand (``Detector(min_confidence=...)``; the table above counts every detection, low-confidence
ones too): a found landmark counts at a threshold when its detection's confidence reaches it, a
false detection likewise.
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
from echomark.simulate.scene import ROBOT_SCENE, truth_landmarks

_BIG_ROOMS = dict(room_x_m=(7.0, 11.0), room_y_m=(6.0, 9.0))
CONDITIONS = {
    "paper geometry": {},
    "bearing +/-45 deg": dict(bearing_deg=(-45.0, 45.0)),
    "elevation +/-12 deg": dict(elevation_deg=(-12.0, 12.0)),
    "range 3.0-4.5 m": dict(range_m=(3.0, 4.5), **_BIG_ROOMS),
    "all of these, 0-38 degC, 10-95 % RH": dict(bearing_deg=(-45.0, 45.0), elevation_deg=(-12.0, 12.0),
                                                range_m=(0.5, 4.5), temperature_c=(0.0, 38.0),
                                                humidity_pct=(10.0, 95.0), **_BIG_ROOMS),
    # the target: bearing +/-60, elevation +/-30, 0.5-5 m, 0-40 degC (rooms tall enough for it)
    "target: +/-60 az, +/-30 el, 0.5-5 m, 0-40 degC": dict(bearing_deg=(-60.0, 60.0), elevation_deg=(-30.0, 30.0),
                                                            range_m=(0.5, 5.0), temperature_c=(0.0, 40.0),
                                                            room_z_m=(3.0, 4.5), **_BIG_ROOMS),
    "robot scenes (1-4 dishes, poles, walls, floor)": dict(ROBOT_SCENE),
}


def truth_index(det: Detector, truth: dict) -> int:
    return det.class_names.index(truth["class_name"])


def _tell_height(det: Detector, scene) -> None:
    """What a robot knows of its sensor: its height above the floor and (an IMU's) attitude."""
    det.sensor_height_m = float(scene.sensor_position_m[2])
    det.sensor_pitch_deg, det.sensor_roll_deg = float(scene.sensor_pitch_deg), float(scene.sensor_roll_deg)


def run_condition(det: Detector, config: SceneConfig, seeds, empty_seeds=(), *, tell_height: bool = False) -> dict:
    found = wrong = missed = false = false_empty = 0
    per_landmark, false_confidences, false_empty_confidences = [], [], []
    for seed in seeds:
        scene = random_scene(int(seed), config=config)
        if tell_height:  # a robot knows how high its sensor sits: the floor ghosts' geometry then fits
            _tell_height(det, scene)
        truths = truth_landmarks(scene.truth)
        _, detections, extra = det.analyse(render(scene))
        used = set()
        for t in truths:
            at = [i for i, lm in enumerate(detections) if i not in used and same_place(lm, t)]
            outcome, errors = "missed", {}
            if at:
                right = [i for i in at if detections[i].class_name == t["class_name"]]
                k = right[0] if right else at[0]
                used.add(k)
                outcome = "found" if right else "wrong"
                lm = detections[k]
                # the reported rim-plane position against the dish's, along range and the two angles
                errors = dict(range_error_m=float(np.linalg.norm(lm.position_m)) - t["range_m"],
                              azimuth_error_deg=float((lm.azimuth_deg - t["azimuth_deg"] + 180) % 360 - 180),
                              elevation_error_deg=lm.elevation_deg - t["elevation_deg"], snr_db=lm.snr_db,
                              confidence=lm.confidence)
            found += outcome == "found"
            wrong += outcome == "wrong"
            missed += outcome == "missed"
            # whether the front end proposed a candidate there at all (else no classifier could find it)
            near = [i for i, e in enumerate(extra["echoes"]) if same_place(e, t)]
            proposed = bool(near)
            if outcome == "missed" and near:
                # what the classifier said there: its best candidate for the true class
                prob = extra["probabilities"]
                k = max(near, key=lambda i: prob[i, truth_index(det, t)])
                errors = dict(called=det.class_names[int(prob[k].argmax())], p_true=float(prob[k, truth_index(det, t)]),
                              p_empty=float(prob[k, -1]), snr_db=float(extra["echoes"][k].snr_db))
            per_landmark.append(dict(seed=int(seed), outcome=outcome, proposed=proposed, class_name=t["class_name"],
                                     range_m=t["range_m"], azimuth_deg=t["azimuth_deg"],
                                     elevation_deg=t["elevation_deg"], **errors))
        # a second detection of a landmark already found is a duplicate, not a new landmark: it
        # is counted false only when it is near no landmark
        stray = [lm.confidence for i, lm in enumerate(detections)
                 if i not in used and not any(same_place(lm, t) for t in truths)]
        false += len(stray)
        false_confidences.extend(stray)
    for seed in empty_seeds:
        scene = random_scene(int(seed), empty=True, config=config)
        if tell_height:
            _tell_height(det, scene)
        stray = [lm.confidence for lm in det.detect(render(scene))]
        false_empty += len(stray)
        false_empty_confidences.extend(stray)
    n = max(len(per_landmark), 1)
    unproposed = sum(1 for p in per_landmark if not p["proposed"])
    return dict(scenes=len(seeds), landmarks=len(per_landmark), found=found / n, wrong_class=wrong / n,
                missed=missed / n, not_proposed=unproposed / n, false_per_measurement=false / max(len(seeds), 1),
                errors=error_summary(per_landmark), by_class=by_class(per_landmark),
                empty_scenes=len(empty_seeds), false_per_empty_measurement=false_empty / max(len(empty_seeds), 1),
                operating_points=operating_points(per_landmark, false_confidences, false_empty_confidences,
                                                  len(seeds), len(empty_seeds)),
                per_landmark=per_landmark, false_confidences=false_confidences,
                false_empty_confidences=false_empty_confidences)


#: the confidences ``--operating-points`` reports (0: every detection, as the main table)
THRESHOLDS = (0.0, 0.5, 0.7, 0.9, 0.95, 0.99)


def operating_points(per_landmark: list, false_conf: list, false_empty_conf: list, n_scenes: int, n_empty: int) -> list:
    """Found (right class), wrong class (a detection at the landmark naming another class) and
    false detections per measurement if only detections of at least each of :data:`THRESHOLDS`
    confidence were kept."""
    n = max(len(per_landmark), 1)
    out = []
    for th in THRESHOLDS:
        out.append(dict(min_confidence=th,
                        found=sum(p["outcome"] == "found" and p["confidence"] >= th for p in per_landmark) / n,
                        wrong_class=sum(p["outcome"] == "wrong" and p["confidence"] >= th for p in per_landmark) / n,
                        false_per_measurement=sum(c >= th for c in false_conf) / max(n_scenes, 1),
                        false_per_empty_measurement=sum(c >= th for c in false_empty_conf) / max(n_empty, 1)))
    return out


def by_class(per_landmark: list) -> dict:
    """Per true class: found, wrong class, and the misses split by where they were lost: not
    proposed by the front end, called empty at the best candidate, or called a dish there but
    dropped (flagged as a floor ghost or a late echo, set aside as diffuse by the detector's
    ``min_plane_wave_fraction``, or the duplicate of a more confident detection beside it)."""
    out: dict = {}
    for p in per_landmark:
        row = out.setdefault(p["class_name"], dict(n=0, found=0, wrong=0, called_empty=0, dropped=0, not_proposed=0))
        row["n"] += 1
        if p["outcome"] in ("found", "wrong"):
            row[p["outcome"]] += 1
        elif not p["proposed"]:
            row["not_proposed"] += 1
        else:
            row["called_empty" if p["called"] == "empty" else "dropped"] += 1
    return dict(sorted(out.items(), key=lambda kv: float(kv[0][1:]) if kv[0][1:].replace(".", "").isdigit() else 1e9))


def error_summary(per_landmark: list) -> dict:
    """Robust one-sigma (1.4826 x the median absolute deviation) and rms of the found landmarks'
    range, azimuth and elevation errors: what a landmark's covariance should say."""
    found = [p for p in per_landmark if p["outcome"] == "found"]
    out = dict(n=len(found))
    for key in ("range_error_m", "azimuth_error_deg", "elevation_error_deg"):
        v = np.array([p[key] for p in found])
        out[key] = dict(median=float(np.median(v)), robust_sigma=float(1.4826 * np.median(np.abs(v - np.median(v)))),
                        rms=float(np.sqrt(np.mean(v**2)))) if v.size else None
    return out


def plot_found(rows: dict, path: str) -> None:
    """Found (right class) against bearing, elevation and range, per condition with >= 40 landmarks."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8), sharey=True)
    for name, r in rows.items():
        marks = r["per_landmark"]
        if len(marks) < 40:
            continue
        for ax, key, edges in zip(axes, ("azimuth_deg", "elevation_deg", "range_m"),
                                  (np.arange(-70, 71, 20), np.arange(-40, 41, 10), np.arange(0.5, 5.01, 0.75))):
            v = np.array([m[key] for m in marks])
            ok = np.array([m["outcome"] == "found" for m in marks])
            centre, frac = [], []
            for a, b in zip(edges[:-1], edges[1:]):
                sel = (v >= a) & (v < b)
                if sel.sum() >= 5:
                    centre.append((a + b) / 2)
                    frac.append(100 * ok[sel].mean())
            ax.plot(centre, frac, "o-", label=name)
            ax.set_xlabel({"azimuth_deg": "bearing (deg)", "elevation_deg": "elevation (deg)", "range_m": "range (m)"}[key])
    axes[0].set_ylabel("found with the right class (%)")
    axes[0].set_ylim(0, 102)
    axes[-1].legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=48, help="landmark scenes per condition")
    ap.add_argument("--empty", type=int, default=None, help="empty scenes per condition (default: scenes / 4)")
    ap.add_argument("--seed", type=int, default=7000, help="first scene seed (fresh: not a training seed)")
    ap.add_argument("--model", default=None, help="model folder (default: the bundled models)")
    ap.add_argument("--grid", default=None, help="front-end grid (default: the one the model was trained with)")
    ap.add_argument("--refine", action="store_true", help="refine every echo's direction (RefineConfig())")
    ap.add_argument("--joint", action="store_true",
                    help="refine echoes that share a window together (RefineConfig(joint=JointConfig()))")
    ap.add_argument("--clean", action="store_true", help="also look for echoes hidden by stronger ones (CleanConfig())")
    ap.add_argument("--separate", action=argparse.BooleanOptionalAction, default=None,
                    help="subtract the strongest echoes from the channels and look again (SeparateConfig()); "
                         "default: as the model's data was made")
    ap.add_argument("--sensor-height", action="store_true",
                    help="tell the detector each scene's sensor height and attitude (a robot knows them): floor ghosts by geometry")
    ap.add_argument("--only", action="append", default=None, help="run only conditions starting with this")
    ap.add_argument("--min-plane-wave-fraction", type=float, default=None,
                    help="set aside detections one plane wave explains less of (unset: the model's; 0: keep all)")
    ap.add_argument("--diffuse-min-confidence", type=float, default=None,
                    help="keep diffuse detections at least this confident (unset: the model's)")
    ap.add_argument("--by-class", action="store_true", help="also print where each true class's misses are")
    ap.add_argument("--operating-points", action="store_true",
                    help="also print found / false against the confidence demanded of a detection")
    ap.add_argument("--plot", default=None, help="draw found vs bearing, elevation and range to this PNG")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "conditions.json"))
    args = ap.parse_args(argv)
    kw = {}
    if args.grid:
        kw["grid"] = args.grid
    if args.refine:
        from echomark.dsp.refine import RefineConfig

        kw["refine"] = RefineConfig()
    if args.joint:
        from echomark.dsp.refine import JointConfig, RefineConfig

        kw["refine"] = RefineConfig(joint=JointConfig())
    if args.clean:
        from echomark.dsp.clean import CleanConfig

        kw["clean"] = CleanConfig()
    if args.separate is not None:
        from echomark.dsp.separate import SeparateConfig

        kw["separate"] = SeparateConfig() if args.separate else None
    det = Detector(args.model, min_plane_wave_fraction=args.min_plane_wave_fraction,
                   diffuse_min_confidence=args.diffuse_min_confidence, **kw)
    seeds = np.arange(args.seed, args.seed + args.scenes)
    n_empty = args.scenes // 4 if args.empty is None else args.empty
    empty_seeds = np.arange(args.seed + 100000, args.seed + 100000 + n_empty)
    chosen = {k: v for k, v in CONDITIONS.items() if not args.only or any(k.startswith(o) for o in args.only)}
    rows, t0 = {}, time.perf_counter()
    for name, overrides in chosen.items():
        rows[name] = run_condition(det, dataclasses.replace(SceneConfig(), **overrides), seeds, empty_seeds,
                                   tell_height=args.sensor_height)
    print(f"echomark {__version__}, model {args.model or 'bundled'}, grid {det._front_end_kwargs.get('grid', '2d:181')}"
          f"{', refined' if args.refine else ''}{', joint fit' if args.joint else ''}{', sensor height told' if args.sensor_height else ''}"
          f", min plane-wave fraction {det.min_plane_wave_fraction:g} ("
          f"{'none kept' if det.diffuse_min_confidence is None else f'diffuse kept from confidence {det.diffuse_min_confidence:g}'}"
          f"); {args.scenes} landmark + {n_empty} empty scenes per condition "
          f"(seeds {seeds[0]}-{seeds[-1]}), {time.perf_counter() - t0:.0f} s")
    print(f"{'condition':<50}{'landmarks':>10}{'found':>7}{'wrong':>7}{'missed':>7}{'unprop.':>8}{'false/meas.':>12}{'false/empty':>12}"
          f"{'range sd':>10}{'az sd':>7}{'el sd':>7}")
    for name, r in rows.items():
        e = r["errors"]
        sd = (f"{1e3 * e['range_error_m']['robust_sigma']:>8.0f}mm{e['azimuth_error_deg']['robust_sigma']:>6.2f}d"
              f"{e['elevation_error_deg']['robust_sigma']:>6.2f}d") if e["n"] else ""
        print(f"{name:<50}{r['landmarks']:>10}{100 * r['found']:>6.0f}%{100 * r['wrong_class']:>6.0f}%"
              f"{100 * r['missed']:>6.0f}%{100 * r['not_proposed']:>7.0f}%{r['false_per_measurement']:>12.2f}{r['false_per_empty_measurement']:>12.2f}{sd}")
    if args.by_class:
        print("\nper true class (%): found / wrong class / called empty / dropped as a ghost / not proposed")
        names = list(next(iter(rows.values()))["by_class"]) if rows else []
        print(f"{'condition':<22}" + "".join(f"{c:>20}" for c in names))
        for name, r in rows.items():
            cells = []
            for c in names:
                b = r["by_class"].get(c)
                cells.append(f"{'-':>20}" if not b else "{:>20}".format("/".join(
                    f"{100 * b[k] / b['n']:.0f}" for k in ("found", "wrong", "called_empty", "dropped", "not_proposed"))))
            print(f"{name[:21]:<22}" + "".join(cells))
    if args.operating_points:
        print("\nfound % / false per landmark measurement / false per empty measurement, keeping detections of at least "
              "this confidence")
        print(f"{'condition':<22}" + "".join(f"{th:>17g}" for th in THRESHOLDS))
        for name, r in rows.items():
            print(f"{name[:21]:<22}" + "".join(f"{100 * o['found']:>7.0f}/{o['false_per_measurement']:.2f}/"
                                                f"{o['false_per_empty_measurement']:.2f}" for o in r["operating_points"]))
    if args.plot:
        plot_found(rows, args.plot)
    write_results(args.out, dict(echomark_version=__version__, model=args.model or "bundled",
                                 sensor_height_told=args.sensor_height,
                                 min_plane_wave_fraction=det.min_plane_wave_fraction,
                                 diffuse_min_confidence=det.diffuse_min_confidence, front_end=
                                 {k: str(v) for k, v in det._front_end_kwargs.items()}, seeds=[int(seeds[0]), int(seeds[-1])],
                                 conditions={k: dict(v, overrides={a: (list(b) if isinstance(b, tuple) else b)
                                                                   for a, b in CONDITIONS[k].items()})
                                             for k, v in rows.items()}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
