"""Decisions and confidences from the classifier's logits: prior correction, temperature
scaling (Guo et al. 2017) and reliability figures.

Prior correction. The classifier is trained, as in the paper, with class weights w_y (inverse
class frequencies), so the cross-entropy's minimiser is softmax(z)_y proportional to
w_y p(y | x): it over-weights the rare dish classes by up to 50x against "empty". Adding
``-log w_y`` to logit y (logit adjustment, Menon et al. 2021) recovers p(y | x) under the
training data's class frequencies; taking the argmax of that is the Bayes decision there. The
offsets are stored in the run's ``config.json`` (``logit_offsets``); without them the decision
is the paper's plain argmax.

Temperature. Even then the network is not calibrated: its top probability is not the frequency
with which it is right. One scalar temperature T, fitted on the validation split by minimising
the negative log-likelihood of softmax((logits + offsets) / T), fixes most of that without
changing any prediction. The expected calibration error (ECE) is the bin-weighted mean
|accuracy - confidence| over equal-width confidence bins.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.optimize import minimize_scalar
from scipy.special import log_softmax

from .._runs import atomic_write_text
from ..dataset import load_dataset
from ..errors import InputError
from ..inference import OnnxModel, logit_offsets, softmax

__all__ = ["PRIOR_CORRECTION", "T_BOUNDS", "calibrated_probabilities", "choose_offsets", "fit_temperature",
           "logit_offsets", "prior_offsets", "recalibrate", "reliability"]


T_BOUNDS = (0.5, 20.0)


def prior_offsets(class_weights) -> np.ndarray:
    """Logit offsets ``-log w_y`` that undo class-weighted training (0 for a class of weight 0,
    which never appeared in training)."""
    w = np.asarray(class_weights, dtype=np.float64)
    if w.ndim != 1 or not np.all(np.isfinite(w)) or np.any(w < 0):
        raise InputError(f"class weights must be a 1-D array of non-negative numbers, got {w!r}",
                         "use the class_weights a training run wrote")
    return np.where(w > 0, -np.log(np.where(w > 0, w, 1.0)), 0.0)


PRIOR_CORRECTION = ("auto", "on", "off")


def choose_offsets(logits: np.ndarray, labels: np.ndarray, class_weights, mode: str = "auto") -> tuple:
    """The decision rule for a classifier, from its validation logits: ``(offsets, summary)``.

    ``mode``: ``"on"`` applies the prior correction, ``"off"`` keeps the plain argmax, ``"auto"``
    applies it only if it raises the validation accuracy (it helps a network whose logits
    estimate the weighted posterior well; a weak one loses more dishes than it gains empties).
    """
    if mode not in PRIOR_CORRECTION:
        raise InputError(f"prior correction must be one of {PRIOR_CORRECTION}, got {mode!r}", "e.g. --prior-correction auto")
    z = np.asarray(logits, dtype=np.float64)
    y = np.asarray(labels)
    corrected = prior_offsets(class_weights)
    if z.ndim != 2 or corrected.shape != (z.shape[1],):
        raise InputError(f"{corrected.size} class weights for logits of shape {z.shape}",
                         "give one weight per class of the model")
    acc_plain = float(np.mean(z.argmax(1) == y))
    acc_corr = float(np.mean((z + corrected).argmax(1) == y))
    use = mode == "on" or (mode == "auto" and acc_corr > acc_plain)
    offsets = corrected if use else np.zeros(z.shape[1])
    return offsets, dict(prior_correction=mode, applied=bool(use), validation_accuracy_plain=acc_plain,
                         validation_accuracy_corrected=acc_corr)


def fit_temperature(logits: np.ndarray, labels: np.ndarray) -> float:
    """The temperature in [0.5, 20] minimising the NLL of ``softmax(logits / T)``.

    The lower bound keeps a validation split the network separates perfectly from driving T to
    zero (every confidence would then be exactly 1 and nothing could be flagged as uncertain).

    >>> z = np.array([[4.0, 0.0], [4.0, 0.0], [0.0, 4.0], [4.0, 0.0]]); y = np.array([0, 1, 1, 0])
    >>> round(fit_temperature(z, y), 2) > 1  # over-confident logits are softened
    True
    """
    z = np.asarray(logits, dtype=np.float64)
    y = np.asarray(labels, dtype=np.int64)
    if z.ndim != 2 or len(z) != len(y) or len(y) == 0:
        raise InputError(f"need logits (N, K) and N labels, got {z.shape} and {y.shape}",
                         "give a non-empty split with one label per row")
    if not np.all(np.isfinite(z)):
        raise InputError("logits contain NaN or infinity: the network diverged", "retrain with a lower --lr")

    def nll(log_t):
        return -np.mean(log_softmax(z / np.exp(log_t), axis=1)[np.arange(len(y)), y])

    res = minimize_scalar(nll, bounds=(np.log(T_BOUNDS[0]), np.log(T_BOUNDS[1])), method="bounded", options=dict(xatol=1e-4))
    return float(np.exp(res.x))


def reliability(probabilities: np.ndarray, labels: np.ndarray, *, n_bins: int = 10) -> dict:
    """Top-class confidence against accuracy in equal-width bins, and the ECE."""
    p = np.asarray(probabilities, dtype=np.float64)
    y = np.asarray(labels)
    conf, pred = p.max(axis=1), p.argmax(axis=1)
    correct = pred == y
    edges = np.linspace(0, 1, n_bins + 1)
    idx = np.clip(np.digitize(conf, edges[1:-1]), 0, n_bins - 1)
    bins, ece = [], 0.0
    for b in range(n_bins):
        m = idx == b
        if m.any():
            ece += m.mean() * abs(correct[m].mean() - conf[m].mean())
        bins.append(dict(lo=float(edges[b]), hi=float(edges[b + 1]), n=int(m.sum()),
                         confidence=float(conf[m].mean()) if m.any() else None,
                         accuracy=float(correct[m].mean()) if m.any() else None))
    return dict(ece=float(ece), bins=bins)


def calibrated_probabilities(logits: np.ndarray, temperature: float = 1.0) -> np.ndarray:
    """softmax(logits / temperature), row-wise."""
    return softmax(np.asarray(logits, dtype=np.float64) / temperature)


def recalibrate(run_dir, data_path, *, prior_correction: str = "auto", split: int = 1) -> dict:
    """Refit a run's decision rule and temperature on a dataset split (default validation), with
    ONNX Runtime only, and write them into its ``config.json``: ``logit_offsets`` (the prior
    correction, or zeros; see :func:`choose_offsets`), ``decision`` and ``temperature``. For runs
    trained before the prior correction existed, or to switch it on or off. Returns what was
    written."""
    run = Path(run_dir)
    model = OnnxModel(run)
    cfg_path, cfg = run / "config.json", model.config
    if model.task not in ("classify", "multitask"):
        raise InputError(f"a {model.task!r} run has no classifier to calibrate", "give a classify or multitask run",
                         str(run))
    if prior_correction not in PRIOR_CORRECTION:
        raise InputError(f"prior correction must be one of {PRIOR_CORRECTION}, got {prior_correction!r}",
                         "use --prior-correction auto, on or off (prior_correction='auto' is the default)")
    d = load_dataset(data_path, split=split)
    if len(d["label"]) == 0:
        raise InputError(f"split {split} of the dataset is empty", "build a larger dataset", str(data_path))
    if list(d["class_names"]) != list(model.class_names):
        raise InputError(f"the dataset's classes {d['class_names']} are not the model's {list(model.class_names)}",
                         "calibrate on a dataset built with the model's classes", str(data_path))
    z = model.predict_rows(d)["logits"].astype(np.float64)
    weights = cfg.get("class_weights")
    if weights is None:
        if prior_correction == "on":
            raise InputError("config.json has no class_weights to correct for", "use --prior-correction off",
                             str(cfg_path))
        weights = np.ones(z.shape[1])  # nothing to undo: the correction is zero
    try:
        offsets, decision = choose_offsets(z, d["label"], weights, prior_correction)
    except InputError as exc:
        raise InputError(exc.problem, "give one non-negative class weight per class in the run's config.json "
                         "class_weights, or retrain the run", str(cfg_path)) from None
    new = dict(logit_offsets=offsets.tolist(), decision=decision,
               temperature=fit_temperature(z + offsets, d["label"]),
               calibrated_on=dict(data=str(data_path), split=int(split), n=int(len(d["label"]))))
    atomic_write_text(cfg_path, json.dumps(dict(cfg, **new), indent=1))
    return new
