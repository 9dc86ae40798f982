"""The simulator's physics and scenes: ``ts`` (target strength), ``dish`` (a printable mesh), ``simulate``."""

from __future__ import annotations

import argparse
import json

import numpy as np

from ..catalogue import PAPER_CUT
from ..errors import InputError
from ..schema import AIR_TEMPERATURE_C, DEFAULT_TEMPERATURE_C
from ._common import _check_scheduler, _number, _output, _scheduler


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
    from ..simulate.target_strength import target_strength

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
    from ..simulate.batch import simulate_dataset

    _output(args, args.out, folder=True, resumable=True)
    _check_scheduler(args)
    m = simulate_dataset(args.out, n_scenes=args.scenes, seed=args.seed, workers=args.workers, fmt=args.format,
                         empty_fraction=args.empty_fraction, progress=not args.quiet, scheduler=args.scheduler)
    n_empty = sum(1 for s in m["scenes"] if s["truth"]["class_index"] < 0)
    print(f"wrote {m['n_scenes']} scenes ({n_empty} empty) and manifest.json to {args.out}")
    return 0


def cmd_dish(args) -> int:
    from ..simulate.landmarks import Dish

    backplate = None if args.no_backplate else ("square" if args.square_plate else "disk")
    out = _output(args, args.out)
    if out.suffix.lower() not in (".stl", ".obj", ".ply"):
        raise InputError(f"unknown mesh type {out.suffix!r}", "use .stl, .obj or .ply", str(out))
    dish = Dish(radius_m=args.radius_mm * 1e-3, cut=args.cut, backplate=backplate)
    surf = dish.surface(element_m=args.element_mm * 1e-3)
    from .._runs import atomic_path

    with atomic_path(out) as tmp:
        surf.export(tmp)
    print(f"wrote {out}: dish R = {args.radius_mm} mm, cut {args.cut}, depth {dish.depth_m * 1e3:.1f} mm, opening "
          f"radius {dish.opening_radius_m * 1e3:.1f} mm, {surf.n_elements} triangles (millimetres)")
    return 0


def add_parsers(command, sub) -> None:
    """Add this module's commands: ``command(name, help, func)`` makes a subparser (``sub``
    for a group of its own)."""
    t = command("ts", "monostatic far-field target strength spectrum of a landmark (physical optics)", cmd_ts)
    what = t.add_mutually_exclusive_group(required=True)
    what.add_argument("--dish-radius-mm", type=_number(1.0, 500.0), help="a dish landmark of this sphere radius")
    what.add_argument("--sphere-radius-mm", type=_number(0.1, 500.0),
                      help="a rigid sphere (also prints the exact modal series)")
    what.add_argument("--mesh", help="any mesh file trimesh reads (STL, OBJ, PLY)")
    t.add_argument("--cut", type=_number(0.05, 0.95), default=PAPER_CUT, help="dish cut factor")
    t.add_argument("--no-backplate", action="store_true", help="the dish alone, without its backplate")
    t.add_argument("--mesh-units", choices=["mm", "m"], default="mm", help="units of the --mesh file")
    t.add_argument("--freq-khz", type=_parse_freq_khz, required=True, help="START:STOP:STEP in kHz, e.g. 20:80:1")
    t.add_argument("--incidence-deg", type=_number(-180.0, 180.0), default=0.0,
                   help="angle from the object's axis, about the vertical")
    t.add_argument("--orders", type=_number(1, 10, whole=True), help="reflection orders (unset: 3 for dishes, 1 otherwise)")
    t.add_argument("--element-mm", type=_number(0.1, 20.0), default=1.5, help="mesh element size of a dish")
    t.add_argument("--temperature-c", type=_number(*AIR_TEMPERATURE_C), default=DEFAULT_TEMPERATURE_C,
                   help="air temperature (speed of sound)")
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
    d.add_argument("--cut", type=_number(0.05, 0.95), default=PAPER_CUT,
                   help="cut factor: the cap's depth over the sphere's diameter")
    d.add_argument("--no-backplate", action="store_true", help="the dish alone, without its backplate")
    d.add_argument("--square-plate", action="store_true", help="a square backplate instead of a round one")
    d.add_argument("--element-mm", type=_number(0.05, 20.0), default=0.5, help="mesh resolution")
    d.add_argument("--out", required=True, help="output mesh (.stl, .obj or .ply)")
