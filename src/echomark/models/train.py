"""Training: Adam (lr 1e-3), at most 100 epochs, early stopping with patience 20 on validation,
best checkpoint kept; class weights from the training frequencies; CSV log; resume; safetensors +
JSON config; ONNX export. Nothing is ever unpickled: checkpoints are safetensors plus JSON.

>>> TrainConfig(task="orient", orientation="unsigned").orientation_target
'unsigned'
>>> TrainConfig(task="classify", epochs=0)
Traceback (most recent call last):
...
echomark.errors.InputError: epochs must be a whole number >= 1, got 0 (e.g. --epochs 100)
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .._runs import atomic_path, atomic_write_text
from .._version import __version__, code_version
from ..dataset import load_dataset
from ..errors import InputError
from ..features.context import CONTEXT_SETS, context_of_rows, context_set
from ..frontend import FrontEndSpec
from ..schema import COCHLEOGRAM_SHAPE, EMPTY, N_CLASSES, ORIENTATION_SCALE_DEG, TASKS
from .calibrate import PRIOR_CORRECTION, choose_offsets, fit_temperature

#: the code this process trains with, asked when it was loaded (not when the run ends)
LOADED_CODE_VERSION = code_version()


def _torch():
    try:
        import torch
    except ImportError:
        raise InputError("training needs torch", 'pip install -e ".[train]" (pins torch==2.13.0, CPU)') from None
    return torch


def _whole(name: str, value, lo: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo:
        raise InputError(f"{name} must be a whole number >= {lo}, got {value!r}",
                         f"e.g. --{name.replace('_', '-')} {getattr(TrainConfig, name, lo)}")
    return int(value)


#: learning-rate schedules (see :class:`TrainConfig`)
LR_SCHEDULES = ("constant", "cosine")


def scheduled_lr(lr: float, schedule: str, step: int, steps_per_epoch: int, epochs: int) -> float:
    """The learning rate at optimizer step ``step`` (from 0) of a run of ``epochs`` epochs.

    >>> [round(scheduled_lr(1e-3, "cosine", s, 10, 4), 6) for s in (0, 9, 10, 25, 39)]
    [0.0001, 0.001, 0.001, 0.0005, 3e-06]
    """
    if schedule == "constant":
        return lr
    warm = max(steps_per_epoch, 1)
    if step < warm:
        return lr * (step + 1) / warm
    total = max(steps_per_epoch * epochs - warm, 1)
    return lr * 0.5 * (1 + math.cos(math.pi * min((step - warm) / total, 1.0)))


@dataclass(frozen=True)
class TrainConfig:
    """What to train and how (validated once; stored in the run's ``config.json``).

    ``task``: ``classify``, ``orient`` or ``multitask``.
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
    ``context``: the network also takes each echo's direction, range and SNR
    (:mod:`echomark.features.context`), so that it need not learn the sensor's directivity from
    the spectrum; ``config.json`` lists the features under ``context``. True or ``"basic"`` is that
    set, ``"plane-wave"`` adds each echo's plane-wave fraction (a dataset built with refined
    directions has the column); False: none.
    ``lr_schedule``: ``"constant"`` keeps ``lr``; ``"cosine"`` warms up linearly over the first
    epoch and then decays along a half cosine to zero at ``epochs`` (a function of the step alone, so
    a resumed run follows it exactly). Constant Adam at 1e-3 on the class-weighted robot data can
    stall near chance for many epochs depending on the seed; the warm-up avoids that, and the decay
    ends training at a minimum instead of on a noisy step.
    ``time_limit_s``: stop after the epoch that passes this wall time (this call's), keeping the
    best checkpoint; ``config.json`` says why training stopped (``stopped_by``).
    ``shift_frames``: augmentation; each training cochleogram of each epoch is shifted in time by
    a whole number of frames drawn from -shift_frames..shift_frames (from the run's seed and the
    epoch), the edge frame repeated into the gap. A candidate's window starts at its measured
    range, uncertain by a frame or more (one frame is 9 samples, 3.4 mm of range). 0 (the
    default): none. ``shift_rows``: ``"all"`` shifts every training image, ``"empty"`` only the
    empty ones. Measured on the robot models' data (docs/robot.md): the shift lowers the validation
    loss and the false detections on empty scenes but costs the dishes' classes (the window's
    place likely carries the bowl's depth); shifting only the empty rows doubles the false
    detections. The bundled models are trained without it.
    """

    task: str
    epochs: int = 100
    patience: int = 20
    lr: float = 1e-3
    batch_size: int = 128
    seed: int = 0
    precision: str = "auto"
    time_limit_s: float | None = None
    orientation: str = "signed"
    channels: tuple = (16, 32, 64)
    hidden: int = 128
    prior_correction: str = "auto"
    orientation_weight: float = 1.0
    context: bool | str = False
    lr_schedule: str = "constant"
    shift_frames: int = 0
    shift_rows: str = "all"

    def __post_init__(self):
        if self.task not in TASKS:
            raise InputError(f"task must be one of {', '.join(TASKS)}, got {self.task!r}", "e.g. --task classify")
        _whole("epochs", self.epochs, 1)
        _whole("patience", self.patience, 1)
        _whole("batch_size", self.batch_size, 2)
        _whole("seed", self.seed, 0)
        _whole("hidden", self.hidden, 1)
        _whole("shift_frames", self.shift_frames, 0)
        if self.shift_rows not in ("all", "empty"):
            raise InputError(f"shift_rows must be all or empty, got {self.shift_rows!r}", "e.g. --shift-rows empty")
        if self.shift_frames > 20:
            raise InputError(f"shift_frames must be at most 20 (of the cochleogram's 106), got {self.shift_frames}",
                             "e.g. --shift-frames 3")
        if isinstance(self.lr, bool) or not isinstance(self.lr, (int, float)) or not (0 < self.lr < 1):
            raise InputError(f"lr must be a learning rate within (0, 1), got {self.lr!r}", "the paper uses 1e-3")
        if self.orientation not in ("signed", "unsigned"):
            raise InputError(f"orientation must be signed or unsigned, got {self.orientation!r}",
                             "e.g. --orientation unsigned (|turn|, what one echo can tell)")
        w = self.orientation_weight
        if isinstance(w, bool) or not isinstance(w, (int, float)) or not (math.isfinite(w) and w >= 0):
            raise InputError(f"orientation_weight must be a non-negative number, got {w!r}", "e.g. --orientation-weight 1")
        if self.prior_correction not in PRIOR_CORRECTION:
            raise InputError(f"prior_correction must be one of {', '.join(PRIOR_CORRECTION)}, got {self.prior_correction!r}",
                             "e.g. --prior-correction auto")
        if self.lr_schedule not in LR_SCHEDULES:
            raise InputError(f"lr_schedule must be one of {', '.join(LR_SCHEDULES)}, got {self.lr_schedule!r}",
                             "e.g. --lr-schedule cosine")
        if not isinstance(self.context, bool) and self.context not in CONTEXT_SETS:
            raise InputError(f"context must be true, false or one of {', '.join(CONTEXT_SETS)}, got {self.context!r}",
                             "e.g. --context (direction, range, SNR) or --context plane-wave")
        if self.precision not in ("auto", "fp32", "bf16"):
            raise InputError(f"precision must be auto, fp32 or bf16, got {self.precision!r}", "e.g. --precision auto")
        t = self.time_limit_s
        if t is not None and (isinstance(t, bool) or not isinstance(t, (int, float)) or not t > 0 or not math.isfinite(t)):
            raise InputError(f"the time limit must be a positive number of seconds, got {t!r}", "e.g. --time-limit-min 30")
        try:
            channels = tuple(int(c) for c in self.channels)
        except (TypeError, ValueError):
            channels = ()
        if len(channels) != 3 or min(channels) < 1:
            raise InputError(f"need three positive convolution widths, got {self.channels!r}", "e.g. --channels 16,32,64")
        object.__setattr__(self, "channels", channels)

    @property
    def orientation_target(self) -> str:
        return self.orientation

    @property
    def context_features(self) -> tuple | None:
        """The context feature names the network takes, or None."""
        if self.context is False:
            return None
        return context_set("basic" if self.context is True else self.context)


def shifted_frames(x: np.ndarray, shifts: np.ndarray) -> np.ndarray:
    """Each image of ``x`` (B, F, T) moved ``shifts[b]`` frames later (earlier if negative) along T,
    its first (last) frame repeated into the gap.

    >>> shifted_frames(np.arange(8.0).reshape(2, 1, 4), np.array([1, -2]))[:, 0]
    array([[0., 0., 1., 2.],
           [6., 7., 7., 7.]])
    """
    t = x.shape[-1]
    cols = np.clip(np.arange(t)[None, :] - np.asarray(shifts, np.int64)[:, None], 0, t - 1)
    return np.ascontiguousarray(np.take_along_axis(x, cols[:, None, :], axis=-1))


def _arrays(data: dict, task: str, orientation: str = "signed", context: tuple | None = None, source=None):
    """Cochleograms, labels, orientation targets (/ 60 deg) and contexts (None without) of one split."""
    x = data["cochleograms"].astype(np.float32)
    c = context_of_rows(data, context) if context else None
    y = data["label"].astype(np.int64)
    turn = data["orientation_deg"].astype(np.float32)
    if task in ("orient", "multitask") and not np.isfinite(turn[y != EMPTY]).all():
        # only the empty rows have no orientation (NaN there, the loss masks them)
        raise InputError(f"{int((~np.isfinite(turn[y != EMPTY])).sum())} dish rows have no finite orientation_deg",
                         "rebuild the dataset with `echomark dataset build`", None if source is None else str(source))
    o = np.nan_to_num(turn / ORIENTATION_SCALE_DEG, nan=0.0)
    if orientation == "unsigned":
        o = np.abs(o)
    if task == "orient":
        keep = y != EMPTY
        x, y, o = x[keep], y[keep], o[keep]
        c = None if c is None else c[keep]
    return x, y, o, c


def class_weights(labels: np.ndarray) -> np.ndarray:
    """Inverse class frequencies, normalised so that a balanced set has weight 1 (0 for an absent class).

    >>> class_weights(np.array([0, 0, 0, 10])).round(2)[[0, 1, 10]].tolist()
    [0.12, 0.0, 0.36]
    """
    counts = np.bincount(labels, minlength=N_CLASSES).astype(np.float64)
    return np.where(counts > 0, counts.sum() / (N_CLASSES * np.maximum(counts, 1)), 0.0)


def model_tensors(model) -> dict:
    """The network's weights as safetensors entries, each named ``model.<parameter>``: the one
    naming that checkpoints, exported weights and ensembles share (and ``load_model`` reads)."""
    return {f"model.{k}": v.detach().cpu().contiguous() for k, v in model.state_dict().items()}


def _save_state(path: Path, model, optimizer, meta: dict):
    from safetensors.torch import save_file

    tensors = model_tensors(model)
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


def train(data_path, task: str, out_dir, *, progress: bool = True, **options) -> dict:
    """Train one model on the dataset's train split, early-stopped on its validation split.

    ``options`` are the fields of :class:`TrainConfig` (``epochs``, ``patience``, ``lr``,
    ``batch_size``, ``seed``, ``precision``, ``time_limit_s``, ``orientation``, ``channels``,
    ``hidden``, ``prior_correction``, ``orientation_weight``). Writes ``model.safetensors``,
    ``last.safetensors`` (to resume), ``config.json``, ``log.csv`` and ``model.onnx`` into
    ``out_dir``. Returns ``best_epoch``, ``best_val_loss``, ``epochs_run`` (in all, over
    resumes) and ``epochs_this_call``.
    """
    unknown = set(options) - set(TrainConfig.__dataclass_fields__)
    if unknown:
        raise InputError(f"unknown training options {sorted(unknown)}",
                         f"use {', '.join(sorted(set(TrainConfig.__dataclass_fields__) - {'task'}))}")
    from .._runs import RunGuard

    cfg = TrainConfig(task=task, **options)
    # the lock alone (a second live trainer into the folder is refused): what may resume is
    # decided by the checkpoint's own config, see _Training._resume
    with RunGuard(out_dir, "train", {}):
        return _Training(cfg, data_path, out_dir, progress=progress).run()


class _Training:
    """One training run: data, model, optimizer, resume state, the epoch loop and the export."""

    def __init__(self, cfg: TrainConfig, data_path, out_dir, *, progress: bool):
        torch = self.torch = _torch()
        from .cnn import LandmarkCNN

        self.cfg, self.data_path, self.progress = cfg, data_path, progress
        self.use_bf16 = cfg.precision == "bf16" or (cfg.precision == "auto" and bf16_supported())
        tr, va = load_dataset(data_path, split=0), load_dataset(data_path, split=1)
        self.xt, self.yt, self.ot, self.ct = _arrays(tr, cfg.task, cfg.orientation, cfg.context_features, data_path)
        self.xv, self.yv, self.ov, self.cv = _arrays(va, cfg.task, cfg.orientation, cfg.context_features, data_path)
        if len(self.yt) == 0 or len(self.yv) == 0:
            raise InputError("the dataset has an empty train or validation split for this task",
                             "build a larger dataset (more scenes)", str(data_path))
        if tuple(self.xt.shape[1:]) != COCHLEOGRAM_SHAPE:
            raise InputError(f"cochleograms of shape {tuple(self.xt.shape[1:])}, the network takes "
                             f"{COCHLEOGRAM_SHAPE[0]} x {COCHLEOGRAM_SHAPE[1]}",
                             "build the dataset with the default cochleogram (40 bands x 106 frames)", str(data_path))
        self.out = Path(out_dir)
        try:
            self.out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"cannot create the run folder ({exc.strerror})", "give a writable --out",
                             str(self.out)) from None
        torch.manual_seed(cfg.seed)  # the initial weights
        self.weights = class_weights(self.yt)
        # channels-last lets oneDNN pick its fast convolution kernels (about 2x per epoch on 2 cores)
        self.model = LandmarkCNN(cfg.task, channels=cfg.channels, hidden=cfg.hidden,
                                 context=len(cfg.context_features or ())).to(memory_format=torch.channels_last)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=cfg.lr)
        self.ce = torch.nn.CrossEntropyLoss(weight=torch.tensor(self.weights, dtype=torch.float32))
        # the data's front-end recipe is what the detector runs the model with: a bad one fails now
        FrontEndSpec.from_dict(tr["config"], source=str(data_path))
        self.config = dict(asdict(cfg), data=str(data_path), data_config=tr["config"], class_names=tr["class_names"],
                           class_weights=self.weights.tolist(), echomark_version=__version__, input_shape=list(COCHLEOGRAM_SHAPE),
                           precision="bf16" if self.use_bf16 else "fp32", torch_version=torch.__version__,
                           code_version=LOADED_CODE_VERSION, data_code_version=tr.get("code_version"),
                           orientation_scale_deg=ORIENTATION_SCALE_DEG, orientation_target=cfg.orientation,
                           fs_hz=450e3, channels=list(cfg.channels),
                           context=list(cfg.context_features) if cfg.context_features else None)
        self.config.pop("orientation")
        self.start, self.best, self.best_epoch = 0, np.inf, -1
        self.last = self.out / "last.safetensors"
        if self.last.exists():
            self._resume()

    def _resume(self):
        from safetensors import SafetensorError, safe_open

        try:
            with safe_open(str(self.last), framework="pt") as f:  # the checkpoint carries the run's config
                prev = json.loads(f.metadata()["meta"])
            # the run's identity: another value of any of these is another run, not a resume
            for key in ("task", "channels", "hidden", "orientation_target", "data_config", "lr", "batch_size", "seed",
                        "precision", "orientation_weight", "context", "lr_schedule", "shift_frames", "shift_rows") + \
                    (("epochs",) if self.cfg.lr_schedule != "constant" else ()):  # the schedule's length
                if key in prev and prev[key] != self.config[key]:
                    shown = lambda v: json.dumps(v)[:80]  # noqa: E731
                    raise InputError(f"the folder holds a run with {key} = {shown(prev[key])}, not "
                                     f"{shown(self.config[key])}",
                                     "use another --out folder, or the same options to resume", str(self.out))
            meta = _load_state(self.last, self.model, self.opt)
        except (SafetensorError, OSError, KeyError, ValueError, RuntimeError) as exc:
            if isinstance(exc, InputError):
                raise
            raise InputError(f"last.safetensors is not a checkpoint of this run ({type(exc).__name__})",
                             "delete it to start afresh, or use another --out folder", str(self.last)) from None
        self.start, self.best, self.best_epoch = meta["epoch"] + 1, meta["best"], meta["best_epoch"]

    def _autocast(self):
        return self.torch.autocast("cpu", dtype=self.torch.bfloat16, enabled=self.use_bf16)

    def _loss(self, outputs, y, o):
        task, torch = self.cfg.task, self.torch
        if task == "classify":
            return self.ce(outputs, y)
        lm = y != EMPTY
        if task == "orient":
            return torch.mean((outputs - o) ** 2)
        logits, orient = outputs
        reg = torch.mean((orient[lm] - o[lm]) ** 2) if lm.any() else torch.zeros(())
        return self.ce(logits, y) + self.cfg.orientation_weight * reg

    def _forward(self, x: np.ndarray, c: np.ndarray | None):
        torch = self.torch
        return self.model(torch.from_numpy(x)) if c is None else self.model(torch.from_numpy(x), torch.from_numpy(c))

    def _outputs(self, x: np.ndarray, c: np.ndarray | None):
        """The model's outputs over x in batches (one pass over 10k cochleograms would need GBs)."""
        torch, task = self.torch, self.cfg.task
        self.model.eval()
        with torch.no_grad():
            with self._autocast():
                parts = [self._forward(x[b:b + 1024], None if c is None else c[b:b + 1024]) for b in range(0, len(x), 1024)]
            parts = [p.float() if task != "multitask" else tuple(q.float() for q in p) for p in parts]
            return torch.cat(parts) if task != "multitask" else tuple(torch.cat(p) for p in zip(*parts))

    def _validate(self):
        torch, task = self.torch, self.cfg.task
        outs = self._outputs(self.xv, self.cv)
        yy, oo = torch.from_numpy(self.yv), torch.from_numpy(self.ov)
        with torch.no_grad():
            loss = float(self._loss(outs, yy, oo))
        acc, rmse = float("nan"), float("nan")
        logits = outs if task == "classify" else (outs[0] if task == "multitask" else None)
        if logits is not None:
            acc = float((logits.argmax(1) == yy).float().mean())
        orient = outs if task == "orient" else (outs[1] if task == "multitask" else None)
        lm = yy != EMPTY
        if orient is not None and lm.any():
            rmse = float(torch.sqrt(torch.mean((orient[lm] - oo[lm]) ** 2)) * ORIENTATION_SCALE_DEG)
        return loss, acc, rmse

    def _epoch(self, epoch: int) -> float:
        torch, cfg = self.torch, self.cfg
        self.model.train()
        # each epoch's batch order and dropout masks come from (seed, epoch) alone, so a run resumed
        # after epoch k trains epoch k + 1 exactly as an uninterrupted run would
        rng = np.random.default_rng([cfg.seed, epoch])
        order = rng.permutation(len(self.yt))
        torch.manual_seed(int(np.random.SeedSequence([cfg.seed, epoch, 1]).generate_state(1)[0]))
        total = 0.0
        steps = -(-len(order) // cfg.batch_size)
        for k, b in enumerate(range(0, len(order), cfg.batch_size)):
            idx = order[b:b + cfg.batch_size]
            if len(idx) < 2:
                continue
            for group in self.opt.param_groups:
                group["lr"] = scheduled_lr(cfg.lr, cfg.lr_schedule, epoch * steps + k, steps, cfg.epochs)
            self.opt.zero_grad()
            xb = self.xt[idx]
            if cfg.shift_frames:
                shifts = rng.integers(-cfg.shift_frames, cfg.shift_frames + 1, len(idx))
                if cfg.shift_rows == "empty":
                    shifts[self.yt[idx] != EMPTY] = 0
                xb = shifted_frames(xb, shifts)
            with self._autocast():
                outs = self._forward(xb, None if self.ct is None else self.ct[idx])
            outs = outs.float() if cfg.task != "multitask" else tuple(o.float() for o in outs)
            loss = self._loss(outs, torch.from_numpy(self.yt[idx]), torch.from_numpy(self.ot[idx]))
            if not torch.isfinite(loss):
                raise InputError(f"the training loss became {float(loss)}: the network diverged",
                                 "lower --lr (the paper uses 1e-3)")
            loss.backward()
            self.opt.step()
            total += float(loss.detach()) * len(idx)
        return total / len(self.yt)

    def run(self) -> dict:
        cfg, out = self.cfg, self.out
        log_path = out / "log.csv"
        if self.start == 0:
            with open(log_path, "w", newline="") as fh:
                csv.writer(fh).writerow(["epoch", "train_loss", "val_loss", "val_accuracy", "val_rmse_deg", "epoch_s"])
        bar = None
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(total=cfg.epochs, initial=min(self.start, cfg.epochs), unit="epoch", desc=f"train {cfg.task}")
        stopped_by, t_start, ran = "epochs", time.perf_counter(), 0
        for epoch in range(self.start, cfg.epochs):
            t_epoch = time.perf_counter()
            train_loss = self._epoch(epoch)
            vl, vacc, vrmse = self._validate()
            ran += 1
            with open(log_path, "a", newline="") as fh:
                csv.writer(fh).writerow([epoch, train_loss, vl, vacc, vrmse, round(time.perf_counter() - t_epoch, 2)])
            if vl < self.best:
                self.best, self.best_epoch = vl, epoch
                _save_state(out / "model.safetensors", self.model, self.opt,
                            dict(self.config, epoch=epoch, best=vl, best_epoch=epoch))
            _save_state(self.last, self.model, self.opt,
                        dict(self.config, epoch=epoch, best=self.best, best_epoch=self.best_epoch))
            if bar:
                bar.update()
                bar.set_postfix(val_loss=f"{vl:.3f}", acc=f"{vacc:.3f}")
            if epoch - self.best_epoch >= cfg.patience:
                stopped_by = "patience"
                break
            if cfg.time_limit_s is not None and time.perf_counter() - t_start > cfg.time_limit_s and epoch + 1 < cfg.epochs:
                stopped_by = "time_limit"
                break
        if bar:
            bar.close()
        epochs_run = self.start + ran
        if ran == 0:  # a finished run asked again: keep what it said about how it stopped
            prev = out / "config.json"
            try:
                stopped_by = json.loads(prev.read_text()).get("stopped_by", "epochs")
            except (OSError, ValueError, AttributeError):
                stopped_by = "epochs"
        _load_state(out / "model.safetensors", self.model)
        extra = self._decision_rule() if cfg.task != "orient" else {}
        atomic_write_text(out / "config.json", json.dumps(dict(self.config, best_epoch=self.best_epoch,
                                                               best_val_loss=self.best, epochs_run=epochs_run,
                                                               stopped_by=stopped_by, **extra), indent=1))
        with atomic_path(out / "model.onnx") as tmp:
            export_onnx(self.model, tmp)
        return dict(best_epoch=self.best_epoch, best_val_loss=self.best, epochs_run=epochs_run, epochs_this_call=ran,
                    stopped_by=stopped_by)

    def _decision_rule(self) -> dict:
        """Decision offsets and temperature on the validation split (see :mod:`echomark.models.calibrate`)."""
        outs = self._outputs(self.xv, self.cv)
        logits = (outs if self.cfg.task == "classify" else outs[0]).numpy().astype(np.float64)
        offsets, decision = choose_offsets(logits, self.yv, self.weights, self.cfg.prior_correction)
        return dict(decision=decision, logit_offsets=offsets.tolist(),
                    temperature=fit_temperature(logits + offsets, self.yv))


def export_onnx(model, path) -> None:
    """ONNX (opset 17) with a dynamic batch axis; inputs ``cochleogram`` (and ``context`` for a
    context model); outputs ``logits`` and/or ``orientation`` (x 60 deg)."""
    torch = _torch()
    model.eval()
    names = {"classify": ["logits"], "orient": ["orientation"], "multitask": ["logits", "orientation"]}[model.task]
    # The TorchScript exporter (dynamo=False) gives this small static graph exactly and needs
    # nothing more; the torch.export-based one needs onnxscript. Its deprecation notice says
    # nothing the user can act on, so it is silenced here.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        inputs, in_names = (torch.zeros(1, *COCHLEOGRAM_SHAPE),), ["cochleogram"]
        if model.n_context:
            inputs, in_names = inputs + (torch.zeros(1, model.n_context),), in_names + ["context"]
        torch.onnx.export(model, inputs, str(path), input_names=in_names, output_names=names,
                          dynamic_axes={**{n: {0: "batch"} for n in in_names}, **{n: {0: "batch"} for n in names}},
                          opset_version=17, dynamo=False)


def _network(task: str, arch: dict, context) -> "LandmarkCNN":  # noqa: F821
    from .cnn import LandmarkCNN

    return LandmarkCNN(task, channels=tuple(arch.get("channels", (16, 32, 64))), hidden=int(arch.get("hidden", 128)),
                       context=len(context or ()))


def _read_run_model(run: Path, cfg: dict):
    """The network of one training run (its best weights), in eval mode."""
    model = _network(cfg["task"], cfg, cfg.get("context"))
    _load_state(Path(run) / "model.safetensors", model)
    model.eval()
    return model


def load_model(run_dir):
    """A trained model from its safetensors and JSON config (no unpickling); an ensemble
    (``echomark ensemble``) as the module that averages its members."""
    run = Path(run_dir)
    cfg = json.loads((run / "config.json").read_text())
    if not cfg.get("ensemble"):
        return _read_run_model(run, cfg), cfg
    from .cnn import EnsembleCNN

    model = EnsembleCNN([_network(cfg["task"], m, cfg.get("context")) for m in cfg["ensemble"]["members"]])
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
