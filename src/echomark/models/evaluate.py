"""Evaluation of a trained model on a dataset split: accuracy, per-class precision and recall,
confusion matrix, orientation RMSE (overall, per class, functional box plot over the true
orientation), accuracy against range and SNR. Writes report.json, report.md and PNG figures.

Inference runs through the exported ONNX model (onnxruntime), as the detector will.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .._runs import atomic_path, atomic_write_text
from ..dataset import load_dataset
from ..errors import InputError
from ..inference import OnnxModel
from ..schema import EMPTY, ORIENTATION_SCALE_DEG
from .calibrate import calibrated_probabilities, reliability


def predict_onnx(run_dir, cochleograms: np.ndarray, *, context: np.ndarray | None = None, batch: int = 512) -> dict:
    """Run ``run_dir/model.onnx`` on cochleograms (N, 40, 106) (and their context, for a context
    model): dict with ``logits`` and/or ``orientation_deg`` (see :meth:`echomark.inference.OnnxModel.predict`)."""
    return OnnxModel(run_dir).predict(cochleograms, context=context, batch=batch)


def _binned_accuracy(values, correct, edges):
    out = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (values >= lo) & (values < hi)
        out.append(dict(lo=float(lo), hi=float(hi), n=int(m.sum()),
                        accuracy=float(correct[m].mean()) if m.any() else None))
    return out


def evaluate(run_dir, data_path, out_dir, *, split: int = 2) -> dict:
    """Evaluate the run's model on one split of a dataset (default the test split)."""
    model = OnnxModel(run_dir)
    d = load_dataset(data_path, split=split)
    if len(d["label"]) == 0:
        raise InputError(f"split {split} of the dataset is empty", "build a larger dataset", str(data_path))
    names = d["class_names"]
    if model.class_names is not None and list(names) != list(model.class_names):
        raise InputError(f"the dataset's classes {names} are not the model's {list(model.class_names)}",
                         "evaluate on a dataset built with the model's classes", str(data_path))
    pred = model.predict_rows(d)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    y = d["label"].astype(int)
    rep = dict(run=str(run_dir), data=str(data_path), split=int(split), n=int(len(y)),
               front_end_missed_scenes=len(d["missed_landmark_scenes"]), landmark_scenes=d["n_landmark_scenes"],
               landmarks=d.get("n_landmarks", d["n_landmark_scenes"]))
    if "logits" in pred:
        offsets = model.offsets
        z = pred["logits"].astype(np.float64) + offsets  # the decision rule the detector uses
        plain = pred["logits"].argmax(1) == y  # the paper's rule: argmax of the class-weighted network
        rep.update(prior_correction=bool(np.any(offsets != 0)), plain_argmax=dict(
            accuracy=float(plain.mean()), empty_accuracy=float(plain[y == EMPTY].mean()) if (y == EMPTY).any() else None,
            dish_accuracy=float(plain[y != EMPTY].mean()) if (y != EMPTY).any() else None))
        p = z.argmax(1)
        correct = p == y
        cm = np.zeros((len(names), len(names)), int)
        np.add.at(cm, (y, p), 1)
        per = {}
        for c, n in enumerate(names):
            tp, fp, fn = cm[c, c], cm[:, c].sum() - cm[c, c], cm[c, :].sum() - cm[c, c]
            per[n] = dict(support=int(cm[c].sum()), precision=float(tp / (tp + fp)) if tp + fp else None,
                          recall=float(tp / (tp + fn)) if tp + fn else None)
        recalls = [v["recall"] for v in per.values() if v["recall"] is not None]
        rep.update(accuracy=float(correct.mean()), empty_accuracy=float(correct[y == EMPTY].mean())
                   if (y == EMPTY).any() else None,
                   dish_accuracy=float(correct[y != EMPTY].mean()) if (y != EMPTY).any() else None,
                   balanced_accuracy=float(np.mean(recalls)) if recalls else None, per_class=per, confusion=cm.tolist(),
                   accuracy_vs_range=_binned_accuracy(d["range_m"], correct, np.arange(0.5, 5.01, 0.5)),
                   accuracy_vs_snr=_binned_accuracy(d["snr_db"], correct, np.arange(10, 80.1, 10)))
        _plot_confusion(cm, names, out / "confusion.png")
        temperature = model.temperature
        raw = reliability(calibrated_probabilities(z), y)
        cal = reliability(calibrated_probabilities(z, temperature), y)
        rep.update(temperature=temperature, ece_uncalibrated=raw["ece"], ece=cal["ece"], reliability=cal["bins"])
        _plot_reliability(cal["bins"], raw["bins"], out / "reliability.png")
    if "orientation_deg" in pred:
        lm = y != EMPTY
        target = model.orientation_target
        true = d["orientation_deg"][lm] if target == "signed" else np.abs(d["orientation_deg"][lm])
        err = pred["orientation_deg"][lm] - true
        # |gamma| is what one echo can tell (mirror symmetry); scored for every model
        err_mag = np.abs(pred["orientation_deg"][lm]) - np.abs(d["orientation_deg"][lm])
        rep.update(orientation_target=target, orientation_rmse_deg=float(np.sqrt(np.mean(err**2))) if lm.any() else None,
                   orientation_magnitude_rmse_deg=float(np.sqrt(np.mean(err_mag**2))) if lm.any() else None,
                   orientation_rmse_per_class={names[c]: float(np.sqrt(np.mean(err[y[lm] == c] ** 2)))
                                               for c in np.unique(y[lm])})
        if lm.any():
            _plot_orientation(true, pred["orientation_deg"][lm], out / "orientation.png",
                              lo_deg=-ORIENTATION_SCALE_DEG if target == "signed" else 0.0)
    atomic_write_text(out / "report.json", json.dumps(rep, indent=1))
    atomic_write_text(out / "report.md", _markdown(rep))
    return rep


def _markdown(rep: dict) -> str:
    lines = [f"# Evaluation: {rep['run']} on {rep['data']} (split {rep['split']}, {rep['n']} cochleograms)", "",
             f"- landmarks (all splits) at which the front end gave no candidate: "
             f"{rep['front_end_missed_scenes']} of {rep.get('landmarks', rep['landmark_scenes'])} "
             f"(in {rep['landmark_scenes']} landmark scenes)", ""]
    if "accuracy" in rep:
        lines += [f"- accuracy: {100 * rep['accuracy']:.1f} %",
                  f"- accuracy on empty: {100 * rep['empty_accuracy']:.1f} %" if rep["empty_accuracy"] is not None
                  else "- no empty cochleograms",
                  f"- accuracy on the dishes alone: {100 * rep['dish_accuracy']:.1f} %" if rep["dish_accuracy"] is not None
                  else "- no dish cochleograms",
                  f"- balanced accuracy (mean recall over classes): {100 * rep['balanced_accuracy']:.1f} %",
                  "- decision: " + ("argmax after the prior correction (logit_offsets)" if rep["prior_correction"]
                                    else "plain argmax") + "; the paper's plain argmax gives accuracy "
                  f"{100 * rep['plain_argmax']['accuracy']:.1f} %, empty "
                  + ("-" if rep["plain_argmax"]["empty_accuracy"] is None
                     else f"{100 * rep['plain_argmax']['empty_accuracy']:.1f} %") + ", dishes "
                  + ("-" if rep["plain_argmax"]["dish_accuracy"] is None
                     else f"{100 * rep['plain_argmax']['dish_accuracy']:.1f} %"),
                  "", "| class | support | precision | recall |", "|---|---|---|---|"]
        for n, v in rep["per_class"].items():
            f = lambda x: "-" if x is None else f"{100 * x:.1f} %"  # noqa: E731
            lines.append(f"| {n} | {v['support']} | {f(v['precision'])} | {f(v['recall'])} |")
        lines += ["", "![confusion](confusion.png)", "",
                  f"- confidence calibration: temperature {rep['temperature']:.3f} (fitted on validation); expected "
                  f"calibration error {100 * rep['ece']:.2f} % (at T = 1: {100 * rep['ece_uncalibrated']:.2f} %)",
                  "", "![reliability](reliability.png)"]
    if rep.get("orientation_rmse_deg") is not None:
        lines += ["", f"- orientation RMSE ({rep['orientation_target']} target): {rep['orientation_rmse_deg']:.2f} deg; "
                  f"of the magnitude |gamma|: {rep['orientation_magnitude_rmse_deg']:.2f} deg", "",
                  "| class | orientation RMSE (deg) |", "|---|---|"]
        lines += [f"| {n} | {v:.2f} |" for n, v in rep["orientation_rmse_per_class"].items()]
        lines += ["", "![orientation](orientation.png)"]
    return "\n".join(lines) + "\n"


def _plot_confusion(cm, names, path):
    from ..plotting import _plt

    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 5.5), dpi=110)
    norm = cm / np.maximum(cm.sum(axis=1, keepdims=True), 1)
    ax.imshow(norm, cmap="Blues", vmin=0, vmax=1)
    ax.set_xticks(range(len(names)), names, rotation=60)
    ax.set_yticks(range(len(names)), names)
    for i in range(len(names)):
        for j in range(len(names)):
            if cm[i, j]:
                ax.text(j, i, str(cm[i, j]), ha="center", va="center", fontsize=7,
                        color="white" if norm[i, j] > 0.5 else "black")
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp)
    plt.close(fig)


def _plot_orientation(true_deg, pred_deg, path, *, bin_deg: float = 10.0, lo_deg: float = -ORIENTATION_SCALE_DEG):
    """Functional box plot over the true orientation: median, 25-75 % and 5-95 % bands of the error
    (bins of at least 3 samples), over the errors themselves as points."""
    from ..plotting import _plt

    plt = _plt()
    edges = np.arange(lo_deg, ORIENTATION_SCALE_DEG + bin_deg, bin_deg)
    centres, q = [], []
    err = pred_deg - true_deg
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (true_deg >= lo) & (true_deg < hi)
        if m.sum() >= 3:
            centres.append(0.5 * (lo + hi))
            q.append(np.percentile(err[m], [5, 25, 50, 75, 95]))
    fig, ax = plt.subplots(figsize=(6.5, 4), dpi=110)
    ax.plot(true_deg, err, ".", color="grey", ms=2, alpha=0.5, label=f"each dish ({len(err)})")
    if q:
        q = np.array(q)
        ax.fill_between(centres, q[:, 0], q[:, 4], alpha=0.2, label="5-95 %")
        ax.fill_between(centres, q[:, 1], q[:, 3], alpha=0.4, label="25-75 %")
        ax.plot(centres, q[:, 2], "k-", label="median")
    ax.axhline(0, color="grey", lw=0.5)
    ax.set_xlabel("true orientation (deg)" if lo_deg < 0 else "true |orientation| (deg)")
    ax.set_ylabel("prediction error (deg)")
    ax.legend()
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp)
    plt.close(fig)


def _plot_reliability(bins, raw_bins, path):
    """Reliability diagram: accuracy against confidence per bin, calibrated and raw."""
    from ..plotting import _plt

    plt = _plt()
    fig, ax = plt.subplots(figsize=(4.5, 4.5), dpi=110)
    ax.plot([0, 1], [0, 1], color="grey", lw=0.8, label="perfect")
    for b, style, label in ((raw_bins, "o--", "uncalibrated"), (bins, "s-", "temperature-scaled")):
        pts = [(x["confidence"], x["accuracy"]) for x in b if x["n"] > 0]
        if pts:
            ax.plot(*zip(*pts), style, label=label)
    ax.set_xlabel("confidence")
    ax.set_ylabel("accuracy")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.legend()
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp)
    plt.close(fig)
