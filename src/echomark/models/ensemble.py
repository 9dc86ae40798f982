"""Several trained runs of one recipe as one model: their logits (or orientations) averaged.

Networks trained alike from different seeds make different mistakes, the more so where the
training data leave them free (this classifier fits its training split far better than its
validation split). The mean of their logits is the classical deep ensemble (Lakshminarayanan et
al. 2017) in its simplest, exportable form: one ONNX graph that runs every member on the same
batch and averages, so :class:`echomark.inference.OnnxModel`, the detector, ``echomark evaluate``
and ``echomark calibrate`` treat it as any other run. Its decision rule and temperature are its
own (the mean of calibrated members is not calibrated): :func:`make_ensemble` refits them on the
validation split when given the data, else ``echomark calibrate`` must.

    echomark ensemble --out runs/classify-x3 runs/classify-s0 runs/classify-s1 runs/classify-s2 --data robot+paper.h5

The members must have been trained for the same task on data from the same front end (grid,
equaliser, refinement, labelling: the keys a dataset merge checks), with the same classes and context
features and (within 10 %) the same class weights: otherwise their logits mean different things
and averaging them is wrong. The scenes may differ (runs on other builds of a preset: bagging).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..dataset.merge import recipe_differences
from ..errors import InputError
from ..inference import _read_config

__all__ = ["CLASS_WEIGHT_RTOL", "MUST_AGREE", "make_ensemble"]

#: config.json fields every member must share (what the logits mean, and what they are fed)
MUST_AGREE = ("task", "class_names", "context", "fs_hz", "input_shape", "orientation_target", "orientation_scale_deg")
#: the members' class weights (what the prior correction undoes) may differ by this much (relative)
CLASS_WEIGHT_RTOL = 0.1


#: the files an ensemble folder holds: on a rebuild these are replaced, anything else is kept
OWN_FILES = ("model.onnx", "model.onnx.data", "model.safetensors", "config.json", "log.csv")

#: config.json sections a bundle adds (how the detector deploys the run): kept when every member has the same
_DEPLOYMENT = ("front_end", "detector")


def _member_names(members) -> list:
    """Each member's folder name, with its parent's where two share one (``a/classify``, ``b/classify``)."""
    names = [m.name for m in members]
    return [f"{m.parent.name}/{m.name}" if names.count(m.name) > 1 else m.name for m in members]


def _member_record(name: str, cfg: dict) -> dict:
    keep = ("seed", "data", "channels", "hidden", "best_epoch", "best_val_loss", "epochs_run", "stopped_by", "code_version",
            "shift_frames", "shift_rows", "lr_schedule", "lr", "epochs")
    rec = dict(run=name, **{k: cfg[k] for k in keep if k in cfg})
    if isinstance(rec.get("data"), str):  # a file name, not a local path
        rec["data"] = Path(rec["data"]).name
    return rec


def _check_members(members, configs, names) -> None:
    if len(members) < 2:
        raise InputError(f"an ensemble needs at least two member runs, got {len(members)}",
                         "give two or more folders written by `echomark train`")
    seen: dict = {}
    for k, m in enumerate(members):
        first = seen.setdefault(m.resolve(), k)
        if first != k:  # the second mention named, and the first where it is spelled otherwise
            also = "" if str(members[first]) == str(m) else f" (as {members[first]} too)"
            raise InputError(f"the same run is given twice: members {first + 1} and {k + 1}{also}",
                             "give each member run once", str(m))
    for m, cfg in zip(members, configs):
        if cfg.get("ensemble"):
            raise InputError("a member is itself an ensemble", "give the ensemble's own member runs", str(m))
        if cfg.get("task") not in ("classify", "orient", "multitask"):
            raise InputError(f"config.json has no training task ({cfg.get('task')!r})",
                             "give folders written by `echomark train`", str(m))
    for m, name, c in zip(members[1:], names[1:], configs[1:]):
        differ = {k: (c.get(k), configs[0].get(k)) for k in MUST_AGREE
                  if json.dumps(c.get(k), sort_keys=True) != json.dumps(configs[0].get(k), sort_keys=True)}
        if not differ:  # the training data's front end and labelling, as a dataset merge compares them
            differ = {f"data_config.{k}": v for k, v in recipe_differences(
                c.get("data_config") or {}, configs[0].get("data_config") or {}, sources=(str(m), str(members[0]))).items()}
        if differ:
            k, (theirs, first) = next(iter(differ.items()))
            raise InputError(f"the members differ in {k!r}: {name} has {theirs!r}, {names[0]} {first!r}",
                             "ensemble only runs trained for the same task on data from the same front end "
                             "(e.g. other seeds)", str(m))
    if configs[0].get("task") == "orient":
        return  # no class weights: nothing is undone at decision time
    weights = [c.get("class_weights") for c in configs]
    for m, name, w in zip(members, names, weights):
        if w is None:
            raise InputError("config.json has no class_weights", "give runs written by `echomark train`", str(m))
    w0 = np.asarray(weights[0], dtype=np.float64)
    for m, name, w in zip(members[1:], names[1:], weights[1:]):
        w = np.asarray(w, dtype=np.float64)
        if w.shape != w0.shape or not np.allclose(w, w0, rtol=CLASS_WEIGHT_RTOL, atol=0):
            raise InputError(f"the members' class weights differ by more than {CLASS_WEIGHT_RTOL:.0%} ({name} against "
                             f"{names[0]}): their logits are biased differently",
                             "ensemble runs trained on data with the same class frequencies (e.g. other seeds)", str(m))


def make_ensemble(member_dirs, out_dir, *, data_path=None, prior_correction: str = "auto",
                  replace: bool = False) -> dict:
    """Write one run folder (``model.onnx``, ``model.safetensors``, ``config.json`` and the
    members' ``log.csv`` with a ``member`` column) whose network averages the members' outputs;
    with ``data_path``, refit its decision rule and temperature on that dataset's validation split
    (:func:`echomark.models.calibrate.recalibrate`; a classify or multitask ensemble). Without it
    the first member's rule is copied (``decision.copied_from``) and ``echomark calibrate`` should
    refit it. The folder is built beside ``out_dir``, then moved in; an existing ``out_dir`` is
    used only if it is empty or an earlier ensemble, and then only the ensemble's own files
    (:data:`OWN_FILES`) are replaced: anything else in it is kept. A bundle's
    deployment sections (``front_end``, ``detector``) are kept when every member has the same.

    Returns the ensemble's config. Raises :class:`~echomark.errors.InputError` when the members
    are fewer than two, not training runs, copies of one run (byte-identical weights), damaged
    (a ``model.safetensors`` that cannot be read), or trained differently (:data:`MUST_AGREE`,
    the data's front end, :data:`CLASS_WEIGHT_RTOL`).
    """
    import os
    import shutil

    from safetensors.torch import save_file

    from .cnn import EnsembleCNN
    from .train import _read_run_model, export_onnx, model_tensors

    members = [Path(m) for m in member_dirs]
    out = Path(out_dir)
    if out.resolve() in {m.resolve() for m in members}:
        raise InputError("the ensemble would overwrite one of its members", "give another --out folder", str(out))
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not (out / "config.json").is_file())):
        raise InputError("the output folder exists and holds something else than a model",
                         "give a new or empty folder, or an earlier ensemble's", str(out))
    if out.is_dir() and (out / "config.json").is_file() and not _read_config(out).get("ensemble"):
        raise InputError("the output folder holds a training run, not an ensemble",
                         "give a new or empty folder, or an earlier ensemble's", str(out))
    if out.is_dir() and (out / "config.json").is_file() and not replace:
        raise InputError("the output folder holds an ensemble already (nothing is overwritten)",
                         "pass --force (replace=True) to rebuild it, or give another --out folder", str(out))
    configs = [_read_config(m) for m in members]
    names = _member_names(members)
    _check_members(members, configs, names)
    task = configs[0]["task"]
    if data_path is not None and task == "orient":
        raise InputError("an orientation ensemble has no decision rule to fit", "leave out --data")
    if data_path is not None and not Path(data_path).is_file():
        raise InputError("no such dataset", "give a file from `echomark dataset build`", str(data_path))
    _check_distinct(members, names)
    ensemble = EnsembleCNN([_member_model(m, n, c, _read_run_model) for m, n, c in zip(members, names, configs)]).eval()

    record = [_member_record(n, c) for n, c in zip(names, configs)]
    cfg = {k: v for k, v in configs[0].items() if k not in ("seed", "best_epoch", "best_val_loss", "epochs_run",
                                                             "stopped_by", "calibrated_on", *_DEPLOYMENT)}
    for section in _DEPLOYMENT:
        values = {json.dumps(c.get(section), sort_keys=True) for c in configs}
        if len(values) == 1 and configs[0].get(section) is not None:
            cfg[section] = configs[0][section]
    cfg.update(seed=[r.get("seed") for r in record],
               ensemble=dict(members=record, combine="mean of the members' raw outputs (logits, orientation)"))
    if task != "orient":
        cfg["decision"] = dict(configs[0].get("decision") or {}, copied_from=names[0])
        cfg["calibrated_on"] = None

    tmp = out.with_name(f"{out.name}.{os.getpid()}.partial")  # one per process: two runs do not collide
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        export_onnx(ensemble, tmp / "model.onnx")
        (tmp / "config.json").write_text(json.dumps(cfg, indent=1))
        if data_path is not None:
            from .calibrate import recalibrate

            cfg.update(recalibrate(tmp, data_path, prior_correction=prior_correction))  # written into config.json
        save_file(model_tensors(ensemble), str(tmp / "model.safetensors"), metadata={"meta": json.dumps(cfg)})
        logs = [m / "log.csv" for m in members]
        if all(log.is_file() for log in logs):  # the members' training logs, one after another
            lines = [log.read_text().splitlines() for log in logs]
            (tmp / "log.csv").write_text("\n".join(["member," + lines[0][0]] + [
                f"{n},{row}" for n, rows in zip(names, lines) for row in rows[1:]]) + "\n")
        if out.exists():
            _replace_own_files(tmp, out)
        else:
            tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return cfg


def _member_model(run: Path, name: str, cfg: dict, read):
    """A member's network from its ``model.safetensors``; a damaged or missing file (whatever the
    safetensors or torch reader raises) is an :class:`InputError` naming the member and file."""
    weights = run / "model.safetensors"
    try:
        return read(run, cfg)
    except Exception as exc:  # noqa: BLE001 - the reader's errors are many (format, header, shapes)
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else f"{type(exc).__name__}: {str(exc)[:100]}"
        raise InputError(f"member {name}: cannot read its weights ({why})",
                         "restore model.safetensors from `echomark train`, or leave that member out",
                         str(weights)) from None


def _check_distinct(members, names) -> None:
    """Refuse members whose weights are the same file content (a copied run averages with itself)."""
    import hashlib

    seen: dict = {}
    for m, name in zip(members, names):
        h = hashlib.sha256()
        try:
            with open(m / "model.safetensors", "rb") as fh:
                for block in iter(lambda: fh.read(1 << 20), b""):
                    h.update(block)
        except OSError:
            continue  # reported as a damaged member when its weights are read
        key = h.hexdigest()
        if key in seen:
            raise InputError(f"members {seen[key]} and {name} have byte-identical weights (model.safetensors, "
                             f"sha256 {key[:12]}...): a copy averaged with itself is no ensemble",
                             "give runs trained separately, e.g. with other seeds", str(m / "model.safetensors"))
        seen[key] = name


def _replace_own_files(built: Path, out: Path) -> None:
    """Move the ensemble's files from ``built`` into the earlier ensemble folder ``out``, each
    replacing its namesake; an earlier ensemble's own file not made this time (:data:`OWN_FILES`)
    is removed, and anything else a user left there is kept."""
    import os

    made = {p.name for p in built.iterdir()}
    for name in sorted(made):
        os.replace(built / name, out / name)
    for name in OWN_FILES:
        if name not in made and (out / name).is_file():
            (out / name).unlink()
    built.rmdir()
