"""What the commands share: argparse types and formats, the sensor options, the one output rule,
the detector's options, and how recordings are loaded."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

from ..errors import EchomarkError, InputError
from ..schema import FS_RANGE_HZ
from ..sensor.call import AIR_TEMPERATURE_C, CALL_MS_RANGE


class _Help(argparse.RawDescriptionHelpFormatter):
    """Shows an option's default beside its help (when it has one), keeps descriptions as written."""

    def _get_help_string(self, action):
        text = action.help or ""
        default = action.default
        if default in (None, False, argparse.SUPPRESS) or "%(default)" in text or "(default:" in text \
                or not action.option_strings:  # a help that names its default already is not told it twice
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
    from ..frontend import FrontEndSpec

    try:
        FrontEndSpec(grid=text)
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
    from ..sensor.geometry import load_layout

    return load_layout(args.layout) if args.layout else None


def _load_one(path, args, geometry):
    """A recording with the call the options describe (the file's own when they describe none)."""
    from ..sensor.call import call_from_options
    from ..sensor.recording import load_recording

    rec = load_recording(path, fs_hz=args.fs_hz, geometry=geometry, temperature_c=args.temperature_c)
    call = call_from_options(fs_hz=rec.fs_hz, call_hz=args.call_hz, call_ms=args.call_ms, call_shape=args.call_shape,
                             call_file=args.call_file)
    if call is not None:
        rec = dataclasses.replace(rec, call=call)
    return rec


def _front_end_options(args) -> dict:
    """The FrontEnd keywords the options set (unset ones are left to the model's recipe)."""
    from ..frontend import FrontEndSpec

    lo, hi = args.range_window_m
    given = dict(range_min_m=lo, range_max_m=hi)
    if args.grid:
        given["grid"] = args.grid
    if args.refine or getattr(args, "joint", False):
        given.update(refine=True, joint=bool(getattr(args, "joint", False)))
    if getattr(args, "separate", None) is not None:
        given["separate"] = args.separate
    kw = FrontEndSpec.from_dict(given).frontend_kwargs(given)
    kw["exclude_bad_channels"] = args.exclude_bad_channels
    return kw


def _process(args):
    from ..frontend import FrontEnd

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


def _add_detector_rule_options(p) -> None:
    """The detector's rule for diffuse detections (``Detector(min_plane_wave_fraction=...,
    diffuse_min_confidence=...)``), on every command that detects."""
    p.add_argument("--min-plane-wave-fraction", type=_number(0.0, 1.0), default=None,
                   help="set aside detections one plane wave explains less of than this (unset: the model's; 0: keep all)")
    p.add_argument("--diffuse-min-confidence", type=_number(0.0, 1.0), default=None,
                   help="...but keep those at least this confident (unset: the model's)")


def _detector(args, front_end_options: dict | None = None, *, ghosts: str | None = None,
              sensor_height_m: float | None = None):
    from ..detect import Detector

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
                                                  f"{lm.orientation_deg:+z5.1f}")
    flag = ("  (low confidence)" if lm.low_confidence else "") + ("  (floor ghost)" if lm.ghost else "")
    return (f"{lm.class_name:>5} {lm.radius_mm:5.0f} mm  range {lm.range_m:5.2f} m  azimuth {lm.azimuth_deg:+z6.1f} deg  "
            f"elevation {lm.elevation_deg:+z5.1f} deg  orientation {o} deg  confidence {100 * lm.confidence:5.1f} %  "
            f"SNR {lm.snr_db:4.1f} dB{flag}")


def _raise(exc):
    raise exc


def _warn_damaged_log(text):
    # a killed or cut log: its complete frames were used; say once where it ends and what was lost
    print(f"echomark: warning: {text}", file=sys.stderr)


def _on_main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()
