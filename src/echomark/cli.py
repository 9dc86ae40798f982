"""The ``echomark`` command line: a thin layer over the library (each command parses its
options, calls one library function and prints what it returned).

Bad input ends with one line ``echomark: error: FILE: what is wrong (how to fix it)`` and exit
status 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import warnings
from pathlib import Path

import numpy as np

from ._version import __version__
from .errors import EchomarkError, InputError
from .schema import FS_RANGE_HZ
from .localize.paths import DEMO_SENSOR_HEIGHT_M
from .sensor.call import AIR_TEMPERATURE_C, CALL_MS_RANGE


class _Help(argparse.RawDescriptionHelpFormatter):
    """Shows an option's default beside its help (when it has one), keeps descriptions as written."""

    def _get_help_string(self, action):
        text = action.help or ""
        default = action.default
        if default in (None, False, argparse.SUPPRESS) or "%(default)" in text or not action.option_strings:
            return text
        shown = ":".join(f"{v:g}" for v in default) if isinstance(default, tuple) and all(
            isinstance(v, float) for v in default) else ",".join(map(str, default)) if isinstance(default, tuple) else default
        return f"{text} (default: {shown})"


class _Parser(argparse.ArgumentParser):
    """argparse with the project's error format: one line ``echomark: error: ...`` and exit 2."""

    def error(self, message):
        print(f"echomark: error: {message} (see `{self.prog} --help`)", file=sys.stderr)
        raise SystemExit(2)


def _height_range(text: str):
    """``--landmark-height-m``: one height (m) or ``LOW:HIGH``."""
    parts = text.split(":")
    try:
        values = [float(v) for v in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a height in metres or LOW:HIGH (e.g. 0.8 or 0.3:2.0)") from None
    if len(values) > 2 or not all(np.isfinite(v) and 0.05 <= v <= 20 for v in values) or values != sorted(values):
        raise argparse.ArgumentTypeError(f"{text!r}: give one height or LOW:HIGH within 0.05..20 m, LOW <= HIGH")
    return values[0] if len(values) == 1 else tuple(values)


def _number(lo: float, hi: float, *, whole: bool = False, what: str = "a number"):
    """An argparse type: a finite number (a whole one if ``whole``) within [lo, hi]."""
    def parse(text: str):
        try:
            v = float(text)
        except ValueError:
            v = float("nan")
        if not np.isfinite(v) or not lo <= v <= hi or (whole and not v.is_integer()):
            kind = "a whole number" if whole else what
            bound = lambda b: f"{int(b)}" if float(b).is_integer() and abs(b) < 1e15 else f"{b:g}"  # noqa: E731 (2097152, not 2.09715e+06)
            raise argparse.ArgumentTypeError(f"{text!r} is not {kind} within {bound(lo)}..{bound(hi)}")
        return int(v) if whole else v
    return parse


def _grid(text: str) -> str:
    from .dsp.grids import parse_grid

    try:
        parse_grid(text)
    except EchomarkError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def _is_loopback_host(host: str) -> bool:
    """Whether ``host`` is this machine: a loopback IP literal, or ``localhost`` resolving only to
    loopback addresses. Any other name is refused, whatever it resolves to now: DNS can point a name
    at 127.0.0.1 for this check and elsewhere for Dask's own lookup later (rebinding)."""
    import ipaddress
    import socket

    host = host.strip("[]")
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        pass
    if host.lower() != "localhost":
        return False
    try:
        addresses = {info[4][0] for info in socket.getaddrinfo(host, None)}
    except OSError:
        return False
    return bool(addresses) and all(ipaddress.ip_address(a.split("%")[0]).is_loopback for a in addresses)


def _scheduler(text: str) -> str:
    if text.startswith("local:"):
        _number(1, 256, whole=True)(text[6:])
    elif not text or ":" not in text:
        raise argparse.ArgumentTypeError(f"{text!r} is not local:K or a scheduler address HOST:PORT")
    return text


def _check_scheduler(args) -> None:
    """Dask exchanges pickles with its scheduler and workers: whoever answers at the address can
    run code here. Only this machine's scheduler is used unless the user says otherwise."""
    s = args.scheduler
    if s is None or s.startswith("local:"):
        return
    host = s.split("://", 1)[-1].rsplit(":", 1)[0].split("/", 1)[0]
    if not _is_loopback_host(host) and not args.allow_remote_scheduler:
        raise InputError(f"the scheduler {s!r} is not on this machine, and Dask exchanges pickled code with it",
                         "use a scheduler you control and pass --allow-remote-scheduler, or local:K")


def _parse_call_hz(text: str) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--call-hz wants F_START:F_END in Hz (e.g. 80000:25000), got {text!r}") from None
    if not (np.isfinite(a) and np.isfinite(b) and a > 0 and b > 0):
        raise argparse.ArgumentTypeError(f"--call-hz {text!r}: both frequencies must be positive")
    return a, b


def _parse_range_window(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--range-window-m wants MIN:MAX in metres (e.g. 0.5:5), got {text!r}") from None
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 <= lo < hi <= 50):
        raise argparse.ArgumentTypeError(f"--range-window-m {text!r}: need 0 <= MIN < MAX <= 50")
    return lo, hi


def _add_sensor_options(p: argparse.ArgumentParser, *, grid_default: str | None = "2d:181") -> None:
    """What a recording needs besides its samples, and how the front end images it."""
    p.add_argument("--fs-hz", type=_number(*FS_RANGE_HZ), help="sample rate of .npy/.npz input (e.g. 450000)")
    p.add_argument("--layout", default=None, help="microphone layout: ertis-v3d1 (the default when unset) or a CSV")
    p.add_argument("--call-hz", type=_parse_call_hz, help="the call as a sweep F_START:F_END in Hz "
                   "(unset: the recording's own call, else the eRTIS 80000:25000)")
    p.add_argument("--call-ms", type=_number(*CALL_MS_RANGE), help="the sweep's duration in ms (unset: 2.5)")
    p.add_argument("--call-shape", choices=["hyperbolic", "linear"], help="the sweep's shape (unset: hyperbolic)")
    p.add_argument("--call-file", help="a measured call (.npy, .npz or .wav) instead of a sweep")
    p.add_argument("--temperature-c", type=_number(*AIR_TEMPERATURE_C),
                   help="air temperature in degC, which sets the speed of sound (unset: the file's, else 20)")
    p.add_argument("--grid", type=_grid, default=grid_default,
                   help="directions: 2d:N azimuth fan, 3d:N hemisphere or sector:AZ:EL:STEP"
                   + ("" if grid_default else " (unset: the model's training grid)"))
    p.add_argument("--refine", action="store_true",
                   help="refine every echo's direction on a 1-deg local grid (windowed steered power)")
    p.add_argument("--joint", action="store_true",
                   help="refine, fitting echoes that share a window together and dropping merged lobes "
                        "(resolves close pairs; echomark.dsp.refine.joint_directions)")
    p.add_argument("--separate", action=argparse.BooleanOptionalAction, default=None,
                   help="subtract the strongest echoes from the channels and look again for the ones they hid "
                        "(echomark.dsp.separate; several times the front end's cost; unset: as the model's data was made)")
    p.add_argument("--range-window-m", type=_parse_range_window, default=(0.5, 5.0), metavar="MIN:MAX",
                   help="ranges imaged, in metres")
    p.add_argument("--exclude-bad-channels", action="store_true",
                   help="leave dead and clipped channels out of beamforming (they are always reported)")


def _add_input(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", help="recording: .bin (vendor PDM), .h5 (echomark), .npy/.npz (channels x samples)")
    _add_sensor_options(p)


def _geometry(args):
    from .sensor.geometry import load_layout

    return load_layout(args.layout) if args.layout else None


def _load_one(path, args, geometry):
    """A recording with the call the options describe (the file's own when they describe none)."""
    from .sensor.call import call_from_options
    from .sensor.recording import load_recording

    rec = load_recording(path, fs_hz=args.fs_hz, geometry=geometry, temperature_c=args.temperature_c)
    call = call_from_options(fs_hz=rec.fs_hz, call_hz=args.call_hz, call_ms=args.call_ms, call_shape=args.call_shape,
                             call_file=args.call_file)
    if call is not None:
        rec = dataclasses.replace(rec, call=call)
    return rec


def _front_end_options(args) -> dict:
    lo, hi = args.range_window_m
    kw = dict(range_min_m=lo, range_max_m=hi, exclude_bad_channels=args.exclude_bad_channels)
    if args.grid:
        kw["grid"] = args.grid
    if args.refine or getattr(args, "joint", False):
        from .dsp.refine import JointConfig, RefineConfig

        kw["refine"] = RefineConfig(joint=JointConfig() if getattr(args, "joint", False) else None)
    if getattr(args, "separate", None) is not None:
        from .dsp.separate import SeparateConfig

        kw["separate"] = SeparateConfig() if args.separate else None
    return kw


def _process(args):
    from .frontend import FrontEnd

    rec = _load_one(args.recording, args, _geometry(args))
    result = FrontEnd.for_recording(rec, **_front_end_options(args)).process(rec)
    if not result.health.ok:
        action = "excluded from beamforming" if result.excluded_channels else "used (pass --exclude-bad-channels)"
        print(f"echomark: warning: {rec.source}: {result.health.describe()}; {action}", file=sys.stderr)
    return rec, result


def _writable(out, *, folder: bool = False) -> Path:
    """``out`` if it can be written: its folder (or, for a folder to create, its nearest existing
    ancestor) exists and is writable. Checked before any work is done."""
    import os

    out = Path(out)
    if folder and out.exists() and not out.is_dir():
        raise InputError("is a file, not a folder", "give a folder to write into; it is created if missing", str(out))
    parent = out if folder else out.parent
    while folder and not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if parent.exists() and not parent.is_dir():
        raise InputError("is a file, not a folder", "give a path inside a folder", str(parent))
    if not parent.exists():
        raise InputError("the folder to write into does not exist", "create it, or give another path", str(parent))
    if not os.access(parent, os.W_OK):
        raise InputError("cannot write into this folder (permission denied)", "give a writable path", str(parent))
    if not folder and out.is_dir():
        raise InputError("is a folder, not a file", "give a file name", str(out))
    return out


#: the options that name what a command writes (never taken for inputs)
_OUTPUT_DESTS = frozenset({"out", "plot", "mcap", "view_save", "save_drive", "pool_file"})


def _inputs(args) -> list[Path]:
    """Every existing file or folder named by the command's options and arguments, outputs aside."""
    found = []
    for dest, value in vars(args).items():
        if dest in _OUTPUT_DESTS or dest in ("func", "_outputs_claimed"):
            continue
        for v in value if isinstance(value, (list, tuple)) else (value,):
            if isinstance(v, (str, Path)) and v not in ("", "-"):
                v = str(v)
                names = (v, v[len("serial:"):]) if v.startswith("serial:") else (v,)  # a stream source's file
                for name in names:
                    try:
                        if Path(name).exists():
                            found.append(Path(name))
                    except (OSError, ValueError):  # a name the OS cannot even look up is no file of ours
                        pass
    return found


def _same_file(a: Path, b: Path) -> bool:
    import os

    try:
        return os.path.samefile(a, b) if a.exists() and b.exists() else a.resolve() == b.resolve()
    except OSError:
        return False


def _output(args, path, *, folder: bool = False, files: tuple = (), resumable: bool = False) -> Path:
    """The one rule for everything a command writes, checked before any work is done.

    The folder must exist and be writable; an output is never one of the command's inputs (even
    with ``--force``: writing it would destroy what is being read); an existing file, or for a
    ``folder`` one of the ``files`` it would write, is replaced only with ``--force``. A
    ``resumable`` output (a run folder, a dataset being built) is continued, not replaced.
    Writers put their files in place only when complete (``atomic_path``), or, for logs, keep
    them readable at every moment.
    """
    if str(path) == "-":
        raise InputError("'-' names no file here (an output is not written to standard output)",
                         "give a file name", "-")
    out = _writable(path, folder=folder)
    if not folder and out.exists() and not out.is_file():
        raise InputError("is not a regular file (a FIFO or a device)", "give the path of a file to write", str(out))
    written = [out / f for f in files] if folder else [out]
    for src in _inputs(args):
        if any(_same_file(o, src) for o in written):
            raise InputError("is also an input of this command: writing it would destroy what is read",
                             "give another output path", str(out))
    claimed = args.__dict__.setdefault("_outputs_claimed", [])  # the outputs already checked for this command
    for o in written:
        if any(_same_file(o, c) for c in claimed):
            raise InputError(f"{o} is given for two outputs of this command: one would overwrite the other",
                             "give each output its own path", str(out))
    claimed.extend(written)
    if resumable or getattr(args, "force", False):
        return out
    existing = [out / f for f in files if (out / f).exists()] if folder else [out] if out.exists() else []
    if existing:
        raise InputError(f"{'holds ' + existing[0].name + ', which ' if folder else ''}exists already "
                         "(nothing is overwritten)", ("pass --force to replace it, or " if hasattr(args, "force")
                                                      else "") + "give another path", str(out))
    return out


def _png_path(args, out) -> Path:
    """The path a PNG figure is written to (matplotlib adds .png to a name without a suffix)."""
    out = Path(out)
    if out.suffix == "":
        out = out.with_suffix(".png")
    elif out.suffix.lower() != ".png":
        raise InputError(f"figures are PNG, not {out.suffix!r}", "give a .png path", str(out))
    return _output(args, out)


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

    out = _png_path(args, args.out)
    _, result = _process(args)
    plot_energyscape(result, out)
    print(f"wrote {out}")
    return 0


def cmd_cochleogram(args) -> int:
    out = _output(args, args.out)
    if out.suffix.lower() not in (".npy", ".png"):
        raise InputError(f"unknown output type {out.suffix!r}", "use .png or .npy", str(out))
    _, result = _process(args)
    coch = result.cochleogram(range_m=args.range_m_echo, azimuth_deg=args.azimuth_deg, elevation_deg=args.elevation_deg)
    if out.suffix.lower() == ".npy":
        from ._runs import atomic_path

        with atomic_path(out) as tmp:
            np.save(tmp, coch)
    elif out.suffix.lower() == ".png":
        from .plotting import plot_cochleogram

        plot_cochleogram(coch, out, title=f"{args.range_m_echo:.2f} m, {args.azimuth_deg:.1f} deg",
                         centre_frequencies_hz=result.frontend.gammatone_bank.centre_frequencies_hz)
    else:
        raise InputError(f"unknown output type {out.suffix!r}", "use .png or .npy", str(out))
    print(f"wrote {out} ({coch.shape[0]} x {coch.shape[1]})")
    return 0


def cmd_example(args) -> int:
    from .sensor.pdm_file import write_pdm_file
    from .sensor.recording import save_recording
    from .simulate.points import PointReflector, point_reflector_recording
    from .simulate.sigma_delta import pcm_to_pdm

    reflectors = [PointReflector(1.20, -30.0, 0.0, 0.02), PointReflector(2.00, 10.0, 0.0, 0.01),
                  PointReflector(3.10, 35.0, 0.0, 0.006)]
    out = _output(args, args.out)
    ext = out.suffix.lower()
    if ext not in (".h5", ".bin", ".npy"):
        raise InputError(f"unknown output type {ext!r}", "use .h5, .bin or .npy", str(out))
    rec = point_reflector_recording(reflectors, noise_rms=0.005, seed=args.seed)
    from ._runs import atomic_path

    with atomic_path(out) as tmp:
        if ext == ".h5":
            save_recording(tmp, rec)
        elif ext == ".bin":
            write_pdm_file(tmp, pcm_to_pdm(rec.signals))
        else:
            np.save(tmp, rec.signals)
    print(f"wrote {out}: point reflectors at")
    for r in reflectors:
        print(f"  range {r.range_m:.3f} m, azimuth {r.azimuth_deg:+.1f} deg, elevation {r.elevation_deg:+.1f} deg")
    return 0


def _parse_freq_khz(text: str) -> np.ndarray:
    try:
        a, b, c = (float(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--freq-khz wants START:STOP:STEP in kHz (e.g. 20:80:1), got {text!r}") from None
    if not all(np.isfinite(v) for v in (a, b, c)) or c <= 0 or b < a or a <= 0 or b > 10000:
        raise argparse.ArgumentTypeError(f"--freq-khz {text!r}: need 0 < START <= STOP <= 10000 and STEP > 0")
    if (b - a) / c > 20000:
        raise argparse.ArgumentTypeError(f"--freq-khz {text!r} asks for {(b - a) / c:.3g} frequencies: at most 20,000")
    return np.arange(a, b + 0.5 * c, c) * 1e3


def cmd_ts(args) -> int:
    from .simulate.target_strength import target_strength

    kind, size = (("dish", args.dish_radius_mm) if args.dish_radius_mm is not None else
                  ("sphere", args.sphere_radius_mm) if args.sphere_radius_mm is not None else ("mesh", None))
    out = target_strength(kind, freqs_hz=args.freq_khz, size_mm=size, mesh=args.mesh, mesh_units=args.mesh_units,
                          incidence_deg=args.incidence_deg, orders=args.orders, element_mm=args.element_mm,
                          cut=args.cut, backplate=not args.no_backplate, temperature_c=args.temperature_c)
    if args.json:
        print(json.dumps(out))
    else:
        print(f"target strength (dB re 1 m), {kind}, incidence {out['incidence_deg']} deg, {out['orders']} order(s)")
        for fr, t in zip(out["freq_hz"], out["ts_db"]):
            print(f"{fr / 1e3:8.2f} kHz {t:8.2f} dB")
    return 0


def cmd_simulate(args) -> int:
    from .simulate.batch import simulate_dataset

    _output(args, args.out, folder=True, resumable=True)
    _check_scheduler(args)
    m = simulate_dataset(args.out, n_scenes=args.scenes, seed=args.seed, workers=args.workers, fmt=args.format,
                         empty_fraction=args.empty_fraction, progress=not args.quiet, scheduler=args.scheduler)
    n_empty = sum(1 for s in m["scenes"] if s["truth"]["class_index"] < 0)
    print(f"wrote {m['n_scenes']} scenes ({n_empty} empty) and manifest.json to {args.out}")
    return 0


def cmd_dish(args) -> int:
    from .simulate.landmarks import Dish

    backplate = None if args.no_backplate else ("square" if args.square_plate else "disk")
    out = _output(args, args.out)
    if out.suffix.lower() not in (".stl", ".obj", ".ply"):
        raise InputError(f"unknown mesh type {out.suffix!r}", "use .stl, .obj or .ply", str(out))
    dish = Dish(radius_m=args.radius_mm * 1e-3, cut=args.cut, backplate=backplate)
    surf = dish.surface(element_m=args.element_mm * 1e-3)
    from ._runs import atomic_path

    with atomic_path(out) as tmp:
        surf.export(tmp)
    print(f"wrote {out}: dish R = {args.radius_mm} mm, cut {args.cut}, depth {dish.depth_m * 1e3:.1f} mm, opening "
          f"radius {dish.opening_radius_m * 1e3:.1f} mm, {surf.n_elements} triangles (millimetres)")
    return 0


def cmd_dataset_build(args) -> int:
    from .dataset import DatasetConfig, build_dataset, load_dataset

    cfg = DatasetConfig.from_file(args.config)
    _output(args, args.out, resumable=True)
    _check_scheduler(args)
    out = build_dataset(cfg, args.out, workers=args.workers, progress=not args.quiet, scheduler=args.scheduler)
    d = load_dataset(out)
    counts = " ".join(f"{n}={int((d['label'] == i).sum())}" for i, n in enumerate(d["class_names"]))
    print(f"wrote {out}: {_rows_summary(d)} from {cfg.n_scenes} scenes; {counts}; splits train/val/test = "
          f"{_split_sizes(d)}")
    return 0


def _rows_summary(d: dict) -> str:
    from .schema import EMPTY

    n_lm = int((d["label"] != EMPTY).sum())
    return f"{len(d['label'])} cochleograms ({n_lm} landmark, {len(d['label']) - n_lm} empty)"


def _split_sizes(d: dict) -> list:
    return [int((d["split"] == k).sum()) for k in range(3)]


def cmd_dataset_merge(args) -> int:
    from .dataset import load_dataset, merge_datasets

    _output(args, args.out)
    out = merge_datasets(args.sources, args.out)
    d = load_dataset(out)
    parts = ", ".join(f"{s['file']} {s['rows']}" for s in d["config"]["sources"])
    print(f"wrote {out}: {_rows_summary(d)} from {parts}; splits train/val/test = {_split_sizes(d)}")
    import h5py

    from .dataset.merge import OPTIONAL_ROW_KEYS

    for key in OPTIONAL_ROW_KEYS:  # a column some sources have is left out of the merge: say so
        having = []
        for path in args.sources:
            with h5py.File(path, "r") as f:
                if key in f:
                    having.append(str(path))
        if having and key not in d:
            print(f"echomark: note: {key} left out: only {', '.join(having)} of the sources have it "
                  f"(a model trained with --context plane-wave needs it in every one)", file=sys.stderr)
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

    _output(args, args.out, folder=True, resumable=True)
    r = train(args.data, args.task, args.out, epochs=args.epochs, patience=args.patience, lr=args.lr,
              batch_size=args.batch_size, seed=args.seed, precision=args.precision,
              time_limit_s=None if args.time_limit_min is None else 60 * args.time_limit_min,
              orientation=args.orientation, channels=args.channels, hidden=args.hidden,
              prior_correction=args.prior_correction, orientation_weight=args.orientation_weight,
              context=args.context, lr_schedule=args.lr_schedule, shift_frames=args.shift_frames,
              shift_rows=args.shift_rows,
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


def cmd_ensemble(args) -> int:
    from .models.ensemble import make_ensemble

    _output(args, args.out, folder=True, resumable=True)  # make_ensemble refuses an earlier one without --force
    cfg = make_ensemble(args.members, args.out, data_path=args.data, prior_correction=args.prior_correction,
                        replace=args.force)
    seeds = ", ".join(str(s) for s in cfg["seed"])
    if cfg["task"] == "orient":
        rule = "no decision rule (an orientation ensemble)"
    elif args.data:
        rule = f"decision rule and temperature {cfg['temperature']:.3f} fitted on {args.data}"
    else:
        rule = "decision rule copied from the first member: run `echomark calibrate` on the training data"
    print(f"{args.out}: a {cfg['task']} ensemble of {len(args.members)} runs (seeds {seeds}); {rule}")
    return 0


def cmd_evaluate(args) -> int:
    from .models.evaluate import evaluate

    _output(args, args.out, folder=True, files=("report.json", "report.md"))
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

    if args.out:
        _output(args, args.out, folder=True, files=("baseline.json",))
    rep = svm_baseline(args.data, args.out, test_data=args.test_data or ())
    for r in [rep] + rep["other_tests"]:
        print(f"SVM baseline: accuracy {100 * r['accuracy']:.1f} % on {r['n_test']} test cochleograms of {r['data']}"
              + (f", empty {100 * r['empty_accuracy']:.1f} %" if r["empty_accuracy"] is not None else ""))
    return 0


def _add_detector_rule_options(p) -> None:
    """The detector's rule for diffuse detections (``Detector(min_plane_wave_fraction=...,
    diffuse_min_confidence=...)``), on every command that detects."""
    p.add_argument("--min-plane-wave-fraction", type=_number(0.0, 1.0), default=None,
                   help="set aside detections one plane wave explains less of than this (unset: the model's; 0: keep all)")
    p.add_argument("--diffuse-min-confidence", type=_number(0.0, 1.0), default=None,
                   help="...but keep those at least this confident (unset: the model's)")


def _detector(args, front_end_options: dict | None = None, *, ghosts: str | None = None,
              sensor_height_m: float | None = None):
    from .detect import Detector

    if ghosts is None:
        ghosts = "keep" if getattr(args, "keep_ghosts", False) else "drop"
    return Detector(args.model, orient_model=getattr(args, "orient_model", None),
                    min_confidence=args.min_confidence, ghosts=ghosts,
                    sensor_height_m=sensor_height_m if sensor_height_m is not None else getattr(args, "sensor_height_m", None),
                    sensor_pitch_deg=getattr(args, "sensor_pitch_deg", None) or 0.0,
                    sensor_roll_deg=getattr(args, "sensor_roll_deg", None) or 0.0,
                    min_plane_wave_fraction=getattr(args, "min_plane_wave_fraction", None),
                    diffuse_min_confidence=getattr(args, "diffuse_min_confidence", None),
                    **(front_end_options or {}))


def _landmark_line(lm, unsigned: bool = False) -> str:
    o = "   -" if lm.orientation_deg is None else (f"|{lm.orientation_deg:4.1f}|" if unsigned else
                                                  f"{lm.orientation_deg:+5.1f}")
    flag = ("  (low confidence)" if lm.low_confidence else "") + ("  (floor ghost)" if lm.ghost else "")
    return (f"{lm.class_name:>5} {lm.radius_mm:5.0f} mm  range {lm.range_m:5.2f} m  azimuth {lm.azimuth_deg:+6.1f} deg  "
            f"elevation {lm.elevation_deg:+5.1f} deg  orientation {o} deg  confidence {100 * lm.confidence:5.1f} %  "
            f"SNR {lm.snr_db:4.1f} dB{flag}")


def _raise(exc):
    raise exc


def _warn_damaged_log(text):
    # a killed or cut log: its complete frames were used; say once where it ends and what was lost
    print(f"echomark: warning: {text}", file=sys.stderr)


def _recordings(files, args, geometry):
    """``(name, load)`` for each recording: a file is one, an MCAP log with raw frames one per frame."""
    from functools import partial

    from .ros2 import recordings_from_mcap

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
            from .plotting import plot_detections

            several = len(args.files) > 1 or str(args.files[0]).lower().endswith(".mcap")
            out = plot.with_name(f"{plot.stem}_{k:03d}{plot.suffix}") if several else plot
            coch = res.cochleogram(range_m=found[0].range_m, azimuth_deg=found[0].azimuth_deg,
                                   elevation_deg=found[0].elevation_deg) if found else None
            plot_detections(res, found, out, cochleogram=coch, title=f"{Path(path).name}: {len(found)} landmark(s)",
                            unsigned_orientation=unsigned)
            if not args.json:
                print(f"  wrote {out}")
    return 2 if failed else 0


def cmd_stream(args) -> int:
    import signal

    from .ros2 import McapLog
    from .stream.live import LiveDetector
    from .stream.sources import SourceError, open_source

    if not args.mcap:  # they shape the MCAP log: without one they would be ignored silently
        for flag, given in (("--raw", args.raw), ("--image-every", args.image_every)):
            if given:
                raise InputError("applies to the MCAP log only", f"add --mcap FILE.mcap, or drop {flag}", flag)
    if args.reconnect_limit is not None and not args.reconnect:
        raise InputError("limits --reconnect, which is not given", "add --reconnect, or drop --reconnect-limit",
                         "--reconnect-limit")
    source = open_source(args.source, baud=args.baud)  # a bad SOURCE is refused before any work
    if args.reconnect and not source.reconnectable:
        raise InputError("a file or standard input cannot be reopened", "drop --reconnect", "--reconnect")
    frame_bytes = 4 * args.frame_words + 12  # header, index, words, footer
    if args.stall_bytes and args.stall_bytes < frame_bytes:
        raise InputError(f"{args.stall_bytes} bytes is less than one frame ({frame_bytes} bytes at --frame-words "
                         f"{args.frame_words}): every connection would stall", f"give at least {2 * frame_bytes}, "
                         "or leave it unset (4 frames' worth)", "--stall-bytes")
    for option in ("mcap", "view_save"):  # before the detector loads: nothing replaced, never the source
        if getattr(args, option):
            _output(args, getattr(args, option))
    det = _detector(args, _front_end_options(args))
    log = view = None
    if args.view or args.view_save:
        from .stream.view import RerunView

        view = RerunView(spawn=args.view, save_path=args.view_save, image_every=args.view_image_every,
                         warn_out=sys.stderr)
    if args.mcap:
        import os

        final = Path(args.mcap)
        # replacing a log (--force): the new one is written beside it and takes its name when closed, so a
        # source that gives nothing, or a kill, leaves the old log as it was
        target = final.with_name(f".{final.stem}.{os.getpid()}.partial{final.suffix}") if final.exists() else final
        log = McapLog(target, raw=args.raw, image_every=args.image_every, image_encoding=args.image_encoding,
                      flush_every_s=args.flush_every_s)
    import threading

    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    stopping = threading.Event()

    def terminate(signum, frame):  # Ctrl-C, or a service manager's stop: end the run, closing the log
        # the flag too: the run checks it at every frame, should a library have caught the exception
        stopping.set()
        raise KeyboardInterrupt

    if _on_main_thread():
        for sig in previous:
            signal.signal(sig, terminate)
    try:
        live = LiveDetector(det, json_out=sys.stdout if args.json else None, mcap=log,
                            temperature_c=20.0 if args.temperature_c is None else args.temperature_c,
                            geometry=_geometry(args), text_out=sys.stderr if not args.json else None,
                            on_result=view, warn_out=sys.stderr, source_name=args.source)
        if not args.json:
            print(f"echomark: reading {args.source} (Ctrl-C to stop)", file=sys.stderr)
        stats = live.run(source, frame_words=args.frame_words, drop=args.drop, queue_frames=args.queue_frames,
                         reconnect=args.reconnect, max_frames=args.frames, stop=stopping,
                         stall_timeout_s=args.stall_timeout_s, stall_bytes=args.stall_bytes,
                         reconnect_limit=args.reconnect_limit)
    finally:
        if log is not None:
            log.close()
            if not any(log.counts.values()):  # nothing came to log (a bad source): leave no empty file behind
                log.path.unlink(missing_ok=True)
                log = None
            elif log.path != final:
                os.replace(log.path, final)
        if view is not None:
            view.close()
        if _on_main_thread():
            for sig, handler in previous.items():
                signal.signal(sig, handler)
    s = live.summary
    lat = s["latency"]
    print(f"echomark: {s['received']} frames received, {s['processed']} processed, {s['dropped']} dropped (processing "
          f"behind), {s['failed']} failed, {s['missing']} missing (index gaps), {s['framing']['skipped_bytes']} bytes "
          f"skipped, {s['reconnects']} reconnections; "
          + (f"latency median {lat['median_ms']} ms, p99 {lat['p99_ms']} ms; " if lat["count"] else "")
          + f"ended: {s['ended_because']}" + (f"; wrote {args.mcap}" if log is not None else
                                            "; nothing to log, no log written" if args.mcap else ""), file=sys.stderr)
    print(f"echomark: {100 * s['dropped_fraction']:.1f} % dropped, {s['stalls']} stall(s), "
          f"{s['failed_attempts']} failed connection attempt(s); channel health: {s['health']['latest']} "
          f"({s['health']['frames_with_bad_channels']} frame(s) with bad channels, {s['health']['blank_frames']} "
          f"blank)" + (f"; {s['behind_hint']}" if s["behind_hint"] else ""), file=sys.stderr)
    err = stats.error
    if err is not None and s["ended_because"] != "interrupted":  # a watchdog, or the source failed: say why
        if isinstance(err, EchomarkError):
            line = str(err) if getattr(err, "source", None) else f"{args.source}: {err}"
        else:
            reason, fix = ((err.problem, err.fix) if isinstance(err, SourceError)
                           else (f"{type(err).__name__}: {err}", _SOURCE_FIX.get(source.kind, "check the source")))
            if args.reconnect:  # it kept trying, and gave up
                fix = fix.replace("? --reconnect keeps trying", "?")
            line = f"{args.source}: {reason} ({fix})"
        print(f"echomark: error: {line}", file=sys.stderr)
        return 2
    if stats.received == 0 and s["ended_because"] != "interrupted":  # nothing came: say why, not "0 frames"
        reason = (f"no sensor frame in it ({s['framing']['skipped_bytes']} bytes skipped: no header with a footer "
                  f"--frame-words {args.frame_words} words after it)")
        fix = ("a frame is the header 0x51534E12, an index, the PDM words and the footer 0x2F418672: check that "
               "--frame-words is the sensor's setting; a bare .bin measurement is read by `echomark detect`")
        print(f"echomark: error: {args.source}: {reason} ({fix})", file=sys.stderr)
        return 2
    return 130 if s["ended_because"] == "interrupted" else 0


#: what to check when a stream source gave no frame at all, by its kind
_SOURCE_FIX = {
    "tcp": "is the sensor, its bridge or `echomark sensor-sim` listening there? --reconnect keeps trying",
    "serial": "check the device path (e.g. /dev/ttyACM0), that it is plugged in and that you may open it "
              "(the dialout group)",
    "file": "check the path and its permissions",
}


def _on_main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def cmd_mcap_repair(args) -> int:
    from .ros2 import repair_mcap

    _output(args, args.out)
    r = repair_mcap(args.log, args.out, overwrite=args.force)
    if args.json:
        print(json.dumps(r))
    else:
        for topic, n in sorted(r["messages"].items()):
            print(f"{topic}: {n} message(s)")
        state = "the log was closed by its writer" if r["complete"] else r["problem"]
        skipped = f"{r['bytes_skipped']:,} skipped where damaged, " if r.get("bytes_skipped") else ""
        print(f"recovered {r['messages_total']} message(s) from {r['bytes_read']:,} of {r['size']:,} bytes "
              f"({skipped}{r['bytes_lost']:,} lost at the end; {state}); wrote {r['out']}")
    return 0


def cmd_sensor_sim(args) -> int:
    from .stream.sensor_sim import FaultPlan, FramePool, SensorSimulator, render_pool

    import socket

    socket.create_server((args.host, args.port)).close()  # a busy port or a bad host: said before rendering
    if args.pool_file and Path(args.pool_file).exists():
        pool = FramePool.load(args.pool_file)
        asked = (dict(seed=args.seed, path=args.path, rate_hz=float(args.rate_hz)) if args.path else
                 dict(seed=args.seed, scene=args.scene, n_frames=args.pool))
        if args.path and "pool" in pool.config:
            asked["pool"] = args.pool
        wrong = pool.mismatch(asked)
        if wrong:
            raise InputError(f"the pool in it was made with {wrong}, which the options do not ask for",
                             "give the options it was made with, another --pool-file, or delete it to render anew",
                             str(args.pool_file))
    else:
        if args.pool_file:
            _output(args, args.pool_file)
        if args.path:
            from .stream.sensor_sim import render_path_pool

            pool = render_path_pool(args.pool, path=args.path, seed=args.seed, rate_hz=args.rate_hz,
                                    progress=not args.quiet)
        else:
            pool = render_pool(args.pool, seed=args.seed, scene=args.scene, progress=not args.quiet)
        if args.pool_file:
            pool.save(args.pool_file)
    faults = FaultPlan(drop_bytes_every=args.drop_bytes_every, flip_every=args.flip_every, cut_every=args.cut_every,
                       hangup_every=args.hangup_every, seed=args.seed)
    sim = SensorSimulator(pool, host=args.host, port=args.port, rate_hz=args.rate_hz, frames=args.frames,
                          faults=faults)
    kind = f"poses along the {pool.config['path']}" if pool.config.get("path") else f"{pool.config.get('scene')} scenes"
    print(f"echomark: sensor simulator on {sim.address} ({len(pool)} pooled {kind}, "
          f"{args.rate_hz:g} Hz)", file=sys.stderr, flush=True)
    try:
        stats = sim.serve()
    except KeyboardInterrupt:
        sim.stop()
        stats = sim.stats
    print(f"echomark: sent {stats.frames_sent} frames to {stats.connections} connection(s) "
          f"({json.dumps(stats.to_dict())})", file=sys.stderr)
    return 0


def cmd_demo(args) -> int:
    from .demo import plot_demo, run_demo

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
              f"{t['range_m']:5.2f} m  azimuth {t['azimuth_deg']:+6.1f} deg  elevation {t['elevation_deg']:+5.1f} deg  "
              f"orientation {t['orientation_deg']:+5.1f} deg")
    if not d.landmarks:
        print("detected:  nothing")
    for i, lm in enumerate(d.landmarks):
        print(("detected: " if i == 0 else "          ") + _landmark_line(lm, unsigned))
    print(f"verdict:   {d.verdict}; {len(d.result.echoes)} echo candidates, detector {d.ms_per_measurement:.0f} ms "
          "per measurement")
    plot_demo(d, out, unsigned_orientation=unsigned)
    print(f"wrote {out}")
    return 0


#: the saved drives' clock: the demo's times from 0 s, shifted to a fixed date (2026-12-11 UTC)
DRIVE_EPOCH_S = 1_797_000_000.0


def _save_drive(args, truth, world):
    """What ``--save-drive DIR`` writes beside the measurements: the map, odometry and truth CSVs."""
    from .localize import OdometryModel, dead_reckon, write_trajectory_csv

    out = Path(args.save_drive)
    out.mkdir(parents=True, exist_ok=True)
    world.to_json(out / "map.json")
    odo = dead_reckon(OdometryModel().increments(truth, seed=args.seed + 1), (truth.x[0], truth.y[0], truth.yaw[0]))
    t = DRIVE_EPOCH_S + truth.t_s
    write_trajectory_csv(out / "odometry.csv", t, np.stack([odo.x, odo.y, odo.yaw], 1))
    write_trajectory_csv(out / "truth.csv", t, np.stack([truth.x, truth.y, truth.yaw], 1))
    if args.drive_format == "mcap":
        from .ros2 import McapLog
        from .simulate.sigma_delta import clipped_pcm_to_pdm

        log = McapLog(out / "measurements.mcap", raw=True)

        def save(i, rec):
            log.write_raw(clipped_pcm_to_pdm(rec.signals)[0], index=i, stamp_s=DRIVE_EPOCH_S + rec.timestamp_s,
                          temperature_c=rec.temperature_c)
        return save, log.close
    from .sensor.recording import save_recording

    (out / "measurements").mkdir(exist_ok=True)
    for old in (out / "measurements").glob("m[0-9][0-9][0-9][0-9][0-9].h5"):  # --force: no stale measurement mixes in
        old.unlink()

    def save(i, rec):
        save_recording(out / "measurements" / f"m{i:05d}.h5",
                       dataclasses.replace(rec, timestamp_s=DRIVE_EPOCH_S + rec.timestamp_s))
    return save, lambda: None


def _drive_recordings(path, geometry, temperature_c):
    """The recordings of ``--recordings``: an MCAP log with raw frames, or a folder of .h5 / .bin files."""
    from .ros2 import recordings_from_mcap
    from .sensor.recording import load_recording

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
    from .localize import (LandmarkMap, LocalizerConfig, localize_recorded, place_landmarks, plot_localization, read_trajectory_csv,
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
        from .localize.run import check_graph_bounds

        check_graph_bounds(truth, world, args.backend)  # before rendering: a drive the graph cannot do is said now
        detections, detector_ms, sensor_height_m = None, 0.0, args.sensor_height_m
        if args.save_drive and args.measurements != "rendered":
            raise InputError("--save-drive saves rendered measurements", "drop --measurements simulated")
        if args.measurements == "rendered":
            from .localize.rendered import rendered_detections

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
            from .localize.rendered import building_scene, partition_segments

            walls = partition_segments(building_scene(truth, world, seed=args.seed, layout="rooms"))
    if args.out:
        from ._runs import atomic_path

        with atomic_path(args.out) as tmp:
            write_trajectory_csv(tmp, t_out, r.estimate)
    if plot is not None:
        from ._runs import atomic_path

        with atomic_path(plot) as tmp:
            plot_localization(r, tmp, walls=walls)
    _print_localization(s, args, plot, detector_ms)
    return 0


def cmd_place(args) -> int:
    from .localize.placement import confusion_from_report, place, read_floor_plan

    out = _output(args, args.out)
    plan = read_floor_plan(args.plan)
    conf = confusion_from_report(args.confusion) if args.confusion else None
    world, p = place(plan, conf, together_m=args.together_m, seed=args.seed)
    from ._runs import atomic_path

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


#: the commands whose outputs an existing file may be replaced by, with --force (the others'
#: outputs are resumable run folders, or must not exist)
_REPLACES = frozenset({"image", "cochleogram", "dish", "evaluate", "baseline", "detect", "place", "stream",
                       "localize", "demo", "example", "mcap-repair", "ensemble"})


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="echomark", description=__doc__, formatter_class=_Help)
    p.add_argument("--version", action="version", version=f"echomark {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=_Parser)

    def command(name, help_text, func):
        c = sub.add_parser(name, help=help_text, description=help_text, formatter_class=_Help)
        c.set_defaults(func=func)
        if name in _REPLACES:
            c.add_argument("--force", action="store_true", help="replace output files that exist already "
                           "(unset: an existing file is refused; an input is never overwritten)")
        return c

    e = command("echoes", "echo candidates of a recording, strongest first", cmd_echoes)
    _add_input(e)
    e.add_argument("--json", action="store_true", help="one JSON object with a list 'echoes'")

    i = command("image", "the energyscape with the candidates marked, as PNG", cmd_image)
    _add_input(i)
    i.add_argument("--out", required=True, help="output PNG (.png is added to a name without a suffix)")

    c = command("cochleogram", "cochleogram (40 x 106) of the echo at a range and direction", cmd_cochleogram)
    _add_input(c)
    c.add_argument("--range-m", dest="range_m_echo", type=_number(0.0, 50.0), required=True, help="echo range in metres")
    c.add_argument("--azimuth-deg", type=_number(-180.0, 180.0), required=True, help="echo azimuth in degrees (+ = left)")
    c.add_argument("--elevation-deg", type=_number(-90.0, 90.0), default=0.0, help="echo elevation in degrees (+ = up)")
    c.add_argument("--out", required=True, help="output .png (figure) or .npy (float32 array)")

    t = command("ts", "monostatic far-field target strength spectrum of a landmark (physical optics)", cmd_ts)
    what = t.add_mutually_exclusive_group(required=True)
    what.add_argument("--dish-radius-mm", type=_number(1.0, 500.0), help="a dish landmark of this sphere radius")
    what.add_argument("--sphere-radius-mm", type=_number(0.1, 500.0),
                      help="a rigid sphere (also prints the exact modal series)")
    what.add_argument("--mesh", help="any mesh file trimesh reads (STL, OBJ, PLY)")
    t.add_argument("--cut", type=_number(0.05, 0.95), default=0.66, help="dish cut factor")
    t.add_argument("--no-backplate", action="store_true", help="the dish alone, without its backplate")
    t.add_argument("--mesh-units", choices=["mm", "m"], default="mm", help="units of the --mesh file")
    t.add_argument("--freq-khz", type=_parse_freq_khz, required=True, help="START:STOP:STEP in kHz, e.g. 20:80:1")
    t.add_argument("--incidence-deg", type=_number(-180.0, 180.0), default=0.0,
                   help="angle from the object's axis, about the vertical")
    t.add_argument("--orders", type=_number(1, 10, whole=True), help="reflection orders (unset: 3 for dishes, 1 otherwise)")
    t.add_argument("--element-mm", type=_number(0.1, 20.0), default=1.5, help="mesh element size of a dish")
    t.add_argument("--temperature-c", type=_number(*AIR_TEMPERATURE_C), default=20.0, help="air temperature (speed of sound)")
    t.add_argument("--json", action="store_true", help="JSON with lists freq_hz and ts_db")

    m = command("simulate", "simulate scenes (a landmark on a tripod in a cluttered room) to files", cmd_simulate)
    m.add_argument("--scenes", type=_number(1, 10**7, whole=True), required=True, help="number of scenes")
    m.add_argument("--out", required=True, help="output folder (an interrupted run resumes there)")
    m.add_argument("--seed", type=_number(0, 2**32 - 1, whole=True), required=True,
                   help="seed of the scenes (the same seed, the same files)")
    m.add_argument("--workers", type=_number(1, 256, whole=True), default=1, help="local worker processes")
    m.add_argument("--format", choices=["h5", "bin"], default="h5",
                   help="echomark HDF5 (truth inside) or vendor PDM .bin (truth in a .json beside it)")
    m.add_argument("--empty-fraction", type=_number(0.0, 1.0), default=0.3, help="share of scenes with no landmark")
    m.add_argument("--quiet", action="store_true", help="no progress bar")
    m.add_argument("--scheduler", type=_scheduler, help="Dask scheduler address, or local:K for a local cluster of K workers "
                                       "(one shard per worker)")
    m.add_argument("--allow-remote-scheduler", action="store_true",
                   help="use a --scheduler on another machine (Dask runs pickled code: only one you control)")

    d = command("dish", "write a dish landmark as a mesh (STL/OBJ/PLY, millimetres) for printing", cmd_dish)
    d.add_argument("--radius-mm", type=_number(1.0, 500.0), required=True,
                   help="sphere radius (the paper's classes: 10..55)")
    d.add_argument("--cut", type=_number(0.05, 0.95), default=0.66,
                   help="cut factor: the cap's depth over the sphere's diameter")
    d.add_argument("--no-backplate", action="store_true", help="the dish alone, without its backplate")
    d.add_argument("--square-plate", action="store_true", help="a square backplate instead of a round one")
    d.add_argument("--element-mm", type=_number(0.05, 20.0), default=0.5, help="mesh resolution")
    d.add_argument("--out", required=True, help="output mesh (.stl, .obj or .ply)")

    ds = sub.add_parser("dataset", help="datasets of labelled cochleograms", formatter_class=_Help)
    dsub = ds.add_subparsers(dest="dataset_command", required=True, metavar="SUBCOMMAND", parser_class=_Parser)
    b = dsub.add_parser("build", help="simulate scenes, run the front end, label and store every echo's cochleogram",
                        formatter_class=_Help)
    b.add_argument("--config", required=True,
                   help="a preset (paper: the paper's composition; small: CI-sized; ood: the out-of-distribution "
                        "test set; robot: landmarks as a robot meets them, 3D; paper3d: the paper's set-up through the robot front "
                        "end) or a JSON file with the same keys (see echomark/dataset/presets)")
    b.add_argument("--out", required=True, help="output .h5 (an interrupted build resumes)")
    b.add_argument("--workers", type=_number(1, 256, whole=True), default=1, help="local worker processes")
    b.add_argument("--scheduler", type=_scheduler, help="Dask scheduler address, or local:K for a local cluster of K "
                                                        "workers (one task per chunk; the workers must see the output)")
    b.add_argument("--allow-remote-scheduler", action="store_true",
                   help="use a --scheduler on another machine (Dask runs pickled code: only one you control)")
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    b.set_defaults(func=cmd_dataset_build)
    mg = dsub.add_parser("merge", help="one dataset from several built with the same front end (rows keep their "
                                       "split; scene numbers offset; the sources recorded)", formatter_class=_Help)
    mg.add_argument("--out", required=True, help="the merged .h5 (must not exist)")
    mg.add_argument("sources", nargs="+", help="two or more datasets from `echomark dataset build` (or merges)")
    mg.set_defaults(func=cmd_dataset_merge)

    tr = command("train", "train the paper's CNN on a dataset (needs the [train] extra: torch)", cmd_train)
    tr.add_argument("--data", required=True, help="a dataset from `echomark dataset build`")
    tr.add_argument("--task", choices=["classify", "orient", "multitask"], required=True,
                    help="classify: 10 dishes + empty; orient: the orientation of dishes; multitask: both heads")
    tr.add_argument("--out", required=True, help="run folder (an interrupted run resumes from last.safetensors)")
    tr.add_argument("--epochs", type=_number(1, 100000, whole=True), default=100, help="at most this many epochs in all (over resumes)")
    tr.add_argument("--patience", type=_number(1, 100000, whole=True), default=20, help="stop after this many epochs without a better "
                                                             "validation loss")
    tr.add_argument("--lr", type=_number(1e-8, 0.5), default=1e-3, help="Adam's learning rate")
    tr.add_argument("--batch-size", type=_number(2, 65536, whole=True), default=128,
                    help="cochleograms per step (use 16 on tiny data)")
    tr.add_argument("--seed", type=_number(0, 2**32 - 1, whole=True), default=0,
                    help="seed of the initial weights and the batch order")
    tr.add_argument("--precision", choices=["auto", "fp32", "bf16"], default="auto",
                    help="bf16 autocast where the CPU has native bfloat16 (auto), or force one")
    tr.add_argument("--time-limit-min", type=_number(0.01, 1e6), help="stop after the epoch that passes this many minutes")
    tr.add_argument("--orientation", choices=["signed", "unsigned"], default="signed",
                    help="regress the turn (signed, the paper's target) or its magnitude |turn| (what one echo "
                         "can tell; the bundled model's)")
    tr.add_argument("--channels", type=_int_triple, default=(16, 32, 64),
                    help="widths of the three convolutional layers, e.g. 8,16,32")
    tr.add_argument("--hidden", type=_number(1, 65536, whole=True), default=128,
                    help="width of the hidden fully connected layer")
    tr.add_argument("--orientation-weight", type=_number(0.0, 1e6), default=1.0,
                    help="multitask: weight of the orientation loss against the cross-entropy")
    tr.add_argument("--prior-correction", choices=["auto", "on", "off"], default="auto",
                    help="undo the class weights at decision time: on, off (the paper's plain argmax), or auto "
                         "(if it raises the validation accuracy)")
    tr.add_argument("--shift-frames", type=_number(0, 20, whole=True), default=0,
                    help="augmentation: shift each training cochleogram by up to this many frames, drawn per epoch")
    tr.add_argument("--shift-rows", choices=["all", "empty"], default="all",
                    help="which training cochleograms --shift-frames moves: all, or the empty ones only")
    tr.add_argument("--lr-schedule", choices=["constant", "cosine"], default="constant",
                    help="constant lr, or a one-epoch warm-up and a cosine decay to zero at --epochs")
    tr.add_argument("--context", nargs="?", const="basic", default=False, choices=["basic", "plane-wave", "separated"],
                    help="the network also takes each echo's direction, range and SNR (echomark.features.context); "
                         "--context plane-wave adds each echo's plane-wave fraction (datasets with refined directions), "
                         "--context separated that and whether it was separated (datasets built with \"separate\": true)")
    tr.add_argument("--quiet", action="store_true", help="no progress bar")

    cb = command("calibrate", "refit a classifier's decision rule (prior correction) and temperature on a dataset's "
                              "validation split, into its config.json (ONNX only)", cmd_calibrate)
    cb.add_argument("--data", required=True, help="a dataset from `echomark dataset build`")
    cb.add_argument("--model", required=True, help="a classify or multitask run folder")
    cb.add_argument("--split", type=int, choices=[0, 1, 2], default=1, help="the split to fit on: 1 is validation")
    cb.add_argument("--prior-correction", choices=["auto", "on", "off"], default="auto",
                    help="undo the class weights at decision time: on, off (the paper's plain argmax), or auto "
                         "(if it raises the accuracy on the split)")

    en = command("ensemble", "average several runs of one recipe (other seeds) into one model folder: one ONNX graph "
                             "whose output is the mean of the members' logits", cmd_ensemble)
    en.add_argument("members", nargs="+", help="run folders from `echomark train` (same task, data and context)")
    en.add_argument("--out", required=True, help="the ensemble's run folder")
    en.add_argument("--data", default=None,
                    help="refit the ensemble's decision rule and temperature on this dataset's validation split "
                         "(the members' training data; classifiers); without it, run `echomark calibrate` afterwards")
    en.add_argument("--prior-correction", choices=["auto", "on", "off"], default="auto",
                    help="as for `echomark calibrate`")

    ev = command("evaluate", "evaluate a trained model (ONNX) on a dataset split: report.json/md, figures", cmd_evaluate)
    ev.add_argument("--data", required=True, help="a dataset from `echomark dataset build`")
    ev.add_argument("--model", required=True, help="run folder from echomark train")
    ev.add_argument("--out", required=True, help="folder for report.json, report.md and the figures")
    ev.add_argument("--split", type=int, choices=[0, 1, 2], default=2, help="0 train, 1 validation, 2 test")

    bl = command("baseline", "the prior-work SVM on spectral features, same splits (scikit-learn)", cmd_baseline)
    bl.add_argument("--data", required=True, help="a dataset from `echomark dataset build`")
    bl.add_argument("--out", help="folder for baseline.json (unset: print only)")
    bl.add_argument("--test-data", nargs="*", help="more datasets whose test split is scored (e.g. the OOD set)")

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

    st = command("stream", "detect landmarks on a live sensor (TCP, serial, a file or stdin) in real time; JSON lines "
                           "and an MCAP log of ROS 2 messages", cmd_stream)
    st.add_argument("--source", required=True,
                    help="tcp://HOST:PORT, serial:DEVICE (or a device path), a file of frames, or - for stdin")
    st.add_argument("--json", action="store_true",
                    help="one JSON line per frame received (processed, dropped or failed) and a summary")
    st.add_argument("--mcap", help="write an MCAP log (vision_msgs/Detection3DArray, sensor_msgs/PointCloud2, ...)")
    st.add_argument("--raw", action="store_true", help="log the raw frames too (echomark_msgs/PdmFrame), for replay")
    st.add_argument("--image-every", type=_number(0, 10**6, whole=True), default=0,
                    help="log the energyscape (marine_acoustic_msgs/ProjectedSonarImage) every N frames; 0: never")
    st.add_argument("--flush-every-s", type=_number(0.0, 3600.0), default=1.0,
                    help="the MCAP log reaches the disk at least this often: what a kill can lose (docs/logs.md); "
                         "0: every message")
    st.add_argument("--image-encoding", choices=["float32", "uint8"], default="float32",
                    help="the energyscape's pixels: the envelope as is, or dB above the noise floor")
    st.add_argument("--view", action="store_true", help="a live view in the rerun viewer (the [view] extra)")
    st.add_argument("--view-save", metavar="FILE.rrd", help="write the live view to a rerun file instead (or too)")
    st.add_argument("--view-image-every", type=_number(0, 10**6, whole=True), default=1,
                    help="the view's energyscape every N frames; 0: never")
    st.add_argument("--frame-words", type=_number(32768, 32768 * 64, whole=True), default=163840,
                    help="PDM words per frame, as the sensor is set (a multiple of 32768)")
    st.add_argument("--frames", type=_number(1, 10**9, whole=True), help="stop after this many frames")
    st.add_argument("--reconnect", action="store_true",
                    help="when a TCP or serial source closes or stalls, reconnect with back-off (the gap is counted)")
    st.add_argument("--reconnect-limit", type=_number(1, 10**9, whole=True), metavar="N",
                    help="with --reconnect: end (exit 2) after N failed connection attempts in a row (unset: never)")
    st.add_argument("--stall-timeout-s", type=_number(0.0, 86400.0), default=10.0,
                    help="no frame for this long: the source has stalled (a warning, then --reconnect or exit 2); "
                         "0: never")
    st.add_argument("--stall-bytes", type=_number(0, 2**50, whole=True), metavar="N",
                    help="this many bytes without a frame: the source sends no frames (as a stall; unset: 4 frames' "
                         "worth; 0: never)")
    st.add_argument("--drop", choices=["oldest", "none"],
                    help="when processing falls behind: drop the oldest frame (unset: so for live sources), or "
                         "wait (unset: so for files)")
    st.add_argument("--queue-frames", type=_number(1, 64, whole=True), default=2, help="frames waiting at most")
    st.add_argument("--baud", type=_number(1, 10**9, whole=True), default=12_000_000, help="serial baud rate")
    st.add_argument("--model", help="a run folder, a bundle, or a bundled name (paper, robot)")
    st.add_argument("--min-confidence", type=_number(0.0, 1.0), default=0.5,
                    help="below it a detection is marked low confidence")
    _add_detector_rule_options(st)
    st.add_argument("--layout", default=None, help="microphone layout: ertis-v3d1 (the default when unset) or a CSV")
    st.add_argument("--temperature-c", type=_number(*AIR_TEMPERATURE_C), help="air temperature in degC (unset: 20)")
    st.add_argument("--grid", type=_grid, help="directions (unset: the model's training grid)")
    st.add_argument("--refine", action="store_true", help="refine every echo's direction on a 1-deg local grid")
    st.add_argument("--range-window-m", type=_parse_range_window, default=(0.5, 5.0), metavar="MIN:MAX",
                    help="ranges imaged, in metres")
    st.add_argument("--exclude-bad-channels", action="store_true", help="leave dead and clipped channels out")
    st.add_argument("--keep-ghosts", action="store_true", help="keep floor ghosts, marked")
    st.add_argument("--sensor-height-m", type=_number(0.01, 20.0), help="the array centre's height above the floor")
    st.add_argument("--sensor-pitch-deg", type=_number(-60.0, 60.0), default=0.0,
                    help="the sensor's pitch against the floor (up positive; default 0, level)")
    st.add_argument("--sensor-roll-deg", type=_number(-60.0, 60.0), default=0.0,
                    help="the sensor's roll against the floor (left side up positive; default 0)")

    mr = command("mcap-repair", "rewrite a killed or cut MCAP log (no summary) as a whole one: every complete "
                                "record, with the summary and indexes that mcap's seeking reader and rosbags need",
                 cmd_mcap_repair)
    mr.add_argument("log", help="the damaged .mcap (never written to)")
    mr.add_argument("--out", required=True, help="the repaired .mcap (a new file; it appears only when complete)")
    mr.add_argument("--json", action="store_true",
                    help="one JSON object: messages per topic, bytes read and lost, why the log ends early")

    ss = command("sensor-sim", "a simulated eRTIS on a TCP port: pre-rendered scenes sent as the sensor's serial "
                               "frames at its rate", cmd_sensor_sim)
    ss.add_argument("--port", type=_number(0, 65535, whole=True), required=True, help="TCP port (0: any free one)")
    ss.add_argument("--host", default="127.0.0.1", help="address to listen on")
    ss.add_argument("--rate-hz", type=_number(0.0, 1000.0), default=27.5, help="frames per second (0: flat out)")
    ss.add_argument("--frames", type=_number(1, 10**9, whole=True), help="stop after this many frames (unset: never)")
    ss.add_argument("--seed", type=_number(0, 2**32 - 1, whole=True), default=0, help="seed of the scenes")
    ss.add_argument("--pool", type=_number(1, 10000, whole=True), default=8, help="scenes rendered and replayed")
    ss.add_argument("--scene", choices=["paper", "robot"], default="paper", help="the kind of scene")
    ss.add_argument("--path", choices=["figure8", "loop", "corridor"],
                    help="measurements along a robot's drive (the localize demo's hall) instead of random scenes")
    ss.add_argument("--pool-file", help="an .npz of the rendered pool: read if it exists, else written")
    ss.add_argument("--quiet", action="store_true", help="no progress bar")
    for name, what in [("drop-bytes-every", "remove 16 bytes from every Nth frame"),
                       ("flip-every", "invert 16 bytes of every Nth frame"),
                       ("cut-every", "send only the first half of every Nth frame"),
                       ("hangup-every", "close the connection after every N frames")]:
        ss.add_argument(f"--{name}", type=_number(0, 10**9, whole=True), default=0, help=f"fault: {what} (0: never)")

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

    x = command("example", "write an example recording of three point reflectors (.h5, .bin or .npy)", cmd_example)
    x.add_argument("out", help="output file: .h5, .bin or .npy")
    x.add_argument("--seed", type=_number(0, 2**32 - 1, whole=True), default=0, help="seed of the noise")
    return p


#: commands that run numba kernels (the first run in a fresh install compiles them)
_COMPILING = {"echoes", "image", "cochleogram", "ts", "simulate", "dataset", "detect", "demo", "example", "localize",
              "stream", "sensor-sim"}


def _kernels_cached() -> bool:
    """Whether numba has cached echomark's kernels (their index files exist) in this install."""
    import os

    root = Path(os.environ["NUMBA_CACHE_DIR"]) if os.environ.get("NUMBA_CACHE_DIR") else Path(__file__).parent
    return any(root.rglob("*_das_band*.nbi"))


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """A warning as the command line's other messages: one ``echomark: warning:`` line, no source line."""
    print(f"echomark: warning: {message}", file=sys.stderr)


def main(argv=None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # --help, --version (0) or a refused option (2, its error line printed)
        return int(exc.code or 0)
    if args.command in _COMPILING and not _kernels_cached():
        print("echomark: compiling the signal-processing kernels once for this install (20-40 s; cached after)",
              file=sys.stderr)
    from ._threads import tune_openmp_spin

    tune_openmp_spin()  # before the first parallel stage (see echomark._threads)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("default")
            warnings.showwarning = _show_warning
            return args.func(args)
    except EchomarkError as exc:
        _close_progress_bars()
        print(f"echomark: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a file, address or port the user named could not be used
        _close_progress_bars()
        print(f"echomark: error: {_os_error_message(exc, args)}", file=sys.stderr)
        return 2


def _close_progress_bars() -> None:
    """End a progress bar an error interrupted, so that the error is a line of its own (a bar on a
    pipe or file ends in a carriage return, not a newline)."""
    tqdm = sys.modules.get("tqdm")
    for bar in list(getattr(getattr(tqdm, "tqdm", None), "_instances", ()) or ()):
        try:
            bar.close()
        except Exception:  # noqa: BLE001 - a bar that cannot close must not hide the error
            pass


def _os_error_message(exc: OSError, args) -> str:
    """``WHERE: what (how to fix it)`` for an operating-system error, by its cause."""
    import errno
    import socket

    address = ":".join(str(getattr(args, k)) for k in ("host", "port") if getattr(args, k, None) is not None)
    if isinstance(exc, socket.gaierror) or exc.errno in (socket.EAI_NONAME, socket.EAI_AGAIN, socket.EAI_FAIL):
        return f"{address or '?'}: cannot resolve the host name ({exc.strerror or exc}) (check --host, or give an IP address)"
    fixes = {errno.EADDRINUSE: (address, "another program listens on that port: stop it, or choose another --port; "
                                "0 picks a free one"),
             errno.EADDRNOTAVAIL: (address, "that address is not one of this machine's: check --host"),
             errno.ECONNREFUSED: (address, "nothing listens there: start the sensor or its simulator first"),
             errno.ENOSPC: (exc.filename, "the disk is full: free space, or write to another disk"),
             errno.EDQUOT: (exc.filename, "the disk quota is used up: free space, or write elsewhere"),
             errno.EROFS: (exc.filename, "the file system is read-only: write elsewhere"),
             errno.EACCES: (exc.filename, "permission denied: check the path and its permissions"),
             errno.EPIPE: (exc.filename, "the reader of the output went away")}
    where, fix = fixes.get(exc.errno, (exc.filename, "check the path and its permissions"))
    where = where or exc.filename or address or getattr(args, "command", None) or "?"
    return f"{where}: {exc.strerror or exc} ({fix})"


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
