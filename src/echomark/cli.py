"""The ``echomark`` command line."""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

import numpy as np

from ._version import __version__
from .errors import EchomarkError, InputError


def _parse_call_hz(text: str) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--call-hz wants F_START:F_END in Hz (e.g. 80000:25000), got {text!r}") from None
    return a, b


def _add_input(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", help="recording: .bin (vendor PDM), .h5 (echomark), .npy/.npz (channels x samples)")
    p.add_argument("--fs-hz", type=float, help="sample rate of .npy/.npz input (e.g. 450000)")
    p.add_argument("--layout", default=None, help="ertis-v3d1 (default) or a layout CSV")
    p.add_argument("--call-hz", type=_parse_call_hz, help="sweep F_START:F_END in Hz (default 80000:25000)")
    p.add_argument("--call-ms", type=float, help="sweep duration in ms (default 2.5)")
    p.add_argument("--call-shape", choices=["hyperbolic", "linear"], help="sweep shape (default hyperbolic)")
    p.add_argument("--call-file", help="a measured call (.npy, .npz or .wav) instead of a sweep")
    p.add_argument("--temperature-c", type=float, help="air temperature (sets the speed of sound; default 20)")
    p.add_argument("--grid", default="2d:181", help="2d:N azimuth fan (default 2d:181) or 3d:N hemisphere")
    p.add_argument("--range-window-m", default="0.5:5", help="ranges imaged, MIN:MAX in metres (default 0.5:5)")
    p.add_argument("--exclude-bad-channels", action="store_true", help="leave dead/clipped channels out of beamforming")


def _load(args):
    from .sensor.call import DEFAULT_CALL, Call, load_call
    from .sensor.geometry import load_layout
    from .sensor.recording import load_recording

    geometry = load_layout(args.layout) if args.layout else None
    rec = load_recording(args.recording, fs_hz=args.fs_hz, geometry=geometry, temperature_c=args.temperature_c)
    call = None
    if args.call_file:
        call = load_call(args.call_file, fs_hz=rec.fs_hz)
        if abs(call.fs_hz - rec.fs_hz) > 1e-6 * rec.fs_hz:
            raise InputError(f"call file is sampled at {call.fs_hz} Hz, the recording at {rec.fs_hz} Hz",
                             source=args.call_file)
    elif args.call_hz or args.call_ms or args.call_shape:
        f0, f1 = args.call_hz or (DEFAULT_CALL["f_start_hz"], DEFAULT_CALL["f_end_hz"])
        call = Call.sweep(f_start_hz=f0, f_end_hz=f1, duration_s=(args.call_ms or 2.5) * 1e-3, fs_hz=rec.fs_hz,
                          shape=args.call_shape or "hyperbolic", taper_fraction=DEFAULT_CALL["taper_fraction"])
    if call is not None:
        from .sensor.recording import Recording

        rec = Recording(rec.signals, rec.fs_hz, rec.geometry, call, rec.temperature_c, rec.provenance, rec.source)
    return rec


def _frontend(args, rec):
    from .frontend import FrontEnd

    try:
        lo, hi = (float(v) for v in args.range_window_m.split(":"))
    except ValueError:
        raise InputError(f"--range-window-m wants MIN:MAX in metres, got {args.range_window_m!r}") from None
    return FrontEnd.for_recording(rec, grid=args.grid, range_min_m=lo, range_max_m=hi,
                                  exclude_bad_channels=args.exclude_bad_channels)


def _process(args):
    rec = _load(args)
    result = _frontend(args, rec).process(rec)
    if not result.health.ok:
        action = "excluded from beamforming" if result.excluded_channels else "used (pass --exclude-bad-channels)"
        print(f"echomark: warning: {rec.source}: {result.health.describe()}; {action}", file=sys.stderr)
    return rec, result


def cmd_echoes(args) -> int:
    rec, result = _process(args)
    if args.json:
        out = {"recording": rec.source, "fs_hz": rec.fs_hz, "n_samples": rec.n_samples, **result.to_dict()}
        print(json.dumps(out))
        return 0
    print(f"{rec.source}: {len(result.echoes)} echo candidates ({result.directions.kind}, "
          f"{len(result.directions)} directions, {result.range_m[0]:.2f}-{result.range_m[-1]:.2f} m)")
    print(f"{'#':>3} {'range_m':>8} {'azimuth':>8} {'elevation':>9} {'strength':>10} {'snr_db':>7}")
    for i, e in enumerate(result.echoes):
        print(f"{i:>3} {e.range_m:8.3f} {e.azimuth_deg:8.1f} {e.elevation_deg:9.1f} {e.strength:10.3g} {e.snr_db:7.1f}")
    return 0


def cmd_image(args) -> int:
    from .plotting import plot_energyscape

    _, result = _process(args)
    plot_energyscape(result, args.out)
    print(f"wrote {args.out}")
    return 0


def cmd_cochleogram(args) -> int:
    _, result = _process(args)
    coch = result.cochleogram(range_m=args.range_m_echo, azimuth_deg=args.azimuth_deg, elevation_deg=args.elevation_deg)
    out = Path(args.out)
    if out.suffix.lower() == ".npy":
        np.save(out, coch)
    elif out.suffix.lower() == ".png":
        from .plotting import plot_cochleogram

        plot_cochleogram(coch, out, title=f"{args.range_m_echo:.2f} m, {args.azimuth_deg:.1f} deg",
                         centre_frequencies_hz=result.frontend.gammatone_bank.centre_frequencies_hz)
    else:
        raise InputError(f"unknown output type {out.suffix!r}", "use .png or .npy", str(out))
    print(f"wrote {out} ({coch.shape[0]} x {coch.shape[1]})")
    return 0


def cmd_example(args) -> int:
    from .sensor.pdm import pcm_to_pdm, write_pdm_file
    from .sensor.recording import save_recording
    from .simulate.points import PointReflector, point_reflector_recording

    reflectors = [PointReflector(1.20, -30.0, 0.0, 0.02), PointReflector(2.00, 10.0, 0.0, 0.01),
                  PointReflector(3.10, 35.0, 0.0, 0.006)]
    rec = point_reflector_recording(reflectors, noise_rms=0.005, seed=args.seed)
    out = Path(args.out)
    ext = out.suffix.lower()
    if ext == ".h5":
        save_recording(out, rec)
    elif ext == ".bin":
        write_pdm_file(out, pcm_to_pdm(rec.signals))
    elif ext == ".npy":
        np.save(out, rec.signals)
    else:
        raise InputError(f"unknown output type {ext!r}", "use .h5, .bin or .npy", str(out))
    print(f"wrote {out}: point reflectors at")
    for r in reflectors:
        print(f"  range {r.range_m:.3f} m, azimuth {r.azimuth_deg:+.1f} deg, elevation {r.elevation_deg:+.1f} deg")
    return 0


def _parse_freq_khz(text: str) -> np.ndarray:
    try:
        a, b, c = (float(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--freq-khz wants START:STOP:STEP in kHz (e.g. 20:80:1), got {text!r}") from None
    if c <= 0 or b < a or a <= 0:
        raise argparse.ArgumentTypeError(f"--freq-khz {text!r}: need 0 < START <= STOP and STEP > 0")
    return np.arange(a, b + 0.5 * c, c) * 1e3


def cmd_ts(args) -> int:
    from .simulate.landmarks import Dish
    from .simulate.po import Scatterer, backscatter_far_field
    from .simulate.sphere import rigid_sphere_backscatter
    from .simulate.surfaces import Surface, sphere

    freqs = args.freq_khz
    element = args.element_mm * 1e-3
    extra = {}
    if args.dish_radius_mm is not None:
        dish = Dish(radius_m=args.dish_radius_mm * 1e-3, cut=args.cut, backplate=None if args.no_backplate else "disk")
        scat = dish.scatterer(element_m=element)
        orders = 3 if args.orders is None else args.orders
        obj = {"kind": "dish", **dish.to_dict()}
    elif args.sphere_radius_mm is not None:
        a = args.sphere_radius_mm * 1e-3
        if a <= 0:
            raise InputError(f"sphere radius must be positive, got {args.sphere_radius_mm} mm")
        lam = 343.0 / freqs.max()
        n_theta = max(60, int(np.ceil(np.pi * a / (lam / 12))))
        scat = Scatterer.from_surface(sphere(a, n_theta=n_theta, n_phi=2 * n_theta))
        orders = 1 if args.orders is None else args.orders
        obj = {"kind": "sphere", "radius_m": a}
        from .sensor.call import speed_of_sound

        ka = 2 * np.pi * freqs / speed_of_sound(args.temperature_c) * a
        extra["exact_ts_db"] = (20 * np.log10(np.abs(rigid_sphere_backscatter(ka, a)))).tolist()
    else:
        surf = Surface.load(args.mesh, scale=1e-3 if args.mesh_units == "mm" else 1.0)
        orders = 1 if args.orders is None else args.orders
        scat = Scatterer.from_surface(surf, cavity_parts=(0,) if orders > 1 else (), ray_cast=surf.n_elements <= 20000)
        obj = {"kind": "mesh", "file": str(args.mesh), "n_triangles": int(surf.n_elements)}
    a = np.deg2rad(args.incidence_deg)
    f = backscatter_far_field(scat, freqs, [np.cos(a), np.sin(a), 0.0], orders=orders,
                              temperature_c=args.temperature_c)
    ts = 20 * np.log10(np.maximum(np.abs(f), 1e-30))
    out = {"freq_hz": freqs.tolist(), "ts_db": ts.tolist(), "incidence_deg": args.incidence_deg, "orders": orders,
           "object": obj, **extra}
    if args.json:
        print(json.dumps(out))
    else:
        print(f"target strength (dB re 1 m), {obj['kind']}, incidence {args.incidence_deg} deg, {orders} order(s)")
        for fr, t in zip(freqs, ts):
            print(f"{fr / 1e3:8.2f} kHz {t:8.2f} dB")
    return 0


def cmd_simulate(args) -> int:
    from .simulate.batch import simulate_dataset

    m = simulate_dataset(args.out, n_scenes=args.scenes, seed=args.seed, workers=args.workers, fmt=args.format,
                         empty_fraction=args.empty_fraction, progress=not args.quiet, scheduler=args.scheduler)
    n_empty = sum(1 for s in m["scenes"] if s["truth"]["class_index"] < 0)
    print(f"wrote {m['n_scenes']} scenes ({n_empty} empty) and manifest.json to {args.out}")
    return 0


def cmd_dish(args) -> int:
    from .simulate.landmarks import Dish

    backplate = None if args.no_backplate else ("square" if args.square_plate else "disk")
    dish = Dish(radius_m=args.radius_mm * 1e-3, cut=args.cut, backplate=backplate)
    surf = dish.surface(element_m=args.element_mm * 1e-3)
    out = Path(args.out)
    if out.suffix.lower() not in (".stl", ".obj", ".ply"):
        raise InputError(f"unknown mesh type {out.suffix!r}", "use .stl, .obj or .ply", str(out))
    surf.export(out)
    print(f"wrote {out}: dish R = {args.radius_mm} mm, cut {args.cut}, depth {dish.depth_m * 1e3:.1f} mm, opening "
          f"radius {dish.opening_radius_m * 1e3:.1f} mm, {surf.n_elements} triangles (millimetres)")
    return 0


def cmd_dataset_build(args) -> int:
    from .dataset import DatasetConfig, build_dataset, load_dataset

    cfg = DatasetConfig.from_file(args.config)
    out = build_dataset(cfg, args.out, workers=args.workers, progress=not args.quiet)
    d = load_dataset(out)
    n_lm = int((d["label"] < 10).sum())
    counts = " ".join(f"{n}={int((d['label'] == i).sum())}" for i, n in enumerate(d["class_names"]))
    print(f"wrote {out}: {len(d['label'])} cochleograms ({n_lm} landmark, {len(d['label']) - n_lm} empty) "
          f"from {cfg.n_scenes} scenes; {counts}; splits train/val/test = "
          f"{[int((d['split'] == k).sum()) for k in range(3)]}")
    return 0


def _int_triple(text: str) -> tuple:
    try:
        vals = tuple(int(v) for v in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != 3 or min(vals) < 1:
        raise argparse.ArgumentTypeError(f"expected three positive integers like 8,16,32, got {text!r}")
    return vals


def cmd_train(args) -> int:
    from .models.train import train

    r = train(args.data, args.task, args.out, epochs=args.epochs, patience=args.patience, lr=args.lr,
              batch_size=args.batch_size, seed=args.seed, precision=args.precision,
              time_limit_s=None if args.time_limit_min is None else 60 * args.time_limit_min,
              orientation=args.orientation, channels=args.channels, hidden=args.hidden,
              prior_correction=args.prior_correction, orientation_weight=args.orientation_weight,
              progress=not args.quiet)
    ran = (f"{r['epochs_this_call']} epoch(s) this call" if r["epochs_this_call"]
           else "no epoch left to run (raise --epochs to train on)")
    print(f"trained {args.task} in {args.out}: best epoch {r['best_epoch']} of {r['epochs_run']} "
          f"(stopped by {r['stopped_by']}; {ran}), validation loss {r['best_val_loss']:.4f}; "
          f"model.safetensors, config.json, model.onnx, log.csv")
    return 0


def cmd_calibrate(args) -> int:
    from .models.calibrate import recalibrate

    if args.split == 2:
        warnings.warn("fitting on the test split (2): reports on that split will be optimistic", stacklevel=1)
    r = recalibrate(args.model, args.data, prior_correction=args.prior_correction, split=args.split)
    dec = r["decision"]
    print(f"{args.model}/config.json: prior correction {'applied' if dec['applied'] else 'not applied'} "
          f"({args.prior_correction}; accuracy on split {args.split}: {100 * dec['validation_accuracy_plain']:.2f} % "
          f"plain argmax, {100 * dec['validation_accuracy_corrected']:.2f} % corrected), temperature "
          f"{r['temperature']:.3f} ({r['calibrated_on']['n']} cochleograms)")
    return 0


def cmd_evaluate(args) -> int:
    from .models.evaluate import evaluate

    rep = evaluate(args.model, args.data, args.out, split=args.split)
    parts = [f"{rep['n']} cochleograms"]
    if "accuracy" in rep:
        parts.append(f"accuracy {100 * rep['accuracy']:.1f} %")
        if rep["empty_accuracy"] is not None:
            parts.append(f"empty {100 * rep['empty_accuracy']:.1f} %")
    if rep.get("orientation_rmse_deg") is not None:
        parts.append(f"orientation RMSE {rep['orientation_rmse_deg']:.2f} deg")
    print(f"wrote {args.out}/report.json and report.md: " + ", ".join(parts))
    return 0


def cmd_baseline(args) -> int:
    from .models.svm import svm_baseline

    rep = svm_baseline(args.data, args.out, test_data=args.test_data or ())
    for r in [rep] + rep["other_tests"]:
        print(f"SVM baseline: accuracy {100 * r['accuracy']:.1f} % on {r['n_test']} test cochleograms of {r['data']}"
              + (f", empty {100 * r['empty_accuracy']:.1f} %" if r["empty_accuracy"] is not None else ""))
    return 0


def _detector(args):
    from .detect import Detector

    kw = {}
    if getattr(args, "grid", None):
        kw["grid"] = args.grid
    return Detector(args.model, orient_model=getattr(args, "orient_model", None),
                    min_confidence=args.min_confidence, **kw)


def _landmark_line(lm, unsigned: bool = False) -> str:
    o = "   -" if lm.orientation_deg is None else (f"|{lm.orientation_deg:4.1f}|" if unsigned else
                                                  f"{lm.orientation_deg:+5.1f}")
    flag = "  (low confidence)" if lm.low_confidence else ""
    return (f"{lm.class_name:>5} {lm.radius_mm:5.0f} mm  range {lm.range_m:5.2f} m  azimuth {lm.azimuth_deg:+6.1f} deg  "
            f"elevation {lm.elevation_deg:+5.1f} deg  orientation {o} deg  confidence {100 * lm.confidence:5.1f} %  "
            f"SNR {lm.snr_db:4.1f} dB{flag}")


def cmd_detect(args) -> int:
    from .sensor.recording import load_recording

    from .sensor.geometry import load_layout

    det = _detector(args)
    geometry = load_layout(args.layout) if args.layout else None
    failed = 0
    for k, path in enumerate(args.files):
        try:
            rec = load_recording(path, fs_hz=args.fs_hz, geometry=geometry, temperature_c=args.temperature_c)
            res, found, _ = det.analyse(rec)
        except Exception as exc:  # one bad file must not stop a batch; say which and why, go on
            failed += 1
            msg = str(exc) if isinstance(exc, EchomarkError) else f"{path}: {type(exc).__name__}: {exc}"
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
                print("  " + _landmark_line(lm, det.orientation_target == "unsigned"))
        if args.plot:
            from .plotting import plot_detections

            out = Path(args.plot)
            if len(args.files) > 1:
                out = out.with_name(f"{out.stem}_{k:03d}{out.suffix}")
            coch = res.cochleogram(range_m=found[0].range_m, azimuth_deg=found[0].azimuth_deg,
                                   elevation_deg=found[0].elevation_deg) if found else None
            plot_detections(res, found, out, cochleogram=coch, title=f"{Path(path).name}: {len(found)} landmark(s)",
                            unsigned_orientation=det.orientation_target == "unsigned")
            if not args.json:
                print(f"  wrote {out}")
    return 2 if failed else 0


def cmd_demo(args) -> int:
    from time import perf_counter

    from .plotting import plot_detections
    from .simulate.scene import SceneConfig, random_scene, render

    seed = args.seed if args.seed is not None else int(np.random.default_rng().integers(1 << 31))
    scene = random_scene(seed, config=SceneConfig())
    t = scene.truth
    print(f"echomark demo (seed {seed}; rerun with --seed {seed}): a {scene.room_m[0]:.1f} x {scene.room_m[1]:.1f} x "
          f"{scene.room_m[2]:.1f} m room, {len(scene.clutter)} clutter objects, {scene.temperature_c:.1f} C")
    rec = render(scene)
    det = _detector(args)
    det.analyse(rec)  # the first call builds the front end's plan for this temperature
    times = []
    for _ in range(5):  # the median of a few: one call on a busy machine says little
        t0 = perf_counter()
        res, found, _ = det.analyse(rec)
        times.append(perf_counter() - t0)
    ms = 1e3 * float(np.median(times))
    print(f"truth:     {t['class_name']:>5} {t['radius_mm']:5.0f} mm  range {t['range_m']:5.2f} m  azimuth "
          f"{t['azimuth_deg']:+6.1f} deg  elevation {t['elevation_deg']:+5.1f} deg  orientation "
          f"{t['orientation_deg']:+5.1f} deg")
    if not found:
        print("detected:  nothing")
    for i, lm in enumerate(found):
        print(("detected: " if i == 0 else "          ") + _landmark_line(lm, det.orientation_target == "unsigned"))
    from .dataset.build import DatasetConfig
    from .dsp.grids import same_place

    tol = DatasetConfig()  # the dataset's labelling rule decides what is "at the landmark"
    hit = [lm for lm in found if same_place(lm, t, range_m=tol.label_range_m, angle_deg=tol.label_angle_deg)]
    verdict = ("correct" if hit and hit[0].class_name == t["class_name"] else
               f"found at the right place but called {hit[0].class_name}" if hit else "missed")
    extra = len(found) - (1 if hit else 0)
    if extra:
        verdict += f", and {extra} other detection(s) elsewhere"
    print(f"verdict:   {verdict}; {len(res.echoes)} echo candidates, detector {ms:.0f} ms per measurement")
    coch = res.cochleogram(range_m=found[0].range_m, azimuth_deg=found[0].azimuth_deg,
                           elevation_deg=found[0].elevation_deg) if found else None
    plot_detections(res, found, args.out, truth=t, cochleogram=coch,
                    title=f"demo seed {seed}: truth {t['class_name']} at {t['range_m']:.2f} m",
                    unsigned_orientation=det.orientation_target == "unsigned")
    print(f"wrote {args.out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="echomark", description=__doc__)
    p.add_argument("--version", action="version", version=f"echomark {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    e = sub.add_parser("echoes", help="echo candidates of a recording, strongest first")
    _add_input(e)
    e.add_argument("--json", action="store_true", help="one JSON object with a list 'echoes'")
    e.set_defaults(func=cmd_echoes)

    i = sub.add_parser("image", help="the energyscape with the candidates marked, as PNG")
    _add_input(i)
    i.add_argument("--out", required=True, help="output PNG")
    i.set_defaults(func=cmd_image)

    c = sub.add_parser("cochleogram", help="cochleogram (40 x 106) of the echo at a range and direction")
    _add_input(c)
    c.add_argument("--range-m", dest="range_m_echo", type=float, required=True, help="echo range in metres")
    c.add_argument("--azimuth-deg", type=float, required=True)
    c.add_argument("--elevation-deg", type=float, default=0.0)
    c.add_argument("--out", required=True, help="output .png or .npy")
    c.set_defaults(func=cmd_cochleogram)

    t = sub.add_parser("ts", help="monostatic far-field target strength spectrum of a landmark (physical optics)")
    what = t.add_mutually_exclusive_group(required=True)
    what.add_argument("--dish-radius-mm", type=float, help="a dish landmark of this sphere radius")
    what.add_argument("--sphere-radius-mm", type=float, help="a rigid sphere (also prints the exact modal series)")
    what.add_argument("--mesh", help="any mesh file trimesh reads (STL, OBJ, PLY)")
    t.add_argument("--cut", type=float, default=0.66, help="dish cut factor (default 0.66)")
    t.add_argument("--no-backplate", action="store_true", help="the dish alone")
    t.add_argument("--mesh-units", choices=["mm", "m"], default="mm")
    t.add_argument("--freq-khz", type=_parse_freq_khz, required=True, help="START:STOP:STEP in kHz")
    t.add_argument("--incidence-deg", type=float, default=0.0, help="angle from the axis, about the vertical")
    t.add_argument("--orders", type=int, help="reflection orders (default 3 for dishes, 1 otherwise)")
    t.add_argument("--element-mm", type=float, default=1.5, help="mesh element size (default 1.5 mm)")
    t.add_argument("--temperature-c", type=float, default=20.0)
    t.add_argument("--json", action="store_true", help="JSON with lists freq_hz and ts_db")
    t.set_defaults(func=cmd_ts)

    m = sub.add_parser("simulate", help="simulate scenes (landmark on a tripod in a cluttered room) to files")
    m.add_argument("--scenes", type=int, required=True)
    m.add_argument("--out", required=True, help="output folder (an interrupted run resumes there)")
    m.add_argument("--seed", type=int, required=True)
    m.add_argument("--workers", type=int, default=1)
    m.add_argument("--format", choices=["h5", "bin"], default="h5", help="echomark HDF5 or vendor PDM .bin (+ .json)")
    m.add_argument("--empty-fraction", type=float, default=0.3, help="share of scenes with no landmark")
    m.add_argument("--quiet", action="store_true", help="no progress bar")
    m.add_argument("--scheduler", help="Dask scheduler address (or local:K) to simulate on a cluster, one shard per worker")
    m.set_defaults(func=cmd_simulate)

    d = sub.add_parser("dish", help="write a dish landmark as a mesh (STL/OBJ/PLY, millimetres) for printing")
    d.add_argument("--radius-mm", type=float, required=True, help="sphere radius (the paper's classes: 10..55)")
    d.add_argument("--cut", type=float, default=0.66)
    d.add_argument("--no-backplate", action="store_true")
    d.add_argument("--square-plate", action="store_true", help="a square backplate instead of a round one")
    d.add_argument("--element-mm", type=float, default=0.5, help="mesh resolution (default 0.5 mm)")
    d.add_argument("--out", required=True)
    d.set_defaults(func=cmd_dish)

    ds = sub.add_parser("dataset", help="datasets of labelled cochleograms")
    dsub = ds.add_subparsers(dest="dataset_command", required=True)
    b = dsub.add_parser("build", help="simulate scenes, run the front end, label and store every echo's cochleogram")
    b.add_argument("--config", required=True, help="paper, small, or a JSON file (see echomark/dataset/presets)")
    b.add_argument("--out", required=True, help="output .h5 (an interrupted build resumes)")
    b.add_argument("--workers", type=int, default=1)
    b.add_argument("--quiet", action="store_true")
    b.set_defaults(func=cmd_dataset_build)

    tr = sub.add_parser("train", help="train the paper's CNN on a dataset (needs the [train] extra: torch)")
    tr.add_argument("--data", required=True)
    tr.add_argument("--task", choices=["classify", "orient", "multitask"], required=True)
    tr.add_argument("--out", required=True, help="run folder (an interrupted run resumes from last.safetensors)")
    tr.add_argument("--epochs", type=int, default=100)
    tr.add_argument("--patience", type=int, default=20)
    tr.add_argument("--lr", type=float, default=1e-3)
    tr.add_argument("--batch-size", type=int, default=128)
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--precision", choices=["auto", "fp32", "bf16"], default="auto",
                    help="bf16 autocast where the CPU has native bfloat16 (auto), or force one")
    tr.add_argument("--time-limit-min", type=float, help="stop after the epoch that passes this many minutes")
    tr.add_argument("--orientation", choices=["signed", "unsigned"], default="signed",
                    help="regress the turn (signed, the paper's target) or its magnitude |turn|")
    tr.add_argument("--channels", type=_int_triple, default=(16, 32, 64),
                    help="widths of the three convolutional layers, e.g. 8,16,32 (default 16,32,64)")
    tr.add_argument("--hidden", type=int, default=128, help="width of the hidden fully connected layer")
    tr.add_argument("--orientation-weight", type=float, default=1.0,
                    help="multitask: weight of the orientation loss against the cross-entropy (default 1)")
    tr.add_argument("--prior-correction", choices=["auto", "on", "off"], default="auto",
                    help="undo the class weights at decision time: on, off (the paper's plain argmax), or auto "
                         "(if it raises the validation accuracy; default)")
    tr.add_argument("--quiet", action="store_true")
    tr.set_defaults(func=cmd_train)

    cb = sub.add_parser("calibrate", help="refit a classifier's decision rule (prior correction) and temperature "
                                          "on a dataset's validation split, into its config.json (ONNX only)")
    cb.add_argument("--data", required=True)
    cb.add_argument("--model", required=True, help="a classify or multitask run folder")
    cb.add_argument("--split", type=int, default=1, help="the split to fit on (default 1, validation)")
    cb.add_argument("--prior-correction", choices=["auto", "on", "off"], default="auto",
                    help="undo the class weights at decision time: on, off (the paper's plain argmax), or auto "
                         "(if it raises the accuracy on the split; default)")
    cb.set_defaults(func=cmd_calibrate)
    ev = sub.add_parser("evaluate", help="evaluate a trained model (ONNX) on a dataset split: report.json/md, figures")
    ev.add_argument("--data", required=True)
    ev.add_argument("--model", required=True, help="run folder from echomark train")
    ev.add_argument("--out", required=True)
    ev.add_argument("--split", type=int, default=2, help="0 train, 1 validation, 2 test (default)")
    ev.set_defaults(func=cmd_evaluate)

    bl = sub.add_parser("baseline", help="the prior-work SVM on spectral features, same splits (scikit-learn)")
    bl.add_argument("--data", required=True)
    bl.add_argument("--out", help="folder for baseline.json")
    bl.add_argument("--test-data", nargs="*", help="more datasets whose test split is scored (e.g. the OOD set)")
    bl.set_defaults(func=cmd_baseline)

    dt = sub.add_parser("detect", help="landmarks (class, size, range, bearing, orientation, confidence) in recordings")
    dt.add_argument("files", nargs="+", help="recordings: .bin (vendor PDM), .h5 (echomark), .npy/.npz")
    dt.add_argument("--model", help="a run folder or a bundle with classify/ and orient/ (default: bundled models)")
    dt.add_argument("--orient-model", help="a separate orientation run for a classify --model")
    dt.add_argument("--min-confidence", type=float, default=0.5, help="below it a detection is marked low confidence")
    dt.add_argument("--fs-hz", type=float, help="sample rate of .npy input (e.g. 450000)")
    dt.add_argument("--layout", default=None, help="ertis-v3d1 (default) or a layout CSV")
    dt.add_argument("--temperature-c", type=float, help="air temperature (speed of sound; default 20 or the file's)")
    dt.add_argument("--grid", default=None, help="2d:N (default 2d:181) or 3d:N")
    dt.add_argument("--json", action="store_true", help="one JSON line per recording with a list 'landmarks'")
    dt.add_argument("--plot", help="figure (PNG) of the energyscape with detections; one per file if several")
    dt.set_defaults(func=cmd_detect)

    dm = sub.add_parser("demo", help="simulate a cluttered room with a random landmark, detect it, print truth "
                        "beside detection, save a figure")
    dm.add_argument("--seed", type=int, help="scene seed (default: a random one, printed)")
    dm.add_argument("--out", default="echomark-demo.png", help="figure path (default echomark-demo.png)")
    dm.add_argument("--model", help="model folder (default: bundled models)")
    dm.add_argument("--min-confidence", type=float, default=0.5)
    dm.set_defaults(func=cmd_demo)

    x = sub.add_parser("example", help="write an example recording of point reflectors (.h5, .bin or .npy)")
    x.add_argument("out")
    x.add_argument("--seed", type=int, default=0)
    x.set_defaults(func=cmd_example)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("default")
            return args.func(args)
    except EchomarkError as exc:
        print(f"echomark: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
