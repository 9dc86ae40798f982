"""Landmarks in recordings: ``detect`` (files and logs) and ``demo`` (a simulated room)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ..errors import EchomarkError
from ._common import (
    _add_detector_rule_options, _add_sensor_options, _detector, _front_end_options, _geometry,
    _landmark_line, _load_one, _number, _png_path, _raise, _warn_damaged_log,
)


def _recordings(files, args, geometry):
    """``(name, load)`` for each recording: a file is one, an MCAP log with raw frames one per frame."""
    from functools import partial

    from ..ros2 import recordings_from_mcap

    for path in files:
        if not str(path).lower().endswith(".mcap"):
            yield str(path), partial(_load_one, path, args, geometry)
            continue
        frames = recordings_from_mcap(path, geometry=geometry, temperature_c=args.temperature_c,
                                      on_damage=_warn_damaged_log)
        while True:
            try:
                rec = next(frames)
            except StopIteration:
                break
            except EchomarkError as exc:  # a damaged log: report it like a bad file, go on with the next
                yield str(path), partial(_raise, exc)
                break
            yield rec.source, (lambda rec=rec: rec)


def cmd_detect(args) -> int:
    plot = _png_path(args, args.plot) if args.plot else None
    det = _detector(args, _front_end_options(args))
    geometry = _geometry(args)
    unsigned = det.orientation_target == "unsigned"
    failed = 0
    for k, (path, load) in enumerate(_recordings(args.files, args, geometry)):
        try:
            rec = load()
            res, found, _ = det.analyse(rec)
        except Exception as exc:  # one bad file must not stop a batch; say which and why, go on
            failed += 1
            msg = str(exc) if isinstance(exc, EchomarkError) else f"{path}: {type(exc).__name__}: {exc}"
            if isinstance(exc, EchomarkError) and getattr(exc, "source", None) is None:
                msg = f"{path}: {msg}"
            print(f"echomark: error: {msg}", file=sys.stderr)
            if args.json:
                print(json.dumps({"recording": str(path), "error": msg, "landmarks": []}))
            continue
        if not res.health.ok:
            print(f"echomark: warning: {path}: {res.health.describe()}", file=sys.stderr)
        if args.json:
            print(json.dumps({"recording": str(path), "n_candidates": len(res.echoes),
                              "landmarks": [lm.to_dict() for lm in found]}))
        else:
            print(f"{path}: {len(found)} landmark(s) among {len(res.echoes)} echo candidates")
            for lm in found:
                print("  " + _landmark_line(lm, unsigned))
        if plot is not None:
            from ..plotting import plot_detections

            several = len(args.files) > 1 or str(args.files[0]).lower().endswith(".mcap")
            out = plot.with_name(f"{plot.stem}_{k:03d}{plot.suffix}") if several else plot
            coch = res.cochleogram(range_m=found[0].range_m, azimuth_deg=found[0].azimuth_deg,
                                   elevation_deg=found[0].elevation_deg) if found else None
            plot_detections(res, found, out, cochleogram=coch, title=f"{Path(path).name}: {len(found)} landmark(s)",
                            unsigned_orientation=unsigned)
            if not args.json:
                print(f"  wrote {out}")
    return 2 if failed else 0


def cmd_demo(args) -> int:
    from ..demo import plot_demo, run_demo

    out = _png_path(args, args.out)
    det = _detector(args)
    d = run_demo(args.seed, detector=det, scene=args.scene)
    scene = d.scene
    unsigned = det.orientation_target == "unsigned"
    rerun = f"--seed {d.seed}" + (" --scene robot" if args.scene == "robot" else "")
    print(f"echomark demo ({args.scene} scene, seed {d.seed}; rerun with {rerun}): a {scene.room_m[0]:.1f} x "
          f"{scene.room_m[1]:.1f} x {scene.room_m[2]:.1f} m room, {len(scene.clutter)} clutter objects, "
          f"{scene.temperature_c:.1f} C")
    for i, t in enumerate(d.true_landmarks):
        print(("truth:    " if i == 0 else "          ") + f" {t['class_name']:>5} {t['radius_mm']:5.0f} mm  range "
              f"{t['range_m']:5.2f} m  azimuth {t['azimuth_deg']:+z6.1f} deg  elevation {t['elevation_deg']:+z5.1f} deg  "
              f"orientation {t['orientation_deg']:+z5.1f} deg")
    if not d.landmarks:
        print("detected:  nothing")
    for i, lm in enumerate(d.landmarks):
        print(("detected: " if i == 0 else "          ") + _landmark_line(lm, unsigned))
    print(f"verdict:   {d.verdict}; {len(d.result.echoes)} echo candidates, detector {d.ms_per_measurement:.0f} ms "
          "per measurement")
    plot_demo(d, out, unsigned_orientation=unsigned)
    print(f"wrote {out}")
    return 0


def add_parsers(command, sub) -> None:
    """Add this module's commands: ``command(name, help, func)`` makes a subparser (``sub``
    for a group of its own)."""
    dt = command("detect", "landmarks (class, size, range, bearing, orientation, confidence) in recordings", cmd_detect)
    dt.add_argument("files", nargs="+", help="recordings: .bin (vendor PDM), .h5 (echomark), .npy/.npz, or an .mcap "
                    "log with raw frames (`echomark stream --raw`: every frame)")
    dt.add_argument("--model", help="a run folder or a bundle with classify/ and orient/ (unset: the bundled models)")
    dt.add_argument("--orient-model", help="a separate orientation run for a classify --model")
    dt.add_argument("--min-confidence", type=_number(0.0, 1.0), default=0.5, help="below it a detection is marked low confidence")
    _add_detector_rule_options(dt)
    _add_sensor_options(dt, grid_default=None)
    dt.add_argument("--keep-ghosts", action="store_true",
                    help="keep detections that are a landmark's image in the floor, marked (unset: dropped)")
    dt.add_argument("--sensor-height-m", type=_number(0.01, 20.0),
                    help="the array centre's height above the floor: anything below the floor is a ghost")
    dt.add_argument("--sensor-pitch-deg", type=_number(-60.0, 60.0), default=0.0,
                    help="the sensor's pitch against the floor (up positive; default 0, level): the floor test's frame")
    dt.add_argument("--sensor-roll-deg", type=_number(-60.0, 60.0), default=0.0,
                    help="the sensor's roll against the floor (left side up positive; default 0)")
    dt.add_argument("--json", action="store_true", help="one JSON line per recording with a list 'landmarks'")
    dt.add_argument("--plot", help="figure (PNG) of the energyscape with detections; one per file if several")
    dm = command("demo", "simulate a cluttered room with a random landmark, detect it, print truth beside "
                         "detection, save a figure", cmd_demo)
    dm.add_argument("--seed", type=_number(0, 2**32 - 1, whole=True), help="scene seed (unset: a random one, printed)")
    dm.add_argument("--out", default="echomark-demo.png", help="figure path")
    dm.add_argument("--scene", choices=["paper", "robot"], default="paper",
                    help="paper: one dish in front of the sensor at its height (the paper's set-up); robot: 1-4 dishes "
                         "at any bearing, height and range, as a robot meets them")
    dm.add_argument("--model", help="a bundle name (robot, the default; paper) or a model folder")
    dm.add_argument("--min-confidence", type=_number(0.0, 1.0), default=0.5, help="below it a detection is marked low confidence")
    _add_detector_rule_options(dm)
