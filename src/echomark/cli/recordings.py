"""Reading one recording: ``echoes``, ``image``, ``cochleogram``, and ``example`` (one to try them on)."""

from __future__ import annotations

import json

import numpy as np

from ..errors import InputError
from ._common import _add_input, _number, _output, _png_path, _process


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
    from ..plotting import plot_energyscape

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
        from .._runs import atomic_path

        with atomic_path(out) as tmp:
            np.save(tmp, coch)
    elif out.suffix.lower() == ".png":
        from ..plotting import plot_cochleogram

        plot_cochleogram(coch, out, title=f"{args.range_m_echo:.2f} m, {args.azimuth_deg:.1f} deg",
                         centre_frequencies_hz=result.frontend.gammatone_bank.centre_frequencies_hz)
    else:
        raise InputError(f"unknown output type {out.suffix!r}", "use .png or .npy", str(out))
    print(f"wrote {out} ({coch.shape[0]} x {coch.shape[1]})")
    return 0


def cmd_example(args) -> int:
    from ..sensor.pdm_file import write_pdm_file
    from ..sensor.recording import save_recording
    from ..simulate.points import PointReflector, point_reflector_recording
    from ..simulate.sigma_delta import pcm_to_pdm

    reflectors = [PointReflector(1.20, -30.0, 0.0, 0.02), PointReflector(2.00, 10.0, 0.0, 0.01),
                  PointReflector(3.10, 35.0, 0.0, 0.006)]
    out = _output(args, args.out)
    ext = out.suffix.lower()
    if ext not in (".h5", ".bin", ".npy"):
        raise InputError(f"unknown output type {ext!r}", "use .h5, .bin or .npy", str(out))
    rec = point_reflector_recording(reflectors, noise_rms=0.005, seed=args.seed)
    from .._runs import atomic_path

    with atomic_path(out) as tmp:
        if ext == ".h5":
            save_recording(tmp, rec)
        elif ext == ".bin":
            write_pdm_file(tmp, pcm_to_pdm(rec.signals))
        else:
            np.save(tmp, rec.signals)
    print(f"wrote {out}: point reflectors at")
    for r in reflectors:
        print(f"  range {r.range_m:.3f} m, azimuth {r.azimuth_deg:+z.1f} deg, elevation {r.elevation_deg:+z.1f} deg")
    return 0


def add_parsers(command, sub) -> None:
    """Add this module's commands: ``command(name, help, func)`` makes a subparser (``sub``
    for a group of its own)."""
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
    x = command("example", "write an example recording of three point reflectors (.h5, .bin or .npy)", cmd_example)
    x.add_argument("out", help="output file: .h5, .bin or .npy")
    x.add_argument("--seed", type=_number(0, 2**32 - 1, whole=True), default=0, help="seed of the noise")
