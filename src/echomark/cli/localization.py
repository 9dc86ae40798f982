"""Localisation against a map of dishes: ``localize`` (a demo drive or recorded data) and ``place``."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..localize.paths import DEMO_SENSOR_HEIGHT_M
from ..sensor.call import AIR_TEMPERATURE_C
from ._common import (
    _add_detector_rule_options, _detector, _geometry, _height_range, _number, _output, _png_path,
    _warn_damaged_log,
)


#: the saved drives' clock: the demo's times from 0 s, shifted to a fixed date (2026-12-11 UTC)
DRIVE_EPOCH_S = 1_797_000_000.0


def _save_drive(args, truth, world):
    """What ``--save-drive DIR`` writes beside the measurements: the map, odometry and truth CSVs."""
    from ..localize import OdometryModel, dead_reckon, write_trajectory_csv

    out = Path(args.save_drive)
    out.mkdir(parents=True, exist_ok=True)
    world.to_json(out / "map.json")
    odo = dead_reckon(OdometryModel().increments(truth, seed=args.seed + 1), (truth.x[0], truth.y[0], truth.yaw[0]))
    t = DRIVE_EPOCH_S + truth.t_s
    write_trajectory_csv(out / "odometry.csv", t, np.stack([odo.x, odo.y, odo.yaw], 1))
    write_trajectory_csv(out / "truth.csv", t, np.stack([truth.x, truth.y, truth.yaw], 1))
    if args.drive_format == "mcap":
        from ..ros2 import McapLog
        from ..simulate.sigma_delta import clipped_pcm_to_pdm

        log = McapLog(out / "measurements.mcap", raw=True)

        def save(i, rec):
            log.write_raw(clipped_pcm_to_pdm(rec.signals)[0], index=i, stamp_s=DRIVE_EPOCH_S + rec.timestamp_s,
                          temperature_c=rec.temperature_c)
        return save, log.close
    from ..sensor.recording import save_recording

    (out / "measurements").mkdir(exist_ok=True)
    for old in (out / "measurements").glob("m[0-9][0-9][0-9][0-9][0-9].h5"):  # --force: no stale measurement mixes in
        old.unlink()

    def save(i, rec):
        save_recording(out / "measurements" / f"m{i:05d}.h5",
                       dataclasses.replace(rec, timestamp_s=DRIVE_EPOCH_S + rec.timestamp_s))
    return save, lambda: None


def _drive_recordings(path, geometry, temperature_c):
    """The recordings of ``--recordings``: an MCAP log with raw frames, or a folder of .h5 / .bin files."""
    from ..ros2 import recordings_from_mcap
    from ..sensor.recording import load_recording

    path = Path(path)
    if path.suffix.lower() == ".mcap":
        yield from recordings_from_mcap(path, geometry=geometry, temperature_c=temperature_c,
                                        on_damage=_warn_damaged_log)
        return
    if not path.is_dir():
        raise InputError("not a folder of recordings or an .mcap log", "give the folder `--save-drive` wrote "
                         "measurements into, or an MCAP log recorded with `echomark stream --raw`", str(path))
    files = sorted(p for p in path.iterdir() if p.suffix.lower() in (".h5", ".bin", ".npz", ".npy"))
    if not files:
        raise InputError("no recordings (.h5, .bin, .npz, .npy) in the folder", "point --recordings at them", str(path))
    for f in files:
        yield load_recording(f, geometry=geometry, temperature_c=temperature_c)


def _parse_pose(text: str):
    try:
        x, y, yaw = (float(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not X:Y:YAW_DEG (metres, metres, degrees)") from None
    if not all(np.isfinite((x, y, yaw))):
        raise argparse.ArgumentTypeError(f"{text!r} is not finite")
    return (x, y, float(np.deg2rad(yaw)))


def _print_localization(s, args, plot, detector_ms):
    for text in s.get("warnings", ()):  # inputs that leave the run odometry alone, or wrong
        print(f"echomark: warning: {text}", file=sys.stderr)
    if args.json:
        print(json.dumps(s))
        return
    print(f"{s['path']} {s['path_m']:.0f} m, {s['measurements']} measurements ({s['measurements_from']}), "
          f"{s['landmarks']} landmarks, back end {s['backend']}")
    if s["ate_m"] is not None:
        print(f"ATE {s['ate_m']:.3f} m ({s['ate_aligned_m']:.3f} aligned); odometry alone {s['odometry_ate_m']:.2f} m "
              f"({s['odometry_ate_aligned_m']:.2f} aligned)")
    else:
        print("no ground truth (--truth): no ATE")
    wrong = "?" if s["wrong_associations"] is None else s["wrong_associations"]
    print(f"{s['associations']} associations ({s['floor_associations']} by way of the floor) of {s['detections']} "
          f"detections, {wrong} wrong; "
          f"{s['ms_per_measurement']:.1f} ms per measurement (detector {detector_ms:.1f}, back end "
          f"{s['backend_ms_per_measurement']:.1f})")
    if plot is not None:
        print(f"wrote {plot}")
    if args.out:
        print(f"wrote {args.out}")


#: the demo's drive, unless its options say otherwise (None in the parser: given or not is known)
_DEMO_DEFAULTS = {"--path": "figure8", "--building": "hall", "--length-m": 89.0, "--speed-m-s": 0.5, "--rate-hz": 7.1,
                  "--landmarks": 10, "--seed": 0, "--measurements": "rendered"}


def _dest(option: str) -> str:
    """The namespace attribute of a long option (argparse's own rule: --speed-m-s -> speed_m_s)."""
    return option.lstrip("-").replace("-", "_")


def cmd_localize(args) -> int:
    from ..localize import (LandmarkMap, LocalizerConfig, localize_recorded, place_landmarks, plot_localization, read_trajectory_csv,
                           robot_path, run_localization, write_trajectory_csv)

    plot = _png_path(args, args.plot) if args.plot else None
    if args.out:
        _output(args, args.out)
    if args.save_drive:
        _output(args, args.save_drive, folder=True, files=("map.json", "odometry.csv", "truth.csv", "measurements",
                                                           "measurements.mcap"))
    walls = ()  # a building's partitions, for the floor plan
    if args.demo == bool(args.recordings):
        raise InputError("give either --demo or --recordings (with --map and --odometry)",
                         "`echomark localize --demo` simulates a drive; `--recordings DIR --map MAP --odometry CSV` "
                         "localises a recorded one")
    if args.demo:  # the recorded data's options would be ignored by the simulated drive: refuse them
        given = [opt for opt, value in (("--odometry", args.odometry), ("--truth", args.truth), ("--start", args.start),
                                        ("--layout", args.layout), ("--temperature-c", args.temperature_c))
                 if value is not None]
        if given:
            raise InputError(f"{', '.join(given)} describe{'s' if len(given) == 1 else ''} recorded data; the demo "
                             "simulates its drive, sensor (ertis-v3d1) and air itself",
                             f"drop {' and '.join(given)}, or localise recordings with --recordings")
        for opt, value in _DEMO_DEFAULTS.items():
            if getattr(args, _dest(opt)) is None:
                setattr(args, _dest(opt), value)
        args.drive_format = args.drive_format or "h5"
    else:  # and the demo's own options would be ignored by recorded data
        given = [opt for opt in ("--save-drive", "--drive-format", *_DEMO_DEFAULTS)
                 if getattr(args, _dest(opt)) is not None]
        if given:
            raise InputError(f"{', '.join(given)} set{'s' if len(given) == 1 else ''} up the demo's simulated drive; "
                             "recorded data has its own", f"drop {' and '.join(given)}")
    if args.recordings:
        if args.landmark_height_m is not None:
            raise InputError("--landmark-height-m places the demo's dishes; recorded data has its --map",
                             "drop --landmark-height-m")
        if not (args.map and args.odometry):
            raise InputError("--recordings needs --map MAP.json and --odometry ODOMETRY.csv",
                             "see docs/localize.md (recorded data)")
        world = LandmarkMap.from_json(args.map)
        odometry = read_trajectory_csv(args.odometry)
        truth = read_trajectory_csv(args.truth) if args.truth else None
        # the localiser takes the detector's floor ghosts as floor-path measurements of their dish
        # (LocalizerConfig.sensor_height_m); without the sensor's height it leaves them out
        det = _detector(args, ghosts="keep")
        r = localize_recorded(world, _drive_recordings(args.recordings, _geometry(args), args.temperature_c), odometry,
                              det, start=args.start, truth=truth, backend=args.backend, progress=not args.json,
                              config=LocalizerConfig(sensor_height_m=args.sensor_height_m))
        detector_ms = r.summary["detector_ms_per_measurement"]
        s = dict(r.summary, measurements_from=str(args.recordings), backend_ms_per_measurement=r.summary["ms_per_measurement"])
        s["ms_per_measurement"] = detector_ms + r.summary["ms_per_measurement"]
        t_out = r.t_s
    else:
        truth = robot_path(args.path, length_m=args.length_m, speed_m_s=args.speed_m_s, rate_hz=args.rate_hz)
        if args.map and args.landmark_height_m is not None:
            raise InputError("--landmark-height-m places the demo's dishes; a --map gives their heights itself",
                             "drop one of them")
        world = LandmarkMap.from_json(args.map) if args.map else place_landmarks(
            truth, args.landmarks, seed=args.seed, height_m=0.8 if args.landmark_height_m is None else args.landmark_height_m)
        from ..localize.run import check_graph_bounds

        check_graph_bounds(truth, world, args.backend)  # before rendering: a drive the graph cannot do is said now
        detections, detector_ms, sensor_height_m = None, 0.0, args.sensor_height_m
        if args.save_drive and args.measurements != "rendered":
            raise InputError("--save-drive saves rendered measurements", "drop --measurements simulated")
        if args.measurements == "rendered":
            from ..localize.rendered import rendered_detections

            save, finish = _save_drive(args, truth, world) if args.save_drive else (None, lambda: None)
            if args.sensor_height_m is not None and args.sensor_height_m != DEMO_SENSOR_HEIGHT_M:
                raise InputError(f"the demo's sensor is {DEMO_SENSOR_HEIGHT_M:g} m up, not {args.sensor_height_m:g}",
                                 "drop --sensor-height-m with --demo (it is for recorded data)")
            sensor_height_m = DEMO_SENSOR_HEIGHT_M  # the robot knows how high its sensor sits
            try:
                det = _detector(args, ghosts="keep", sensor_height_m=sensor_height_m)
                detections, detector_ms = rendered_detections(truth, world, det, seed=args.seed,
                                                              sensor_height_m=sensor_height_m, layout=args.building,
                                                              progress=not args.json, on_recording=save)
            finally:
                finish()
        r = run_localization(path=args.path, length_m=args.length_m, speed_m_s=args.speed_m_s, rate_hz=args.rate_hz,
                             seed=args.seed, backend=args.backend, detections=detections, world=world,
                             progress=not args.json, config=LocalizerConfig(sensor_height_m=sensor_height_m))
        s = dict(r.summary, building=args.building, measurements_from=args.measurements, detector_ms_per_measurement=detector_ms,
                 backend_ms_per_measurement=r.summary["ms_per_measurement"])
        s["ms_per_measurement"] = detector_ms + r.summary["ms_per_measurement"]
        t_out = DRIVE_EPOCH_S + truth.t_s
        if plot is not None and args.building == "rooms" and args.measurements == "rendered":
            from ..localize.rendered import building_scene, partition_segments

            walls = partition_segments(building_scene(truth, world, seed=args.seed, layout="rooms"))
    if args.out:
        from .._runs import atomic_path

        with atomic_path(args.out) as tmp:
            write_trajectory_csv(tmp, t_out, r.estimate)
    if plot is not None:
        from .._runs import atomic_path

        with atomic_path(plot) as tmp:
            plot_localization(r, tmp, walls=walls)
    _print_localization(s, args, plot, detector_ms)
    return 0


def cmd_place(args) -> int:
    from ..localize.placement import confusion_from_report, place, read_floor_plan

    out = _output(args, args.out)
    plan = read_floor_plan(args.plan)
    conf = confusion_from_report(args.confusion) if args.confusion else None
    world, p = place(plan, conf, together_m=args.together_m, seed=args.seed)
    from .._runs import atomic_path

    with atomic_path(out) as tmp:
        world.to_json(tmp)
    report = dict(p.to_dict(), map=str(out), landmarks=len(world),
                  confusion_from=str(args.confusion) if args.confusion else "default (90 % right, neighbours 5 mm apart)")
    if args.json:
        print(json.dumps(report))
    else:
        for lm, q in zip(world.landmarks, p.per_landmark):
            print(f"{lm.id:>8} {lm.class_name:>4}  at ({lm.position_m[0]:6.2f}, {lm.position_m[1]:6.2f}) m  "
                  f"P(taken for a dish seen with it) {100 * q:5.2f} %")
        print(f"{p.pairs_seen_together} pairs within {args.together_m:g} m; expected confusion {p.expected_confusion:.4f} "
              f"(the most exposed dish {100 * report['max_per_landmark']:.2f} %); wrote {out}")
    return 0


def add_parsers(command, sub) -> None:
    """Add this module's commands: ``command(name, help, func)`` makes a subparser (``sub``
    for a group of its own)."""
    lz = command("localize", "localise a robot against a map of dishes along a simulated path (odometry + "
                             "detections + a GTSAM or EKF back end), with ATE and RPE", cmd_localize)
    lz.add_argument("--demo", action="store_true", help="a simulated drive")
    lz.add_argument("--recordings", help="recorded data instead: a folder of timestamped .h5 measurements or an "
                    "MCAP log with raw frames (needs --map and --odometry)")
    lz.add_argument("--odometry", help="odometry CSV: timestamp_s,x_m,y_m,yaw_rad (docs/localize.md)")
    lz.add_argument("--truth", help="ground-truth CSV (map frame, same columns) to score a recorded run")
    lz.add_argument("--start", type=_parse_pose, metavar="X:Y:YAW_DEG",
                    help="the first measurement's pose in the map (unset: the odometry frame is the map frame)")
    lz.add_argument("--layout", default=None, help="microphone layout of the recordings (unset: ertis-v3d1)")
    lz.add_argument("--temperature-c", type=_number(*AIR_TEMPERATURE_C),
                    help="air temperature of the recordings (unset: each file's, else 20)")
    lz.add_argument("--sensor-height-m", type=_number(0.01, 20.0),
                    help="the array centre's height above the floor in the recordings: the detector flags the "
                         "dishes' floor echoes by geometry and the localiser takes them as floor paths (with --demo: "
                         f"the rendered height, {DEMO_SENSOR_HEIGHT_M:g} m)")
    lz.add_argument("--save-drive", metavar="DIR", help="with --demo: save the rendered measurements, map.json, "
                    "odometry.csv and truth.csv, to localise them again as recorded data")
    lz.add_argument("--drive-format", choices=["h5", "mcap"], default=None,
                    help="--save-drive's measurements: .h5 files (the default), or one MCAP log of raw PDM frames")
    lz.add_argument("--out", help="write the estimated trajectory as CSV (timestamp_s,x_m,y_m,yaw_rad)")
    lz.add_argument("--path", choices=["figure8", "loop", "corridor"], default=None,
                    help="with --demo: the path driven (default figure8)")
    lz.add_argument("--building", choices=["hall", "aisle", "rooms"], default=None,
                    help="with --demo: a hall around the path (the default); a warehouse aisle (shelf rows behind the dishes; "
                         "a straight path: --path corridor); or rooms (the hall cut by partitions with doorways "
                         "where the path passes: what is in another room is heard only through a doorway)")
    lz.add_argument("--length-m", type=_number(1.0, 1000.0), default=None,
                    help="with --demo: path length (default 89; at most 1000; the factor graphs take at most "
                         "5,000 measurements and 20 m without a dish in 5 m, the EKF any drive)")
    lz.add_argument("--speed-m-s", type=_number(0.01, 10.0), default=None, help="with --demo: driving speed (default 0.5)")
    lz.add_argument("--rate-hz", type=_number(0.1, 100.0), default=None,
                    help="with --demo: measurements per second (default 7.1)")
    lz.add_argument("--landmarks", type=_number(1, 200, whole=True), default=None,
                    help="with --demo: dishes placed along the path (default 10)")
    lz.add_argument("--landmark-height-m", type=_height_range, default=None,
                    help="the placed dishes' centre height: one value (default 0.8, the sensor 0.5 m up) or LOW:HIGH "
                         "to draw each dish's, e.g. 0.3:2.0")
    lz.add_argument("--map", help="a map JSON instead of the placed dishes (see docs/localize.md)")
    lz.add_argument("--seed", type=_number(0, 2**31 - 1, whole=True), default=None,
                    help="with --demo: path, map, odometry and noise seed (default 0)")
    lz.add_argument("--backend", choices=["gtsam", "gtsam3d", "ekf"], default="gtsam",
                    help="factor graph over planar poses (needs gtsam), over 3D poses and landmarks (gtsam3d), or EKF")
    lz.add_argument("--measurements", choices=["rendered", "simulated"], default=None,
                    help="with --demo: rendered (the default): every pose simulated and run through the detector; simulated: drawn from "
                         "the map with the detector's error model (seconds instead of minutes)")
    lz.add_argument("--model", default="robot",
                    help="detector models: a bundle name or folder (default: robot, the 3D models for dishes at any "
                         "bearing and height; paper for the paper's 2D ones)")
    lz.add_argument("--min-confidence", type=_number(0.0, 1.0), default=0.5, help="detections below it are not used")
    _add_detector_rule_options(lz)
    lz.add_argument("--json", action="store_true", help="one JSON object with the errors and counts")
    lz.add_argument("--plot", help="figure (PNG): floor plan, landmarks, truth, odometry, estimate")
    pl = command("place", "assign dish classes to a floor plan's mounts so that dishes seen together are not "
                          "confused (the classifier's confusion matrix)", cmd_place)
    pl.add_argument("--plan", required=True, help="floor plan JSON: landmarks with id, position_m, facing_deg")
    pl.add_argument("--out", required=True, help="the map JSON to write (classes assigned)")
    pl.add_argument("--confusion", help="an `echomark evaluate` report.json (unset: 90 %% right, the rest to the "
                    "neighbouring radii)")
    pl.add_argument("--together-m", type=_number(0.01, 1000.0), default=6.0,
                    help="mounts closer than this are seen together")
    pl.add_argument("--seed", type=_number(0, 2**31 - 1, whole=True), default=0, help="seed of the search")
    pl.add_argument("--json", action="store_true", help="one JSON object: classes, per-dish and expected confusion")
