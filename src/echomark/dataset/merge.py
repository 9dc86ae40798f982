"""Merge datasets built with the same front end into one (e.g. the robot's scenes plus the paper's set-up).

Why a merge and not one preset with several scene distributions: each source stays a plain,
resumable ``dataset build`` with its own seed and config (and may be built on another machine),
and the merged file records every source, so a model trained on it names what it saw.

Rules:

- The front end must be the same in every source (its recipe, :class:`echomark.frontend.FrontEndSpec`) and so
  must the labelling rule (``label_range_m``, ``label_angle_deg``, ``drop_floor_ghosts``) and the
  class names: a network trained on a mixture of front ends would be run on only one of them.
- Rows keep their split (every source is split by scene already). Scene numbers are offset by
  the scenes of the sources before them, so "no scene in two splits" still holds and each row's
  scene stays traceable: source ``k``'s scene ``s`` becomes ``offset_k + s`` (the offsets are in
  the merged config's ``sources``).
- The merged ``config`` holds the shared front-end and labelling keys (what the detector reads
  from a model's ``data_config``) and ``sources``: each source's file name, config, rows and offset.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict
from pathlib import Path

import numpy as np

from ..sensor._hdf5 import check_self_contained
from ..errors import InputError
from ..frontend import CORE_KEYS, FrontEndSpec
from .build import write_header

#: the labelling rule's config keys, which merged sources share besides the front end's recipe
LABEL_KEYS = ("label_range_m", "label_angle_deg", "drop_floor_ghosts")
#: config keys that must agree between merged sources (the front end and the labelling rule)
SHARED_KEYS = (*CORE_KEYS, *LABEL_KEYS)


def recipe_of(cfg: dict, source: str | None = None) -> tuple[FrontEndSpec, dict]:
    """A dataset config's front-end recipe and labelling rule (a switch it does not name was off)."""
    labels = {k: cfg.get(k) for k in LABEL_KEYS}
    labels["drop_floor_ghosts"] = bool(labels["drop_floor_ghosts"])
    return FrontEndSpec.from_dict(cfg, source=source), labels


def recipe_differences(a: dict, b: dict, *, sources=(None, None)) -> dict:
    """``{key: (a's value, b's)}`` where two configs' front ends or labelling rules differ
    (``sources``: where each came from, for an error's message)."""
    (spec_a, lab_a), (spec_b, lab_b) = recipe_of(a, sources[0]), recipe_of(b, sources[1])
    return {**spec_a.differences(spec_b), **{k: (lab_a[k], lab_b[k]) for k in LABEL_KEYS if lab_a[k] != lab_b[k]}}


def _shared(cfg: dict, key: str):
    spec, labels = recipe_of(cfg)
    return {**asdict(spec), **labels}[key]
_ROW_KEYS = ("label", "orientation_deg", "range_m", "azimuth_deg", "elevation_deg", "snr_db", "scene", "split",
             "temperature_c", "humidity_pct")
#: columns only some datasets have (measured by a refined front end): merged where every source has them
OPTIONAL_ROW_KEYS = ("plane_wave_fraction", "separated")
_BLOCK = 4096  # rows copied at a time: a merge of GB-sized sets stays in a few hundred MB


def _open_source(path: Path):
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise InputError(f"not a readable dataset ({str(exc)[:120]})", "give files written by `echomark dataset build`",
                         str(path)) from None
    if f.attrs.get("format") != "echomark-dataset":
        f.close()
        raise InputError("not an echomark dataset", "give files written by `echomark dataset build`", str(path))
    try:  # before any row is copied: a link or external storage would read another file
        check_self_contained(f, str(path), fix="rebuild it with `echomark dataset build`")
    except InputError:
        f.close()
        raise
    return f


def _n_scenes(cfg: dict, scenes: np.ndarray) -> int:
    """Scenes a source spans: its config's count (a merged source records it too), else its largest scene + 1."""
    n = cfg.get("n_scenes")
    if isinstance(n, int) and not isinstance(n, bool) and n > 0:
        return n
    return int(scenes.max()) + 1 if len(scenes) else 0


def merge_datasets(paths, out) -> Path:
    """Write the rows of every dataset in ``paths`` to a new dataset ``out`` (HDF5).

    Parameters
    ----------
    paths : sequence of path-like
        Two or more datasets from ``echomark dataset build`` (or earlier merges) with the same
        front end, labelling rule and class names.
    out : path-like
        The merged dataset; must not exist (nothing is overwritten).

    Returns
    -------
    Path of the merged dataset.

    Examples
    --------
    Two builds with the robot front end (``echomark dataset build --config robot`` and
    ``--config paper3d``) into the robot models' training data::

        merge_datasets(["robot.h5", "paper3d.h5"], "robot+paper.h5")

    (tests/test_dataset.py runs it on two small builds).
    """

    paths = [Path(p) for p in paths]
    out = Path(out)
    if len(paths) < 2:
        raise InputError(f"a merge needs two or more datasets, got {len(paths)}", "name every source after --out")
    if len({p.resolve() for p in paths}) != len(paths):
        raise InputError("a dataset is named twice", "name each source once (its rows would be counted twice)")
    if out.exists():
        raise InputError("the output exists", "give another --out, or delete it", str(out))
    if out.resolve() in {p.resolve() for p in paths}:
        raise InputError("the output is one of the sources", "give another --out", str(out))
    files = [_open_source(p) for p in paths]
    try:
        configs = [json.loads(f.attrs["config"]) for f in files]
        names = [json.loads(f.attrs["class_names"]) for f in files]
        for p, cfg, cn in zip(paths[1:], configs[1:], names[1:]):
            if cn != names[0]:
                raise InputError(f"its classes {cn} differ from {paths[0].name}'s {names[0]}",
                                 "merge datasets with the same classes", str(p))
            differ = recipe_differences(cfg, configs[0], sources=(str(p), str(paths[0])))
            if differ:
                got = ", ".join(f"{k}={theirs!r} vs {first!r}" for k, (theirs, first) in differ.items())
                raise InputError(f"its front end or labelling differs from {paths[0].name}'s ({got})",
                                 "rebuild it with the same grid, equaliser, refine and labelling keys", str(p))
        for p, f in zip(paths, files):
            lacking = [k for k in ("cochleograms", *_ROW_KEYS) if k not in f]
            if lacking:
                raise InputError(f"the dataset lacks {lacking}", "rebuild it with this version's `echomark dataset build`",
                                 str(p))
        sizes = [len(f["label"]) for f in files]
        sources, offset = [], 0
        for p, f, cfg, n in zip(paths, files, configs, sizes):
            span = _n_scenes(cfg, f["scene"][()])
            sources.append(dict(file=p.name, config=cfg, rows=int(n), scene_offset=offset, n_scenes=span,
                                code_version=str(f.attrs.get("code_version", ""))))
            offset += span
        spec, labels = recipe_of(configs[0], str(paths[0]))
        merged_cfg = {**spec.to_dict(), **labels}
        merged_cfg.update(n_scenes=offset, sources=sources)
        tmp = out.with_name(out.name + ".partial")
        try:
            _write(tmp, files, sources, merged_cfg, names[0], sizes)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        os.replace(tmp, out)
    finally:
        for f in files:
            f.close()
    return out


def _write(tmp: Path, files, sources, merged_cfg: dict, class_names, sizes) -> None:
    import h5py

    total = sum(sizes)
    with h5py.File(tmp, "w") as g:
        write_header(g, merged_cfg, class_names, "; ".join(sorted({s["code_version"] for s in sources if s["code_version"]})))
        missed = []
        for f, s in zip(files, sources):
            missed += [int(v) + s["scene_offset"] for v in json.loads(f.attrs.get("missed_landmark_scenes", "[]"))]
        g.attrs["missed_landmark_scenes"] = json.dumps(missed)
        for key in ("n_landmarks", "n_floor_ghosts_dropped", "n_landmark_scenes"):
            g.attrs[key] = int(sum(int(f.attrs.get(key, 0)) for f in files))
        coch = g.create_dataset("cochleograms", shape=(total, 40, 106), dtype=np.float32, compression="gzip",
                                chunks=(min(256, max(1, total)), 40, 106))
        keys = _ROW_KEYS + tuple(k for k in OPTIONAL_ROW_KEYS if all(k in f for f in files))
        cols = {k: g.create_dataset(k, shape=(total,), dtype=files[0][k].dtype) for k in keys}
        at = 0
        for f, s, n in zip(files, sources, sizes):
            for a in range(0, n, _BLOCK):
                b = min(a + _BLOCK, n)
                coch[at + a:at + b] = f["cochleograms"][a:b]
            for k in keys:
                v = f[k][()]
                cols[k][at:at + n] = v + s["scene_offset"] if k == "scene" else v
            at += n
