"""Models: ``train``, ``calibrate``, ``ensemble``, ``evaluate`` and the SVM ``baseline``."""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

from ._common import _number, _output


def _int_triple(text: str) -> tuple:
    try:
        vals = tuple(int(v) for v in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != 3 or min(vals) < 1:
        raise argparse.ArgumentTypeError(f"expected three positive integers like 8,16,32, got {text!r}")
    return vals


def cmd_train(args) -> int:
    from ..models.train import train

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
    from ..models.calibrate import recalibrate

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
    from ..models.ensemble import make_ensemble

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
    from ..models.evaluate import evaluate

    _output(args, args.out, folder=True, files=("report.json", "report.md"))
    rep = evaluate(args.model, args.data, args.out, split=args.split)
    parts = [f"{rep['n']} cochleograms"]
    if "accuracy" in rep:
        parts.append(f"accuracy {100 * rep['accuracy']:.1f} %")
        if rep["empty_accuracy"] is not None:
            parts.append(f"empty {100 * rep['empty_accuracy']:.1f} %")
    if rep.get("orientation_rmse_deg") is not None:
        parts.append(f"orientation RMSE {rep['orientation_rmse_deg']:.2f} deg")
    print(f"wrote {Path(args.out) / 'report.json'} and report.md: " + ", ".join(parts))
    return 0


def cmd_baseline(args) -> int:
    from ..models.svm import svm_baseline

    if args.out:
        _output(args, args.out, folder=True, files=("baseline.json",))
    rep = svm_baseline(args.data, args.out, test_data=args.test_data or ())
    for r in [rep] + rep["other_tests"]:
        print(f"SVM baseline: accuracy {100 * r['accuracy']:.1f} % on {r['n_test']} test cochleograms of {r['data']}"
              + (f", empty {100 * r['empty_accuracy']:.1f} %" if r["empty_accuracy"] is not None else ""))
    return 0


def add_parsers(command, sub) -> None:
    """Add this module's commands: ``command(name, help, func)`` makes a subparser (``sub``
    for a group of its own)."""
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
