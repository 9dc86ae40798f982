"""Training: Adam (lr 1e-3), at most 100 epochs, early stopping with patience 20 on validation,
best checkpoint kept; class weights from the training frequencies; CSV log; resume; safetensors +
JSON config; ONNX export. Nothing is ever unpickled: checkpoints are safetensors plus JSON.
"""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import numpy as np

from .. import __version__, code_version
from ..errors import InputError

EMPTY = 10


def _torch():
    try:
        import torch
    except ImportError:
        raise InputError("training needs torch", 'pip install -e ".[train]" (pins torch==2.13.0, CPU)') from None
    return torch


def _arrays(data: dict, task: str, orientation: str = "signed"):
    x = data["cochleograms"].astype(np.float32)
    y = data["label"].astype(np.int64)
    o = np.nan_to_num(data["orientation_deg"].astype(np.float32) / 60.0, nan=0.0)
    if orientation == "unsigned":
        o = np.abs(o)
    if task == "orient":
        keep = y != EMPTY
        x, y, o = x[keep], y[keep], o[keep]
    return x, y, o


def _save_state(path: Path, model, optimizer, meta: dict):
    from safetensors.torch import save_file

    tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    steps = {}
    for i, (pid, st) in enumerate(optimizer.state_dict()["state"].items()):
        for k, v in st.items():
            if k == "step":
                steps[str(pid)] = float(v)
            else:
                tensors[f"optim.{pid}.{k}"] = v.detach().cpu().contiguous()
    tmp = path.with_name(path.name + ".partial")
    save_file(tensors, str(tmp), metadata={"meta": json.dumps(dict(meta, optimizer_steps=steps))})
    os.replace(tmp, path)


def _load_state(path: Path, model, optimizer=None) -> dict:
    from safetensors import safe_open

    torch = _torch()
    with safe_open(str(path), framework="pt") as f:
        meta = json.loads(f.metadata()["meta"])
        model.load_state_dict({k[6:]: f.get_tensor(k) for k in f.keys() if k.startswith("model.")})
        if optimizer is not None and meta.get("optimizer_steps") is not None:
            sd = optimizer.state_dict()
            state = {}
            for pid, step in meta["optimizer_steps"].items():
                state[int(pid)] = {"step": torch.tensor(step),
                                   "exp_avg": f.get_tensor(f"optim.{pid}.exp_avg"),
                                   "exp_avg_sq": f.get_tensor(f"optim.{pid}.exp_avg_sq")}
            sd["state"] = state
            optimizer.load_state_dict(sd)
    return meta


def bf16_supported() -> bool:
    """Whether this CPU runs bfloat16 convolutions natively (AVX512-BF16 / AMX, via oneDNN)."""
    torch = _torch()
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def train(data_path, task: str, out_dir, *, epochs: int = 100, patience: int = 20, lr: float = 1e-3,
          batch_size: int = 128, seed: int = 0, precision: str = "auto", time_limit_s: float | None = None,
          orientation: str = "signed", channels=(16, 32, 64), hidden: int = 128, prior_correction: str = "auto",
          orientation_weight: float = 1.0, progress: bool = True) -> dict:
    """Train one model on the dataset's train split, early-stopped on its validation split.

    ``precision``: ``"bf16"`` runs forward and backward passes under bfloat16 autocast (weights,
    optimizer and the exported model stay float32), ``"fp32"`` does not, ``"auto"`` picks bf16 where
    the CPU has native bfloat16 (about 1.6x faster per epoch on an AMX Xeon, with channels-last).
    ``orientation``: ``"signed"`` regresses the turn gamma in -60..60 deg (the paper's target);
    ``"unsigned"`` regresses |gamma|. A dish is mirror-symmetric and the sensor faces it, so the
    echoes of +gamma and -gamma are mirror images with the same spectrum: from one steered
    cochleogram only |gamma| is observable (see the README's results).
    ``prior_correction``: ``"auto"`` (default), ``"on"`` or ``"off"``: whether the decision undoes the
    class weights (``logit_offsets`` in ``config.json``; see :mod:`echomark.models.calibrate`);
    ``"auto"`` keeps it if it raises the validation accuracy, ``"off"`` is the paper's plain argmax.
    ``orientation_weight``: multitask only, the weight of the orientation MSE (of turn / 60 deg)
    against the cross-entropy; at 1 it is about a tenth of the loss.
    ``channels``, ``hidden``: the widths of the three convolutional layers and of the hidden fully
    connected layer (the paper gives the layer structure, not the widths; inference cost grows
    with the square of the widths).
    ``time_limit_s``: stop after the epoch that passes this wall time (this call's), keeping the
    best checkpoint; ``config.json`` says why training stopped (``stopped_by``).
    """
    import time
    torch = _torch()
    if orientation not in ("signed", "unsigned"):
        raise InputError(f"orientation must be signed or unsigned, got {orientation!r}")
    if not (np.isfinite(orientation_weight) and orientation_weight >= 0):
        raise InputError(f"orientation_weight must be a non-negative number, got {orientation_weight}")
    if prior_correction not in ("auto", "on", "off"):
        raise InputError(f"prior_correction must be auto, on or off, got {prior_correction!r}")
    if precision not in ("auto", "fp32", "bf16"):
        raise InputError(f"precision must be auto, fp32 or bf16, got {precision!r}")
    use_bf16 = precision == "bf16" or (precision == "auto" and bf16_supported())
    from ..dataset import load_dataset
    from .cnn import LandmarkCNN

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    tr, va = load_dataset(data_path, split=0), load_dataset(data_path, split=1)
    xt, yt, ot = _arrays(tr, task, orientation)
    xv, yv, ov = _arrays(va, task, orientation)
    if len(yt) == 0 or len(yv) == 0:
        raise InputError("the dataset has an empty train or validation split for this task", source=str(data_path))
    counts = np.bincount(yt, minlength=11).astype(np.float64)
    weights = np.where(counts > 0, counts.sum() / (11 * np.maximum(counts, 1)), 0.0)
    # channels-last lets oneDNN pick its fast convolution kernels (about 2x per epoch on 2 cores)
    channels = tuple(int(c) for c in channels)
    if len(channels) != 3 or min(channels) < 1 or hidden < 1:
        raise InputError(f"need three positive convolution widths and a positive hidden width, got {channels}, {hidden}")
    model = LandmarkCNN(task, channels=channels, hidden=int(hidden)).to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(model.parameters(), lr=lr)

    def autocast():
        return torch.autocast("cpu", dtype=torch.bfloat16, enabled=use_bf16)
    ce = torch.nn.CrossEntropyLoss(weight=torch.tensor(weights, dtype=torch.float32))
    config = dict(task=task, epochs=epochs, patience=patience, lr=lr, batch_size=batch_size, seed=seed,
                  data=str(data_path), data_config=tr["config"], class_names=tr["class_names"],
                  class_weights=weights.tolist(), echomark_version=__version__, input_shape=[40, 106],
                  precision="bf16" if use_bf16 else "fp32", torch_version=torch.__version__,
                  code_version=code_version(), data_code_version=tr.get("code_version"),
                  orientation_scale_deg=60.0, orientation_target=orientation, fs_hz=450e3,
                  channels=list(channels), hidden=int(hidden), orientation_weight=float(orientation_weight))
    start, best, best_epoch = 0, np.inf, -1
    last = out / "last.safetensors"
    if last.exists():  # resume
        from safetensors import safe_open

        with safe_open(str(last), framework="pt") as f:  # the checkpoint carries the run's config
            prev = json.loads(f.metadata()["meta"])
        for key in ("task", "channels", "hidden", "orientation_target"):
            if key in prev and prev[key] != config[key]:
                raise InputError(f"{out} holds a run with {key} = {prev[key]}, not {config[key]}",
                                 "use another --out folder, or the same options to resume", str(out))
        meta = _load_state(last, model, opt)
        start, best, best_epoch = meta["epoch"] + 1, meta["best"], meta["best_epoch"]
        rng = np.random.default_rng([seed, start])
    log_path = out / "log.csv"
    if start == 0:
        with open(log_path, "w", newline="") as fh:
            csv.writer(fh).writerow(["epoch", "train_loss", "val_loss", "val_accuracy", "val_rmse_deg", "epoch_s"])

    def loss_of(outputs, y, o):
        if task == "classify":
            return ce(outputs, y)
        lm = y != EMPTY
        if task == "orient":
            return torch.mean((outputs - o) ** 2)
        logits, orient = outputs
        reg = torch.mean((orient[lm] - o[lm]) ** 2) if lm.any() else torch.zeros(())
        return ce(logits, y) + orientation_weight * reg

    def evaluate(x, y, o):
        model.eval()
        with torch.no_grad():  # in batches: one pass over 10k cochleograms would need GBs of activations
            with autocast():
                parts = [model(torch.from_numpy(x[b:b + 1024])) for b in range(0, len(x), 1024)]
            parts = [p.float() if task != "multitask" else tuple(q.float() for q in p) for p in parts]
            outs = torch.cat(parts) if task != "multitask" else tuple(torch.cat(p) for p in zip(*parts))
            yy, oo = torch.from_numpy(y), torch.from_numpy(o)
            loss = float(loss_of(outs, yy, oo))
            acc, rmse = float("nan"), float("nan")
            logits = outs if task == "classify" else (outs[0] if task == "multitask" else None)
            if logits is not None:
                acc = float((logits.argmax(1) == yy).float().mean())
            orient = outs if task == "orient" else (outs[1] if task == "multitask" else None)
            if orient is not None:
                lm = yy != EMPTY
                if lm.any():
                    rmse = float(torch.sqrt(torch.mean((orient[lm] - oo[lm]) ** 2)) * 60.0)
        return loss, acc, rmse

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=epochs, initial=start, unit="epoch", desc=f"train {task}")
    epoch, stopped_by, t_start = start, "epochs", time.perf_counter()
    for epoch in range(start, epochs):
        t_epoch = time.perf_counter()
        model.train()
        order = rng.permutation(len(yt))
        total = 0.0
        for b in range(0, len(order), batch_size):
            idx = order[b:b + batch_size]
            if len(idx) < 2:
                continue
            opt.zero_grad()
            with autocast():
                outs = model(torch.from_numpy(xt[idx]))
            outs = outs.float() if task != "multitask" else tuple(o.float() for o in outs)
            loss = loss_of(outs, torch.from_numpy(yt[idx]), torch.from_numpy(ot[idx]))
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        vl, vacc, vrmse = evaluate(xv, yv, ov)
        with open(log_path, "a", newline="") as fh:
            csv.writer(fh).writerow([epoch, total / len(yt), vl, vacc, vrmse, round(time.perf_counter() - t_epoch, 2)])
        if vl < best:
            best, best_epoch = vl, epoch
            _save_state(out / "model.safetensors", model, opt, dict(config, epoch=epoch, best=best, best_epoch=epoch))
        _save_state(last, model, opt, dict(config, epoch=epoch, best=best, best_epoch=best_epoch))
        if bar:
            bar.update()
            bar.set_postfix(val_loss=f"{vl:.3f}", acc=f"{vacc:.3f}")
        if epoch - best_epoch >= patience:
            stopped_by = "patience"
            break
        if time_limit_s is not None and time.perf_counter() - t_start > time_limit_s and epoch + 1 < epochs:
            stopped_by = "time_limit"
            break
    if bar:
        bar.close()
    _load_state(out / "model.safetensors", model)
    extra = {}
    if task != "orient":  # decisions and confidence on the validation split (see models.calibrate)
        from .calibrate import choose_offsets, fit_temperature

        model.eval()
        with torch.no_grad():
            logits = [model(torch.from_numpy(xv[b:b + 1024])) for b in range(0, len(xv), 1024)]
            logits = torch.cat([z if task == "classify" else z[0] for z in logits]).numpy()
        offsets, extra["decision"] = choose_offsets(logits, yv, weights, prior_correction)
        extra["logit_offsets"] = offsets.tolist()
        extra["temperature"] = fit_temperature(logits + offsets, yv)
    (out / "config.json").write_text(json.dumps(dict(config, best_epoch=best_epoch, best_val_loss=best,
                                                     epochs_run=epoch + 1, stopped_by=stopped_by, **extra), indent=1))
    export_onnx(model, out / "model.onnx")
    return dict(best_epoch=best_epoch, best_val_loss=best, epochs_run=epoch + 1)


def export_onnx(model, path) -> None:
    """ONNX (opset 17) with a dynamic batch axis; outputs ``logits`` and/or ``orientation`` (x 60 deg)."""
    torch = _torch()
    model.eval()
    names = {"classify": ["logits"], "orient": ["orientation"], "multitask": ["logits", "orientation"]}[model.task]
    torch.onnx.export(model, (torch.zeros(1, 40, 106),), str(path), input_names=["cochleogram"], output_names=names,
                      dynamic_axes={"cochleogram": {0: "batch"}, **{n: {0: "batch"} for n in names}}, opset_version=17,
                      dynamo=False)


def load_model(run_dir):
    """A trained model from its safetensors and JSON config (no unpickling)."""
    from .cnn import LandmarkCNN

    run = Path(run_dir)
    cfg = json.loads((run / "config.json").read_text())
    model = LandmarkCNN(cfg["task"], channels=tuple(cfg.get("channels", (16, 32, 64))), hidden=int(cfg.get("hidden", 128)))
    _load_state(run / "model.safetensors", model)
    model.eval()
    return model, cfg


def export_weights(run_dir, out_path) -> None:
    """The model's weights alone (no optimizer state) as safetensors, with the run's metadata:
    what ships in the package (a third of a training checkpoint's size)."""
    from safetensors import safe_open
    from safetensors.numpy import save_file

    with safe_open(str(Path(run_dir) / "model.safetensors"), framework="np") as f:
        meta = f.metadata()
        tensors = {k: f.get_tensor(k) for k in f.keys() if k.startswith("model.")}
    save_file(tensors, str(out_path), metadata={"meta": meta["meta"]})
